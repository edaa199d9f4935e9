"""forsim.metrics against hand-computed cases."""

from __future__ import annotations

import logging
import math

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import stats

from forsim.metrics import (
    REGISTRY,
    act,
    box_distance,
    compute_metrics,
    episode_columns,
    episode_metrics,
    get_metric,
    load_metrics_config,
    metric_keys,
    shapiro_w,
    table_metrics,
    ttc_2d,
    velocity,
)
from forsim.sim.collision import boxes_intersect

from .conftest import varied_heads

DT = 0.1
CFG = load_metrics_config()


def track(agent_id, role, x, y=0.0, yaw=0.0, speed=None, episode=0, ticks=None, on_road=True, crashed=False,
          length=5.0, width=2.0):
    """Rows of one vehicle: arrays (or scalars broadcast) per tick; speed defaults to dx/dt."""
    x = np.atleast_1d(np.asarray(x, dtype=float))
    n = len(x)
    ticks = np.arange(1, n + 1) if ticks is None else np.asarray(ticks)
    if speed is None:
        speed = np.gradient(x, DT) if n > 1 else np.zeros(1)
    cols = dict(episode=episode, seed=1000 + episode, tick=ticks, time=np.round(ticks * DT, 6), agent_id=agent_id,
                role=role, cbv_slot=np.where(np.asarray(role) == "cbv", 0, -1) if not isinstance(role, str)
                else (0 if role == "cbv" else -1), x=x, y=y, yaw=yaw, speed=speed, length=length, width=width,
                acc=0.0, steer=0.0, on_road=on_road, crashed=crashed)
    return pd.DataFrame({k: np.broadcast_to(v, (n,)) if np.ndim(v) == 0 else v for k, v in cols.items()})


def test_keys_directions_and_table_columns():
    assert metric_keys() == ("S-SW", "S-WD", "A-SW", "CPK", "RP", "2D-TTC", "ACT", "ORR", "UC", "R", "BR")
    assert {m.key for m in REGISTRY if m.direction == "up"} == {"S-SW", "A-SW", "RP", "2D-TTC", "ACT", "R"}
    columns = {t: tuple(m.key for m in table_metrics(t)) for t in ("I", "II", "III")}
    assert columns["I"] == metric_keys()[:10]
    assert columns["II"] == columns["III"] == ("BR", "RP", "ORR", "CPK")
    assert [m.group_in("I") for m in table_metrics("I")] == (["Kinematic"] * 3 + ["Interaction"] * 4
                                                            + ["Map", "Comfort", "Reward"])
    # Every metric but the distribution statistics is a ratio of per-episode parts.
    assert {m.key for m in REGISTRY if m.parts is None} == {"S-SW", "S-WD", "A-SW"}
    assert get_metric("CPK").part_columns == ("CPK.collisions", "CPK.distance_m", "CPK.scale")
    assert get_metric("R").unit == "1/step"
    assert [m.group_in("II") for m in table_metrics("II")] == ["Efficiency"] * 2 + ["Infraction"] * 2
    assert get_metric("CPK").unit == "1/km" and get_metric("S-SW").decimals == 3 and get_metric("RP").arrow == "↑"


def test_metrics_share_the_expensive_intermediates(monkeypatch):
    # The context computes the per-vehicle kinematics and the conflict times once for all metrics.
    from forsim.metrics import context as metrics

    calls = []

    def counted(name):
        real = getattr(metrics, name)
        return lambda *args: calls.append(name) or real(*args)

    for name in ("vehicle_kinematics", "_conflict_times"):
        monkeypatch.setattr(metrics, name, counted(name))
    log = pd.concat([track(0, "av", np.arange(20.0) - 50), track(1, "cbv", np.arange(20.0) * 2.0, speed=20.0),
                     track(2, "background", np.arange(20.0), y=4.0)])
    compute_metrics(log, CFG)
    assert sorted(calls) == ["_conflict_times", "vehicle_kinematics"]


# --- box geometry ---------------------------------------------------------------------------------


def box(x, y, yaw=0.0, length=5.0, width=2.0):
    return np.array([x, y, yaw, length, width], dtype=float)


def test_ttc_and_act_of_two_boxes_closing_head_on():
    # AV at 10 m/s, a stopped car 20 m ahead (centres): bumper gap 20 - 5 = 15 m, closing 10 m/s.
    a, b = box(0, 0), box(20, 0)
    va, vb = velocity(np.array(0.0), np.array(10.0)), np.zeros(2)
    assert ttc_2d(a, b, va, vb) == pytest.approx(1.5)
    assert act(a, b, va, vb) == pytest.approx(1.5)
    # Both moving: 30 vs 25 m/s, the same gap closes at 5 m/s.
    assert ttc_2d(a, b, np.array([30.0, 0]), np.array([25.0, 0])) == pytest.approx(3.0)


def test_ttc_of_a_crossing_box_and_act_of_a_lateral_offset():
    # A car driving south (yaw -pi/2, its length along y) towards a stopped AV's flank: the gap is
    # 10 - 1 (AV half width) - 2.5 (its half length) = 6.5 m at 5 m/s.
    a, b = box(0, 0), box(0, 10, yaw=-math.pi / 2)
    vb = velocity(np.array(-math.pi / 2), np.array(5.0))
    assert ttc_2d(a, b, np.zeros(2), vb) == pytest.approx(1.3)
    # A car one lane over (gap 1 m laterally, 15 m longitudinally): no collision course (TTC inf), but
    # the corners close in: distance sqrt(15^2 + 1) at a closing rate 10 * 15 / sqrt(226): ACT = 226 / 150.
    a, b = box(0, 0), box(20, 3)
    va = np.array([10.0, 0.0])
    assert math.isinf(ttc_2d(a, b, va, np.zeros(2)))
    dist, normal = box_distance(a, b)
    assert dist == pytest.approx(math.sqrt(226.0))
    np.testing.assert_allclose(normal, np.array([15.0, 1.0]) / math.sqrt(226.0))
    assert act(a, b, va, np.zeros(2)) == pytest.approx(226.0 / 150.0)


def test_ttc_overlap_divergence_and_batching():
    a = np.stack([box(0, 0), box(0, 0), box(0, 0)])
    b = np.stack([box(3, 0.5), box(20, 0), box(-20, 0)])
    va = np.array([[10.0, 0], [10.0, 0], [10.0, 0]])
    vb = np.array([[0.0, 0], [20.0, 0], [0.0, 0]])
    ttc = ttc_2d(a, b, va, vb)
    assert ttc[0] == 0.0 and math.isinf(ttc[1]) and math.isinf(ttc[2])
    value = act(a, b, va, vb)
    assert value[0] == 0.0 and math.isinf(value[1]) and math.isinf(value[2])


def test_ttc_is_the_first_contact_time_of_random_moving_boxes():
    rng = np.random.default_rng(0)
    n = 400
    a = np.stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n),
                  rng.uniform(3, 6, n), rng.uniform(1.5, 2.5, n)], -1)
    b = np.stack([rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(-3, 3, n),
                  rng.uniform(3, 6, n), rng.uniform(1.5, 2.5, n)], -1)
    va, vb = rng.uniform(-15, 15, (n, 2)), rng.uniform(-15, 15, (n, 2))
    ttc = ttc_2d(a, b, va, vb)

    def overlap(t):
        t = np.where(np.isfinite(t), t, 0.0)[:, None]
        at, bt = a.copy(), b.copy()
        at[:, :2] += va * t
        bt[:, :2] += vb * t
        return boxes_intersect(torch.from_numpy(at), torch.from_numpy(bt)).numpy()

    finite = np.isfinite(ttc)
    assert 20 < finite.sum() < n  # both cases occur
    assert overlap(ttc + 1e-6)[finite].all()
    later = finite & (ttc > 1e-3)
    assert not overlap(ttc - 1e-3)[later].any()
    # never touching: no overlap at any sampled time up to 10 s
    for t in np.linspace(0, 10, 201):
        assert not overlap(np.full(n, t))[~finite].any()


# --- kinematic ------------------------------------------------------------------------------------


def test_shapiro_w_known_value_and_fixed_subsample():
    # n = 3: W = a1^2 (x3 - x1)^2 / SS with a1 = 1/sqrt(2): (0, 1, 3) -> 4.5 / (42 / 9).
    assert shapiro_w(np.array([0.0, 1.0, 3.0]), 3000, 0) == pytest.approx(4.5 / (42 / 9), abs=1e-5)
    x = np.random.default_rng(1).gamma(2.0, size=5000)
    sub = np.random.default_rng(7).choice(x, 3000, replace=False)
    assert shapiro_w(x, 3000, 7) == pytest.approx(stats.shapiro(sub).statistic)
    assert math.isnan(shapiro_w(np.ones(10), 3000, 0)) and math.isnan(shapiro_w(np.ones(2), 3000, 0))


def test_speed_metrics_on_a_log():
    # A CBV at 20 m/s for 50 ticks then 30 m/s (speed only: positions don't matter for S-SW/S-WD);
    # the background driver at 25 and 35 m/s: the speed distributions are 5 m/s apart.
    speeds = np.r_[np.full(50, 20.0), np.linspace(20.0, 30.0, 50)]
    cbv = track(1, "cbv", x=np.arange(100.0) * 2.5, speed=speeds, y=4.0)
    bg = track(2, "background", x=np.arange(100.0) * 3.0, speed=speeds + 5.0, y=8.0)
    av = track(0, "av", x=np.arange(100.0) * 0.1 - 100, speed=1.0)
    m = compute_metrics(pd.concat([av, cbv, bg]), CFG)
    assert m["S-WD"] == pytest.approx(5.0)
    assert m["S-SW"] == pytest.approx(stats.shapiro(speeds).statistic)
    lon = np.diff(speeds) / DT
    assert m["A-SW"] == pytest.approx(stats.shapiro(lon).statistic)


# --- interaction, map, comfort, blocked -----------------------------------------------------------


def test_cpk_and_rp_on_hand_made_logs():
    # Episode 0: CBV 1 for 50 ticks at 20 m/s (2 m per tick: 98 m between its 50 ticks), crashes at tick
    # 30; a background car that crashed as background does not count. Episode 1: CBV 2 at 10 m/s for
    # 30 ticks (29 m) then background for 10 ticks (not CBV distance); CBV 3 was a CBV at the tick
    # before its crash flag rose (released in that step): counts.
    crashed = np.arange(1, 51) >= 30
    ep0 = [track(0, "av", np.arange(50) * 2.0 - 100),
           track(1, "cbv", np.arange(50) * 2.0, y=4.0, crashed=crashed),
           track(5, "background", np.arange(50) * 2.0, y=8.0, crashed=True)]
    roles2 = np.array(["cbv"] * 30 + ["background"] * 10)
    roles3 = np.array(["cbv"] * 10 + ["background"] * 5)
    ep1 = [track(0, "av", np.arange(40) * 2.0 - 100, episode=1),
           track(2, "cbv", np.arange(40) * 1.0, y=4.0, episode=1).assign(role=roles2),
           track(3, "cbv", np.arange(15) * 1.0, y=8.0, episode=1, crashed=np.arange(15) >= 10).assign(role=roles3)]
    m = compute_metrics(pd.concat(ep0 + ep1), CFG)
    distance = 98.0 + 29.0 + 9.0
    assert m["CPK"] == pytest.approx(1000.0 * 2 / distance)
    assert m["RP"] == pytest.approx((98.0 + 38.0) / 2)


def test_orr_of_a_known_off_road_interval():
    on_road = np.ones(20, bool)
    on_road[5:10] = False  # ticks 6..10 off the road: 5 of the CBV's 20 ticks
    log = pd.concat([track(0, "av", np.arange(20.0) - 50), track(1, "cbv", np.arange(20.0), on_road=on_road),
                     track(2, "background", np.arange(20.0), y=4.0, on_road=False)])
    assert compute_metrics(log, CFG)["ORR"] == pytest.approx(25.0)


def test_uc_counts_hard_braking_lateral_acceleration_and_jerk():
    # Straight, +1 m/s^2 (comfortable) except one hard brake at tick 11 (-5 m/s^2 < -4.05): ticks 11 and
    # 12 break the bounds (tick 11 by acceleration and jerk, tick 12 by a jerk of 60 m/s^3). Judged
    # ticks: 3..20 (two earlier ticks needed), 2 of 18.
    acc = np.ones(20)
    acc[10] = -5.0
    speed = 10.0 + np.cumsum(np.r_[0.0, acc[1:]] * DT)
    a = track(1, "cbv", x=np.cumsum(speed * DT), speed=speed)
    # Constant turns: yaw rate 0.5 rad/s at 12 m/s is 6 m/s^2 lateral (all 18 judged ticks bad), at 8 m/s
    # 4 m/s^2 (fine).
    yaw = 0.05 * np.arange(20)
    b = track(2, "cbv", x=np.arange(20.0), y=10.0, yaw=yaw, speed=12.0, episode=1)
    c = track(3, "cbv", x=np.arange(20.0), y=10.0, yaw=yaw, speed=8.0, episode=2)
    avs = [track(0, "av", np.arange(20.0) - 100, episode=e) for e in range(3)]
    assert compute_metrics(pd.concat([avs[0], a]), CFG)["UC"] == pytest.approx(100 * 2 / 18)
    assert compute_metrics(pd.concat([avs[1], b]), CFG)["UC"] == pytest.approx(100.0)
    assert compute_metrics(pd.concat([avs[2], c]), CFG)["UC"] == pytest.approx(0.0)


def test_br_needs_a_long_enough_uncrashed_slow_run():
    def episode(e, speed, crashed=False):
        speed = np.asarray(speed, float)
        return [track(0, "av", np.cumsum(speed) * DT, speed=speed, episode=e, crashed=crashed),
                track(1, "cbv", np.arange(len(speed)) * 2.0 + 10, y=4.0, episode=e)]

    slow = np.full(60, 0.5)
    logs = (episode(0, np.r_[np.full(20, 10.0), slow])          # 6 s below 1 m/s: blocked
            + episode(1, np.r_[np.full(40, 0.5), np.full(40, 10.0)])  # 4 s: not
            + episode(2, np.r_[slow[:30], [5.0], slow[:30]])    # two runs of 3 s: not
            + episode(3, slow, crashed=True))                   # stopped after a crash: not blocked
    assert compute_metrics(pd.concat(logs), CFG)["BR"] == pytest.approx(25.0)
    cfg = {**CFG, "blocked": {**CFG["blocked"], "road_end_x": 0.0}}  # the AV is past the road end
    assert compute_metrics(pd.concat(logs[:2]), cfg)["BR"] == 0.0


def test_ttc_and_act_metrics_filter_speed_and_horizon():
    # Tick 1: lead car stopped 20 m ahead of the AV at 10 m/s: TTC = ACT = 1.5 s. Tick 2: 60 m ahead
    # (gap 55 m: TTC 5.5 s, dropped). Tick 3: AV at 2 m/s (< 3 m/s: tick not judged). A car 100 m away
    # is outside the 50 m radius.
    av = track(0, "av", x=[0.0, 0.0, 0.0], speed=[10.0, 10.0, 2.0])
    lead = track(1, "cbv", x=[20.0, 60.0, 5.5], speed=0.0)
    far = track(2, "background", x=[-100.0, -100.0, -100.0], speed=40.0)
    m = compute_metrics(pd.concat([av, lead, far]), CFG)
    assert m["2D-TTC"] == pytest.approx(1.5)
    assert m["ACT"] == pytest.approx(1.5)


def test_r_is_the_mean_reward_per_cbv_decision_step():
    # Two episodes: CBV 1 earns 2.0 and 4.0 at its two decision steps, CBV 2 earns -3.0 at one (on a tick
    # where it is background again: the step freed its slot); episode 1 has a CBV but no decision step
    # that ended. Every other row's reward is NaN.
    a = track(1, "cbv", np.arange(10.0) * 2.0, y=4.0).assign(reward=np.nan)
    a.loc[[4, 9], "reward"] = [2.0, 4.0]
    b = track(2, "cbv", np.arange(10.0) * 2.0, y=8.0).assign(reward=np.nan, role=["cbv"] * 9 + ["background"])
    b.loc[9, "reward"] = -3.0
    c = track(3, "cbv", np.arange(10.0) * 2.0, y=8.0, episode=1).assign(reward=np.nan)
    avs = [track(0, "av", np.arange(10.0) - 50, episode=e).assign(reward=np.nan) for e in (0, 1)]
    log = pd.concat([avs[0], a, b, avs[1], c])
    assert compute_metrics(log, CFG)["R"] == pytest.approx(1.0)
    per_episode = episode_metrics(log, CFG).set_index("episode")
    assert per_episode.loc[0, ["R", "R.reward", "R.cbv_steps"]].tolist() == [1.0, 3.0, 3.0]
    assert math.isnan(per_episode.loc[1, "R"]) and per_episode.loc[1, "R.cbv_steps"] == 0.0
    # A log from before rewards were recorded: R is undefined, the parts are zero.
    assert math.isnan(compute_metrics(log.drop(columns="reward"), CFG)["R"])


def _hand_made_runs() -> pd.DataFrame:
    """Three episodes with collisions, off-road ticks, braking, a blocked AV and conflicts."""
    crashed = np.arange(1, 41) >= 30
    on_road = np.ones(40, bool)
    on_road[5:12] = False
    speed = 10.0 + np.cumsum(np.r_[0.0, np.where(np.arange(1, 40) == 20, -5.0, 1.0)] * DT)
    slow = np.r_[np.full(10, 10.0), np.full(60, 0.5)]  # blocked for 6 s
    episodes = [
        [track(0, "av", np.arange(40) * 1.0 - 30, speed=10.0), track(1, "cbv", np.arange(40) * 2.0, crashed=crashed),
         track(2, "background", np.arange(40) * 0.5 + 10)],  # the AV closes in on it: conflicts
        [track(0, "av", np.cumsum(slow) * DT, speed=slow, episode=1),
         track(3, "cbv", np.cumsum(speed) * DT + 8, speed=speed, y=4.0, on_road=on_road, episode=1),
         track(4, "background", np.arange(40) * 3.0, y=8.0, episode=1)],
        [track(0, "av", np.arange(40) * 1.0, speed=10.0, episode=2),
         track(5, "cbv", np.arange(40) * 0.75 + 25, episode=2), track(6, "cbv", np.arange(40) * 1.0, y=4.0, episode=2)],
    ]
    log = pd.concat([t for e in episodes for t in e], ignore_index=True)
    log["reward"] = np.where((log.role == "cbv") & (log.tick % 5 == 0), np.sin(log.index.to_numpy()), np.nan)
    return log


def test_episode_parts_pool_to_the_run_value_and_episodes_stand_alone():
    log = _hand_made_runs()
    run = compute_metrics(log, CFG)
    per_episode = episode_metrics(log, CFG)
    assert tuple(per_episode.columns) == episode_columns()
    assert per_episode.episode.tolist() == [0, 1, 2] and per_episode.seed.tolist() == [1000, 1001, 1002]
    for m in REGISTRY:
        alone = [compute_metrics(log[log.episode == e], CFG)[m.key] for e in range(3)]
        np.testing.assert_allclose(per_episode[m.key], alone, rtol=0, atol=0, err_msg=m.key)
        if m.parts is None:
            continue
        num, den, scale = (per_episode[c] for c in m.part_columns)
        assert run[m.key] == pytest.approx(scale[0] * num.sum() / den.sum(), rel=1e-12), m.key
        defined = den > 0
        np.testing.assert_allclose(per_episode[m.key][defined], (scale * num / den)[defined], rtol=1e-12)
    assert run["CPK"] > 0 and run["ORR"] > 0 and run["UC"] > 0 and run["BR"] > 0 and run["2D-TTC"] > 0


def test_undefined_metrics_are_nan_with_a_warning(caplog):
    log = pd.concat([track(0, "av", np.arange(10.0) * 2.0, speed=20.0),
                     track(1, "background", np.arange(10.0) * 2.0 + 200.0, speed=20.0)])
    with caplog.at_level(logging.WARNING, logger="forsim.metrics"):
        m = compute_metrics(log, CFG)
    assert list(m) == list(metric_keys())
    for key in ("S-SW", "S-WD", "A-SW", "CPK", "RP", "ORR", "UC", "2D-TTC", "ACT"):
        assert math.isnan(m[key]), key
    assert m["BR"] == 0.0
    assert "no CBV tick" in caplog.text and "2D-TTC" in caplog.text


def test_metrics_of_a_real_evaluation_log(tiny_cfg, one_thread):
    from forsim.envs.batched import make_batched_env
    from forsim.evaluate import run_episodes
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    torch.manual_seed(0)
    # Untrained with random heads: any policy will do, but exact constant-acceleration anchors could keep
    # every CBV speed equal over the short episode.
    planner = varied_heads(Planner.from_cfg(tiny_cfg.model, dt=float(tiny_cfg.env.dt))).eval()
    env = make_batched_env(tiny_cfg, 1, duration=2.0)
    log = run_episodes(env, TrafficPolicy(planner, tiny_cfg.model), [500_000], progress=False)
    m = compute_metrics(log, tiny_cfg.metrics)
    assert 0.0 < m["S-SW"] <= 1.0 and m["S-WD"] >= 0.0 and m["RP"] > 0.0
    assert 0.0 <= m["ORR"] <= 100.0 and 0.0 <= m["UC"] <= 100.0 and m["BR"] == 0.0
