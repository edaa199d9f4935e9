"""The learning-rate protocol of closed-loop fine-tuning (``cfg.schedule``, ``conf/schedule/*.yaml``).

RIFT's (``schedule=rift``, the default; ``docs/reference.md``, "RIFT's learning protocol") for every Pluto
fine-tuner, as RIFT's ``rlft_pluto.py`` and its trainers run it:

- round ``r`` (an iteration of Algorithm 1, 0-based) peaks at ``lr_r = max(lr * round_decay**r, min_lr)``, ``lr``
  being the algo optimiser's own (``algo.optimizer.lr``);
- within the round the rate is stepped once per epoch: a linear warm-up over ``warmup_epochs`` epochs,
  ``lr_r * (e + 1) / warmup_epochs``, then a half cosine from ``lr_r`` towards ``cosine_floor * lr_r`` over the
  remaining epochs, ``floor + (lr_r - floor) * (1 + cos(pi * (e - warmup_epochs) / (epochs - warmup_epochs))) / 2``;
- each round starts a fresh optimiser (``fresh_optimizer: true``: RIFT builds a new training engine, hence a new
  AdamW with empty moments, per round).

Both parts are torch's own schedulers (``LinearLR``, ``CosineAnnealingLR``, joined by ``SequentialLR``), built anew
for each round by :func:`rift_schedule`. ``schedule=constant``: the optimiser's rate throughout, one optimiser kept
across the rounds (forsim's protocol before RIFT's).
"""

from __future__ import annotations

from torch.optim import Optimizer
from torch.optim.lr_scheduler import ConstantLR, CosineAnnealingLR, LinearLR, LRScheduler, SequentialLR

from forsim.schedule_checks import schedule_args_problems


def round_lr(base_lr: float, iteration: int, round_decay: float, min_lr: float) -> float:
    """Round ``iteration``'s peak rate: ``max(base_lr * round_decay**iteration, min_lr)`` (RIFT's
    ``rlft_pluto.py``: ``max(initial_lr * cl_lr_decay ** current_epoch, min_lr)``)."""
    return max(float(base_lr) * float(round_decay) ** int(iteration), float(min_lr))


def _start_round(optimizer: Optimizer, peak: float) -> None:
    """Every group starts the round at ``peak``, the schedulers' base (``initial_lr``, which torch only sets where
    it is absent, so a kept optimiser would otherwise keep its first round's base)."""
    for group in optimizer.param_groups:
        group["lr"] = group["initial_lr"] = peak


def rift_schedule(optimizer: Optimizer, iteration: int, epochs: int, *, warmup_epochs: int = 3,
                  cosine_floor: float = 0.9, round_decay: float = 0.9, min_lr: float = 1e-6) -> LRScheduler:
    """RIFT's warm-up cosine for round ``iteration`` of ``epochs`` epochs, stepped once after each epoch (the
    module docstring gives the formula). The optimiser's groups are set to the round's peak
    (:func:`round_lr` of ``optimizer.defaults["lr"]``)."""
    problems = schedule_args_problems(warmup_epochs, cosine_floor, round_decay, min_lr, epochs)
    if problems:
        raise ValueError("; ".join(problems))
    peak = round_lr(optimizer.defaults["lr"], iteration, round_decay, min_lr)
    _start_round(optimizer, peak)
    # epoch e < warmup: (e + 1) / warmup of the peak, reaching it at e = warmup - 1 (a warm-up of 1: the peak)
    warmup = LinearLR(optimizer, start_factor=1.0 / warmup_epochs, end_factor=1.0,
                      total_iters=max(warmup_epochs - 1, 1))
    cosine = CosineAnnealingLR(optimizer, T_max=epochs - warmup_epochs, eta_min=cosine_floor * peak)
    return SequentialLR(optimizer, [warmup, cosine], milestones=[warmup_epochs])


def constant_schedule(optimizer: Optimizer, iteration: int, epochs: int) -> LRScheduler:
    """The optimiser's own rate in every epoch of every round."""
    return ConstantLR(optimizer, factor=1.0, total_iters=0)
