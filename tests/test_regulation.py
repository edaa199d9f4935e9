"""The batched right of way (``forsim.sim.regulation``) against highway-env's ``RegulatedRoad`` on the
intersection (``IntersectionEnv``): the constant-speed predictions along routes, the conflicts of every pair, who
yields and the target speeds after ``enforce_road_rules``, on over a thousand junction states.

The states: highway-env's own intersection (``World``) after some frames, as is, and perturbed (positions moved,
headings turned, speeds and target speeds drawn, yielding flags set), with random vehicles added on random lanes of
the network (anywhere from before a lane's start to past its end) with random routes to random exits
(``plan_route_to``), some with their route's first road already popped (as ``follow_road`` pops it), some with none
left. Each state is one world of a batch, its vehicles in ``road.vehicles`` order between padded slots.

highway-env's ``predict_trajectory_constant_speed`` is memoised per vehicle while a state is checked: it is a pure
function of the vehicle's state, which neither ``is_conflict_possible`` nor ``enforce_road_rules`` changes, and
highway-env otherwise predicts each vehicle once per pair.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import time

import numpy as np
import pytest
import torch
from highway_env import utils
from highway_env.road.regulation import RegulatedRoad
from highway_env.vehicle.controller import ControlledVehicle

from forsim.envs.world import JunctionIDMVehicle, World
from forsim.sim import regulation as reg
from forsim.sim.road import network_arrays, network_keys, road_from_arrays
from forsim.sim.traffic import DEFAULT_DRIVER, DRIVER_FIELDS, Traffic
from tests.conftest import compose_cfg

F64 = torch.float64
SEEDS = range(8)
SNAPSHOTS = range(0, 61, 6)  # frames after the reset at which a state is taken
VARIANTS = 12  # states per snapshot: the first as highway-env has it, the others perturbed
ROUTE = 8  # R: route entries kept per vehicle (a random vehicle's route has up to 5 roads, plus up to 2 popped)
SLOTS = 40  # N: vehicle slots per world
EXITS = ("o0", "o1", "o2", "o3")
ATOL = 1e-9  # [m], [rad]


# --- highway-env's states -------------------------------------------------------------------------------------


@contextlib.contextmanager
def memoised_predictions():
    """``ControlledVehicle.predict_trajectory_constant_speed`` computed once per vehicle object and times."""
    original = ControlledVehicle.predict_trajectory_constant_speed
    memo: dict = {}

    def predict(self, times):
        key = (id(self), tuple(np.asarray(times).tolist()))
        if key not in memo:
            memo[key] = (self, original(self, times))  # the vehicle is kept: its id stays its own
        return memo[key][1]

    ControlledVehicle.predict_trajectory_constant_speed = predict
    try:
        yield
    finally:
        ControlledVehicle.predict_trajectory_constant_speed = original


def _clone(v, road):
    """A copy of highway-env vehicle ``v`` on ``road`` whose state and route can change without touching ``v``."""
    out = copy.copy(v)
    out.road, out.position = road, np.array(v.position, dtype=np.float64)
    out.route = list(v.route) if v.route is not None else None
    return out


def _random_vehicle(road, rng: np.random.Generator, keys):
    """A vehicle on a random lane at a random lon (before its start to past its end), speed 0-12 m/s, routed to a
    random exit; its route sometimes one road on (popped), empty or None."""
    key = keys[rng.integers(len(keys))]
    lane = road.network.get_lane(key)
    v = JunctionIDMVehicle.make_on_lane(road, key, longitudinal=float(rng.uniform(-8.0, lane.length + 6.0)),
                                        speed=float(rng.uniform(0.0, 12.0)))
    v.plan_route_to(EXITS[rng.integers(len(EXITS))])
    draw = rng.uniform()
    if draw < 0.25 and len(v.route) > 1:
        v.route.pop(0)
    elif draw < 0.32:
        v.route = []
    elif draw < 0.37:
        v.route = None
    return v


def _perturb(v, rng: np.random.Generator) -> None:
    """Move, turn and re-speed ``v``, then take its closest lane as highway-env's ``on_state_update`` does."""
    v.position = v.position + rng.normal(0.0, rng.choice([0.05, 0.5, 2.0]), 2)
    v.heading = float(v.heading + rng.normal(0.0, 0.2))
    v.speed = float(rng.uniform(0.0, 12.0))
    v.on_state_update()


def _set_yielding(v, rng: np.random.Generator) -> None:
    v.target_speed = float(rng.uniform(0.0, 12.0))
    v.is_yielding = bool(rng.uniform() < 0.3)
    if v.is_yielding:
        v.yield_timer, v.color = 0, None
    v.crashed = bool(rng.uniform() < 0.05)


def make_state(world: World, rng: np.random.Generator, perturbed: bool, keys) -> RegulatedRoad:
    """A ``RegulatedRoad`` on ``world``'s network holding copies of its vehicles (perturbed: moved, plus random
    vehicles)."""
    road = RegulatedRoad(network=world.road.network, vehicles=[], np_random=np.random.RandomState(0))
    vehicles = [_clone(v, road) for v in world.vehicles]
    if perturbed:
        for v in vehicles:
            if rng.uniform() < 0.7:
                _perturb(v, rng)
            _set_yielding(v, rng)
        for _ in range(rng.integers(0, 10)):
            v = _random_vehicle(road, rng, keys)
            if rng.uniform() < 0.5:
                _perturb(v, rng)
            _set_yielding(v, rng)
            vehicles.insert(int(rng.integers(len(vehicles) + 1)), v)
    road.vehicles = vehicles
    return road


@functools.cache
def states() -> tuple[list[RegulatedRoad], list]:
    cfg = compose_cfg("env=intersection")
    rng = np.random.default_rng(0)
    out, keys = [], None
    for seed in SEEDS:
        world = World(cfg.env, seed=seed)
        keys = network_keys(world.road.network)
        for frame in range(max(SNAPSHOTS) + 1):
            if frame in SNAPSHOTS:
                out += [make_state(world, rng, k > 0, keys) for k in range(VARIANTS)]
            world.step_frame()
    return out, keys


# --- the batched states -------------------------------------------------------------------------------------


def batch_of(roads: list[RegulatedRoad], rng: np.random.Generator):
    """The states as one batched ``Road`` and ``Traffic`` ``[len(roads), SLOTS]``: each state's vehicles in
    ``road.vehicles`` order between padded slots. Returns ``(road, traffic, yielding, slots)``, ``slots[e]``
    the slot of each of state ``e``'s vehicles."""
    network = roads[0].network
    keys = network_keys(network)
    lane_of = {k: j for j, k in enumerate(keys)}
    edges = list(dict.fromkeys(k[:2] for k in keys))
    edge_of = {e: j for j, e in enumerate(edges)}
    E, N, R = len(roads), SLOTS, ROUTE
    f = {name: np.zeros((E, N)) for name in ("x", "y", "yaw", "speed", "target_speed")}
    lane = np.zeros((E, N), np.int64)
    alive, crashed, yielding = (np.zeros((E, N), bool) for _ in range(3))
    route, head, route_lane = np.full((E, N, R), -1, np.int64), np.zeros((E, N), np.int64), np.full((E, N), -1)
    slots = []
    for e, road in enumerate(roads):
        V = len(road.vehicles)
        own = np.sort(rng.choice(N, V, replace=False))
        slots.append(own)
        for n, v in zip(own, road.vehicles, strict=True):
            f["x"][e, n], f["y"][e, n] = v.position
            f["yaw"][e, n], f["speed"][e, n], f["target_speed"][e, n] = v.heading, v.speed, v.target_speed
            lane[e, n], alive[e, n], crashed[e, n] = lane_of[tuple(v.lane_index)], True, v.crashed
            yielding[e, n] = bool(getattr(v, "is_yielding", False))
            entries = [edge_of[tuple(r[:2])] for r in (v.route or [])]
            if v.route and v.route[0][2] is not None:
                route_lane[e, n] = lane_of[tuple(v.route[0])]
                route[e, n, :len(entries)] = entries
            elif entries and rng.uniform() < 0.5:
                popped = int(rng.integers(1, 3))  # roads next_lane already popped: the head is further on
                route[e, n, :popped] = rng.integers(len(edges), size=popped)
                route[e, n, popped:popped + len(entries)] = entries
                head[e, n] = popped
            elif entries:
                route[e, n, :len(entries)] = entries
            elif rng.uniform() < 0.5:  # every road popped: the head is past the last entry
                popped = int(rng.integers(1, 3))
                route[e, n, :popped] = rng.integers(len(edges), size=popped)
                head[e, n] = popped
    zeros = torch.zeros(E, N, dtype=F64)
    traffic = Traffic(
        **{k: torch.as_tensor(v, dtype=F64) for k, v in f.items()}, acc=zeros, steer=zeros,
        lane=torch.as_tensor(lane), target_lane=torch.as_tensor(lane), timer=zeros,
        crashed=torch.as_tensor(crashed), alive=torch.as_tensor(alive), impact=torch.zeros(E, N, 2, dtype=F64),
        has_impact=torch.zeros(E, N, dtype=torch.bool),
        **{k: torch.full((E, N), DEFAULT_DRIVER[k], dtype=F64) for k in DRIVER_FIELDS},
        route=torch.as_tensor(route), route_head=torch.as_tensor(head), route_lane=torch.as_tensor(route_lane),
        batch_size=[E, N])
    road = road_from_arrays([network_arrays(network)] * E, F64)
    return road, traffic, torch.as_tensor(yielding), slots


# --- the tests ------------------------------------------------------------------------------------------------


def test_constants_are_highway_envs():
    assert reg.REGULATION_FREQUENCY == RegulatedRoad.REGULATION_FREQUENCY
    assert reg.YIELD_DURATION == RegulatedRoad.YIELD_DURATION
    assert reg.regulation_period(0.1) == int(1 / 0.1 / RegulatedRoad.REGULATION_FREQUENCY) == 5
    assert reg.prediction_times().numpy().tolist() == np.arange(0.25, 3, 0.25).tolist()


@pytest.mark.slow
def test_lane_priorities_are_highway_envs():
    roads, keys = states()
    network = roads[0].network
    road = road_from_arrays([network_arrays(network)])
    assert road.priority[0].tolist() == [network.get_lane(k).priority for k in keys]
    assert sorted(set(road.priority[0].tolist())) == [0, 1, 2, 3]


def test_box_test_is_rotated_rectangles_intersect():
    """``utils.rotated_rectangles_intersect`` (with its rotation convention) on random box pairs near each other."""
    rng = np.random.default_rng(1)
    Q = 20000
    c1, c2 = rng.uniform(-1, 1, (Q, 2)), rng.uniform(-1, 1, (Q, 2)) * rng.choice([1.0, 4.0, 8.0], (Q, 1))
    h1, h2 = rng.uniform(-4, 4, Q), rng.uniform(-4, 4, Q)
    h2[: Q // 4] = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], Q // 4)  # where the rotation is the box's own
    want = [utils.rotated_rectangles_intersect((c1[q], reg.BOX_LENGTH, reg.BOX_WIDTH, h1[q]),
                                               (c2[q], reg.BOX_LENGTH, reg.BOX_WIDTH, h2[q])) for q in range(Q)]
    t = {k: torch.as_tensor(v, dtype=F64) for k, v in (("c1", c1), ("c2", c2), ("h1", h1), ("h2", h2))}
    got = reg._corners_inside(t["c1"], t["h1"], t["c2"], t["h2"]) | reg._corners_inside(t["c2"], t["h2"], t["c1"],
                                                                                          t["h1"])
    assert got.tolist() == want
    assert 0.1 * Q < sum(want) < 0.9 * Q


@pytest.mark.slow
def test_regulation_is_highway_envs_on_junction_states():
    """On every state: each vehicle's ``predict_trajectory_constant_speed`` (1e-9), each pair's
    ``is_conflict_possible``, the vehicles ``enforce_road_rules`` freezes and every target speed after it; the
    worlds not due are left as they were."""
    start = time.perf_counter()
    roads, _ = states()
    rng = np.random.default_rng(2)
    road, traffic, yielding, slots = batch_of(roads, rng)
    E = len(roads)
    assert E >= 1000
    times = np.arange(reg.STEP, reg.HORIZON, reg.STEP)
    xy, heading = reg.predict_constant_speed(traffic, road, reg.prediction_times())
    conflict = reg.conflicts(traffic, road)
    chosen = reg.yielders(traffic, road, conflict)
    due = torch.as_tensor(rng.uniform(size=E) < 0.8)
    target, now_yielding = reg.enforce_road_rules(traffic, road, yielding, due)
    torch_s = time.perf_counter() - start

    assert torch.equal(conflict, conflict.transpose(1, 2))
    dead = ~traffic.alive
    assert not (conflict & dead[:, :, None]).any() and not chosen[dead].any()
    counts = {"pairs": 0, "conflicts": 0, "yielders": 0, "unfrozen": 0}
    for e, (state, own) in enumerate(zip(roads, slots, strict=True)):
        vehicles = state.vehicles
        with memoised_predictions():
            for v, n in zip(vehicles, own, strict=True):
                positions, headings = v.predict_trajectory_constant_speed(times)
                np.testing.assert_allclose(xy[e, n].numpy(), np.array(positions), rtol=0, atol=ATOL)
                np.testing.assert_allclose(heading[e, n].numpy(), np.array(headings), rtol=0, atol=ATOL)
            for i in range(len(vehicles)):
                for j in range(i + 1, len(vehicles)):
                    want = bool(RegulatedRoad.is_conflict_possible(vehicles[i], vehicles[j]))
                    assert bool(conflict[e, own[i], own[j]]) == want, (e, i, j)
                    counts["pairs"] += 1
                    counts["conflicts"] += want
            after = copy.deepcopy(state)
            after.enforce_road_rules()
        frozen = [bool(getattr(v, "is_yielding", False)) for v in after.vehicles]
        assert chosen[e, own].tolist() == frozen, e
        counts["yielders"] += sum(frozen)
        if bool(due[e]):
            assert now_yielding[e, own].tolist() == frozen, e
            np.testing.assert_array_equal(target[e, own].numpy(), [float(v.target_speed) for v in after.vehicles])
            counts["unfrozen"] += int((yielding[e] & ~now_yielding[e]).sum())
        else:
            assert torch.equal(now_yielding[e], yielding[e]) and torch.equal(target[e], traffic.target_speed[e])
    assert counts["conflicts"] > 1000 and counts["pairs"] - counts["conflicts"] > 1000
    assert counts["yielders"] > 500 and counts["unfrozen"] > 500
    total_s = time.perf_counter() - start
    print(f"\n{E} states, {counts['pairs']} pairs, {counts['conflicts']} in conflict, {counts['yielders']} "
          f"yielders, {counts['unfrozen']} unfrozen; batched torch {torch_s:.2f} s, all {total_s:.1f} s")


@pytest.mark.slow  # states(): 1,000 junction states in highway-env (6 s), which the slow tier builds anyway
def test_enforce_road_rules_on_some_worlds_is_the_full_batch_there():
    """A batch whose worlds are partly due gives, in those worlds, what the all-due batch gives."""
    roads, _ = states()
    road, traffic, yielding, _ = batch_of(roads[:64], np.random.default_rng(3))
    every = torch.ones(64, dtype=torch.bool)
    some = torch.as_tensor(np.random.default_rng(4).uniform(size=64) < 0.5)
    full = reg.enforce_road_rules(traffic, road, yielding, every)
    part = reg.enforce_road_rules(traffic, road, yielding, some)
    for got, want, before in zip(part, full, (traffic.target_speed, yielding), strict=True):
        assert torch.equal(got[some], want[some]) and torch.equal(got[~some], before[~some])
    none = reg.enforce_road_rules(traffic, road, yielding, torch.zeros(64, dtype=torch.bool))
    assert torch.equal(none[0], traffic.target_speed) and torch.equal(none[1], yielding)


@pytest.mark.slow  # states(), as above
@pytest.mark.parametrize("dtype", [torch.float32])
def test_float32_runs(dtype):
    """A float32 world runs the same functions (its verdicts may differ from float64's at the boundaries)."""
    roads, _ = states()
    road, traffic, yielding, _ = batch_of(roads[:16], np.random.default_rng(5))
    road32 = road.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
    traffic32 = traffic.apply(lambda x: x.to(dtype) if x.is_floating_point() else x)
    target, now = reg.enforce_road_rules(traffic32, road32, yielding, torch.ones(16, dtype=torch.bool))
    assert target.dtype == dtype and now.shape == yielding.shape
