"""A run folder records one run: provenance, a lock, completion and leftovers.

Hydra writes the composed config of every attempt into ``<run>/.hydra-pending-<pid>/`` (``hydra.output_subdir``
in ``conf/config.yaml``), never into ``.hydra/`` directly, and logs only to the console until the folder is
accepted. :func:`open_run` then, under the folder's lock:

1. **One process per folder.** ``<run>/.run.lock`` (``filelock``) is held for the whole run and
   ``<run>/.run.pid`` names its holder. A second process fails at once (:class:`RunFolderBusy`, naming the
   folder and the PID). The lock is released on any exit; a ``.run.pid`` left by a process that died
   (SIGKILL) is taken over with a warning.
2. **Provenance.** A folder without ``.hydra/`` takes this attempt's pending config as its ``.hydra/``. A
   folder whose ``.hydra/config.yaml`` records another config (every key but ``IGNORED_KEYS``) is refused
   (:class:`RunFolderMismatch`, naming the differing keys) when it holds results of that config (anything
   beyond its records: ``.hydra/``, ``run.log``, ``FAILED``, the lock); the folder is left as it was. With
   the same config, the first ``.hydra/`` stays once the folder holds results (it describes what ran); before that,
   this attempt's record replaces it (keys of ``IGNORED_KEYS`` included).
3. **Completion.** A folder is complete when ``metrics.csv`` is readable and has every metric and
   identity column (:func:`is_complete`); anything less is recomputed, with a warning.

The pending folder of the attempt is always removed, so a refused or rejected command leaves the
folder's bytes as they were (and removes a folder it created, if it stays empty).
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout
from omegaconf import OmegaConf

from forsim.config import IGNORED_KEYS, read_config

log = logging.getLogger(__name__)

PENDING_PREFIX = ".hydra-pending-"
LOCK, PID = ".run.lock", ".run.pid"
RECORDS = {".hydra", "run.log", "FAILED", LOCK, PID}  # what a folder holds besides results


def failed_gist(path: Path) -> str:
    """One line of a ``FAILED`` file (a failed sweep job's): a config error's problems, else the exception (the last
    line)."""
    lines = path.read_text().strip().splitlines()
    problems = [line.strip()[2:] for line in lines if line.startswith("  - ")]
    return "; ".join(problems) if problems else (lines[-1] if lines else "?")
LOG_FORMAT = "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"


class RunFolderError(RuntimeError):
    """A run folder cannot take this command; the message says why and what to do."""


class RunFolderBusy(RunFolderError):
    pass


class RunFolderMismatch(RunFolderError):
    pass


def pending_dir(run_dir: Path, pid: int | None = None) -> Path:
    """Where Hydra wrote this process's attempt (``hydra.output_subdir``)."""
    return Path(run_dir) / f"{PENDING_PREFIX}{os.getpid() if pid is None else pid}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


def _flat(node, prefix: str = "") -> dict[str, object]:
    """``{"a.b": leaf}`` of a plain nested dict / list."""
    if isinstance(node, Mapping):
        items = node.items()
    elif isinstance(node, list):
        items = ((str(i), v) for i, v in enumerate(node))
    else:
        return {prefix: node}
    out: dict[str, object] = {}
    for key, value in items:
        out.update(_flat(value, f"{prefix}.{key}" if prefix else str(key)))
    return out or {prefix: node}


def config_differences(recorded, attempted, limit: int = 12) -> list[str]:
    """``["algo.name: rift (recorded) != ppo (this command)", ...]`` between two configs (DictConfig or
    plain), unresolved, ``IGNORED_KEYS`` left out."""
    a, b = ({k: v for k, v in _flat(OmegaConf.to_container(c, resolve=False) if OmegaConf.is_config(c) else c).items()
             if k.split(".")[0] not in IGNORED_KEYS} for c in (recorded, attempted))
    # The choices first (algo.name, env.name, ...): they say what differs in a word.
    keys = sorted((k for k in a.keys() | b.keys() if a.get(k, "<absent>") != b.get(k, "<absent>")),
                  key=lambda k: (not k.endswith(".name"), k))
    lines = [f"{k}: {a.get(k, '<absent>')!r} (recorded) != {b.get(k, '<absent>')!r} (this command)" for k in keys]
    return lines[:limit] + ([f"... and {len(lines) - limit} more"] if len(lines) > limit else [])


def holds_results(run_dir: Path) -> bool:
    """Whether the folder holds anything a run computed (beyond its records)."""
    return any(p.name not in RECORDS and not p.name.startswith(PENDING_PREFIX) for p in Path(run_dir).iterdir())


def is_complete(run_dir: Path, metric_keys, identity_keys) -> tuple[bool, str]:
    """``(True, "")`` when ``metrics.csv`` is readable with one row and every metric and identity column;
    else ``(False, why)`` (``why`` empty when there is no ``metrics.csv`` at all)."""
    import pandas as pd

    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return False, ""
    try:
        frame = pd.read_csv(path)
    except Exception as err:  # noqa: BLE001 - any parse failure means "not complete"
        return False, f"{path} is unreadable ({type(err).__name__}: {err})"
    missing = [k for k in (*metric_keys, *identity_keys) if k not in frame.columns]
    if missing:
        return False, f"{path} lacks the columns {', '.join(missing)}"
    if len(frame) != 1:
        return False, f"{path} has {len(frame)} rows, expected 1"
    return True, ""


@contextmanager
def _lock(run_dir: Path) -> Iterator[None]:
    lock = FileLock(str(run_dir / LOCK), timeout=0)
    pid_file = run_dir / PID
    try:
        lock.acquire()
    except Timeout:
        holder = pid_file.read_text().strip() if pid_file.exists() else "unknown"
        raise RunFolderBusy(f"run folder {run_dir} is in use by process {holder}: wait for it to finish, or use "
                            "another folder (hydra.run.dir=...)") from None
    try:
        if pid_file.exists():
            old = pid_file.read_text().strip()
            if old and old != str(os.getpid()):
                state = "no longer running" if not (old.isdigit() and _alive(int(old))) else "lock not held"
                log.warning("run folder %s: taking over the lock of process %s (%s)", run_dir, old, state)
        pid_file.write_text(f"{os.getpid()}\n")
        yield
    finally:
        pid_file.unlink(missing_ok=True)
        lock.release()


def _adopt_provenance(run_dir: Path, pending: Path) -> None:
    """Step 2 of the module docstring: make ``.hydra/`` describe what runs here, or refuse."""
    recorded = run_dir / ".hydra"
    attempt = pending / "config.yaml"
    if not attempt.exists():  # not launched through Hydra's run_job (e.g. a test calling run() directly)
        return
    if (recorded / "config.yaml").exists():
        diff = config_differences(read_config(recorded / "config.yaml"), read_config(attempt))
        results = holds_results(run_dir)
        if not diff and results:  # the first record stays: it describes what ran
            return
        if diff and results:
            raise RunFolderMismatch(
                f"run folder {run_dir} holds a run with another config; refusing to mix them. Differences:\n  "
                + "\n  ".join(diff) + "\nUse a new folder (hydra.run.dir=...) or the command that made it "
                f"(its overrides: {recorded / 'overrides.yaml'}).")
        if diff:
            log.warning("run folder %s held no results of its recorded config; recording this one", run_dir)
        shutil.rmtree(recorded)  # no results yet: this attempt's record (its threads, workers, ...) is what runs
    os.replace(pending, recorded)


@contextmanager
def open_run(run_dir: Path, log_file: bool = True) -> Iterator[Path]:
    """Hold ``run_dir`` for one run (lock, provenance; module docstring) and, with ``log_file``, log to ``run.log``
    inside it (:func:`log_to`). Always removes this attempt's pending config, and ``run_dir`` itself if it is left
    empty."""
    run_dir = Path(run_dir)
    pending = pending_dir(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        with _lock(run_dir):
            for stale in run_dir.glob(f"{PENDING_PREFIX}*"):
                if stale != pending:  # a killed attempt's (we hold the lock)
                    shutil.rmtree(stale, ignore_errors=True)
            _adopt_provenance(run_dir, pending)
            if log_file:
                with log_to(run_dir):
                    yield run_dir
            else:
                yield run_dir
    finally:
        discard_attempt(run_dir)


@contextmanager
def log_to(run_dir: Path) -> Iterator[None]:
    """Log to ``<run_dir>/run.log`` (appending) while the block runs."""
    handler = logging.FileHandler(Path(run_dir) / "run.log")
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    logging.getLogger().addHandler(handler)
    try:
        yield
    finally:
        logging.getLogger().removeHandler(handler)
        handler.close()


def discard_attempt(run_dir: Path) -> None:
    """Remove this process's pending config, and ``run_dir`` if nothing else is in it."""
    run_dir = Path(run_dir)
    shutil.rmtree(pending_dir(run_dir), ignore_errors=True)
    if run_dir.is_dir() and all(p.name == LOCK for p in run_dir.iterdir()):  # nothing but a released lock
        (run_dir / LOCK).unlink(missing_ok=True)
        run_dir.rmdir()
