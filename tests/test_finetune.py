"""Closed-loop fine-tuning: every algo runs, checkpoints resume exactly, bad losses stop cleanly."""

from __future__ import annotations

import contextlib
import math

import pandas as pd
import pytest
import torch

from forsim.device import StrictPlacement
from forsim.finetune import FineTuner, NonFiniteLossError, real_futures
from forsim.run import run
from forsim.scene import MAX_BRANCHES, Scene

from .conftest import compose_cfg, fine_tuning_algos, stepped_batched_env

ALGOS = fine_tuning_algos()  # conf/algo's choices that fine-tune with a loss


def cfg_for(cache_dir, *overrides):
    return compose_cfg("budget=tiny", f"cache_dir={cache_dir}", *overrides)


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_every_algo_completes_tiny_with_finite_losses_and_scalars(algo, cache_dir, tiny_pretrained, tmp_path):
    others = "others=constant_action" if algo == "grpo" else "others=stepwise"
    cfg = cfg_for(cache_dir, f"algo={algo}", others)
    with StrictPlacement():  # every tensor the algo, its forward simulation and the world make is on cfg.device
        out = FineTuner(cfg, tiny_pretrained, tmp_path, progress=False).run()
    assert (tmp_path / "finetune.pt").exists()
    scalars = tmp_path / "finetune" / "scalars"
    losses = sorted(p.stem for p in scalars.glob("loss_*.csv"))
    assert losses, "no loss scalars written"
    probe = ["probe/kl_to_il", "probe/greedy_changed", "probe/entropy"]
    for name in losses + probe + ["time/steps_per_s", "closed_loop/episodes", "rows", "optimizer_steps"]:
        values = pd.read_csv(scalars / f"{name}.csv", header=None)[1]
        assert len(values) == cfg.budget.finetune.iterations and values.map(math.isfinite).all(), name
    assert out.metrics["rows"] > 0
    # Only the scoring head (and the value net, the predictor) may have moved.
    for (name, p), p0 in zip(out.planner.named_parameters(), tiny_pretrained.planner.parameters(), strict=True):
        if not name.startswith("score_head."):
            assert torch.equal(p, p0), name
    if algo in ("rift", "grpo"):
        assert (scalars / "return_group_std.csv").exists()
        # the fidelity curve: Stage A of every iteration's rows, from the forward simulation that ran
        # (tiny's windows of 4 steps see no 4 s horizon but a collision's: the measures may be NaN here)
        for name in ("fidelity/rows", "fidelity/real_collisions", "fidelity/cbv_ade", "fidelity/recall",
                     "fidelity/precision"):
            values = pd.read_csv(scalars / f"{name}.csv", header=None)[1]
            assert len(values) == cfg.budget.finetune.iterations, name
            assert name not in ("fidelity/rows", "fidelity/real_collisions") or values.map(math.isfinite).all()


def test_running_episodes_survive_a_checkpoint_and_a_new_collector_bit_for_bit(tmp_path):
    """collection=continuous: a new Collector's reset goes on with the episodes (once), and an env of the same
    config loaded with the saved episodes steps on as the original does."""
    from torchrl.collectors import Collector

    from forsim.envs.batched import make_batched_env

    cfg, policy, env, td = stepped_batched_env(batch=3, seed=5, steps=3)
    time = env.world.time.clone()
    assert (time > 0).all()
    torch.save(env.episodes_state(), tmp_path / "episodes.pt")
    other = make_batched_env(cfg, batch=3, seed=99)  # other seeds, other episodes: the state replaces them
    other.load_episodes_state(torch.load(tmp_path / "episodes.pt", weights_only=False))
    env.carry_on()
    for e in (env, other):  # a new collector's first reset returns the running episodes, dones cleared
        carried = e.reset()
        assert torch.equal(carried["scene", "agents"], td["scene", "agents"]) and not carried["done"].any()
        assert torch.equal(e.world.time, time)
    batches = []
    for e in (env, other):
        e.carry_on()  # the check above took the carry-on: once more, for the collector's own reset
        collector = Collector(e, policy, frames_per_batch=3 * 4, total_frames=3 * 4,
                              auto_register_policy_transforms=False)
        batches.append(next(iter(collector)))
        collector.shutdown()
    assert torch.equal(batches[0]["scene", "time"], batches[1]["scene", "time"])
    assert (batches[0]["scene", "time"][:, 0] > 0).all()  # it went on: the first collected step is not t = 0
    for key in (("next", "scene", "agents"), ("next", "agents", "reward"), ("agents", "action")):
        assert torch.equal(batches[0][key], batches[1][key]), key
    fresh = env.reset()  # carry_on holds once: the next full reset starts new episodes
    assert (env.world.time == 0).all() and not fresh["done"].any()
    with pytest.raises(ValueError, match="another batch"):
        make_batched_env(cfg, batch=2, seed=0).load_episodes_state(other.episodes_state())


def test_collection_is_continuous_by_default_and_a_bad_choice_is_a_config_error():
    from forsim.config import ConfigError, compose, validate

    assert compose([]).collection == "continuous"
    with pytest.raises(ConfigError, match="collection='sometimes': one of continuous"):
        validate(compose(["collection=sometimes"]))
    validate(compose(["collection=fresh"]))


def _weights(out):
    return [t.clone() for t in out.planner.score_head.state_dict().values()] + \
        [t.clone() for t in out.predictor.state_dict().values()]


@pytest.mark.slow
def test_resume_after_interruption_gives_the_straight_run_weights(cache_dir, tiny_pretrained, tmp_path, monkeypatch):
    cfg = cfg_for(cache_dir, "algo=rift", "others=single", "budget.finetune.iterations=2")
    torch.manual_seed(0)
    straight = _weights(FineTuner(cfg, tiny_pretrained, tmp_path / "a", progress=False).run())

    torch.manual_seed(0)
    real_collect = FineTuner.collect

    def interrupted(self, iteration):
        if iteration == 1:
            raise KeyboardInterrupt("killed")
        return real_collect(self, iteration)

    monkeypatch.setattr(FineTuner, "collect", interrupted)
    with pytest.raises(KeyboardInterrupt):
        FineTuner(cfg, tiny_pretrained, tmp_path / "b", progress=False).run()
    assert torch.load(tmp_path / "b" / "finetune.pt", weights_only=False)["iteration"] == 1
    monkeypatch.setattr(FineTuner, "collect", real_collect)
    torch.manual_seed(123)  # the checkpoint's RNG state, not this one, must drive the rest
    resumed = _weights(FineTuner(cfg, tiny_pretrained, tmp_path / "b", progress=False).run())
    for a, b in zip(straight, resumed, strict=True):
        assert torch.equal(a, b)
    rows = pd.read_csv(tmp_path / "b" / "finetune" / "scalars" / "rows.csv", header=None)
    assert rows[0].tolist() == [1, 2]  # one row per iteration, none duplicated by the resume
    # collection=continuous (the default): the second iteration went on with the first's episodes, resumed or not
    for folder in ("a", "b"):
        time = pd.read_csv(tmp_path / folder / "finetune" / "scalars" / "collection" / "episode_time_s.csv",
                           header=None)[1]
        assert time[1] > time[0], folder

    # A complete run folder is reported and not recomputed.
    monkeypatch.setattr(FineTuner, "collect", lambda self, it: pytest.fail("recomputed a complete run"))
    again = _weights(FineTuner(cfg, tiny_pretrained, tmp_path / "b", progress=False).run())
    assert all(torch.equal(a, b) for a, b in zip(straight, again, strict=True))


@pytest.mark.slow
def test_checkpoint_of_another_config_is_refused(cache_dir, tiny_pretrained, tmp_path):
    FineTuner(cfg_for(cache_dir, "algo=sft"), tiny_pretrained, tmp_path, progress=False).run()
    with pytest.raises(RuntimeError, match="another config"):
        FineTuner(cfg_for(cache_dir, "algo=sft", "seed=1"), tiny_pretrained, tmp_path, progress=False).run()


@pytest.mark.slow
def test_nan_loss_stops_naming_the_term_and_keeps_the_last_good_checkpoint(cache_dir, tiny_pretrained, tmp_path,
                                                                           monkeypatch):
    cfg = cfg_for(cache_dir, "algo=reinforce", "budget.finetune.iterations=2")
    tuner = FineTuner(cfg, tiny_pretrained, tmp_path, progress=False)
    real_forward = type(tuner.loss).forward
    calls = {"n": 0}

    def poisoned(self, td):
        out = real_forward(self, td)
        calls["n"] += 1
        if calls["n"] > int(cfg.algo.epochs):  # the second iteration's first mini-batch
            out["loss_objective"] = out["loss_objective"] * float("nan")
        return out

    monkeypatch.setattr(type(tuner.loss), "forward", poisoned)
    with pytest.raises(NonFiniteLossError, match="loss_objective is nan at iteration 2"):
        tuner.run()
    assert torch.load(tmp_path / "finetune.pt", weights_only=False)["iteration"] == 1


@pytest.mark.slow
def test_two_runs_with_the_same_seed_give_identical_metrics(cache_dir, tiny_pretrained, tmp_path):
    cfg = cfg_for(cache_dir, "algo=ppo")
    for name, placement in (("a", contextlib.nullcontext), ("b", StrictPlacement)):
        torch.manual_seed(0)
        with placement():  # the second run also checks that fine-tuning and evaluation place every tensor
            run(cfg, tmp_path / name)
    a = pd.read_csv(tmp_path / "a" / "metrics.csv")
    b = pd.read_csv(tmp_path / "b" / "metrics.csv")
    pd.testing.assert_frame_equal(a, b)


def _scenes(ids_per_step: list[list[int]], frames: int = 2, H: int = 3) -> Scene:
    S, N = len(ids_per_step), max(len(x) for x in ids_per_step)
    agents = torch.zeros(S, N, H, 8)
    valid = torch.zeros(S, N, H, dtype=torch.bool)
    agent_id = torch.full((S, N), -1)
    for s, ids in enumerate(ids_per_step):
        for n, vid in enumerate(ids):
            agent_id[s, n] = vid
            valid[s, n] = True
            for h in range(H):  # x = 100 * id + global frame index
                agents[s, n, h, 0] = 100 * vid + s * frames - (H - 1 - h)
    L, P = 1, 2
    return Scene(agents=agents, agent_valid=valid, role=torch.zeros(S, N, dtype=torch.long),
                 cbv_slot=torch.full((S, N), -1), agent_id=agent_id, lanes=torch.zeros(S, L, P, 2),
                 lane_point_valid=torch.ones(S, L, P, dtype=torch.bool), lane_valid=torch.ones(S, L, dtype=torch.bool),
                 lane_width=torch.ones(S, L), lane_speed_limit=torch.ones(S, L), lane_left=torch.full((S, L), -1),
                 lane_right=torch.full((S, L), -1), lane_successor=torch.full((S, L), -1),
                 lane_branches=torch.full((S, L, MAX_BRANCHES), -1), lane_s0=torch.zeros(S, L),
                 lane_length=torch.ones(S, L), time=torch.zeros(S), batch_size=[S])


def test_real_futures_follow_vehicle_ids_within_an_episode():
    # Vehicle 7 changes row between steps; vehicle 8 leaves after step 1; step 3 starts a new episode.
    scenes = _scenes([[7, 8], [8, 7], [7], [7, 8]])
    episode = torch.tensor([0, 0, 0, 1])
    future, valid = real_futures(scenes, episode, frames=2, horizon=4)
    # Step 0, vehicle 7 (row 0): frames 1..4 = steps 1 and 2's last two frames.
    assert valid[0, 0].all() and future[0, 0, :, 0].tolist() == [701, 702, 703, 704]
    # Step 0, vehicle 8: seen at step 1 (frames 1, 2), gone at step 2.
    assert valid[0, 1].tolist() == [True, True, False, False]
    assert future[0, 1, :2, 0].tolist() == [801, 802]
    # Step 2's future would be in the next episode: not used.
    assert not valid[2].any()


def test_probe_set_measures_how_far_the_scoring_head_moved(tiny_cfg, tiny_pretrained):
    import copy

    from forsim.algos.common import categorical_kl, masked_log_softmax
    from forsim.demos import episode_seeds
    from forsim.probe import ProbeSet

    probe = ProbeSet.from_cfg(tiny_cfg, tiny_pretrained.planner)
    assert len(probe) > 0 and len(probe) <= tiny_cfg.budget.probe.states
    same = probe.measure(tiny_pretrained.planner)
    assert same["probe/kl_to_il"] == pytest.approx(0.0, abs=1e-6) and same["probe/greedy_changed"] == 0.0
    moved = copy.deepcopy(tiny_pretrained.planner)
    with torch.no_grad():
        moved.score_head.net[-1].weight.mul_(-3.0)  # reverse and sharpen the scores
    out = probe.measure(moved)
    logp = masked_log_softmax(moved.score_head(probe.query, probe.valid), probe.valid)
    assert out["probe/kl_to_il"] == pytest.approx(float(categorical_kl(logp, probe.ref_logp, probe.valid).mean()))
    changed = (logp.argmax(-1) != probe.ref_logp.argmax(-1)).float().mean()
    assert out["probe/greedy_changed"] == pytest.approx(float(changed)) and out["probe/greedy_changed"] > 0
    # Its seeds are disjoint from the logs', collection's and evaluation's.
    probe_seeds = set(episode_seeds("probe", 0, 100))
    assert probe_seeds.isdisjoint(episode_seeds("train", 0, 400_000))
    assert probe_seeds.isdisjoint(episode_seeds("eval", 0, 1000))
