"""The rules of ``budget.*`` (``conf/budget/*.yaml``): how much each stage may spend. Each stage checks its own
part where it starts (:func:`stage_problems`: the driving logs :func:`forsim.demos.load_or_build_demos`,
pre-training :func:`forsim.pretrain.train`, fine-tuning :class:`forsim.finetune.FineTuner`, the probe
:class:`forsim.probe.ProbeSet`, the evaluation :func:`forsim.evaluate.eval_episodes`), and the config check
gathers them all (:func:`budget_problems`; ``budget.frea`` is FREA's: :mod:`forsim.frea.checks`). No torch here
(:mod:`forsim.checks`).

The seed ranges of a run seed live here too (:data:`SEED_STRIDE`, :data:`SEED_OFFSETS`, :data:`SEEDS_PER_KIND`;
:func:`forsim.demos.episode_seeds` draws from them): they bound how many episodes a stage may play, so the config
check refuses a count beyond its range before anything is written.

``budget.eval.episodes`` is one key for both worlds: a budget gives each world its own count with
``${forsim.by_world:{highway_env: N, torch: M}}`` (:func:`forsim.config.register`); a number set on the command
line holds on either world."""

from __future__ import annotations

from forsim.checks import MISSING, Rules, lookup

SEED_STRIDE = 1_000_000  # seeds of one cfg.seed: [seed * STRIDE, (seed + 1) * STRIDE)
# Within that range: training seeds (driving logs, then collection) from 0, the probe set's from 400_000,
# evaluation's from 500_000.
SEED_OFFSETS = {"train": 0, "probe": 400_000, "eval": 500_000}
SEEDS_PER_KIND = {"train": 400_000, "probe": 100_000, "eval": 500_000}
# The largest run seed whose episode seeds fit in int64 (the batched world keeps them in an int64 tensor).
MAX_SEED = (2**63 - 1) // SEED_STRIDE - 1
WHOLE, POSITIVE, FRACTION = "whole", "positive", "fraction"  # forsim.checks.Rules' rules
# stage -> key -> (rule, its options)
RULES: dict[str, dict[str, tuple[str, dict]]] = {
    # episodes logged (training seeds; the collection's follow them, so at least one is left), each duration [s]
    "demos": {"episodes": (WHOLE, {"maximum": SEEDS_PER_KIND["train"] - 1,
                                   "why": "the training seeds of a run seed, the collection's after them"}),
              "duration": (POSITIVE, {})},
    # patience: epochs without a better held-out loss before stopping; radius [m]: samples near the AV
    "pretrain": {"epochs": (WHOLE, {}), "batch_size": (WHOLE, {}), "patience": (WHOLE, {}),
                 "predictor_epochs": (WHOLE, {}), "predictor_patience": (WHOLE, {}),  # the predictor's own
                 "val_fraction": (FRACTION, {}),  # the held-out share of the episodes
                 "lr": (POSITIVE, {}), "radius": (POSITIVE, {})},
    # torch_worlds: on world=torch, the worlds that collect at once (null allowed); batch_size: the fine-tuners'
    # mini-batch (algo.batch_size reads it)
    "finetune": {"iterations": (WHOLE, {}), "steps_per_iteration": (WHOLE, {}),
                 "torch_worlds": (WHOLE, {"nullable": True}), "batch_size": (WHOLE, {})},
    "probe": {"episodes": (WHOLE, {"maximum": SEEDS_PER_KIND["probe"], "why": "the probe seeds of a run seed"}),
              "duration": (POSITIVE, {}), "states": (WHOLE, {})},
    # episodes: on either world (forsim.evaluate.eval_episodes; a budget sets each world's with forsim.by_world)
    "eval": {"episodes": (WHOLE, {"maximum": SEEDS_PER_KIND["eval"], "why": "the evaluation seeds of a run seed"}),
             "duration": (POSITIVE, {})},
}
# Keys that are gone, with the one that replaced them: an old config that still sets one is refused, naming it.
RENAMED = {"eval": {"torch_episodes": "budget.eval.episodes (one key for both worlds; a budget sets each world's "
                                      "default with ${forsim.by_world:{highway_env: N, torch: M}})"}}


def stage_problems(stage: str, node, key: str | None = None) -> list[str]:
    """What is wrong with ``budget.<stage>`` (``node``), each problem under ``key`` (default ``budget.<stage>``)."""
    r = Rules(node, key or f"budget.{stage}")
    for name, (rule, options) in RULES[stage].items():
        getattr(r, rule)(name, **options)
    for old, new in RENAMED.get(stage, {}).items():
        if lookup(node, old) is not MISSING:
            r.add(f"{r.key(old)} is no longer read: use {new}")
    return r.problems


def budget_problems(budget, key: str = "budget") -> list[str]:
    """Every stage's rules of ``cfg.budget`` but FREA's."""
    return [p for stage in RULES for p in stage_problems(stage, lookup(budget, stage), f"{key}.{stage}")]
