"""Shared fixtures: composed configs, the components' lists read from the config groups, and a session-wide
cache of tiny driving logs / pre-training.

Two tiers (``pyproject.toml``): ``python -m pytest`` runs the fast one (units, config composition in-process,
one in-process ``budget=tiny`` run); ``python -m pytest -m slow`` runs the tests marked ``slow`` (command-line
and launcher subprocesses, every algo's pipeline, resume, the junction, FREA and idm pipelines, parity runs
against highway-env, golden logs, ``StrictPlacement`` runs). ``.ci/run`` runs both.
"""

from __future__ import annotations

from importlib import resources

import pytest
import torch
from omegaconf import OmegaConf

from forsim.config import CONFIG_MODULE, compose, group_choices
from forsim.threads import set_threads

# The tests run with the threads a run takes (forsim.threads: on 2 cores, 1, which never waits for a descheduled
# thread; torch came first here, so libgomp keeps its spinning wait, which one thread does not use).
set_threads(None)


def compose_cfg(*overrides: str):
    return compose(list(overrides))


# --- the components, read from the config groups (a new choice is tested without editing a list) -------------


def group_node(group: str, choice: str):
    """``conf/<group>/<choice>.yaml`` as written (not composed: its own keys, cheap to read)."""
    return OmegaConf.load(resources.files(CONFIG_MODULE).joinpath(group, f"{choice}.yaml"))


def fine_tuning_algos() -> list[str]:
    """The algos that fine-tune the pre-trained planner with a loss (``recipe: finetune`` and a ``loss`` node):
    every ``conf/algo`` choice but the evaluated-as-is (il), the reference (idm) and FREA's own recipe."""
    nodes = {a: group_node("algo", a) for a in group_choices("algo")}
    return [a for a, node in nodes.items() if node.get("recipe") == "finetune" and "loss" in node]


def scenarios() -> list[str]:
    """The single scenarios of ``conf/env`` (``env=mix`` draws among them)."""
    return [e for e in group_choices("env") if "mix" not in group_node("env", e)]


def junctions() -> list[str]:
    """The scenarios whose CBVs are chosen along routes (``env.cbv_routes: true``: the roundabout, the
    intersection)."""
    return [e for e in scenarios() if group_node("env", e).get("cbv_routes", False)]


def varied_heads(model: torch.nn.Module) -> torch.nn.Module:
    """``model`` (a planner or predictor) with its trajectory heads' last layers at torch's default
    random init. Untrained heads output their base motion exactly (the planner's anchors, the
    predictor's constant velocity), so a re-prediction from a state reached by that motion repeats
    it; tests of choosing between candidates or of re-predicting need outputs that vary with the input."""
    from forsim.models.planner import TrajectoryHead

    for head in (m for m in model.modules() if isinstance(m, TrajectoryHead)):
        head.net[-1].reset_parameters()
    return model


@pytest.fixture
def one_thread():
    """Single-threaded torch for the small networks here: on a shared 2-core machine extra threads only wait."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("forsim_cache")


@pytest.fixture(scope="session")
def tiny_cfg(cache_dir):
    return compose_cfg("budget=tiny", f"cache_dir={cache_dir}")


@pytest.fixture(scope="session")
def tiny_logs(tiny_cfg):
    """The tiny driving logs, built once per test session in its cache (``StrictPlacement``'s check of them is a
    slow test of tests/test_device.py, which builds them again in a cache of its own)."""
    from forsim.demos import load_or_build_demos

    return load_or_build_demos(tiny_cfg, progress=False)


@pytest.fixture(scope="session")
def tiny_pretrained(tiny_cfg, tiny_logs):
    from forsim.pretrain import load_or_pretrain

    torch.set_num_threads(max(1, torch.get_num_threads()))
    return load_or_pretrain(tiny_cfg, tiny_logs, progress=False)


def stepped_batched_env(batch: int = 3, seed: int = 5, steps: int = 3):
    """A tiny batched world (``budget=tiny world=torch``) of ``batch`` worlds from ``seed``, stepped ``steps`` decision
    steps by an untrained greedy policy (seeded): ``(cfg, policy, env, td)``, ``td`` the observation after them."""
    from torchrl.envs.utils import step_mdp

    from forsim.config import compose
    from forsim.envs.batched import make_batched_env
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    cfg = compose(["budget=tiny", "world=torch"])
    torch.manual_seed(0)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model, dt=cfg.env.dt).eval(), cfg.model)
    env = make_batched_env(cfg, batch=batch, seed=seed)
    td = env.reset()
    for _ in range(steps):
        td = step_mdp(env.step(policy(td)))
    return cfg, policy, env, td
