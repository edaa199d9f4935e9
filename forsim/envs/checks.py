"""The rules of ``env.*`` (``conf/env/*.yaml``: the real domain's scenario, its Scene export and CBV slots, and
``env=mix``'s weights) and ``world.*`` (``conf/world/*.yaml``: who steps it). The envs' constructors check them
(:class:`forsim.envs.batched.BatchedTrafficEnv`,
:class:`forsim.envs.torch_world.TorchWorld`, :class:`forsim.envs.mix.MixedWorld`) and so does the config check,
which reads this module without importing torch or highway-env (:mod:`forsim.checks`)."""

from __future__ import annotations

from collections.abc import Mapping

from forsim.checks import MISSING, Rules, lookup
from forsim.envs.coverage import DTYPE_NAMES
from forsim.plain import to_plain

SHARED_KEYS = ("dt", "decision_period", "n_cbv")  # a scenario of the mix must agree with the mix on these
SHAPE_KEYS = ("max_agents", "history", "max_lanes")  # the Scene's shape (under a mix, the mix's for every scenario)
CROP_KEYS = ("lane_spacing", "crop_back", "crop_ahead")  # [m] the lane export (under a mix, each scenario's own)
WORLDS = ("torch", "highway_env")  # world.name (world=auto resolves to one of them)
# cfg.collection, how fine-tuning collects (forsim.finetune): the batched world's episodes go on across the
# iterations, or each iteration starts new ones
COLLECTIONS = ("continuous", "fresh")


def env_problems(env, key: str = "env") -> list[str]:
    """What is wrong with ``env`` (``cfg.env``, or an env's constructor arguments): the time step, decision period
    and duration (> 0; null under a mix: each scenario's own), the CBV slots and radii (the release radius no
    smaller than the choice radius), the Scene export (``scene``) and, for ``env=mix``, its weights
    (:func:`mix_problems`) and each drawn scenario's own config."""
    r = Rules(env, key)
    mix = lookup(env, "mix")
    mixed = mix is not MISSING and mix is not None
    r.positive("dt")
    r.positive("decision_period")
    r.positive("duration", nullable=mixed)
    r.whole("n_cbv")
    radius, release = r.positive("cbv_radius"), r.positive("cbv_release_radius")
    if radius and release and release < radius:
        r.add(f"{r.key('cbv_release_radius')}={release} is below {r.key('cbv_radius')}={radius}: "
              "a CBV would be released as soon as it is chosen")
    for name in SHAPE_KEYS:
        r.whole(f"scene.{name}")
    if not mixed:
        for name in CROP_KEYS:
            r.positive(f"scene.{name}")
        return r.problems
    problems = mix_problems(env, key)
    scenarios = to_plain(lookup(env, "scenarios") or {})
    for name in to_plain(mix):
        if isinstance(scenarios.get(name), Mapping):
            problems += env_problems(scenarios[name], f"{key}.scenarios.{name}")
    return r.problems + problems


def mix_problems(env_cfg, key: str = "env") -> list[str]:
    """What is wrong with a mix config (``forsim.envs.mix``): weights that are not non-negative numbers, summing
    to more than 0, each naming a scenario of ``scenarios``; scenarios that disagree with the mix on
    ``SHARED_KEYS``."""
    cfg = to_plain(env_cfg)
    weights, scenarios = cfg.get("mix") or {}, cfg.get("scenarios") or {}
    problems = []
    for name, w in weights.items():
        if name not in scenarios:
            problems.append(f"{key}.mix.{name}: no such scenario in {key}.scenarios ({', '.join(sorted(scenarios))})")
        if isinstance(w, bool) or not isinstance(w, int | float) or w < 0:
            problems.append(f"{key}.mix.{name}={w!r} must be a number >= 0 (its weight in the draw)")
    if not problems and not sum(weights.values()) > 0:
        problems.append(f"{key}.mix={weights}: the weights sum to 0; give at least one scenario a weight > 0")
    for name in weights:
        for shared_key in SHARED_KEYS:
            own, shared = (scenarios.get(name) or {}).get(shared_key), cfg.get(shared_key)
            if own is not None and own != shared:
                problems.append(f"{key}.scenarios.{name}.{shared_key}={own} differs from the mix's "
                                f"{key}.{shared_key}={shared}: the scenarios of a mix share it")
    return problems


def torch_world_problems(world, key: str = "world") -> list[str]:
    """What is wrong with the batched world's settings (``cfg.world`` on ``world=torch``, or
    :class:`~forsim.envs.torch_world.TorchWorld`'s arguments): a positive batch, a known dtype."""
    r = Rules(world, key)
    r.whole("batch", why="worlds stepped at once")
    r.one_of("dtype", DTYPE_NAMES)
    return r.problems


def world_problems(world, key: str = "world") -> list[str]:
    """What is wrong with ``cfg.world``: a known world and, for the batched one, its settings."""
    r = Rules(world, key)
    if r.one_of("name", WORLDS) == "torch":
        return r.problems + torch_world_problems(world, key)
    return r.problems


def collection_problems(cfg) -> list[str]:
    """What is wrong with ``cfg.collection`` (:data:`COLLECTIONS`; absent: continuous)."""
    value = lookup(cfg, "collection")
    if value is MISSING or value in COLLECTIONS:
        return []
    return [f"collection={value!r}: one of continuous (the batched world's episodes go on across the fine-tuning's "
            "iterations; the default) or fresh (each iteration starts new episodes)"]
