"""Finding and reading the run folders below the given folders.

A *run folder* is a folder with ``metrics.csv`` or ``.hydra/config.yaml``. Its ``Run`` has a status:

- ``ok``: a usable ``metrics.csv`` (readable, one row, every column of
  ``forsim.metrics.metrics_csv_columns()``: the registry's metrics and ``forsim.rows.IDENTITY``, where a
  ``LATER_IDENTITY`` column may be missing); the identity and the metrics come from it;
- ``failed``: no usable ``metrics.csv`` (the run failed, has not finished, or the file is damaged), but
  a readable ``.hydra/config.yaml`` gives its identity; ``reason`` says what is wrong with
  ``metrics.csv`` (or the last line of the ``FAILED`` file a sweep job leaves);
- ``skipped``: neither gives an identity; ``reason`` names the problem of both files.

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
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from forsim.config import run_config
from forsim.metrics import episode_columns, metric_keys, metrics_csv_columns
from forsim.rows import IDENTITY, LATER_IDENTITY, run_identity

log = logging.getLogger(__name__)

NOT_RUN = "no metrics.csv (failed or not run)"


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
    seed: int | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    tables: dict[str, str] = field(default_factory=dict)  # table name -> row key, of the tables produced
    episodes: pd.DataFrame | None = field(default=None, repr=False)  # episode_metrics.csv (ok runs)
    episodes_reason: str = ""  # why ``episodes`` is None
    scenario: str | None = None  # a scenario run's scenario (``scenario_runs``); None for a whole run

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


def _failure(folder: Path) -> str | None:
    """The last line of the ``FAILED`` file ``forsim.run`` writes for a failed sweep job, if any."""
    path = folder / "FAILED"
    if not path.exists():
        return None
    lines = [x for x in path.read_text(errors="replace").splitlines() if x.strip()]
    return f"failed: {lines[-1].strip()}" if lines else "failed"


def read_run(folder: Path) -> Run | None:
    """The run in ``folder`` (None if it is not a run folder)."""
    if not (folder / "metrics.csv").exists() and not (folder / ".hydra" / "config.yaml").exists():
        return None
    found, problem = read_metrics_csv(folder / "metrics.csv")
    if found is not None:
        if found["algo"] is not None:
            metrics = found.pop("metrics")
            _fill_later_identity(found, folder)
            episodes, why = read_episode_metrics(folder / "episode_metrics.csv")
            return Run(folder, "ok", **{**found, "seed": _seed(found["seed"])}, metrics=metrics, episodes=episodes,
                       episodes_reason=why)
        problem = "metrics.csv names no algo"
    elif problem == NOT_RUN:
        problem = _failure(folder) or problem
    identity, config_problem = read_config_identity(folder)
    if identity is None:
        return Run(folder, "skipped", f"{problem}; {config_problem}")
    _fill_later_identity(identity, folder)
    return Run(folder, "failed", problem, **{**identity, "seed": _seed(identity["seed"])})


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
                       episodes=episodes, episodes_reason=reason, scenario=name))
    return out
