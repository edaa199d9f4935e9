"""The real domain's worlds behind one interface, with a world dimension (issue 27, item 2): :class:`Worlds`.

:class:`forsim.envs.torch_world.TorchWorld` is the batched implementation. :class:`HighwayEnvWorlds` steps ``E``
highway-env ``World``s (``forsim.envs.world``; ``MixedWorld`` on ``env=mix``) behind the same calls: it is the
reference the batched world is tested against, and the renderer. ``BatchedTrafficEnv`` (``forsim.envs.batched``) runs
on either, so one env, one CBV selector and one step serve both worlds.

Vehicle slots are the worlds' vehicle ids (the AV's is 0), as in ``TorchWorld``; a slot without a vehicle on the road
is not ``alive``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import torch

from forsim.envs.cbv import FREE
from forsim.plain import to_plain
from forsim.scene import Scene
from forsim.sim.traffic import DRIVER_FIELDS, Traffic


class Worlds(Protocol):
    """``E`` worlds of the real domain stepped together; every tensor has the world dim first.

    ``traffic``: :class:`forsim.sim.traffic.Traffic` ``[E, N]`` (``N = capacity`` vehicle slots; ``x, y, yaw, speed,
    crashed, alive`` are what an env reads); ``frames_per_decision``: frames of one decision step; ``dtype``: the
    state's float precision.
    """

    E: int
    capacity: int
    frames_per_decision: int
    dtype: torch.dtype
    device: torch.device
    traffic: Traffic

    def reset(self, seeds: Sequence[int], envs: Sequence[int] | torch.Tensor | None = None) -> None:
        """New episodes on highway-env seeds ``seeds`` in the worlds ``envs`` (default ``0 .. len(seeds) - 1``)."""

    def step_frame(self, acc: torch.Tensor | None = None, steer: torch.Tensor | None = None,
                   override: torch.Tensor | None = None) -> None:
        """One frame; the vehicles ``override [E, N]`` take the controls ``acc, steer [E, N]`` [m/s^2, rad]."""

    def on_road(self) -> torch.Tensor:
        """``[E, N]`` bool: highway-env's ``vehicle.on_road`` (False for the empty slots)."""

    @property
    def done(self) -> torch.Tensor:
        """``[E]`` bool: each world's episode is over (its duration, or the AV crashed or left the road)."""

    def av_lane_heading(self) -> torch.Tensor:
        """``[E]`` [rad]: the heading of the AV's lane at the AV (the CBV selection's frame)."""

    def cbv_routes(self) -> torch.Tensor:
        """``[E]`` bool: the worlds whose scenario chooses CBVs by conflicts along the routes."""

    def route_paths(self, horizon: float, step: float, min_speed: float = 0.0) -> torch.Tensor:
        """``[E, N, K, 2]`` [m]: each vehicle's path along its route at times ``0, step, ..., horizon`` [s]."""

    def scene(self, cbv: torch.Tensor | None = None) -> Scene:
        """The worlds' Scenes, batch ``[E]``; ``cbv [E, n]`` the vehicle slot of each CBV slot (``FREE``: none)."""

    def clone(self, index: Sequence[int] | torch.Tensor) -> Worlds:
        """Copies of the worlds ``index`` (repeats allowed) as they are now."""


class HighwayEnvWorlds:
    """``E`` highway-env worlds behind :class:`Worlds`' calls, one ``World`` (``MixedWorld``) each, stepped in turn.

    Args:
        env_cfg: ``cfg.env``; batch: E; duration: episode length [s] (default ``env_cfg.duration``); domain: the
            driving logs' domain (``cfg.demos``, as ``World``'s); dtype, device: of the exported tensors (the
            vehicles' own state is highway-env's float64); max_frames: the frames an episode may run (default its
            duration's), which sizes the intersection's slots.

    The slots are sized as ``TorchWorld``'s (:func:`forsim.envs.torch_world.episode_slots`), so both export the
    same shapes.
    """

    STATE: tuple[str, ...] = ()  # no tensor state: the worlds are Python objects (host_state holds them)
    HISTORY: tuple[str, ...] = ()
    drivers = None

    def __init__(self, env_cfg: Any, batch: int, duration: float | None = None, domain: Mapping | None = None,
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu", max_frames: int | None = None):
        from forsim.envs.mix import make_world
        from forsim.envs.torch_world import episode_slots, world_kinds

        cfg = to_plain(env_cfg)
        self.E, self.dtype, self.device = int(batch), dtype, torch.device(device)
        self.worlds = [make_world(cfg, duration=duration, domain=domain) for _ in range(self.E)]
        first = self.worlds[0]
        self.dt, self.frames_per_decision = first.dt, first.frames_per_decision
        kinds = world_kinds(cfg, to_plain(domain) if domain is not None else {}, duration)
        self.capacity, _ = episode_slots(kinds, self.dt, self.frames_per_decision, max_frames)
        self.seeds = torch.full((self.E,), -1, dtype=torch.int64)
        self.traffic = self._empty_traffic()

    # --- episodes ---------------------------------------------------------------------------------------

    def reset(self, seeds: Sequence[int], envs: Sequence[int] | torch.Tensor | None = None) -> None:
        envs = list(range(len(seeds))) if envs is None else torch.as_tensor(envs).reshape(-1).tolist()
        if len(envs) != len(seeds):
            raise ValueError(f"reset: {len(seeds)} seeds for {len(envs)} worlds")
        for e, seed in zip(envs, seeds, strict=True):
            self.worlds[e].reset(int(seed))
            self.seeds[e] = int(seed)
        self._export()

    def step_frame(self, acc: torch.Tensor | None = None, steer: torch.Tensor | None = None,
                   override: torch.Tensor | None = None) -> None:
        for e, world in enumerate(self.worlds):
            controls = {}
            if override is not None:
                slots = override[e].nonzero()[:, 0].tolist()
                controls = {n: (float(acc[e, n]), float(steer[e, n])) for n in slots}
            world.step_frame(controls)
        self._export()

    def clone(self, index: Sequence[int] | torch.Tensor) -> HighwayEnvWorlds:
        index = torch.as_tensor(index, dtype=torch.int64).reshape(-1).tolist()
        new = copy.copy(self)
        new.E = len(index)
        new.worlds = [copy.deepcopy(self.worlds[i]) for i in index]
        new.seeds = self.seeds[index].clone()
        new._export()
        return new

    def host_state(self) -> dict[str, list]:
        """The worlds as they are (copies), for ``BatchedTrafficEnv.episodes_state``."""
        return {"worlds": [copy.deepcopy(w) for w in self.worlds], "seeds": self.seeds.tolist()}

    def load_host_state(self, state: Mapping[str, list]) -> None:
        self.worlds = [copy.deepcopy(w) for w in state["worlds"]]
        self.seeds = torch.as_tensor(state["seeds"], dtype=torch.int64)
        self._export()

    # --- what an env reads --------------------------------------------------------------------------------

    @property
    def done(self) -> torch.Tensor:
        return torch.tensor([bool(w.done) for w in self.worlds], device=self.device)

    @property
    def frame(self) -> torch.Tensor:
        """``[E]`` frames since each world's reset."""
        return torch.tensor([int(w.frame) for w in self.worlds], device=self.device)

    def rows(self) -> torch.Tensor:
        """``[E, N, F]`` float32: every vehicle's current ``AgentFeature`` row (``World.state``'s), zeros elsewhere."""
        out = None
        for e, world in enumerate(self.worlds):
            ids, rows = world.state()
            if out is None:
                out = torch.zeros(self.E, self.capacity, rows.shape[-1], dtype=torch.float32)
            out[e, torch.from_numpy(ids)] = torch.from_numpy(rows)
        return out.to(self.device)

    def av_on_road(self) -> torch.Tensor:
        """``[E]`` bool: each AV on its lane (``vehicle.on_road``)."""
        return torch.tensor([bool(w.av.on_road) for w in self.worlds], device=self.device)

    def on_road(self) -> torch.Tensor:
        out = torch.zeros(self.E, self.capacity, dtype=torch.bool)
        for e, world in enumerate(self.worlds):
            out[e, torch.from_numpy(world.ids())] = torch.from_numpy(world.on_road())
        return out.to(self.device)

    def av_lane_heading(self) -> torch.Tensor:
        headings = []
        for world in self.worlds:
            lane = world.av.lane
            headings.append(lane.heading_at(lane.local_coordinates(world.av.position)[0]))
        return torch.tensor(headings, dtype=self.dtype, device=self.device)

    def cbv_routes(self) -> torch.Tensor:
        return torch.tensor([bool(w.cbv_routes) for w in self.worlds], device=self.device)

    def scenario_names(self) -> list[str]:
        """Each world's scenario (its episode's, on ``env=mix``)."""
        return [str(w.scenario) for w in self.worlds]

    def route_paths(self, horizon: float, step: float, min_speed: float = 0.0) -> torch.Tensor:
        K = round(horizon / step) + 1
        out = torch.zeros(self.E, self.capacity, K, 2, dtype=self.dtype)
        for e, world in enumerate(self.worlds):
            ids = world.ids()
            out[e, torch.from_numpy(ids)] = torch.from_numpy(world.route_paths(ids, horizon, step, min_speed)).to(
                self.dtype)
        return out.to(self.device)

    def scene(self, cbv: torch.Tensor | None = None) -> Scene:
        scenes = []
        for e, world in enumerate(self.worlds):
            slots = {} if cbv is None else {int(n): k for k, n in enumerate(cbv[e].tolist()) if n != FREE}
            scenes.append(world.scene(slots))
        return torch.stack(scenes).to(self.device)

    # --- the vehicles as tensors --------------------------------------------------------------------------

    def _empty_traffic(self) -> Traffic:
        E, N = self.E, self.capacity
        zeros = torch.zeros(E, N, dtype=self.dtype)
        ints = torch.zeros(E, N, dtype=torch.int64)
        false = torch.zeros(E, N, dtype=torch.bool)
        return Traffic(x=zeros.clone(), y=zeros.clone(), yaw=zeros.clone(), speed=zeros.clone(), acc=zeros.clone(),
                       steer=zeros.clone(), lane=ints.clone(), target_lane=ints.clone(), target_speed=zeros.clone(),
                       timer=zeros.clone(), crashed=false.clone(), alive=false.clone(),
                       impact=torch.zeros(E, N, 2, dtype=self.dtype), has_impact=false.clone(),
                       **{k: zeros.clone() for k in DRIVER_FIELDS}, route=torch.full((E, N, 0), -1),
                       route_head=ints.clone(), route_lane=ints.clone(), batch_size=[E, N])

    def _export(self) -> None:
        """``traffic`` from the worlds' vehicles: kinematics, controls, target speed, crashed, alive (by id)."""
        E, N = self.E, self.capacity
        rows = np.zeros((E, N, 8))
        alive = np.zeros((E, N), bool)
        for e, world in enumerate(self.worlds):
            if world.frame is None:
                continue
            ids = world.ids()
            if len(ids) and ids.max() >= N:
                raise RuntimeError(f"world {e}: vehicle id {ids.max()} past the {N} slots the worlds were sized for "
                                   "(the episode ran past the frames it was sized for: max_frames)")
            rows[e, ids] = [(v.position[0], v.position[1], v.heading, v.speed, v.action.get("acceleration", 0.0),
                             v.action.get("steering", 0.0), getattr(v, "target_speed", v.speed), v.crashed)
                            for v in world.vehicles]
            alive[e, ids] = True
        values = torch.from_numpy(rows).to(self.dtype)
        t = self._empty_traffic()
        for k, name in enumerate(("x", "y", "yaw", "speed", "acc", "steer", "target_speed")):
            setattr(t, name, values[..., k])
        t.crashed = torch.from_numpy(rows[..., 7] > 0.5)
        t.alive = torch.from_numpy(alive)
        self.traffic = t if self.device.type == "cpu" else t.to(self.device)
