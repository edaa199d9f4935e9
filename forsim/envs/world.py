"""The real domain: one highway-env world, stepped frame by frame, exported as a cheap ``Scene``.

Every vehicle, the AV included, is a highway-env ``IDMVehicle`` (IDM + MOBIL; the AV is our PDM-Lite
stand-in, background vehicles are highway-env's ``other_vehicles_type``, randomised as highway-env
does). ``env.step`` is never called on the fast path: it would run the pandas ``Kinematics``
observation that the ``Scene`` export replaces. ``step_frame`` advances the road by one frame exactly
as ``AbstractEnv._simulate`` does (``road.act()``, ``road.step(dt)``, time), except that chosen vehicles
(the CBVs) may be driven by a given ``(acceleration, steering)`` control instead of their IDM.

    world = World(cfg.env, seed=0)           # or World(cfg.env) then world.reset(seed)
    while not world.done:
        for _ in range(world.frames_per_decision):
            world.step_frame({cbv_id: (acc, steer)})
        scene = world.scene({cbv_id: 0})

The driving logs may come from another domain (``conf/demos/human.yaml``, passed as ``domain``): each
episode then draws its road (highway-env config keys: lane count, vehicle count, density) and makes every
vehicle, the AV included, a ``HumanDriver`` with its own drawn IDM/MOBIL parameters, a reaction time and
lane-keeping wander. Without a domain (``demos=matched``, and always in collection and evaluation) the
world is highway-env's own.

Vehicle ids are our own counters, stored on each vehicle as ``vehicle.forsim_id`` (0 is the AV, the
rest in ``road.vehicles`` order at reset; later arrivals get the next ids), so they survive pickling
and deep copies, unlike ``id(vehicle)``.

State kept:

- a ring buffer of the last ``H`` frames of every vehicle's ``AgentFeature`` row, written every frame (NumPy,
  exported with one ``torch.from_numpy`` per field).
  ``ACC`` / ``STEER`` are the command that was applied in the step that led to the frame (highway-env's
  ``vehicle.action`` after ``road.step``), so ``speed[t] = speed[t-1] + ACC[t] * dt``; 0 at reset.
- the lane map, read once per road network (the road is static): the network as a one-world float64
  ``forsim.sim.road.Road`` (``network_arrays``, as ``TorchWorld`` reads its roads: per highway-env lane an
  arc-length table of its centre line, 2 points for a straight lane, exact, every 0.5 m for a curved one such
  as the merge ramp's ``SineLane``; width, speed limit, full length (arc length), left / right neighbours (same
  ``(from, to)`` edge, index -1 / +1: highway-env's ``LANE_LEFT`` / ``LANE_RIGHT``, on the ``d < 0`` / ``d > 0``
  side)) and the Scene's topology (``scene_topology``): each lane's successor (where highway-env's
  ``next_lane`` takes a vehicle without a route at the lane's end; at a junction, of several branches the one
  its rule picks) and the other branches there (``Scene.lane_branches``).
  Each export crops the lanes around the AV with ``forsim.sim.crop.crop_lanes``, the batched torch world's
  crop, on this one world: every lane cropped to ``[s_av - crop_back, s_av + crop_ahead]`` around the AV's
  projection on that lane, resampled at ``lane_spacing`` to ``P`` points (the lane's exact ends are kept as
  end points), and the ``L`` nearest lanes with at least two points in the window kept.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401 - registers the highway-env environments with gymnasium
import numpy as np
import torch
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.utils import class_from_path
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from forsim.plain import to_plain
from forsim.scene import (
    MAX_BRANCHES,
    N_AGENT_FEATURES,
    ROLE_AV,
    ROLE_BACKGROUND,
    ROLE_CBV,
    ROLE_PAD,
    ROUTE_LANES,
    Scene,
)
from forsim.sim.crop import crop_lanes
from forsim.sim.road import network_arrays, network_keys, road_from_arrays

# Scenario names -> highway-env ids. The junctions are highway-env's, with the AV given the route
# highway-env plans for its ego vehicle: the roundabout's from the south entry to the north exit
# (``plan_route_to("nxs")``), the intersection's from the south approach to ``highway.destination``.
SCENARIOS = {"highway": "highway-v0", "merge": "merge-v0", "roundabout": "roundabout-generic-v0",
             "intersection": "intersection-v0"}

Control = tuple[float, float]  # (acceleration [m/s^2], front-wheel steering [rad])


class JunctionIDMVehicle(IDMVehicle):
    """highway-env's ``IDMVehicle``, as the intersection's background traffic (``other_vehicles_type`` in
    ``conf/env/intersection.yaml``).

    ``IntersectionEnv._make_vehicles`` sets IDM constants on the class it spawns (jam distance
    ``DISTANCE_WANTED`` = 7 m, ``COMFORT_ACC_MAX`` = 6 m/s^2, ``COMFORT_ACC_MIN`` = -3 m/s^2): on
    ``IDMVehicle`` itself that would change every other world in the process. On this subclass the
    intersection's vehicles drive exactly as highway-env's, and nothing else does."""


def env_id(scenario: str) -> str:
    """The gymnasium id of a scenario name (``highway``, ``merge``) or of a highway-env id given as is."""
    if scenario in SCENARIOS:
        return SCENARIOS[scenario]
    if "-v" in scenario:
        return scenario
    raise ValueError(f"env.scenario={scenario!r}: choose one of {sorted(SCENARIOS)} or a highway-env id")


def highway_config(env_cfg: Mapping) -> dict:
    """The dict given to highway-env's ``configure()`` (shallow merge: top-level keys only)."""
    dt, period = float(env_cfg["dt"]), float(env_cfg["decision_period"])
    config = dict(env_cfg.get("highway") or {})
    config.update(
        simulation_frequency=round(1.0 / dt),
        policy_frequency=1.0 / period,
        duration=float(env_cfg["duration"]),
    )
    return config


def lane_points(scene_cfg: Mapping) -> int:
    """P, the points of a cropped lane of the Scene export: ``crop_back + crop_ahead`` every ``lane_spacing``."""
    span = float(scene_cfg["crop_back"]) + float(scene_cfg["crop_ahead"])
    return round(span / float(scene_cfg["lane_spacing"])) + 1


def scene_topology(network, slots: int | None = None) -> dict[str, np.ndarray]:
    """The lane topology the Scene exports of a highway-env network, its lanes in graph order (``network_keys``, the
    lane slots of ``network_arrays``): ``successor [slots]`` (``_LaneMap._successor``: no U-turns) and ``branches
    [slots, MAX_BRANCHES]`` (``_LaneMap._branches``: the other ways on), padded with -1 to ``slots`` (default: the
    network's lanes)."""
    keys = network_keys(network)
    index = {k: j for j, k in enumerate(keys)}
    n = len(keys) if slots is None else int(slots)
    successor = np.full(n, -1, dtype=np.int64)
    branches = np.full((n, MAX_BRANCHES), -1, dtype=np.int64)
    for j, k in enumerate(keys):
        successor[j] = _LaneMap._successor(network, k, index)
        branches[j] = _LaneMap._branches(network, k, index, int(successor[j]))
    return {"successor": successor, "branches": branches}


class _LaneMap:
    """A static road network as the Scene export reads it: its lanes' highway-env ``keys`` in graph order and their
    ``index``, the network as a one-world float64 ``road`` (``forsim.sim.road.network_arrays``, ``TorchWorld``'s
    builder) and the Scene's topology (:func:`scene_topology`: ``successor [La]`` in NumPy for the route lanes, and
    ``topology``, ``successor [1, La]`` and ``branches [1, La, MAX_BRANCHES]`` tensors for
    :func:`forsim.sim.crop.crop_lanes`)."""

    def __init__(self, network):
        arrays = network_arrays(network)
        self.keys = arrays["keys"]
        self.index = {k: j for j, k in enumerate(self.keys)}
        self.network = network
        self.road = road_from_arrays([arrays], torch.float64)
        topology = scene_topology(network)
        self.successor = topology["successor"]
        self.topology = (torch.from_numpy(topology["successor"])[None], torch.from_numpy(topology["branches"])[None])

    @staticmethod
    def _turns_back(network, key, nxt) -> bool:
        """``nxt`` starts against the direction ``key`` ends in (more than 90 degrees off): at an
        intersection's outer nodes highway-env's graph joins each exit to the opposite approach, a U-turn
        no lane marks, not a way on."""
        lane = network.get_lane(key)
        end = lane.heading_at(lane.length)
        return math.cos(network.get_lane(nxt).heading_at(0.0) - end) < 0.0

    def turns_back(self, j: int, key) -> bool:
        """``_turns_back`` from map lane ``j`` onto the lane ``key``."""
        return self._turns_back(self.network, self.keys[j], key)

    @classmethod
    def _successor(cls, network, key, index) -> int:
        """The lane a vehicle without a route continues on at the end of ``key``: highway-env's
        ``RoadNetwork.next_lane`` from the lane's end point (of the roads leaving its end node, the one
        whose lane is closest; the same lane id where both roads have as many lanes); -1 if none, or if
        that lane turns back (``_turns_back``)."""
        lane = network.get_lane(key)
        nxt = network.next_lane(key, route=None, position=lane.position(lane.length, 0.0))
        return -1 if nxt == key or cls._turns_back(network, key, nxt) else index[nxt]

    @classmethod
    def _branches(cls, network, key, index, successor: int) -> list[int]:
        """The other ways on at the end of ``key``: for each road leaving its end node, the lane
        highway-env's ``next_lane`` would take on that road, except ``successor``'s and those that turn
        back; the first ``MAX_BRANCHES`` in graph order, padded with -1."""
        _from, _to, _id = key
        lane = network.get_lane(key)
        end = lane.position(lane.length, 0.0)
        out = []
        for next_to in network.graph.get(_to, {}):
            next_id, _ = network.next_lane_given_next_road(_from, _to, _id, next_to, None, end)
            j = index[(_to, next_to, next_id)]
            if j != successor and j not in out and not cls._turns_back(network, key, (_to, next_to, next_id)):
                out.append(j)
        return (out + [-1] * MAX_BRANCHES)[:MAX_BRANCHES]


# --- another driver population (the driving logs' domain, conf/demos/human.yaml) -----------------------

# What a human driver is drawn with (the keys of conf/demos/human.yaml ``drivers``).
DRIVER_PARAMETERS = ("desired_speed", "time_headway", "minimum_gap", "max_acceleration", "comfortable_deceleration",
                     "politeness", "lane_change_threshold", "reaction_time", "lateral_wander", "wander_time")


def draw(spec: Any, rng: np.random.Generator, size: int | None = None):
    """Values drawn from one distribution of ``conf/demos/*.yaml``: ``size`` of them (an array), or one
    (a Python number) if ``size`` is None.

    ``spec``: a plain number (a constant); ``{dist: uniform, low, high}``; ``{dist: normal, mean, std, low,
    high}``: a normal truncated to ``[low, high]`` (values outside are drawn again); ``{dist: integers,
    low, high}``: both ends included; ``{dist: choice, values}``: each value equally likely.
    """
    n = 1 if size is None else size
    if not isinstance(spec, Mapping):
        out = np.full(n, spec)
    elif spec["dist"] == "uniform":
        out = rng.uniform(spec["low"], spec["high"], n)
    elif spec["dist"] == "normal":
        if not spec["low"] <= spec["mean"] <= spec["high"]:
            raise ValueError(f"{spec}: the mean must lie in [low, high]")
        out = rng.normal(spec["mean"], spec["std"], n)
        while (bad := (out < spec["low"]) | (out > spec["high"])).any():
            out[bad] = rng.normal(spec["mean"], spec["std"], int(bad.sum()))
    elif spec["dist"] == "integers":
        out = rng.integers(spec["low"], spec["high"], n, endpoint=True)
    elif spec["dist"] == "choice":
        out = rng.choice(np.asarray(spec["values"]), n)
    else:
        raise ValueError(f"dist={spec['dist']!r}: uniform, normal, integers or choice")
    return out if size is not None else out[0].item()


def draw_drivers(spec: Mapping, rng: np.random.Generator, n: int) -> list[dict[str, float]]:
    """``n`` drivers, each a dict of the ``DRIVER_PARAMETERS`` drawn independently from ``spec[name]``."""
    missing = sorted(set(DRIVER_PARAMETERS) - set(spec))
    if missing:
        raise ValueError(f"the driver population has no distribution for {missing}")
    columns = {name: draw(spec[name], rng, n) for name in DRIVER_PARAMETERS}
    return [{name: float(values[i]) for name, values in columns.items()} for i in range(n)]


class HumanDriver(IDMVehicle):
    """highway-env's IDM + MOBIL vehicle driven by one person: own parameters, reaction time, lane wander.

    ``drive_like`` sets, per vehicle, the constants highway-env reads as class attributes (the rest are
    highway-env's, e.g. the IDM exponent ``DELTA`` = 4 and MOBIL's maximum imposed braking 2 m/s^2):
    ``target_speed`` (IDM desired speed v0 [m/s]; highway-env's IDM caps it at the lane's speed limit),
    ``TIME_WANTED`` (time headway T [s]), ``DISTANCE_WANTED`` (minimum gap s0 [m] bumper to bumper, plus
    the vehicle length: highway-env measures gaps centre to centre), ``COMFORT_ACC_MAX`` (IDM maximum
    acceleration a [m/s^2]), ``COMFORT_ACC_MIN`` (minus the comfortable deceleration b [m/s^2]),
    ``POLITENESS`` (MOBIL p) and ``LANE_CHANGE_MIN_ACC_GAIN`` (MOBIL threshold [m/s^2]). ``driver`` keeps
    the drawn values under the names of ``DRIVER_PARAMETERS``.

    Reaction time, at frame resolution: the acceleration applied in a frame is the IDM's command of
    ``reaction_frames`` frames earlier, the response to the situation seen then (the reaction time of the
    Human Driver Model, Treiber, Kesting & Helbing 2006). Lane keeping: highway-env's lateral controller
    aims ``wander`` [m] off the lane centre, an Ornstein-Uhlenbeck process with stationary standard
    deviation ``wander_sd`` [m] and correlation time ``wander_time`` [s], advanced once per frame.
    """

    reaction_frames = 0
    wander_sd, wander_time, wander = 0.0, 1.0, 0.0

    def drive_like(self, driver: Mapping[str, float], rng: np.random.Generator, dt: float) -> HumanDriver:
        """Take on ``driver``'s parameters (``draw_drivers``); ``rng`` drives its wander, one frame is ``dt`` [s]."""
        self.driver = dict(driver)
        self.target_speed = driver["desired_speed"]
        self.TIME_WANTED = driver["time_headway"]
        self.DISTANCE_WANTED = driver["minimum_gap"] + self.LENGTH
        self.COMFORT_ACC_MAX = driver["max_acceleration"]
        self.COMFORT_ACC_MIN = -driver["comfortable_deceleration"]
        self.POLITENESS = driver["politeness"]
        self.LANE_CHANGE_MIN_ACC_GAIN = driver["lane_change_threshold"]
        self.reaction_frames = round(driver["reaction_time"] / dt)
        self.wander_sd, self.wander_time = driver["lateral_wander"], driver["wander_time"]
        self.rng, self.dt = rng, dt
        self._commands: deque[float] = deque()
        return self

    def act(self, action: dict | str = None) -> None:
        """IDM + MOBIL on the present situation; the acceleration applied is the one decided
        ``reaction_frames`` frames ago."""
        if self.crashed:
            return
        self.lateral_wander()
        super().act(action)
        if not self._commands:  # before the first decision the driver was already applying it
            self._commands.extend([self.action["acceleration"]] * self.reaction_frames)
        self._commands.append(self.action["acceleration"])
        self.action["acceleration"] = self._commands.popleft()

    def lateral_wander(self) -> None:
        """One frame of the wander's Ornstein-Uhlenbeck process (exact discretisation)."""
        keep = math.exp(-self.dt / self.wander_time)
        self.wander = keep * self.wander + self.wander_sd * math.sqrt(1.0 - keep**2) * self.rng.standard_normal()

    def steering_control(self, target_lane_index) -> float:
        """highway-env's lane-keeping controller, aimed ``wander`` [m] to the lane's ``d > 0`` side of its centre."""
        lane = self.road.network.get_lane(target_lane_index)
        lon, _ = lane.local_coordinates(self.position)
        position = self.position
        # The controller steers the vehicle's lateral coordinate to 0: shift what it sees by the wander.
        self.position = position - (lane.position(lon, self.wander) - lane.position(lon, 0.0))
        try:
            return super().steering_control(target_lane_index)
        finally:
            self.position = position


def _route_ahead(v: Vehicle) -> list[tuple]:
    """``v``'s planned route (``vehicle.route``) from its current road on, as a new list (highway-env's
    ``next_lane`` pops from the one it is given); empty without a route, or where the policy drove it off
    the route (it then follows ``next_lane``'s default). highway-env's vehicles drop roads as they pass them."""
    route = [tuple(r) for r in (getattr(v, "route", None) or [])]
    roads = [r[:2] for r in route]
    road = tuple(v.lane_index[:2])
    return route[roads.index(road):] if road in roads else []


def _road_spec(domain: Mapping, scenario: str) -> Mapping | None:
    """The road draws of ``domain`` (``cfg.demos``) for ``scenario``: ``domain.road[scenario]``; None where
    the domain keeps the world's roads (no ``road``, or a null entry)."""
    roads = domain.get("road")
    if not roads:
        return None
    if scenario not in roads:
        raise ValueError(f"the driving logs' domain demos={domain.get('name')} draws no road for the scenario "
                         f"{scenario!r} (it has {sorted(roads)}): add road.{scenario} to its conf/demos/ file "
                         f"(highway-env config keys of that scenario), or road.{scenario}: null to keep its road")
    return roads[scenario]


class World:
    """One highway-env world for ``cfg.env`` (see the module docstring).

    Args:
        env_cfg: ``cfg.env`` (``scenario``, ``dt``, ``decision_period``, ``duration``, ``highway``, ``scene``).
        seed: reset right away with this seed (else call ``reset``).
        duration: episode length [s] for ``done``; default ``env_cfg.duration`` (the driving logs use
            ``budget.demos.duration``).
        domain: the driving logs' domain (``cfg.demos``): ``road`` (per scenario name, highway-env config
            keys -> a value or a distribution, drawn per episode) and ``drivers`` (``DRIVER_PARAMETERS`` ->
            distributions); None, or a null entry, keeps highway-env's own road or drivers.
        pad_points: export every lane with this many points (the last ones invalid), not the crop's own
            ``lane_points(scene)``: the worlds of ``env=mix`` share one Scene shape (``forsim.envs.mix``).

    ``scenario`` is the scenario's name (``cfg.env.name``: highway, merge, roundabout, intersection),
    ``cbv_routes`` whether its CBVs are chosen by conflicts along routes (``cfg.env.cbv_routes``).
    """

    def __init__(self, env_cfg: Any, seed: int | None = None, duration: float | None = None,
                 domain: Mapping | None = None, pad_points: int | None = None):
        cfg = to_plain(env_cfg)
        domain = to_plain(domain) if domain is not None else {}
        self.scenario = str(cfg.get("name") or cfg["scenario"])
        self.cbv_routes = bool(cfg.get("cbv_routes", False))
        self.road_spec, self.driver_spec = _road_spec(domain, self.scenario), domain.get("drivers")
        self.pad_points = pad_points
        self.dt = float(cfg["dt"])
        self.frames_per_decision = round(float(cfg["decision_period"]) / self.dt)
        self.duration = float(cfg["duration"] if duration is None else duration)
        scene = cfg["scene"]
        self.max_agents = int(scene["max_agents"])
        self.history = int(scene["history"])
        self.max_lanes = int(scene["max_lanes"])
        self.lane_spacing = float(scene["lane_spacing"])
        self.crop_back, self.crop_ahead = float(scene["crop_back"]), float(scene["crop_ahead"])
        points = lane_points(scene)
        # crop_lanes' per-world arguments, for the one world: spacing [m], crop behind the AV [m], points
        self._crop_args = dict(spacing=torch.tensor([self.lane_spacing], dtype=torch.float64),
                          crop_back=torch.tensor([self.crop_back], dtype=torch.float64),
                          points=torch.tensor([points]), max_lanes=self.max_lanes,
                          pad_points=points if pad_points is None else int(pad_points))
        with warnings.catch_warnings():  # gymnasium's "merge-v0 is out of date": v0 is the one we mean
            warnings.filterwarnings("ignore", message=".*out of date.*")
            self.env = gym.make(env_id(cfg["scenario"]), config=highway_config(cfg)).unwrapped
        self._map: _LaneMap | None = None
        self._map_road = None
        self._overridden: set[int] = set()
        self.frame: int | None = None  # frames since the reset; None before the first reset
        if seed is not None:
            self.reset(seed)

    # --- episode -------------------------------------------------------------------------------------

    def reset(self, seed: int) -> Scene:
        """Reset highway-env with ``seed``, make the AV an IDM/MOBIL vehicle (with a ``domain``: draw the
        road, and make every vehicle a ``HumanDriver``), return the first Scene."""
        env = self.env
        # The domain's draws have a stream of their own, fixed by the episode seed.
        rng = np.random.default_rng(int(seed))
        if self.road_spec:
            env.config.update({key: draw(spec, rng) for key, spec in self.road_spec.items()})
        env.reset(seed=int(seed))
        vehicles = env.road.vehicles
        ego = vehicles.index(env.vehicle)
        self._rng = rng
        if self.driver_spec:
            drivers = draw_drivers(self.driver_spec, rng, len(vehicles))
            vehicles[:] = [HumanDriver.create_from(v).drive_like(d, noise, self.dt)
                           for v, d, noise in zip(vehicles, drivers, rng.spawn(len(vehicles)), strict=True)]
        else:
            vehicles[ego] = self.traffic_type.create_from(vehicles[ego])
        av = env.vehicle = vehicles[ego]
        av.forsim_id = 0
        self._next_id = 1
        for v in env.road.vehicles:
            if v is not av:
                v.forsim_id = self._next_id
                self._next_id += 1
        if self._map is None or env.road.network is not self._map_road:
            self._map = _LaneMap(env.road.network)
            self._map_road = env.road.network
        self._overridden = set()
        self._routes: dict[tuple, list[int]] = {}
        self.frame = 0
        capacity = max(self._next_id, 8)
        self._hist = np.zeros((self.history, capacity, N_AGENT_FEATURES), np.float32)
        self._hist_valid = np.zeros((self.history, capacity), bool)
        self._record()
        return self.scene()

    @property
    def av(self) -> IDMVehicle:
        return self.env.vehicle

    @property
    def traffic_type(self) -> type[IDMVehicle]:
        """The background traffic's vehicle class (highway-env's ``other_vehicles_type``); the AV drives as one."""
        return class_from_path(self.env.config["other_vehicles_type"])

    @property
    def road(self):
        return self.env.road

    @property
    def time(self) -> float:
        """Seconds since the reset."""
        return self.frame * self.dt

    @property
    def done(self) -> bool:
        """The episode is over: ``duration`` reached, or the AV crashed or left the road."""
        return self.frame >= round(self.duration / self.dt) or self.av.crashed or not self.av.on_road

    def step_frame(self, overrides: Mapping[int, Control] | None = None) -> None:
        """Advance one frame (``dt``) as ``AbstractEnv._simulate`` does for one frame.

        ``overrides`` maps vehicle ids to an ``(acceleration, steering)`` control applied in this frame
        instead of the vehicle's IDM/MOBIL decision (whose ``act`` is then skipped). A vehicle handed
        back to IDM re-targets the lane it is in (its MOBIL target may be stale after being driven) and,
        if it has a route, plans it again from there to the same destination.
        """
        if self.frame is None:
            raise RuntimeError("World.step_frame(): call reset(seed) first")
        overrides = overrides or {}
        road = self.env.road
        for v in road.vehicles:
            vid = self._id(v)
            control = overrides.get(vid)
            if control is None:
                if vid in self._overridden and hasattr(v, "target_lane_index"):
                    v.target_lane_index = v.lane_index
                    if getattr(v, "route", None):
                        # Driven off its planned route, it plans again from where it is to its destination
                        # (a stale route makes highway-env's next_lane warn and fall back to any way on).
                        v.plan_route_to(v.route[-1][1])
                    # MOBIL's lane-change timer ran on while overridden: restart it so the vehicle
                    # does not reconsider lanes in its very first IDM frame.
                    if hasattr(v, "timer"):
                        v.timer = 0.0
                v.act()
            else:
                Vehicle.act(v, {"acceleration": float(control[0]), "steering": float(control[1])})
        self._overridden = set(overrides)
        road.step(self.dt)
        self.env.steps += 1
        self.frame += 1
        self.env.time = self.time
        if self.frame % self.frames_per_decision == 0:
            self._between_decisions()
        self._record()

    def _between_decisions(self) -> None:
        """What highway-env's scenario does after each decision step's frames (its ``step`` override):
        the intersection removes the vehicles that have left and spawns new ones at its approaches
        (``spawn_probability``). With a driver population, each new arrival becomes a ``HumanDriver``."""
        env = self.env
        if not isinstance(env, IntersectionEnv):
            return
        env._clear_vehicles()
        env._spawn_vehicle(spawn_probability=env.config["spawn_probability"])
        if self.driver_spec:
            vehicles = env.road.vehicles
            for i, v in enumerate(vehicles):
                if getattr(v, "forsim_id", None) is None:
                    driver = draw_drivers(self.driver_spec, self._rng, 1)[0]
                    vehicles[i] = HumanDriver.create_from(v).drive_like(driver, self._rng.spawn(1)[0], self.dt)

    def raw_env_step(self) -> None:
        """One decision step the stock highway-env way (``env.step``: the frames, the ``Kinematics``
        observation, reward, info) on the same vehicles, for cost benchmarks. The frames in between are
        not recorded: they show as missing in the agents' history."""
        env = self.env
        env.step(env.action_type.actions_indexes["IDLE"] if hasattr(env.action_type, "actions_indexes") else 0)
        for _ in range(self.frames_per_decision - 1):
            self.frame += 1
            self._hist_valid[self.frame % self.history] = False
        self.frame += 1
        self._record()

    # --- vehicles ------------------------------------------------------------------------------------

    def _id(self, v: Vehicle) -> int:
        vid = getattr(v, "forsim_id", None)
        if vid is None:
            vid = v.forsim_id = self._next_id
            self._next_id += 1
        return vid

    @property
    def vehicles(self) -> list[Vehicle]:
        return self.env.road.vehicles

    def ids(self) -> np.ndarray:
        """``[V]`` int64: ids of the vehicles on the road, in ``road.vehicles`` order (the AV's is 0)."""
        return np.array([self._id(v) for v in self.env.road.vehicles], dtype=np.int64)

    def vehicle(self, vid: int) -> Vehicle:
        for v in self.env.road.vehicles:
            if getattr(v, "forsim_id", None) == vid:
                return v
        raise KeyError(f"no vehicle with id {vid} on the road")

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """``ids [V]`` and their current ``AgentFeature`` rows ``[V, F]`` (float32)."""
        ids = self.ids()
        return ids, self._hist[self.frame % self.history, ids].copy()

    def crashed(self, ids=None) -> np.ndarray:
        """``[V]`` bool: highway-env's ``vehicle.crashed`` (all vehicles, or those ``ids``)."""
        return np.array([v.crashed for v in self._select(ids)], bool)

    def on_road(self, ids=None) -> np.ndarray:
        """``[V]`` bool: highway-env's ``vehicle.on_road`` (all vehicles, or those ``ids``)."""
        return np.array([v.on_road for v in self._select(ids)], bool)

    def _select(self, ids) -> list[Vehicle]:
        if ids is None:
            return list(self.env.road.vehicles)
        by_id = {self._id(v): v for v in self.env.road.vehicles}
        return [by_id[int(i)] for i in np.atleast_1d(ids)]

    def route_paths(self, ids, horizon: float, step: float, min_speed: float = 0.0) -> np.ndarray:
        """``[M, K, 2]`` where each vehicle of ``ids`` would be at times ``0, step, ..., horizon`` [s]
        (``K = horizon / step + 1``) driving on at its current speed (at least ``min_speed`` [m/s]) along
        its lane centres: its planned route (``vehicle.route``), then where highway-env's ``next_lane``
        takes it; straight on past the last lane's end."""
        network = self.env.road.network
        times = step * np.arange(round(horizon / step) + 1)
        out = np.zeros((len(np.atleast_1d(ids)), len(times), 2))
        for m, v in enumerate(self._select(ids)):
            index = v.lane_index
            lane = network.get_lane(index)
            start, _ = lane.local_coordinates(v.position)
            start = -start  # the path's arc length where the current lane begins
            route = _route_ahead(v)
            speed = max(float(v.speed), min_speed)
            for k, t in enumerate(times):
                while speed * t - start > lane.length:
                    nxt = network.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
                    if nxt == index:
                        break
                    start += lane.length
                    index, lane = nxt, network.get_lane(nxt)
                out[m, k] = lane.position(speed * t - start, 0.0)
        return out

    def route_lanes(self, v: Vehicle) -> list[int]:
        """The lanes ``v`` drives on from its current one, as indices into the lane map (at most
        ``ROUTE_LANES``): its ``lane_index``, then at each lane's end highway-env's ``next_lane`` with its
        planned route (``vehicle.route``, from its current road on, as ``route_paths`` takes it; without
        one, the route-less rule of ``_LaneMap.successor``). Cached per vehicle, lane and route."""
        route = _route_ahead(v)
        key = (self._id(v), tuple(v.lane_index), tuple(route))
        cached = self._routes.get(key)
        if cached is not None:
            return cached
        network, index = self.env.road.network, tuple(v.lane_index)
        lanes = [self._map.index[index]]
        while len(lanes) < ROUTE_LANES:
            successor = int(self._map.successor[lanes[-1]])
            if route:
                lane = network.get_lane(index)
                nxt = network.next_lane(index, route=route, position=lane.position(lane.length, 0.0))
                step = -1 if nxt == index or self._map.turns_back(lanes[-1], nxt) else self._map.index[nxt]
            else:  # no route: where a vehicle without one goes (no graph walk needed)
                step = successor
            if step < 0:
                break
            lanes.append(step)
            index = self._map.keys[step]
        self._routes[key] = lanes
        return lanes

    # --- export --------------------------------------------------------------------------------------

    def _record(self) -> None:
        vehicles = self.env.road.vehicles
        ids = np.array([self._id(v) for v in vehicles], dtype=np.int64)
        if ids.max(initial=0) >= self._hist.shape[1]:
            grow = max(2 * self._hist.shape[1], int(ids.max()) + 1)
            self._hist = np.concatenate(
                [self._hist, np.zeros((self.history, grow - self._hist.shape[1], N_AGENT_FEATURES), np.float32)], 1
            )
            self._hist_valid = np.concatenate(
                [self._hist_valid, np.zeros((self.history, grow - self._hist_valid.shape[1]), bool)], 1
            )
        rows = np.array(
            [
                (v.position[0], v.position[1], v.heading, v.speed, v.LENGTH, v.WIDTH,
                 v.action["acceleration"], v.action["steering"])
                for v in vehicles
            ],
            dtype=np.float32,
        )
        slot = self.frame % self.history
        self._hist_valid[slot] = False
        self._hist[slot, ids] = rows
        self._hist_valid[slot, ids] = True

    def scene(self, cbv_slots: Mapping[int, int] | None = None) -> Scene:
        """The current state as a ``Scene`` (no batch dims).

        Agents: the AV first, then every CBV in ``cbv_slots`` (vehicle id -> slot) and the nearest other
        vehicles, up to ``max_agents``, ordered by distance to the AV. Afterwards ``self.scene_lanes``
        lists the highway-env lane index ``(from, to, id)`` of each of the Scene's valid lanes.
        """
        if self.frame is None:
            raise RuntimeError("World.scene(): call reset(seed) first")
        cbv_slots = cbv_slots or {}
        N, H = self.max_agents, self.history
        ids = self.ids()
        slot = self.frame % H
        current = self._hist[slot, ids]
        av_row = int(np.flatnonzero(ids == 0)[0])
        dist = np.hypot(current[:, 0] - current[av_row, 0], current[:, 1] - current[av_row, 1])
        is_cbv = np.array([int(i) in cbv_slots for i in ids], bool)
        priority = np.where(is_cbv, -1.0, dist)  # the AV, then the CBVs are always kept
        priority[av_row] = -2.0
        chosen = np.argsort(priority, kind="stable")[:N]
        order = np.where(ids[chosen] == 0, -1.0, dist[chosen])
        chosen = chosen[np.argsort(order, kind="stable")]
        sel = ids[chosen]
        n = len(sel)

        frames = (slot + 1 + np.arange(H)) % H  # oldest first
        agents = np.zeros((N, H, N_AGENT_FEATURES), np.float32)
        valid = np.zeros((N, H), bool)
        agents[:n] = self._hist[frames[None, :], sel[:, None]]
        valid[:n] = self._hist_valid[frames[None, :], sel[:, None]]
        agents[:n] *= valid[:n, :, None]
        role = np.full(N, ROLE_PAD, np.int64)
        role[:n] = np.where(is_cbv[chosen], ROLE_CBV, ROLE_BACKGROUND)
        role[0] = ROLE_AV
        cbv_slot = np.full(N, -1, np.int64)
        cbv_slot[:n] = [cbv_slots.get(int(i), -1) for i in sel]
        agent_id = np.full(N, -1, np.int64)
        agent_id[:n] = sel
        lanes, remap = self._crop_lanes()
        kept = np.flatnonzero(remap[:-1] >= 0)
        self.scene_lanes = [self._map.keys[j] for j in kept[np.argsort(remap[kept])]]
        route = np.full((N, ROUTE_LANES), -1, np.int64)
        vehicles = self.env.road.vehicles  # ids (hence chosen) are in this order
        for row, i in enumerate(chosen):
            lanes_ahead = self.route_lanes(vehicles[int(i)])
            route[row, : len(lanes_ahead)] = remap[lanes_ahead]
        return Scene(
            agents=torch.from_numpy(agents),
            agent_valid=torch.from_numpy(valid),
            role=torch.from_numpy(role),
            cbv_slot=torch.from_numpy(cbv_slot),
            agent_id=torch.from_numpy(agent_id),
            time=torch.tensor(self.time, dtype=torch.float32),
            agent_route=torch.from_numpy(route),
            batch_size=[],
            **lanes,
        )

    def _crop_lanes(self) -> tuple[dict[str, torch.Tensor], np.ndarray]:
        """The Scene's lane fields around the AV (``forsim.sim.crop.crop_lanes`` on this one world, no batch dims)
        and ``remap [La + 1]``: each map lane's Scene index (-1 if not kept; the last entry maps -1 to -1)."""
        successor, branches = self._map.topology
        av = torch.as_tensor(self.av.position, dtype=torch.float64)[None]
        fields, remap = crop_lanes(self._map.road, av, successor, branches, **self._crop_args)
        return {name: value[0] for name, value in fields.items()}, remap[0].numpy()
