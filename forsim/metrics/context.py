"""One run's evaluation log and the intermediates the metrics share (``MetricContext``).

The log is the one ``forsim.evaluate`` writes (``eval_log.parquet``): 10 Hz, one row per agent present
in the Scene per frame, columns ``episode, seed, tick, time, agent_id, role, cbv_slot, x, y, yaw,
speed, length, width, acc, steer, on_road, crashed, reward``. A *CBV tick* is a row whose role is
``cbv``; a vehicle may be a CBV for part of an episode only, so everything is per tick.

What several metrics need of the log is computed once per context, on first use: the per-vehicle
kinematics (``vehicles``: ``vehicle_kinematics``, backward differences over consecutive ticks of the
same vehicle), the AV's conflicts (``conflicts``: per judged tick, the minimum 2D-TTC and ACT of
``forsim.metrics.geometry``) and whether the AV got blocked in each episode (``blocked``). A metric the
log does not define raises ``Undefined`` (its value is NaN, the reason logged).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from functools import cached_property
from typing import Any

import numpy as np
import pandas as pd

from .geometry import act, ttc_2d, velocity

# The package's logger (the metrics' NaN warnings), whichever of its modules logs.
log = logging.getLogger("forsim.metrics")


class Undefined(Exception):
    """Raised by a metric function where the log does not define the metric: its value is NaN and the
    message (why) is logged."""


def warn_undefined(metric: str, reason: str) -> float:
    """NaN, with a warning that ``metric`` is undefined and why."""
    log.warning("metric %s is undefined (NaN): %s", metric, reason)
    return math.nan


def _get(cfg: Any, key: str) -> Any:
    node = cfg
    for part in key.split("."):
        node = node[part]
    return node


# --- the log's intermediates ----------------------------------------------------------------------


def _dt(log_df: pd.DataFrame) -> float:
    """[s] the tick period of ``log_df`` (0.1 where it has no tick after the first)."""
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
    ``ttc, act``, index ``(episode, tick)``. ``df``: ``vehicle_kinematics`` rows; ``c``: the
    ``interaction`` thresholds."""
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
    """Whether one episode's AV rows (sorted by tick) contain a blocked run: ``c["speed"]`` > AV speed
    over consecutive ticks lasting at least ``c["duration"]`` (ticks x ``dt`` [s]), the AV not crashed
    and not within ``c["road_end_margin"]`` of ``c["road_end_x"]`` (null: the road does not end)."""
    slow = (av.speed < float(c["speed"])) & ~av.crashed.astype(bool)
    if c.get("road_end_x") is not None:
        slow &= av.x < float(c["road_end_x"]) - float(c["road_end_margin"])
    breaks = (~slow) | (av.tick.diff() != 1)
    run_id = breaks.cumsum()
    runs = slow.groupby(run_id).sum()
    return bool(len(runs)) and float(runs.max()) * dt >= float(c["duration"]) - 1e-9


# --- the context ----------------------------------------------------------------------------------

NO_CBV = "no CBV tick in the log"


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
        """Per row of ``vehicles``: a CBV tick."""
        return self.vehicles.role == "cbv"

    @cached_property
    def cbv_ticks(self) -> pd.DataFrame:
        """The CBV ticks of ``vehicles`` (possibly none)."""
        return self.vehicles[self.is_cbv]

    @property
    def lacks_cbv(self) -> str | None:
        """Why a metric of the CBVs is undefined where the log has no CBV tick; None where it has some."""
        return NO_CBV if self.cbv_ticks.empty else None

    @property
    def cbv(self) -> pd.DataFrame:
        """``cbv_ticks``; raises ``Undefined`` when there is none."""
        if self.lacks_cbv is not None:
            raise Undefined(self.lacks_cbv)
        return self.cbv_ticks

    @cached_property
    def episodes(self) -> np.ndarray:
        """The log's episode indices, in order of first appearance in ``vehicles``."""
        return self.vehicles.episode.unique()

    @cached_property
    def cbv_step(self) -> pd.Series:
        """[m] per row of ``vehicles``: the path length since the tick before where the vehicle is a CBV
        at both ticks, else 0."""
        df = self.vehicles
        return df.step.where(self.is_cbv & df.prev_cbv, 0.0).fillna(0.0)

    @cached_property
    def conflicts(self) -> pd.DataFrame:
        """[s] per judged tick, the minimum 2D-TTC and ACT (``_conflict_times``: columns ``ttc, act``,
        index ``(episode, tick)``)."""
        return _conflict_times(self.vehicles, self.section("interaction"))

    @property
    def conflict_times(self) -> tuple[np.ndarray, np.ndarray]:
        """[s] per judged tick, the minimum 2D-TTC and ACT, as arrays."""
        return self.conflicts.ttc.to_numpy(), self.conflicts.act.to_numpy()

    @cached_property
    def blocked(self) -> pd.Series:
        """Per episode with AV ticks (bool, indexed by episode): whether the AV got blocked in it
        (``_blocked`` with the ``blocked`` thresholds)."""
        df = self.vehicles
        av = df[df.role == "av"].sort_values(["episode", "tick"])
        c = self.section("blocked")
        return pd.Series({e: _blocked(rows, c, self.dt) for e, rows in av.groupby("episode")}, dtype=bool)

    def per_episode(self, values: pd.Series, episode: pd.Series | None = None) -> pd.Series:
        """``values`` summed per episode (``episode``: their episodes, default ``vehicles.episode``)
        over every episode of the log (0 where an episode has none), in their dtype. A one-episode log
        (``of_episode``'s) sums them directly: ``episode_metrics`` takes half again as long with a groupby."""
        if len(self.episodes) == 1:
            return pd.Series([values.sum()], index=self.episodes)
        episode = self.vehicles.episode if episode is None else episode
        return values.groupby(episode).sum().reindex(self.episodes, fill_value=0)

    def count_per_episode(self, rows: pd.Index, episode: pd.Series | None = None) -> pd.Series:
        """[float] the number of ``rows`` (an index of ``vehicles``, or of ``episode``) per episode of the
        log (0 where an episode has none)."""
        return self.per_episode(pd.Series(1.0, index=rows), episode)

    @cached_property
    def subsample(self) -> tuple[int, int]:
        """(max_samples, seed) of the Shapiro-Wilk subsample."""
        kin = self.section("kinematic")
        return int(kin["max_samples"]), int(kin["seed"])
