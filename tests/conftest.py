"""Shared fixtures: composed configs and a session-wide cache of tiny driving logs / pre-training."""

from __future__ import annotations

import pytest
import torch

from forsim.config import compose


def compose_cfg(*overrides: str):
    return compose(list(overrides))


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
    from forsim.demos import load_or_build_demos
    from forsim.device import StrictPlacement

    with StrictPlacement():  # every tensor of the batched world's logs is placed on cfg.device (forsim.device)
        return load_or_build_demos(tiny_cfg, progress=False)


@pytest.fixture(scope="session")
def tiny_pretrained(tiny_cfg, tiny_logs):
    from forsim.device import StrictPlacement
    from forsim.pretrain import load_or_pretrain

    torch.set_num_threads(max(1, torch.get_num_threads()))
    with StrictPlacement():  # and every tensor of pre-training
        return load_or_pretrain(tiny_cfg, tiny_logs, progress=False)
