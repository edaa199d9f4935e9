"""Which recipe a run follows, chosen by ``algo.recipe`` (every ``conf/algo/*.yaml`` declares it), and the rules
of the algo's keys that the recipe's training loop reads. :func:`forsim.run.run` runs the recipe:

- ``finetune``: driving logs, pre-training, fine-tuning (:class:`forsim.finetune.FineTuner`; an algo without a
  ``loss``, il and idm, evaluates the pre-trained policy as is), then the evaluation;
- ``frea``: :mod:`forsim.frea`'s own stages (feasibility, PPO from scratch), then the evaluation.

No torch here (:mod:`forsim.checks`): the config check reads it.
"""

from __future__ import annotations

from forsim.checks import Rules, check, lookup

RECIPES = ("finetune", "frea")


def algo_problems(cfg_algo, key: str = "algo") -> list[str]:
    """What is wrong with ``cfg.algo``'s recipe and, where the algo trains (it has a ``loss``), the passes over
    each iteration's rows (``epochs``) and the mini-batch size (``batch_size``)."""
    r = Rules(cfg_algo, key)
    r.one_of("recipe", RECIPES)
    if lookup(cfg_algo, "loss"):
        r.whole("epochs")
        r.whole("batch_size")
    return r.problems


def recipe_of(cfg_algo) -> str:
    """``cfg.algo.recipe`` (a ``ConfigError`` naming the key where it is missing or unknown)."""
    r = Rules(cfg_algo, "algo")
    recipe = r.one_of("recipe", RECIPES)
    check(r.problems)
    return recipe
