"""The metrics' CSV files and computing them from an evaluation log.

- ``metrics.csv`` (``forsim.evaluate.write_metrics``): one row per run, ``metrics_csv_columns()``: every
  metric of the registry (``compute_metrics``, in registry order) then the identity columns
  (``forsim.rows.IDENTITY``, from the run's config: ``forsim.rows.run_identity``).
- ``episode_metrics.csv`` (``forsim.evaluate.write_episode_metrics``): one row per evaluation episode,
  ``episode_columns()``: its index, its highway-env seed, every metric computed on that episode's ticks
  alone and, per ratio metric, its parts (``Metric.part_columns``: numerator, denominator, scale), whose
  ratio of sums over all the episodes is ``compute_metrics``'s value (``Parts.ratio`` of the same parts).

The registry is read when they are called (``definitions.REGISTRY``), so that an entry added there is
in every column list and row.
"""

from __future__ import annotations

import math
from typing import Any

import pandas as pd

from forsim.rows import IDENTITY

from . import definitions
from .context import MetricContext, Undefined, log, warn_undefined


def load_metrics_config(*overrides: str) -> dict:
    """The composed ``cfg.metrics`` of the default run (plus ``overrides``) as a plain dict."""
    from forsim.config import compose
    from forsim.plain import to_plain

    return to_plain(compose(list(overrides)).metrics)


# --- metrics.csv: one row, the metric columns then the identity columns -------------------------------


def metrics_csv_columns() -> tuple[str, ...]:
    """Every column of ``metrics.csv``: the metrics (registry order), then ``IDENTITY``."""
    return (*definitions.metric_keys(), *IDENTITY)


def _values(ctx: MetricContext, warn: bool = True) -> dict[str, float]:
    """Every metric of ``ctx`` (NaN where undefined, the reason logged as a warning, or at debug
    level without ``warn``)."""
    out = {}
    for m in definitions.REGISTRY:
        try:
            out[m.key] = m.value(ctx)
        except Undefined as why:
            if warn:
                out[m.key] = warn_undefined(m.key, str(why))
            else:
                log.debug("metric %s undefined: %s", m.key, why)
                out[m.key] = math.nan
    return out


def compute_metrics(log_df: pd.DataFrame, cfg_metrics: Any = None) -> dict[str, float]:
    """The metrics of one run's evaluation log, keys ``metric_keys()`` in that order (see
    ``forsim.metrics.definitions`` for each definition). ``cfg_metrics``: ``cfg.metrics`` (a DictConfig
    or dict; None: the default run's). Undefined metrics are NaN, with a logged warning."""
    cfg = load_metrics_config() if cfg_metrics is None else cfg_metrics
    if log_df.empty:
        return {m.key: warn_undefined(m.key, "the evaluation log is empty") for m in definitions.REGISTRY}
    return _values(MetricContext(log_df, cfg))


# --- episode_metrics.csv: one row per evaluation episode ---------------------------------------------


def episode_columns() -> tuple[str, ...]:
    """Every column of ``episode_metrics.csv``: ``episode, seed``, then per metric (registry order) its
    value and its parts' columns (``Metric.part_columns``)."""
    return ("episode", "seed", *(c for m in definitions.REGISTRY for c in (m.key, *m.part_columns)))


def episode_metrics(log_df: pd.DataFrame, cfg_metrics: Any = None) -> pd.DataFrame:
    """One row per evaluation episode of ``log_df`` (columns ``episode_columns()``, with ``scenario`` after
    ``seed`` where the log names the scenarios): the episode index, its highway-env seed, every metric
    computed on that episode's ticks alone (NaN where the episode does not define it, logged at debug
    level only) and, for the ratio metrics, their per-episode parts (``Metric.parts``), so that a metric
    over any set of episodes is ``scale * sum(numerator) / sum(denominator)``: over all of them it is
    ``compute_metrics``'s value."""
    cfg = load_metrics_config() if cfg_metrics is None else cfg_metrics
    if log_df.empty:
        return pd.DataFrame(columns=list(episode_columns()))
    ctx = MetricContext(log_df, cfg)
    frame = pd.DataFrame(index=pd.Index(ctx.episodes, name="episode"))
    frame["seed"] = log_df.groupby("episode").seed.first()
    scenario = log_df.groupby("episode").scenario.first() if "scenario" in log_df else None
    values = pd.DataFrame({e: _values(ctx.of_episode(e, rows), warn=False)
                           for e, rows in log_df.groupby("episode", sort=False)}).T
    for m in definitions.REGISTRY:
        frame[m.key] = values[m.key]
        if m.parts is not None:
            parts = m.parts(ctx)
            num, den, scale = m.part_columns
            frame[num], frame[den], frame[scale] = parts.numerator, parts.denominator, parts.scale
    frame = frame.reset_index()[list(episode_columns())]
    if scenario is not None:  # the episode's scenario (env=mix), beside its seed
        frame.insert(2, "scenario", scenario.reindex(frame.episode).to_numpy())
    return frame
