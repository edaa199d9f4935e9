"""Bootstrap intervals over evaluation episodes: a table cell's, and a paired difference between two rows.

Every run of a seed drives the same evaluation episodes (``forsim.demos.episode_seeds("eval", seed)``),
whatever its row, and writes one row per episode to ``episode_metrics.csv``
(``forsim.metrics.episode_metrics``): for a ratio metric (``Metric.parts``: CPK, RP, 2D-TTC, ACT, ORR,
UC, R, BR) its numerator, denominator and scale per episode.

- A run's value over a set of episodes is ``scale * sum(numerator) / sum(denominator)`` (over all of
  them: its ``metrics.csv`` value, to rounding); a *row's* value is the mean over its seeds of its runs'
  values, as in the tables' cells (a seed whose value is undefined is left out).
- ``cell_interval``: the 95 % interval of a row's value, by ``scipy.stats.bootstrap`` resampling the
  *episodes within each seed* independently (``paired=False`` over the seeds, one sample per seed),
  each resample's runs pooled as ratios of their summed parts. What is resampled is the evaluation
  scenarios; the seeds (the training runs) are not, so the interval does not include seed-to-seed
  variation: the std over seeds in the tables does.
- ``paired_difference``: row A minus ``factor`` x row B (factor 1: the plain difference), the mean over
  the seeds both have of ``value_A(seed) - factor * value_B(seed)`` over their *paired* episodes: those
  of that seed with the same evaluation episode seed in both runs (an episode of one run whose seed the
  other lacks is not used). Its interval resamples the pairs within each seed, the same pairs for A and
  B, so the scenario-to-scenario variation common to both rows cancels.

Settings: the percentile method (``method="percentile"``: defined for degenerate, e.g. constant, data,
where BCa is not), ``N_RESAMPLES`` resamples, ``CONFIDENCE`` two-sided, ``RANDOM_STATE`` fixed so that the
tables are reproducible. A resample in which a seed's ratio is undefined (its resampled denominators sum
to 0) leaves that seed out of that resample's mean; where no seed is left the interval is undefined.

No interval (NaN, with the reason) where the metric is not a ratio of per-episode parts (S-SW, A-SW:
Shapiro-Wilk W of the pooled samples; S-WD: a Wasserstein distance of pooled samples; resampling them
would need the tick logs: not bootstrapped here), where a run lacks usable ``episode_metrics.csv``, or
where a seed has fewer than 2 (paired) episodes (one episode cannot show how much the scenarios vary;
treating it as fixed would understate the uncertainty). A paired difference without an interval still
gets its value where it can: from the episodes, or for a metric without parts from the ``metrics.csv``
values of the seeds both rows have.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats

from forsim.metrics import Metric

from .runs import Run

CONFIDENCE = 0.95
N_RESAMPLES = 9999
RANDOM_STATE = 0


@dataclass(frozen=True)
class Estimate:
    """A statistic and its bootstrap interval (``low``, ``high``: NaN where there is none, ``reason`` says
    why). ``seeds``: the seeds it averages over; ``episodes``: the (paired) episodes behind it."""

    value: float
    low: float = math.nan
    high: float = math.nan
    seeds: int = 0
    episodes: int = 0
    reason: str = ""

    @property
    def has_interval(self) -> bool:
        return bool(np.isfinite(self.low) and np.isfinite(self.high))

    @property
    def excludes_zero(self) -> bool:
        """Whether the interval lies entirely above or entirely below 0."""
        return self.has_interval and (self.low > 0 or self.high < 0)


# --- the resampling --------------------------------------------------------------------------------


def _ratio(sums: np.ndarray, num: int, den: int) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sums[..., den] != 0, sums[..., num] / sums[..., den], np.nan)


def single_ratio(sums: np.ndarray) -> np.ndarray:
    """A run's value from its summed ``[..., (scaled numerator, denominator)]``."""
    return _ratio(sums, 0, 1)


def paired_ratio(factor: float) -> Callable[[np.ndarray], np.ndarray]:
    """Row A minus ``factor`` x row B from the summed ``[..., (num A, den A, num B, den B)]`` of a seed."""
    return lambda sums: _ratio(sums, 0, 1) - factor * _ratio(sums, 2, 3)


def _seed_mean(per_seed: list[np.ndarray]) -> np.ndarray:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all seeds undefined: NaN, as wanted
        return np.nanmean(np.stack(per_seed), axis=0)


def mean_over_seeds(groups: Sequence[np.ndarray], per_seed: Callable[[np.ndarray], np.ndarray]) -> Estimate:
    """The mean over seeds of ``per_seed(column sums of the seed's episodes)`` and its bootstrap interval.

    ``groups``: per seed a ``[episodes, k]`` array of per-episode columns (numerators with their scale
    applied, denominators); ``per_seed`` maps the sums ``[..., k]`` to the seed's value ``[...]``. The
    interval resamples the rows of each group (episodes, or pairs of episodes) independently per seed
    with ``scipy.stats.bootstrap`` (see the module docstring)."""
    groups = [np.asarray(g, dtype=np.float64) for g in groups]
    episodes = sum(len(g) for g in groups)
    if not groups:
        return Estimate(math.nan, reason="no seed")
    value = float(_seed_mean([per_seed(g.sum(axis=0)) for g in groups]))
    if min(len(g) for g in groups) < 2:
        return Estimate(value, seeds=len(groups), episodes=episodes,
                        reason="a seed has fewer than 2 episodes: no interval")

    def statistic(*indices: np.ndarray, axis: int = -1) -> np.ndarray:
        # Each sample is a seed's row indices; resampled, they pick the episodes whose parts are summed.
        return _seed_mean([per_seed(g[i.astype(np.intp)].sum(axis=-2)) for g, i in zip(groups, indices, strict=True)])

    with warnings.catch_warnings():
        # An undefined interval is reported through ``reason``, not scipy's warning.
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        res = stats.bootstrap(tuple(np.arange(len(g), dtype=np.float64) for g in groups), statistic, vectorized=True,
                              paired=False, n_resamples=N_RESAMPLES, confidence_level=CONFIDENCE,
                              method="percentile", random_state=RANDOM_STATE)
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    reason = "" if np.isfinite(low) and np.isfinite(high) else "some resample leaves every seed undefined"
    return Estimate(value, low, high, len(groups), episodes, reason)


# --- from runs -------------------------------------------------------------------------------------


def episode_parts(run: Run, metric: Metric) -> pd.DataFrame | None:
    """The run's per-episode ``(num, den)`` of ``metric`` (the numerator times its scale), indexed by the
    evaluation episode seed; None where the metric has no parts or the run has no episode data for it."""
    if metric.parts is None or run.episodes is None or not set(metric.part_columns) <= set(run.episodes.columns):
        return None
    num, den, scale = metric.part_columns
    frame = run.episodes
    return pd.DataFrame({"num": frame[num] * frame[scale], "den": frame[den]}).set_axis(frame.seed.to_numpy())


def _why_no_parts(runs: Sequence[Run], metric: Metric) -> str:
    if metric.parts is None:
        return f"{metric.key} is not a ratio of per-episode parts: not bootstrapped"
    lacking = [f"seed {r.seed}: {r.episodes_reason or f'episode_metrics.csv lacks the parts of {metric.key}'}"
               for r in runs if episode_parts(r, metric) is None]
    return f"no episode data ({'; '.join(lacking)})"


def _defined(runs: Mapping[int, Run], metric: str) -> dict[int, Run]:
    return {s: r for s, r in sorted(runs.items()) if np.isfinite(r.metrics.get(metric, math.nan))}


def cell_interval(runs: Mapping[int, Run], metric: Metric) -> Estimate:
    """A row's value (the mean over ``runs``' seeds: ``{seed: run}``, ok runs) of ``metric`` with its
    interval over the episodes within seeds; the seeds with an undefined value are left out, as in the
    cell. Without an interval the value is NaN and ``reason`` says why."""
    runs = _defined(runs, metric.key)
    parts = [episode_parts(r, metric) for r in runs.values()]
    if not runs or any(p is None for p in parts):
        return Estimate(math.nan, reason=_why_no_parts(list(runs.values()), metric) if runs else "no run")
    return mean_over_seeds([p.to_numpy() for p in parts], single_ratio)


def paired_difference(a: Mapping[int, Run], b: Mapping[int, Run], metric: Metric, factor: float = 1.0) -> Estimate:
    """Row A minus ``factor`` x row B (``{seed: run}`` each, ok runs) of ``metric``, paired by seed and
    evaluation episode seed, with its interval (see the module docstring)."""
    a, b = _defined(a, metric.key), _defined(b, metric.key)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return Estimate(math.nan, reason="no seed with a value in both rows")
    pa = [episode_parts(a[s], metric) for s in seeds]
    pb = [episode_parts(b[s], metric) for s in seeds]
    if any(p is None for p in pa + pb):
        value = float(np.mean([a[s].metrics[metric.key] - factor * b[s].metrics[metric.key] for s in seeds]))
        why = _why_no_parts([a[s] for s in seeds] + [b[s] for s in seeds], metric)
        return Estimate(value, seeds=len(seeds), reason=f"{why}; the value from metrics.csv")
    pairs = [x.add_suffix("_a").join(y.add_suffix("_b"), how="inner") for x, y in zip(pa, pb, strict=True)]
    pairs = [p for p in pairs if len(p)]
    if not pairs:
        return Estimate(math.nan, reason="no evaluation episode seed in common")
    return mean_over_seeds([p.to_numpy() for p in pairs], paired_ratio(factor))


def constant_episodes(runs: Sequence[Run], metric: Metric) -> bool:
    """Whether every episode of ``runs`` (ok runs, of any rows) has the same value of ``metric`` (its
    per-episode ratio ``scale * numerator / denominator``, the episodes where it is defined): a difference of
    rows then cannot show anything. False where a run lacks the episode parts or no episode defines it."""
    parts = [episode_parts(r, metric) for r in runs]
    if not parts or any(p is None for p in parts):
        return False
    frame = pd.concat(parts)
    values = (frame.num[frame.den != 0] / frame.den[frame.den != 0]).to_numpy()
    return len(values) > 0 and bool(np.all(values == values[0]))
