"""highway-env's ``CircularLane`` in the batched road (forsim.sim.road) against highway-env itself, on the roundabout
(``RoundaboutGenericEnv._make_road``: a two-lane ring of arcs, sine entries and exits, straight access roads) and
the intersection (``IntersectionEnv._make_road``: straight approaches and exits, circular turns, one lane a road):
every lane's local coordinates, positions and headings, the closest lane with heading, ``on_lane``,
``after_end``, ``is_reachable_from``, the arc-length table (the Scene's lane points), the successors and the routing
table (``next_lane`` with a route), and one road of several networks padded into a batch.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from highway_env.road.lane import CircularLane, PolyLaneFixedWidth, StraightLane
from highway_env.road.road import RoadNetwork

from forsim.envs.world import World
from forsim.sim.road import (
    after_end,
    arc_length_at,
    centre_points,
    closest_lane,
    lane_distance,
    lane_frame,
    network_arrays,
    on_lane,
    reachable,
    road_from_arrays,
)
from tests.conftest import compose_cfg

NETWORKS = ("roundabout", "intersection")
AREA = {"roundabout": 70.0, "intersection": 40.0}  # [m] half-side of the square of random points about (0, 0)
POINTS_PER_LANE = 25  # random points around each lane
LON_MARGIN, LAT_MARGIN = 10.0, 8.0  # [m] the points lie this far past a lane's ends / to its sides
ATOL_M, ATOL_RAD = 1e-9, 1e-12


@functools.cache
def _world(env: str) -> World:
    return World(compose_cfg(f"env={env}").env, seed=0)


@functools.cache
def _setup(env: str):
    network = _world(env).road.network
    arrays = network_arrays(network)
    return network, arrays["keys"], [network.get_lane(k) for k in arrays["keys"]], arrays


def _road(env: str):
    return road_from_arrays([_setup(env)[3]])


def _around(lanes, rng: np.random.Generator) -> np.ndarray:
    """``[len(lanes) POINTS_PER_LANE, 2]`` world points near every lane (within its margins, past its ends too)."""
    out = []
    for lane in lanes:
        lon = rng.uniform(-LON_MARGIN, lane.length + LON_MARGIN, POINTS_PER_LANE)
        lat = rng.uniform(-LAT_MARGIN, LAT_MARGIN, POINTS_PER_LANE)
        out += [lane.position(float(u), float(v)) for u, v in zip(lon, lat, strict=True)]
    return np.array(out)


@pytest.mark.parametrize("env", NETWORKS)
def test_circular_lanes_are_read_with_their_frame(env):
    """``network_arrays`` reads each ``CircularLane``'s centre, radius, start phase and direction; its ``start`` /
    ``direction`` are the start point and tangent; the other lanes keep the padding values; the edges name their
    roads and nodes."""
    network, keys, lanes, arrays = _setup(env)
    road = _road(env)
    assert road.circular_any and road.curved == (env == "roundabout")
    circles = [j for j, lane in enumerate(lanes) if type(lane) is CircularLane]
    assert len(circles) == (16 if env == "roundabout" else 8)
    for j, lane in enumerate(lanes):
        assert bool(road.circular[0, j]) == (j in circles)
        assert road.length[0, j].item() == pytest.approx(lane.length, abs=1e-12)
        if j in circles:
            assert road.center[0, j].tolist() == list(lane.center)
            assert (road.radius[0, j].item(), road.start_phase[0, j].item(), road.turn[0, j].item()) == \
                (lane.radius, lane.start_phase, lane.direction)
            np.testing.assert_allclose(road.start[0, j].numpy(), lane.position(0.0, 0.0), atol=ATOL_M)
            assert np.cos(road.heading[0, j].item() - lane.heading_at(0.0)) == pytest.approx(1.0, abs=1e-15)
        else:
            assert (road.radius[0, j].item(), road.turn[0, j].item(), road.start_phase[0, j].item()) == (1.0, 1.0, 0.0)
    nodes, edges = arrays["nodes"], arrays["edges"]
    assert edges == list(dict.fromkeys(k[:2] for k in keys))
    for e, (f, t) in enumerate(edges):
        assert (nodes[arrays["edge_from"][e]], nodes[arrays["edge_to"][e]]) == (f, t)
        lane0, count = arrays["edge_lane0"][e], arrays["edge_lanes"][e]
        assert [keys[lane0 + i] for i in range(count)] == [(f, t, i) for i in range(len(network.graph[f][t]))]
        assert all(arrays["edge"][lane0 + i] == e for i in range(count))


@pytest.mark.parametrize("env", NETWORKS)
def test_lane_frame_and_lane_tests_are_highway_envs(env):
    """On random points around every lane, every lane's ``lane_frame`` is its ``local_coordinates`` (the circles'
    ``wrap_to_pi`` about the start phase included), ``lane_distance`` its ``distance``, ``on_lane(margin=1)`` its
    ``on_lane``, ``after_end`` its ``after_end`` and ``reachable`` its ``is_reachable_from``."""
    _, _, lanes, _ = _setup(env)
    road = _road(env)
    points = _around(lanes, np.random.default_rng(1))
    lon, lat = lane_frame(road, torch.as_tensor(points)[None])
    lon, lat = lon[0].numpy(), lat[0].numpy()
    expected = np.array([[lane.local_coordinates(p) for lane in lanes] for p in points])  # [M, La, 2]
    np.testing.assert_allclose(lon, expected[..., 0], rtol=0, atol=ATOL_M)
    np.testing.assert_allclose(lat, expected[..., 1], rtol=0, atol=ATOL_M)
    lon_t, lat_t = torch.as_tensor(lon)[None], torch.as_tensor(lat)[None]
    np.testing.assert_allclose(lane_distance(road, lon_t, lat_t)[0].numpy(),
                               np.array([[lane.distance(p) for lane in lanes] for p in points]), rtol=0, atol=ATOL_M)
    # the boolean tests on highway-env's own coordinates: a point within 1e-9 m of a bound would decide either way
    lon_h, lat_h = torch.as_tensor(expected[..., 0])[None], torch.as_tensor(expected[..., 1])[None]
    got = on_lane(road, lon_h, lat_h, margin=1.0)[0].numpy()
    assert (got == np.array([[lane.on_lane(p, margin=1.0) for lane in lanes] for p in points])).all()
    assert got.any(0).all()  # every lane has points on it
    got = after_end(road, lon_h)[0].numpy()
    assert (got == np.array([[lane.after_end(p) for lane in lanes] for p in points])).all()
    assert got.any(0).all() and not got.all(0).any()
    got = reachable(road, lon_h, lat_h)[0].numpy()
    assert (got == np.array([[lane.is_reachable_from(p) for lane in lanes] for p in points])).all()
    # and on the batched coordinates: no point of this draw lies within 1e-9 m of a bound
    assert (on_lane(road, lon_t, lat_t, margin=1.0) == on_lane(road, lon_h, lat_h, margin=1.0)).all()
    assert (after_end(road, lon_t) == after_end(road, lon_h)).all()


@pytest.mark.parametrize("env", NETWORKS)
def test_position_and_heading_at_are_highway_envs(env):
    """``Road.position(lane, lon, lat)`` and ``Road.heading_at(lane, lon)`` are ``lane.position`` and
    ``lane.heading_at`` on every lane at random ``lon`` (past the ends too) and ``lat``."""
    _, _, lanes, _ = _setup(env)
    road = _road(env)
    rng = np.random.default_rng(2)
    index = np.repeat(np.arange(len(lanes)), 20)
    lon = np.array([rng.uniform(-5.0, lanes[j].length + 5.0) for j in index])
    lat = rng.uniform(-3.0, 3.0, len(index))
    lane_t, lon_t, lat_t = (torch.as_tensor(x)[None] for x in (index, lon, lat))
    np.testing.assert_allclose(road.position(lane_t, lon_t, lat_t)[0].numpy(),
                               np.array([lanes[j].position(u, v) for j, u, v in zip(index, lon, lat, strict=True)]),
                               rtol=0, atol=ATOL_M)
    np.testing.assert_allclose(road.position(lane_t, lon_t)[0].numpy(),
                               np.array([lanes[j].position(u, 0.0) for j, u in zip(index, lon, strict=True)]),
                               rtol=0, atol=ATOL_M)
    np.testing.assert_allclose(road.heading_at(lane_t, lon_t)[0].numpy(),
                               np.array([lanes[j].heading_at(u) for j, u in zip(index, lon, strict=True)]),
                               rtol=0, atol=ATOL_RAD)
    circles = torch.as_tensor([type(lane) is CircularLane for lane in lanes])
    assert (road.offset(lane_t, lon_t)[0][circles[index]] == 0).all()


@pytest.mark.parametrize("env", NETWORKS)
def test_closest_lane_is_get_closest_lane_index(env):
    """``closest_lane`` is ``RoadNetwork.get_closest_lane_index(position, heading)`` on 500 random (position,
    heading) pairs of the junction: half anywhere with any heading, half near a random lane, about its heading."""
    network, keys, lanes, _ = _setup(env)
    road = _road(env)
    rng = np.random.default_rng(3)
    half = AREA[env]
    anywhere = rng.uniform(-half, half, (250, 2))
    near, headings = [], []
    for j in rng.integers(0, len(lanes), 250):
        u = rng.uniform(-3.0, lanes[j].length + 3.0)
        near.append(lanes[j].position(u, rng.uniform(-3.0, 3.0)))
        headings.append(lanes[j].heading_at(u) + rng.normal(0.0, 0.3))
    points = np.concatenate([anywhere, np.array(near)])
    yaw = np.concatenate([rng.uniform(-np.pi, np.pi, 250), headings])
    lon, lat = lane_frame(road, torch.as_tensor(points)[None])
    got = closest_lane(road, lon, lat, torch.as_tensor(yaw)[None])[0].tolist()
    expected = [keys.index(network.get_closest_lane_index(p, h)) for p, h in zip(points, yaw, strict=True)]
    assert got == expected
    circles = {j for j, lane in enumerate(lanes) if type(lane) is CircularLane}
    assert len(circles & set(got)) >= len(circles) // 2  # the circles are chosen, not only the straight lanes


@pytest.mark.parametrize("env", NETWORKS)
def test_arc_length_table_is_the_lanes_centre_line(env):
    """Each lane's arc-length table (2 points on a straight lane, every 0.5 m on a sine or circular one) is
    highway-env's centre line: ``lane.position(lon, 0)`` at even ``lon`` from 0 to ``lane.length``, ``s`` the
    chords' sum; ``arc_length_at`` is that table's ``lon -> s`` (plus the excess beyond the ends) and
    ``centre_points`` its ``s -> (x, y)``, on the centre line. ``World``'s lane map is this road."""
    _, _, lanes, _ = _setup(env)
    road = _road(env)
    mine = _world(env)._map.road
    for name in ("arc_lon", "arc_s", "arc_x", "arc_y", "arc_length", "length", "width", "left", "right", "valid"):
        assert torch.equal(getattr(mine, name), getattr(road, name)), name
    rng = np.random.default_rng(4)
    lon = torch.as_tensor(np.array([rng.uniform(-5.0, lane.length + 5.0) for lane in lanes]))[None]
    s_got = arc_length_at(road, lon)[0].numpy()
    s = torch.as_tensor(np.array([rng.uniform(0.0, float(a), 6) for a in road.arc_length[0]]))[None]
    xy_got = centre_points(road, s)[0].numpy()
    for j, lane in enumerate(lanes):
        n = 2 if type(lane) is StraightLane else int(np.ceil(lane.length / 0.5)) + 1
        grid = np.linspace(0.0, lane.length, n)
        xy = np.array([lane.position(float(u), 0.0) for u in grid])
        chords = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
        np.testing.assert_allclose(road.arc_lon[0, j, :n].numpy(), grid, rtol=0, atol=ATOL_M)
        np.testing.assert_allclose(road.arc_s[0, j, :n].numpy(), chords, rtol=0, atol=ATOL_M)
        np.testing.assert_allclose(road.arc_x[0, j, :n].numpy(), xy[:, 0], rtol=0, atol=ATOL_M)
        np.testing.assert_allclose(road.arc_y[0, j, :n].numpy(), xy[:, 1], rtol=0, atol=ATOL_M)
        assert road.arc_length[0, j].item() == pytest.approx(chords[-1], abs=ATOL_M)
        u = float(lon[0, j])
        inside = min(max(u, 0.0), lane.length)
        assert s_got[j] == pytest.approx(np.interp(inside, grid, chords) + u - inside, abs=ATOL_M)
        # on the centre line, between the table's points: within a chord's sagitta (chord^2 / 8 x the curvature)
        curvature = 1.0 / lane.radius if type(lane) is CircularLane else abs(getattr(lane, "amplitude", 0.0)) \
            * getattr(lane, "pulsation", 0.0) ** 2
        foot = np.array([lane.local_coordinates(p) for p in xy_got[j]])
        np.testing.assert_allclose(foot[:, 1], 0.0, rtol=0, atol=0.5**2 / 8 * curvature + ATOL_M)
        np.testing.assert_allclose(np.interp(foot[:, 0], grid, chords), s[0, j].numpy(), rtol=0, atol=1e-3)
        if type(lane) is CircularLane:  # the chords fall short of the arc by at most ~(0.5 m)^2 / (24 r) a chord
            assert 0.0 < lane.length - chords[-1] < 1e-3 * lane.length


@pytest.mark.parametrize("env", NETWORKS)
def test_successor_and_routing_table_are_next_lane(env):
    """``successor`` is ``next_lane`` without a route from the lane's end (at the intersection's approaches three
    roads tie at distance 0: the first in graph order, the right turn); ``successor_turns_back`` marks where
    ``World``'s lane map drops it; ``next_on_edge[j, k]`` is ``next_lane`` with the route ``[edge k]`` from lane
    ``j``'s end for every edge ``k`` leaving its end node, -1 for every other edge."""
    network, keys, lanes, arrays = _setup(env)
    road = _road(env)
    edges = arrays["edges"]
    branching = 0
    for j, (key, lane) in enumerate(zip(keys, lanes, strict=True)):
        end = lane.position(lane.length, 0.0)
        nxt = network.next_lane(key, route=None, position=end)
        successor = road.successor[0, j].item()
        assert successor == (-1 if nxt == key else keys.index(nxt))
        kept = -1 if road.successor_turns_back[0, j] else successor
        assert _world(env)._map.successor[j] == kept
        leaving = [e for e, (f, _) in enumerate(edges) if f == key[1]]
        branching += len(leaving) > 1
        for e, (f, t) in enumerate(edges):
            expected = keys.index(network.next_lane(key, route=[(f, t, None)], position=end)) if f == key[1] else -1
            assert road.next_on_edge[0, j, e].item() == expected, (key, (f, t))
    assert branching >= 4
    if env == "intersection":
        assert keys[road.successor[0, keys.index(("o0", "ir0", 0))]] == ("ir0", "il3", 0)
        assert int(road.successor_turns_back[0].sum()) == 4  # each exit's U-turn onto the opposite approach
    else:  # a one-lane entry onto the two-lane ring: the ring lane closest to the entry's end, the outer one
        j, e = keys.index(("ses", "se", 0)), edges.index(("se", "ex"))
        assert keys[road.next_on_edge[0, j, e]] == ("se", "ex", 1)
        assert not road.successor_turns_back.any()


def test_a_batch_of_roads_is_padded_and_each_world_keeps_its_geometry():
    """One ``Road`` of the roundabout, the intersection and a straight highway (different lane slots, table
    points, edge slots) is each world's own road padded: the same frames, positions, headings and closest lanes
    on its lanes, padding slots invalid (radius 1, no route); a straight-only road skips the circle terms."""
    straight = network_arrays(RoadNetwork.straight_road_network(3, speed_limit=30))
    assert not road_from_arrays([straight]).circular_any and not road_from_arrays([straight]).curved
    own = [_setup("roundabout")[3], _setup("intersection")[3], straight]
    batch = road_from_arrays(own)
    La = max(len(a["valid"]) for a in own)
    assert batch.batch_size == torch.Size([3]) and batch.valid.shape == (3, La)
    assert batch.next_on_edge.shape == (3, La, max(len(a["edges"]) for a in own))
    assert batch.circular_any and batch.curved
    rng = np.random.default_rng(5)
    points = torch.as_tensor(rng.uniform(-60.0, 60.0, (3, 200, 2)))
    yaw = torch.as_tensor(rng.uniform(-np.pi, np.pi, (3, 200)))
    lon, lat = lane_frame(batch, points)
    lane = closest_lane(batch, lon, lat, yaw)
    u = torch.as_tensor(rng.uniform(-5.0, 30.0, (3, 200)))
    for e, arrays in enumerate(own):
        alone = road_from_arrays([arrays])
        n = len(arrays["valid"])
        lon_e, lat_e = lane_frame(alone, points[e:e + 1])
        np.testing.assert_allclose(lon[e, :, :n].numpy(), lon_e[0].numpy(), rtol=0, atol=ATOL_M)
        np.testing.assert_allclose(lat[e, :, :n].numpy(), lat_e[0].numpy(), rtol=0, atol=ATOL_M)
        assert lane[e].tolist() == closest_lane(alone, lon_e, lat_e, yaw[e:e + 1])[0].tolist()
        slots = torch.as_tensor(rng.integers(0, n, (1, 200)))
        np.testing.assert_allclose(batch[e:e + 1].position(slots, u[e:e + 1], 0.5).numpy(),
                                   alone.position(slots, u[e:e + 1], 0.5).numpy(), rtol=0, atol=ATOL_M)
        np.testing.assert_allclose(batch[e:e + 1].heading_at(slots, u[e:e + 1]).numpy(),
                                   alone.heading_at(slots, u[e:e + 1]).numpy(), rtol=0, atol=ATOL_RAD)
        assert (batch.next_on_edge[e, :n, :len(arrays["edges"])] == alone.next_on_edge[0]).all()
        assert not batch.valid[e, n:].any() and (batch.radius[e, n:] == 1).all()
        assert (batch.next_on_edge[e, n:] == -1).all() and (batch.edge_lanes[e, len(arrays["edges"]):] == 0).all()
    # network_arrays' own padding (lanes, points, edges) is the same as road_from_arrays'
    padded = network_arrays(_setup("intersection")[0], lanes=La, points=batch.arc_s.shape[-1],
                            edges=batch.next_on_edge.shape[-1])
    again = road_from_arrays([padded])
    for name in ("start", "direction", "radius", "turn", "circular", "next_on_edge", "edge_from", "arc_lon",
                 "arc_s", "arc_x", "arc_y", "valid"):
        np.testing.assert_allclose(getattr(again, name)[0].double().numpy(), getattr(batch, name)[1].double().numpy(),
                                   rtol=0, atol=1e-12, err_msg=name)


def test_other_lane_types_are_refused_by_name():
    network = RoadNetwork()
    network.add_lane("a", "b", StraightLane([0.0, 0.0], [10.0, 0.0]))
    network.add_lane("b", "c", PolyLaneFixedWidth([(10.0, 0.0), (20.0, 2.0), (30.0, 0.0)]))
    with pytest.raises(ValueError, match="PolyLaneFixedWidth"):
        network_arrays(network)
