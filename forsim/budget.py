"""The rules of ``budget.*`` (``conf/budget/*.yaml``): how much each stage may spend. Each stage checks its own
part where it starts (:func:`stage_problems`: the driving logs :func:`forsim.demos.load_or_build_demos`,
pre-training :func:`forsim.pretrain.train`, fine-tuning :class:`forsim.finetune.FineTuner`, the probe
:class:`forsim.probe.ProbeSet`, the evaluation :func:`forsim.evaluate.eval_episodes`), and the config check
gathers them all (:func:`budget_problems`; ``budget.frea`` is FREA's: :mod:`forsim.frea.checks`). No torch here
(:mod:`forsim.checks`)."""

from __future__ import annotations

from forsim.checks import Rules, lookup

WHOLE, POSITIVE, FRACTION = "whole", "positive", "fraction"  # forsim.checks.Rules' rules
# stage -> key -> (rule, its options)
RULES: dict[str, dict[str, tuple[str, dict]]] = {
    "demos": {"episodes": (WHOLE, {}), "duration": (POSITIVE, {})},  # episodes logged, each duration [s]
    "pretrain": {"epochs": (WHOLE, {}), "batch_size": (WHOLE, {}),
                 "val_fraction": (FRACTION, {})},  # the held-out share of the episodes
    # torch_worlds: on world=torch, the worlds that collect at once (null allowed)
    "finetune": {"iterations": (WHOLE, {}), "steps_per_iteration": (WHOLE, {}),
                 "torch_worlds": (WHOLE, {"nullable": True})},
    "probe": {"episodes": (WHOLE, {}), "duration": (POSITIVE, {}), "states": (WHOLE, {})},
    # torch_episodes: on world=torch, where the budget sets it (forsim.evaluate.eval_episodes)
    "eval": {"episodes": (WHOLE, {}), "torch_episodes": (WHOLE, {"optional": True}), "duration": (POSITIVE, {})},
}


def stage_problems(stage: str, node, key: str | None = None) -> list[str]:
    """What is wrong with ``budget.<stage>`` (``node``), each problem under ``key`` (default ``budget.<stage>``)."""
    r = Rules(node, key or f"budget.{stage}")
    for name, (rule, options) in RULES[stage].items():
        getattr(r, rule)(name, **options)
    return r.problems


def budget_problems(budget, key: str = "budget") -> list[str]:
    """Every stage's rules of ``cfg.budget`` but FREA's."""
    return [p for stage in RULES for p in stage_problems(stage, lookup(budget, stage), f"{key}.{stage}")]
