"""The rules of the forward simulation's own config keys: ``collision`` (``conf/collision/*.yaml``, read by
:class:`forsim.rollout.collide.BoxInflation`, whose constructor checks them too) and ``others.held``
(:mod:`forsim.rollout.others`). Apart from the classes, which import torch, so that the config check reads them at
once (:mod:`forsim.checks`)."""

from __future__ import annotations

from forsim.checks import MISSING, Rules

FACTORS = ("length_min", "width_min", "ratio", "slow_factor")  # scale a box: > 0
GROWTHS = ("length_growth", "width_growth", "slow_speed")  # >= 0
HELD_CONTROLS = ("rift", "acceleration")  # what constant action holds (forsim.rollout.others)


def collision_problems(node, key: str = "collision") -> list[str]:
    """What is wrong with a ``collision`` config: its box factors > 0, its growth rates and speed threshold >= 0."""
    r = Rules(node, key)
    for name in FACTORS:
        r.positive(name)
    for name in GROWTHS:
        value = r.number(name)
        if isinstance(value, int | float) and value < 0:
            r.add(f"{r.key(name)}={value!r} must be >= 0")
    return r.problems


def others_problems(node, key: str = "others") -> list[str]:
    """What is wrong with an ``others`` config: ``held`` one of :data:`HELD_CONTROLS` (optional: a paradigm built
    without it holds the current acceleration)."""
    r = Rules(node, key)
    if r.get("held", optional=True) is not MISSING:
        r.one_of("held", HELD_CONTROLS)
    return r.problems
