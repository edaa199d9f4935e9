"""forsim.checkpoint: the one checkpoint format of the trainers, its round trip and its refusals."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torch import nn

from forsim.checkpoint import Checkpointed, run_key
from forsim.finetune import FineTuner
from forsim.frea.ppo import FREATrainer

# The keys, in order, of the trainers' checkpoints (those written before forsim.checkpoint, and FineTuner's
# version 2, which adds the collector's running episodes).
FINETUNE_KEYS = ["version", "key", "iteration", "iterations", "metrics", "planner", "predictor", "value_net", "opt",
                 "pred_opt", "episodes", "rng"]
FREA_KEYS = ["version", "key", "iteration", "metrics", "actor", "critic", "opt", "sched", "rng"]
CFG = OmegaConf.create({"seed": 0, "budget": {"finetune": {"iterations": 2}}})


def _finetuner(run_dir, value_net: bool) -> FineTuner:
    tuner = object.__new__(FineTuner)  # only what the checkpoint reads, none of the trainer's stages
    tuner.cfg, tuner.run_dir = CFG, run_dir
    tuner.planner, tuner.predictor = nn.Linear(3, 2), nn.Linear(2, 2)
    tuner.loss = nn.Module()
    if value_net:
        tuner.loss.value_net = nn.Linear(2, 1)
    tuner.opt, tuner.pred_opt = torch.optim.AdamW(tuner.planner.parameters()), None
    tuner.continuous = False  # collection=fresh (or highway-env's world): no running episodes
    return tuner


def _frea(run_dir) -> FREATrainer:
    trainer = object.__new__(FREATrainer)
    trainer.cfg, trainer.run_dir = CFG, run_dir
    trainer.actor, trainer.critic = nn.Linear(4, 2), nn.Linear(4, 1)
    trainer.opt = torch.optim.Adam([*trainer.actor.parameters(), *trainer.critic.parameters()], lr=1e-2)
    trainer.sched = torch.optim.lr_scheduler.LambdaLR(trainer.opt, lambda k: max(0.0, 1.0 - k / 4))
    return trainer


def _step(trainer: FREATrainer) -> None:
    loss = trainer.actor(torch.randn(5, 4)).sum() + trainer.critic(torch.randn(5, 4)).sum()
    loss.backward()
    trainer.opt.step()
    trainer.sched.step()


def test_the_trainers_write_the_checkpoint_keys_of_before(tmp_path):
    state = _finetuner(tmp_path, value_net=True).state(1, {"loss": 1.0})
    assert list(state) == FINETUNE_KEYS and state["iterations"] == 2 and state["pred_opt"] is None
    assert state["episodes"] is None
    assert state["version"] == FineTuner.checkpoint_version and state["key"] == run_key(CFG)
    assert _finetuner(tmp_path, value_net=False).state(1, {})["value_net"] is None
    assert list(_frea(tmp_path).state(1, {})) == FREA_KEYS


def test_load_restores_every_part_and_the_rng(tmp_path):
    torch.manual_seed(0)
    saved = _frea(tmp_path)
    _step(saved)
    saved.save(1, {"reward": 0.5})
    after = (torch.rand(3), np.random.rand(3), random.random())

    torch.manual_seed(1)
    fresh = _frea(tmp_path)
    ckpt = fresh.load()
    assert ckpt["iteration"] == 1 and ckpt["metrics"] == {"reward": 0.5}
    for a, b in ((saved.actor, fresh.actor), (saved.critic, fresh.critic)):
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
            assert torch.equal(x, y)
    assert fresh.sched.last_epoch == saved.sched.last_epoch == 1
    assert str(fresh.opt.state_dict()) == str(saved.opt.state_dict())
    assert (torch.rand(3).tolist(), np.random.rand(3).tolist(), random.random()) == \
        (after[0].tolist(), after[1].tolist(), after[2])
    assert _frea(tmp_path / "empty").load() is None


def test_corrupt_and_foreign_checkpoints_are_refused(tmp_path):
    trainer = _frea(tmp_path)
    trainer.checkpoint_path.write_bytes(b"half a checkpoint")
    with pytest.raises(RuntimeError, match="is not a readable training checkpoint .*move it away"):
        trainer.load()
    trainer.save(1, {})
    other = _frea(tmp_path)
    other.cfg = OmegaConf.create({"seed": 1, "budget": {"finetune": {"iterations": 2}}})
    with pytest.raises(RuntimeError, match="belongs to a run with another config"):
        other.load()
    state = trainer.state(1, {})
    del state["sched"]
    torch.save(state, trainer.checkpoint_path)
    with pytest.raises(RuntimeError, match="is not a readable training checkpoint \\(no sched\\)"):
        trainer.load()


def test_a_trainer_declares_what_it_checkpoints():
    with pytest.raises(NotImplementedError):
        Checkpointed().checkpointed()
