"""The roundabout in the batched torch world against highway-env's ``roundabout-generic-v0`` (issue 27, item 1).

Spawning replayed draw for draw (positions, headings, lanes, routes, IDM exponents, timers, target speeds); whole
episodes from the same seed, each vehicle on its route through the ring's circular lanes (``follow_road`` with a
route, MOBIL's planned-lane rule); a CBV driven off its route and handed back plans its route again as
``World.step_frame`` does.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forsim.envs.torch_world import TorchWorld, routing
from forsim.envs.world import World
from tests.conftest import compose_cfg
from tests.test_torch_world import _frame_errors, _positions, _same_start

F64 = torch.float64
SEEDS = list(range(8))


def routes_equal(tw: TorchWorld, worlds: list[World], scenario: str = "roundabout") -> None:
    """Every vehicle's remaining route (from its head on) is highway-env's ``vehicle.route``."""
    for e, world in enumerate(worlds):
        routes = routing(scenario, tw._configs[e])
        for v in world.vehicles:
            n = world._id(v)
            head = int(tw.traffic.route_head[e, n])
            got = [r for r in tw.traffic.route[e, n, head:].tolist() if r >= 0]
            assert got == [routes.edge_index[tuple(r[:2])] for r in v.route], (e, n)


def test_roundabout_spawn_is_highway_envs_draw_for_draw():
    """``reset(seed)`` gives highway-env's initial state for 8 seeds: the vehicles, their lanes, headings, IDM
    exponents, timers and target speeds (the AV's 8 m/s, the nearest of RoundaboutEnv's action speeds), and each
    vehicle's planned route to its drawn exit."""
    tw, worlds = _same_start(compose_cfg("env=roundabout"), SEEDS)
    for e, world in enumerate(worlds):
        ids, _ = _positions(world)
        np.testing.assert_allclose(tw.traffic.yaw[e, ids].numpy(), [v.heading for v in world.vehicles], atol=1e-12)
    routes_equal(tw, worlds)
    assert tw.traffic.target_speed[:, 0].tolist() == [8.0] * len(SEEDS)


def play_side_by_side(scenario: str, drive_cbv: bool, check=None) -> float:
    """Whole episodes of ``scenario`` on ``SEEDS`` in highway-env and in a float64 torch world, frame by frame, the
    routes checked equal at every frame (and ``check(tw, worlds)`` if given); with ``drive_cbv``, vehicle 1 is braked
    at -4 m/s^2 for 3 s (frames 20-49, while it is on the road) and then handed back. Returns the largest position
    difference [m] of any frame, asserting it stays below 1e-3 m (naming the first frame that does not)."""
    cfg = compose_cfg(f"env={scenario}")
    tw, worlds = _same_start(cfg, SEEDS)
    cbv = 1
    errors = []
    for frame in range(round(cfg.env.duration / cfg.env.dt)):
        acc = torch.zeros(len(SEEDS), tw.capacity, dtype=F64)
        steer, override = torch.zeros_like(acc), torch.zeros_like(acc, dtype=torch.bool)
        driven = drive_cbv and 20 <= frame < 50
        for e, world in enumerate(worlds):
            controls = None
            if driven and cbv in world.ids():
                controls = {cbv: (-4.0, 0.0)}
                acc[e, cbv], override[e, cbv] = -4.0, True
            world.step_frame(controls)
        tw.step_frame(acc, steer, override)
        if check is not None:
            check(tw, worlds)
        errors.append(max(_frame_errors(tw, worlds)))
        routes_equal(tw, worlds, scenario)
    first = next((k for k, err in enumerate(errors) if err >= 1e-3), None)
    assert first is None, f"frame {first}: {errors[first]:.3g} m apart"
    return max(errors)


@pytest.mark.slow
@pytest.mark.parametrize("drive_cbv", [False, True])
def test_whole_roundabout_episodes_from_the_same_seed(drive_cbv: bool):
    """Every vehicle's trajectory stays within 1e-3 m of highway-env's for the whole 20 s episode, on 8 seeds, with
    the routes equal at every frame (heads popped at the same lane ends); with a CBV braked hard for 3 s and then
    handed back, which plans its route again from where it is."""
    play_side_by_side("roundabout", drive_cbv)


def stepped_pair(seed: int, frames: int, scenario: str = "roundabout") -> tuple[World, TorchWorld]:
    """highway-env's ``scenario`` and a float64 torch world, both from ``seed`` and ``frames`` frames on (the torch
    world imported from highway-env's state, so that the checks below read one state)."""
    from forsim.envs.torch_world import import_highway_env

    cfg = compose_cfg(f"env={scenario}", "world=highway_env")
    world = World(cfg.env, seed=seed)
    for _ in range(frames):
        world.step_frame()
    tw = TorchWorld(cfg.env, batch=1, dtype=F64)
    tw.reset([seed])
    import_highway_env(world, tw)
    return world, tw


@pytest.mark.parametrize("seed, frames", [(0, 0), (1, 40), (2, 90), (5, 140)])
def test_roundabout_scene_export_is_world_scene_on_the_same_state(seed: int, frames: int):
    """The Scene from either world on one roundabout state: the ring's arcs resampled by arc length, the 24 nearest
    lanes, the successors and the other branches at each node, and every agent's route lanes."""
    from tests.test_torch_world import _assert_same_scene

    world, tw = stepped_pair(seed, frames)
    ids = world.ids()
    cbv = int(ids[1])
    expected = world.scene({cbv: 0})
    got = tw.scene(torch.tensor([[cbv, -1]]))[0]
    _assert_same_scene(got, expected)
    assert int((got.lane_branches >= 0).sum()) > 0  # the ring's exits are exported
    assert int((got.agent_route >= 0).sum(-1).max()) > 1


@pytest.mark.parametrize("seed, frames", [(0, 0), (3, 60), (4, 120)])
def test_route_paths_are_world_route_paths(seed: int, frames: int):
    """``TorchWorld.route_paths`` (the CBV selection's paths at junctions) are ``World.route_paths``: along each
    vehicle's route through the ring and out of it, at its speed (at least 2 m/s), 5 s at 0.5 s."""
    world, tw = stepped_pair(seed, frames)
    ids = world.ids()
    expected = world.route_paths(ids, 5.0, 0.5, 2.0)
    got = tw.route_paths(5.0, 0.5, 2.0)[0, ids]
    np.testing.assert_allclose(got.numpy(), expected, atol=1e-6)


def test_every_drawn_roundabout_road_fits_the_worlds_tables():
    """demos=human draws each roundabout's ring radius (16, 24 or 28 m) and lanes (1 or 2): a smaller ring has longer
    lanes to table (72 points at 16 m and one lane, 55 at 28 m and two), so the world sizes its tables by every
    extreme road, not by the largest draws; 100 episodes' roads reset into one world and keep their lengths."""
    from forsim.envs.torch_world import road_arrays
    from forsim.plain import to_plain

    cfg = compose_cfg("env=roundabout", "demos=human")
    tw = TorchWorld(cfg.env, batch=50, domain=to_plain(cfg.demos), duration=1.0)
    assert tw.table_points > road_arrays("roundabout", tw.kinds[0].largest)["arc_s"].shape[1]
    radii = set()
    for start in range(0, 100, 50):
        tw.reset(range(start, start + 50))
        radii |= {tw._configs[e]["roundabout_radius"] for e in range(50)}
        for e in range(0, 50, 7):
            own = road_arrays("roundabout", tw._configs[e])
            n = int(own["valid"].sum())
            assert torch.allclose(tw.road.length[e, :n].double(), torch.as_tensor(own["length"][:n]).double())
    assert radii == {16, 24, 28}
