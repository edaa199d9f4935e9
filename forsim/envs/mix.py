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
a scenario that sets them otherwise is a config error (:func:`forsim.envs.checks.mix_problems`).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from forsim.checks import check
from forsim.envs.checks import SHAPE_KEYS, mix_problems
from forsim.envs.world import World, lane_points
from forsim.plain import to_plain

MIX_STREAM = 0x6D6978  # ("mix"): the scenario draw's own stream, apart from highway-env's use of the seed


def is_mix(env_cfg: Mapping) -> bool:
    """Whether ``env_cfg`` (``cfg.env``) is a mix of scenarios (it has ``mix`` weights)."""
    return env_cfg.get("mix") is not None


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
        check(mix_problems(env_cfg))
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
