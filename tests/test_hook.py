"""The collector hook writes every slot's per-candidate returns and advantages into a collected batch."""

from __future__ import annotations

import pytest
import torch
from torchrl.collectors import Collector

from forsim.envs.batched import make_batched_env
from forsim.policy import TrafficPolicy, scene_of
from forsim.rollout.hook import ForwardSimulationHook

from .conftest import compose_cfg


@pytest.mark.slow
def test_hook_as_collector_postproc_matches_rows(cache_dir, tiny_pretrained):
    cfg = compose_cfg("budget=tiny", f"cache_dir={cache_dir}", "others=constant_action")
    hook = ForwardSimulationHook.from_cfg(cfg, tiny_pretrained.planner, tiny_pretrained.predictor)
    env = make_batched_env(cfg, batch=2)
    env.set_seed(7)
    policy = TrafficPolicy(tiny_pretrained.planner, cfg.model)
    collector = Collector(env, policy, frames_per_batch=8, total_frames=8, postproc=hook,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    agents = batch["agents"]
    G = agents["cand_valid"].shape[-1]
    assert agents["returns"].shape == agents["group_advantage"].shape == (2, 4, env.n_cbv, G)
    mask = agents["mask"]
    assert mask.any()
    assert torch.all(agents["returns"][~mask] == 0)
    # Per (step, CBV) group: zero-mean advantages over the valid candidates.
    adv = agents["group_advantage"][mask]
    valid = agents["cand_valid"][mask]
    assert torch.allclose((adv * valid).sum(-1), torch.zeros(len(adv)), atol=1e-4)
    # The flat-rows entry gives the same numbers for the same pairs.
    world, step, slot = mask.nonzero(as_tuple=True)
    rows = agents[world, step, slot].select("agent_index", "candidates").clone()
    rows["valid"] = agents["cand_valid"][world, step, slot]
    rows = hook.rows(rows, scene_of(batch)[world, step])
    assert torch.allclose(rows["returns"], agents["returns"][world, step, slot], atol=1e-5)
