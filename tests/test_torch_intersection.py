"""The intersection in the batched torch world against highway-env's ``intersection-v0`` (issue 27, item 1).

Reset replays ``IntersectionEnv._make_vehicles`` draw for draw, including its 3 s of traffic before the challenger and
the AV and the removal of the vehicles near the AV; whole episodes from the same seed follow highway-env's
``RegulatedRoad`` (who yields, and when), its departures at the exits and its arrivals after each decision step.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from forsim.envs.torch_world import TorchWorld
from forsim.envs.world import World
from tests.conftest import compose_cfg
from tests.test_torch_roundabout import play_side_by_side, routes_equal, stepped_pair
from tests.test_torch_world import _positions, _same_start

F64 = torch.float64
SEEDS = list(range(8))


def _alive_ids_equal(tw: TorchWorld, worlds: list[World]) -> None:
    """The vehicles on the road are highway-env's, id for id (arrivals in the same slots, departures gone)."""
    for e, world in enumerate(worlds):
        ids, _ = _positions(world)
        assert sorted(tw.traffic.alive[e].nonzero()[:, 0].tolist()) == sorted(ids), e


def test_intersection_reset_is_highway_envs_draw_for_draw():
    """``reset(seed)`` gives highway-env's state after its reset for 8 seeds: the first vehicles after 3 s of traffic
    (positions to 1e-9 m), the challenger, the AV on its route to o1 at 10 m/s (target 9 m/s), the vehicles near it
    removed, each vehicle's lane, heading, route, IDM constants and timer."""
    tw, worlds = _same_start(compose_cfg("env=intersection"), SEEDS)
    _alive_ids_equal(tw, worlds)
    routes_equal(tw, worlds, "intersection")
    for e, world in enumerate(worlds):
        for v in world.vehicles:
            n = world._id(v)
            assert tw.traffic.distance_wanted[e, n].item() == v.DISTANCE_WANTED
            assert tw.traffic.comfort_acc_min[e, n].item() == v.COMFORT_ACC_MIN
            assert bool(tw.yielding[e, n]) == bool(getattr(v, "is_yielding", False))
    assert tw.traffic.target_speed[:, 0].tolist() == [9.0] * len(SEEDS)


@pytest.mark.slow
@pytest.mark.parametrize("drive_cbv", [False, True])
def test_whole_intersection_episodes_from_the_same_seed(drive_cbv: bool):
    """Every vehicle's trajectory stays within 1e-3 m of highway-env's for the whole 15 s episode on 8 seeds, with the
    same vehicles on the road at every frame (arrivals, departures) and the same yielding ones; with a CBV braked for
    3 s and handed back."""

    def check(tw, worlds):
        _alive_ids_equal(tw, worlds)
        for e, world in enumerate(worlds):
            for v in world.vehicles:
                assert bool(tw.yielding[e, world._id(v)]) == bool(getattr(v, "is_yielding", False)), e

    play_side_by_side("intersection", drive_cbv, check)


@pytest.mark.parametrize("seed, frames", [(0, 0), (1, 40), (2, 90), (5, 140)])
def test_intersection_scene_export_is_world_scene_on_the_same_state(seed: int, frames: int):
    """The Scene from either world on one intersection state: the 20 lanes, the turns' arcs, the successors without
    the exits' U-turns, the other branches at each approach, every agent's route lanes."""
    from tests.test_torch_world import _assert_same_scene

    world, tw = stepped_pair(seed, frames, "intersection")
    ids = world.ids()
    cbv = int(ids[1])
    expected = world.scene({cbv: 0})
    got = tw.scene(torch.tensor([[cbv, -1]]))[0]
    _assert_same_scene(got, expected)
    np.testing.assert_allclose(tw.route_paths(5.0, 0.5, 2.0)[0, ids].numpy(), world.route_paths(ids, 5.0, 0.5, 2.0),
                               atol=1e-6)


def test_frames_on_the_vehicles_on_the_road_only_change_nothing(monkeypatch):
    """A frame's pairwise steps run on the vehicles on the road (``on_road_first``: ~10 of the intersection's 41 slots);
    40 float64 frames of 8 worlds, with a decision step's departures and arrivals, equal the frames on every slot
    bit for bit."""
    import forsim.envs.torch_world as tw_module

    cfg = compose_cfg("env=intersection")
    states = []
    for share in (tw_module.COMPACT_SHARE, 0.0):  # 0: every slot
        monkeypatch.setattr(tw_module, "COMPACT_SHARE", share)
        tw = TorchWorld(cfg.env, batch=len(SEEDS), dtype=F64)
        tw.reset(SEEDS)
        kept = tw_module.on_road_first(tw.traffic.alive)
        for _ in range(40):
            tw.step_frame()
        states.append((kept, tw.traffic, tw.yielding))
    (kept, compact, yielding), (everything, full, full_yielding) = states
    assert everything is None and kept is not None and kept.shape[1] < tw.capacity / 2
    on_road = tw.traffic.alive[0].nonzero()[:, 0]
    assert kept[0, :len(on_road)].tolist() == sorted(kept[0, :len(on_road)].tolist())  # slot order kept
    for name in ("x", "y", "yaw", "speed", "lane", "target_lane", "target_speed", "crashed", "alive", "route_head"):
        assert torch.equal(getattr(compact, name), getattr(full, name)), name
    assert torch.equal(yielding, full_yielding)


def _state_differences(a: TorchWorld, b: TorchWorld) -> list[str]:
    """The names of the state entries (tensors of STATE, HISTORY, the drivers' and the host's) that differ."""
    from tensordict import TensorDictBase

    def leaves(x):
        if hasattr(x, "to_tensordict"):
            x = x.to_tensordict()
        if isinstance(x, TensorDictBase):
            return dict(x.items(include_nested=True, leaves_only=True))
        return {"": x}

    bad = []
    for name in (*a.STATE, *a.HISTORY):
        ours, theirs = leaves(getattr(a, name)), leaves(getattr(b, name))
        bad += [f"{name}{key}" for key in ours if not torch.equal(ours[key], theirs[key])]
    if a.drivers is not None:
        drivers = a.drivers.STATE
        bad += [f"drivers.{n}" for n in drivers if not torch.equal(getattr(a.drivers, n), getattr(b.drivers, n))]
    bad += [n for n in ("curved", "circular_any") if getattr(a.road, n) != getattr(b.road, n)]
    bad += ["_configs"] if a._configs != b._configs else []
    return bad


@pytest.mark.parametrize("env, dtype, domain", [
    ("intersection", torch.float64, False),
    pytest.param("mix", torch.float32, True, marks=pytest.mark.slow),
])
def test_episodes_started_from_the_reset_pool_are_those_started_in_place(env, dtype, domain):
    """The intersection's worlds start their episodes ahead, RESET_POOL at a time, and copy them in: after resets of
    all worlds, of one, and of two (one seed from the pool, one not), and 20 frames on, every state tensor equals a
    world's that starts each episode itself (on the mix, with the human drivers' domain)."""
    from forsim.plain import to_plain

    cfg = compose_cfg(f"env={env}", *(["demos=human"] if domain else []))
    kwargs = {"dtype": dtype, "domain": to_plain(cfg.demos) if domain else None}
    pooled, fresh = TorchWorld(cfg.env, batch=4, **kwargs), TorchWorld(cfg.env, batch=4, **kwargs)
    assert pooled.reset_pool > 0
    fresh.reset_pool = 0
    for seeds, envs, ahead in (([10, 11, 12, 13], None, None), ([14], [2], 16), ([40, 15], [0, 3], 41)):
        pooled.reset(seeds, envs)
        fresh.reset(seeds, envs)
        assert _state_differences(pooled, fresh) == [], seeds
        assert ahead is None or ahead in pooled._pool_index  # started ahead: the seeds after 14, after 40
    assert pooled.reset_pool == 4  # a pool of at most E worlds
    for _ in range(20):
        pooled.step_frame()
        fresh.step_frame()
    assert _state_differences(pooled, fresh) == []
