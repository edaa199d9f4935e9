"""The real domain in batched torch (``world=torch``): ``E`` highway-env worlds stepped as one tensor program.

``TorchWorld`` keeps the interface of :class:`forsim.envs.world.World`, batched: ``reset(seeds, envs)``,
``step_frame(acc, steer, override)`` and ``scene(cbv)`` returning a ``Scene`` with batch ``[E]``. Every vehicle
(the AV and the background) is highway-env's ``IDMVehicle`` in :mod:`forsim.sim.traffic` (IDM + MOBIL + the
lateral controller, on the kinematic bicycle shared with the virtual world); the CBVs may be overridden by an
``(acceleration, steering)`` control per frame, as ``World.step_frame``'s ``overrides``.

Covered scenarios (:data:`COVERED`), each with its road and its spawning:

- ``highway`` (highway-env's ``highway-v0``): ``RoadNetwork.straight_road_network(lanes_count, speed_limit=30)``,
  straight lanes of 10 km. :func:`spawn_highway` replays ``HighwayEnv._create_vehicles``: the AV by
  ``Vehicle.create_random(speed=25, lane_id=initial_lane_id, spacing=ego_spacing)``, then ``vehicles_count``
  vehicles by ``IDMVehicle.create_random(spacing=1 / vehicles_density)`` and ``randomize_behavior`` (the IDM
  exponent).
- ``merge`` (highway-env's ``merge-generic-v0``): ``MergeGenericEnv._make_road``'s highway of ``lanes_count``
  lanes in three sections, joined on the right by the on-ramp (a straight approach, a converging ``SineLane``, a
  parallel acceleration lane, all ``forbidden``) and the ``Obstacle`` at the acceleration lane's end.
  :func:`spawn_merge` replays ``MergeGenericEnv._make_vehicles``: the AV on the rightmost highway lane at 30 m,
  ``vehicles_count`` tries of 10 draws each for the others (15 m apart per lane), the merging vehicle on the ramp.
- ``roundabout`` (highway-env's ``roundabout-generic-v0``): ``RoundaboutGenericEnv._make_road``'s ring of
  ``roundabout_lanes`` ``CircularLane`` lanes in eight arcs, four straight access roads joined to it by
  ``SineLane``s in and out. :func:`spawn_roundabout` replays ``_make_vehicles``: the AV on the south access road
  routed to the north exit, ``vehicles_count`` tries of 10 draws each for the others, each routed to an exit drawn
  at random. Every vehicle follows its route (``Traffic.route``: ``next_lane`` with a route, and MOBIL's rule on a
  route's planned lane, :mod:`forsim.sim.traffic`); a CBV handed back plans its route again
  (:meth:`TorchWorld._plan_again`); the Scene exports the route lanes and branches as ``World``'s, and the CBV
  selection reads the route paths (:meth:`TorchWorld.route_paths`).
- ``intersection`` (highway-env's ``intersection-v0``): ``IntersectionEnv._make_road``'s four approaches, their
  turns (``CircularLane``) and straights, and exits, on a ``RegulatedRoad``: every ``regulation_period`` road steps
  :func:`forsim.sim.regulation.enforce_road_rules` makes the vehicles whose constant-speed routes conflict yield by
  lane priority. :func:`spawn_intersection` and :meth:`TorchWorld._warm_up` replay ``_make_vehicles``: the first
  vehicles, 3 s of traffic, the challenger, the AV, the removal of the vehicles near it. Between decision steps
  (:meth:`TorchWorld._between_decisions`) the vehicles that left are removed and a new one may arrive, from the
  world's own highway-env generator; every vehicle keeps its own slot (its id) for the episode, and ``order`` holds
  highway-env's ``road.vehicles`` order (the AV after the reset's vehicles) where the rules and collisions read it.

All replay highway-env's draws with the same random generator highway-env seeds in ``reset(seed)``
(``gymnasium.utils.seeding.np_random``), draw for draw, so the same seed gives the same initial state as
highway-env's (tested). The roads are built by highway-env's own road code once per road configuration
(:func:`scenario_road`) and read into tensors (:func:`forsim.sim.road.network_arrays`). Draws are per episode on
the host (a few hundred numbers; the intersection's arrivals, a few per decision step); the frames run on
``device``. ``env=mix`` stays with highway-env: ``world=torch`` with it is a config error (:func:`check_covered`).

Vehicle slot ``n`` of a world is the vehicle's id (0 is the AV, then highway-env's ``road.vehicles`` order),
as ``World``'s ids. The Scene export follows ``World.scene`` field by field (agent choice and order, history), and
its lanes are the same function's (:func:`forsim.sim.crop.crop_lanes`, which ``World`` calls on its one world), so
a policy sees the same Scene from either world (tested on imported states).
"""

from __future__ import annotations

import copy
import functools
import itertools
import math
import types
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from gymnasium.utils import seeding

from forsim.checks import check
from forsim.envs.checks import torch_world_problems
from forsim.envs.coverage import COVERED, DTYPE_NAMES
from forsim.envs.world import draw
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
from forsim.sim.bicycle import VEHICLE_LENGTH, VEHICLE_WIDTH
from forsim.sim.crop import crop_lanes
from forsim.sim.regulation import enforce_road_rules, regulation_period
from forsim.sim.road import (
    LANE_FIELDS,
    OBSTACLE_FIELDS,
    closest_lane,
    lane_frame,
    network_arrays,
    on_lane,
    road_from_arrays,
    take_lanes,
)
from forsim.sim.traffic import (
    DEFAULT_DRIVER,
    DELTA_RANGE,
    DRIVER_FIELDS,
    Traffic,
    advance,
    decide,
    next_on_route,
    route_entry,
)

DTYPES = dict(zip(DTYPE_NAMES, (torch.float32, torch.float64), strict=True))  # world.dtype
DTYPE_NAME = {dtype: name for name, dtype in DTYPES.items()}
LANE_WIDTH = 4.0  # [m] StraightLane.DEFAULT_WIDTH
SPEED_LIMIT = 30.0  # [m/s] HighwayEnv._create_road's speed_limit
EGO_SPEED = 25.0  # [m/s] HighwayEnv._create_vehicles spawns the ego at this speed
MDP_TARGET_SPEEDS = (20.0, 25.0, 30.0)  # [m/s] MDPVehicle.DEFAULT_TARGET_SPEEDS: the ego's target is the nearest
SPAWN_SPEED_RANGE = (0.7, 0.8)  # Vehicle.create_random: speed uniform in this range times the speed limit
LANE_CHANGE_DELAY = 1.0  # [s] IDMVehicle.LANE_CHANGE_DELAY: the timer starts at (x + y) pi mod this
# MergeGenericEnv._make_vehicles
MERGE_EGO_LON = 30.0  # [m] the ego's position on the rightmost highway lane
MERGE_EGO_SPEED = 30.0  # [m/s]
MERGE_SAFE_DISTANCE = 15.0  # [m] "safe distance to spawn vehicles from each other", per lane
MERGE_TRIES = 10  # draws of (lane, position) per vehicle before it is given up
MERGE_SPEED, MERGE_SPEED_SPREAD = 30.0, 2.0  # [m/s] the others: 30 + uniform(-2, 2)
MERGER_LON_AHEAD, MERGER_SPEED, MERGER_TARGET_SPEED = 30.0, 20.0, 30.0  # [m, m/s, m/s] the vehicle on the ramp
# RoundaboutGenericEnv._make_vehicles
ROUNDABOUT_EGO_LANE = ("ser", "ses", 0)  # the south access road
ROUNDABOUT_EGO_BEFORE_END = 2.5  # [m] the AV starts this far before the access road's end
ROUNDABOUT_EGO_SPEED = 8.0  # [m/s]
ROUNDABOUT_EGO_DESTINATION = "nxs"  # plan_route_to("nxs"): through the ring to the north exit
ROUNDABOUT_TARGET_SPEEDS = (0.0, 8.0, 16.0)  # [m/s] RoundaboutEnv's DiscreteMetaAction target_speeds (the AV's)
ROUNDABOUT_SPAWN_ROADS = (("we", "sx"), ("sx", "se"), ("ee", "nx"), ("nx", "ne"), ("eer", "ees"), ("ner", "nes"),
                          ("wer", "wes"))
ROUNDABOUT_DESTINATIONS = ("exr", "sxr", "nxr", "wxr")
ROUNDABOUT_SAFE_DISTANCE = 7.0  # [m] between spawned vehicles
ROUNDABOUT_TRIES = 10  # draws of (road, lane, position) per vehicle before it is given up
ROUNDABOUT_SPEED, ROUNDABOUT_SPEED_SPREAD = 14.0, 2.0  # [m/s] the others: 14 + 2 N(0, 1)
ROUTE_EDGES = 12  # R: the roads of a planned route kept per vehicle (the roundabout's longest has 8)
# IntersectionEnv._make_vehicles, _spawn_vehicle, _clear_vehicles
INTERSECTION_TARGET_SPEEDS = (0.0, 4.5, 9.0)  # [m/s] IntersectionEnv's DiscreteMetaAction target_speeds (the AV's)
INTERSECTION_WARM_UP = 3.0  # [s] simulated after the first vehicles spawn, before the challenger and the AV
INTERSECTION_EGO_LON, INTERSECTION_EGO_SPREAD = 60.0, 5.0  # [m] the AV at 60 + 5 N(1, 1) on the south approach
INTERSECTION_CLEAR_RADIUS = 20.0  # [m] other vehicles this close to the AV are removed ("prevent early collisions")
INTERSECTION_SPAWN_LON = 5.0  # [m] added to a spawn's longitudinal position (plus position_deviation N(0, 1))
INTERSECTION_SPAWN_SPEED = 8.0  # [m/s] plus speed_deviation N(0, 1)
INTERSECTION_SPAWN_CLEARANCE = 15.0  # [m] a spawn this close to any vehicle is dropped
INTERSECTION_SPAWN_RANGE = 80.0  # [m] the first vehicles spawn at np.linspace(0, 80, initial_vehicle_count)
INTERSECTION_CHALLENGER = {"longitudinal": 60.0, "spawn_probability": 1.0, "go_straight": True,
                           "position_deviation": 0.1, "speed_deviation": 0.0}
INTERSECTION_LEAVING = 4 * VEHICLE_LENGTH  # [m] within this of an exit lane's end a vehicle has left
# _make_vehicles sets these on the class it spawns (JunctionIDMVehicle), the AV's class too: per vehicle here
JUNCTION_DRIVER = {"distance_wanted": 7.0, "comfort_acc_max": 6.0, "comfort_acc_min": -3.0}


def check_covered(scenario: str, covered: Sequence[str] = COVERED) -> None:
    """Raise ``ValueError`` naming the fix when the batched world does not model ``scenario``."""
    if scenario not in covered:
        raise ValueError(f"world=torch models the scenarios {list(covered)}, not env={scenario!r} (its lanes or "
                         f"junction rules stay with highway-env): use world=highway_env for it")


def _config_key(config: Mapping) -> tuple:
    return tuple(sorted((k, v) for k, v in config.items() if isinstance(v, (int, float, str, bool, type(None)))))


def roundabout_config(config: Mapping) -> dict:
    """``RoundaboutGenericEnv``'s configuration with ``config``'s keys over its defaults (radius, lanes)."""
    from highway_env.envs.roundabout_env import RoundaboutGenericEnv

    return {**RoundaboutGenericEnv.default_config(), **config}


def intersection_config(config: Mapping) -> dict:
    """``IntersectionEnv``'s configuration with ``config``'s keys over its defaults."""
    from highway_env.envs.intersection_env import IntersectionEnv

    return {**IntersectionEnv.default_config(), **config}


def merge_config(config: Mapping) -> dict:
    """``MergeGenericEnv``'s configuration with ``config``'s keys over its defaults (its section lengths)."""
    from highway_env.envs.merge_env import MergeGenericEnv

    return {**MergeGenericEnv.default_config(), **config}


@functools.lru_cache(maxsize=256)
def _scenario_road(scenario: str, key: tuple) -> tuple[Any, list]:
    from highway_env.road.road import RoadNetwork

    config = dict(key)
    if scenario == "highway":  # HighwayEnv._create_road
        return RoadNetwork.straight_road_network(int(config["lanes_count"]), speed_limit=SPEED_LIMIT), []
    from highway_env.envs.merge_env import MergeGenericEnv
    from highway_env.envs.roundabout_env import RoundaboutGenericEnv

    # _make_road reads only the config and the generator (which it draws nothing from)
    if scenario == "roundabout":
        env = types.SimpleNamespace(config=roundabout_config(config), np_random=np.random.default_rng(0))
        RoundaboutGenericEnv._make_road(env)
    elif scenario == "intersection":
        from highway_env.envs.intersection_env import IntersectionEnv

        env = types.SimpleNamespace(config=intersection_config(config), np_random=np.random.default_rng(0))
        IntersectionEnv._make_road(env)
    else:
        env = types.SimpleNamespace(config=merge_config(config), np_random=np.random.default_rng(0))
        MergeGenericEnv._make_road(env)
    return env.road.network, list(env.road.objects)


def scenario_road(scenario: str, config: Mapping) -> tuple[Any, list]:
    """highway-env's ``RoadNetwork`` and static objects of ``scenario`` on highway-env config ``config``, built by
    highway-env's own road code (``HighwayEnv._create_road``, ``MergeGenericEnv._make_road``), once per config."""
    return _scenario_road(scenario, _config_key(config))


@functools.lru_cache(maxsize=256)
def _road_arrays(scenario: str, key: tuple, slots: int, points: int) -> dict[str, np.ndarray]:
    network, objects = _scenario_road(scenario, key)
    return network_arrays(network, slots, points, objects)


def road_arrays(scenario: str, config: Mapping, slots: int | None = None,
                points: int | None = None) -> dict[str, np.ndarray]:
    """:func:`scenario_road` as the fields of a one-world :class:`Road` (``network_arrays``), padded to ``slots``
    lane slots and ``points`` table points; cached (read-only arrays)."""
    return _road_arrays(scenario, _config_key(config), slots, points)


@functools.lru_cache(maxsize=256)
def _padded_road(scenario: str, key: tuple, slots: int, points: int, obstacles: int) -> dict[str, np.ndarray]:
    from forsim.sim.road import pad_arrays

    return pad_arrays(_road_arrays(scenario, key, slots, points), slots, points, slots, obstacles)


class _Kind:
    """One scenario a :class:`TorchWorld` plays (``env=mix``: each of its own, ``forsim.envs.mix``): its name, its
    highway-env ``config``, the driving logs' road draws (``road_spec``), the episode length ``duration`` [s], the lane
    export's ``spacing`` [m], ``crop_back`` [m] and ``points``, ``cbv_routes``, the ``largest`` road any episode
    may draw (its counts size the vehicle slots and routes) and the ``extreme_roads`` (every combination of the
    draws' extremes: their lane tables size the worlds' roads)."""

    def __init__(self, name: str, cfg: Mapping, road_spec: Mapping, duration: float | None):
        from forsim.envs.world import lane_points

        check_covered(name)
        self.name, self.road_spec = name, dict(road_spec)
        self.config = dict(cfg.get("highway") or {})
        self.duration = float(cfg["duration"] if duration is None else duration)
        scene = cfg["scene"]
        self.spacing, self.crop_back = float(scene["lane_spacing"]), float(scene["crop_back"])
        self.points = lane_points(scene)
        self.cbv_routes = bool(cfg.get("cbv_routes", False))
        self.largest = self._road({k: _largest(v) for k, v in self.road_spec.items()})
        # a road's tables need not grow with its keys (a smaller ring has longer access lanes): every extreme road
        self.extreme_roads = [self._road(dict(zip(self.road_spec, values, strict=True)))
                              for values in itertools.product(*(_extremes(v) for v in self.road_spec.values()))]

    def _road(self, draws: Mapping) -> dict:
        """The highway-env config of a road with the domain's ``draws`` (counts as ints)."""
        config = {**self.config, **draws}
        for key in ("lanes_count", "vehicles_count", "roundabout_lanes", "initial_vehicle_count"):
            if key in config:
                config[key] = int(config[key])
        return config

    def capacity(self, decisions: int) -> int:
        """The vehicle slots an episode of at most ``decisions`` decision steps needs: the AV and the spawned ones
        (the intersection's arrivals each keep a slot of their own)."""
        if self.name == "intersection":
            return int(self.largest["initial_vehicle_count"]) + 1 + decisions
        return int(self.largest.get("vehicles_count", 0)) + EXTRA_VEHICLES[self.name]


def world_kinds(cfg: Mapping, domain: Mapping, duration: float | None) -> list[_Kind]:
    """The :class:`_Kind` of every scenario the worlds of ``cfg`` (a plain ``cfg.env``) play: its own, or each of
    ``env=mix``'s (``forsim.envs.mix``), with the driving logs' ``domain`` road draws; ``duration`` [s] (None: each
    scenario's own, but a mix's ``duration`` holds for every scenario, as ``MixedWorld``'s)."""
    from forsim.envs.mix import is_mix, scenario_configs
    from forsim.envs.world import _road_spec

    mix = is_mix(cfg)
    configs = scenario_configs(cfg) if mix else {str(cfg.get("name") or cfg["scenario"]): cfg}
    if mix and duration is None and cfg.get("duration") is not None:
        duration = float(cfg["duration"])
    return [_Kind(name, c, _road_spec(domain, name) or {}, duration) for name, c in configs.items()]


def episode_slots(kinds: Sequence[_Kind], dt: float, frames_per_decision: int,
                  max_frames: int | None = None) -> tuple[int, int]:
    """``(vehicle slots, frames)`` an episode of any of ``kinds`` needs: the slots of its vehicles (ids) and the
    frames it may run (its own duration, or ``max_frames``)."""
    def frames_of(kind: _Kind) -> int:
        return round(kind.duration / dt) + 1 if max_frames is None else int(max_frames)

    return (max(k.capacity(frames_of(k) // frames_per_decision) for k in kinds),
            max(frames_of(k) for k in kinds))


@functools.lru_cache(maxsize=256)
def _scene_topology(scenario: str, key: tuple, slots: int) -> dict[str, np.ndarray]:
    """The lane topology the Scene exports (``forsim.envs.world.scene_topology``, ``World``'s own, one
    implementation): ``successor [slots]`` (no U-turn successors) and ``branches [slots, MAX_BRANCHES]`` (the other
    ways on), padded with -1."""
    from forsim.envs.world import scene_topology

    return scene_topology(_scenario_road(scenario, key)[0], slots)


def mdp_target_speed(speed: float, target_speeds: Sequence[float] = MDP_TARGET_SPEEDS) -> float:
    """``MDPVehicle``'s target speed for a start speed: the nearest of ``target_speeds`` (``speed_to_index``)."""
    speeds = np.array(target_speeds)
    x = (speed - speeds[0]) / (speeds[-1] - speeds[0])
    return float(speeds[int(np.clip(np.round(x * (len(speeds) - 1)), 0, len(speeds) - 1))])


def _empty_spawn(capacity: int, route_length: int = 0) -> dict[str, np.ndarray]:
    out = {k: np.zeros(capacity) for k in ("x", "y", "yaw", "speed", "target_speed", "timer")}
    out["delta"] = np.full(capacity, DEFAULT_DRIVER["delta"])
    out["alive"] = np.zeros(capacity, bool)
    out["route"] = np.full((capacity, route_length), -1, dtype=np.int64)
    out["route_lane"] = np.full(capacity, -1, dtype=np.int64)
    return out


def _place(out: dict[str, np.ndarray], n: int, xy, speed: float, target_speed: float, yaw: float = 0.0) -> None:
    """Vehicle ``n`` at ``xy`` with heading ``yaw`` (``Vehicle.__init__``'s 0 unless made on a lane), its MOBIL
    timer seeded as ``IDMVehicle``'s."""
    out["x"][n], out["y"][n], out["speed"][n], out["target_speed"][n] = xy[0], xy[1], speed, target_speed
    out["yaw"][n] = yaw
    out["timer"][n] = ((xy[0] + xy[1]) * np.pi) % LANE_CHANGE_DELAY
    out["alive"][n] = True


def spawn_highway(seed: int, config: Mapping, capacity: int) -> dict[str, np.ndarray]:
    """``HighwayEnv._create_vehicles`` for highway-env seed ``seed`` (module docstring), as arrays ``[capacity]``.

    ``config``: highway-env keys ``lanes_count``, ``vehicles_count``, ``vehicles_density``, ``initial_lane_id``,
    ``ego_spacing``. Returns ``x, y, yaw, speed, target_speed, timer, delta`` and ``alive`` (the lanes are the
    closest, as ``Vehicle.__init__``'s: :meth:`TorchWorld.reset` finds them).
    """
    rng, _ = seeding.np_random(int(seed))
    lanes, count = int(config["lanes_count"]), int(config["vehicles_count"])
    if count + 1 > capacity:
        raise ValueError(f"{count} vehicles and the AV do not fit the world's {capacity} vehicle slots")
    froms, tos = ["0"], ["1"]  # straight_road_network's nodes: the draws below choose among them as highway-env
    x_max = None
    out = _empty_spawn(capacity)
    for n in range(count + 1):
        ego = n == 0
        rng.choice(froms)
        rng.choice(tos)
        lane_id = config.get("initial_lane_id") if ego else None
        lane = int(rng.choice(lanes)) if lane_id is None else int(lane_id)
        low, high = SPAWN_SPEED_RANGE[0] * SPEED_LIMIT, SPAWN_SPEED_RANGE[1] * SPEED_LIMIT
        speed = EGO_SPEED if ego else rng.uniform(low, high)
        spacing = float(config["ego_spacing"]) if ego else 1.0 / float(config["vehicles_density"])
        offset = spacing * (12 + 1.0 * speed) * np.exp(-5 / 40 * lanes)
        x0 = 3 * offset if x_max is None else x_max
        x0 += offset * rng.uniform(0.9, 1.1)
        x_max = x0 if x_max is None else max(x_max, x0)
        _place(out, n, (x0, lane * LANE_WIDTH), speed, mdp_target_speed(speed) if ego else speed)
        if not ego:
            out["delta"][n] = rng.uniform(*DELTA_RANGE)
    return out


def spawn_merge(seed: int, config: Mapping, capacity: int) -> dict[str, np.ndarray]:
    """``MergeGenericEnv._make_vehicles`` for highway-env seed ``seed`` (module docstring), as :func:`spawn_highway`'s
    arrays: the AV, the vehicles placed within ``MERGE_TRIES`` draws each, then the merging vehicle on the ramp
    (their order in ``road.vehicles``). No ``randomize_behavior``: the merge's vehicles keep IDM's class exponent."""
    rng, _ = seeding.np_random(int(seed))
    # the road as reset() builds it (its cache entry is keyed by the episode's own config), then the defaults
    network, _ = scenario_road("merge", config)
    config = merge_config(config)
    lanes, count = int(config["lanes_count"]), int(config["vehicles_count"])
    if count + 2 > capacity:
        raise ValueError(f"{count} vehicles, the AV and the merging vehicle do not fit the world's {capacity} "
                         "vehicle slots")
    max_pos = config["before_merge_length"] + config["converge_merge_length"] + config["parallel_merge_length"]
    out = _empty_spawn(capacity)
    _place(out, 0, network.get_lane(("a", "b", lanes - 1)).position(MERGE_EGO_LON, 0.0), MERGE_EGO_SPEED,
           mdp_target_speed(MERGE_EGO_SPEED))
    spawned: dict[int, list[float]] = {i: [] for i in range(lanes)}
    spawned[lanes - 1].append(MERGE_EGO_LON)
    n = 1
    for _ in range(count):
        for _ in range(MERGE_TRIES):
            lane = int(rng.integers(lanes))
            lon = rng.uniform(0, max_pos)
            if all(abs(lon - p) > MERGE_SAFE_DISTANCE for p in spawned[lane]):
                speed = MERGE_SPEED + rng.uniform(-MERGE_SPEED_SPREAD, MERGE_SPEED_SPREAD)
                _place(out, n, network.get_lane(("a", "b", lane)).position(lon, 0.0), speed, speed)
                spawned[lane].append(lon)
                n += 1
                break
    _place(out, n, network.get_lane(("j", "k", 0)).position(MERGE_EGO_LON + MERGER_LON_AHEAD, 0.0), MERGER_SPEED,
           MERGER_TARGET_SPEED)
    return out


@functools.lru_cache(maxsize=256)
def _routing(scenario: str, key: tuple) -> types.SimpleNamespace:
    """The road's routes as highway-env plans them (``ControlledVehicle.plan_route_to``: its
    ``RoadNetwork.shortest_path``, breadth first, ties to the first node in sorted order): ``edges`` the
    ``(from, to)`` roads in the order of ``Road.edge`` ids, ``nodes`` every node, and ``paths [Nd, Nd, R]`` the
    road ids of the shortest path from node ``a`` to node ``b`` (-1 past its end, all -1 where there is none)."""
    from forsim.sim.road import network_keys

    network, _ = _scenario_road(scenario, key)
    edges = list(dict.fromkeys(k[:2] for k in network_keys(network)))
    edge_index = {e: j for j, e in enumerate(edges)}
    nodes = list(dict.fromkeys([n for e in edges for n in e]))
    paths = np.full((len(nodes), len(nodes), ROUTE_EDGES - 1), -1, dtype=np.int64)
    for a, start in enumerate(nodes):
        for b, goal in enumerate(nodes):
            path = network.shortest_path(start, goal)
            roads = [edge_index[(path[i], path[i + 1])] for i in range(len(path) - 1)]
            if len(roads) > ROUTE_EDGES - 1:
                raise ValueError(f"a route of {len(roads) + 1} roads exceeds ROUTE_EDGES={ROUTE_EDGES}")
            paths[a, b, :len(roads)] = roads
    node_index = {n: j for j, n in enumerate(nodes)}
    return types.SimpleNamespace(network=network, edges=edges, edge_index=edge_index, nodes=nodes,
                                 edge_end=np.array([node_index[e[1]] for e in edges], dtype=np.int64),
                                 node_index=node_index, paths=paths,
                                 lane_index={k: j for j, k in enumerate(network_keys(network))})


def routing(scenario: str, config: Mapping) -> types.SimpleNamespace:
    """:func:`_routing` of ``scenario`` on highway-env config ``config`` (cached per configuration)."""
    return _routing(scenario, _config_key(config))


def _plan(out: dict[str, np.ndarray], n: int, routes: types.SimpleNamespace, lane: tuple, destination: str) -> None:
    """``plan_route_to(destination)`` for vehicle ``n`` on ``lane``: the route ``[lane's road] + the shortest path
    from the lane's end node`` (road ids) and its planned lane, and the destination's node id."""
    path = routes.paths[routes.node_index[lane[1]], routes.node_index[destination]]
    out["route"][n, 0] = routes.edge_index[lane[:2]]
    out["route"][n, 1:] = path
    out["route_lane"][n] = routes.lane_index[lane]
    out["destination"][n] = routes.node_index[destination]


def spawn_roundabout(seed: int, config: Mapping, capacity: int) -> dict[str, np.ndarray]:
    """``RoundaboutGenericEnv._make_vehicles`` for highway-env seed ``seed``, as :func:`spawn_highway`'s arrays plus
    each vehicle's route (``route [capacity, R]`` road ids, ``route_lane``) and ``destination`` (node id).

    The AV 2.5 m before the end of the south access road at 8 m/s (target: the nearest of
    ``RoundaboutEnv``'s action speeds), routed to the north exit; then ``vehicles_count`` vehicles of
    ``ROUNDABOUT_TRIES`` draws each: a road of ``ROUNDABOUT_SPAWN_ROADS`` and a lane of it, a position 5 m
    within its ends, kept at least ``ROUNDABOUT_SAFE_DISTANCE`` from every vehicle placed before; at
    ``14 + 2 N(0, 1)`` m/s, routed to an exit drawn at random (or ``incoming_vehicle_destination``), with
    ``randomize_behavior``'s exponent; every vehicle on its lane's heading (``make_on_lane``)."""
    rng, _ = seeding.np_random(int(seed))
    config = roundabout_config(config)
    network, _ = scenario_road("roundabout", config)
    routes = routing("roundabout", config)
    count = int(config["vehicles_count"])
    if count + 1 > capacity:
        raise ValueError(f"{count} vehicles and the AV do not fit the world's {capacity} vehicle slots")
    out = _empty_spawn(capacity, ROUTE_EDGES)
    out["destination"] = np.full(capacity, -1, dtype=np.int64)
    ego_lane = network.get_lane(ROUNDABOUT_EGO_LANE)
    lon = ego_lane.length - ROUNDABOUT_EGO_BEFORE_END
    point = ego_lane.position(lon, 0.0)
    _place(out, 0, point, ROUNDABOUT_EGO_SPEED, mdp_target_speed(ROUNDABOUT_EGO_SPEED, ROUNDABOUT_TARGET_SPEEDS),
           ego_lane.heading_at(lon))
    _plan(out, 0, routes, tuple(network.get_closest_lane_index(point, ego_lane.heading_at(lon))),
          ROUNDABOUT_EGO_DESTINATION)
    placed, n = [point], 1
    fixed = config.get("incoming_vehicle_destination")
    for _ in range(count):
        for _ in range(ROUNDABOUT_TRIES):
            road = ROUNDABOUT_SPAWN_ROADS[rng.integers(0, len(ROUNDABOUT_SPAWN_ROADS))]
            key = (*road, int(rng.integers(0, len(network.graph[road[0]][road[1]]))))
            lane = network.get_lane(key)
            lon = rng.uniform(5.0, max(5.0, lane.length - 5.0))
            point = lane.position(lon, 0.0)
            if any(np.linalg.norm(point - p) < ROUNDABOUT_SAFE_DISTANCE for p in placed):
                continue
            speed = ROUNDABOUT_SPEED + rng.normal() * ROUNDABOUT_SPEED_SPREAD
            exits = ROUNDABOUT_DESTINATIONS
            destination = exits[min(int(fixed), len(exits) - 1)] if fixed is not None \
                else exits[rng.integers(0, len(exits))]
            _place(out, n, point, speed, speed, lane.heading_at(lon))
            _plan(out, n, routes, tuple(network.get_closest_lane_index(point, lane.heading_at(lon))), destination)
            out["delta"][n] = rng.uniform(*DELTA_RANGE)
            placed.append(point)
            n += 1
            break
    return out


def _spawn_vehicle(rng: np.random.Generator, network, routes: types.SimpleNamespace, placed: Sequence[np.ndarray],
                   longitudinal: float = 0.0, position_deviation: float = 1.0, speed_deviation: float = 1.0,
                   spawn_probability: float = 0.6, go_straight: bool = False) -> dict | None:
    """``IntersectionEnv._spawn_vehicle``, draw for draw from highway-env's generator ``rng``: with probability
    ``spawn_probability`` a vehicle on a random approach, at ``longitudinal + 5 + position_deviation N(0, 1)`` m and
    ``8 + speed_deviation N(0, 1)`` m/s, routed to another approach's exit (straight across if ``go_straight``),
    dropped if within ``INTERSECTION_SPAWN_CLEARANCE`` of a vehicle at ``placed`` (``[2]`` each), else with
    ``randomize_behavior``'s exponent. Returns the vehicle (position, heading, speed, lane slot, route, exponent) or
    None."""
    if rng.uniform() > spawn_probability:
        return None
    route = rng.choice(range(4), size=2, replace=False)
    route[1] = (route[0] + 2) % 4 if go_straight else route[1]
    lane = network.get_lane((f"o{route[0]}", f"ir{route[0]}", 0))
    lon = longitudinal + INTERSECTION_SPAWN_LON + rng.normal() * position_deviation
    speed = INTERSECTION_SPAWN_SPEED + rng.normal() * speed_deviation
    xy, yaw = lane.position(lon, 0.0), lane.heading_at(lon)
    placed = np.asarray(placed, dtype=np.float64).reshape(-1, 2)
    if len(placed) and bool((np.linalg.norm(placed - xy, axis=1) < INTERSECTION_SPAWN_CLEARANCE).any()):
        return None
    out = _planned(network, routes, xy, yaw, f"o{route[1]}", (f"o{route[0]}", f"ir{route[0]}", 0), lon)
    out.update(speed=speed, target_speed=speed, delta=rng.uniform(*DELTA_RANGE))
    return out


def _spawn_probability(config: Mapping) -> float:
    """The intersection's ``spawn_probability`` of ``config`` (over ``IntersectionEnv``'s default)."""
    return _spawn_probability_of(_config_key(config))


@functools.lru_cache(maxsize=256)
def _spawn_probability_of(key: tuple) -> float:
    return float(intersection_config(dict(key))["spawn_probability"])


def _planned(network, routes: types.SimpleNamespace, xy: np.ndarray, yaw: float, destination: str,
             lane: tuple | None = None, lon: float | None = None) -> dict:
    """A vehicle made at ``xy``, heading ``yaw`` (its lane the closest, ``Vehicle.__init__``), with
    ``plan_route_to(destination)``'s route. Made on the straight ``lane`` at ``lon`` within it, the closest is that
    lane (distance and heading difference 0), which spares highway-env's search over every lane."""
    within = lane is not None and type(network.get_lane(lane)).__name__ == "StraightLane" \
        and 0.0 <= lon <= network.get_lane(lane).length
    key = tuple(lane) if within else tuple(network.get_closest_lane_index(xy, yaw))
    arrays = _empty_spawn(1, ROUTE_EDGES)
    arrays["destination"] = np.full(1, -1, dtype=np.int64)
    _plan(arrays, 0, routes, key, destination)
    return {"xy": np.asarray(xy, dtype=np.float64), "yaw": float(yaw), "lane": routes.lane_index[key],
            "route": arrays["route"][0], "route_lane": int(arrays["route_lane"][0]),
            "destination": int(arrays["destination"][0])}


def _intersection_ego(rng: np.random.Generator, network, routes: types.SimpleNamespace, config: Mapping) -> dict:
    """``_make_vehicles``' controlled vehicle: on the south approach at ``60 + 5 N(1, 1)`` m at the speed limit,
    heading as at 60 m, routed to ``destination`` (or a random exit), its target the nearest of the action speeds;
    IDM's class exponent."""
    lane = network.get_lane(("o0", "ir0", 0))
    destination = config["destination"] or f"o{rng.integers(1, 4)}"
    xy = lane.position(INTERSECTION_EGO_LON + INTERSECTION_EGO_SPREAD * rng.normal(1.0), 0.0)
    out = _planned(network, routes, xy, lane.heading_at(INTERSECTION_EGO_LON), destination)
    out.update(speed=float(lane.speed_limit), delta=DEFAULT_DRIVER["delta"],
               target_speed=mdp_target_speed(float(lane.speed_limit), INTERSECTION_TARGET_SPEEDS))
    return out


def spawn_intersection(seed: int, config: Mapping, capacity: int) -> dict[str, np.ndarray]:
    """The first part of ``IntersectionEnv._make_vehicles`` for highway-env seed ``seed``: ``initial_vehicle_count - 1``
    calls of ``_spawn_vehicle`` at ``np.linspace(0, 80, initial_vehicle_count)`` (slots 1, 2, ...; slot 0, the AV's,
    empty), as :func:`spawn_roundabout`'s arrays, with the intersection's IDM constants (``JUNCTION_DRIVER``) and
    highway-env's generator under ``rng`` (it goes on drawing: :meth:`TorchWorld._warm_up` spawns the challenger
    and the AV after 3 s of traffic, and the arrivals between decisions)."""
    rng, _ = seeding.np_random(int(seed))
    config = intersection_config(config)
    network, _ = scenario_road("intersection", config)
    routes = routing("intersection", config)
    count = int(config["initial_vehicle_count"])
    out = _empty_spawn(capacity, ROUTE_EDGES)
    out["destination"] = np.full(capacity, -1, dtype=np.int64)
    out.update({name: np.full(capacity, value) for name, value in JUNCTION_DRIVER.items()})
    placed, n = [], 1
    for lon in np.linspace(0, INTERSECTION_SPAWN_RANGE, count)[:count - 1]:
        vehicle = _spawn_vehicle(rng, network, routes, placed, float(lon))
        if vehicle is None:
            continue
        _place(out, n, vehicle["xy"], vehicle["speed"], vehicle["target_speed"], vehicle["yaw"])
        out["route"][n], out["route_lane"][n] = vehicle["route"], vehicle["route_lane"]
        out["destination"][n], out["delta"][n] = vehicle["destination"], vehicle["delta"]
        placed.append(vehicle["xy"])
        n += 1
    out["rng"] = rng
    return out


@functools.lru_cache(maxsize=256)
def _exit_lanes_of(scenario: str, key: tuple, slots: int) -> np.ndarray:
    from forsim.sim.road import network_keys

    network, _ = _scenario_road(scenario, key)
    out = np.zeros(slots, dtype=bool)
    for j, (f, t, _) in enumerate(network_keys(network)):
        out[j] = "il" in f and "o" in t
    return out


def _exit_lanes(scenario: str, config: Mapping, slots: int) -> np.ndarray:
    """``[slots]`` bool: the lanes ``_clear_vehicles``' ``is_leaving`` reads as exits (``"il" -> "o"`` roads)."""
    return _exit_lanes_of(scenario, _config_key(config), slots)


SPAWN = {"highway": spawn_highway, "merge": spawn_merge, "roundabout": spawn_roundabout,
         "intersection": spawn_intersection}  # scenario -> its spawning
ROUTED = ("roundabout", "intersection")  # the scenarios whose vehicles have routes
# the vehicles beside vehicles_count: the AV (and the merge's merger); the intersection sizes its own
EXTRA_VEHICLES = {"highway": 1, "merge": 2, "roundabout": 1, "intersection": 1}


def _extremes(spec: Any) -> list:
    """The values of a ``conf/demos`` distribution (or a constant) that bound the roads it draws: every value of a
    choice, the ends of a range."""
    if not isinstance(spec, Mapping):
        return [spec if isinstance(spec, str) else float(spec)]
    if spec["dist"] == "choice":
        return [v if isinstance(v, str) else float(v) for v in spec["values"]]
    return [float(spec["low"]), float(spec["high"])]


def _largest(spec: Any) -> Any:
    """The largest value a ``conf/demos`` distribution (or a constant) can draw (capacities of the worlds); of a
    choice of names (the intersection's destination), the first: names size nothing."""
    if not isinstance(spec, Mapping):
        return spec if isinstance(spec, str) else float(spec)
    if spec["dist"] == "choice":
        values = list(spec["values"])
        return values[0] if isinstance(values[0], str) else float(max(values))
    return float(spec["high"])


# Below this share of a world's slots on the road, a frame's pairwise steps run on those vehicles only (the
# intersection: ~10 vehicles in the 41-91 slots its arrivals need); above it the gathers would cost more than they save.
COMPACT_SHARE = 0.75
# Episodes a world with the intersection starts ahead at once (TorchWorld.reset): its 3 s warm-up costs per call
RESET_POOL = 32


def on_road_first(alive: torch.Tensor, share: float | None = None) -> torch.Tensor | None:
    """``[E, K]`` every world's slots of its vehicles on the road (``alive [E, N]``) first, in slot order (so every
    tie a slot order breaks, and the AV's slot 0, stay as they were), K the most any world has; None where K is more
    than ``share`` (default :data:`COMPACT_SHARE`) of N (every slot is then kept)."""
    N, share = alive.shape[1], COMPACT_SHARE if share is None else share
    K = max(int(alive.sum(1).max()), 1)
    if K > share * N:
        return None
    return torch.sort((~alive).to(torch.uint8), dim=1, stable=True).indices[:, :K]


def _slot_index(keep: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``keep [E, K]`` expanded to ``x [E, N, ...]``'s trailing dims."""
    return keep.view(*keep.shape, *(1,) * (x.dim() - 2)).expand(*keep.shape, *x.shape[2:])


def take_slots(x, keep: torch.Tensor | None):
    """``x [E, N, ...]`` (a tensor or a :class:`Traffic`) at the slots ``keep [E, K]``: ``[E, K, ...]`` (None: x)."""
    if keep is None:
        return x
    if isinstance(x, torch.Tensor):
        return x.gather(1, _slot_index(keep, x))
    return x.apply(lambda v: v.gather(1, _slot_index(keep, v)), batch_size=keep.shape)


def put_slots(full, keep: torch.Tensor | None, part):
    """``full [E, N, ...]`` with its slots ``keep [E, K]`` replaced by ``part [E, K, ...]`` (:func:`take_slots`'s
    inverse; None: ``part`` is the whole)."""
    if keep is None:
        return part
    if isinstance(full, torch.Tensor):
        return full.scatter(1, _slot_index(keep, full), part)
    return full.apply(lambda v, p: v.scatter(1, _slot_index(keep, v), p), part)


class HumanDrivers:
    """The driving logs' ``HumanDriver`` (``forsim.envs.world``) for every vehicle of ``E`` worlds: its drawn
    IDM/MOBIL parameters (set on the :class:`Traffic` driver fields), the reaction time (the acceleration applied
    is the IDM's command of ``reaction_frames`` acts earlier, the first command before that) and the lane wander
    (an Ornstein-Uhlenbeck offset of the lateral controller's aim, advanced once per act). The wander's normal
    draws come from each vehicle's own generator as ``World``'s (``rng.spawn``), drawn for the whole episode at
    reset, so the same seed drives the same way in both worlds."""

    def __init__(self, E: int, N: int, spec: Mapping, dt: float, frames: int, dtype, device):
        from forsim.envs.world import DRIVER_PARAMETERS

        self.spec, self.dt, self.frames = spec, dt, frames
        self.max_delay = int(round(_largest(spec["reaction_time"]) / dt))
        zeros = torch.zeros(E, N, dtype=dtype, device=device)
        self.wander, self.keep, self.scale, self.first = zeros.clone(), zeros.clone(), zeros.clone(), zeros.clone()
        self.delay = torch.zeros(E, N, dtype=torch.int64, device=device)
        self.acts = torch.zeros(E, N, dtype=torch.int64, device=device)
        self.commands = torch.zeros(E, N, self.max_delay + 1, dtype=dtype, device=device)
        self.noise = torch.zeros(E, N, frames, dtype=dtype, device=device)
        self.parameters = DRIVER_PARAMETERS

    def draw(self, rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
        """``World.reset``'s draws for ``n`` vehicles from the episode's generator: parameters, then noise streams."""
        from forsim.envs.world import draw_drivers

        drivers = draw_drivers(self.spec, rng, n)
        out = {name: np.array([d[name] for d in drivers]) for name in self.parameters}
        out["noise"] = np.stack([g.standard_normal(self.frames) for g in rng.spawn(n)])
        return out

    def reset(self, traffic: Traffic, envs: torch.Tensor, drawn: list[dict[str, np.ndarray]],
              slots: list[torch.Tensor] | None = None) -> None:
        """Give the vehicles of worlds ``envs`` their drawn drivers (``HumanDriver.drive_like``), the ``k``-th to the
        vehicle ``slots[i][k]`` of ``road.vehicles``' ``k``-th (default slot ``k``); the other slots are cleared, so
        that a world's state after a reset depends on its seed alone (the episodes of TorchWorld's reset pool)."""
        for name in self.STATE:
            getattr(self, name)[envs] = 0
        for i, (e, d) in enumerate(zip(envs.tolist(), drawn, strict=True)):
            n = len(d["desired_speed"])
            self._put(traffic, e, slice(0, n) if slots is None else slots[i], d)

    def arrive(self, traffic: Traffic, e: int, n: int, drawn: dict[str, np.ndarray]) -> None:
        """Make the vehicle arriving in slot ``n`` of world ``e`` the driver ``drawn`` (:meth:`draw` of one)."""
        self._put(traffic, e, slice(n, n + 1), drawn)
        for field in (self.wander, self.acts, self.first, self.commands):
            field[e, n] = 0

    def _put(self, traffic: Traffic, e: int, slots: slice | torch.Tensor, d: dict[str, np.ndarray]) -> None:
        """``HumanDriver.drive_like`` for the vehicles ``slots`` of world ``e``, in the order of ``d``'s entries."""
        from forsim.sim.bicycle import VEHICLE_LENGTH as LENGTH

        def put(field, values):
            field[e, slots] = torch.as_tensor(values, dtype=field.dtype, device=field.device)

        put(traffic.target_speed, d["desired_speed"])
        put(traffic.time_wanted, d["time_headway"])
        put(traffic.distance_wanted, d["minimum_gap"] + LENGTH)
        put(traffic.comfort_acc_max, d["max_acceleration"])
        put(traffic.comfort_acc_min, -d["comfortable_deceleration"])
        put(traffic.politeness, d["politeness"])
        put(traffic.min_acc_gain, d["lane_change_threshold"])
        put(traffic.delta, np.full(len(d["desired_speed"]), DEFAULT_DRIVER["delta"]))  # create_from: the class's
        put(self.delay, np.round(d["reaction_time"] / self.dt))
        keep = np.exp(-self.dt / d["wander_time"])
        put(self.keep, keep)
        put(self.scale, d["lateral_wander"] * np.sqrt(1.0 - keep**2))
        put(self.noise, d["noise"])

    # Per-world state, world dim first: what :meth:`clone` indexes.
    STATE = ("wander", "keep", "scale", "first", "delay", "acts", "commands", "noise")

    def clone(self, index: torch.Tensor) -> HumanDrivers:
        """The drivers of worlds ``index [E']`` (int64, repeats allowed), as a new object with copied state."""
        new = copy.copy(self)
        for name in self.STATE:
            setattr(new, name, getattr(self, name)[index])
        return new

    def wander_step(self, acting: torch.Tensor) -> torch.Tensor:
        """Advance the acting vehicles' wander one act (``HumanDriver.lateral_wander``); returns it ``[E, N]`` [m]."""
        noise = self.noise.gather(2, self.acts.clamp(max=self.frames - 1)[..., None])[..., 0]
        self.wander = torch.where(acting, self.keep * self.wander + self.scale * noise, self.wander)
        return self.wander

    def react(self, command: torch.Tensor, acting: torch.Tensor) -> torch.Tensor:
        """The acceleration the acting vehicles apply: their command of ``delay`` acts ago (``HumanDriver.act``)."""
        size = self.max_delay + 1
        self.first = torch.where(acting & (self.acts == 0), command, self.first)
        slot = (self.acts % size)[..., None]
        self.commands.scatter_(2, slot, torch.where(acting, command, self.commands.gather(2, slot)[..., 0])[..., None])
        back = self.acts - self.delay
        past = self.commands.gather(2, (back % size)[..., None])[..., 0]
        applied = torch.where(back >= 0, past, self.first)
        self.acts = self.acts + acting.long()
        return torch.where(acting, applied, command)


class TorchWorld:
    """``E`` highway-env worlds of one covered scenario in batched torch (module docstring).

    Args:
        env_cfg: ``cfg.env`` (``name``/``scenario``, ``dt``, ``decision_period``, ``duration``, ``highway``,
            ``scene``); a scenario outside :data:`COVERED` is refused.
        batch: E, the worlds stepped at once.
        device, dtype: where and in what precision the state lives (float64 to compare with highway-env).
        duration: episode length [s] (default ``env_cfg.duration``).
        pad_points: export lanes with this many points (as ``World``).
        domain: the driving logs' domain (``cfg.demos``, as ``World``'s): each episode draws its road keys and makes
            every vehicle a :class:`HumanDrivers` driver; ``max_frames``: the frames an episode may run (default
            ``duration / dt + 1``), for the drivers' noise.
    """

    def __init__(self, env_cfg: Any, batch: int, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32, duration: float | None = None, pad_points: int | None = None,
                 domain: Mapping | None = None, max_frames: int | None = None):
        from forsim.envs.mix import is_mix, scene_shape, weights_of

        check(torch_world_problems({"batch": batch, "dtype": DTYPE_NAME.get(dtype, str(dtype))}))
        cfg = to_plain(env_cfg)
        domain = to_plain(domain) if domain is not None else {}
        self.driver_spec = domain.get("drivers")
        self.E, self.device, self.dtype = int(batch), torch.device(device), dtype
        self.dt = float(cfg["dt"])
        self.frames_per_decision = round(float(cfg["decision_period"]) / self.dt)
        scene = cfg["scene"]
        self.max_agents, self.history, self.max_lanes = int(scene["max_agents"]), int(scene["history"]), \
            int(scene["max_lanes"])
        # One kind per scenario: env=mix has each of its own (forsim.envs.mix), drawn per episode by the seed
        self.mix = weights_of(cfg) if is_mix(cfg) else None
        self.kinds = world_kinds(cfg, domain, duration)
        self.kind_index = {k.name: i for i, k in enumerate(self.kinds)}
        self.pad_points = (scene_shape(cfg)[3] if self.mix else self.kinds[0].points) if pad_points is None \
            else int(pad_points)
        # The largest road any episode may draw fixes the lane slots, table points and obstacles of every world's
        # road. One table point more than the largest road's: a lane's length from its drawn end points may round
        # just past a whole number of CURVED_SAMPLE_STEPs (80.00000000000001 m), which takes one point more.
        biggest = [road_arrays(k.name, road) for k in self.kinds for road in k.extreme_roads]
        self.lane_slots = max(int(b["valid"].sum()) for b in biggest)
        self.table_points = max(b["arc_s"].shape[1] for b in biggest) + 1
        self.obstacles = max(len(b["obstacle_valid"]) for b in biggest)
        self.capacity, frames = episode_slots(self.kinds, self.dt, self.frames_per_decision, max_frames)
        routed = [k for k in self.kinds if k.name in ROUTED]
        self.route_length = ROUTE_EDGES if routed else 0  # R: no routes on the highway, the merge
        nodes = max((len(routing(k.name, k.largest).nodes) for k in routed), default=0)
        edges = max((len(routing(k.name, k.largest).edges) for k in routed), default=0)
        E, N = self.E, self.capacity
        zeros = torch.zeros(E, N, dtype=dtype, device=self.device)
        lanes0 = torch.zeros(E, N, dtype=torch.int64, device=self.device)
        false = torch.zeros(E, N, dtype=torch.bool, device=self.device)
        self.traffic = Traffic(
            x=zeros.clone(), y=zeros.clone(), yaw=zeros.clone(), speed=zeros.clone(), acc=zeros.clone(),
            steer=zeros.clone(), lane=lanes0.clone(), target_lane=lanes0.clone(), target_speed=zeros.clone(),
            # float64 whatever the world's dtype: ten float32 frames of 0.1 s add up to just over
            # LANE_CHANGE_DELAY, highway-env's to just under, which would shift every MOBIL decision by a frame
            timer=torch.zeros(E, N, dtype=torch.float64, device=self.device), crashed=false.clone(),
            alive=false.clone(),
            impact=torch.zeros(E, N, 2, dtype=dtype, device=self.device), has_impact=false.clone(),
            **{k: torch.full((E, N), DEFAULT_DRIVER[k], dtype=dtype, device=self.device) for k in DRIVER_FIELDS},
            route=torch.full((E, N, self.route_length), -1, dtype=torch.int64, device=self.device),
            route_head=lanes0.clone(), route_lane=torch.full_like(lanes0, -1),
            batch_size=[E, N], device=self.device,
        )
        # where each vehicle's route leads (plan_route_to's destination node, -1: none) and every world's
        # shortest paths between nodes (:func:`routing`), for the route planned again when a CBV is handed back
        self.destination = torch.full_like(lanes0, -1)
        self.paths = torch.full((E, nodes, nodes, max(self.route_length - 1, 0)), -1, dtype=torch.int64,
                                device=self.device)
        self.edge_end = torch.zeros(E, edges, dtype=torch.int64, device=self.device)  # each road's end node
        # RegulatedRoad: who yields now, and the road steps since the road was made (its REGULATION_FREQUENCY
        # counter, the intersection's 3 s before the AV included); the next vehicle slot (= id) of an arrival
        self.yielding = false.clone()
        self.road_steps = torch.zeros(E, dtype=torch.int64, device=self.device)
        self.next_slot = torch.zeros(E, dtype=torch.int64, device=self.device)
        # each slot's rank in highway-env's road.vehicles (RegulatedRoad's pair order): the slot, but for the
        # intersection's AV, appended after the vehicles of the reset (before any arrival)
        self.order = torch.arange(N, dtype=torch.float64, device=self.device).expand(E, -1).clone()
        self._spawn_rngs: list[np.random.Generator | None] = [None] * E
        self._domain_rngs: list[np.random.Generator | None] = [None] * E
        self._configs: list[dict | None] = [None] * E  # each world's highway-env config (its episode's road draws)
        # the intersection's exit lanes (IntersectionEnv._clear_vehicles' is_leaving: "il" -> "o" roads)
        self.exit_lane = torch.zeros(E, self.lane_slots, dtype=torch.bool, device=self.device)
        # each world's kind (its episode's scenario) and what the kind fixes per world: the episode length [s],
        # the lane export's spacing [m], crop behind the AV [m] and points
        self.kind = torch.zeros(E, dtype=torch.int64, device=self.device)
        first = self.kinds[0]
        self.duration = torch.full((E,), first.duration, dtype=torch.float64, device=self.device)
        self.spacing = torch.full((E,), first.spacing, dtype=torch.float64, device=self.device)
        self.crop_back = torch.full((E,), first.crop_back, dtype=torch.float64, device=self.device)
        self.points = torch.full((E,), first.points, dtype=torch.int64, device=self.device)
        # the Scene's lane topology (_scene_topology): successors without U-turns, the other branches
        self.scene_successor = torch.full((E, self.lane_slots), -1, dtype=torch.int64, device=self.device)
        self.scene_branches = torch.full((E, self.lane_slots, MAX_BRANCHES), -1, dtype=torch.int64, device=self.device)
        self.road = road_from_arrays([self._road_of(first.name, first.largest)] * E, dtype, self.device)
        self.frame = torch.zeros(E, dtype=torch.int64, device=self.device)
        self.seeds = torch.full((E,), -1, dtype=torch.int64, device=self.device)
        self.overridden = false.clone()
        self._hist = torch.zeros(self.history, E, N, N_AGENT_FEATURES, dtype=torch.float32, device=self.device)
        self._hist_valid = torch.zeros(self.history, E, N, dtype=torch.bool, device=self.device)
        self.drivers = HumanDrivers(E, N, self.driver_spec, self.dt, frames, dtype, self.device) \
            if self.driver_spec else None
        # Episodes started ahead (reset_pool): the intersection's reset simulates 3 s on the worlds it starts, a
        # cost per call rather than per world, so its episodes are started RESET_POOL at a time and copied in
        self._pool_limit = RESET_POOL if any(k.name == "intersection" for k in self.kinds) else 0
        self._pool: TorchWorld | None = None
        self._pool_index: dict[int, int] = {}

    # --- episodes ---------------------------------------------------------------------------------------

    @property
    def reset_pool(self) -> int:
        """Worlds a reset pool holds (0: none): ``RESET_POOL`` with the intersection, at most E (a few worlds play
        few episodes, and warming up 32 for each would cost more than it saves), of this world's E, a clone's own."""
        return min(self._pool_limit, self.E)

    @reset_pool.setter
    def reset_pool(self, limit: int) -> None:
        self._pool_limit = int(limit)

    def reset(self, seeds: Sequence[int], envs: Sequence[int] | torch.Tensor | None = None) -> None:
        """Start new episodes in worlds ``envs`` (default: all, in order) with highway-env seeds ``seeds``.

        With a reset pool (``reset_pool`` > 0: a scenario with the intersection's warm-up), episodes are started
        ahead in a pool of ``reset_pool`` worlds (the seeds asked, then those after the first one the pool lacked:
        callers ask for consecutive seeds), and copied into ``envs`` (:meth:`put`): the same state as starting them
        here, tested."""
        envs = (torch.arange(self.E, device=self.device) if envs is None
                else torch.as_tensor(envs, dtype=torch.int64, device=self.device).reshape(-1))
        seeds = [int(s) for s in seeds]
        if len(seeds) != len(envs):
            raise ValueError(f"reset: {len(seeds)} seeds for {len(envs)} worlds")
        if not len(seeds):
            return
        if not self.reset_pool:
            self._start(seeds, envs)
            return
        missing = [s for s in seeds if s not in self._pool_index]
        if len(missing) >= self.reset_pool or len(set(seeds)) < len(seeds):
            self._start(seeds, envs)  # a pool's worth started here at once, as the pool would; or a seed repeated
            return
        if missing:  # a new pool: these seeds, then the next ones from the first missing
            ahead = [s for s in range(min(missing), min(missing) + self.reset_pool) if s not in seeds]
            self._fill_pool(seeds + ahead[:max(self.reset_pool - len(seeds), 0)])
        self.put(envs, self._pool, [self._pool_index.pop(s) for s in seeds])

    def _fill_pool(self, seeds: list[int]) -> None:
        """A pool of ``len(seeds)`` worlds with new episodes on ``seeds`` (the episodes of the last pool not yet
        taken are dropped)."""
        if self._pool is None or self._pool.E != len(seeds):
            self._pool = self.clone(torch.zeros(len(seeds), dtype=torch.int64, device=self.device))
            self._pool.reset_pool, self._pool._pool, self._pool._pool_index = 0, None, {}
        self._pool._start(seeds, torch.arange(len(seeds), device=self.device))
        self._pool_index = {s: i for i, s in enumerate(seeds)}

    def put(self, envs: torch.Tensor, source: TorchWorld, index: Sequence[int] | torch.Tensor) -> None:
        """Make worlds ``envs [k]`` copies of the worlds ``index [k]`` of ``source`` (a world of the same config,
        e.g. a :meth:`clone`): every state tensor, the history, the drivers and the host state, as :meth:`clone`
        copies them."""
        envs = torch.as_tensor(envs, dtype=torch.int64, device=self.device).reshape(-1)
        index = torch.as_tensor(index, dtype=torch.int64, device=self.device).reshape(-1)
        # the road's flags of the whole batch, as reset sets them: on, once some world's road has such a lane
        curved = bool(self.road.curved) or bool((source.road.amplitude[index] != 0).any())
        circular = bool(self.road.circular_any) or bool(source.road.circular[index].any())
        for name in self.STATE:
            getattr(self, name)[envs] = getattr(source, name)[index]
        for name in self.HISTORY:
            getattr(self, name)[:, envs] = getattr(source, name)[:, index]
        if self.drivers is not None:
            for name in self.drivers.STATE:
                getattr(self.drivers, name)[envs] = getattr(source.drivers, name)[index]
        for name in self.HOST:
            for e, i in zip(envs.tolist(), index.tolist(), strict=True):
                getattr(self, name)[e] = copy.deepcopy(getattr(source, name)[i])
        self.road.curved, self.road.circular_any = curved, circular

    def _start(self, seeds: list[int], envs: torch.Tensor) -> None:
        """New episodes on ``seeds`` in the worlds ``envs``, started here (:meth:`reset`'s work)."""
        drawn, roads, configs, topologies, domain_rngs, kinds = [], [], [], [], [], []
        for seed in seeds:
            # World.reset's order of draws: the road (the domain's stream), highway-env's spawn, the drivers
            kind = self.kind_of(seed)
            k = self.kinds[kind]
            rng = np.random.default_rng(seed)
            config = {**k.config, **{key: draw(spec, rng) for key, spec in k.road_spec.items()}}
            kinds.append(kind)
            configs.append(config)
            domain_rngs.append(rng)
            drawn.append(self._complete(SPAWN[k.name](seed, config, self.capacity)))
            roads.append(self._road_of(k.name, config))
            topologies.append(_scene_topology(k.name, _config_key(config), self.lane_slots))
        arrays = [k for k in drawn[0] if isinstance(drawn[0][k], np.ndarray)]
        stacked = {k: torch.as_tensor(np.stack([d[k] for d in drawn]), device=self.device) for k in arrays}
        envs = envs.to(self.device)
        for name in LANE_FIELDS + OBSTACLE_FIELDS:
            field = getattr(self.road, name)
            field[envs] = torch.as_tensor(np.stack([r[name] for r in roads]), device=self.device).to(field.dtype)
        for name in ("successor", "branches"):
            getattr(self, "scene_" + name)[envs] = torch.as_tensor(np.stack([tp[name] for tp in topologies]),
                                                                   device=self.device)
        self.road.curved = self.road.curved or any(bool(np.any(r["amplitude"] != 0)) for r in roads)
        self.road.circular_any = self.road.circular_any or any(bool(np.any(r["circular"])) for r in roads)
        t = self.traffic
        for name in ("x", "y", "yaw", "speed", "target_speed", "timer", *DRIVER_FIELDS):
            if name in stacked:
                getattr(t, name)[envs] = stacked[name].to(getattr(t, name).dtype)
        # Vehicle.__init__: the lane is the closest one (with heading); ControlledVehicle targets it
        road = self.road[envs]
        lon, lat = lane_frame(road, t.xy[envs])
        lane = closest_lane(road, lon, lat, t.yaw[envs])
        t.lane[envs] = lane
        t.target_lane[envs] = lane
        t.alive[envs] = stacked["alive"]
        if self.route_length:
            t.route[envs] = stacked["route"]
            t.route_lane[envs] = stacked["route_lane"]
            t.route_head[envs] = 0
            self.destination[envs] = stacked["destination"]
            paths, ends = zip(*(self._routes_of(self.kinds[kind].name, c) for kind, c in zip(kinds, configs,
                                                                                              strict=True)),
                              strict=True)
            self.paths[envs] = torch.as_tensor(np.stack(paths), device=self.device)
            self.edge_end[envs] = torch.as_tensor(np.stack(ends), device=self.device)
        self.kind[envs] = torch.as_tensor(kinds, device=self.device)
        for name in ("duration", "spacing", "crop_back", "points"):
            getattr(self, name)[envs] = torch.as_tensor([getattr(self.kinds[kind], name) for kind in kinds],
                                                        dtype=getattr(self, name).dtype, device=self.device)
        self.exit_lane[envs] = torch.as_tensor(np.stack([_exit_lanes(self.kinds[kind].name, c, self.lane_slots)
                                                         for kind, c in zip(kinds, configs, strict=True)]),
                                               device=self.device)
        for name in ("acc", "steer"):
            getattr(t, name)[envs] = 0.0
        for name in ("crashed", "has_impact"):
            getattr(t, name)[envs] = False
        t.impact[envs] = 0.0
        self.overridden[envs] = False
        self.yielding[envs] = False
        self.frame[envs] = 0
        self.seeds[envs] = torch.as_tensor(seeds, device=self.device)
        for e, d, rng, config in zip(envs.tolist(), drawn, domain_rngs, configs, strict=True):
            self._spawn_rngs[e], self._domain_rngs[e], self._configs[e] = d.get("rng"), rng, config
        self.next_slot[envs] = stacked["alive"].sum(1)
        self.road_steps[envs] = 0
        self.order[envs] = torch.arange(self.capacity, dtype=self.order.dtype, device=self.device)
        junction = [i for i, kind in enumerate(kinds) if self.kinds[kind].name == "intersection"]
        if junction:
            self._warm_up(envs[junction], [configs[i] for i in junction])
        if self.drivers is not None:
            # World draws the drivers in road.vehicles order (the intersection's AV after the reset's vehicles)
            slots = [self.order[e].argsort()[:int(self.next_slot[e])] for e in envs.tolist()]
            self.drivers.reset(self.traffic, envs, [self.drivers.draw(rng, len(k))
                                                    for rng, k in zip(domain_rngs, slots, strict=True)], slots)
            # HumanDriver.create_from makes new vehicles: a yielding one's is_yielding is not carried over, nor the
            # command of the intersection's 3 s before the reset (a new vehicle's action is zero)
            self.yielding[envs] = False
            self.traffic.acc[envs] = 0.0
            self.traffic.steer[envs] = 0.0
        self._hist[:, envs] = 0.0
        self._hist_valid[:, envs] = False
        self._record(envs)

    def kind_of(self, seed: int) -> int:
        """The kind (``self.kinds`` index) the episode of highway-env seed ``seed`` plays: under ``env=mix`` the
        scenario ``forsim.envs.mix.scenario_of`` draws for it, as ``MixedWorld``."""
        if self.mix is None:
            return 0
        from forsim.envs.mix import scenario_of

        return self.kind_index[scenario_of(seed, self.mix)]

    @property
    def scenario(self) -> str:
        """The scenario's name (``env=mix``: ``mix``; :meth:`scenario_names` names each world's)."""
        return "mix" if self.mix is not None else self.kinds[0].name

    def scenario_names(self) -> list[str]:
        """``[E]`` each world's scenario (its current episode's)."""
        return [self.kinds[k].name for k in self.kind.tolist()]

    def cbv_routes(self) -> torch.Tensor:
        """``[E]`` bool: the worlds whose scenario chooses CBVs by conflicts along routes (``cbv_routes``)."""
        flags = torch.tensor([k.cbv_routes for k in self.kinds], device=self.device)
        return flags[self.kind]

    def kind_mask(self, name: str) -> torch.Tensor:
        """``[E]`` bool: the worlds playing scenario ``name`` now."""
        k = self.kind_index.get(name)
        return torch.zeros_like(self.frame, dtype=torch.bool) if k is None else self.kind == k

    def _complete(self, drawn: dict) -> dict:
        """A spawn's arrays with every field the worlds keep: a route of ``route_length`` roads (-1 pads), no
        destination, and the class's IDM constants where the scenario sets none (a world plays another scenario
        in its next episode)."""
        N, R = self.capacity, self.route_length
        route = drawn.get("route", np.zeros((N, 0), dtype=np.int64))
        out = {**drawn, "route": np.concatenate([route, np.full((N, R - route.shape[1]), -1, dtype=np.int64)], 1)}
        out.setdefault("route_lane", np.full(N, -1, dtype=np.int64))
        out.setdefault("destination", np.full(N, -1, dtype=np.int64))
        for name in DRIVER_FIELDS:
            out.setdefault(name, np.full(N, DEFAULT_DRIVER[name]))
        return out

    def _road_of(self, scenario: str, config: Mapping) -> dict[str, np.ndarray]:
        """The road arrays of ``scenario`` on ``config`` in this world's sizes (lane slots, table points, obstacles)."""
        return _padded_road(scenario, _config_key(config), self.lane_slots, self.table_points, self.obstacles)

    def _routes_of(self, scenario: str, config: Mapping) -> tuple[np.ndarray, np.ndarray]:
        """``(paths [Nd, Nd, R - 1], edge_end [Ed])`` of :func:`routing` padded to this world's sizes (none on a
        road without routes)."""
        paths = np.full(tuple(self.paths.shape[1:]), -1, dtype=np.int64)
        ends = np.zeros(self.edge_end.shape[1], dtype=np.int64)
        if scenario in ROUTED:
            routes = routing(scenario, config)
            n, m = len(routes.nodes), len(routes.edges)
            paths[:n, :n] = routes.paths
            ends[:m] = routes.edge_end
        return paths, ends

    # Per-world state, world dim first (the history ring buffers' world dim is their second): what
    # :meth:`clone` indexes. The rest of the object (config, sizes) is shared by every world.
    STATE = ("traffic", "road", "frame", "seeds", "overridden", "destination", "paths", "edge_end", "scene_successor",
             "scene_branches", "yielding", "next_slot", "road_steps", "exit_lane", "order", "kind", "duration",
             "spacing", "crop_back", "points")
    # Host state per world (lists over worlds, copied by clone): the intersection's spawn generator (highway-env's
    # np_random, on after reset), the driving logs' domain generator (the drivers of arrivals)
    HOST = ("_spawn_rngs", "_domain_rngs", "_configs")
    HISTORY = ("_hist", "_hist_valid")

    def clone(self, index: Sequence[int] | torch.Tensor) -> TorchWorld:
        """A new ``TorchWorld`` of ``len(index)`` worlds, world ``i`` a copy of world ``index[i]`` of this one
        (repeats allowed): its traffic, road, frame counter, seed, overrides, history and drivers, copied by
        indexing the state tensors (Stage B of :mod:`forsim.fidelity`: counterfactual futures from one real
        state). Stepped with the same controls, a copy follows its original bit for bit (tested)."""
        index = torch.as_tensor(index, dtype=torch.int64, device=self.device).reshape(-1)
        if len(index) and (int(index.min()) < 0 or int(index.max()) >= self.E):
            raise IndexError(f"clone: world indices must lie in [0, {self.E}), got {index.tolist()[:8]}...")
        new = copy.copy(self)
        new.E = len(index)
        for name in self.STATE:
            setattr(new, name, getattr(self, name)[index])
        for name in self.HISTORY:
            setattr(new, name, getattr(self, name)[:, index])
        new.drivers = None if self.drivers is None else self.drivers.clone(index)
        for name in self.HOST:
            setattr(new, name, [copy.deepcopy(getattr(self, name)[i]) for i in index.tolist()])
        new._pool, new._pool_index = None, {}  # a pool of its own, should it start episodes
        return new

    def host_state(self) -> dict[str, list]:
        """The per-world host state (:data:`HOST`) as plain data: each generator's ``bit_generator.state``."""
        state = {name: [None if g is None else g.bit_generator.state for g in getattr(self, name)]
                 for name in self.HOST if name != "_configs"}
        return {**state, "_configs": copy.deepcopy(self._configs)}

    def load_host_state(self, state: Mapping[str, list]) -> None:
        """Generators in the states of :meth:`host_state`."""
        self._configs = copy.deepcopy(list(state["_configs"]))
        for name in self.HOST:
            if name == "_configs":
                continue
            gens = []
            for st in state[name]:
                g = None
                if st is not None:
                    g = np.random.Generator(getattr(np.random, st["bit_generator"])())
                    g.bit_generator.state = st
                gens.append(g)
            setattr(self, name, gens)

    def vehicle_rows(self, vehicles: torch.Tensor, frames: int) -> torch.Tensor:
        """``[E, frames, F]``: the ``AgentFeature`` rows of vehicle slot ``vehicles [E]`` of each world at its newest
        ``frames`` frames (oldest first), from the history ring buffer (``frames <= scene.history``)."""
        if not 1 <= frames <= self.history:
            raise ValueError(f"vehicle_rows: frames={frames} must lie in [1, {self.history}] (the history kept)")
        e = torch.arange(self.E, device=self.device)
        slots = (self.frame[:, None] - frames + 1 + torch.arange(frames, device=self.device)) % self.history
        return self._hist[slots, e[:, None], vehicles[:, None]]

    @property
    def time(self) -> torch.Tensor:
        """``[E]`` seconds since each world's reset."""
        return self.frame.to(self.dtype) * self.dt

    def av_lane_heading(self) -> torch.Tensor:
        """``[E]`` the heading [rad] of each AV's lane where the AV is (``lane.heading_at(lon)``)."""
        lane = self.traffic.lane[:, :1]
        lon, _ = lane_frame(self.road, self.traffic.xy[:, :1])
        return self.road.heading_at(lane, lon.gather(2, lane[..., None])[..., 0])[:, 0]

    def av_on_road(self) -> torch.Tensor:
        """``[E]`` bool: the AV is on its lane (highway-env's ``vehicle.on_road``)."""
        return self.on_road()[:, 0]

    def on_road(self) -> torch.Tensor:
        """``[E, N]`` bool: each vehicle on its current lane (``Vehicle.on_road``: ``lane.on_lane(position)``)."""
        t = self.traffic
        lon, lat = lane_frame(self.road, t.xy)
        on = on_lane(self.road, lon, lat)
        return on.gather(2, t.lane[..., None])[..., 0] & t.alive

    @property
    def done(self) -> torch.Tensor:
        """``[E]`` bool: the episode is over (``duration`` reached, the AV crashed or off the road)."""
        return (self.frame >= torch.round(self.duration / self.dt)) | self.traffic.crashed[:, 0] | ~self.av_on_road()

    def step_frame(self, acc: torch.Tensor | None = None, steer: torch.Tensor | None = None,
                   override: torch.Tensor | None = None) -> None:
        """Advance every world one frame (``dt``), as ``World.step_frame``.

        Args:
            acc, steer: ``[E, N]`` controls [m/s^2, rad] for the vehicles ``override [E, N]`` (bool) instead of
                their IDM/MOBIL decision. A vehicle overridden in the last frame and not in this one re-targets
                its current lane and restarts its lane-change timer (``World.step_frame``'s hand-back).
        """
        self._physics(acc, steer, override)
        self.frame += 1
        if "intersection" in self.kind_index:
            # no arrivals once an episode is over: a world stepped past its end (the evaluation's last worlds wait
            # for the others) keeps the slots it was sized for
            running = self.frame <= torch.round(self.duration / self.dt)
            self._between_decisions((self.frame % self.frames_per_decision == 0) & self.kind_mask("intersection")
                                    & running)
        self._record()

    def _physics(self, acc: torch.Tensor | None = None, steer: torch.Tensor | None = None,
                 override: torch.Tensor | None = None) -> None:
        """One frame's ``road.act()`` and ``road.step(dt)`` (:meth:`step_frame`'s arguments): the hand-back, every
        vehicle's act, on the intersection ``RegulatedRoad``'s rules when they are due, then the step."""
        t = self.traffic
        override = torch.zeros_like(t.alive) if override is None else override & t.alive
        handed_back = self.overridden & ~override
        t.target_lane = torch.where(handed_back, t.lane, t.target_lane)
        t.timer = torch.where(handed_back, torch.zeros_like(t.timer), t.timer)
        if self.route_length and bool(handed_back.any()):
            self._plan_again(handed_back)
        acting = t.alive & ~t.crashed & ~override
        wander = None if self.drivers is None else self.drivers.wander_step(acting)
        # the frame on the vehicles on the road only (the pairwise steps: neighbours, the rules' conflicts, collisions),
        # gathered once and scattered back once; the drivers' reaction reads every slot
        keep = on_road_first(t.alive)
        sub = functools.partial(take_slots, keep=keep)
        tc, idm_acc, idm_steer = decide(sub(t), self.road, sub(acting), None if wander is None else sub(wander))
        if self.drivers is not None:
            idm_acc = sub(self.drivers.react(put_slots(t.acc, keep, idm_acc), acting))
        # A crashed vehicle does not act: it keeps its last command (the bicycle's crash override applies).
        acting_c = sub(acting)
        new_acc = torch.where(acting_c, idm_acc, tc.acc)
        new_steer = torch.where(acting_c, idm_steer, tc.steer)
        if acc is not None:
            override_c = sub(override)
            new_acc = torch.where(override_c, sub(acc.to(self.dtype)), new_acc)
            new_steer = torch.where(override_c, sub(steer.to(self.dtype)), new_steer)
        self.road_steps += 1
        junction = "intersection" in self.kind_index
        order = sub(self.order) if junction else None  # elsewhere the AV comes first
        if junction:  # RegulatedRoad.step: the rules, then Road.step
            due = (self.road_steps % regulation_period(self.dt) == 0) & self.kind_mask("intersection")
            if bool(due.any()):
                tc.target_speed, yielding = enforce_road_rules(tc, self.road, sub(self.yielding), due, order)
                self.yielding = put_slots(self.yielding, keep, yielding)
        self.traffic = put_slots(t, keep, advance(tc, self.road, new_acc, new_steer, self.dt, order))
        self.overridden = override

    # --- the intersection's arrivals and departures ------------------------------------------------------

    def _warm_up(self, envs: torch.Tensor, configs: list[dict]) -> None:
        """The rest of ``IntersectionEnv._make_vehicles`` for the worlds ``envs`` just spawned
        (:func:`spawn_intersection`, highway-env configs ``configs``): ``INTERSECTION_WARM_UP`` s of traffic without
        the AV, then the challenger, then the AV (routed to ``destination``), then the vehicles within
        ``INTERSECTION_CLEAR_RADIUS`` of the AV removed; the vehicles are then in slots 1, 2, ... in ``road.vehicles``
        order (``World``'s ids)."""
        warm = self.clone(envs)
        warm.drivers = None  # highway-env's own vehicles until World makes them HumanDrivers, after the reset
        for _ in range(round(INTERSECTION_WARM_UP / self.dt)):
            warm._physics()
        t = warm.traffic
        for i, e in enumerate(envs.tolist()):
            rng, config = self._spawn_rngs[e], intersection_config(configs[i])
            network, _ = scenario_road("intersection", configs[i])
            routes = routing("intersection", configs[i])
            alive = t.alive[i].nonzero()[:, 0].tolist()
            placed = [t.xy[i, n].double().cpu().numpy() for n in alive]
            challenger = _spawn_vehicle(rng, network, routes, placed, **INTERSECTION_CHALLENGER)
            ego = _intersection_ego(rng, network, routes, config)
            order = [n for n in alive
                     if np.linalg.norm(t.xy[i, n].double().cpu().numpy() - ego["xy"]) >= INTERSECTION_CLEAR_RADIUS]
            keep_challenger = challenger is not None \
                and np.linalg.norm(challenger["xy"] - ego["xy"]) >= INTERSECTION_CLEAR_RADIUS
            source = torch.full((self.capacity,), -1, dtype=torch.int64)
            source[1:1 + len(order)] = torch.as_tensor(order, dtype=torch.int64)
            moved = warm.traffic[i][source.clamp(min=0).to(self.device)]
            moved.alive = moved.alive & (source >= 0).to(self.device)
            yielding = warm.yielding[i][source.clamp(min=0).to(self.device)] & moved.alive
            self.traffic[e] = moved
            self.yielding[e] = yielding
            self.destination[e] = warm.destination[i][source.clamp(min=0).to(self.device)]
            self._arrive(e, 0, ego)
            count = 1 + len(order)
            if keep_challenger:
                self._arrive(e, count, challenger)
                count += 1
            self.next_slot[e] = count
            self.road_steps[e] = warm.road_steps[i]
            self.order[e] = torch.arange(self.capacity, dtype=torch.float64, device=self.device)
            self.order[e, 0] = count - 0.5

    def _arrive(self, e: int, n: int, vehicle: dict) -> None:
        """Put ``vehicle`` (:func:`_spawn_vehicle`'s dict) in slot ``n`` of world ``e`` (:meth:`_arrive_all`)."""
        self._arrive_all([e], [n], [vehicle])

    def _arrive_all(self, worlds: list[int], slots: list[int], vehicles: list[dict]) -> None:
        """Put each of ``vehicles`` (:func:`_spawn_vehicle`'s dicts) in slot ``slots[i]`` of world ``worlds[i]``: a
        new ``IDMVehicle`` made on its lane, with the intersection's IDM constants, its route and exponent; one
        write per field for all of them."""
        if not vehicles:
            return
        t, dev = self.traffic, self.device
        e = torch.as_tensor(worlds, dtype=torch.int64, device=dev)
        n = torch.as_tensor(slots, dtype=torch.int64, device=dev)
        xy = np.stack([v["xy"] for v in vehicles])
        floats = {"x": xy[:, 0], "y": xy[:, 1], "yaw": [v["yaw"] for v in vehicles],
                  "speed": [v["speed"] for v in vehicles], "acc": 0.0, "steer": 0.0,
                  "target_speed": [v["target_speed"] for v in vehicles],
                  "timer": ((xy[:, 0] + xy[:, 1]) * np.pi) % LANE_CHANGE_DELAY,
                  **{**DEFAULT_DRIVER, **JUNCTION_DRIVER, "delta": [v["delta"] for v in vehicles]}}
        for name, value in floats.items():
            field = getattr(t, name)
            field[e, n] = torch.as_tensor(np.broadcast_to(np.asarray(value, dtype=np.float64), (len(vehicles),)).copy(),
                                          dtype=field.dtype, device=dev)
        lanes = torch.as_tensor([v["lane"] for v in vehicles], dtype=torch.int64, device=dev)
        t.lane[e, n], t.target_lane[e, n], t.route_head[e, n] = lanes, lanes, 0
        t.route_lane[e, n] = torch.as_tensor([v["route_lane"] for v in vehicles], dtype=torch.int64, device=dev)
        t.route[e, n] = torch.as_tensor(np.stack([v["route"] for v in vehicles]), dtype=torch.int64, device=dev)
        t.crashed[e, n], t.has_impact[e, n], t.impact[e, n], t.alive[e, n] = False, False, 0.0, True
        self.yielding[e, n], self.overridden[e, n] = False, False
        self.destination[e, n] = torch.as_tensor([v["destination"] for v in vehicles], dtype=torch.int64, device=dev)

    def _between_decisions(self, due: torch.Tensor) -> None:
        """``IntersectionEnv.step``'s ``_clear_vehicles`` and ``_spawn_vehicle(spawn_probability)`` after each decision
        step (worlds ``due [E]``), as ``World._between_decisions``: the vehicles leaving on an exit lane (within
        ``INTERSECTION_LEAVING`` of its end; never the AV) are removed, then a new vehicle may arrive at an approach,
        in the world's next slot; with a driver population it becomes a ``HumanDriver``."""
        if not bool(due.any()):
            return
        t = self.traffic
        lon, _ = lane_frame(self.road, t.xy)
        lon = lon.gather(2, t.lane[..., None])[..., 0]
        leaving = due[:, None] & t.alive & take_lanes(self.exit_lane, t.lane) \
            & (lon >= take_lanes(self.road.length, t.lane) - INTERSECTION_LEAVING)
        leaving[:, 0] = False
        t.alive = t.alive & ~leaving
        xy, alive = t.xy.double().cpu().numpy(), t.alive.cpu().numpy()
        next_slot = self.next_slot.tolist()
        worlds, slots, arrivals = [], [], []
        for e in due.nonzero()[:, 0].tolist():
            config = self._configs[e]
            network, _ = scenario_road("intersection", config)
            vehicle = _spawn_vehicle(self._spawn_rngs[e], network, routing("intersection", config),
                                     xy[e][alive[e]], spawn_probability=_spawn_probability(config))
            if vehicle is None:
                continue
            n = next_slot[e]
            if n >= self.capacity:
                raise RuntimeError(f"world {e}: an arrival finds all {self.capacity} vehicle slots used: the episode "
                                   "ran past the frames the world was built for (TorchWorld's max_frames)")
            worlds.append(e)
            slots.append(n)
            arrivals.append(vehicle)
        self._arrive_all(worlds, slots, arrivals)
        if worlds:
            self.next_slot[torch.as_tensor(worlds, device=self.device)] += 1
        if self.drivers is not None:
            for e, n in zip(worlds, slots, strict=True):
                self.drivers.arrive(t, e, n, self.drivers.draw(self._domain_rngs[e], 1))

    def _plan_again(self, vehicles: torch.Tensor) -> None:
        """``plan_route_to(route[-1][1])`` for the routed ``vehicles [E, N]`` (``World.step_frame``'s hand-back): the
        route from the current lane's road along the shortest path from its end node to the same destination."""
        t = self.traffic
        again = vehicles & (self.destination >= 0) & (t.route[..., 0] >= 0)
        road_of = take_lanes(self.road.edge, t.lane)
        end = take_lanes(self.edge_end, road_of)
        e = torch.arange(self.E, device=self.device)[:, None].expand_as(end)
        path = self.paths[e, end, self.destination.clamp(min=0)]  # [E, N, R - 1]
        route = torch.cat((road_of[..., None], path), -1)
        t.route = torch.where(again[..., None], route, t.route)
        t.route_head = torch.where(again, torch.zeros_like(t.route_head), t.route_head)
        t.route_lane = torch.where(again, t.lane, t.route_lane)

    def _route_ahead(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(route, head)``: each vehicle's route from its current lane's road on (``World``'s ``_route_ahead``),
        ``[E, N, R]`` and ``[E, N]``; no route (all -1) where there is none or the vehicle is off it."""
        t = self.traffic
        R = t.route.shape[-1]
        if not R:
            return t.route, t.route_head
        road_of = take_lanes(self.road.edge, t.lane)
        position = torch.arange(R, device=self.device)
        match = (t.route == road_of[..., None]) & (position >= t.route_head[..., None]) & (road_of[..., None] >= 0)
        head = torch.where(match.any(-1), match.to(torch.int8).argmax(-1), R)
        return t.route, head

    def route_lanes(self, count: int) -> torch.Tensor:
        """``[E, N, count]`` the lane slots each vehicle drives on from its current lane, as ``World.route_lanes``:
        at each lane's end :func:`forsim.sim.traffic.next_on_route` along its route from its current road on, and
        without one (or past its end) the Scene's successor (no U-turns); -1 once no lane follows."""
        route, head = self._route_ahead()
        lanes = [self.traffic.lane]
        for _ in range(count - 1):
            current = lanes[-1]
            if route.shape[-1]:
                on_route = route_entry(route, head) >= 0
                nxt, head = next_on_route(self.road, route, head, current)
                # World.route_lanes drops a U-turn wherever it comes from (next_lane's fallback past a route's end)
                u_turn = (nxt == take_lanes(self.road.successor, current)) \
                    & take_lanes(self.road.successor_turns_back, current)
                nxt = torch.where(on_route, torch.where(u_turn, -1, nxt), take_lanes(self.scene_successor, current))
            else:
                nxt = take_lanes(self.scene_successor, current)
            lanes.append(torch.where(current >= 0, nxt, -1))
        return torch.stack(lanes, -1)

    def route_paths(self, horizon: float, step: float, min_speed: float = 0.0, lanes: int = 12) -> torch.Tensor:
        """``[E, N, K, 2]`` where each vehicle would be at times ``0, step, ..., horizon`` [s] (``K = horizon / step +
        1``) at its current speed (at least ``min_speed`` [m/s]) along its lane centres, as ``World.route_paths``:
        its route, then highway-env's ``next_lane`` (U-turns included); past the last of ``lanes`` lanes, or where
        none follows, on along the last lane's geometry."""
        t, road = self.traffic, self.road
        route, head = self._route_ahead()
        current, seq = t.lane, [t.lane]
        for _ in range(lanes - 1):
            if route.shape[-1]:
                nxt, head = next_on_route(road, route, head, current)
            else:
                nxt = take_lanes(road.successor, current)
            current = torch.where(nxt >= 0, nxt, -1)
            seq.append(current)
        seq = torch.stack(seq, -1)  # [E, N, lanes], -1 once none follows
        E, N, _ = seq.shape
        length = torch.where(seq >= 0, road.length.gather(1, seq.clamp(min=0).reshape(E, -1)).reshape(seq.shape), 0.0)
        lon, _ = lane_frame(road, t.xy)
        start = -lon.gather(2, t.lane[..., None])[..., 0]  # the path's arc length where the current lane begins
        begins = start[..., None] + torch.cat((torch.zeros_like(length[..., :1]), length.cumsum(-1)[..., :-1]), -1)
        times = step * torch.arange(round(horizon / step) + 1, device=self.device, dtype=t.speed.dtype)
        s = t.speed.clamp(min=min_speed)[..., None] * times  # [E, N, K]
        real = seq >= 0
        # a lane k is entered when s passed the end of lane k - 1 (strictly), as the while loop's test
        beyond = s[..., None] - begins[..., None, :-1] - length[..., None, :-1] > 0  # [E, N, K, lanes - 1]
        passed = torch.cat((torch.ones_like(beyond[..., :1]), beyond), -1) & real[..., None, :]
        index = (passed.to(torch.int64).cumprod(-1).sum(-1) - 1).clamp(min=0)  # [E, N, K]
        lane = seq.gather(2, index)
        local = s - begins.gather(2, index)
        xy = road.position(lane.reshape(E, -1), local.reshape(E, -1))
        return xy.reshape(E, N, -1, 2)

    # --- export ---------------------------------------------------------------------------------------

    def rows(self) -> torch.Tensor:
        """``[E, N, F]`` float32: every vehicle's current ``AgentFeature`` row (``World.state``'s rows)."""
        t = self.traffic
        return torch.stack((t.x, t.y, t.yaw, t.speed, torch.full_like(t.x, VEHICLE_LENGTH),
                            torch.full_like(t.x, VEHICLE_WIDTH), t.acc, t.steer), -1).float()

    def _record(self, envs: torch.Tensor | None = None) -> None:
        """Write the current frame of worlds ``envs`` (default all) into the history ring buffer."""
        t = self.traffic
        rows = self.rows()
        envs = torch.arange(self.E, device=self.device) if envs is None else envs
        slot = self.frame[envs] % self.history
        self._hist[slot, envs] = rows[envs]
        self._hist_valid[slot, envs] = t.alive[envs]

    def scene(self, cbv: torch.Tensor | None = None) -> Scene:
        """The current state of every world as a ``Scene`` with batch ``[E]``, as ``World.scene``.

        Args:
            cbv: ``[E, n]`` vehicle slots held by the CBV slots (-1: empty), or None.
        """
        E, N, Na, H = self.E, self.capacity, self.max_agents, self.history
        dev = self.device
        t = self.traffic
        xy = t.xy
        dist = (xy - xy[:, :1]).norm(dim=-1)  # [E, N]
        cbv_slot_of = torch.full((E, N + 1), -1, dtype=torch.int64, device=dev)  # last column: empty slots
        if cbv is not None:
            n_cbv = cbv.shape[1]
            cols = torch.where(cbv >= 0, cbv, N)
            cbv_slot_of.scatter_(1, cols, torch.arange(n_cbv, device=dev).expand(E, -1))
        cbv_slot_of = cbv_slot_of[:, :N]
        is_cbv = (cbv_slot_of >= 0) & t.alive
        inf = torch.full_like(dist, math.inf)
        priority = torch.where(is_cbv, -1.0, dist.to(torch.float64))
        priority[:, 0] = -2.0
        priority = torch.where(t.alive, priority, inf.to(torch.float64))
        chosen = torch.sort(priority, dim=1, stable=True).indices[:, :Na]  # [E, Na] (or fewer if N < Na)
        order = torch.where(chosen == 0, -1.0, dist.gather(1, chosen).to(torch.float64))
        order = torch.where(t.alive.gather(1, chosen), order, math.inf)
        chosen = chosen.gather(1, torch.sort(order, dim=1, stable=True).indices)
        present = t.alive.gather(1, chosen)
        k = chosen.shape[1]

        frames = (self.frame[:, None] % H + 1 + torch.arange(H, device=dev)) % H  # [E, H] oldest first
        e = torch.arange(E, device=dev)
        agents = torch.zeros(E, Na, H, N_AGENT_FEATURES, device=dev)
        valid = torch.zeros(E, Na, H, dtype=torch.bool, device=dev)
        hist = self._hist[frames[:, None, :], e[:, None, None], chosen[:, :, None]]  # [E, k, H, F]
        hist_valid = self._hist_valid[frames[:, None, :], e[:, None, None], chosen[:, :, None]] & present[..., None]
        agents[:, :k] = hist * hist_valid[..., None]
        valid[:, :k] = hist_valid
        role = torch.full((E, Na), ROLE_PAD, dtype=torch.int64, device=dev)
        role[:, :k] = torch.where(present, torch.where(is_cbv.gather(1, chosen), ROLE_CBV, ROLE_BACKGROUND), ROLE_PAD)
        role[:, 0] = ROLE_AV
        cbv_slot = torch.full((E, Na), -1, dtype=torch.int64, device=dev)
        cbv_slot[:, :k] = torch.where(present, cbv_slot_of.gather(1, chosen), -1)
        agent_id = torch.full((E, Na), -1, dtype=torch.int64, device=dev)
        agent_id[:, :k] = torch.where(present, chosen, -1)
        lanes, remap = crop_lanes(self.road, xy[:, 0], self.scene_successor, self.scene_branches, self.spacing,
                                  self.crop_back, self.points, self.max_lanes, self.pad_points)
        route = torch.full((E, Na, ROUTE_LANES), -1, dtype=torch.int64, device=dev)
        ahead = self.route_lanes(ROUTE_LANES).gather(1, chosen[..., None].expand(-1, -1, ROUTE_LANES))  # [E, k, R]
        mapped = remap.gather(1, torch.where(ahead >= 0, ahead, remap.shape[1] - 1).reshape(E, -1)).reshape(ahead.shape)
        route[:, :k] = torch.where(present[..., None], mapped, -1)
        return Scene(agents=agents, agent_valid=valid, role=role, cbv_slot=cbv_slot, agent_id=agent_id,
                     time=self.time.float(), agent_route=route, batch_size=[E], **lanes)


def import_vehicles(torch_world: TorchWorld, env: int, vehicles: Sequence, keys: Sequence[tuple],
                    ids: Sequence[int] | None = None) -> None:
    """Copy highway-env vehicles (``IDMVehicle``s on a covered road) into world ``env`` of
    ``torch_world``: kinematics, lanes and targets (``keys``: the highway-env lane index of each lane slot),
    target speed, timer, crash state, pending impact and IDM/MOBIL constants; vehicle ``k`` goes to slot
    ``ids[k]`` (default ``k``), every other slot is emptied. For parity tests."""
    index = {tuple(k): j for j, k in enumerate(keys)}
    t = torch_world.traffic
    t.alive[env] = False
    torch_world.order[env] = torch.arange(torch_world.capacity, dtype=torch_world.order.dtype)
    torch_world.next_slot[env] = max((k if ids is None else int(ids[k])) for k in range(len(vehicles))) + 1 \
        if len(vehicles) else 0
    for k, v in enumerate(vehicles):
        n = k if ids is None else int(ids[k])
        t.alive[env, n] = True
        for name, value in (("x", v.position[0]), ("y", v.position[1]), ("yaw", v.heading), ("speed", v.speed),
                            ("acc", v.action["acceleration"]), ("steer", v.action["steering"]),
                            ("target_speed", v.target_speed), ("timer", getattr(v, "timer", 0.0)),
                            ("delta", v.DELTA), ("comfort_acc_max", v.COMFORT_ACC_MAX),
                            ("comfort_acc_min", v.COMFORT_ACC_MIN), ("distance_wanted", v.DISTANCE_WANTED),
                            ("time_wanted", v.TIME_WANTED), ("politeness", v.POLITENESS),
                            ("min_acc_gain", v.LANE_CHANGE_MIN_ACC_GAIN)):
            getattr(t, name)[env, n] = float(value)
        t.lane[env, n] = index[tuple(v.lane_index)]
        t.target_lane[env, n] = index[tuple(v.target_lane_index)]
        t.crashed[env, n] = bool(v.crashed)
        if torch_world.route_length:
            _import_route(torch_world, env, n, getattr(v, "route", None) or [])
        t.has_impact[env, n] = v.impact is not None
        t.impact[env, n] = torch.as_tensor(v.impact if v.impact is not None else (0.0, 0.0), dtype=t.impact.dtype,
                                           device=t.impact.device)
    torch_world.overridden[env] = False


def _import_route(torch_world: TorchWorld, env: int, n: int, route: Sequence[tuple]) -> None:
    """A highway-env ``vehicle.route`` (what is left of it: ``route[0]`` is the head) as vehicle ``n``'s route."""
    t = torch_world.traffic
    kind = torch_world.kinds[int(torch_world.kind[env])]
    routes = routing(kind.name, torch_world._configs[env] or kind.config)
    t.route[env, n] = -1
    t.route[env, n, :len(route)] = torch.as_tensor([routes.edge_index[tuple(r[:2])] for r in route], dtype=torch.int64)
    t.route_head[env, n] = 0
    t.route_lane[env, n] = routes.lane_index[tuple(route[0])] if route and route[0][2] is not None else -1
    torch_world.destination[env, n] = routes.node_index[route[-1][1]] if route else -1


def import_highway_env(world, torch_world: TorchWorld, env: int = 0) -> None:
    """Copy the current state of a highway-env ``World`` (``forsim.envs.world``) into world ``env`` of
    ``torch_world`` (:func:`import_vehicles`, slot = the vehicle's id), with its frame count and history."""
    import_vehicles(torch_world, env, world.vehicles, world._map.keys, ids=[world._id(v) for v in world.vehicles])
    torch_world.next_slot[env] = world._next_id
    torch_world.frame[env] = world.frame
    n = min(world._hist.shape[1], torch_world.capacity)
    torch_world._hist[:, env] = 0.0
    torch_world._hist_valid[:, env] = False
    torch_world._hist[:, env, :n] = torch.from_numpy(world._hist[:, :n])
    torch_world._hist_valid[:, env, :n] = torch.from_numpy(world._hist_valid[:, :n])
