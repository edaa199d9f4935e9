"""The metrics of the paper's Tables I-III: each one's definition and ``REGISTRY``, the one list of them.

A ``Metric(key, direction, unit, decimals, group, fn, tables, parts, part_names)`` each; to add one, write
its function of a ``MetricContext`` (``forsim.metrics.context``: the log and its shared intermediates,
``ctx.vehicles``, ``ctx.cbv``, ``ctx.conflicts``, ...), add one ``Metric`` entry to ``REGISTRY`` and put its
thresholds in ``conf/metrics/default.yaml`` (read with ``ctx.section("...")``). Its function is one of:

- a *ratio metric* (CPK, RP, 2D-TTC, ACT, ORR, UC, R, BR) declares its ``parts`` alone: its per-episode
  numerator and denominator and its scale (``Parts``). Its value over any set of episodes is
  ``scale * sum(numerator) / sum(denominator)``: over all of the run's episodes that is the run's value,
  over one episode that episode's, and the tables resample episodes through these parts
  (``forsim.tables.stats``). It is undefined where the denominator sums to 0, or where the log lacks what
  the metric needs (``Parts.lacks``: e.g. RP without a CBV tick), with the reason the parts give.
- a *statistic* (S-SW, S-WD, A-SW) has a value function ``fn`` (``raise Undefined(reason)`` where the log
  does not define it). The three distribution statistics have per-episode values but no parts and are
  *not bootstrapped*: S-SW and A-SW (Shapiro-Wilk W of the pooled, subsampled CBV samples) and S-WD (a
  Wasserstein distance between pooled samples) are not functions of per-episode sums; resampling them
  would mean recomputing them from the tick logs of the resampled episodes, which the tables do not read.

Definitions (a *CBV tick* is a row whose role is ``cbv``; a vehicle may be a CBV for part of an
episode only, so everything is per tick):

- **S-SW** (up): Shapiro-Wilk W (``scipy.stats.shapiro``) of the CBV speed samples of the whole run,
  a fixed-seed subsample of at most ``kinematic.max_samples``.
- **S-WD** (down): ``scipy.stats.wasserstein_distance`` [m/s] between the CBV speeds and the speeds of
  the background (IDM/MOBIL: "human-like") vehicles in the episodes that have CBV ticks.
- **A-SW** (up): Shapiro-Wilk W of the CBV longitudinal accelerations (``dv/dt``), subsampled likewise.
- **CPK** (down): CBV collisions per ``interaction.per_distance`` (1000: per km) of CBV distance. A
  collision is a vehicle whose ``crashed`` flag first turns true at a tick where it is, or at the tick
  before was, a CBV (counted once per vehicle and episode). CBV distance: the path length between
  consecutive ticks at which the same vehicle is a CBV.
- **RP** (up): route progress, the CBV distance [m] of an episode (its CBVs summed), averaged over the
  run's episodes.
- **2D-TTC** (up): per tick with AV speed >= ``interaction.min_av_speed``, the minimum over the agents
  within ``interaction.radius`` of the AV of the 2D time to collision (``geometry.ttc_2d``). Ticks whose
  minimum is >= ``interaction.max_value`` (or without any conflict) are dropped; the mean of the others
  is reported.
- **ACT** (up): the same per tick over the anticipated collision time (``geometry.act``).
- **ORR** (down): % of CBV ticks off the road (``on_road`` false: highway-env's ``Vehicle.on_road``).
- **UC** (down): % of CBV ticks outside the comfort bounds: longitudinal acceleration outside
  (``comfort.lon_acc_min``, ``comfort.lon_acc_max``), ``|lateral acceleration|`` > ``lat_acc_max`` or
  ``|jerk|`` > ``jerk_max``; lon acc ``dv/dt``, lat acc ``v dyaw/dt`` (``v`` averaged over the step), jerk
  the norm of the derivative of the body-frame ``(lon, lat)`` acceleration. Derivatives are backward
  differences over consecutive ticks of the same vehicle (its earlier ticks count whatever its role);
  only ticks where all three are defined count.
- **BR** (down): % of episodes in which the AV got blocked: ``blocked.speed`` > AV speed over a run of
  consecutive ticks lasting at least ``blocked.duration`` (ticks x dt), the AV not crashed and not within
  ``blocked.road_end_margin`` of ``blocked.road_end_x`` (null: the road does not end in an episode).
- **R** (up) [1/step]: the run's reward (``cfg.reward``: the model the forward simulation optimises,
  ``forsim.reward``) per CBV decision step: the log's ``reward`` entries (one per CBV slot and decision
  step, summed over the step's frames; see ``forsim.evaluate``), averaged. "Did fine-tuning raise the
  reward it optimises".

Parts of the ratio metrics: CPK collisions and CBV distance [m] (scale ``per_distance``); RP the CBV
distance [m] and 1 per episode; 2D-TTC / ACT the sum [s] and number of the kept conflict ticks; ORR
off-road and all CBV ticks, UC uncomfortable and judged CBV ticks, BR 1 if blocked and 1 per episode
(scale 100: percentages); R the summed reward and the number of CBV decision steps.

A metric is undefined (NaN, with the reason) where there is no CBV tick, no CBV distance, fewer than 3
samples or constant samples for W, no conflict tick for TTC/ACT, no CBV decision step or no ``reward``
column for R, no AV tick for BR.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats

from .context import NO_CBV, MetricContext, Undefined, warn_undefined

# --- the registry's types -------------------------------------------------------------------------


@dataclass(frozen=True)
class Parts:
    """A ratio metric's per-episode parts, both Series indexed by episode: its value over a set of
    episodes is ``scale * numerator.sum() / denominator.sum()``. ``undefined``: why that value is
    undefined where the denominator sums to 0. ``lacks``: why the log does not define the metric
    whatever the sums (e.g. no CBV tick for RP, whose denominator counts episodes), None where it does."""

    numerator: pd.Series
    denominator: pd.Series
    scale: float = 1.0
    undefined: str = "the denominator sums to 0"
    lacks: str | None = None

    def ratio(self) -> float:
        """``scale * sum(numerator) / sum(denominator)`` over all the episodes, the sums in float64;
        raises ``Undefined`` (``lacks``, else ``undefined``) where the log does not define it."""
        if self.lacks is not None:
            raise Undefined(self.lacks)
        denominator = float(self.denominator.to_numpy(np.float64).sum())
        if denominator == 0.0:
            raise Undefined(self.undefined)
        return self.scale * float(self.numerator.to_numpy(np.float64).sum()) / denominator


@dataclass(frozen=True)
class Metric:
    """One metric of the registry.

    key: its ``metrics.csv`` column and table header. direction: ``"up"`` (higher is better) or
    ``"down"``, the paper's arrow. unit: of its value (``""``: none). decimals: printed in the tables.
    group: the header group of its column (Kinematic, Interaction, ...), or ``{table: group}`` where
    the tables group it differently. tables: ``{table: column}``, the tables that show it and its column
    there (columns are sorted by this number; unique per table). Exactly one of:

    - fn: ``fn(ctx: MetricContext) -> float`` computes a statistic (raises ``Undefined``);
    - parts: ``parts(ctx) -> Parts`` declares a ratio metric, its per-episode numerator and denominator
      (never raises: an episode that does not define it has a zero denominator), so that its value over
      any set of episodes is the ratio of their summed parts (``Parts.ratio``) and the tables can
      resample episodes. part_names: the ``episode_metrics.csv`` column suffixes of numerator and
      denominator."""

    key: str
    direction: str
    unit: str
    decimals: int
    group: str | Mapping[str, str]
    fn: Callable[[MetricContext], float] | None = None
    tables: Mapping[str, int] = field(default_factory=dict)
    parts: Callable[[MetricContext], Parts] | None = None
    part_names: tuple[str, str] = ("numerator", "denominator")

    def __post_init__(self):
        if self.direction not in ("up", "down"):
            raise ValueError(f"metric {self.key}: direction must be 'up' or 'down', not {self.direction!r}")
        if not isinstance(self.group, str) and set(self.tables) - set(self.group):
            raise ValueError(f"metric {self.key}: no group for table(s) {sorted(set(self.tables) - set(self.group))}")
        if (self.fn is None) == (self.parts is None):
            raise ValueError(f"metric {self.key}: give either fn (a statistic) or parts (a ratio metric)")

    def value(self, ctx: MetricContext) -> float:
        """Its value over ``ctx``'s log: ``fn(ctx)``, or the ratio of its summed parts; raises ``Undefined``."""
        return float(self.fn(ctx)) if self.parts is None else self.parts(ctx).ratio()

    @property
    def arrow(self) -> str:
        return "↑" if self.direction == "up" else "↓"

    def group_in(self, table: str) -> str:
        """The header group of its column in ``table``."""
        return self.group if isinstance(self.group, str) else self.group[table]

    @property
    def part_columns(self) -> tuple[str, ...]:
        """Its parts' columns in ``episode_metrics.csv``: numerator, denominator, scale (none if it
        has no parts)."""
        if self.parts is None:
            return ()
        return (*(f"{self.key}.{name}" for name in self.part_names), f"{self.key}.scale")


# --- kinematic: the distribution statistics -------------------------------------------------------


def _shapiro(samples: np.ndarray, max_samples: int, seed: int) -> float:
    x = np.asarray(samples, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) < 3:
        raise Undefined(f"{len(x)} samples (Shapiro-Wilk needs at least 3)")
    if len(x) > max_samples:
        x = np.random.default_rng(seed).choice(x, size=max_samples, replace=False)
    if np.ptp(x) <= 0.0:
        raise Undefined("all samples are equal")
    return float(stats.shapiro(x).statistic)


def shapiro_w(samples: np.ndarray, max_samples: int, seed: int, metric: str = "W") -> float:
    """Shapiro-Wilk W of ``samples`` (finite values), a ``default_rng(seed)`` subsample without
    replacement of ``max_samples`` when there are more; NaN (with a warning) for < 3 or constant samples."""
    try:
        return _shapiro(samples, max_samples, seed)
    except Undefined as why:
        return warn_undefined(metric, str(why))


def speed_normality(ctx: MetricContext) -> float:
    """S-SW: Shapiro-Wilk W of the CBV speeds."""
    return _shapiro(ctx.cbv.speed.to_numpy(), *ctx.subsample)


def speed_distance(ctx: MetricContext) -> float:
    """S-WD [m/s]: Wasserstein distance between the CBV speeds and the background speeds of their episodes."""
    cbv, df = ctx.cbv, ctx.vehicles
    background = df.speed[(df.role == "background") & df.episode.isin(cbv.episode.unique())]
    if not len(background):
        raise Undefined("no background vehicle in the CBVs' episodes")
    return float(stats.wasserstein_distance(cbv.speed, background))


def acceleration_normality(ctx: MetricContext) -> float:
    """A-SW: Shapiro-Wilk W of the CBV longitudinal accelerations."""
    return _shapiro(ctx.cbv.lon_acc.to_numpy(), *ctx.subsample)


# --- the ratio metrics ----------------------------------------------------------------------------


def _cbv_collisions(ctx: MetricContext) -> pd.Series:
    """The episode of each collision CPK counts (one row per vehicle and episode)."""
    df = ctx.vehicles
    first_crash = df[df.crashed.astype(bool)].groupby(["episode", "agent_id"]).head(1)
    return first_crash.episode[(first_crash.role == "cbv") | first_crash.prev_cbv]


def collision_parts(ctx: MetricContext) -> Parts:
    """CPK [1/km]: CBV collisions per ``interaction.per_distance`` metres of CBV distance. Per episode:
    collisions, CBV distance [m]; scale ``interaction.per_distance``."""
    collisions = _cbv_collisions(ctx)
    return Parts(ctx.count_per_episode(collisions.index, collisions), ctx.per_episode(ctx.cbv_step),
                 float(ctx.section("interaction")["per_distance"]), "the CBVs travelled no distance", ctx.lacks_cbv)


def route_progress_parts(ctx: MetricContext) -> Parts:
    """RP [m]: CBV distance per episode, averaged over the episodes. Per episode: CBV distance [m], 1."""
    return Parts(ctx.per_episode(ctx.cbv_step), pd.Series(1.0, index=ctx.episodes), lacks=ctx.lacks_cbv)


def _conflict_parts(ctx: MetricContext, column: str) -> Parts:
    """2D-TTC / ACT per episode: the sum [s] of the judged ticks' minima of ``column`` (``ttc`` or
    ``act``) below ``interaction.max_value``, their number of ticks."""
    inter = ctx.section("interaction")
    values = ctx.conflicts[column]
    kept = values[values < float(inter["max_value"])]
    episode = kept.index.get_level_values("episode")
    return Parts(ctx.per_episode(kept, episode), ctx.count_per_episode(kept.index, episode),
                 undefined=f"no tick with AV speed >= {inter['min_av_speed']} m/s and a value < {inter['max_value']} s")


def time_to_collision_parts(ctx: MetricContext) -> Parts:
    """2D-TTC [s]: the mean over the conflict ticks of the minimum 2D time to collision."""
    return _conflict_parts(ctx, "ttc")


def anticipated_collision_time_parts(ctx: MetricContext) -> Parts:
    """ACT [s]: the mean over the conflict ticks of the minimum anticipated collision time."""
    return _conflict_parts(ctx, "act")


def _share_parts(ctx: MetricContext, flags: pd.Series, undefined: str = NO_CBV) -> Parts:
    """A percentage of CBV ticks per episode: the ticks ``flags`` marks (bool, rows of ``vehicles``), the
    ticks judged (``flags``' rows); scale 100. ``undefined``: why where the log has CBV ticks but none is
    judged (default: every CBV tick is)."""
    return Parts(ctx.per_episode(flags.astype(np.float64)), ctx.count_per_episode(flags.index), 100.0, undefined,
                 ctx.lacks_cbv)


def off_road_parts(ctx: MetricContext) -> Parts:
    """ORR [%]: CBV ticks off the road. Per episode: CBV ticks off the road, CBV ticks; scale 100."""
    return _share_parts(ctx, ~ctx.cbv_ticks.on_road.astype(bool))


def _uncomfortable(ctx: MetricContext) -> pd.Series:
    """Per judged CBV tick (accelerations and jerk defined): outside the comfort bounds."""
    comfort = ctx.section("comfort")
    judged = ctx.cbv_ticks.dropna(subset=["lon_acc", "lat_acc", "jerk"])
    return ((judged.lon_acc < float(comfort["lon_acc_min"])) | (judged.lon_acc > float(comfort["lon_acc_max"]))
            | (judged.lat_acc.abs() > float(comfort["lat_acc_max"]))
            | (judged.jerk.abs() > float(comfort["jerk_max"])))


def uncomfortable_parts(ctx: MetricContext) -> Parts:
    """UC [%]: CBV ticks outside the comfort bounds (those with accelerations and jerk defined). Per
    episode: uncomfortable CBV ticks, judged CBV ticks; scale 100."""
    return _share_parts(ctx, _uncomfortable(ctx),
                        "no CBV tick with two earlier consecutive ticks (accelerations and jerk unknown)")


def blocked_parts(ctx: MetricContext) -> Parts:
    """BR [%]: episodes in which the AV got blocked. Per episode: 1 if the AV got blocked, 1; scale 100."""
    blocked = ctx.blocked.astype(np.float64)
    return Parts(blocked.reindex(ctx.episodes, fill_value=0.0), pd.Series(1.0, index=ctx.episodes), 100.0,
                 lacks="no AV tick in the log" if blocked.empty else None)


def reward_parts(ctx: MetricContext) -> Parts:
    """R [1/step]: the run's reward (``cfg.reward``) per CBV decision step, averaged over them: the log's
    ``reward`` entries (one per CBV and decision step; NaN rows are none). Per episode: summed reward,
    CBV decision steps."""
    recorded = "reward" in ctx.vehicles.columns
    rewards = ctx.vehicles.reward.dropna() if recorded else pd.Series(dtype=np.float64)
    return Parts(ctx.per_episode(rewards), ctx.count_per_episode(rewards.index),
                 undefined="no CBV decision step in the log",
                 lacks=None if recorded else "the log has no reward column (written before forsim recorded rewards)")


# --- the registry ---------------------------------------------------------------------------------

# Tables II and III group some metrics differently from Table I, and order their columns differently.
REGISTRY: list[Metric] = [
    Metric("S-SW", "up", "", 3, "Kinematic", speed_normality, {"I": 1}),  # W is near 1: 3 decimals
    Metric("S-WD", "down", "m/s", 2, "Kinematic", speed_distance, {"I": 2}),
    Metric("A-SW", "up", "", 3, "Kinematic", acceleration_normality, {"I": 3}),
    Metric("CPK", "down", "1/km", 2, {"I": "Interaction", "II": "Infraction", "III": "Infraction"},
           tables={"I": 4, "II": 4, "III": 4}, parts=collision_parts, part_names=("collisions", "distance_m")),
    Metric("RP", "up", "m", 2, {"I": "Interaction", "II": "Efficiency", "III": "Efficiency"},
           tables={"I": 5, "II": 2, "III": 2}, parts=route_progress_parts, part_names=("distance_m", "episodes")),
    Metric("2D-TTC", "up", "s", 2, "Interaction", tables={"I": 6}, parts=time_to_collision_parts,
           part_names=("sum_s", "ticks")),
    Metric("ACT", "up", "s", 2, "Interaction", tables={"I": 7}, parts=anticipated_collision_time_parts,
           part_names=("sum_s", "ticks")),
    Metric("ORR", "down", "%", 2, {"I": "Map", "II": "Infraction", "III": "Infraction"},
           tables={"I": 8, "II": 3, "III": 3}, parts=off_road_parts, part_names=("off_road_ticks", "cbv_ticks")),
    Metric("UC", "down", "%", 2, "Comfort", tables={"I": 9}, parts=uncomfortable_parts,
           part_names=("uncomfortable_ticks", "judged_ticks")),
    Metric("R", "up", "1/step", 2, "Reward", tables={"I": 10}, parts=reward_parts, part_names=("reward", "cbv_steps")),
    Metric("BR", "down", "%", 2, "Efficiency", tables={"II": 1, "III": 1}, parts=blocked_parts,
           part_names=("blocked_episodes", "episodes")),
]


def metric_keys() -> tuple[str, ...]:
    """The metrics' keys in registry order: ``compute_metrics``'s keys and ``metrics.csv``'s columns."""
    return tuple(m.key for m in REGISTRY)


def get_metric(key: str) -> Metric:
    for m in REGISTRY:
        if m.key == key:
            return m
    raise KeyError(f"unknown metric {key!r}: expected one of {', '.join(metric_keys())}")


def table_metrics(table: str) -> tuple[Metric, ...]:
    """The metrics ``table`` shows, in its column order."""
    shown = sorted((m for m in REGISTRY if table in m.tables), key=lambda m: m.tables[table])
    columns = [m.tables[table] for m in shown]
    if len(set(columns)) != len(columns):
        raise ValueError(f"Table {table}: two metrics share a column: "
                         + ", ".join(f"{m.key}={m.tables[table]}" for m in shown))
    return tuple(shown)
