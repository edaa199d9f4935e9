"""One batched path for the real domain (issue 27, item 2): ``BatchedTrafficEnv`` on E highway-env worlds
(``forsim.envs.worlds.HighwayEnvWorlds``) plays each world as that world alone, copies, evaluates and checkpoints
as on the batched torch world."""

from __future__ import annotations

import pytest
import torch

from forsim.envs.worlds import HighwayEnvWorlds
from tests.conftest import compose_cfg


def _envs(env: str, batch: int, seed: int):
    """The env on ``batch`` highway-env worlds from ``seed``, and ``batch`` envs of one world from ``seed + e``."""
    from forsim.envs.batched import make_batched_env

    cfg = compose_cfg(f"env={env}", "world=highway_env")
    batched = make_batched_env(cfg, batch=batch, seed=seed)
    assert isinstance(batched.world, HighwayEnvWorlds)
    return cfg, batched, [make_batched_env(cfg, batch=1, seed=seed + e) for e in range(batch)]


@pytest.mark.parametrize("env", [pytest.param("highway", marks=pytest.mark.slow), "intersection"])
def test_worlds_side_by_side_play_as_each_world_alone(env: str):
    """World e of the env on 2 highway-env worlds, from seed s + e, gives the observations, CBV slots, rewards and
    dones of an env of that world alone on s + e, decision step by decision step (10 of them, within the episodes)."""
    from torchrl.envs.utils import step_mdp

    from forsim.envs.batched import constant_velocity_action

    cfg, batched, singles = _envs(env, 2, seed=7)
    horizon = int(cfg.model.horizon)
    btd, tds = batched.reset(), [s.reset() for s in singles]
    for _ in range(10):
        for td in tds:
            td[("agents", "action")] = constant_velocity_action(td, horizon)
        btd[("agents", "action")] = constant_velocity_action(btd, horizon)
        btd, tds = batched.step(btd), [s.step(td) for s, td in zip(singles, tds, strict=True)]
        for e, td in enumerate(tds):
            a, b = td["next"][0], btd["next"][e]
            assert torch.allclose(a["scene", "agents"], b["scene", "agents"], atol=1e-4), e
            for key in (("agents", "vehicle_id"), ("agents", "mask"), ("agents", "done"), ("agents", "collision"),
                        "done"):
                assert torch.equal(a[key], b[key]), (e, key)
            assert torch.allclose(a["agents", "reward"], b["agents", "reward"], atol=1e-4), e
        btd = batched.maybe_reset(step_mdp(btd))
        tds = [s.maybe_reset(step_mdp(td)) for s, td in zip(singles, tds, strict=True)]


def test_highway_env_worlds_clone_steps_on_as_the_original():
    """A clone of the worlds (repeats allowed) steps on as its original does, and leaves it as it was."""
    cfg = compose_cfg("env=intersection")
    worlds = HighwayEnvWorlds(cfg.env, batch=2)
    worlds.reset([3, 4])
    for _ in range(7):
        worlds.step_frame()
    copy = worlds.clone([1, 1])
    for _ in range(12):
        worlds.step_frame()
        copy.step_frame()
    for e in range(2):
        assert torch.equal(copy.traffic.alive[e], worlds.traffic.alive[1])
        assert torch.equal(copy.traffic.x[e], worlds.traffic.x[1])
    assert copy.frame.tolist() == [19, 19] and worlds.seeds.tolist() == [3, 4]


@pytest.mark.parametrize("env", [pytest.param("highway", marks=pytest.mark.slow), "intersection"])
def test_evaluation_side_by_side_logs_what_one_world_at_a_time_logs(env: str):
    """The evaluation on 2 highway-env worlds side by side (3 episodes: a world takes the next seed when its episode
    ends) writes the log one world playing the episodes in turn writes, row for row: each episode depends on its
    seed alone."""
    import pandas as pd

    from forsim.envs.batched import make_batched_env
    from forsim.evaluate import run_episodes
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    cfg = compose_cfg(f"env={env}", "world=highway_env", "budget=tiny")
    torch.manual_seed(0)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model).eval(), cfg.model, mode="greedy")
    seeds = [11, 12, 13]
    expected = run_episodes(make_batched_env(cfg, 1, duration=3.0), policy, seeds, progress=False)
    got = run_episodes(make_batched_env(cfg, 2, duration=3.0), policy, seeds, progress=False)
    assert expected.episode.unique().tolist() == [0, 1, 2] and (expected.role == "cbv").any()
    pd.testing.assert_frame_equal(got, expected)


def test_highway_env_worlds_running_episodes_survive_a_checkpoint(tmp_path):
    """A fine-tuning checkpoint keeps the collector's running episodes (``episodes_state``): saved and loaded into a
    new env on highway-env's worlds, they step on as the original's do, CBV slots, rewards and observations."""
    from torchrl.envs.utils import step_mdp

    from forsim.envs.batched import constant_velocity_action

    cfg, env, _ = _envs("intersection", 2, seed=3)
    horizon = int(cfg.model.horizon)

    def act(td):
        td[("agents", "action")] = constant_velocity_action(td, horizon)
        return td

    td = env.reset()
    for _ in range(4):
        td = step_mdp(env.step(act(td)))
    torch.save(env.episodes_state(), tmp_path / "episodes.pt")
    _, other, _ = _envs("intersection", 2, seed=99)
    other.load_episodes_state(torch.load(tmp_path / "episodes.pt", weights_only=False))
    otd = other.reset()  # a new collector's reset: the loaded episodes go on
    assert torch.equal(otd["scene", "agents"], td["scene", "agents"])
    for _ in range(4):
        out, oout = env.step(act(td)), other.step(act(otd))
        for key in (("next", "scene", "agents"), ("next", "agents", "reward"), ("next", "agents", "vehicle_id")):
            assert torch.equal(out[key], oout[key]), key
        td, otd = step_mdp(out), step_mdp(oout)
