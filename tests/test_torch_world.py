"""The batched torch world (forsim.sim.traffic, forsim.envs.torch_world) against highway-env itself.

Parity (issue 14, 4a-c): one IDM vehicle with the lateral controller; MOBIL's decision on 1,000 random states;
whole highway-env episodes from the same seed, with and without a CBV driven into the AV (crashes, impacts), on
the highway and on the merge (the sine ramp, the obstacle). The Scene export against World.scene on the same
states.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
import torch
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from forsim.envs.torch_world import TorchWorld, check_covered, import_highway_env, import_vehicles
from forsim.envs.world import World
from forsim.sim import traffic as T
from forsim.sim.road import from_network, lane_frame, network_keys, on_lane
from tests.conftest import compose_cfg

F64 = torch.float64


def _positions(world: World) -> tuple[list[int], np.ndarray]:
    ids = [world._id(v) for v in world.vehicles]
    return ids, np.array([v.position for v in world.vehicles])


def _torch_positions(tw: TorchWorld, env: int, ids: list[int]) -> np.ndarray:
    return torch.stack([tw.traffic.x[env, ids], tw.traffic.y[env, ids]], -1).numpy()


@pytest.mark.slow
def test_one_idm_vehicle_changing_lane_follows_highway_env_for_20_s():
    """(a) The AV alone, started 3 m off its lane with a heading error, targets the next lane: IDM towards its
    target speed and the lateral controller, 200 frames, positions within 1e-4 m of highway-env's."""
    cfg = compose_cfg("env.highway.vehicles_count=0")
    world = World(cfg.env, seed=0)
    av = world.av
    av.position = av.position + np.array([0.0, 3.0])
    av.heading, av.speed, av.target_speed = 0.1, 12.0, 28.0
    av.on_state_update()
    av.target_lane_index = ("0", "1", min(av.lane_index[2] + 1, 3))
    tw = TorchWorld(cfg.env, batch=1, dtype=F64)
    import_highway_env(world, tw)
    errors = []
    for _ in range(200):
        world.step_frame()
        tw.step_frame()
        ids, xy = _positions(world)
        errors.append(np.abs(_torch_positions(tw, 0, ids) - xy).max())
    assert max(errors) < 1e-4
    assert abs(world.av.speed - 12.0) > 5.0  # it did accelerate, and changed lane
    assert abs(world.av.position[1] - 4.0 * world.av.target_lane_index[2]) < 0.5


@pytest.mark.parametrize("heading", [1.2, -1.2])
def test_saturated_steering_turns_the_way_highway_envs_does_in_float32(heading: float):
    """A slow vehicle far off its lane's heading asks for more than a full turn (|L/2 / v rate| > 1): the steering
    saturates at +-MAX_STEERING_ANGLE towards the lane, as highway-env's ``steering_control``, in float32 too (where
    ``tan(asin(1))`` had flipped its sign: the roundabout's float32 episodes lost vehicles at its exits)."""
    cfg = compose_cfg("env.highway.vehicles_count=0")
    world = World(cfg.env, seed=0)
    av = world.av
    av.heading, av.speed = heading, 2.0
    av.on_state_update()
    expected = av.steering_control(av.target_lane_index)
    assert abs(expected) == pytest.approx(T.MAX_STEERING_ANGLE)
    for dtype in (torch.float32, F64):
        tw = TorchWorld(cfg.env, batch=1, dtype=dtype)
        import_highway_env(world, tw)
        lon, lat = lane_frame(tw.road, tw.traffic.xy)
        steer = T.steering_control(tw.traffic, tw.road, lon, lat)[0, 0]
        assert float(steer) == pytest.approx(expected, abs=1e-6), dtype


def _random_road_state(rng: np.random.Generator, road: Road) -> list[IDMVehicle]:
    """3-12 IDM vehicles on a 4-lane road within 120 m, some off their lane centre, varied constants."""
    vehicles = []
    for _ in range(int(rng.integers(3, 13))):
        lane = int(rng.integers(0, 4))
        v = IDMVehicle(road, np.array([rng.uniform(0, 120), 4.0 * lane + rng.uniform(-1.5, 1.5)]),
                       heading=rng.uniform(-0.1, 0.1), speed=rng.uniform(0.5, 32.0),
                       target_speed=rng.uniform(15.0, 35.0))
        v.DELTA = rng.uniform(3.5, 4.5)
        v.POLITENESS = rng.uniform(0.0, 1.0)
        v.LANE_CHANGE_MIN_ACC_GAIN = rng.uniform(0.0, 0.5)
        vehicles.append(v)
    road.vehicles = vehicles
    return vehicles


@pytest.mark.slow
def test_mobil_decides_as_highway_env_on_1000_random_states():
    """(b) For 1,000 random states, a random vehicle's MOBIL verdict on each side lane equals ``IDMVehicle.mobil``."""
    rng = np.random.default_rng(0)
    network = RoadNetwork.straight_road_network(lanes=4, length=10000.0)
    keys = network_keys(network)
    cfg = compose_cfg()
    n = 1000
    tw = TorchWorld(cfg.env, batch=n, dtype=F64)
    chooser, expected = [], []
    for e in range(n):
        road = Road(network, np_random=np.random.RandomState(0))
        vehicles = _random_road_state(rng, road)
        k = int(rng.integers(len(vehicles)))
        v = vehicles[k]
        sides = road.network.side_lanes(v.lane_index)
        side = sides[int(rng.integers(len(sides)))]
        import_vehicles(tw, e, vehicles, keys)
        chooser.append((k, keys.index(tuple(v.lane_index)), keys.index(side)))
        expected.append(bool(v.mobil(side)))
    t = tw.traffic
    lon, lat = lane_frame(tw.road, t.xy)
    table = T.neighbour_table(t, lon, on_lane(tw.road, lon, lat, T.NEIGHBOUR_MARGIN))
    view = T.View(t, tw.road, lon)
    k, lane, side = (torch.tensor(c) for c in zip(*chooser, strict=True))
    got = T.mobil(view, table, torch.arange(n), k, lane, side)
    expected = torch.tensor(expected)
    assert 0.1 < expected.float().mean() < 0.9  # both verdicts are exercised
    assert torch.equal(got, expected), f"{int((got != expected).sum())} of {n} verdicts differ"


def _same_start(cfg, seeds: list[int]) -> tuple[TorchWorld, list[World]]:
    """A float64 torch world and highway-env's worlds reset from ``seeds``, with their initial states checked equal:
    positions, lanes, the vehicle count, IDM exponents, MOBIL timers and target speeds."""
    tw = TorchWorld(cfg.env, batch=len(seeds), dtype=F64)
    tw.reset(seeds)
    worlds = [World(cfg.env, seed=s) for s in seeds]
    for e, world in enumerate(worlds):
        ids, xy = _positions(world)
        assert np.abs(_torch_positions(tw, e, ids) - xy).max() < 1e-9
        keys = world._map.keys
        assert tw.traffic.lane[e, ids].tolist() == [keys.index(tuple(v.lane_index)) for v in world.vehicles]
        assert int(tw.traffic.alive[e].sum()) == len(ids)
        for v, n in zip(world.vehicles, ids, strict=True):
            assert tw.traffic.delta[e, n].item() == v.DELTA
            assert tw.traffic.timer[e, n].item() == pytest.approx(v.timer, abs=1e-12)
            assert tw.traffic.target_speed[e, n].item() == pytest.approx(v.target_speed, abs=1e-12)
    return tw, worlds


def _frame_errors(tw: TorchWorld, worlds: list[World]) -> list[float]:
    """Each world's largest position difference [m] now; the crash flags must be equal."""
    errors = []
    for e, world in enumerate(worlds):
        ids, xy = _positions(world)
        errors.append(np.abs(_torch_positions(tw, e, ids) - xy).max())
        assert tw.traffic.crashed[e, ids].tolist() == [v.crashed for v in world.vehicles]
    return errors


@pytest.mark.slow
@pytest.mark.parametrize("drive_into_av", [False, True])
def test_whole_highway_env_episodes_from_the_same_seed(drive_into_av: bool):
    """(c) Reset from a highway-env seed gives highway-env's initial state (spawning, IDM exponents, timers, target
    speeds), and every vehicle's trajectory stays within 1e-3 m of highway-env's for 11 s; with a CBV driven into the
    AV, through the crash (the impact displacement, the crashed vehicles braking to a stop)."""
    seeds = [1, 2]
    tw, worlds = _same_start(compose_cfg(), seeds)
    cbv = 1  # the first background vehicle
    errors = []
    for _ in range(110):
        acc = torch.zeros(len(seeds), tw.capacity, dtype=F64)
        steer, override = torch.zeros_like(acc), torch.zeros_like(acc, dtype=torch.bool)
        for e, world in enumerate(worlds):
            controls = None
            if drive_into_av:
                v, av = world.vehicle(cbv), world.av
                a = float(np.clip((av.position[0] - v.position[0]) - (v.speed - av.speed), -6, 6))
                s = float(np.clip(0.02 * (av.position[1] - v.position[1]) - 0.5 * v.heading, -0.2, 0.2))
                controls = {cbv: (a, s)}
                acc[e, cbv], steer[e, cbv], override[e, cbv] = a, s, True
            world.step_frame(controls)
        tw.step_frame(acc, steer, override)
        errors += _frame_errors(tw, worlds)
    assert max(errors) < 1e-3
    if drive_into_av:
        assert all(w.av.crashed for w in worlds)


def _assert_same_scene(got, expected) -> None:
    """Two Scenes of one state: the float fields within 1e-3, the rest equal."""
    for name in ("agents", "lanes", "lane_s0", "lane_length", "lane_width", "lane_speed_limit", "time"):
        assert torch.allclose(getattr(got, name), getattr(expected, name), atol=1e-3), name
    for name in ("agent_valid", "role", "cbv_slot", "agent_id", "lane_point_valid", "lane_valid", "lane_left",
                 "lane_right", "lane_successor", "lane_branches", "agent_route"):
        assert torch.equal(getattr(got, name), getattr(expected, name)), name


def test_scene_export_is_world_scene_on_the_same_state():
    """A policy sees the same Scene from either world: agents (choice, order, history), roles, CBV slots, lanes."""
    cfg = compose_cfg()
    world = World(cfg.env, seed=5)
    for _ in range(23):
        world.step_frame()
    ids = world.ids()
    cbvs = {int(ids[3]): 1, int(ids[5]): 0}
    expected = world.scene(cbvs)
    tw = TorchWorld(cfg.env, batch=2, dtype=F64)
    tw.reset([0, 1])
    import_highway_env(world, tw, env=1)
    cbv = torch.full((2, 2), -1)
    cbv[1, 1], cbv[1, 0] = int(ids[3]), int(ids[5])
    got = tw.scene(cbv)[1]
    _assert_same_scene(got, expected)


def test_uncovered_scenarios_are_refused_naming_the_fix():
    with pytest.raises(ValueError, match="world=highway_env"):
        check_covered("racetrack")
    for scenario in ("highway", "merge", "roundabout", "intersection", "mix"):
        check_covered(scenario)


def test_sine_lane_geometry_is_highway_envs():
    """The merge ramp's ``SineLane`` as tensors: local coordinates, positions and headings equal highway-env's on
    random points around it; its arc length is the sum of its centre line's 0.5 m chords."""
    world = World(compose_cfg("env=merge", "world=highway_env").env, seed=0)
    network = world.road.network
    keys = network_keys(network)
    j = keys.index(("k", "b", 0))
    lane = network.get_lane(keys[j])
    assert type(lane).__name__ == "SineLane"
    road = from_network(network, objects=world.road.objects)
    rng = np.random.default_rng(0)
    points = np.stack([rng.uniform(140, 240, 200), rng.uniform(0, 16, 200)], -1)
    lon, lat = lane_frame(road, torch.as_tensor(points)[None])
    expected = np.array([lane.local_coordinates(p) for p in points])
    np.testing.assert_allclose(lon[0, :, j].numpy(), expected[:, 0], atol=1e-9)
    np.testing.assert_allclose(lat[0, :, j].numpy(), expected[:, 1], atol=1e-9)
    u = torch.as_tensor(rng.uniform(0, lane.length, (1, 50)))
    lanes = torch.full_like(u, j, dtype=torch.int64)
    np.testing.assert_allclose(road.position(lanes, u, 0.7)[0].numpy(),
                               np.array([lane.position(float(x), 0.7) for x in u[0]]), atol=1e-9)
    np.testing.assert_allclose(road.heading_at(lanes, u)[0].numpy(),
                               np.array([lane.heading_at(float(x)) for x in u[0]]), atol=1e-12)
    grid = np.linspace(0.0, lane.length, int(np.ceil(lane.length / 0.5)) + 1)
    centre = np.array([lane.position(float(x), 0.0) for x in grid])
    assert road.arc_length[0, j].item() == pytest.approx(np.hypot(*np.diff(centre, axis=0).T).sum(), abs=1e-9)
    assert bool(road.forbidden[0, j]) and not bool(road.forbidden[0, keys.index(("a", "b", 0))])
    assert road.obstacle_xy[0].tolist() == [list(o.position) for o in world.road.objects]


def _drive_merger_into_obstacle(world: World, e: int, acc, steer, override) -> dict | None:
    """Past x = 235 m (on the acceleration lane), full throttle straight on into the obstacle at its end."""
    merger = world.vehicles[-1]
    if merger.position[0] <= 235 or merger.crashed:
        return None
    control = (4.0, float(np.clip(-0.5 * merger.heading, -0.2, 0.2)))
    n = world._id(merger)
    acc[e, n], steer[e, n], override[e, n] = control[0], control[1], True
    return {n: control}


@pytest.mark.slow
def test_whole_merge_episodes_from_the_same_seed():
    """(c) on the merge: reset from a highway-env seed gives ``MergeGenericEnv``'s initial state (the AV, the tried
    spawns, the merging vehicle; lanes, timers, target speeds), and every trajectory stays within 1e-3 m of
    highway-env's for 15 s: the merging vehicle along the sine ramp, then braking behind the obstacle (seed 1) or
    driven into it (seed 2: the impact, the crash)."""
    seeds = [1, 2]
    tw, worlds = _same_start(compose_cfg("env=merge", "world=highway_env"), seeds)
    errors, ramp = [], set()
    for _ in range(150):
        acc = torch.zeros(len(seeds), tw.capacity, dtype=F64)
        steer, override = torch.zeros_like(acc), torch.zeros_like(acc, dtype=torch.bool)
        for e, world in enumerate(worlds):
            world.step_frame(_drive_merger_into_obstacle(world, e, acc, steer, override) if e == 1 else None)
            ramp.add((e, world.vehicles[-1].lane_index))
        tw.step_frame(acc, steer, override)
        errors += _frame_errors(tw, worlds)
    assert max(errors) < 1e-3
    assert {(e, ("k", "b", 0)) for e in (0, 1)} <= ramp  # both mergers drove the sine lane
    merger = [w.vehicles[-1] for w in worlds]
    assert not merger[0].crashed and merger[0].speed < 1.0 and merger[0].lane_index == ("b", "c", 2)  # stopped
    assert merger[1].crashed and not worlds[1].av.crashed


@pytest.mark.slow
def test_every_drawn_merge_road_fits_the_worlds_tables():
    """demos=human draws each merge's lanes and ramp position: 200 episodes' roads (a sine lane's length may round
    just past 80 m, one table point more) reset into one world's lane slots and tables, the obstacle at the end of
    each acceleration lane."""
    from forsim.plain import to_plain

    cfg = compose_cfg("env=merge", "demos=human")
    tw = TorchWorld(cfg.env, batch=50, domain=to_plain(cfg.demos), duration=1.0)
    lanes = set()
    for start in range(0, 200, 50):
        tw.reset(range(start, start + 50))
        lanes |= set(tw.road.valid.sum(1).tolist())
        end = tw.road.position(tw.road.obstacle_lane, tw.road.length.gather(1, tw.road.obstacle_lane))
        assert torch.allclose(end.float(), tw.road.obstacle_xy.float(), atol=1e-3)
    assert lanes == {6, 12}  # 1 and 3 highway lanes: 3 sections of each, the acceleration lane, the ramp's two


def test_merge_scene_export_is_world_scene_on_the_same_state():
    """The merge's Scene from either world: the sine ramp resampled by arc length, the 8 nearest of its 9 lanes."""
    cfg = compose_cfg("env=merge", "world=highway_env")
    world = World(cfg.env, seed=3)
    for _ in range(40):
        world.step_frame()
    assert world.vehicles[-1].lane_index == ("k", "b", 0)
    ids = world.ids()
    expected = world.scene({int(ids[-1]): 0})
    tw = TorchWorld(cfg.env, batch=1, dtype=F64)
    tw.reset([3])
    import_highway_env(world, tw)
    cbv = torch.tensor([[int(ids[-1]), -1]])
    got = tw.scene(cbv)[0]
    _assert_same_scene(got, expected)


def test_neighbour_table_is_highway_envs_neighbour_vehicles():
    """Front and rear vehicles on every lane, for every vehicle, as ``Road.neighbour_vehicles``."""
    rng = np.random.default_rng(1)
    network = RoadNetwork.straight_road_network(lanes=4, length=10000.0)
    keys = network_keys(network)
    cfg = compose_cfg()
    tw = TorchWorld(cfg.env, batch=50, dtype=F64)
    states = []
    for e in range(50):
        road = Road(network, np_random=np.random.RandomState(0))
        vehicles = _random_road_state(rng, road)
        import_vehicles(tw, e, vehicles, keys)
        states.append((road, vehicles))
    t = tw.traffic
    lon, lat = lane_frame(tw.road, t.xy)
    front, rear = T.neighbour_table(t, lon, on_lane(tw.road, lon, lat, T.NEIGHBOUR_MARGIN))
    for e, (road, vehicles) in enumerate(states):
        for k, v in enumerate(vehicles):
            for j, key in enumerate(keys):
                f, r = road.neighbour_vehicles(v, key)
                assert front[e, k, j].item() == (-1 if f is None else vehicles.index(f))
                assert rear[e, k, j].item() == (-1 if r is None else vehicles.index(r))
    assert math.isfinite(float(lon.sum()))


def _batched_env(overrides: tuple[str, ...], batch: int, **kwargs):
    """A float64 ``world=torch`` env of ``batch`` worlds on the config of ``overrides``."""
    from forsim.envs.batched import make_batched_env

    return make_batched_env(compose_cfg(*overrides, "world=torch", "world.dtype=float64"), batch=batch, **kwargs)


@pytest.mark.slow
@pytest.mark.parametrize("env", ["highway", "roundabout", "intersection", "mix"])
def test_batched_env_passes_torchrl_checks_and_two_worlds_agree(env: str):
    """The env on torch worlds, world 0 on seed s, gives the observations, CBV slots, rewards and dones of the env on
    one highway-env world on s (on the junctions: CBVs chosen by conflicts along the routes)."""
    from torchrl.envs.utils import check_env_specs, step_mdp

    from forsim.envs.batched import constant_velocity_action, make_batched_env

    cfg = compose_cfg(f"env={env}", "world=highway_env")
    horizon = int(cfg.model.horizon)
    batched = _batched_env((f"env={env}",), 2, seed=7)
    check_env_specs(batched)
    batched.set_seed(7)  # the check played episodes: start again from seed 7
    single = make_batched_env(cfg, batch=1, seed=7)
    td, btd = single.reset(), batched.reset()
    for _ in range(12):
        td[("agents", "action")] = constant_velocity_action(td, horizon)
        btd[("agents", "action")] = constant_velocity_action(btd, horizon)
        td, btd = single.step(td), batched.step(btd)
        a, b = td["next"][0], btd["next"][0]
        assert torch.allclose(a["scene", "agents"], b["scene", "agents"], atol=1e-4)
        for key in (("agents", "vehicle_id"), ("agents", "mask"), ("agents", "done"), ("agents", "collision"), "done"):
            assert torch.equal(a[key], b[key]), key
        assert torch.allclose(a["agents", "reward"], b["agents", "reward"], atol=1e-4)
        td, btd = single.maybe_reset(step_mdp(td)), batched.maybe_reset(step_mdp(btd))


@pytest.mark.slow
def test_batched_evaluation_logs_what_highway_env_evaluation_logs():
    """The evaluation on world=torch (2 worlds, 3 episodes: a world takes the next seed when its episode ends) writes
    the per-tick log the evaluation on highway-env's worlds writes on the same seeds, row for row (float64 world)."""
    from forsim.envs.batched import make_batched_env
    from forsim.evaluate import run_episodes
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    cfg = compose_cfg("budget=tiny", "world=highway_env")
    torch.manual_seed(0)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model).eval(), cfg.model, mode="greedy")
    seeds = [11, 12, 13]
    expected = run_episodes(make_batched_env(cfg, 1, duration=2.0), policy, seeds, progress=False)
    got = run_episodes(_batched_env(("budget=tiny",), 2, duration=2.0), policy, seeds, progress=False)
    assert got.columns.tolist() == expected.columns.tolist()
    exact = [c for c in expected.columns if expected[c].dtype.kind not in "f"]
    pd.testing.assert_frame_equal(got[exact], expected[exact])
    floats = [c for c in expected.columns if c not in exact]
    np.testing.assert_allclose(got[floats].to_numpy(float), expected[floats].to_numpy(float), atol=1e-4)


def test_world_torch_with_a_scenario_it_does_not_model_is_a_config_error():
    from forsim.config import ConfigError, validate

    with pytest.raises(ConfigError, match="use world=highway_env"):  # a scenario of highway-env's it does not model
        validate(compose_cfg("world=torch", "env.name=racetrack"))
    with pytest.raises(ConfigError, match="world.batch"):
        validate(compose_cfg("world=torch", "world.batch=0"))
    validate(compose_cfg("world=torch"))


@pytest.mark.slow
def test_torchrl_collector_collects_from_every_world_at_once():
    """A TorchRL Collector on BatchedTrafficEnv: batches [E, steps], each world resetting on its own when its
    episode ends (3 s episodes, 8 decision steps of 0.5 s: one reset per world)."""
    from torchrl.collectors import Collector

    from forsim.envs.batched import make_batched_env
    from forsim.models.planner import Planner
    from forsim.policy import TrafficPolicy

    cfg = compose_cfg("world=torch", "env.duration=3")
    env = make_batched_env(cfg, batch=3, seed=3)
    policy = TrafficPolicy(Planner.from_cfg(cfg.model).eval(), cfg.model, mode="sample")
    collector = Collector(env, policy, frames_per_batch=3 * 8, total_frames=3 * 8,
                          auto_register_policy_transforms=False)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch.batch_size == (3, 8)
    assert batch["next", "done"][..., 0].sum(1).tolist() == [1, 1, 1]
    assert batch["next", "agents", "reward"].shape == (3, 8, 2, 1)
    assert batch["agents", "mask"].any()


@pytest.mark.slow
@pytest.mark.parametrize(("env", "demos"), [("highway", "matched"), ("highway", "human"), ("merge", "human"),
                                           ("roundabout", "matched"), ("roundabout", "human"),
                                           ("intersection", "matched"), ("intersection", "human")])
def test_driving_logs_built_on_the_batched_world_are_highway_envs(env: str, demos: str):
    """The driving logs on world=torch: 3 episodes played 2 at a time give build_demos' logs (float64 world), for the
    world's own drivers and for demos=human's drawn roads (highway: 2-5 lanes, 10-40 vehicles; merge: 1 or 3 lanes,
    the ramp after 80-220 m) and drivers (parameters, reaction times, lane wander); the logs' cache key names the
    world that built them."""
    from forsim.demos import batched_episode_logs, batched_logs, build_demos, demos_key, join_episodes
    from forsim.plain import to_plain

    cfg = compose_cfg(f"env={env}", f"demos={demos}", "world=highway_env")
    domain = to_plain(cfg.demos)
    seeds, horizon = [5, 6, 7], int(cfg.model.horizon)
    expected = build_demos(cfg.env, seeds, 4.0, horizon, progress=False, domain=domain)
    got = join_episodes(batched_episode_logs(cfg.env, seeds, 4.0, horizon, batch=2, dtype="float64", progress=False,
                                             domain=domain))
    assert got.batch_size == expected.batch_size
    for key in ("future_valid", "episode", "step", "seed"):
        assert torch.equal(got[key], expected[key]), key
    assert torch.allclose(got["future"], expected["future"], atol=1e-4)
    for name in ("agents", "lanes", "lane_s0"):
        assert torch.allclose(getattr(got["scene"], name), getattr(expected["scene"], name), atol=1e-4), name
    for name in ("agent_valid", "role", "agent_id", "lane_valid", "agent_route"):
        assert torch.equal(getattr(got["scene"], name), getattr(expected["scene"], name)), name
    torch_cfg = compose_cfg(f"env={env}", f"demos={demos}", "world=torch")
    assert batched_logs(torch_cfg) and demos_key(torch_cfg)["world"] == {"name": "torch", "dtype": "float32"}
    assert "world" not in demos_key(cfg)


@pytest.mark.slow
def test_fine_tuning_collects_from_several_worlds_at_once(tiny_pretrained, cache_dir, tmp_path, one_thread):
    """world=torch: an iteration collects budget.finetune.torch_worlds windows side by side; each row's step indexes
    the concatenated steps, whose scene holds the row's CBV; the group advantages come from one forward simulation."""
    from forsim.finetune import FineTuner

    cfg = compose_cfg("budget=tiny", "world=torch", f"cache_dir={cache_dir}")  # rift: group advantages too
    tuner = FineTuner(cfg, tiny_pretrained, tmp_path, progress=False)
    batch = tuner.collect(0)
    assert batch.batch_size == (2, 4)  # 8 steps from 2 worlds
    rows, steps = tuner.rows(batch)
    assert steps.batch_size == (8,) and len(rows) == int(batch["agents", "mask"].sum())
    scene = steps["scene"]
    role = scene.role[rows["step"], rows["agent_index"]]
    assert (role == 1).all()  # ROLE_CBV: every row's agent is a CBV of its own step's scene
    assert set((rows["step"] // 4).tolist()) <= {0, 1}
    assert rows["group_advantage"].shape == rows["valid"].shape  # one forward simulation over both worlds' rows
    none = tuner.hook.simulate(scene[:0], rows["agent_index"][:0], rows["candidates"][:0], rows["valid"][:0])
    assert none[0].shape == (0, rows["valid"].shape[1])  # a window without a CBV has nothing to simulate
