"""Finding and reading the run folders below the given folders.

A *run folder* is a folder with ``metrics.csv`` or ``.hydra/config.yaml``. Its ``Run`` has a status:

- ``ok``: a usable ``metrics.csv`` (readable, one row, every column of
  ``forsim.metrics.metrics_csv_columns()``: the registry's metrics and ``forsim.rows.IDENTITY``, where a
  ``LATER_IDENTITY`` column may be missing); the identity and the metrics come from it;
- ``failed``: no usable ``metrics.csv`` (the run failed, has not finished, or the file is damaged), but
  a readable ``.hydra/config.yaml`` gives its identity; ``reason`` says what is wrong with
  ``metrics.csv`` (or the last line of the ``FAILED`` file a sweep job leaves);
- ``skipped``: neither gives an identity; ``reason`` names the problem of both files.

A folder that holds only ``FAILED`` (a sweep job that failed its config check before anything else was
written, perhaps with ``.hydra/``) is a run folder too: ``failure`` is the gist of its ``FAILED`` file
(``failure_gist``: a config error's problems, else the exception's line), for every run that has one, so
that the tables and the claims name every failed job.

A run's ``config`` is its ``.hydra/config.yaml`` flattened (``{"algo.optimizer.lr": "0.0003", ...}``, each
value as text, resolved where it can be) less the keys that do not change its results (``NOT_RESULTS``:
the seed, the preset's name, where caches live, threads and processes, Hydra's own); None where the run has
no readable config. Runs whose ``config`` differs never share a table's cell (``forsim.tables.aggregate``).

A run of ``env=mix`` with ``scenario_metrics.csv`` (``forsim.evaluate``) also gives one *scenario run*
per scenario (``scenario_runs``): the same folder and identity with ``env`` = ``mix/<scenario>``, that
scenario's metrics and its episodes only, so that every table of the mix is broken down by scenario in
tables of its own.

An ``ok`` run's ``episodes`` is its ``episode_metrics.csv`` (one row per evaluation episode, the columns
of ``forsim.metrics.episode_columns()``, unique episode seeds), or None with ``episodes_reason`` saying
why (a run from before forsim wrote it, a damaged file): its cells then get no bootstrap interval.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from forsim.config import IGNORED_KEYS, run_config
from forsim.metrics import episode_columns, metric_keys, metrics_csv_columns
from forsim.rows import IDENTITY, LATER_IDENTITY, run_identity
from forsim.rundir import failed_gist

log = logging.getLogger(__name__)

NOT_RUN = "no metrics.csv (failed or not run)"
# The top-level config keys that do not change a run's results: the seed (the tables pool seeds), the
# experiment preset's name (a label: forsim.rows defines a row by what ran), and those a run folder ignores
# when it compares configs (forsim.config.IGNORED_KEYS: caches, threads, processes), and Hydra's own.
NOT_RESULTS = ("seed", "experiment", "hydra", *IGNORED_KEYS)
ABSENT = "(absent)"  # a config key a run's config lacks


@dataclass
class Run:
    path: Path
    status: str  # "ok" | "failed" | "skipped" (see the module docstring)
    reason: str = ""
    experiment: str | None = None
    algo: str | None = None
    rollout: str | None = None
    others: str | None = None
    demos: str | None = None
    env: str | None = None
    world: str | None = None
    budget: str | None = None
    v_max: float | None = None  # reward.v_max (None: the lane's speed limit)
    seed: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    tables: dict[str, str] = field(default_factory=dict)  # table name -> row key, of the tables produced
    episodes: pd.DataFrame | None = field(default=None, repr=False)  # episode_metrics.csv (ok runs)
    episodes_reason: str = ""  # why ``episodes`` is None
    scenario: str | None = None  # a scenario run's scenario (``scenario_runs``); None for a whole run
    config: dict[str, str] | None = field(default=None, repr=False)  # results_config of .hydra/config.yaml
    failure: str | None = None  # the gist of its FAILED file, if it has one (failure_gist)

    def identity(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in IDENTITY}

    @property
    def table_env(self) -> str | None:
        """The env its tables are made for: ``env``, and ``@<world>`` beside it off highway-env (``highway@torch``),
        so that runs of the two real domains never share a table's cells."""
        return self.env if self.world in (None, "highway_env") else f"{self.env}@{self.world}"


def _clean(value: Any) -> Any:
    """None for the ways a missing identity value is written (NaN, "", "null", "None")."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return None
    if isinstance(value, str) and value.strip() in ("", "null", "None"):
        return None
    return value


def _seed(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _read_csv(path: Path, columns: Iterable[str], absent: str) -> tuple[pd.DataFrame | None, str]:
    """The CSV at ``path`` if it exists, parses and has every one of ``columns``, or ``(None, why not)``
    (``absent``: the reason where there is no file)."""
    if not path.exists():
        return None, absent
    try:
        frame = pd.read_csv(path)
    except Exception as err:  # noqa: BLE001 - whatever the parser says, the file is unusable
        return None, f"unreadable {path.name} ({type(err).__name__}: {err})"
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        return None, f"{path.name} lacks the column(s) {', '.join(missing)}"
    return frame, ""


def read_metrics_csv(path: Path) -> tuple[dict[str, Any] | None, str]:
    """``(identity values, metrics)`` of a usable ``metrics.csv`` as one dict (the metrics under
    ``"metrics"``), or ``(None, why it is not usable)``."""
    frame, why = _read_csv(path, [c for c in metrics_csv_columns() if c not in LATER_IDENTITY], NOT_RUN)
    if frame is None:
        return None, why
    if len(frame) != 1:
        return None, f"metrics.csv has {len(frame)} rows, not 1"
    row = frame.iloc[0]
    try:
        metrics = {k: float(row[k]) for k in metric_keys()}
    except (TypeError, ValueError) as err:
        return None, f"metrics.csv holds a value that is not a number ({err})"
    return {**{k: _clean(row.get(k)) for k in IDENTITY}, "metrics": metrics}, ""


def read_episode_metrics(path: Path) -> tuple[pd.DataFrame | None, str]:
    """A usable ``episode_metrics.csv`` (numeric, every column of ``episode_columns()``, unique episode
    seeds), or ``(None, why it is not usable)``."""
    frame, why = _read_csv(path, episode_columns(), "no episode_metrics.csv")
    if frame is None:
        return None, why
    if not all(pd.api.types.is_numeric_dtype(frame[c]) for c in episode_columns()):
        return None, "episode_metrics.csv holds a value that is not a number"
    if frame.seed.duplicated().any():
        return None, "episode_metrics.csv repeats an episode seed (episodes cannot be paired)"
    return frame, ""


def read_config_identity(folder: Path) -> tuple[dict[str, Any] | None, str]:
    """The identity a run's ``.hydra/config.yaml`` records, or ``(None, why there is none)``."""
    if not (folder / ".hydra" / "config.yaml").exists():
        return None, "no .hydra/config.yaml"
    try:
        identity = {k: _clean(v) for k, v in run_identity(run_config(folder)).items()}
    except Exception as err:  # noqa: BLE001 - a damaged config must not stop the tables
        return None, f"unreadable .hydra/config.yaml ({type(err).__name__}: {err})"
    if identity["algo"] is None:
        return None, ".hydra/config.yaml names no algo (algo.name)"
    return identity, ""


def failure_gist(folder: Path) -> str | None:
    """The one-line gist of the ``FAILED`` file ``forsim.run`` writes for a failed sweep job
    (``forsim.rundir.failed_gist``: a config error's problems, else the exception), None where the folder has none."""
    path = folder / "FAILED"
    if not path.exists():
        return None
    try:
        return failed_gist(path)
    except (OSError, UnicodeDecodeError) as err:
        return f"unreadable FAILED ({type(err).__name__}: {err})"


def _text(value: Any) -> str:
    """A config value as the tables print it (YAML's spelling of None and the booleans)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def results_config(cfg: Any) -> dict[str, str]:
    """A run's config (a DictConfig) flattened to ``{"a.b": value as text}``, resolved where it resolves, less
    ``NOT_RESULTS`` (see the module docstring)."""
    from omegaconf import OmegaConf

    try:
        plain = OmegaConf.to_container(cfg, resolve=True)
    except Exception:  # noqa: BLE001 - an interpolation this machine cannot resolve: compare it as written
        plain = OmegaConf.to_container(cfg, resolve=False)
    plain = {k: v for k, v in plain.items() if k not in NOT_RESULTS}
    flat = pd.json_normalize(plain, sep=".").iloc[0].to_dict() if plain else {}
    return {k: _text(v) for k, v in sorted(flat.items())}


def read_results_config(folder: Path) -> dict[str, str] | None:
    """``results_config`` of the run's ``.hydra/config.yaml``, None where it has none or it is unreadable."""
    if not (folder / ".hydra" / "config.yaml").exists():
        return None
    try:
        return results_config(run_config(folder))
    except Exception:  # noqa: BLE001 - a damaged config must not stop the tables (read_config_identity says why)
        return None


def read_run(folder: Path) -> Run | None:
    """The run in ``folder`` (None if it is not a run folder)."""
    if not any((folder / name).exists() for name in ("metrics.csv", ".hydra/config.yaml", "FAILED")):
        return None
    failure = failure_gist(folder)
    found, problem = read_metrics_csv(folder / "metrics.csv")
    if found is not None:
        if found["algo"] is not None:
            metrics = found.pop("metrics")
            _fill_later_identity(found, folder)
            episodes, why = read_episode_metrics(folder / "episode_metrics.csv")
            return Run(folder, "ok", **{**found, "seed": _seed(found["seed"])}, metrics=metrics, episodes=episodes,
                       episodes_reason=why, config=read_results_config(folder), failure=failure)
        problem = "metrics.csv names no algo"
    elif problem == NOT_RUN and failure is not None:
        problem = f"failed: {failure}"
    identity, config_problem = read_config_identity(folder)
    if identity is None:
        return Run(folder, "skipped", f"{problem}; {config_problem}", failure=failure)
    _fill_later_identity(identity, folder)
    return Run(folder, "failed", problem, **{**identity, "seed": _seed(identity["seed"])},
               config=read_results_config(folder), failure=failure)


def _fill_later_identity(identity: dict[str, Any], folder: Path) -> None:
    """Fill the ``LATER_IDENTITY`` values a ``metrics.csv`` lacks, from the run's config or the default."""
    missing = [k for k in LATER_IDENTITY if identity.get(k) is None]
    if missing:
        recorded, _ = read_config_identity(folder)
        for k in missing:
            identity[k] = (recorded or {}).get(k) or LATER_IDENTITY[k]


def find_runs(folders: Iterable[str | Path]) -> list[Run]:
    """Every run folder below ``folders`` (not descending into run folders), sorted by path."""
    runs, seen = [], set()
    for top in folders:
        top = Path(top)
        if not top.exists():
            log.warning("%s does not exist", top)
            continue
        for dirpath, dirnames, _ in os.walk(top):
            here = Path(dirpath)
            run = read_run(here) if here.name != ".hydra" else None
            if run is not None:
                dirnames[:] = []
                if here.resolve() not in seen:
                    seen.add(here.resolve())
                    runs.append(run)
            else:
                dirnames[:] = sorted(d for d in dirnames if d != ".hydra")
    return sorted(runs, key=lambda r: str(r.path))


def scenario_runs(run: Run) -> list[Run]:
    """The scenario runs of an ``ok`` run (see the module docstring), from its ``scenario_metrics.csv``
    (none if it has none; an unusable file is skipped with a warning): each with that row's metrics and
    the episodes of ``episode_metrics.csv`` whose ``scenario`` is it (None where the file lacks the column)."""
    path = run.path / "scenario_metrics.csv"
    if run.status != "ok" or not path.exists():
        return []
    frame, why = _read_csv(path, ["scenario", *metric_keys()], "")
    if frame is None:
        log.warning("%s: no breakdown by scenario: %s", run.path, why)
        return []
    out = []
    for _, row in frame.iterrows():
        name = str(row["scenario"])
        episodes, reason = run.episodes, run.episodes_reason
        if episodes is not None and "scenario" in episodes:
            episodes = episodes[episodes.scenario == name].reset_index(drop=True)
        elif episodes is not None:
            episodes, reason = None, "episode_metrics.csv names no scenario"
        try:
            metrics = {k: float(row[k]) for k in metric_keys()}
        except (TypeError, ValueError) as err:
            log.warning("%s: scenario %s skipped: a value is not a number (%s)", path, name, err)
            continue
        out.append(Run(run.path, "ok", **{**run.identity(), "env": f"{run.env}/{name}"}, metrics=metrics,
                       episodes=episodes, episodes_reason=reason, scenario=name, config=run.config))
    return out


# --- which config keys tell runs apart ---------------------------------------------------------------


def _order(key: str) -> tuple[bool, str]:
    """The choices first (``algo.name``, ``model.name``, ...): they say what differs in a word."""
    return not key.endswith(".name"), key


def varying_keys(configs: Sequence[Mapping[str, str]]) -> list[str]:
    """The keys whose value (``ABSENT`` where a config lacks it) is not the same in every one of ``configs``."""
    keys = set().union(*configs) if configs else set()
    return sorted((k for k in keys if len({c.get(k, ABSENT) for c in configs}) > 1), key=_order)


def label_keys(configs: Sequence[Mapping[str, str]], keep: Callable[[str], bool] = lambda key: True) -> list[str]:
    """The keys (of those ``keep`` accepts) that tell ``configs`` apart, as few as say it: ``varying_keys``,
    less a key below a choice that varies too (``rollout.horizon`` beside ``rollout.name``) where the choice
    alone splits the configs the same way."""
    configs = [{k: v for k, v in c.items() if keep(k)} for c in configs]
    keys = varying_keys(configs)

    def splits(ks: Sequence[str]) -> int:
        return len({tuple(c.get(k, ABSENT) for k in ks) for c in configs})

    whole = splits(keys)
    for key in [k for k in keys if not k.endswith(".name")]:
        parts = key.split(".")
        below_a_choice = any(f"{'.'.join(parts[:i])}.name" in keys for i in range(1, len(parts)))
        if below_a_choice and splits(rest := [k for k in keys if k != key]) == whole:
            keys = rest
    return keys


# --- where the outputs go -------------------------------------------------------------------------------


class OutputInRunFolder(ValueError):
    """The output folder is a run folder or inside one (a run folder is its run's record); nothing is written."""


def output_folder(out: str | Path | None, folders: Sequence[str | Path], runs: Iterable[Run]) -> Path:
    """Where ``forsim.tables`` and ``forsim.claims`` write: ``out``, by default the first of ``folders``; refused
    (``OutputInRunFolder``) where that is one of ``runs``' folders or below one, e.g. a run folder given alone
    without ``--out`` (its parent is no default either: it is usually a sweep folder with tables of its own)."""
    where = Path(out if out is not None else folders[0])
    target = where.resolve()
    for run in runs:
        if target == run.path.resolve() or run.path.resolve() in target.parents:
            given = f"--out {where}" if out is not None else f"{where} (the default output folder, the first folder)"
            raise OutputInRunFolder(f"{given} is {'' if target == run.path.resolve() else 'inside '}the run folder "
                                    f"{run.path}, which is that run's record: give an output folder outside it "
                                    "with --out DIR")
    return where


def failed_runs(runs: Iterable[Run]) -> list[Run]:
    """The runs (not scenario runs) without a result whose folder holds ``FAILED``, by path: the failed jobs."""
    return sorted((r for r in runs if r.failure is not None and r.status != "ok" and r.scenario is None),
                  key=lambda r: str(r.path))
