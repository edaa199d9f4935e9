"""``env=mix``: each episode's scenario drawn from a weighted list, as RIFT's CARLA towns mix junctions,
turns, merges and straight roads along the AV's routes.

``conf/env/mix.yaml`` holds every scenario's own config (``scenarios.<name>``: the ``conf/env/<name>.yaml``
it composes) and the weights (``mix.<name>``, any non-negative numbers; 0 leaves a scenario out). The
episode with highway-env seed ``s`` plays ``scenario_of(s, weights)``: a draw from its own random stream,
fixed by the seed alone, so the driving logs, collection and evaluation draw the same way, and every row
of a table drives the same scenarios on the same evaluation seeds.

``MixedWorld`` keeps one ``forsim.envs.world.World`` per scenario and resets the one its seed draws; the
rest of the ``World`` interface is the current scenario's. Each scenario keeps its own road, traffic,
CBV selection (``cbv_routes``) and lane export (``lane_spacing`` and crop); the mix fixes what the Scene's
shape depends on, so that scenes of different scenarios stack: ``scene.max_agents``, ``scene.history``
and ``scene.max_lanes`` from the mix's ``scene``, and every lane padded to the most points any
scenario's crop has (``lane_points``). The time step, decision period and CBV slots are the mix's too;
a scenario that sets them otherwise is a config error.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from forsim.config import to_plain
from forsim.envs.world import World, lane_points

MIX_STREAM = 0x6D6978  # ("mix"): the scenario draw's own stream, apart from highway-env's use of the seed
SHARED_KEYS = ("dt", "decision_period", "n_cbv")  # a scenario of the mix must agree with the mix on these
SHAPE_KEYS = ("max_agents", "history", "max_lanes")  # the Scene shape, the mix's for every scenario


def is_mix(env_cfg: Mapping) -> bool:
    """Whether ``env_cfg`` (``cfg.env``) is a mix of scenarios (it has ``mix`` weights)."""
    return env_cfg.get("mix") is not None


def mix_problems(env_cfg: Mapping) -> list[str]:
    """What is wrong with a mix config (``forsim.config.validate`` reports it): weights that are not
    non-negative numbers, summing to more than 0, each naming a scenario of ``scenarios``; scenarios that
    disagree with the mix on ``SHARED_KEYS``."""
    cfg = to_plain(env_cfg)
    weights, scenarios = cfg.get("mix") or {}, cfg.get("scenarios") or {}
    problems = []
    for name, w in weights.items():
        if name not in scenarios:
            problems.append(f"env.mix.{name}: no such scenario in env.scenarios ({', '.join(sorted(scenarios))})")
        if isinstance(w, bool) or not isinstance(w, int | float) or w < 0:
            problems.append(f"env.mix.{name}={w!r} must be a number >= 0 (its weight in the draw)")
    if not problems and not sum(weights.values()) > 0:
        problems.append(f"env.mix={weights}: the weights sum to 0; give at least one scenario a weight > 0")
    for name in weights:
        for key in SHARED_KEYS:
            own, shared = (scenarios.get(name) or {}).get(key), cfg.get(key)
            if own is not None and own != shared:
                problems.append(f"env.scenarios.{name}.{key}={own} differs from the mix's env.{key}={shared}: "
                                "the scenarios of a mix share it")
    return problems


def weights_of(env_cfg: Mapping) -> dict[str, float]:
    """The scenarios drawn (weight > 0) and their probabilities, in config order."""
    weights = {k: float(w) for k, w in to_plain(env_cfg)["mix"].items() if w > 0}
    total = sum(weights.values())
    return {k: w / total for k, w in weights.items()}


def scenario_of(seed: int, probabilities: Mapping[str, float]) -> str:
    """The scenario of the episode with highway-env seed ``seed``: one draw from ``probabilities``
    (``weights_of``) on the stream ``(MIX_STREAM, seed)``."""
    names = list(probabilities)
    rng = np.random.default_rng([MIX_STREAM, int(seed)])
    return names[int(rng.choice(len(names), p=np.array([probabilities[n] for n in names])))]


def scenario_configs(env_cfg: Mapping) -> dict[str, dict]:
    """Each drawn scenario's world config: its own ``scenarios.<name>``, with the mix's time step, decision
    period and Scene shape (``SHAPE_KEYS``); its lane spacing and crop stay its own."""
    cfg = to_plain(env_cfg)
    out = {}
    for name in weights_of(cfg):
        own = dict(cfg["scenarios"][name])
        own.update({k: cfg[k] for k in ("dt", "decision_period")}, name=name)
        own["scene"] = {**own["scene"], **{k: cfg["scene"][k] for k in SHAPE_KEYS}}
        out[name] = own
    return out


def scene_shape(env_cfg: Any) -> tuple[int, int, int, int]:
    """``(N, H, L, P)`` of the Scenes ``make_world(env_cfg)`` exports: agents, history frames, lanes, points
    per lane (under a mix, the most any of its scenarios' crops has)."""
    cfg = to_plain(env_cfg)
    scene = cfg["scene"]
    points = (max(lane_points(c["scene"]) for c in scenario_configs(cfg).values()) if is_mix(cfg)
              else lane_points(scene))
    return int(scene["max_agents"]), int(scene["history"]), int(scene["max_lanes"]), points


class MixedWorld:
    """One ``World`` per scenario of a mix (see the module docstring); ``reset(seed)`` plays
    ``scenario_of(seed)``, every other attribute is the current scenario's ``World``'s.

    Args: as ``World``'s; ``duration`` (the budget's) applies to every scenario, as it does to one.
    """

    def __init__(self, env_cfg: Any, seed: int | None = None, duration: float | None = None,
                 domain: Mapping | None = None):
        problems = mix_problems(env_cfg)
        if problems:
            raise ValueError("invalid env=mix config:\n  - " + "\n  - ".join(problems))
        self.probabilities = weights_of(env_cfg)
        configs = scenario_configs(env_cfg)
        points = scene_shape(env_cfg)[3]
        self.worlds = {name: World(c, duration=duration, domain=domain, pad_points=points)
                       for name, c in configs.items()}
        self.current = next(iter(self.worlds.values()))
        if seed is not None:
            self.reset(seed)

    def reset(self, seed: int):
        """Reset the world of ``scenario_of(seed)`` with ``seed``; returns its first Scene."""
        self.current = self.worlds[scenario_of(seed, self.probabilities)]
        return self.current.reset(seed)

    def __getattr__(self, name: str):
        # Only reached for what MixedWorld itself lacks: the World interface, of the current scenario.
        if name in ("current", "worlds", "probabilities"):
            raise AttributeError(name)
        return getattr(self.current, name)


def make_world(env_cfg: Any, seed: int | None = None, duration: float | None = None,
               domain: Mapping | None = None) -> World | MixedWorld:
    """The real domain of ``cfg.env``: a ``World``, or for ``env=mix`` a ``MixedWorld``."""
    cls = MixedWorld if is_mix(to_plain(env_cfg)) else World
    return cls(env_cfg, seed=seed, duration=duration, domain=domain)
