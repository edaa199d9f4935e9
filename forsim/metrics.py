"""Evaluation metrics of the paper's Tables I-III over a per-tick evaluation log.

``compute_metrics(log, cfg.metrics)`` takes the log ``forsim.evaluate`` writes (``eval_log.csv.gz``:
10 Hz, one row per agent present in the Scene per frame, columns ``episode, seed, tick, time,
agent_id, role, cbv_slot, x, y, yaw, speed, length, width, acc, steer, on_road, crashed, reward``) and
returns one float per metric of ``REGISTRY``, in its order (``metric_keys()``: Table I's order, then
BR). Every threshold is in ``conf/metrics/default.yaml``.

``REGISTRY`` is the one list of metrics: a ``Metric(key, direction, unit, decimals, group, fn, tables,
parts, part_names)`` each. ``compute_metrics``, the columns of ``metrics.csv``
(``forsim.evaluate.write_metrics``) and of ``episode_metrics.csv`` (``episode_metrics``), the columns,
arrows, decimals and header groups of the tables (``forsim.tables``) and the bar charts
(``forsim.viz.plot_metric_bars``) all come from it. To add a metric: write its function of a
``MetricContext`` (the log and its shared intermediates, each computed once: ``ctx.vehicles``,
``ctx.cbv``, ``ctx.conflicts``, ...; ``raise Undefined(reason)`` where the log does not define it),
for a ratio its per-episode ``Parts``, add one ``Metric`` entry below, and put its thresholds in
``conf/metrics/default.yaml`` (read with ``ctx.section("...")``).

Per episode (``episode_metrics``, ``episode_metrics.csv``): one row per evaluation episode with its
index, its highway-env seed and every metric computed on that episode's ticks alone. A *ratio metric*
(CPK, RP, 2D-TTC, ACT, ORR, UC, R, BR) also declares ``parts``: its per-episode numerator and
denominator (columns ``<key>.<part_names>``) and scale (``<key>.scale``), so that its value over any set
of episodes is ``scale * sum(numerator) / sum(denominator)``; over all of the run's episodes that is
``compute_metrics``'s value (to rounding: the run value keeps its own, older, order of summation). The
tables resample episodes through these parts (``forsim.tables.stats``). The three distribution
statistics have per-episode values but no parts and are *not bootstrapped*: S-SW and A-SW (Shapiro-Wilk
W of the pooled, subsampled CBV samples) and S-WD (a Wasserstein distance between pooled samples) are
not functions of per-episode sums; resampling them would mean recomputing them from the tick logs of
the resampled episodes, which the tables do not read.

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
  within ``interaction.radius`` of the AV of the 2D time to collision: the first time the two oriented
  boxes touch when both keep their velocity (speed along the heading), 0 if they already overlap
  (Guo et al. 2023). Ticks whose minimum is >= ``interaction.max_value`` (or without any conflict) are
  dropped; the mean of the others is reported.
- **ACT** (up): the same per tick over the anticipated collision time (Venthuruthiyil & Chunchu 2022):
  the shortest distance between the two boxes over its closing rate (minus its time derivative under
  the constant velocities), where that rate is positive; 0 for overlapping boxes.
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
  reward it optimises". Parts: the summed reward, the number of CBV decision steps.

Parts of the other ratio metrics: CPK collisions and CBV distance [m] (scale ``per_distance``); RP the
CBV distance [m] and 1 per episode; 2D-TTC / ACT the sum [s] and number of the kept conflict ticks; ORR
off-road and all CBV ticks, UC uncomfortable and judged CBV ticks, BR 1 if blocked and 1 per episode
(scale 100: percentages).

A metric that is undefined (no CBV tick, no CBV distance, fewer than 3 samples or constant samples for
W, no conflict tick for TTC/ACT, no CBV decision step or no ``reward`` column for R) is NaN and a
warning says why (per episode: NaN, logged at debug level). The box geometry (``ttc_2d``,
``box_distance``, ``act``) is batched numpy over any leading dims, boxes ``[..., 5]`` =
``(x, y, yaw, length, width)`` as in ``forsim.sim.collision``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
import pandas as pd
import torch
from omegaconf import OmegaConf
from scipy import stats

from forsim.rows import IDENTITY
from forsim.sim.collision import boxes_intersect

log = logging.getLogger(__name__)

_EPS = 1e-9


def load_metrics_config(*overrides: str) -> dict:
    """The composed ``cfg.metrics`` of the default run (plus ``overrides``) as a plain dict."""
    from forsim.config import compose, to_plain

    return to_plain(compose(list(overrides)).metrics)


def _get(cfg: Any, key: str) -> Any:
    node = cfg
    for part in key.split("."):
        node = node[part]
    return node


def _undefined(metric: str, reason: str) -> float:
    log.warning("metric %s is undefined (NaN): %s", metric, reason)
    return math.nan


# --- the registry's types -------------------------------------------------------------------------


class Undefined(Exception):
    """Raised by a metric function where the log does not define the metric: its value is NaN and the
    message (why) is logged."""


@dataclass(frozen=True)
class Metric:
    """One metric of the registry.

    key: its ``metrics.csv`` column and table header. direction: ``"up"`` (higher is better) or
    ``"down"``, the paper's arrow. unit: of its value (``""``: none). decimals: printed in the tables.
    group: the header group of its column (Kinematic, Interaction, ...), or ``{table: group}`` where
    the tables group it differently. fn: ``fn(ctx: MetricContext) -> float`` computes it (raises
    ``Undefined``). tables: ``{table: column}``, the tables that show it and its column there
    (columns are sorted by this number; unique per table). parts: for a ratio metric,
    ``parts(ctx) -> Parts``, its per-episode numerator and denominator (never raises: an episode
    that does not define it has a zero denominator), so that its value over any set of episodes is
    the ratio of their summed parts and the tables can resample episodes; None for the others.
    part_names: the ``episode_metrics.csv`` column suffixes of numerator and denominator."""

    key: str
    direction: str
    unit: str
    decimals: int
    group: str | Mapping[str, str]
    fn: Callable[[MetricContext], float]
    tables: Mapping[str, int] = field(default_factory=dict)
    parts: Callable[[MetricContext], Parts] | None = None
    part_names: tuple[str, str] = ("numerator", "denominator")

    def __post_init__(self):
        if self.direction not in ("up", "down"):
            raise ValueError(f"metric {self.key}: direction must be 'up' or 'down', not {self.direction!r}")
        if not isinstance(self.group, str) and set(self.tables) - set(self.group):
            raise ValueError(f"metric {self.key}: no group for table(s) {sorted(set(self.tables) - set(self.group))}")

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


@dataclass(frozen=True)
class Parts:
    """A ratio metric's per-episode parts, both Series indexed by episode: its value over a set of
    episodes is ``scale * numerator.sum() / denominator.sum()`` (NaN where the denominator sums to 0)."""

    numerator: pd.Series
    denominator: pd.Series
    scale: float = 1.0


# --- box geometry (numpy, batched) ----------------------------------------------------------------


def _frames(boxes: np.ndarray):
    yaw = boxes[..., 2]
    e = np.stack([np.cos(yaw), np.sin(yaw)], -1)  # longitudinal axis
    n = np.stack([-np.sin(yaw), np.cos(yaw)], -1)  # lateral axis
    return e, n, 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """``[..., 5]`` boxes -> ``[..., 4, 2]`` corners in order (front-left, rear-left, rear-right,
    front-right), so corner k to corner k+1 (mod 4) is an edge."""
    e, n, hl, hw = _frames(boxes)
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    return (boxes[..., None, :2] + (sl[:, None] * hl[..., None, None]) * e[..., None, :]
            + (sw[:, None] * hw[..., None, None]) * n[..., None, :])


def velocity(yaw: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """``[..., 2]`` world-frame velocity: the speed along the heading."""
    return np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)


def ttc_2d(a: np.ndarray, b: np.ndarray, va: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """2D time to collision of oriented boxes moving at constant velocity (headings kept).

    ``a, b [..., 5]`` boxes, ``va, vb [..., 2]`` velocities (broadcast). The Minkowski sum of two
    rectangles is bounded by the slabs of their four edge normals, so the boxes touch exactly when
    the relative position is inside all four slabs: each slab gives an interval of times, their
    intersection's start is the TTC. Returns ``[...]`` seconds: 0 if they overlap now (touching
    counts, as in ``boxes_intersect``), ``inf`` if they never touch in the future.
    """
    ea, na, hla, hwa = _frames(a)
    eb, nb, hlb, hwb = _frames(b)
    axes = np.stack(np.broadcast_arrays(ea, na, eb, nb), -2)  # [..., 4, 2]

    def extent(u, hl, hw):  # half-extent of a box with axes u (its e, n) along the 4 axes
        return hl[..., None] * np.abs((axes * u[0][..., None, :]).sum(-1)) + \
            hw[..., None] * np.abs((axes * u[1][..., None, :]).sum(-1))

    h = extent((ea, na), hla, hwa) + extent((eb, nb), hlb, hwb)
    p = (axes * (b[..., None, :2] - a[..., None, :2])).sum(-1)
    q = (axes * (vb - va)[..., None, :]).sum(-1)
    still = np.abs(q) < _EPS
    inside = np.abs(p) <= h
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - p) / q, (h - p) / q
    lo = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    enter, leave = lo.max(-1), hi.min(-1)
    return np.where((enter <= leave) & (leave >= 0.0), np.maximum(enter, 0.0), np.inf)


def _point_segment(p: np.ndarray, s: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Closest point to ``p`` on segments ``s -> e`` (all ``[..., 2]``, broadcast)."""
    d = e - s
    t = np.clip(((p - s) * d).sum(-1) / np.maximum((d * d).sum(-1), _EPS), 0.0, 1.0)
    return s + t[..., None] * d


def box_distance(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distance between oriented boxes ``a, b [..., 5]`` and the unit vector from the closest
    point of ``a`` to that of ``b``. For disjoint convex polygons the closest pair involves a vertex of
    one of them: the minimum over the 32 vertex-edge pairs. Overlapping boxes give 0 (normal 0).
    Returns ``distance [...]``, ``normal [..., 2]``."""
    a, b = np.broadcast_arrays(a, b)
    ca, cb = box_corners(a), box_corners(b)  # [..., 4, 2]
    na, nb = np.roll(ca, -1, axis=-2), np.roll(cb, -1, axis=-2)
    # vertices of a against edges of b: vector from the vertex (on a) to the closest point (on b)
    on_b = _point_segment(ca[..., :, None, :], cb[..., None, :, :], nb[..., None, :, :])
    v1 = (on_b - ca[..., :, None, :]).reshape(*a.shape[:-1], 16, 2)
    on_a = _point_segment(cb[..., :, None, :], ca[..., None, :, :], na[..., None, :, :])
    v2 = (cb[..., :, None, :] - on_a).reshape(*a.shape[:-1], 16, 2)
    vec = np.concatenate([v1, v2], -2)
    dist = np.linalg.norm(vec, axis=-1)
    k = dist.argmin(-1)
    best = np.take_along_axis(dist, k[..., None], -1)[..., 0]
    normal = np.take_along_axis(vec, k[..., None, None], -2)[..., 0, :] / np.maximum(best, _EPS)[..., None]
    overlap = boxes_intersect(torch.from_numpy(np.array(a, dtype=np.float64)),
                              torch.from_numpy(np.array(b, dtype=np.float64))).numpy()
    best = np.where(overlap, 0.0, best)
    normal = np.where(overlap[..., None], 0.0, normal)
    return best, normal


def act(a: np.ndarray, b: np.ndarray, va: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """Anticipated collision time ``[...]`` [s]: box-to-box distance over its closing rate
    ``-d(distance)/dt = -normal . (vb - va)`` under constant velocities (pure translation); ``inf``
    where the boxes are not closing in, 0 where they overlap."""
    dist, normal = box_distance(a, b)
    closing = -(normal * (vb - va)).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(closing > _EPS, dist / closing, np.inf)
    return np.where(dist <= 0.0, 0.0, value)


# --- per-vehicle kinematics -----------------------------------------------------------------------


def _dt(log_df: pd.DataFrame) -> float:
    ticked = log_df[log_df.tick > 0]
    return float(np.median(ticked.time / ticked.tick)) if len(ticked) else 0.1


def vehicle_kinematics(log_df: pd.DataFrame) -> pd.DataFrame:
    """The log sorted by (episode, agent_id, tick) with per-row backward differences over consecutive
    ticks of the same vehicle (NaN where the tick before is missing): ``step`` [m] path length since
    the tick before, ``lon_acc`` [m/s^2], ``lat_acc`` [m/s^2], ``jerk`` [m/s^3] (norm of the derivative
    of ``(lon_acc, lat_acc)``) and ``prev_cbv`` (the vehicle was a CBV at the tick before)."""
    df = log_df.sort_values(["episode", "agent_id", "tick"], kind="stable").reset_index(drop=True)
    g = df.groupby(["episode", "agent_id"], sort=False)
    prev = g[["tick", "time", "x", "y", "yaw", "speed", "role"]].shift(1)
    consecutive = (df.tick - prev.tick) == 1
    step_dt = (df.time - prev.time).where(consecutive)
    df["step"] = np.hypot(df.x - prev.x, df.y - prev.y).where(consecutive)
    df["lon_acc"] = (df.speed - prev.speed) / step_dt
    dyaw = np.remainder(df.yaw - prev.yaw + np.pi, 2 * np.pi) - np.pi
    df["lat_acc"] = 0.5 * (df.speed + prev.speed) * dyaw / step_dt
    acc_prev = df.groupby(["episode", "agent_id"], sort=False)[["lon_acc", "lat_acc"]].shift(1)
    df["jerk"] = np.hypot(df.lon_acc - acc_prev.lon_acc, df.lat_acc - acc_prev.lat_acc) / step_dt
    df["prev_cbv"] = consecutive & (prev.role == "cbv")
    return df


def _conflict_times(df: pd.DataFrame, c: Mapping) -> pd.DataFrame:
    """Per tick with AV speed >= min_av_speed and at least one nearby agent: the minimum 2D-TTC and ACT
    [s] over the agents within ``radius`` of the AV (``inf`` where none is in conflict); columns
    ``ttc, act``, index ``(episode, tick)``."""
    cols = ["episode", "tick", "agent_id", "x", "y", "yaw", "speed", "length", "width"]
    av = df.loc[(df.role == "av") & (df.speed >= float(c["min_av_speed"])), cols]
    others = df.loc[df.role != "av", cols]
    pairs = av.merge(others, on=["episode", "tick"], suffixes=("_a", "_b"))
    pairs = pairs[np.hypot(pairs.x_b - pairs.x_a, pairs.y_b - pairs.y_a) <= float(c["radius"])]
    if pairs.empty:
        index = pd.MultiIndex.from_arrays([[], []], names=["episode", "tick"])
        return pd.DataFrame({"ttc": np.empty(0), "act": np.empty(0)}, index=index)
    box = ["x", "y", "yaw", "length", "width"]
    a = pairs[[f"{k}_a" for k in box]].to_numpy(np.float64)
    b = pairs[[f"{k}_b" for k in box]].to_numpy(np.float64)
    va = velocity(a[:, 2], pairs.speed_a.to_numpy(np.float64))
    vb = velocity(b[:, 2], pairs.speed_b.to_numpy(np.float64))
    per_tick = pairs[["episode", "tick"]].assign(ttc=ttc_2d(a, b, va, vb), act=act(a, b, va, vb))
    return per_tick.groupby(["episode", "tick"]).min()


def _blocked(av: pd.DataFrame, c: Mapping, dt: float) -> bool:
    """Whether one episode's AV rows (sorted by tick) contain a blocked run (see the module docstring)."""
    slow = (av.speed < float(c["speed"])) & ~av.crashed.astype(bool)
    if c.get("road_end_x") is not None:
        slow &= av.x < float(c["road_end_x"]) - float(c["road_end_margin"])
    breaks = (~slow) | (av.tick.diff() != 1)
    run_id = breaks.cumsum()
    runs = slow.groupby(run_id).sum()
    return bool(len(runs)) and float(runs.max()) * dt >= float(c["duration"]) - 1e-9


# --- shared intermediates -------------------------------------------------------------------------


class MetricContext:
    """One run's evaluation log and what several metrics need of it, each computed on first use and
    then shared. ``cfg``: ``cfg.metrics`` (a DictConfig or dict)."""

    def __init__(self, log_df: pd.DataFrame, cfg: Any):
        self.log = log_df
        self.cfg = cfg

    def section(self, key: str) -> Any:
        """The thresholds under ``key`` of ``cfg.metrics`` (e.g. ``"comfort"``)."""
        return _get(self.cfg, key)

    def of_episode(self, episode: int, rows: pd.DataFrame) -> MetricContext:
        """The context of one episode's ``rows`` of this log, its per-vehicle kinematics and conflict times cut
        from this context's (both are computed episode by episode, so the cut is what ``rows`` alone give; tested).
        ``episode_metrics`` of a 200-episode log takes a third less time with the cut than without."""
        sub = MetricContext(rows, self.cfg)
        at = self._episode_rows.get(episode, np.empty(0, dtype=np.int64))
        sub.__dict__["vehicles"] = self.vehicles.iloc[at].reset_index(drop=True)
        conflicts = self.conflicts
        sub.__dict__["conflicts"] = conflicts[conflicts.index.get_level_values("episode") == episode]
        return sub

    @cached_property
    def _episode_rows(self) -> dict:
        """Each episode's row positions in ``vehicles``."""
        return self.vehicles.groupby("episode", sort=False).indices

    @cached_property
    def dt(self) -> float:
        """[s] the log's tick period."""
        return _dt(self.log)

    @cached_property
    def vehicles(self) -> pd.DataFrame:
        """``vehicle_kinematics`` of the log: sorted per vehicle, with its backward differences."""
        return vehicle_kinematics(self.log)

    @cached_property
    def is_cbv(self) -> pd.Series:
        return self.vehicles.role == "cbv"

    @cached_property
    def _cbv(self) -> pd.DataFrame:
        return self.vehicles[self.is_cbv]

    def _require_cbv(self) -> None:
        if self._cbv.empty:
            raise Undefined("no CBV tick in the log")

    @property
    def cbv(self) -> pd.DataFrame:
        """The CBV ticks of ``vehicles``; raises ``Undefined`` when there is none."""
        self._require_cbv()
        return self._cbv

    @cached_property
    def episodes(self) -> np.ndarray:
        return self.vehicles.episode.unique()

    @cached_property
    def _cbv_step(self) -> pd.Series:
        df = self.vehicles
        return df.step.where(self.is_cbv & df.prev_cbv, 0.0).fillna(0.0)

    @property
    def cbv_step(self) -> pd.Series:
        """[m] per row of ``vehicles``: the path length since the tick before where the vehicle is a CBV
        at both ticks, else 0; raises ``Undefined`` when there is no CBV tick."""
        self._require_cbv()
        return self._cbv_step

    @cached_property
    def conflicts(self) -> pd.DataFrame:
        """[s] per judged tick, the minimum 2D-TTC and ACT (``_conflict_times``: columns ``ttc, act``,
        index ``(episode, tick)``)."""
        return _conflict_times(self.vehicles, self.section("interaction"))

    @property
    def conflict_times(self) -> tuple[np.ndarray, np.ndarray]:
        """[s] per judged tick, the minimum 2D-TTC and ACT, as arrays."""
        return self.conflicts.ttc.to_numpy(), self.conflicts.act.to_numpy()

    def per_episode(self, values: pd.Series, episode: pd.Series | None = None) -> pd.Series:
        """``values`` summed per episode (``episode``: their episodes, default ``vehicles.episode``)
        over every episode of the log (0 where an episode has none), in their dtype (RP's mean of
        these sums is taken in it, as it always was)."""
        episode = self.vehicles.episode if episode is None else episode
        return values.groupby(episode).sum().reindex(self.episodes, fill_value=0)

    @cached_property
    def subsample(self) -> tuple[int, int]:
        """(max_samples, seed) of the Shapiro-Wilk subsample."""
        kin = self.section("kinematic")
        return int(kin["max_samples"]), int(kin["seed"])


# --- the metrics ----------------------------------------------------------------------------------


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
        return _undefined(metric, str(why))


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


def _cbv_collisions(ctx: MetricContext) -> pd.Series:
    """The episode of each collision CPK counts (one row per vehicle and episode)."""
    df = ctx.vehicles
    first_crash = df[df.crashed.astype(bool)].groupby(["episode", "agent_id"]).head(1)
    return first_crash.episode[(first_crash.role == "cbv") | first_crash.prev_cbv]


def collisions_per_km(ctx: MetricContext) -> float:
    """CPK [1/km]: CBV collisions per ``interaction.per_distance`` metres of CBV distance."""
    distance = float(ctx.cbv_step.sum())
    collisions = len(_cbv_collisions(ctx))
    if not distance > 0:
        raise Undefined("the CBVs travelled no distance")
    return float(ctx.section("interaction")["per_distance"]) * collisions / distance


def collision_parts(ctx: MetricContext) -> Parts:
    """CPK per episode: collisions, CBV distance [m]; scale ``interaction.per_distance``."""
    collisions = _cbv_collisions(ctx)
    return Parts(ctx.per_episode(pd.Series(1.0, index=collisions.index), collisions), ctx.per_episode(ctx._cbv_step),
                 float(ctx.section("interaction")["per_distance"]))


def route_progress(ctx: MetricContext) -> float:
    """RP [m]: CBV distance per episode, averaged over the episodes."""
    return float(ctx.per_episode(ctx.cbv_step).mean())


def route_progress_parts(ctx: MetricContext) -> Parts:
    """RP per episode: CBV distance [m], 1 (the episode)."""
    return Parts(ctx.per_episode(ctx._cbv_step), pd.Series(1.0, index=ctx.episodes))


def _kept_conflicts(ctx: MetricContext, column: str) -> pd.Series:
    """[s] ``column`` (``ttc`` or ``act``) of the judged ticks below ``interaction.max_value``."""
    values = ctx.conflicts[column]
    return values[values < float(ctx.section("interaction")["max_value"])]


def _mean_conflict(ctx: MetricContext, column: str) -> float:
    kept = _kept_conflicts(ctx, column)
    if not len(kept):
        inter = ctx.section("interaction")
        raise Undefined(f"no tick with AV speed >= {inter['min_av_speed']} m/s and a value < {inter['max_value']} s")
    return float(kept.to_numpy().mean())


def _conflict_parts(ctx: MetricContext, column: str) -> Parts:
    """2D-TTC / ACT per episode: the sum [s] of the kept per-tick minima, their number of ticks."""
    kept = _kept_conflicts(ctx, column)
    episode = kept.index.get_level_values("episode")
    return Parts(ctx.per_episode(kept, episode), ctx.per_episode(pd.Series(1.0, index=kept.index), episode))


def time_to_collision(ctx: MetricContext) -> float:
    """2D-TTC [s]: the mean over the conflict ticks of the minimum 2D time to collision."""
    return _mean_conflict(ctx, "ttc")


def time_to_collision_parts(ctx: MetricContext) -> Parts:
    return _conflict_parts(ctx, "ttc")


def anticipated_collision_time(ctx: MetricContext) -> float:
    """ACT [s]: the mean over the conflict ticks of the minimum anticipated collision time."""
    return _mean_conflict(ctx, "act")


def anticipated_collision_time_parts(ctx: MetricContext) -> Parts:
    return _conflict_parts(ctx, "act")


def _share_parts(flags: pd.Series, ctx: MetricContext) -> Parts:
    """A percentage of ticks per episode: the ticks ``flags`` marks (bool, rows of ``vehicles``), the
    ticks judged (``flags``' rows); scale 100."""
    return Parts(ctx.per_episode(flags.astype(np.float64)), ctx.per_episode(pd.Series(1.0, index=flags.index)), 100.0)


def _off_road(cbv: pd.DataFrame) -> pd.Series:
    return ~cbv.on_road.astype(bool)


def off_road_rate(ctx: MetricContext) -> float:
    """ORR [%]: CBV ticks off the road."""
    return 100.0 * float(_off_road(ctx.cbv).mean())


def off_road_parts(ctx: MetricContext) -> Parts:
    """ORR per episode: CBV ticks off the road, CBV ticks; scale 100."""
    return _share_parts(_off_road(ctx._cbv), ctx)


def _uncomfortable(ctx: MetricContext, cbv: pd.DataFrame) -> pd.Series:
    """Per judged CBV tick (accelerations and jerk defined): outside the comfort bounds."""
    comfort = ctx.section("comfort")
    judged = cbv.dropna(subset=["lon_acc", "lat_acc", "jerk"])
    return ((judged.lon_acc < float(comfort["lon_acc_min"])) | (judged.lon_acc > float(comfort["lon_acc_max"]))
            | (judged.lat_acc.abs() > float(comfort["lat_acc_max"]))
            | (judged.jerk.abs() > float(comfort["jerk_max"])))


def uncomfortable_rate(ctx: MetricContext) -> float:
    """UC [%]: CBV ticks outside the comfort bounds (those with accelerations and jerk defined)."""
    bad = _uncomfortable(ctx, ctx.cbv)
    if bad.empty:
        raise Undefined("no CBV tick with two earlier consecutive ticks (accelerations and jerk unknown)")
    return 100.0 * float(bad.mean())


def uncomfortable_parts(ctx: MetricContext) -> Parts:
    """UC per episode: uncomfortable CBV ticks, judged CBV ticks; scale 100."""
    return _share_parts(_uncomfortable(ctx, ctx._cbv), ctx)


def _blocked_episodes(ctx: MetricContext) -> pd.Series:
    """Per episode with AV ticks: whether the AV got blocked in it."""
    df = ctx.vehicles
    av = df[df.role == "av"].sort_values(["episode", "tick"])
    c = ctx.section("blocked")
    return pd.Series({e: _blocked(rows, c, ctx.dt) for e, rows in av.groupby("episode")}, dtype=bool)


def blocked_rate(ctx: MetricContext) -> float:
    """BR [%]: episodes in which the AV got blocked."""
    blocked = _blocked_episodes(ctx)
    if not len(blocked):
        raise Undefined("no AV tick in the log")
    return 100.0 * float(np.sum(blocked)) / len(ctx.episodes)


def blocked_parts(ctx: MetricContext) -> Parts:
    """BR per episode: 1 if the AV got blocked, 1 (the episode); scale 100."""
    blocked = _blocked_episodes(ctx).astype(np.float64)
    return Parts(blocked.reindex(ctx.episodes, fill_value=0.0), pd.Series(1.0, index=ctx.episodes), 100.0)


def _rewards(ctx: MetricContext) -> pd.Series:
    """The ``reward`` entries of the log (one per CBV and decision step), NaN rows dropped."""
    if "reward" not in ctx.vehicles.columns:
        raise Undefined("the log has no reward column (written before forsim recorded rewards)")
    return ctx.vehicles.reward.dropna()


def mean_reward(ctx: MetricContext) -> float:
    """R [1/step]: the run's reward (``cfg.reward``) per CBV decision step, averaged over them."""
    rewards = _rewards(ctx)
    if rewards.empty:
        raise Undefined("no CBV decision step in the log")
    return float(rewards.to_numpy().mean())


def reward_parts(ctx: MetricContext) -> Parts:
    """R per episode: summed reward, CBV decision steps."""
    try:
        rewards = _rewards(ctx)
    except Undefined:
        rewards = pd.Series(dtype=np.float64)
    return Parts(ctx.per_episode(rewards), ctx.per_episode(pd.Series(1.0, index=rewards.index)))


# --- the registry ---------------------------------------------------------------------------------

# Tables II and III group some metrics differently from Table I, and order their columns differently.
REGISTRY: list[Metric] = [
    Metric("S-SW", "up", "", 3, "Kinematic", speed_normality, {"I": 1}),  # W is near 1: 3 decimals
    Metric("S-WD", "down", "m/s", 2, "Kinematic", speed_distance, {"I": 2}),
    Metric("A-SW", "up", "", 3, "Kinematic", acceleration_normality, {"I": 3}),
    Metric("CPK", "down", "1/km", 2, {"I": "Interaction", "II": "Infraction", "III": "Infraction"},
           collisions_per_km, {"I": 4, "II": 4, "III": 4}, collision_parts, ("collisions", "distance_m")),
    Metric("RP", "up", "m", 2, {"I": "Interaction", "II": "Efficiency", "III": "Efficiency"},
           route_progress, {"I": 5, "II": 2, "III": 2}, route_progress_parts, ("distance_m", "episodes")),
    Metric("2D-TTC", "up", "s", 2, "Interaction", time_to_collision, {"I": 6}, time_to_collision_parts,
           ("sum_s", "ticks")),
    Metric("ACT", "up", "s", 2, "Interaction", anticipated_collision_time, {"I": 7},
           anticipated_collision_time_parts, ("sum_s", "ticks")),
    Metric("ORR", "down", "%", 2, {"I": "Map", "II": "Infraction", "III": "Infraction"},
           off_road_rate, {"I": 8, "II": 3, "III": 3}, off_road_parts, ("off_road_ticks", "cbv_ticks")),
    Metric("UC", "down", "%", 2, "Comfort", uncomfortable_rate, {"I": 9}, uncomfortable_parts,
           ("uncomfortable_ticks", "judged_ticks")),
    Metric("R", "up", "1/step", 2, "Reward", mean_reward, {"I": 10}, reward_parts, ("reward", "cbv_steps")),
    Metric("BR", "down", "%", 2, "Efficiency", blocked_rate, {"II": 1, "III": 1}, blocked_parts,
           ("blocked_episodes", "episodes")),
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


# --- metrics.csv: one row, the metric columns then the identity columns -------------------------------

# Where each identity column (``forsim.rows.IDENTITY``: what ran) is in a run's config.
IDENTITY_KEYS = {"experiment": "experiment", "algo": "algo.name", "rollout": "rollout.name", "others": "others.name",
                 "demos": "demos.name", "env": "env.name", "world": "world.name", "budget": "budget.name",
                 "seed": "seed"}  # world: the one world=auto chose


def run_identity(cfg: Any) -> dict[str, Any]:
    """The identity columns of a run's ``metrics.csv`` from its config, in ``IDENTITY`` order (None
    where the config lacks the key or cannot resolve it)."""
    return {k: OmegaConf.select(cfg, IDENTITY_KEYS[k], default=None, throw_on_resolution_failure=False)
            for k in IDENTITY}


def metrics_csv_columns() -> tuple[str, ...]:
    """Every column of ``metrics.csv``: the metrics (registry order), then ``IDENTITY``."""
    return (*metric_keys(), *IDENTITY)


def _values(ctx: MetricContext, warn: bool = True) -> dict[str, float]:
    """Every metric of ``ctx`` (NaN where undefined, the reason logged as a warning, or at debug
    level without ``warn``)."""
    out = {}
    for m in REGISTRY:
        try:
            out[m.key] = float(m.fn(ctx))
        except Undefined as why:
            if warn:
                out[m.key] = _undefined(m.key, str(why))
            else:
                log.debug("metric %s undefined: %s", m.key, why)
                out[m.key] = math.nan
    return out


def compute_metrics(log_df: pd.DataFrame, cfg_metrics: Any = None) -> dict[str, float]:
    """The metrics of one run's evaluation log, keys ``metric_keys()`` in that order (see the module
    docstring for each definition). ``cfg_metrics``: ``cfg.metrics`` (a DictConfig or
    dict; None: the default run's). Undefined metrics are NaN, with a logged warning."""
    cfg = load_metrics_config() if cfg_metrics is None else cfg_metrics
    if log_df.empty:
        return {m.key: _undefined(m.key, "the evaluation log is empty") for m in REGISTRY}
    return _values(MetricContext(log_df, cfg))


# --- episode_metrics.csv: one row per evaluation episode ---------------------------------------------


def episode_columns() -> tuple[str, ...]:
    """Every column of ``episode_metrics.csv``: ``episode, seed``, then per metric (registry order) its
    value and its parts' columns (``Metric.part_columns``)."""
    return ("episode", "seed", *(c for m in REGISTRY for c in (m.key, *m.part_columns)))


def episode_metrics(log_df: pd.DataFrame, cfg_metrics: Any = None) -> pd.DataFrame:
    """One row per evaluation episode of ``log_df`` (columns ``episode_columns()``, with ``scenario`` after
    ``seed`` where the log names the scenarios): the episode index, its highway-env seed, every metric
    computed on that episode's ticks alone (NaN where the episode does not define it, logged at debug
    level only) and, for the ratio metrics, their per-episode parts
    (``Metric.parts``), so that a metric over any set of episodes is ``scale * sum(numerator) /
    sum(denominator)``: over all of them it is ``compute_metrics``'s value (to rounding)."""
    cfg = load_metrics_config() if cfg_metrics is None else cfg_metrics
    if log_df.empty:
        return pd.DataFrame(columns=list(episode_columns()))
    ctx = MetricContext(log_df, cfg)
    frame = pd.DataFrame(index=pd.Index(ctx.episodes, name="episode"))
    frame["seed"] = log_df.groupby("episode").seed.first()
    scenario = log_df.groupby("episode").scenario.first() if "scenario" in log_df else None
    values = pd.DataFrame({e: _values(ctx.of_episode(e, rows), warn=False)
                           for e, rows in log_df.groupby("episode", sort=False)}).T
    for m in REGISTRY:
        frame[m.key] = values[m.key]
        if m.parts is not None:
            parts = m.parts(ctx)
            num, den, scale = m.part_columns
            frame[num], frame[den], frame[scale] = parts.numerator, parts.denominator, parts.scale
    frame = frame.reset_index()[list(episode_columns())]
    if scenario is not None:  # the episode's scenario (env=mix), beside its seed
        frame.insert(2, "scenario", scenario.reindex(frame.episode).to_numpy())
    return frame
