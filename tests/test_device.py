"""``device=``: the config check, and the placement guard that tests the CPU path without a GPU (forsim.device).

The whole pipeline runs under the guard elsewhere, in the slow tier: the tiny driving logs and pre-training (here,
in a cache of their own, against the session's), every algo's fine-tuning with its forward simulation
(``test_finetune``), a whole run with its batched evaluation (``test_finetune``'s same-seed test) and FREA's stages
(``test_frea``).
"""

from __future__ import annotations

import types

import pytest
import torch

from forsim.config import ConfigError, validate
from forsim.device import StrictPlacement, UnplacedTensorError

from .conftest import compose_cfg

SOURCE = '''
import torch

def unplaced(n):
    return torch.zeros(n)

def placed(n, like):
    return torch.zeros(n, device=like.device) + torch.arange(n, device=like.device)

class Net(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("scale", torch.tensor([1.0, 2.0]))
'''


def _forsim_module() -> types.ModuleType:
    """A module named like forsim's own (the guard checks only forsim code), from ``SOURCE``."""
    module = types.ModuleType("forsim._placement_probe")
    exec(compile(SOURCE, "forsim/_placement_probe.py", "exec"), module.__dict__)
    return module


def test_StrictPlacement_names_the_line_that_creates_a_tensor_without_a_device():
    m = _forsim_module()
    with StrictPlacement():
        with pytest.raises(UnplacedTensorError, match=r"_placement_probe.py:5: torch.zeros\(...\) without device="):
            m.unplaced(3)
        assert m.placed(3, torch.ones(1)).tolist() == [0.0, 1.0, 2.0]
        assert m.Net().scale.tolist() == [1.0, 2.0]  # a module's constructor: .to(device) places it
        assert torch.zeros(2).shape == (2,)  # code outside forsim (libraries, tests) is not checked
    assert m.unplaced(2).shape == (2,)  # outside the guard, nothing is checked


@pytest.mark.parametrize("value, message", [
    ("tpu", "one of cpu, cuda"),
    ("cuda:x", "one of cpu, cuda"),
    ("cpu:1", "the CPU has no index"),
])
def test_an_unknown_device_is_a_config_error(value, message):
    with pytest.raises(ConfigError, match=message):
        validate(compose_cfg(f"device={value}"))


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_device_cuda_without_a_gpu_says_so_and_names_the_fix():
    with pytest.raises(ConfigError, match=r"device='cuda': torch sees no CUDA device .* run with device=cpu"):
        validate(compose_cfg("device=cuda"))


def test_device_cpu_validates():
    validate(compose_cfg("device=cpu"))


@pytest.mark.slow
def test_driving_logs_and_pretraining_place_every_tensor_and_equal_the_unguarded_ones(tiny_pretrained, tmp_path):
    from forsim.demos import load_or_build_demos
    from forsim.pretrain import load_or_pretrain

    cfg = compose_cfg("budget=tiny", f"cache_dir={tmp_path}")  # a cache of its own: both stages run under the guard
    with StrictPlacement():  # every tensor of the batched world's logs and of pre-training is placed on cfg.device
        logs = load_or_build_demos(cfg, progress=False)
        pre = load_or_pretrain(cfg, logs, progress=False)
    for (name, p), p0 in zip(pre.planner.state_dict().items(), tiny_pretrained.planner.state_dict().values(),
                             strict=True):
        assert torch.equal(p, p0), name  # the guard checks placement only: the same weights as the session's
