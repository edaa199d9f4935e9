"""The fine-tuners' learning-rate protocol (forsim.schedule): RIFT's warm-up cosine per round, decayed per round."""

from __future__ import annotations

import math

import pytest
import torch
from hydra.utils import instantiate

from forsim.config import ConfigError, compose, validate
from forsim.schedule import constant_schedule, rift_schedule, round_lr

LR, EPOCHS, WARMUP, FLOOR, DECAY, MIN_LR = 1e-4, 16, 3, 0.9, 0.9, 1e-6


def rift_formula(round_: int, epoch: int) -> float:
    """RIFT's rate in ``epoch`` of ``round_``, written from its code: rlft_pluto.py's round decay and
    warmup_cos_lr.py's get_lr with min_lr = lr x cl_lr_decay."""
    lr = max(LR * DECAY ** round_, MIN_LR)
    low = lr * FLOOR
    if epoch < WARMUP:
        return lr * (epoch + 1) / WARMUP
    return low + 0.5 * (lr - low) * (1 + math.cos(math.pi * (epoch - WARMUP) / (EPOCHS - WARMUP)))


def rates(schedule, optimizer) -> list[float]:
    """The rate of each epoch, the schedule stepped after each (one optimiser step per epoch, as training does)."""
    out = []
    for _ in range(EPOCHS):
        out.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.step()
    return out


def test_the_rate_of_each_epoch_is_rifts_formula_in_every_round():
    param = torch.nn.Parameter(torch.zeros(3))
    for round_ in (0, 1, 2, 7):
        opt = torch.optim.AdamW([param], lr=LR, weight_decay=1e-5)  # a fresh optimiser per round, as RIFT's
        got = rates(rift_schedule(opt, round_, EPOCHS), opt)
        want = [rift_formula(round_, e) for e in range(EPOCHS)]
        assert got == pytest.approx(want, rel=1e-9), round_
    # hand values: a third of the peak first, the peak at the end of the warm-up and after it, near 0.9 x at the end
    assert want[0] == pytest.approx(0.9 ** 7 * LR / 3)
    assert rift_formula(0, 2) == rift_formula(0, 3) == pytest.approx(LR)
    assert rift_formula(0, 15) == pytest.approx(LR * (0.9 + 0.05 * (1 + math.cos(math.pi * 12 / 13))))


def test_a_kept_optimiser_starts_each_round_at_that_rounds_peak():
    """torch's schedulers keep a group's first base rate; the protocol resets it, so round 1 peaks at 0.9 x."""
    param = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.AdamW([param], lr=LR)
    rates(rift_schedule(opt, 0, EPOCHS), opt)
    got = rates(rift_schedule(opt, 1, EPOCHS), opt)
    assert max(got) == pytest.approx(0.9 * LR) and got[0] == pytest.approx(0.9 * LR / 3)


def test_the_peak_never_falls_below_min_lr_and_constant_keeps_the_rate():
    assert round_lr(LR, 100, DECAY, MIN_LR) == MIN_LR
    assert round_lr(LR, 1, DECAY, MIN_LR) == pytest.approx(0.9 * LR)
    param = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.AdamW([param], lr=LR)
    assert rates(constant_schedule(opt, 5, EPOCHS), opt) == [LR] * EPOCHS


def test_the_configured_schedules_build_and_bad_values_are_config_errors():
    cfg = compose(["algo=grpo"])
    assert cfg.schedule.name == "rift" and cfg.schedule.fresh_optimizer and cfg.algo.epochs == 16
    param = torch.nn.Parameter(torch.zeros(3))
    opt = torch.optim.AdamW([param], lr=LR)
    got = rates(instantiate(cfg.schedule.build)(opt, iteration=0, epochs=int(cfg.algo.epochs)), opt)
    assert got == pytest.approx([rift_formula(0, e) for e in range(EPOCHS)], rel=1e-9)
    validate(compose(["schedule=constant"]))
    for override, message in [
        ("schedule.build.warmup_epochs=16", "schedule.build.warmup_epochs=16 must be below algo.epochs=16"),
        ("schedule.build.cosine_floor=1.5", "schedule.build.cosine_floor=1.5 must be in (0, 1]"),
        ("schedule.build.min_lr=-1", "schedule.build.min_lr=-1 must be >= 0"),
        ("schedule.fresh_optimizer=3", "schedule.fresh_optimizer=3 must be true or false"),
        ("schedule.build._target_=torch.optim.lr_scheduler.StepLR", "schedule.build._target_='torch.optim"),
    ]:
        with pytest.raises(ConfigError) as err:
            validate(compose([override]))
        assert message in str(err.value), override
    with pytest.raises(ValueError, match="warmup_epochs=4 must be below algo.epochs=4"):
        rift_schedule(opt, 0, 4, warmup_epochs=4)
