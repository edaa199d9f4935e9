"""The junction worlds (``env=roundabout``, ``env=intersection``): the Scene's geometry on circular and
junction lanes against highway-env's own, the lane topology, and what the worlds do between decisions."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from highway_env import utils as hw_utils
from highway_env.road.lane import CircularLane, StraightLane
from highway_env.vehicle.behavior import IDMVehicle

from forsim.envs.cbv import CBVSelector, path_conflict, path_criticality
from forsim.envs.world import JunctionIDMVehicle, World
from forsim.sim import boxes_intersect
from tests.conftest import compose_cfg, junctions

from .test_scene import _reference, env_cfg
from .test_sim import _hw_polygon

JUNCTIONS = junctions()  # conf/env's scenarios with cbv_routes: the roundabout, the intersection
# The Scene's lanes are 1 m chords of highway-env's arcs: on the 9 m right turns a chord is up to 14 mm
# off the arc, and its heading up to 0.056 rad off the tangent (which distance_with_heading weighs 1:1).
CHORD_MARGIN = 0.06
# highway-env measures a SineLane's lateral offset across its chord, not along the curve's normal; on the
# roundabout's access sines (slope up to 5 * 2 pi / 85 = 0.37) that makes its lane edge up to 6 % of the
# half width (0.13 m) narrower than the Scene's, which measures along the normal.
SINE_MARGIN = 0.15


def junction_map(name: str, seed: int = 0) -> World:
    """A world whose Scene holds every lane of the junction, uncropped."""
    return World(env_cfg(name, crop_back=400.0, crop_ahead=400.0, max_lanes=40), seed=seed)


def lane_points(world: World, rng: np.random.Generator, n: int):
    """Random points around the lanes (up to 8 m past their ends, 5 m either side) with headings near the
    lane's, and a quarter anywhere in the map's bounding box with any heading."""
    lanes = list(world.road.network.lanes_dict().values())
    pick = rng.integers(0, len(lanes), n)
    lon = np.array([rng.uniform(-8, lanes[k].length + 8) for k in pick])
    lat = rng.uniform(-5, 5, n)
    xy = np.stack([lanes[k].position(u, v) for k, u, v in zip(pick, lon, lat, strict=True)])
    yaw = np.array([lanes[k].heading_at(u) for k, u in zip(pick, lon, strict=True)]) + rng.normal(0, 0.3, n)
    box = n // 4
    lo, hi = xy.min(0), xy.max(0)
    xy[:box] = rng.uniform(lo, hi, (box, 2))
    yaw[:box] = rng.uniform(-np.pi, np.pi, box)
    return xy, yaw


@pytest.mark.slow
@pytest.mark.parametrize("name", JUNCTIONS)
def test_closest_lane_and_on_road_match_highway_env_on_junction_maps(name):
    world = junction_map(name)
    scene = world.scene()
    assert len(world.scene_lanes) == len(world.road.network.lanes_list())  # every lane kept
    xy, yaw = lane_points(world, np.random.default_rng(5), 4000)
    keys, ref_on, margin = _reference(world, xy, yaw)
    X, Y = torch.tensor(xy, dtype=torch.float32), torch.tensor(yaw, dtype=torch.float32)
    idx, on = scene.closest_lane(X, Y).numpy(), scene.on_road(X, Y).numpy()
    ours = [world.scene_lanes[i] for i in idx]
    lanes = world.road.network.lanes_dict()
    # The closest lane is compared near the road (within 3 m of highway-env's lane) and within the
    # curved lanes' ends: beyond them the lanes' extensions differ (highway-env continues arcs and sine
    # waves, the Scene continues straight), and far off the road both worlds call a point off-road anyway.
    local = [lanes[k].local_coordinates(p) for k, p in zip(keys, xy, strict=True)]
    near = np.array([abs(d) < lanes[k].width / 2 + 3 and -5 < s < lanes[k].length + 5
                     for k, (s, d) in zip(keys, local, strict=True)])
    # Past a curved lane's ends the two extensions differ by construction: not a closest-lane question.
    beyond = np.array([any(not isinstance(lanes[k], StraightLane)
                           and not 0 <= lanes[k].local_coordinates(p)[0] <= lanes[k].length for k in (a, b))
                       for a, b, p in zip(keys, ours, xy, strict=True)])
    lane_bad = np.array([a != b for a, b in zip(keys, ours, strict=True)]) & near & ~beyond
    on_bad = on != ref_on
    sine = np.array([type(lanes[k]).__name__ == "SineLane" for k in keys])
    # Every disagreement is a near tie: within the chords' error of highway-env's decision boundary, or
    # (on a sine lane) within the difference of the two lateral measures.
    assert (margin[lane_bad | on_bad] < np.where(sine, SINE_MARGIN, CHORD_MARGIN)[lane_bad | on_bad]).all()
    assert (lane_bad | on_bad).mean() < 0.01
    assert near.mean() > 0.6
    assert 0.3 < ref_on.mean() < 0.9  # both answers are well represented
    curved = {k for k, lane in world.road.network.lanes_dict().items() if isinstance(lane, CircularLane)}
    assert sum(k in curved for k in keys) > 500  # the arcs are well covered


@pytest.mark.slow
@pytest.mark.parametrize("name", JUNCTIONS)
def test_lane_coordinates_on_circular_lanes_are_highway_envs(name):
    world = junction_map(name)
    scene = world.scene()
    lanes = world.road.network.lanes_dict()
    rng = np.random.default_rng(6)
    circles = [(j, key) for j, key in enumerate(world.scene_lanes) if isinstance(lanes[key], CircularLane)]
    assert len(circles) >= 8
    for j, key in circles:
        lane = lanes[key]
        lon = rng.uniform(0.5, lane.length - 0.5, 200)
        lat = rng.uniform(-2.5, 2.5, 200)
        pts = np.stack([lane.position(u, v) for u, v in zip(lon, lat, strict=True)])
        s, d, heading = (x[:, j].double().numpy() for x in scene.lane_coordinates(torch.tensor(pts).float()))
        # highway-env's CircularLane: s is the angle times the centre radius, d the radial offset (its
        # sign the side), the heading the tangent's. Ours are the 1 m chords': a point d off the centre
        # projects onto a chord up to |d| x (half the chord's angle, 0.5 / radius) away along it.
        assert np.all(np.abs(s - lon) < 0.02 + np.abs(lat) * 0.5 * world.lane_spacing / lane.radius)
        np.testing.assert_allclose(d, lat, atol=0.02)
        tangent = np.array([lane.heading_at(u) for u in lon])
        assert np.abs(np.angle(np.exp(1j * (heading - tangent)))).max() < 1.0 / lane.radius
        assert float(scene.lane_length[j]) == pytest.approx(lane.length, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("name", JUNCTIONS)
def test_boxes_on_junction_maps_collide_as_highway_envs_polygons(name):
    world = junction_map(name)
    rng = np.random.default_rng(7)
    xy, yaw = lane_points(world, rng, 3000)
    near = xy + rng.normal(0, 3.0, xy.shape)  # a second vehicle a few metres away, as in traffic
    a = np.column_stack([xy, yaw, np.full(len(xy), 5.0), np.full(len(xy), 2.0)])
    b = np.column_stack([near, yaw + rng.normal(0, 0.8, len(xy)), rng.uniform(4, 6, len(xy)), np.full(len(xy), 2.0)])
    zero = np.zeros(2)
    ref = np.array([hw_utils.are_polygons_intersecting(_hw_polygon(*p), _hw_polygon(*q), zero, zero)[0]
                    for p, q in zip(a, b, strict=True)])
    assert 0.2 < ref.mean() < 0.9
    np.testing.assert_array_equal(boxes_intersect(torch.as_tensor(a), torch.as_tensor(b)).numpy(), ref)


def test_junction_lane_topology():
    world = junction_map("roundabout")
    names = world.scene_lanes
    scene = world.scene()

    def succ(key):
        j = int(scene.lane_successor[names.index(key)])
        return None if j < 0 else names[j]

    # The ring continues on itself, lane by lane; an entry joins the ring lane highway-env's next_lane
    # picks (the nearest), and the ring's lanes are each other's neighbours.
    assert succ(("se", "ex", 0)) == ("ex", "ee", 0) and succ(("sx", "se", 1)) == ("se", "ex", 1)
    assert succ(("ses", "se", 0)) in {("se", "ex", 0), ("se", "ex", 1)}
    assert succ(("nxs", "nxr", 0)) is None  # the exit road ends
    j = names.index(("ee", "nx", 0))
    assert names[int(scene.lane_right[j])] == ("ee", "nx", 1) and int(scene.lane_left[j]) == -1
    # At the intersection an approach lane branches three ways (right, left, straight): its successor
    # is one of them, the one highway-env's route-less next_lane takes.
    world = junction_map("intersection")
    names, scene = world.scene_lanes, world.scene()
    branches = {("ir0", f"il{k}", 0) for k in (1, 2, 3)}
    assert branches <= set(names)
    j = int(scene.lane_successor[names.index(("o0", "ir0", 0))])
    assert names[j] in branches
    assert world.road.network.next_lane(("o0", "ir0", 0), position=np.array([2.0, 11.0])) == names[j]


@pytest.mark.slow
def test_the_intersection_spawns_and_removes_vehicles_and_keeps_idm_constants_to_itself():
    defaults = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    world = World(env_cfg("intersection"), seed=3)
    assert (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN) == defaults
    assert JunctionIDMVehicle.DISTANCE_WANTED == 7 and JunctionIDMVehicle.COMFORT_ACC_MIN == -3
    assert type(world.av) is JunctionIDMVehicle and world.av.route[-1][:2] == ("il1", "o1")  # destination o1
    first = set(world.ids().tolist())
    seen, gone = set(first), set()
    while not world.done:
        before = set(world.ids().tolist())
        world.step_frame()
        now = set(world.ids().tolist())
        seen |= now
        gone |= before - now
        if world.frame % world.frames_per_decision:
            assert now == before  # vehicles come and go only between decision steps
    assert len(seen) > len(first) and gone  # new arrivals at the approaches; vehicles leave at the exits
    assert 0 in now  # the AV is never removed
    again = World(env_cfg("intersection"), seed=3)
    for _ in range(60):
        again.step_frame()
    other = World(env_cfg("intersection"), seed=3)
    for _ in range(60):
        other.step_frame()
    torch.testing.assert_close(again.scene().agents, other.scene().agents)  # the same seed, the same traffic


@pytest.mark.slow
@pytest.mark.parametrize("name", JUNCTIONS)
def test_a_tiny_run_on_a_junction(name, cache_dir, tmp_path):
    """The whole recipe (logs, pre-training, fine-tuning, evaluation) on a junction, in this process and the test
    run's cache: the command line around it is the same for every env and tested in test_rundir."""
    from forsim.run import run

    run(compose_cfg(f"env={name}", "budget=tiny", f"cache_dir={cache_dir}"), tmp_path / "run")
    metrics = (tmp_path / "run" / "metrics.csv").read_text()
    assert f",{name}," in metrics


# --- CBV selection at junctions: conflicts along routes (hand-made paths) ------------------------------

STEP = 0.5  # [s] between path points
K = np.arange(11)  # 5 s
AV_PATH = np.stack([np.full(11, 2.0), -20.0 + 2.0 * K], 1)  # north along x = 2 at 4 m/s, through (2, -2) at 4.5 s


def _paths():
    crossing = np.stack([20.0 - 2.0 * K, np.full(11, -2.0)], 1)  # west along y = -2: at (2, -2) at 4.5 s too
    parallel = np.stack([np.full(11, -30.0), -20.0 + 2.0 * K], 1)  # north on a road 32 m to the left
    fast = np.stack([30.0 - 3.0 * K, np.full(11, -2.0)], 1)  # the same road, 10 m further back at 6 m/s
    short = np.stack([40.0 - 2.0 * K, np.full(11, -2.0)], 1)  # the same road, 20 m back: x >= 20 within 5 s
    follower = AV_PATH - [0.0, 8.0]  # 8 m behind the AV in its lane
    return np.stack([crossing, parallel, fast, follower, short])


def test_paths_that_cross_conflict_and_the_closest_approach_is_taken_along_them():
    paths, av_path = torch.as_tensor(_paths()), torch.as_tensor(AV_PATH)
    # The crossing road is reached by both paths (fast: 1 m behind the AV as it passes); the parallel
    # road never comes within 3 m; the follower's path runs over the AV's; the vehicle 20 m back does not
    # reach the crossing within the horizon.
    assert path_conflict(av_path, paths).tolist() == [True, False, True, True, False]
    score = path_criticality(av_path, paths, STEP)
    # The crossing vehicle meets the AV at the crossing at 4.5 s: d_ca = 0, t_ca = 4.5 s.
    assert float(score[0]) == pytest.approx(np.exp(-4.5 / 2.0))
    # The fast one: |p(k) - p_av(k)| = |(28 - 3k, 18 - 2k)| is smallest at k = 9 (1, 0): 1 m, at 4.5 s.
    assert float(score[2]) == pytest.approx(np.exp(-1.0 / 10.0 - 4.5 / 2.0))
    assert float(score[1]) == pytest.approx(np.exp(-32.0 / 10.0))  # a constant 32 m apart: t_ca = 0


def test_a_vehicle_on_a_crossing_route_becomes_a_cbv_at_a_junction_only_with_paths():
    """One world: the AV in slot 0 heading north, the five vehicles of ``_paths`` in slots 1 .. 5."""
    paths = torch.as_tensor(np.concatenate([AV_PATH[None], _paths()]))[None]  # [1, 6, K, 2]
    xy = paths[:, :, 0]
    vel = torch.tensor([[[0.0, 4.0], [-4.0, 0.0], [0.0, 4.0], [-6.0, 0.0], [0.0, 4.0], [-4.0, 0.0]]],
                       dtype=torch.float64)
    available = torch.tensor([[False, True, True, True, True, True]])
    north = torch.tensor([np.pi / 2], dtype=torch.float64)
    lane_rule = CBVSelector(1, n_cbv=2, radius=60.0, release_radius=80.0)
    # By lane relation alone nobody qualifies: the crossing vehicles are 18 m and more to the AV's right,
    # the parallel one 32 m to its left, the follower is behind it.
    assert lane_rule.fill(xy, vel, north, available).tolist() == [[-1, -1]]
    junction = CBVSelector(1, n_cbv=2, radius=60.0, release_radius=80.0)
    slots = junction.fill(xy, vel, north, available, paths=paths, path_step=STEP)
    assert slots.tolist() == [[1, 3]]  # both conflicting ones: the one meeting the AV, then the one 1 m behind it
    # Only in the worlds whose scenario picks CBVs along the routes (env=mix: the junctions).
    highway_world = CBVSelector(1, n_cbv=2, radius=60.0, release_radius=80.0)
    assert highway_world.fill(xy, vel, north, available, paths=paths, path_step=STEP,
                              routes=torch.tensor([False])).tolist() == [[-1, -1]]
    # Beyond the radius a conflict does not count: the fast vehicle is 33 m away, the crossing one 25.5 m.
    near = CBVSelector(1, n_cbv=2, radius=30.0, release_radius=80.0)
    assert near.fill(xy, vel, north, available, paths=paths, path_step=STEP).tolist() == [[1, -1]]


@pytest.mark.slow
@pytest.mark.parametrize("name", JUNCTIONS)
def test_junction_env_specs_and_cbvs_from_other_approaches(name):
    from torchrl.envs.utils import check_env_specs

    from forsim.config import compose
    from forsim.envs.batched import make_batched_env

    env = make_batched_env(compose([f"env={name}", "model.horizon=20"]), batch=1, world="highway_env")
    check_env_specs(env, seed=0, break_when_any_done="both")
    world = env.world.worlds[0]
    # Over a few episodes some CBV comes from another road edge than the AV's (a conflict, not a lane
    # neighbour).
    other_edge = 0
    for seed in range(3):
        td = env.start([0], [seed])
        while not td["done"].item() and other_edge == 0:
            td = env.rand_step(td)["next"]
            av_edge = world.av.lane_index[:2]
            for vid in env.selector.slots[0].tolist():
                if vid >= 0 and world.vehicle(int(vid)).lane_index[:2] != av_edge:
                    lane = world.vehicle(int(vid)).lane_index
                    other_edge += lane[0] != av_edge[0] and lane[1] != av_edge[1]
    assert other_edge > 0


# --- reference lines through junctions: the branches --------------------------------------------------


def test_the_scene_names_the_other_branches_of_a_lane_end():
    world = junction_map("intersection")
    names, scene = world.scene_lanes, world.scene()

    def ways(key):
        j = names.index(key)
        out = [int(scene.lane_successor[j])] + [int(b) for b in scene.lane_branches[j]]
        return {names[k] for k in out if k >= 0}

    assert ways(("o0", "ir0", 0)) == {("ir0", f"il{k}", 0) for k in (1, 2, 3)}  # right, straight, left
    # An exit ends at the outer node its opposite approach starts from: highway-env's graph (and its
    # route-less next_lane) turns back there, onto the approach; that U-turn is no way on.
    assert world.road.network.next_lane(("il1", "o1", 0), position=np.array([-111.0, -2.0])) == ("o1", "ir1", 0)
    assert ways(("il1", "o1", 0)) == set()
    world = junction_map("roundabout")
    names, scene = world.scene_lanes, world.scene()
    assert ways(("se", "ex", 1)) == {("ex", "ee", 1), ("ex", "exs", 0)}  # on round, or out at the east exit
    assert int(scene.lane_branches[names.index(("ser", "ses", 0))].max()) == -1  # an access road: one way on
    highway = World(env_cfg("highway"), seed=0).scene()
    assert int(highway.lane_branches.max()) == -1  # no junction, no branch


def test_a_vehicle_approaching_the_intersection_has_the_three_turns_as_reference_lines():
    from forsim.config import compose
    from forsim.features import LaneInput, featurize

    cfg = compose(["env=intersection"])
    world = World(cfg.env, seed=0)
    scene = world.scene()
    assert world.av.lane_index[:2] == ("o0", "ir0")  # the AV (agent 0) on the south approach, heading north
    out = featurize(scene, torch.tensor(0), cfg.model)
    assert out["ref_mask"].all() and (out["ref_index"] == out["ref_index"][0]).all()  # all on its lane
    # In the AV's frame (x ahead, y to its left in highway-env's sense): the three lines end straight
    # ahead, turned right and turned left (headings of their last valid points).
    last = out["ref_point_valid"].sum(-1) - 1
    end = out["refs"][torch.arange(3), last]
    heading = torch.atan2(end[:, LaneInput.SIN], end[:, LaneInput.COS])
    ordered = sorted(heading.tolist())
    assert ordered[0] == pytest.approx(-np.pi / 2, abs=0.15) and ordered[1] == pytest.approx(0.0, abs=0.15)
    assert ordered[2] == pytest.approx(np.pi / 2, abs=0.15)


@pytest.mark.slow
@pytest.mark.parametrize("name", JUNCTIONS)
def test_reference_lines_have_no_hole_through_junctions(name):
    # Every vehicle's reference lines over an episode: their valid points are one run (the planner's
    # anchors assume so; a hole at a lane hand-over made pre-training's gradients NaN).
    from forsim.config import compose
    from forsim.features import featurize

    cfg = compose([f"env={name}"])
    world = World(cfg.env, seed=1)
    lines = 0
    while not world.done:
        for _ in range(world.frames_per_decision):
            world.step_frame()
        scene = world.scene()
        out = featurize(scene, torch.arange(int(scene.current_valid.sum())), cfg.model)
        pv, mask = out["ref_point_valid"], out["ref_mask"]
        idx = torch.arange(pv.shape[-1])
        first = torch.where(pv, idx, pv.shape[-1]).amin(-1, keepdim=True)
        last = torch.where(pv, idx, -1).amax(-1, keepdim=True)
        assert not ((idx >= first) & (idx <= last) & ~pv)[mask].any()
        lines += int(mask.sum())
    assert lines > 200
