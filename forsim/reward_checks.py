"""The rules of a reward config (``conf/reward/*.yaml``, the run's ``reward`` and an algo's ``step_reward``): a
discount in (0, 1], ``lane_terms`` one of :data:`LANE_TERMS` and numeric weights, each a weight of the model its
``_target_`` builds. The reward models' constructors check them (:class:`forsim.reward.RewardModel`); apart from
them, which import torch, so that the config check reads them at once (:mod:`forsim.checks`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from forsim.checks import MISSING, Rules
from forsim.plain import to_plain

CONFIG_KEYS = ("_target_", "name", "gamma", "lane_terms")  # a reward config's keys that are not weights
# What the forward simulation's d and theta are measured against (forsim.reward): RIFT's, each candidate's own
# points against its own reference line; or the rollout's states against their closest lane.
LANE_TERMS = ("reference", "closest")
NULLABLE = ("v_max",)  # weights that may be null (DenseWeights.v_max: the lane's speed limit)


def reward_problems(reward, key: str = "reward", weights: Sequence[str] | None = None,
                    model: str = "this reward") -> list[str]:
    """What is wrong with ``reward`` (a reward config, or a model's constructor arguments): ``gamma`` in (0, 1],
    every other key a number and, given the names of the model's ``weights``, one of them."""
    r = Rules(reward, key)
    r.fraction("gamma", closed=True)
    if r.get("lane_terms", optional=True) is not MISSING:
        r.one_of("lane_terms", LANE_TERMS)
    given = [k for k in (to_plain(reward) if isinstance(reward, Mapping) else {}) if k not in CONFIG_KEYS]
    for name in given:
        if weights is not None and name not in weights:
            r.add(f"{r.key(name)}: {model} has no such weight; it takes {', '.join(weights)}")
        else:
            r.number(name, nullable=name in NULLABLE)
    return r.problems
