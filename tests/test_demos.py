"""The driving logs: content, futures, seeds and the on-disk cache."""

from __future__ import annotations

import shutil

import pytest
import torch
from omegaconf import OmegaConf

import forsim.demos as demos
from forsim.config import compose
from forsim.demos import demos_path, episode_seeds, load_or_build_demos
from forsim.scene import ROLE_AV, AgentFeature


def tiny_cfg(tmp_path, seed: int = 0, scenario: str = "highway", domain: str = "matched"):
    composed = compose([f"env={scenario}", f"demos={domain}"])
    env = composed.env
    env.highway.vehicles_count = 5
    env.scene.max_agents = 8
    return OmegaConf.create(
        {
            "env": env,
            "demos": composed.demos,
            "budget": {"demos": {"episodes": 2, "duration": 2.0}},
            "model": {"horizon": 7},  # more than one decision period (5 frames)
            "seed": seed,
            "cache_dir": str(tmp_path),
        }
    )


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    cfg = tiny_cfg(tmp_path_factory.mktemp("cache"))
    return cfg, load_or_build_demos(cfg, progress=False)


def test_logs_layout(built):
    cfg, logs = built
    S = 2 * 4  # two episodes of 2 s, a decision every 0.5 s
    N, T = cfg.env.scene.max_agents, cfg.model.horizon
    assert logs.batch_size == torch.Size([S])
    assert logs["scene"].agents.shape == (S, N, cfg.env.scene.history, 8)
    assert logs["future"].shape == (S, N, T, 8) and logs["future_valid"].shape == (S, N, T)
    assert logs["episode"].tolist() == [0] * 4 + [1] * 4
    assert logs["step"].tolist() == [0, 1, 2, 3] * 2
    assert logs["seed"].tolist() == [0] * 4 + [1] * 4 == [episode_seeds("train", 0, 2)[e] for e in logs["episode"]]
    torch.testing.assert_close(logs["scene"].time, logs["step"].float() * 0.5)
    assert (logs["scene"].role[:, 0] == ROLE_AV).all()
    # The world runs on past the last decision step: every present agent has its whole future.
    present = logs["scene"].agent_id >= 0
    assert (logs["future_valid"] == present[..., None]).all()
    assert not logs["future"][~logs["future_valid"]].any()


def test_futures_are_the_later_frames_of_the_log(built):
    _, logs = built
    scene, future = logs["scene"], logs["future"]
    checked = 0
    for i in range(len(logs) - 1):
        if logs["episode"][i] != logs["episode"][i + 1]:
            continue
        for a in range(scene.agent_id.shape[1]):
            vid = int(scene.agent_id[i, a])
            if vid < 0:
                continue
            b = int(torch.nonzero(scene.agent_id[i + 1] == vid)[0, 0])
            # frames t+dt .. t+5dt are the last 5 history frames of the next decision step
            torch.testing.assert_close(future[i, a, :5], scene.agents[i + 1, b, -5:])
            checked += 1
    assert checked > 20
    # and the future starts one frame after the present: it moved on from the current position
    moved = (future[:, :, 0, :2] - scene.agents[:, :, -1, :2]).norm(dim=-1)
    speed = scene.agents[:, :, -1, AgentFeature.SPEED]
    valid = logs["future_valid"][:, :, 0]
    torch.testing.assert_close(moved[valid], (speed * 0.1)[valid], atol=0.05, rtol=0.02)


def test_cache_is_reused(built, monkeypatch):
    cfg, logs = built
    monkeypatch.setattr(demos, "build_demos", lambda *a, **k: pytest.fail("rebuilt instead of loading"))
    again = load_or_build_demos(cfg, progress=False)
    assert (again == logs).all()


def test_corrupt_or_foreign_cache_file_is_rebuilt(built, tmp_path):
    cfg, logs = built
    mine = tiny_cfg(tmp_path)
    path = demos_path(mine)
    path.parent.mkdir(parents=True)
    # A truncated copy of a good file (e.g. a job killed while writing without the atomic rename).
    blob = demos_path(cfg).read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    rebuilt = load_or_build_demos(mine, progress=False)
    assert (rebuilt == logs).all()  # the same seeds give the same logs
    assert path.with_name(path.name + ".corrupt").exists()
    # A complete file of another config at this path fails validation on load, and is rebuilt too.
    other = tiny_cfg(tmp_path / "other", seed=1)
    other_logs = load_or_build_demos(other, progress=False)
    assert not torch.equal(other_logs["future"], logs["future"])
    shutil.copy(demos_path(other), path)
    assert (load_or_build_demos(mine, progress=False) == logs).all()


def test_cache_key_is_exactly_what_shapes_the_logs(tmp_path):
    base = tiny_cfg(tmp_path)
    changed = [
        ("seed", 1), ("model.horizon", 8), ("budget.demos.episodes", 3), ("env.highway.vehicles_count", 6),
        ("env.scene.history", 5),
    ]
    for key, value in changed:
        cfg = base.copy()
        OmegaConf.update(cfg, key, value)
        assert demos_path(cfg) != demos_path(base), key
    assert demos_path(tiny_cfg(tmp_path, domain="human")) != demos_path(base)
    cfg = base.copy()
    cfg.budget.pretrain = {"epochs": 9}  # other parts of the config do not matter
    cfg.model.d_model = 128
    assert demos_path(cfg) == demos_path(base)


def test_merge_logs_and_episode_seeds(tmp_path):
    logs = demos.build_demos(tiny_cfg(tmp_path, scenario="merge").env, [3], duration=1.0, horizon=3, progress=False)
    assert len(logs) == 2 and logs["future_valid"][:, 0].all()
    assert logs["scene"].lane_valid.any(-1).all()
    train = {s for seed in range(4) for s in episode_seeds("train", seed, 1000)}
    evals = {s for seed in range(4) for s in episode_seeds("eval", seed, 1000)}
    assert len(train) == len(evals) == 4000 and not train & evals
    assert episode_seeds("eval", 2, 3) == episode_seeds("eval", 2, 3)
    with pytest.raises(ValueError):
        episode_seeds("val", 0, 1)


def test_load_validates_shapes(built, tmp_path):
    cfg, logs = built
    key = demos.demos_key(cfg)
    path = tmp_path / "logs.pt"
    demos.save_demos(logs, path, key)
    assert (demos.load_demos(path, key) == logs).all()
    payload = torch.load(path, weights_only=True)
    payload["future"] = payload["future"][:, :, :-1]  # e.g. written by a build with another horizon
    torch.save(payload, path)
    with pytest.raises(demos.CorruptCacheError, match="future"):
        demos.load_demos(path, key)
    assert not (logs[:2] == logs[2:4]).all()


@pytest.mark.slow
def test_logs_built_in_worker_processes_are_the_serial_logs():
    # Each episode depends on its seed alone: the processes change how fast, not what, and keep the order.
    cfg = compose(["env=mix", "budget=tiny"])
    seeds = episode_seeds("train", 0, 4)
    serial = demos.build_demos(cfg.env, seeds, 3.0, 10, progress=False, domain=cfg.demos, workers=1)
    parallel = demos.build_demos(cfg.env, seeds, 3.0, 10, progress=False, domain=cfg.demos, workers=2)
    assert serial.batch_size == parallel.batch_size and bool((serial == parallel).all())
    assert serial["episode"].unique().tolist() == [0, 1, 2, 3]


def test_the_caches_keys_hold_what_the_real_domain_is_not_the_class_that_plays_it():
    """The driving logs' (and so pre-training's) key changes with a key of the scenario, not with ``env._target_``
    (a renamed env class leaves every cache valid)."""
    from forsim.pretrain import pretrain_key

    cfg = compose(["env=highway"])
    renamed = compose(["env=highway", "env._target_=some.other.Env"])
    denser = compose(["env=highway", "env.highway.vehicles_count=30"])
    assert demos.demos_key(cfg) == demos.demos_key(renamed) and pretrain_key(cfg) == pretrain_key(renamed)
    assert demos.demos_key(cfg) != demos.demos_key(denser)
