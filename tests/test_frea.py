"""algo=frea: the reachability target and expectile loss, the advantage switch, the observation of a known
scene, the direct-control env, the feasibility cache, config checks, and a tiny run end to end."""

from __future__ import annotations

import logging
import math

import pandas as pd
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from forsim.config import ConfigError, validate
from forsim.envs.batched import GROUP, make_batched_env
from forsim.frea.feasibility import (
    FeasibilityModel,
    expectile_loss,
    feasibility_path,
    feasibility_stage,
    reachability_target,
    train_feasibility,
)
from forsim.frea.observation import av_observation, av_violates, cbv_observation, goal_point
from forsim.frea.reward import FREAReward
from forsim.frea.switch import feasibility_advantage, normalize, shaped_reward, switched_advantage
from forsim.scene import MAX_BRANCHES, ROLE_AV, ROLE_BACKGROUND, ROLE_CBV, ROLE_PAD, ROUTE_LANES, AgentFeature, Scene

from .conftest import compose_cfg


def frea_cfg(cache_dir, *overrides):
    return compose_cfg("experiment=frea", "budget=tiny", f"cache_dir={cache_dir}", *overrides)


# --- feasibility: target and loss ------------------------------------------------------------------


def test_reachability_target_by_hand():
    gamma = 0.98
    h = torch.tensor([[-1.0], [-1.0], [18.0], [-1.0]])
    v_next = torch.tensor([[-3.0], [5.0], [0.0], [5.0]])
    done = torch.tensor([[False], [False], [False], [True]])
    y = reachability_target(h, v_next, done, gamma)
    # (1 - g) h + g max(h, V'): safe and V' below h -> h; V' above h -> mostly V'; unsafe -> h; done -> h.
    expected = torch.tensor([[0.02 * -1 + 0.98 * -1], [0.02 * -1 + 0.98 * 5], [0.02 * 18 + 0.98 * 18], [-1.0]])
    torch.testing.assert_close(y, expected)


def test_expectile_loss_weights_negative_residuals_by_the_expectile():
    diff = torch.tensor([-2.0, 1.0, 0.0, 3.0])
    torch.testing.assert_close(expectile_loss(diff, 0.9), torch.tensor([0.9 * 4, 0.1 * 1, 0.0, 0.1 * 9]))


@pytest.mark.slow
def test_value_fitted_offline_separates_states_that_lead_to_a_violation(cache_dir, one_thread):
    """Synthetic transitions on a 2-number state: x > 0 ends in a violation (h = M, done), x < 0 stays
    safe (s' = s); the fitted V_h is positive (outside the LFR) on the first and not on the second. A short
    discount and a fast target (gamma 0.5, tau 0.1) let the safe states' bootstrapped value settle quickly."""
    torch.manual_seed(0)
    cfg = frea_cfg(cache_dir, "budget.frea.feasibility.updates=600", "algo.feasibility.batch_size=64",
                   "algo.feasibility.optimizer.lr=3e-3", "algo.feasibility.gamma=0.5", "algo.feasibility.tau=0.1",
                   "algo.feasibility.hidden=[32,32]")
    x = (torch.rand(256, 1) + 0.5) * torch.where(torch.rand(256, 1) < 0.5, -1.0, 1.0)  # |x| in [0.5, 1.5]
    state = torch.cat([x, torch.randn(256, 1)], dim=-1)
    unsafe = x > 0
    data = TensorDict(state=state, action=torch.zeros(256, 2), next_state=state.clone(),
                      h=torch.where(unsafe, 18.0, -1.0), done=unsafe, batch_size=[256])
    model, _ = train_feasibility(cfg, data)
    with torch.no_grad():
        value = model.value(state)
    assert (value[unsafe] > 0).all() and (value[~unsafe] <= 0).all()


def test_soft_update_moves_the_target_by_tau():
    model = FeasibilityModel(18, 2, (8,))
    with torch.no_grad():
        for p in model.q1.parameters():
            p.add_(1.0)
    before = [p.clone() for p in model.q1_target.parameters()]
    model.soft_update(0.25)
    for b, t, q in zip(before, model.q1_target.parameters(), model.q1.parameters(), strict=True):
        torch.testing.assert_close(t, 0.75 * b + 0.25 * q)


# --- the advantage switch --------------------------------------------------------------------------


def test_advantage_switch_on_a_hand_made_trajectory():
    """V_h(s) and V_h(s') along 5 steps: inside, leaving, outside, outside and coming back, inside. Only
    steps that start and end inside the LFR keep the reward advantage."""
    value = torch.tensor([-1.0, -1.0, 2.0, 3.0, -1.0])[:, None]
    next_value = torch.tensor([-1.0, 2.0, 3.0, -1.0, -1.0])[:, None]
    a_r = torch.tensor([10.0, 11.0, 12.0, 13.0, 14.0])[:, None]
    a_h = -a_r
    out = switched_advantage(a_r, a_h, value, next_value)
    torch.testing.assert_close(out[:, 0], torch.tensor([10.0, -11.0, -12.0, -13.0, 14.0]))


def test_feasibility_advantage_is_gae_of_v_minus_q_hat_by_hand():
    gamma, lmbda, unsafe = 0.5, 1.0, 18.0
    value = torch.tensor([1.0, 20.0, 2.0])[:, None]
    next_value = torch.tensor([4.0, 2.0, 1.0])[:, None]
    violated = torch.tensor([False, True, False])[:, None]
    next_violated = torch.tensor([False, False, False])[:, None]
    done = torch.tensor([False, False, True])[:, None]
    adv = feasibility_advantage(value, next_value, violated, next_violated, done, gamma, lmbda, unsafe)
    # delta = V - Q_hat, Q_hat = max(M, V') at step 1 (the constraint holds again after it): 20 - 18 = 2.
    delta = torch.tensor([1.0 - 4.0, 20.0 - 18.0, 2.0 - 1.0])
    a2 = delta[2]
    a1 = delta[1] + gamma * lmbda * a2
    a0 = delta[0] + gamma * lmbda * a1
    torch.testing.assert_close(adv[:, 0], torch.stack([a0, a1, a2]))
    # A done step cuts the recursion.
    cut = feasibility_advantage(value, next_value, violated, next_violated, torch.tensor([[False], [True], [True]]),
                                gamma, lmbda, unsafe)
    torch.testing.assert_close(cut[:, 0], torch.stack([delta[0] + gamma * delta[1], delta[1], delta[2]]))


def test_normalize_over_the_mask_and_reward_shaping():
    x = torch.tensor([1.0, 3.0, 100.0])
    out = normalize(x, torch.tensor([True, True, False]))
    # mean 2, (unbiased) std sqrt(2), as FREA's torch.std: (x - 2) / (sqrt(2) + 1e-5); unmasked -> 0.
    torch.testing.assert_close(out, torch.tensor([-1.0, 1.0, 0.0]) / (2**0.5 + 1e-5))
    shaped = shaped_reward(torch.tensor([1.0, 1.0, 1.0]), torch.tensor([-2.0, 4.0, 20.0]), 8.0)
    torch.testing.assert_close(shaped, torch.tensor([1.0, 0.5, 0.0]))


def test_reward_progress_goal_and_collisions():
    r = FREAReward()
    d = torch.tensor([10.0, 10.0, 3.0, 5.0, 5.0])
    d_next = torch.tensor([9.5, 13.0, 1.5, 5.0, 5.0])
    present = torch.tensor([True, True, True, True, True])
    collision = torch.tensor([False, False, False, True, True])
    hit_av = torch.tensor([False, False, False, True, False])
    out = r(d, d_next, present, collision, hit_av)
    torch.testing.assert_close(out, torch.tensor([0.5, -1.0, 1.0 + 15.0, 0.0, -15.0]))


# --- observation of a known scene ------------------------------------------------------------------


def known_scene(turn: bool = False) -> Scene:
    """Four agents on a hand-made road: the AV at (10, 0) heading +x at 20 m/s, a CBV at (30, 4) heading
    0.1 rad at 25 m/s, a background vehicle at (40, 4), one padded row. Lane 0 runs along y = 0 from x = 0
    (to x = 100, or with ``turn`` to x = 14, where lane 1 turns to +y); the AV's route is lane 0 (then 1)."""
    N, H, L, P = 4, 2, 2, 60
    agents = torch.zeros(N, H, len(AgentFeature))
    rows = [(10.0, 0.0, 0.0, 20.0, 5.0, 2.0), (30.0, 4.0, 0.1, 25.0, 4.0, 1.8), (40.0, 4.0, 0.0, 15.0, 5.0, 2.0)]
    for i, (x, y, yaw, v, length, width) in enumerate(rows):
        agents[i, :, [AgentFeature.X, AgentFeature.Y, AgentFeature.YAW, AgentFeature.SPEED,
                      AgentFeature.LENGTH, AgentFeature.WIDTH]] = torch.tensor([x, y, yaw, v, length, width])
    valid = torch.zeros(N, H, dtype=torch.bool)
    valid[:3] = True
    lanes = torch.zeros(L, P, 2)
    point_valid = torch.zeros(L, P, dtype=torch.bool)
    if turn:
        lanes[0, :8, 0] = torch.arange(8) * 2.0  # x = 0 .. 14
        point_valid[0, :8] = True
        lanes[1, :30, 0] = 14.0
        lanes[1, :30, 1] = torch.arange(30) * 2.0
        point_valid[1, :30] = True
    else:
        lanes[0, :51, 0] = torch.arange(51) * 2.0
        point_valid[0, :51] = True
    route = torch.full((N, ROUTE_LANES), -1)
    route[0, 0] = 0
    if turn:
        route[0, 1] = 1
    return Scene(
        agents=agents, agent_valid=valid, role=torch.tensor([ROLE_AV, ROLE_CBV, ROLE_BACKGROUND, ROLE_PAD]),
        cbv_slot=torch.tensor([-1, 0, -1, -1]), agent_id=torch.tensor([0, 7, 3, -1]), lanes=lanes,
        lane_point_valid=point_valid, lane_valid=point_valid.any(-1), lane_width=torch.full((L,), 4.0),
        lane_speed_limit=torch.full((L,), 30.0), lane_left=torch.full((L,), -1), lane_right=torch.full((L,), -1),
        lane_successor=torch.tensor([1 if turn else -1, -1]), lane_branches=torch.full((L, MAX_BRANCHES), -1),
        lane_s0=torch.zeros(L), lane_length=torch.tensor([14.0 if turn else 100.0, 58.0]), time=torch.tensor(0.0),
        agent_route=route, batch_size=[])


def test_goal_point_follows_the_avs_route():
    xy, yaw = goal_point(known_scene(), 8.0)
    torch.testing.assert_close(xy, torch.tensor([18.0, 0.0]))
    assert abs(float(yaw)) < 1e-6
    # Past the first lane's end (at x = 14) the route turns to +y: 10 + 8 - 14 = 4 m up lane 1.
    xy, yaw = goal_point(known_scene(turn=True), 8.0)
    torch.testing.assert_close(xy, torch.tensor([14.0, 4.0]))
    assert abs(float(yaw) - math.pi / 2) < 1e-6


def test_cbv_observation_of_a_known_scene():
    scene = known_scene()
    goal_xy, goal_yaw = goal_point(scene, 8.0)
    obs = cbv_observation(scene, torch.tensor([1, -1]), goal_xy, goal_yaw)
    assert obs.shape == (2, 24)
    c, s = math.cos(0.1), math.sin(0.1)

    def rel(x, y):  # world point in the CBV's frame (at (30, 4), heading 0.1)
        return [c * (x - 30) + s * (y - 4), -s * (x - 30) + c * (y - 4)]

    expected = torch.tensor([
        [0.0, 0.0, 4.0, 1.8, 0.0, 25.0],                 # the CBV itself
        [*rel(10, 0), 5.0, 2.0, -0.1, 20.0],            # the AV
        [*rel(40, 4), 5.0, 2.0, -0.1, 15.0],            # its nearest other vehicle
        [*rel(18, 0), 2.0, 2.0, -0.1, math.hypot(12, 4)],  # the goal [x, y, 2, 2, rel_yaw, distance]
    ]).flatten()
    torch.testing.assert_close(obs[0], expected, atol=1e-5, rtol=0)
    assert not obs[1].any(), "an empty slot observes zeros"


def test_av_observation_and_constraint_of_a_known_scene():
    scene = known_scene()
    obs = av_observation(scene, 2)
    expected = torch.tensor([[0.0, 0.0, 5.0, 2.0, 0.0, 20.0], [20.0, 4.0, 4.0, 1.8, 0.1, 25.0],
                             [30.0, 4.0, 5.0, 2.0, 0.0, 15.0]]).flatten()
    torch.testing.assert_close(obs, expected, atol=1e-5, rtol=0)
    assert not av_violates(scene, 0.1)
    # A vehicle 0.05 m behind the AV's rear bumper violates the 0.1 m constraint; 0.2 m does not.
    for gap, violated in ((0.05, True), (0.2, False)):
        near = known_scene()
        near.agents[2, :, AgentFeature.X] = 10.0 - 5.0 - gap
        near.agents[2, :, AgentFeature.Y] = 0.0
        assert bool(av_violates(near, 0.1)) is violated, gap


# --- env, stages, config ---------------------------------------------------------------------------


def test_direct_control_env_applies_the_cbvs_acceleration(cache_dir, one_thread):
    cfg = frea_cfg(cache_dir)
    env = make_batched_env(cfg, batch=1, world="highway_env")
    check_env_specs(env)
    assert env.action_spec[GROUP, "action"].shape == (1, cfg.env.n_cbv, 2)
    world = env.world.worlds[0]
    speeds = {}
    for acc in (3.0, -3.0):
        td = env.start([0], [0])
        vid = int(td[GROUP, "vehicle_id"][0, 0])
        assert vid >= 0
        td[GROUP, "action"] = torch.tensor([[[acc, 0.0]] * cfg.env.n_cbv]) * 10  # clipped to the limits
        v0 = world.vehicle(vid).speed
        env.step(td)
        speeds[acc] = world.vehicle(vid).speed - v0
    # 0.5 s at +-3 m/s^2 (highway-env clips speeds to its own bounds, so at most 1.5 m/s each way).
    assert speeds[3.0] > 1.0 and speeds[-3.0] < -1.0


@pytest.mark.slow
def test_direct_control_on_the_batched_world_drives_each_worlds_cbvs(cache_dir, one_thread):
    """world=torch: the action [E, n, 2] is clipped to the limits and held over the step, world by world, and the
    FREA policy acts on every world's slots at once."""
    from forsim.envs.batched import make_batched_env
    from forsim.frea.policy import FREAPolicy, make_actor

    cfg = frea_cfg(cache_dir, "world=torch")
    env = make_batched_env(cfg, batch=2)
    check_env_specs(env)
    assert env.action_spec[GROUP, "action"].shape == (2, cfg.env.n_cbv, 2)
    speeds = {}
    for acc in (3.0, -3.0):
        td = env.start([0, 1], [0, 1])
        held = td[GROUP, "mask"]
        assert held[:, 0].all()
        vid = td[GROUP, "vehicle_id"][:, 0]
        v0 = env.world.traffic.speed[torch.arange(2), vid]
        td[GROUP, "action"] = torch.tensor([acc, 0.0]).expand(2, cfg.env.n_cbv, 2) * 10  # clipped to the limits
        env.step(td)
        speeds[acc] = env.world.traffic.speed[torch.arange(2), vid] - v0
    # 0.5 s at +-3 m/s^2: 1.5 m/s each way in both worlds (the batched world clips speed as highway-env does).
    assert (speeds[3.0] > 1.0).all() and (speeds[-3.0] < -1.0).all()
    policy = FREAPolicy(make_actor(cfg.algo.policy.hidden), (3.0, 0.3), float(cfg.algo.goal_distance), "greedy")
    td = policy(env.start([0, 1], [0, 1]))
    assert td[GROUP, "observation"].shape == (2, cfg.env.n_cbv, 24)
    control = td[GROUP, "action"]
    assert (control[..., 0].abs() <= 3.0).all() and (control[..., 1].abs() <= 0.3).all()
    assert (control[~td[GROUP, "mask"]] == 0).all()


@pytest.mark.slow
def test_feasibility_cache_of_another_config_is_rebuilt_with_a_message(cache_dir, caplog, one_thread):
    cfg = frea_cfg(cache_dir)
    feasibility_stage(cfg, progress=False)
    path = feasibility_path(cfg)
    entry = torch.load(path, weights_only=False)
    entry["key"]["feasibility"]["delta"] = 0.5  # as if made with another delta
    torch.save(entry, path)
    with caplog.at_level(logging.WARNING):
        feasibility_stage(cfg, progress=False)
    assert "made for another config (differs in: feasibility)" in caplog.text
    assert torch.load(path, weights_only=False)["key"]["feasibility"]["delta"] == 0.1


@pytest.mark.slow
def test_feasibility_cache_ignores_the_run_seed(cache_dir):
    assert feasibility_path(frea_cfg(cache_dir, "seed=0")) == feasibility_path(frea_cfg(cache_dir, "seed=2"))
    assert feasibility_path(frea_cfg(cache_dir)) != feasibility_path(frea_cfg(cache_dir, "algo.feasibility.delta=0.5"))


@pytest.mark.parametrize("override, key", [
    ("algo.feasibility_mode=penalty", "algo.feasibility_mode"),
    ("algo.control_limits.steering=0", "algo.control_limits.steering"),
    ("algo.feasibility.expectile=1.5", "algo.feasibility.expectile"),
    ("budget.frea.steps_per_iteration=0", "budget.frea.steps_per_iteration"),
    ("budget.frea.steps_per_iteration=15", "budget.frea.torch.worlds"),  # 2 worlds on world=torch
    ("budget.frea.torch.worlds=0", "budget.frea.torch.worlds"),
])
def test_bad_frea_values_are_refused_naming_the_key(cache_dir, override, key):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        validate(frea_cfg(cache_dir, override))


def test_the_batched_world_has_its_own_frea_budget(cache_dir):
    """budget.frea.torch's keys replace budget.frea's on world=torch only (small: FREA's 2048-step buffer from 64
    worlds at once), and the feasibility cache entry differs with the world."""
    from forsim.frea.feasibility import frea_budget

    torch_cfg, env_cfg = (compose_cfg("experiment=frea", f"world={w}", f"cache_dir={cache_dir}")
                          for w in ("torch", "highway_env"))
    on_torch, on_env = frea_budget(torch_cfg), frea_budget(env_cfg)
    small = env_cfg.budget.frea
    assert on_env == {"feasibility": dict(small.feasibility), "iterations": small.iterations,
                      "steps_per_iteration": small.steps_per_iteration, "worlds": 1}
    assert on_torch == {"feasibility": dict(small.torch.feasibility), "iterations": small.torch.iterations,
                        "steps_per_iteration": small.torch.steps_per_iteration, "worlds": small.torch.worlds}
    assert feasibility_path(torch_cfg) != feasibility_path(env_cfg)


@pytest.mark.slow
def test_feasibility_modes_choose_the_advantage_and_reward(cache_dir, tmp_path, one_thread):
    """One collected batch through the trainer of each mode (the same critic init): none normalises A_r;
    adv keeps it exactly where V_h(s) <= 0 and V_h(s') <= 0; rs subtracts clamp(V_h(s'), 0, 8) / 8."""
    from forsim.frea.ppo import FREATrainer

    feasibility = feasibility_stage(frea_cfg(cache_dir), progress=False)
    rows = {}
    for mode in ("none", "adv", "rs"):
        torch.manual_seed(0)
        cfg = frea_cfg(cache_dir, f"algo.feasibility_mode={mode}")
        trainer = FREATrainer(cfg, feasibility, tmp_path, progress=False)
        if mode == "none":
            batch = trainer.collect(0)
        rows[mode] = trainer.rows(batch)[0]
    none, adv, rs = rows["none"], rows["adv"], rows["rs"]
    assert len(none) > 0
    a_r = none["value_target"] - none["state_value"]
    torch.testing.assert_close(none["advantage"], (a_r - a_r.mean()) / (a_r.std() + 1e-5))
    inside = (adv["value_h"] <= 0) & (adv["next_value_h"] <= 0)
    torch.testing.assert_close(adv["advantage"][inside], none["advantage"][inside])
    penalty = none["next_value_h"].clamp(0, 8) / 8
    torch.testing.assert_close(rs["next", "reward"], none["next", "reward"] - penalty)


@pytest.mark.slow
def test_tiny_frea_runs_end_to_end_and_writes_every_metric(cache_dir, tmp_path, caplog, one_thread):
    from forsim.device import StrictPlacement
    from forsim.evallog import read_eval_log
    from forsim.evaluate import eval_episodes
    from forsim.metrics import metric_keys
    from forsim.rows import IDENTITY, row_of
    from forsim.run import run
    from forsim.rundir import is_complete

    cfg = frea_cfg(cache_dir, "others=constant_action")
    with caplog.at_level(logging.INFO, logger="forsim"), StrictPlacement():  # and every tensor on cfg.device
        out = run(cfg, tmp_path)
    assert "rollout=aligned and others=constant_action are recorded but not used" in caplog.text
    assert "demos=human and model=small are recorded but not used" in caplog.text
    metrics = pd.read_csv(tmp_path / "metrics.csv")
    assert list(metrics.columns) == [*metric_keys(), *IDENTITY]
    assert is_complete(tmp_path, metric_keys(), IDENTITY)[0]
    assert metrics[["CPK", "ORR", "RP", "R"]].notna().all(axis=None)  # 2D-TTC may be NaN in one short episode
    assert metrics.algo[0] == "frea" and metrics.experiment[0] == "frea"
    # read as the tables read it: an empty cell (v_max: the lane's bound) is None
    identity = {k: None if pd.isna(v) else v for k, v in metrics.iloc[0].to_dict().items()}
    assert row_of("I", identity).key == "frea"
    assert out["episodes"] == eval_episodes(cfg) == cfg.budget.eval.episodes == 2  # the default world: torch (tiny: 2)
    scalars = tmp_path / "finetune" / "scalars"
    for name in ("frea/reward_mean", "frea/unsafe_ratio", "loss_objective", "loss_critic", "loss_entropy"):
        values = pd.read_csv(scalars / f"{name}.csv", header=None)[1]
        assert len(values) == cfg.budget.frea.iterations and values.map(math.isfinite).all(), name  # tiny: same
    log = read_eval_log(tmp_path)
    # The ticks a CBV drove: its row's role is the one after the step, so a vehicle chosen at a step's end is
    # logged as a CBV for that step though IDM drove it; take the rows of vehicles already CBVs a step before.
    frames = round(cfg.env.decision_period / cfg.env.dt)
    held = log[log.role == "cbv"].set_index(["episode", "agent_id", "tick"]).index
    before = pd.MultiIndex.from_arrays([log.episode, log.agent_id, log.tick - frames])
    cbv = log[(log.role == "cbv") & before.isin(held)]
    assert len(cbv) and cbv.acc.abs().max() <= cfg.algo.control_limits.acceleration + 1e-6
