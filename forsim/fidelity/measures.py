"""The fidelity measures: each one a ratio of sums of per-unit parts, with its bootstrap interval.

A *unit* is what the interval resamples: a (state, CBV) row in Stage A, a real state (one group of G
candidates) in Stage B. Each measure of :data:`STAGE_A` and :data:`STAGE_B` is
``sum(numerator) / sum(denominator)`` over the units (a mean: a denominator of 1 per unit; a recall: hits
over real collisions), so one resampling scheme gives every interval, and the difference between two
paradigm pairs measured on the same units resamples those units jointly (paired).

Intervals: ``scipy.stats.bootstrap`` over the units, the percentile method, :data:`N_RESAMPLES` resamples,
95 %, a fixed random state (the tables' settings, :mod:`forsim.tables.stats`, but fewer resamples: the bench
prints ~300 intervals). Where a resample leaves a denominator at 0 (a recall with very few real collisions)
the interval is undefined and says so.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch
from scipy import stats

from forsim.reward import group_advantage
from forsim.scene import AgentFeature as AF
from forsim.tables.stats import CONFIDENCE, RANDOM_STATE, Estimate

N_RESAMPLES = 2000
TIME_BINS = ((0.0, 1.0), (1.0, 2.0), (2.0, 4.0))  # [s] time to the real collision (lo, hi]
OTHERS_AHEAD = (1.0, 2.0)  # [s] the other agents' ADE also over the first seconds only (the whole horizon: others_ade)


@dataclass(frozen=True)
class Measure:
    """One fidelity measure: ``sum(numerator) / sum(denominator)`` of the units' parts (column names)."""

    name: str
    numerator: str
    denominator: str
    unit: str
    text: str


def _bin(lo: float, hi: float) -> str:
    return f"{lo:g}_{hi:g}s"


# Stage A: the executed candidate's virtual rollout against the real future (units: (state, CBV) rows).
STAGE_A: tuple[Measure, ...] = (
    Measure("cbv_ade", "cbv_ade", "has_future", "m", "the CBV's ADE over the horizon"),
    Measure("cbv_fde", "cbv_fde", "has_future", "m", "the CBV's FDE at the horizon"),
    Measure("others_ade", "others_err", "others_n", "m", "the other agents' ADE (agent-frames with a real future)"),
    Measure("others_cv_ade", "others_cv_err", "others_n", "m", "the same agents' ADE under constant velocity"),
    *(Measure(f"others{cv}_ade_{t:g}s", f"others{cv}_err_{t:g}s", f"others_n_{t:g}s", "m",
              f"the other agents' ADE over the first {t:g} s{' under constant velocity' if cv else ''}")
      for t in OTHERS_AHEAD for cv in ("", "_cv")),
    Measure("recall", "hit", "real", "", "real collisions within the horizon that the virtual rollout also has"),
    Measure("precision", "hit", "virtual", "", "virtual collisions that really happened within the horizon"),
    *(Measure(f"recall_{_bin(lo, hi)}", f"hit_{_bin(lo, hi)}", f"real_{_bin(lo, hi)}", "",
              f"recall of the real collisions {lo:g}-{hi:g} s ahead") for lo, hi in TIME_BINS),
    Measure("return_mae", "return_abs_err", "has_future", "return", "|virtual return - realised return|"),
    Measure("return_bias", "return_err", "has_future", "return", "virtual return - realised return"),
)

# Stage B: every candidate's virtual return against its real Q^pi (units: real states).
STAGE_B: tuple[Measure, ...] = (
    Measure("rho", "rho", "rho_n", "", "Spearman rho of the virtual returns with the real Q^pi, within each group"),
    Measure("rho_real_aligned", "rho_real_aligned", "rho_real_aligned_n", "",
            "Spearman rho with the real world re-planning as aligned does"),
    Measure("rho_real_tracking", "rho_real_tracking", "rho_real_tracking_n", "",
            "Spearman rho with the real world tracking the candidate"),
    Measure("recall", "hit", "real", "", "candidates that really collide (under Q^pi) and virtually too"),
    Measure("precision", "hit", "virtual", "", "candidates that virtually collide and really too"),
    Measure("sign_agreement", "agree", "signed", "",
            "candidates whose virtual advantage has the real advantage's sign (what decides the update)"),
)

MEASURES = {"A": {m.name: m for m in STAGE_A}, "B": {m.name: m for m in STAGE_B}}


# --- parts ---------------------------------------------------------------------------------------------------


def constant_velocity(current: torch.Tensor, frames: int, dt: float) -> torch.Tensor:
    """``[..., frames, 2]``: positions of agents ``current [..., F]`` moving on at their speed and heading,
    frames 1..``frames`` (``dt`` [s] apart)."""
    t = dt * torch.arange(1, frames + 1, dtype=current.dtype, device=current.device)
    heading = torch.stack((torch.cos(current[..., AF.YAW]), torch.sin(current[..., AF.YAW])), -1)
    return current[..., None, :2] + (current[..., AF.SPEED, None] * t)[..., None] * heading[..., None, :]


def centre_error(virtual: torch.Tensor, real: torch.Tensor) -> torch.Tensor:
    """``[R, T]`` [m]: the distance between the virtual centre ``virtual [R, T, F]`` and its real future
    ``real [R, T, F]`` at every frame (the ADE is its mean over T, the FDE its last frame)."""
    return torch.linalg.vector_norm(virtual[..., :2] - real[..., :2], dim=-1)


def collision_parts(virtual: torch.Tensor, real: torch.Tensor, dt: float) -> dict[str, np.ndarray]:
    """Per-unit collision counts of ``virtual, real [U, ..., T]`` bool per frame (frame k at ``(k + 1) dt``):
    ``real``, ``virtual`` (a collision within the horizon), ``hit`` (both), and per :data:`TIME_BINS` bin of the
    first real collision ``real_<bin>``, ``hit_<bin>``; each summed over any dims between U and T."""
    v, r = virtual.any(-1), real.any(-1)
    first = real.float().argmax(-1)  # frame of the first real collision (meaningful where r)
    when = (first + 1) * dt
    sums = lambda x: (x.flatten(1).sum(-1) if x.dim() > 1 else x).double().numpy()  # noqa: E731
    out = {"real": sums(r), "virtual": sums(v), "hit": sums(v & r)}
    for lo, hi in TIME_BINS:
        in_bin = r & (when > lo + 1e-9) & (when <= hi + 1e-9)
        out[f"real_{_bin(lo, hi)}"], out[f"hit_{_bin(lo, hi)}"] = sums(in_bin), sums(in_bin & v)
    return out


def stage_a_parts(virtual: dict[str, torch.Tensor], real: dict[str, torch.Tensor], dt: float) -> pd.DataFrame:
    """Stage A's parts per row (``[R]`` each), from the executed candidate's virtual rollout and the real future.

    Args:
        virtual: ``center_states [R, T, F]``, ``agents [R, N, T, F]`` (every scene agent, the centre's row
            included), ``collision [R, T]`` bool, ``returns [R]``.
        real: ``future [R, N, T, F]``, ``future_valid [R, N, T]`` (scene agents, matched by id),
            ``collision [R, T]`` bool, ``returns [R]`` (the realised future under the same scorer), ``center [R]``
            int64 the centre's row, ``current [R, N, F]`` the agents now, ``present [R, N]`` bool.
        dt: the frame [s].
    Returns:
        One row per unit: ``has_future`` (the centre's real future is known at every frame), ``cbv_ade``,
        ``cbv_fde`` [m] (0 without one), ``others_err`` / ``others_cv_err`` [m] summed over ``others_n``
        agent-frames, the collision counts (:func:`collision_parts`), ``return_err``, ``return_abs_err`` (0 without a
        known centre future: the realised return needs it).
    """
    R, N, T = real["future_valid"].shape
    rows = torch.arange(R)
    c = real["center"]
    future, fvalid = real["future"], real["future_valid"]
    has_future = fvalid[rows, c].all(-1)
    err = centre_error(virtual["center_states"], future[rows, c])  # [R, T]
    others = real["present"] & (torch.arange(N) != c[:, None])
    mask = fvalid & others[..., None]  # [R, N, T]
    agents_err = torch.linalg.vector_norm(virtual["agents"][..., :2] - future[..., :2], dim=-1)
    cv_err = torch.linalg.vector_norm(constant_velocity(real["current"], T, dt) - future[..., :2], dim=-1)
    t = dt * torch.arange(1, T + 1)
    ahead = {}
    for seconds in OTHERS_AHEAD:
        early = mask & (t <= seconds + 1e-9)
        ahead.update({f"others_err_{seconds:g}s": (agents_err * early).sum((-1, -2)).double().numpy(),
                      f"others_cv_err_{seconds:g}s": (cv_err * early).sum((-1, -2)).double().numpy(),
                      f"others_n_{seconds:g}s": early.sum((-1, -2)).double().numpy()})
    out = {
        **ahead,
        "has_future": has_future.double().numpy(),
        "cbv_ade": torch.where(has_future, err.mean(-1), 0.0).double().numpy(),
        "cbv_fde": torch.where(has_future, err[:, -1], 0.0).double().numpy(),
        "others_err": (agents_err * mask).sum((-1, -2)).double().numpy(),
        "others_cv_err": (cv_err * mask).sum((-1, -2)).double().numpy(),
        "others_n": mask.sum((-1, -2)).double().numpy(),
        **collision_parts(virtual["collision"], real["collision"], dt),
    }
    diff = torch.where(has_future, virtual["returns"] - real["returns"], 0.0).double().numpy()
    out.update(return_err=diff, return_abs_err=np.abs(diff))
    return pd.DataFrame(out)


def spearman_within(virtual: torch.Tensor, real: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
    """``[S]``: Spearman rho between ``virtual`` and ``real [S, G]`` over each group's valid candidates (ties
    ranked by their mean rank); NaN where fewer than 3 are valid or either side is constant."""
    out = np.full(valid.shape[0], math.nan)
    for s in range(valid.shape[0]):
        ok = valid[s].bool()
        x, y = virtual[s][ok].double().numpy(), real[s][ok].double().numpy()
        if ok.sum() >= 3 and np.ptp(x) > 0 and np.ptp(y) > 0:
            out[s] = stats.spearmanr(x, y).statistic
    return out


def sign_parts(virtual_advantage: torch.Tensor, real_returns: torch.Tensor,
               valid: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Per group ``[S]``: candidates whose virtual advantage has the sign of the real one (``agree``) among the
    valid candidates with a non-zero real advantage (``signed``); the real advantage is the group-relative one
    (:func:`forsim.reward.group_advantage`) of the real returns ``[S, G]``, as the update would compute it."""
    real_advantage = group_advantage(real_returns, valid)
    signed = valid.bool() & (real_advantage != 0)
    agree = signed & (torch.sign(virtual_advantage) == torch.sign(real_advantage))
    return agree.sum(-1).double().numpy(), signed.sum(-1).double().numpy()


def stage_b_parts(virtual: dict[str, torch.Tensor], real: dict[str, torch.Tensor], dt: float) -> pd.DataFrame:
    """Stage B's parts per state (``[S]`` each).

    Args:
        virtual: the forward simulation of every candidate: ``returns``, ``advantages [S, G]``,
            ``collision [S, G, T]`` bool, ``valid [S, G]``.
        real: ``returns [S, G]`` the real Q^pi of each candidate, ``collision [S, G, T]`` under it, and the
            other real references' returns ``returns_aligned``, ``returns_tracking [S, G]``.
    """
    valid = virtual["valid"].bool()
    out: dict[str, np.ndarray] = {}
    for name, key in (("rho", "returns"), ("rho_real_aligned", "returns_aligned"),
                      ("rho_real_tracking", "returns_tracking")):
        rho = spearman_within(virtual["returns"], real[key], valid)
        out[name], out[f"{name}_n"] = np.nan_to_num(rho), np.isfinite(rho).astype(np.float64)
    counts = collision_parts(virtual["collision"] & valid[..., None], real["collision"] & valid[..., None], dt)
    out.update(real=counts["real"], virtual=counts["virtual"], hit=counts["hit"])
    out["agree"], out["signed"] = sign_parts(virtual["advantages"], real["returns"], valid)
    out["candidates"] = valid.sum(-1).double().numpy()
    return pd.DataFrame(out)


# --- intervals -----------------------------------------------------------------------------------------------


def _bootstrap(statistic, n: int) -> tuple[float, float, str]:
    """Percentile interval of ``statistic(indices [..., n]) -> [...]`` over resampled units."""
    if n < 2:
        return math.nan, math.nan, "fewer than 2 units: no interval"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", stats.DegenerateDataWarning)
        warnings.simplefilter("ignore", RuntimeWarning)  # 0 / 0 in a resample: reported below
        res = stats.bootstrap((np.arange(n, dtype=np.float64),), lambda i, axis=-1: statistic(i.astype(np.intp)),
                              vectorized=True, n_resamples=N_RESAMPLES, confidence_level=CONFIDENCE,
                              method="percentile", random_state=RANDOM_STATE)
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (np.isfinite(low) and np.isfinite(high)):
        return math.nan, math.nan, "some resample has no unit to divide by"
    return low, high, ""


def _ratio(parts: pd.DataFrame, m: Measure):
    num, den = parts[m.numerator].to_numpy(np.float64), parts[m.denominator].to_numpy(np.float64)
    return num, den, (lambda i: num[i].sum(-1) / den[i].sum(-1))


def estimate(parts: pd.DataFrame, m: Measure) -> Estimate:
    """The measure over the units of ``parts`` and its 95 % interval (``Estimate.episodes``: the units)."""
    num, den, stat = _ratio(parts, m)
    if den.sum() == 0:
        return Estimate(math.nan, episodes=len(parts), reason=f"no unit has {m.denominator}")
    low, high, reason = _bootstrap(stat, len(parts))
    return Estimate(float(num.sum() / den.sum()), low, high, 1, len(parts), reason)


def difference(a: pd.DataFrame, b: pd.DataFrame, m: Measure) -> Estimate:
    """Measure ``m`` of ``a`` minus that of ``b``, measured on the same units (row i of both is one unit),
    with the paired interval (both resampled with the same indices)."""
    if len(a) != len(b):
        raise ValueError(f"a paired difference needs the same units: {len(a)} against {len(b)}")
    na, da, sa = _ratio(a, m)
    nb, db, sb = _ratio(b, m)
    if da.sum() == 0 or db.sum() == 0:
        return Estimate(math.nan, episodes=len(a), reason=f"no unit has {m.denominator}")
    low, high, reason = _bootstrap(lambda i: sa(i) - sb(i), len(a))
    return Estimate(float(na.sum() / da.sum() - nb.sum() / db.sum()), low, high, 1, len(a), reason)


def summary(parts: dict[str, pd.DataFrame], stage: str, measures: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per (pair, measure) of stage ``"A"`` or ``"B"``: ``pair, stage, measure, value, low, high, units,
    reason`` from each pair's parts."""
    rows = []
    for pair, frame in parts.items():
        for name, m in MEASURES[stage].items():
            if measures is not None and name not in measures:
                continue
            e = estimate(frame, m)
            rows.append(dict(pair=pair, stage=stage, measure=name, value=e.value, low=e.low, high=e.high,
                             units=e.episodes, reason=e.reason))
    return pd.DataFrame(rows)
