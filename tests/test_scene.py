"""Scene geometry against highway-env's own lane semantics, and the World's Scene export."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from highway_env.road.lane import SineLane, StraightLane
from omegaconf import OmegaConf

from forsim.config import compose
from forsim.envs.world import World
from forsim.scene import (
    ROLE_AV,
    ROLE_BACKGROUND,
    ROLE_CBV,
    ROLE_PAD,
    AgentFeature,
    Scene,
    closest_lane,
    lane_coordinates,
    lane_terms,
    on_road,
    polyline_position,
    project_to_polyline,
    valid_lanes_first,
    wrap_to_pi,
)


def env_cfg(name: str = "highway", **scene) -> dict:
    cfg = OmegaConf.to_container(compose([f"env={name}"]).env, resolve=True)
    cfg["scene"].update(scene)
    return cfg


def whole_map(name: str, seed: int = 0) -> World:
    """A world whose Scene holds every lane of the road, uncropped."""
    return World(env_cfg(name, crop_back=700.0, crop_ahead=700.0, max_lanes=12), seed=seed)


# --- polylines --------------------------------------------------------------------------------------


def _sampled(lane, s: np.ndarray) -> torch.Tensor:
    return torch.tensor(np.stack([lane.position(float(u), 0.0) for u in s]), dtype=torch.float64)


def test_projection_matches_straight_lane_local_coordinates():
    rng = np.random.default_rng(0)
    for _ in range(5):
        start = rng.uniform(-50, 50, 2)
        angle = rng.uniform(-np.pi, np.pi)
        lane = StraightLane(start, start + rng.uniform(20, 80) * np.array([np.cos(angle), np.sin(angle)]))
        s_grid = np.linspace(0.0, lane.length, 15)
        line = _sampled(lane, s_grid)
        valid = torch.ones(15, dtype=torch.bool)
        valid[:3] = False  # a masked head and tail: s is measured from the first valid point
        valid[-2:] = False
        pts = rng.uniform(-120, 120, (400, 2)) + start
        s, d, heading = project_to_polyline(torch.tensor(pts), line, valid)
        ref = np.array([lane.local_coordinates(p) for p in pts])
        np.testing.assert_allclose(s.numpy() + s_grid[3], ref[:, 0], atol=1e-9)  # extrapolated both ways
        np.testing.assert_allclose(d.numpy(), ref[:, 1], atol=1e-9)
        np.testing.assert_allclose(np.cos(heading.numpy() - lane.heading), 1.0, atol=1e-12)
        xy, h2 = polyline_position(line, valid, s)
        foot = np.array([lane.position(u, 0.0) for u in ref[:, 0]])
        np.testing.assert_allclose(xy.numpy(), foot, atol=1e-9)
        np.testing.assert_allclose(h2.numpy(), heading.numpy(), atol=1e-12)


def test_projection_on_a_curve_finds_the_nearest_point_and_inverts():
    # A quarter circle of radius 10 around the origin, counter-clockwise from (10, 0).
    phi = torch.linspace(0, torch.pi / 2, 200, dtype=torch.float64)
    line = 10 * torch.stack([phi.cos(), phi.sin()], -1)
    valid = torch.ones(200, dtype=torch.bool)
    r = torch.tensor([7.0, 10.0, 13.0], dtype=torch.float64)
    ang = torch.tensor([0.3, 0.8, 1.2], dtype=torch.float64)
    pts = r[:, None] * torch.stack([ang.cos(), ang.sin()], -1)
    s, d, heading = project_to_polyline(pts, line, valid)
    # Arc length, up to the polyline's discretisation: |d| * (half a segment's turn) off the circle's radial.
    tol = 3 * (torch.pi / 2 / 199) / 2 + 1e-4
    torch.testing.assert_close(s, 10 * ang, atol=tol, rtol=0)
    torch.testing.assert_close(d, 10 - r, atol=2e-3, rtol=0)  # inside of a left turn: d > 0
    torch.testing.assert_close(heading, ang + torch.pi / 2, atol=1e-2, rtol=0)
    xy, _ = polyline_position(line, valid, s)
    torch.testing.assert_close(xy, 10 * torch.stack([ang.cos(), ang.sin()], -1), atol=tol, rtol=0)
    # Fewer than two valid points: no lane.
    few = torch.zeros(200, dtype=torch.bool)
    few[5] = True
    assert torch.isinf(project_to_polyline(pts, line, few)[1]).all()


def test_projection_broadcasts_leading_dims():
    g = torch.Generator().manual_seed(0)
    lanes = torch.cumsum(torch.rand(2, 3, 6, 2, generator=g), dim=-2)  # [B, L, P, 2]
    valid = torch.ones(2, 3, 6, dtype=torch.bool)
    valid[1, 2, :2] = False
    pts = torch.rand(2, 4, 2, generator=g) * 3  # [B, Q, 2]
    s, d, h = project_to_polyline(pts[:, :, None, :], lanes[:, None], valid[:, None])
    assert s.shape == (2, 4, 3)
    for b in range(2):
        for q in range(4):
            for lane in range(3):
                ref = project_to_polyline(pts[b, q], lanes[b, lane], valid[b, lane])
                torch.testing.assert_close((s[b, q, lane], d[b, q, lane], h[b, q, lane]), ref)
    s0 = torch.rand(2, 3, generator=g)
    s2, _, _ = lane_coordinates(lanes, valid, s0, pts)
    torch.testing.assert_close(s2, s + s0[:, None, :])
    xy, _ = polyline_position(lanes[:, None], valid[:, None], s)  # [B, Q, L] queries -> [B, Q, L, 2]
    assert xy.shape == (2, 4, 3, 2)


# --- lanes of a highway-env road ----------------------------------------------------------------------


def _reference(world: World, xy: np.ndarray, yaw: np.ndarray):
    """highway-env's closest lane (with heading) and on_road per point, and each decision's margin."""
    net = world.road.network
    lanes = net.lanes_dict()
    keys, on, margin = [], [], []
    for n, (p, h) in enumerate(zip(xy, yaw, strict=True)):
        dist = {k: lane.distance_with_heading(p, h) for k, lane in lanes.items()}
        order = sorted(dist, key=dist.get)  # stable, in graph order: [0] is get_closest_lane_index's argmin
        key = order[0]
        if n < 100:  # the same rule as highway-env's own call (which recomputes every distance: 2x the cost)
            assert key == net.get_closest_lane_index(p, h)
        lane = lanes[key]
        s, d = lane.local_coordinates(p)
        keys.append(key)
        on.append(lane.on_lane(p))
        on_margin = min(abs(abs(d) - lane.width / 2), abs(s + 5), abs(s - lane.length - 5))
        margin.append(min(dist[order[1]] - dist[order[0]], on_margin))
    return keys, np.array(on), np.array(margin)


def _points(rng, n, x_range, y_range, near_x=()):
    """Random points, a third of them within 6 m of the given lane-end abscissae."""
    x = rng.uniform(*x_range, n)
    if near_x:
        k = n // 3
        x[:k] = rng.choice(np.array(near_x), k) + rng.uniform(-6, 6, k)
    return np.stack([x, rng.uniform(*y_range, n)], 1), rng.uniform(-np.pi, np.pi, n) * rng.uniform(0, 1, n)


def _ours(scene: Scene, xy, yaw):
    X = torch.tensor(xy, dtype=torch.float32)
    Y = torch.tensor(yaw, dtype=torch.float32)
    return scene.closest_lane(X, Y).numpy(), scene.on_road(X, Y).numpy()


def test_highway_closest_lane_and_on_road_match_highway_env():
    world = World(env_cfg("highway"), seed=0)
    scene = world.scene()
    av_x = float(world.av.position[0])
    rng = np.random.default_rng(1)
    # Points in the AV's crop window and around the road's start and end (kept by extrapolation).
    xy, yaw = _points(rng, 3000, (av_x - 80, av_x + 200), (-5.0, 17.0), near_x=(0.0, 10000.0))
    keys, ref_on, margin = _reference(world, xy, yaw)
    idx, on = _ours(scene, xy, yaw)
    clear = margin > 1e-3  # float32 Scene vs float64 highway-env: skip exact ties
    assert clear.mean() > 0.98
    ours = [world.scene_lanes[i] for i in idx]
    assert [k for k, c in zip(keys, clear, strict=True) if c] == [k for k, c in zip(ours, clear, strict=True) if c]
    assert (on[clear] == ref_on[clear]).all()
    assert 0.2 < ref_on.mean() < 0.9  # the sample covers both answers


@pytest.mark.slow
def test_merge_closest_lane_and_on_road_match_highway_env():
    world = whole_map("merge")
    scene = world.scene()
    assert len(world.scene_lanes) == 9  # a-b x2, b-c x3 (the last is the ramp's parallel part), c-d x2, j-k, k-b
    rng = np.random.default_rng(2)
    ends = (0.0, 150.0, 230.0, 310.0, 460.0)
    xy, yaw = _points(rng, 4000, (-10.0, 470.0), (-5.0, 19.0), near_x=ends)
    yaw = yaw * 0.3
    keys, ref_on, margin = _reference(world, xy, yaw)
    idx, on = _ours(scene, xy, yaw)
    ours = [world.scene_lanes[i] for i in idx]
    ramp = ("k", "b", 0)
    clear = margin > 1e-3
    lane_bad = np.array([a != b for a, b in zip(keys, ours, strict=True)]) & clear
    on_bad = (on != ref_on) & clear
    # Straight lanes agree exactly. The sine ramp is a polyline here: highway-env measures its lateral
    # offset across the chord, not the curve, so answers may differ only within ~1 % of its half width.
    for bad in np.flatnonzero(lane_bad | on_bad):
        assert ramp in (keys[bad], ours[bad]), (xy[bad], keys[bad], ours[bad])
        assert margin[bad] < 0.05
    assert (lane_bad | on_bad).sum() <= 0.005 * len(xy)
    assert sum(k == ramp for k in keys) > 100  # the ramp is well covered


@pytest.mark.slow
def test_merge_lane_coordinates_on_straight_and_sine_lanes():
    world = whole_map("merge")
    scene = world.scene()
    lanes = world.road.network.lanes_dict()
    rng = np.random.default_rng(3)
    for j, key in enumerate(world.scene_lanes):
        lane = lanes[key]
        lon = rng.uniform(-8, lane.length + 8, 300)
        lat = rng.uniform(-3, 3, 300)
        pts = np.stack([lane.position(u, v) for u, v in zip(lon, lat, strict=True)])
        s, d, heading = (x[:, j].double().numpy() for x in scene.lane_coordinates(torch.tensor(pts).float()))
        if isinstance(lane, SineLane):
            # Our s is the arc length (80.32 m over the 80 m chord) and d is measured along the normal.
            inside = (lon > 1) & (lon < lane.length - 1)
            np.testing.assert_allclose(d[inside], lat[inside], atol=0.02 + 0.01 * np.abs(lat[inside]).max())
            foot, _ = polyline_position(
                scene.lanes[j].double(), scene.lane_point_valid[j], torch.tensor(s) - float(scene.lane_s0[j])
            )
            foot_lat = np.array([lane.local_coordinates(p)[1] for p in foot.numpy()])
            # The projection's foot is on the centre line, up to the 2 m chords' sagitta (2.5 mm).
            assert np.abs(foot_lat[inside]).max() < 4e-3
            assert float(scene.lane_length[j]) == pytest.approx(80.32, abs=0.01)
            assert np.all(np.diff(s[np.argsort(lon)]) > -0.5)  # s grows along the lane
        else:
            np.testing.assert_allclose(s, lon, atol=2e-3)
            np.testing.assert_allclose(d, lat, atol=2e-3)
            np.testing.assert_allclose(np.cos(heading - lane.heading), 1.0, atol=1e-6)


def test_lane_topology_of_the_merge_road():
    world = whole_map("merge")
    scene = world.scene()
    names = world.scene_lanes
    idx = {k: j for j, k in enumerate(names)}

    def name(i):
        return None if i < 0 else names[i]

    succ = {k: name(int(scene.lane_successor[j])) for k, j in idx.items()}
    left = {k: name(int(scene.lane_left[j])) for k, j in idx.items()}
    right = {k: name(int(scene.lane_right[j])) for k, j in idx.items()}
    assert succ[("a", "b", 0)] == ("b", "c", 0) and succ[("a", "b", 1)] == ("b", "c", 1)
    assert succ[("j", "k", 0)] == ("k", "b", 0) and succ[("k", "b", 0)] == ("b", "c", 2)
    # The ramp's parallel lane ends beside c-d's lane 1: highway-env's next_lane takes a vehicle there.
    assert succ[("b", "c", 1)] == ("c", "d", 1) and succ[("b", "c", 2)] == ("c", "d", 1)
    assert succ[("c", "d", 0)] is None
    # highway-env's LANE_LEFT is index - 1 (smaller y on these eastbound roads, d < 0).
    assert left[("b", "c", 2)] == ("b", "c", 1) and right[("b", "c", 1)] == ("b", "c", 2)
    assert left[("a", "b", 0)] is None and right[("a", "b", 1)] is None and left[("k", "b", 0)] is None
    middle = scene.lanes[idx[("b", "c", 1)]][scene.lane_point_valid[idx[("b", "c", 1)]]].mean(0)
    _, d, _ = scene.lane_coordinates(middle[None])
    assert d[0, idx[("b", "c", 2)]] < 0 < d[0, idx[("b", "c", 0)]]
    lanes = world.road.network.lanes_dict()
    assert float(scene.lane_speed_limit[idx[("a", "b", 0)]]) == lanes[("a", "b", 0)].speed_limit
    assert float(scene.lane_width[idx[("k", "b", 0)]]) == lanes[("k", "b", 0)].width


# --- export ------------------------------------------------------------------------------------------


def test_export_shapes_masks_and_lane_points():
    cfg = env_cfg("highway")
    world = World(cfg, seed=4)
    sc = cfg["scene"]
    N, H, L = sc["max_agents"], sc["history"], sc["max_lanes"]
    P = round((sc["crop_back"] + sc["crop_ahead"]) / sc["lane_spacing"]) + 1
    scene = world.scene()
    assert scene.batch_size == torch.Size([])
    assert scene.agents.shape == (N, H, 8) and scene.agents.dtype == torch.float32
    assert scene.lanes.shape == (L, P, 2) and scene.lane_point_valid.shape == (L, P)
    n = len(world.vehicles)
    assert scene.role[0] == ROLE_AV and scene.agent_id[0] == 0
    assert (scene.role[1:n] == ROLE_BACKGROUND).all() and (scene.role[n:] == ROLE_PAD).all()
    assert (scene.agent_id[n:] == -1).all() and not scene.agent_valid[n:].any()
    assert scene.agent_valid[:n, -1].all() and not scene.agent_valid[:, :-1].any()  # only the reset frame
    dist = (scene.current[:n, :2] - scene.current[0, :2]).norm(dim=-1)
    assert (dist.diff() >= 0).all()  # nearest first
    for _ in range(H + 2):
        world.step_frame()
    scene = world.scene()
    assert scene.agent_valid[:n].all()
    assert scene.time == pytest.approx((H + 2) * world.dt)
    # History: consecutive frames of the bicycle, ACC being the command that led to each frame.
    speed = scene.agents[:n, :, AgentFeature.SPEED]
    torch.testing.assert_close(speed.diff(dim=1), scene.agents[:n, 1:, AgentFeature.ACC] * world.dt, atol=1e-4, rtol=0)
    av = world.av
    torch.testing.assert_close(
        scene.current[0, :4], torch.tensor([*av.position, av.heading, av.speed], dtype=torch.float32)
    )
    # Lanes: contiguous valid run, points on highway-env's centre line at lane_spacing, s0 consistent.
    lanes = world.road.network.lanes_dict()
    assert scene.lane_valid.sum() == len(world.scene_lanes) == 4
    for j, key in enumerate(world.scene_lanes):
        mask = scene.lane_point_valid[j]
        first, count = int(mask.int().argmax()), int(mask.sum())
        assert mask[first : first + count].all() and count >= 2
        pts = scene.lanes[j, mask].double().numpy()
        coords = np.array([lanes[key].local_coordinates(p) for p in pts])
        np.testing.assert_allclose(coords[:, 1], 0.0, atol=1e-3)
        np.testing.assert_allclose(np.diff(coords[:, 0]), sc["lane_spacing"], atol=1e-3)
        assert coords[0, 0] == pytest.approx(float(scene.lane_s0[j]), abs=1e-2)
        s_av, _ = lanes[key].local_coordinates(av.position)
        assert coords[0, 0] == pytest.approx(max(s_av - sc["crop_back"], 0.0), abs=1e-2)
    assert (scene.lane_length[scene.lane_valid] == 10000.0).all()
    assert not scene.lane_point_valid[~scene.lane_valid].any()


def test_merge_crop_keeps_lane_ends_and_nearest_lanes():
    world = World(env_cfg("merge", max_lanes=3), seed=0)
    scene = world.scene()
    assert world.scene_lanes == [("a", "b", 1), ("a", "b", 0), ("j", "k", 0)]  # the AV is on (a, b, 1)
    j = 2
    mask = scene.lane_point_valid[j]
    pts = scene.lanes[j, mask]
    torch.testing.assert_close(pts[0], torch.tensor([0.0, 14.5]))  # the ramp's exact start and end
    torch.testing.assert_close(pts[-1], torch.tensor([150.0, 14.5]))
    assert float(scene.lane_s0[j]) == 0.0
    # Cropping does not change the answers: same as on the whole map, for points near the AV.
    full = whole_map("merge").scene()
    rng = np.random.default_rng(5)
    xy = torch.tensor(np.stack([rng.uniform(-5, 140, 500), rng.uniform(-3, 7, 500)], 1), dtype=torch.float32)
    assert (scene.on_road(xy) == full.on_road(xy)).all()


def test_roundabout_crop_is_highway_envs_lanes_around_the_av():
    """The crop on the ring's arcs, against highway-env's own lanes (not the batched world's): the kept lanes are the
    nearest by ``lane.distance`` (those nearer left out have no two points in the window), each lane's points lie on
    its centre line ``lane_spacing`` apart from ``max(s_av - crop_back, 0)`` on, its exact ends kept, and its
    successor is ``next_lane``'s."""
    from forsim.scene import LANE_RANK_DECIMALS

    cfg = env_cfg("roundabout", max_lanes=12, crop_back=20.0, crop_ahead=40.0)  # a window shorter than the ring
    sc = cfg["scene"]
    spacing, back, ahead = sc["lane_spacing"], sc["crop_back"], sc["crop_ahead"]
    world = World(cfg, seed=3)
    network = world.road.network
    lanes = network.lanes_dict()
    curved = left_out = 0
    for _ in range(4):
        for _ in range(15):
            world.step_frame()
        scene = world.scene()
        av = world.av.position
        names = world.scene_lanes
        assert len(names) == int(scene.lane_valid.sum()) == 12 and scene.lane_valid[:12].all()
        distance = {k: round(lane.distance(av), LANE_RANK_DECIMALS) for k, lane in lanes.items()}
        assert [distance[k] for k in names] == sorted(distance[k] for k in names)
        for key, lane in lanes.items():  # a nearer lane left out: the window misses it
            if key not in names and distance[key] < distance[names[-1]]:
                lon, _ = lane.local_coordinates(av)
                assert lon - back > lane.length - 1.0 or lon + ahead < 1.0, key
                left_out += 1
        for j, key in enumerate(names):
            lane = lanes[key]
            mask = scene.lane_point_valid[j]
            first, count = int(mask.int().argmax()), int(mask.sum())
            assert count >= 2 and mask[first:first + count].all()
            pts = scene.lanes[j, mask].double().numpy()
            coords = np.array([lane.local_coordinates(p) for p in pts])
            bend = 1.0 / lane.radius if type(lane).__name__ == "CircularLane" else abs(
                getattr(lane, "amplitude", 0.0)) * getattr(lane, "pulsation", 0.0) ** 2
            np.testing.assert_allclose(coords[:, 1], 0.0, atol=0.5**2 / 8 * bend + 1e-4)  # the table's chords
            gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
            np.testing.assert_allclose(gaps[1:-1], spacing, atol=2e-3)  # the ends may be clamped closer
            assert (gaps <= spacing + 2e-3).all()
            if type(lane).__name__ == "SineLane":  # lon is not the arc length there
                continue
            curved += type(lane).__name__ == "CircularLane"
            s_av, _ = lane.local_coordinates(av)
            tol = 1e-2 + 1e-3 * lane.length  # a circle's chords fall short of its arc by < 1e-3
            assert coords[0, 0] == pytest.approx(max(s_av - back, 0.0), abs=tol)
            assert coords[-1, 0] == pytest.approx(min(s_av + ahead, lane.length), abs=tol)
            assert float(scene.lane_s0[j]) == pytest.approx(coords[0, 0], abs=tol)
            assert float(scene.lane_length[j]) == pytest.approx(lane.length, abs=tol)
            assert float(scene.lane_width[j]) == lane.width
            nxt = network.next_lane(key, route=None, position=lane.position(lane.length, 0.0))
            succ = int(scene.lane_successor[j])
            assert (names[succ] if succ >= 0 else None) == (nxt if nxt != key and nxt in names else None)
    assert curved >= 16 and left_out >= 2  # the ring's arcs are well covered, and the window leaves lanes out


def test_the_crop_of_a_batch_is_each_worlds_crop_alone():
    """``crop_lanes`` on three worlds of different roads (a ring, a junction, a highway: padded lane slots and
    tables), exports (spacing, crop, points) and precisions is each world's crop on its own road; and the crop of
    the highway-env world is ``World.scene``'s."""
    from forsim.envs.world import scene_topology
    from forsim.sim.crop import crop_lanes
    from forsim.sim.road import network_arrays, road_from_arrays

    worlds = [World(env_cfg(name), seed=1) for name in ("roundabout", "intersection", "highway")]
    for w in worlds:
        for _ in range(12):
            w.step_frame()
    own = [network_arrays(w.road.network) for w in worlds]
    slots = max(len(a["valid"]) for a in own)
    tops = [scene_topology(w.road.network, slots) for w in worlds]
    args = dict(successor=torch.as_tensor(np.stack([tp["successor"] for tp in tops])),
                branches=torch.as_tensor(np.stack([tp["branches"] for tp in tops])),
                spacing=torch.tensor([w.lane_spacing for w in worlds], dtype=torch.float64),
                crop_back=torch.tensor([w.crop_back for w in worlds], dtype=torch.float64),
                points=torch.tensor([w._crop_args["points"].item() for w in worlds]))
    av = torch.as_tensor(np.stack([w.av.position for w in worlds]))
    L, P = 30, 260
    for dtype in (torch.float64, torch.float32):
        batch, remap = crop_lanes(road_from_arrays(own, dtype), av.to(dtype), max_lanes=L, pad_points=P, **args)
        for e, (w, arrays) in enumerate(zip(worlds, own, strict=True)):
            n = len(arrays["valid"])
            alone, remap_e = crop_lanes(road_from_arrays([arrays], dtype), av[e:e + 1].to(dtype),
                                        args["successor"][e:e + 1, :n], args["branches"][e:e + 1, :n],
                                        args["spacing"][e:e + 1], args["crop_back"][e:e + 1], args["points"][e:e + 1],
                                        max_lanes=L, pad_points=P)
            assert remap[e, :n].tolist() == remap_e[0, :n].tolist() and (remap[e, n:] == -1).all()
            for name, value in alone.items():
                assert torch.equal(batch[name][e], value[0]), (name, e, dtype)
            if dtype == torch.float64:  # the world's own call: its first max_lanes lanes, padded to P points
                scene, k = w.scene(), w.max_lanes
                own_points = scene.lanes.shape[1]
                assert not batch["lane_point_valid"][e, :, own_points:].any()
                for name in ("lanes", "lane_point_valid"):
                    assert torch.equal(batch[name][e, :k, :own_points], getattr(scene, name)), name
                for name in ("lane_valid", "lane_s0", "lane_width", "lane_length"):
                    assert torch.equal(batch[name][e, :k], getattr(scene, name)), name
                succ = batch["lane_successor"][e, :k]
                assert torch.equal(torch.where(succ < k, succ, -1), scene.lane_successor)


def test_scene_methods_take_batch_and_query_dims():
    a = World(env_cfg("highway"), seed=0).scene()
    b = World(env_cfg("highway"), seed=1).scene()
    batch = torch.stack([a, b])
    assert batch.batch_size == torch.Size([2])
    g = torch.Generator().manual_seed(0)
    xy = batch.current[:, :1, None, :2] + torch.randn(2, 3, 5, 2, generator=g) * 4  # [B, 3, 5, 2]
    yaw = torch.randn(2, 3, 5, generator=g)
    on = batch.on_road(xy, yaw)
    idx = batch.closest_lane(xy, yaw)
    s, d, h = batch.lane_coordinates(xy)
    assert on.shape == idx.shape == (2, 3, 5) and s.shape == (2, 3, 5, batch.lanes.shape[-3])
    for k, single in enumerate((a, b)):
        assert (on[k] == single.on_road(xy[k], yaw[k])).all()
        assert (idx[k] == single.closest_lane(xy[k], yaw[k])).all()
        flat = xy[k].reshape(-1, 2)
        args = (single.lanes, single.lane_point_valid, single.lane_valid, single.lane_s0, single.lane_length)
        assert (idx[k].reshape(-1) == closest_lane(*args, flat, yaw[k].reshape(-1))).all()
        assert (on[k].reshape(-1) == on_road(*args, single.lane_width, flat, yaw[k].reshape(-1))).all()


def test_lane_terms_are_the_closest_lane_and_on_road_in_any_chunks_and_on_the_valid_lanes():
    """The reward's lane terms, one implementation for the real and the virtual world: the closest
    lane's offsets and speed limit and ``not on_road``; the same on the valid lanes alone and in chunks."""
    batch = torch.stack([World(env_cfg("merge"), seed=k).scene() for k in (0, 1)])
    batch.lane_valid[1, 0] = False  # valid_lanes_first moves it behind the valid ones
    g = torch.Generator().manual_seed(0)
    xy = batch.current[:, :1, :2] + torch.randn(2, 60, 2, generator=g) * 6  # [B, Q, 2]
    yaw = torch.randn(2, 60, generator=g) * 0.5
    d, theta, v_max, offroad = terms = batch.lane_terms(xy, yaw)
    index, _, d_closest, heading = batch.closest_lane_coordinates(xy, yaw)
    assert (index >= 0).all() and torch.equal(d, d_closest)
    assert torch.equal(theta, wrap_to_pi(yaw - heading))
    assert torch.equal(v_max, batch.lane_speed_limit.gather(-1, index))
    assert torch.equal(offroad, ~batch.on_road(xy, yaw)) and 0 < offroad.sum() < offroad.numel()
    fields = ("lanes", "lane_point_valid", "lane_valid", "lane_s0", "lane_length", "lane_width", "lane_speed_limit")
    full = {k: getattr(batch, k) for k in fields}
    for lanes in (full, valid_lanes_first(batch)):
        for max_elements in (None, 1, 20_000):
            got = lane_terms(**lanes, xy=xy, yaw=yaw, max_elements=max_elements)
            for a, b in zip(got, terms, strict=True):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    _, atan2_theta, _, _ = batch.lane_terms(xy, yaw, theta_wrap="atan2")
    torch.testing.assert_close(atan2_theta, theta, rtol=0, atol=1e-6)


def test_wrap_to_pi_by_remainder_or_atan2_differ_only_in_rounding():
    angle = torch.linspace(-20.0, 20.0, 10_001)
    by_remainder, by_atan2 = wrap_to_pi(angle), wrap_to_pi(angle, "atan2")
    assert by_remainder.min() >= -torch.pi and by_remainder.max() < torch.pi
    assert by_atan2.abs().max() <= torch.pi
    torch.testing.assert_close(wrap_to_pi(by_remainder - by_atan2), torch.zeros_like(angle), rtol=0, atol=5e-6)
    small = torch.tensor([1e-3, -2e-4, 0.01])
    assert torch.equal(wrap_to_pi(small, "atan2"), small) and not torch.equal(wrap_to_pi(small), small)
    with pytest.raises(ValueError, match="method"):
        wrap_to_pi(angle, "modulo")


# --- the world -----------------------------------------------------------------------------------------


def _equal(a: Scene, b: Scene) -> bool:
    return all(torch.equal(x, y) for x, y in zip(a.to_tensordict().values(True, True),
                                                 b.to_tensordict().values(True, True), strict=True))


def test_same_seed_same_scenes_and_different_seed_different():
    cfg = env_cfg("highway")
    w1, w2 = World(cfg), World(cfg)
    assert _equal(w1.reset(7), w2.reset(7))
    for _ in range(6):
        w1.step_frame()
        w2.step_frame()
    assert _equal(w1.scene(), w2.scene())
    w3 = World(cfg, seed=8)
    for _ in range(6):
        w3.step_frame()
    assert not torch.equal(w1.scene().agents, w3.scene().agents)
    assert _equal(w1.reset(7), World(cfg, seed=7).scene())  # a reset world forgets its past


def test_every_vehicle_is_idm_and_ids_survive_pickling():
    from highway_env.vehicle.behavior import IDMVehicle

    world = World(env_cfg("merge"), seed=0)
    assert all(type(v) is IDMVehicle for v in world.vehicles)
    assert world.vehicle(0) is world.av and world.env.vehicle is world.av
    for _ in range(3):
        world.step_frame()
    copy = pickle.loads(pickle.dumps(world))
    assert (copy.ids() == world.ids()).all()
    for _ in range(4):
        world.step_frame()
        copy.step_frame()
    assert _equal(world.scene(), copy.scene())


def test_overrides_drive_chosen_vehicles_and_cbvs_are_exported():
    world = World(env_cfg("highway", max_agents=4), seed=2)
    ids, rows = world.state()
    far = int(ids[np.argmax(np.hypot(*(rows[:, :2] - rows[0, :2]).T))])
    v = world.vehicle(far)
    speed, heading = v.speed, v.heading
    world.step_frame({far: (1.5, 0.02)})
    assert v.speed == pytest.approx(speed + 1.5 * world.dt)
    assert v.heading > heading
    scene = world.scene({far: 1})
    k = int(torch.nonzero(scene.agent_id == far)[0, 0])  # kept although it is the farthest vehicle
    assert scene.role[k] == ROLE_CBV and scene.cbv_slot[k] == 1 and (scene.cbv_slot[scene.agent_id != far] == -1).all()
    assert scene.current[k, AgentFeature.ACC] == pytest.approx(1.5)
    assert scene.current[k, AgentFeature.STEER] == pytest.approx(0.02)
    assert (scene.agent_id >= 0).sum() == 4
    world.step_frame()  # handed back to IDM: it re-targets the lane it is in
    assert v.target_lane_index == v.lane_index
    assert world.crashed().shape == world.on_road().shape == (len(world.vehicles),)
    assert world.on_road([0, far]).all()


def test_done_and_raw_env_step():
    world = World(env_cfg("highway"), seed=0, duration=1.0)
    world.raw_env_step()  # the stock env.step path, same vehicles
    assert world.time == pytest.approx(0.5) and not world.done
    while not world.done:
        world.step_frame()
    assert world.time == pytest.approx(1.0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_block_search_of_the_nearest_segment_is_the_full_search_to_the_bit(dtype, monkeypatch):
    """``project_to_polyline`` searches the nearest segment in the nearest blocks of segments (their boxes bound the
    distance), and in full where a bound cannot decide: on straight lanes, arcs, circles' centres (every block as
    near), random walks, gaps of invalid points and points 1 km from the origin, s, d and heading equal the full
    search's bit for bit."""
    import math

    import forsim.scene as scene_module

    torch.manual_seed(0)
    cases = []
    for trial in range(12):
        P, L = int(torch.randint(40, 300, ())), 5
        t = torch.linspace(0, 1, P, dtype=dtype)
        if trial % 3 == 0:  # parallel straight lanes 4 m apart
            poly = torch.stack([t * P - 50, torch.zeros_like(t)], -1).expand(L, P, 2) \
                + torch.tensor([0.0, 4.0], dtype=dtype) * torch.arange(L, dtype=dtype)[:, None, None]
        elif trial % 3 == 1:  # arcs up to full circles
            r = torch.rand(L, 1, dtype=dtype) * 30 + 10
            angle = t * (torch.rand(L, 1, dtype=dtype) * 2 * math.pi + 0.5)
            poly = torch.stack([r * torch.cos(angle), r * torch.sin(angle)], -1)
        else:
            poly = torch.cumsum(torch.randn(L, P, 2, dtype=dtype), 1)
        poly = poly + 1000.0 * (trial % 2)
        valid = torch.ones(L, P, dtype=torch.bool)
        valid[0, : P // 3], valid[1, P // 2:], valid[2], valid[3, ::7] = False, False, False, False
        points = poly.reshape(-1, 2)[torch.randint(0, L * P, (150,))] + torch.randn(150, 2, dtype=dtype) * 8
        centre = torch.zeros(5, 2, dtype=dtype) + 1000.0 * (trial % 2)  # a circle's centre: every block as near
        cases.append((torch.cat([points, centre])[:, None, :], poly[None], valid[None]))
    monkeypatch.setattr(scene_module, "BLOCK_SEARCH_PAIRS", 0)  # the block search even for these few pairs
    searched = [scene_module.project_to_polyline(*case) for case in cases]
    monkeypatch.setattr(scene_module, "SEGMENT_BLOCK", 10**6)  # one block: the full search
    for case, got in zip(cases, searched, strict=True):
        for x, y in zip(got, scene_module.project_to_polyline(*case), strict=True):
            assert torch.equal(torch.nan_to_num(x, posinf=9e9), torch.nan_to_num(y, posinf=9e9))
