"""The fidelity instrument (forsim.fidelity, python -m forsim.bench fidelity): Stage A's errors on a state whose
real future is known by hand, the measures on synthetic groups with known answers, the real collisions of a
hand-made window, and copies of the batched world that step bit for bit as their originals."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import step_mdp

from forsim.config import compose
from forsim.fidelity.measures import (
    MEASURES,
    TIME_BINS,
    collision_parts,
    difference,
    estimate,
    sign_parts,
    spearman_within,
    stage_a_parts,
    stage_b_parts,
)
from forsim.fidelity.real import real_collisions, shifted
from forsim.rollout.center import PerfectTracking
from forsim.rollout.others import ConstantAction
from forsim.scene import AgentFeature as AF

from .conftest import stepped_batched_env
from .test_rollout import DT, T, make_sim, road_scene, straight_candidates

# --- Stage A on a hand-made state ------------------------------------------------------------------------------

LEAD_BRAKE = 2.0  # [m/s^2]
# The AV far behind on lane 1; the CBV on lane 0 at 20 m/s; its lead 60 m ahead at 20 m/s, braking.
BRAKING = [(-80.0, 4.0, 0.0, 20.0, 0.0, 0.0), (0.0, 0.0, 0.0, 20.0, 0.0, 0.0),
           (60.0, 0.0, 0.0, 20.0, -LEAD_BRAKE, 0.0)]


def _braking_future() -> torch.Tensor:
    """``[N, T, F]``: the real future, by hand: the AV at constant speed, the CBV and its lead both braking at
    LEAD_BRAKE (the CBV's policy re-planned when its lead braked)."""
    t = (torch.arange(T) + 1) * DT
    future = torch.zeros(3, T, len(AF))
    for n, (x0, y0, _, v0, a, _) in enumerate(BRAKING):
        acc = -LEAD_BRAKE if n == 1 else a
        future[n, :, AF.X] = x0 + v0 * t + 0.5 * acc * t**2
        future[n, :, AF.Y] = y0
        future[n, :, AF.SPEED] = v0 + acc * t
        future[n, :, AF.LENGTH], future[n, :, AF.WIDTH] = 5.0, 2.0
    return future


def test_stage_a_errors_equal_the_hand_computed_values_for_a_braking_lead():
    cfg = compose(["model=small"])
    scene = torch.stack([road_scene(BRAKING)])
    center = torch.ones(1, dtype=torch.long)
    candidate = straight_candidates(0.0, 0.0, [20.0], [0.0])[None]  # [1, 1, T, 6]: on at 20 m/s
    sim = make_sim(cfg, PerfectTracking(), ConstantAction())
    out = sim.rollout(scene, center, candidate, torch.zeros(1, 1, dtype=torch.long), torch.ones(1, 1, dtype=bool))
    out = out[:, 0]
    future = _braking_future()[None]
    virtual = {k: out[k] for k in ("center_states", "agents", "collision", "returns")}
    real = dict(future=future, future_valid=torch.ones(1, 3, T, dtype=torch.bool), center=center,
                collision=torch.zeros(1, T, dtype=torch.bool), returns=out["returns"],
                current=scene.current, present=scene.current_valid)
    parts = stage_a_parts(virtual, real, DT)
    t = (np.arange(T) + 1) * DT
    braking_gap = 0.5 * LEAD_BRAKE * t**2  # [m] constant speed against braking, per frame
    # the CBV: perfect tracking of the 20 m/s candidate, against its real braking
    assert estimate(parts, MEASURES["A"]["cbv_ade"]).value == pytest.approx(braking_gap.mean(), abs=1e-4)
    assert estimate(parts, MEASURES["A"]["cbv_fde"]).value == pytest.approx(braking_gap[-1], abs=1e-4)
    # constant velocity: exact for the AV, the braking gap for the lead, over both agents' frames
    assert estimate(parts, MEASURES["A"]["others_cv_ade"]).value == pytest.approx(braking_gap.sum() / (2 * T), abs=1e-4)
    # constant action holds the lead's braking: only the bicycle's discretisation is left
    assert estimate(parts, MEASURES["A"]["others_ade"]).value < 0.1 * braking_gap.sum() / (2 * T)
    assert parts.loc[0, "virtual"] == 0 and parts.loc[0, "real"] == 0  # 60 m: nobody collides
    assert estimate(parts, MEASURES["A"]["return_mae"]).value == 0.0  # the same returns given


def test_collision_counts_by_time_to_the_real_collision():
    virtual = torch.zeros(4, T, dtype=torch.bool)
    real = torch.zeros(4, T, dtype=torch.bool)
    real[0, 4] = True     # 0.5 s ahead, seen virtually
    virtual[0, 30] = True
    real[1, 14] = True    # 1.5 s, missed
    real[2, 29] = True    # 3.0 s, seen
    virtual[2, 10] = True
    virtual[3, 5] = True  # a false alarm
    parts = pd.DataFrame(collision_parts(virtual, real, DT))
    assert estimate(parts, MEASURES["A"]["recall"]).value == pytest.approx(2 / 3)
    assert estimate(parts, MEASURES["A"]["precision"]).value == pytest.approx(2 / 3)
    (a, b), (c, d), (e, f) = TIME_BINS
    assert estimate(parts, MEASURES["A"][f"recall_{a:g}_{b:g}s"]).value == 1.0
    assert estimate(parts, MEASURES["A"][f"recall_{c:g}_{d:g}s"]).value == 0.0
    assert estimate(parts, MEASURES["A"][f"recall_{e:g}_{f:g}s"]).value == 1.0


# --- Stage B's measures on synthetic groups ---------------------------------------------------------------------


def test_spearman_within_each_group_over_the_valid_candidates():
    virtual = torch.tensor([[1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 3.0, 9.0], [1.0, 1.0, 1.0, 1.0]])
    real = torch.tensor([[10.0, 20.0, 30.0, 40.0], [4.0, 3.0, 2.0, 1.0], [1.0, 3.0, 2.0, -50.0], [1.0, 2.0, 3.0, 4.0]])
    valid = torch.tensor([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 1, 0], [1, 1, 1, 1]], dtype=torch.bool)
    rho = spearman_within(virtual, real, valid)
    assert rho[0] == pytest.approx(1.0) and rho[1] == pytest.approx(-1.0)
    assert rho[2] == pytest.approx(0.5)  # ranks (1, 2, 3) against (1, 3, 2); the invalid 4th is left out
    assert math.isnan(rho[3])  # constant virtual returns: no ranking to compare


def test_sign_agreement_is_against_the_real_group_relative_advantage():
    virtual_adv = torch.tensor([[-1.0, -0.5, 0.5, 1.0, 9.0]])
    real_returns = torch.tensor([[4.0, 1.0, 2.0, 9.0, -100.0]])  # mean 4 over the valid four: signs (0, -, -, +)
    valid = torch.tensor([[1, 1, 1, 1, 0]], dtype=torch.bool)
    agree, signed = sign_parts(virtual_adv, real_returns, valid)
    # real advantages (0, -, -, +): the 0 is not signed; virtual (-, +, +) on the signed ones: 2 of 3 agree
    assert signed.tolist() == [3.0] and agree.tolist() == [2.0]


def test_stage_b_parts_and_paired_differences():
    S, G = 6, 4
    real = torch.arange(G, dtype=torch.float32).expand(S, G)
    valid = torch.ones(S, G, dtype=torch.bool)
    no = torch.zeros(S, G, T, dtype=torch.bool)
    from forsim.reward import group_advantage

    def parts(virtual):
        return stage_b_parts(dict(returns=virtual, advantages=group_advantage(virtual, valid), collision=no,
                                  valid=valid),
                             dict(returns=real, returns_aligned=real, returns_tracking=-real, collision=no), DT)

    same, reversed_ = parts(real.clone()), parts(-real)
    assert estimate(same, MEASURES["B"]["rho"]).value == pytest.approx(1.0)
    assert estimate(same, MEASURES["B"]["rho_real_tracking"]).value == pytest.approx(-1.0)
    assert estimate(same, MEASURES["B"]["sign_agreement"]).value == 1.0
    assert estimate(reversed_, MEASURES["B"]["sign_agreement"]).value == 0.0
    d = difference(same, reversed_, MEASURES["B"]["rho"])
    assert d.value == pytest.approx(2.0) and d.low == pytest.approx(2.0) and d.high == pytest.approx(2.0)
    assert math.isnan(estimate(same, MEASURES["B"]["recall"]).value)  # no real collision: undefined, said so
    assert "no unit" in estimate(same, MEASURES["B"]["recall"]).reason


def test_each_scenario_is_measured_on_its_own_units_and_paired_within_them():
    """On env=mix every unit names its episode's scenario: a scenario's summary is the measure over its units alone,
    and the bench's paired differences pair the same units of both pairs within it."""
    from forsim.bench.fidelity import differences
    from forsim.fidelity import WHOLE, FidelityResult, scenario_parts, summary

    # Six (state, CBV) rows: the roundabout's 3 with ADE 1, 2, 3 m (pair a) and 2, 4, 6 m (pair b); the highway's
    # 3 with 10 m (a) and 10 m (b).
    def rows(ade):
        return pd.DataFrame(dict(cbv_ade=ade, has_future=1.0, hit=0.0, real=0.0, virtual=0.0, others_err=0.0,
                                 others_n=1.0, scenario=["roundabout"] * 3 + ["highway"] * 3))

    parts = {"A": {"trajectory_tracking+constant_action": rows([2.0, 4.0, 6.0, 10.0, 10.0, 10.0]),
                   "aligned+stepwise": rows([1.0, 2.0, 3.0, 10.0, 10.0, 10.0])}, "B": {}}
    ade = lambda table, pair: float(table[(table.pair == pair) & (table.measure == "cbv_ade")].value.iloc[0])  # noqa: E731
    result = FidelityResult(parts, summary(parts["A"], "A", ["cbv_ade"]),
                            dict(scenarios=["highway", "roundabout"]))
    assert ade(result.summary, "aligned+stepwise") == pytest.approx(36 / 6)
    by = result.by_scenario()
    assert list(dict.fromkeys(by.scenario)) == ["highway", "roundabout"]
    assert ade(by[by.scenario == "roundabout"], "aligned+stepwise") == pytest.approx(2.0)
    assert ade(by[by.scenario == "roundabout"], "trajectory_tracking+constant_action") == pytest.approx(4.0)
    assert ade(by[by.scenario == "highway"], "aligned+stepwise") == pytest.approx(10.0)
    assert len(scenario_parts(parts["A"], WHOLE)["aligned+stepwise"]) == 6

    pairs = {"trajectory_tracking+constant_action": ("trajectory_tracking", "constant_action"),
             "aligned+stepwise": ("aligned", "stepwise")}
    diff = differences(result, pairs, "roundabout").set_index(["stage", "measure"]).loc[("A", "cbv_ade")]
    assert diff.scenario == "roundabout" and diff.value == pytest.approx(-2.0)
    assert diff.low <= -1.0 and diff.high >= -3.0 and diff.low < diff.high  # paired: 1-2, 2-4, 3-6 resampled
    flat = differences(result, pairs, "highway").set_index(["stage", "measure"]).loc[("A", "cbv_ade")]
    assert flat.value == pytest.approx(0.0) and flat.low == pytest.approx(0.0) == flat.high
    one = FidelityResult(parts, result.summary, dict(scenarios=["highway"]))
    assert one.by_scenario().empty  # one scenario: the whole is its table


def test_an_interval_covers_the_value_and_resamples_the_units():
    rng = np.random.default_rng(0)
    parts = pd.DataFrame({"x": rng.normal(1.0, 1.0, 400), "one": np.ones(400)})
    from forsim.fidelity.measures import Measure

    e = estimate(parts, Measure("mean", "x", "one", "", ""))
    assert e.low < e.value < e.high
    assert e.high - e.low == pytest.approx(2 * 1.96 / math.sqrt(400), rel=0.2)  # the mean's standard error


# --- the real side ---------------------------------------------------------------------------------------------


def test_real_collisions_follow_the_vehicle_in_its_slot_within_the_horizon():
    frames, horizon = 5, 20  # 4 decision steps per horizon
    vehicle = torch.tensor([[7, 3], [7, 3], [7, 4], [7, 4], [7, 4], [7, 4]])  # slot 1 changes vehicle at step 2
    collision = torch.zeros(6, 2, dtype=torch.bool)
    collision[2, 0] = True  # vehicle 7 collides during step 2
    collision[3, 1] = True  # vehicle 4 during step 3
    episode = torch.zeros(6, dtype=torch.long)
    hit, known = real_collisions(vehicle, collision, episode, frames, horizon)
    assert hit[0, 0, 14] and hit[1, 0, 9] and hit[2, 0, 4] and hit[0, 0].sum() == 1
    assert not hit[3, 0].any()  # after the collision
    assert not hit[0, 1].any() and not hit[1, 1].any()  # vehicle 3 left the slot: 4's collision is not its own
    assert hit[2, 1, 9] and hit[3, 1, 4]
    # the window saw every horizon from steps 0-2; steps 3-5 only where the collision was seen
    assert known[:3].all() and known[3].tolist() == [False, True] and not known[4:].any()
    # a new episode ends what a row can see
    hit, known = real_collisions(vehicle, collision, torch.tensor([0, 0, 1, 1, 1, 1]), frames, horizon)
    assert not hit[0, 0].any() and not known[0].any()


def test_shifted_plan_is_what_tracking_asks_of_the_pid_later():
    plan = torch.arange(8.0)[:, None].expand(8, 6)
    assert shifted(plan, 3)[:, 0].tolist() == [3, 4, 5, 6, 7, 7, 7, 7]
    assert torch.equal(shifted(plan, 0), plan)


def test_a_cloned_world_steps_bit_identically_to_its_original():
    _, policy, env, td = stepped_batched_env(batch=3, seed=5, steps=3)
    index = [2, 0, 2]
    copies = env.clone(index)
    with pytest.raises(IndexError, match="world indices"):
        env.clone([3])
    assert torch.equal(copies._last["scene", "agents"], td["scene", "agents"][index])
    for _ in range(6):
        td = policy(td)
        action = TensorDict({"agents": TensorDict(action=td["agents", "action"][index], batch_size=[3, 2])},
                            batch_size=[3])
        out, copied = env.step(td), copies.step(action)
        for name in ("x", "y", "yaw", "speed", "acc", "steer", "crashed", "lane", "target_lane", "timer"):
            assert torch.equal(getattr(env.world.traffic, name)[index], getattr(copies.world.traffic, name)), name
        assert torch.equal(env.selector.slots[index], copies.selector.slots)
        assert torch.equal(out["next", "agents", "reward"][index], copied["next", "agents", "reward"])
        assert torch.equal(out["next", "scene", "agents"][index], copied["next", "scene", "agents"])
        td = step_mdp(out)
    # the copies are copies: stepping them left the original's state alone (checked equal above, step by step)
    rows = copies.world.vehicle_rows(torch.tensor([1, 1, 1]), env.frames)
    assert rows.shape == (3, env.frames, len(AF))
    assert torch.equal(rows[:, -1], copies.world.rows()[:, 1])


# --- the bench -------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_bench_prints_both_stages_and_writes_its_files(tmp_path, cache_dir):
    cmd = [sys.executable, "-m", "forsim.bench", "fidelity", "--episodes", "4", "--states", "4", "--pairs",
           "trajectory_tracking+constant_action,aligned+stepwise", "--out", str(tmp_path), "budget=tiny",
           f"cache_dir={cache_dir}"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    for text in ("Stage A", "Stage B", "trajectory_tracking+constant_action (RIFT)", "aligned+stepwise (ForSim)",
                 "most faithful"):
        assert text in res.stdout
    table = pd.read_csv(tmp_path / "fidelity.csv")
    assert set(table.pair) == {"trajectory_tracking+constant_action", "aligned+stepwise"}
    assert set(table.measure[table.stage == "B"]) == set(MEASURES["B"])
    assert (tmp_path / "fidelity.png").stat().st_size > 0
    highway_env = subprocess.run(cmd[:-4] + ["--episodes", "2", "--out", str(tmp_path / "he"), "budget=tiny",
                                             "world=highway_env", f"cache_dir={cache_dir}"],
                                 capture_output=True, text=True, timeout=900)
    assert highway_env.returncode == 0, highway_env.stderr[-3000:]
    assert "Stage B needs world=torch" in highway_env.stdout and "Stage A" in highway_env.stdout
    assert set(pd.read_csv(tmp_path / "he" / "fidelity.csv").stage) == {"A"}
    assert set(table.scenario) == {"all"} and not (tmp_path / "fidelity_scenarios.png").exists()  # one scenario
    assert "decision_period" in (tmp_path / "config.yaml").read_text()
    mix = subprocess.run(cmd[:-4] + ["--episodes", "8", "--out", str(tmp_path / "mix"), "budget=tiny", "env=mix",
                                     f"cache_dir={cache_dir}"], capture_output=True, text=True, timeout=900)
    assert mix.returncode == 0, mix.stderr[-3000:]
    by = pd.read_csv(tmp_path / "mix" / "fidelity.csv")
    scenarios = set(by.scenario) - {"all"}
    assert len(scenarios) >= 2 and scenarios <= {"highway", "merge", "roundabout", "intersection"}
    for name in scenarios:  # each scenario's units are a part of the whole's
        assert f"=== scenario {name} alone ===" in mix.stdout
        own, whole = (by[(by.scenario == s) & (by.stage == "A") & (by.measure == "cbv_ade")].units.iloc[0]
                      for s in (name, "all"))
        assert 0 < own < whole
    assert set(pd.read_csv(tmp_path / "mix" / "fidelity_differences.csv").scenario) >= {"all"}
    assert (tmp_path / "mix" / "fidelity_scenarios.png").stat().st_size > 0
    bad = subprocess.run([sys.executable, "-m", "forsim.bench", "fidelity", "--pairs", "aligned+nothing"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown ['aligned+nothing']" in bad.stderr


@pytest.mark.slow
def test_the_real_q_of_the_executed_candidate_is_what_the_real_world_then_did():
    """Stage B's copy that executes the greedy candidate and re-plans greedily replays the original world: its
    real Q^pi equals the realised return of the original's own future, scored the same way."""
    from forsim.envs.batched import GROUP, make_batched_env
    from forsim.fidelity.real import candidate_lane_offsets, counterfactuals, realised_returns
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy, scene_of
    from forsim.reward import DenseRewardModel
    from forsim.rollout.center import Aligned

    cfg = compose(["budget=tiny", "world=torch"])
    torch.manual_seed(0)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model, dt=cfg.env.dt).eval(), cfg.model)
    env = make_batched_env(cfg, batch=2, seed=11)
    td = policy(env.reset())
    held = (td[GROUP, "mask"] & (td[GROUP, "agent_index"] >= 0)).nonzero()
    world, slot = held[:1, 0], held[:1, 1]
    reward, horizon = DenseRewardModel(), int(cfg.model.horizon)
    with torch.inference_mode():
        real = counterfactuals(env, td, world, slot, policy, Aligned(), reward, horizon, cfg.model)
        vehicle = td[GROUP, "vehicle_id"][world, slot]
        tracks, collision = [], torch.zeros(1, horizon, dtype=torch.bool)
        state = td
        for k in range(horizon // env.frames):
            out = env.step(state)
            tracks.append(env.world.vehicle_rows(vehicle.expand(env.E), env.frames)[world])
            collision[:, (k + 1) * env.frames - 1] = out["next", GROUP, "collision"][world, slot, 0]
            state = policy(step_mdp(out))
        scene = scene_of(td)[world]
        center, executed = td[GROUP, "agent_index"][world, slot], td[GROUP, "action_index"][world, slot]
        offsets = candidate_lane_offsets(reward, scene, center,
                                         td[GROUP, "candidates"][world, slot, executed][:, None, :horizon],
                                         executed[:, None], cfg.model)
        done = realised_returns(reward, scene, center, torch.cat(tracks, 1), collision, env.dt, offsets)
    assert real["returns"].shape == real["returns_aligned"].shape == (1, real["valid"].shape[1])
    torch.testing.assert_close(real["returns"][0, executed], done, rtol=0, atol=0)


@pytest.mark.slow
def test_play_runs_out_so_every_measured_row_sees_its_horizon():
    from forsim.envs.batched import make_batched_env
    from forsim.fidelity.real import Window, play, stage_a_rows
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    cfg = compose(["budget=tiny", "world=torch"])
    torch.manual_seed(0)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model, dt=cfg.env.dt).eval(), cfg.model)
    env = make_batched_env(cfg, batch=2)
    horizon_steps = int(cfg.model.horizon) // env.frames
    with torch.inference_mode():
        batch = play(env, policy, [7, 9], 3 + horizon_steps)
    assert batch.batch_size == (2, 3 + horizon_steps)
    assert env.world.seeds.tolist() == [7, 9]
    window = Window.from_batch(batch, env.frames, run_out=horizon_steps)
    assert (window.episode == 0).all()  # the worlds went on: one continuous episode each
    done_before = torch.cat([torch.zeros(2, 1, dtype=torch.long), batch["next", "done"].reshape(2, -1)[:, :-1]
                             .long().cumsum(1)], 1)
    assert torch.equal(window.starts, (torch.arange(3 + horizon_steps) < 3) & (done_before == 0))
    rows = stage_a_rows(window, int(cfg.model.horizon))
    assert (rows["step"] < 3).all()
    held = batch["agents", "mask"][:, :3] & (batch["agents", "agent_index"][:, :3] >= 0) & window.starts[:, :3, None]
    assert len(rows) == int(held.sum())  # every held slot of the measured steps, whatever its outcome


@pytest.mark.slow
def test_a_single_branch_scores_as_it_does_in_its_group(cache_dir, tiny_pretrained):
    """Stage A rolls out the executed candidate alone (G = 1). Under perfect tracking the centre follows the
    candidate's points whatever the others do, so wherever neither world collides single and stepwise prediction
    must give the same return (a re-prediction once wrote into the t=0 features, which the lane terms read)."""
    from forsim.fidelity import measure

    pairs = {"single": ("perfect_tracking", "single"), "stepwise": ("perfect_tracking", "stepwise")}
    result = measure(["budget=tiny", f"cache_dir={cache_dir}"], tiny_pretrained.planner, tiny_pretrained.predictor,
                     pairs, episodes=4, states=0, progress=False)
    a, b = result.parts["A"]["single"], result.parts["A"]["stepwise"]
    quiet = (a.virtual == 0) & (b.virtual == 0)
    assert quiet.sum() > 10
    np.testing.assert_allclose(a.return_err[quiet], b.return_err[quiet], atol=1e-4)


def test_a_pair_keeps_the_overrides_of_its_groups():
    from forsim.fidelity import pair_config

    cfg = pair_config(["budget=tiny", "others.held=acceleration", "rollout.replan_period=0.1", "others=single",
                       "collision=contact"], "trajectory_tracking", "constant_action")
    assert cfg.rollout.name == "trajectory_tracking" and cfg.others.name == "constant_action"
    assert cfg.others.held == "acceleration" and cfg.rollout.replan_period == 0.1 and cfg.collision.name == "contact"
