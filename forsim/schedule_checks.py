"""The rules of ``cfg.schedule`` (``conf/schedule/*.yaml``, read by :mod:`forsim.schedule`, whose
:func:`~forsim.schedule.rift_schedule` checks its arguments too). Apart from the schedules, which import torch, so that
the config check reads them at once (:mod:`forsim.checks`)."""

from __future__ import annotations

from forsim.checks import MISSING, Rules, lookup


def schedule_args_problems(warmup_epochs, cosine_floor, round_decay, min_lr, epochs=None,
                           key: str = "schedule.build") -> list[str]:
    """What is wrong with :func:`rift_schedule`'s arguments (``epochs``: the algo's, where known)."""
    r = Rules({"warmup_epochs": warmup_epochs, "cosine_floor": cosine_floor, "round_decay": round_decay,
               "min_lr": min_lr}, key)
    warm = r.whole("warmup_epochs")
    r.fraction("cosine_floor", closed=True)
    r.fraction("round_decay", closed=True)
    low = r.number("min_lr")
    if isinstance(low, int | float) and not isinstance(low, bool) and low < 0:
        r.add(f"{r.key('min_lr')}={low!r} must be >= 0")
    if isinstance(warm, int) and isinstance(epochs, int) and warm >= epochs:
        r.add(f"{r.key('warmup_epochs')}={warm} must be below algo.epochs={epochs} (the cosine needs an epoch): "
              "lower it or raise algo.epochs")
    return r.problems


SCHEDULES = ("forsim.schedule.rift_schedule", "forsim.schedule.constant_schedule")  # build._target_'s choices


def schedule_problems(cfg) -> list[str]:
    """What is wrong with ``cfg.schedule`` (a known ``build._target_``, RIFT's arguments, ``fresh_optimizer`` a
    bool), read against ``cfg.algo.epochs``."""
    node = lookup(cfg, "schedule")
    if node is MISSING or node is None:
        return ["schedule is missing: choose one of conf/schedule/ (schedule=rift or schedule=constant)"]
    r = Rules(node, "schedule")
    target = r.one_of("build._target_", SCHEDULES)
    fresh = r.get("fresh_optimizer")
    if fresh is not MISSING and not isinstance(fresh, bool):
        r.add(f"schedule.fresh_optimizer={fresh!r} must be true or false")
    if target == "forsim.schedule.rift_schedule":
        epochs = lookup(cfg, "algo.epochs")
        b = {k: lookup(node, f"build.{k}") for k in ("warmup_epochs", "cosine_floor", "round_decay", "min_lr")}
        if any(v is MISSING for v in b.values()):
            r.add(f"schedule.build needs {', '.join(b)}: conf/schedule/rift.yaml sets them")
        else:
            r.problems += schedule_args_problems(**b, epochs=epochs if isinstance(epochs, int) else None)
    return r.problems
