"""The traffic world: CBV selection on hand-made positions, and the TorchRL env on one highway-env world."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from highway_env.vehicle.objects import Obstacle
from torchrl.envs.utils import check_env_specs, step_mdp

from forsim.config import compose
from forsim.envs.batched import BatchedTrafficEnv, constant_velocity_action, make_batched_env
from forsim.envs.cbv import FREE, CBVSelector, criticality, eligible

from .conftest import junctions, scenarios

# ---------------------------------------------------------------------------------------------------------
# CBV selection (plain tensors, one world: slot 0 is the AV). The AV sits at the origin heading +x at 25 m/s;
# lanes are 4 m wide.

AV_VEL = (25.0, 0.0)


def _t(x, dtype=torch.float64):
    return torch.as_tensor(np.asarray(x), dtype=dtype)


def _one_world(xy, vel=None):
    """One world ``[1, N]``: the AV at the origin (slot 0), then the vehicles ``xy [M, 2]`` in slots 1 .. M."""
    xy = np.concatenate([np.zeros((1, 2)), np.asarray(xy, dtype=float)])
    vel = np.tile(AV_VEL, (len(xy), 1)) if vel is None else np.concatenate([[AV_VEL], np.asarray(vel, dtype=float)])
    return _t(xy)[None], _t(vel)[None]


def _select(selector, xy, vel=None, available=None, skip=None):
    """The selector's slots after ``fill`` on one world, as vehicle numbers (1 .. M, FREE where empty)."""
    xy_, vel_ = _one_world(xy, vel)
    avail = np.ones(len(xy), bool) if available is None else np.asarray(available)
    avail = torch.as_tensor(np.concatenate([[False], avail]))[None]
    return selector.fill(xy_, vel_, torch.zeros(1, dtype=torch.float64), avail, skip)[0].tolist()


def _release(selector, xy, crashed=None, offroad=None, alive=None):
    xy_, _ = _one_world(xy)
    n = len(xy) + 1

    def flag(x, default):
        return torch.as_tensor(np.concatenate([[False], x]) if x is not None else np.full(n, default))[None]

    alive_ = torch.as_tensor(np.concatenate([[True], alive]) if alive is not None else np.ones(n, bool))[None]
    return selector.release(xy_, alive_, flag(crashed, False), flag(offroad, False))[0]


def test_eligibility_ahead_or_adjacent_within_radius():
    xy = np.array(
        [
            [20.0, 0.0],  # same lane ahead: yes
            [-20.0, 0.0],  # same lane behind: no
            [-20.0, 4.0],  # left lane behind: yes
            [30.0, -4.0],  # right lane ahead: yes
            [10.0, 8.0],  # two lanes over: no
            [70.0, 0.0],  # beyond the 60 m radius: no
            [10.0, 4.0],  # adjacent but not available (e.g. crashed): no
        ]
    )
    available = torch.tensor([1, 1, 1, 1, 1, 1, 0], dtype=torch.bool)
    ok = eligible(_t(xy), _t(0.0), available, radius=60.0)
    assert ok.tolist() == [True, False, True, True, False, False, False]
    # The frame follows the lane heading: the same layout rotated by 90 degrees gives the same answer.
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])
    assert eligible(_t(xy @ rot.T), _t(np.pi / 2), available, radius=60.0).tolist() == ok.tolist()
    # Batched: each world reads its own heading.
    both = eligible(torch.stack([_t(xy), _t(xy @ rot.T)]), _t([0.0, np.pi / 2]), available.expand(2, -1), 60.0)
    assert both.tolist() == [ok.tolist(), ok.tolist()]


def test_criticality_ranks_closer_and_closing_vehicles_higher():
    # Same relative speed: the nearer one is more critical.
    near, far = criticality(_t([[10.0, 0.0], [40.0, 0.0]]), torch.zeros(2, 2, dtype=torch.float64))
    assert near > far
    assert near == pytest.approx(math.exp(-1.0))  # t_ca = 0, d_ca = 10 m
    # Same distance: the one closing in (slower, ahead) beats the one pulling away (faster, ahead).
    closing, leaving = criticality(_t([[30.0, 0.0], [30.0, 0.0]]), _t([[-10.0, 0.0], [10.0, 0.0]]))
    assert closing > leaving
    assert closing == pytest.approx(math.exp(-3.0 / 2.0))  # it reaches the AV in 3 s: d_ca = 0, t_ca = 3 s
    # A vehicle cutting across towards the AV's path beats one driving parallel at the same distance.
    cutting, parallel = criticality(_t([[20.0, 4.0], [20.0, 4.0]]), _t([[-10.0, -2.0], [0.0, 0.0]]))
    assert cutting > parallel
    assert torch.all(criticality(torch.randn(50, 2, dtype=torch.float64) * 30, torch.zeros(50, 2)) <= 1.0)


def test_selection_fills_by_score_and_keeps_slots():
    sel = CBVSelector(1, n_cbv=2, radius=60.0, release_radius=80.0)
    # vehicles 1, 2, 3: ahead at 40 m, 15 m (adjacent), 25 m (same lane).
    assert _select(sel, [[40.0, 0.0], [15.0, 4.0], [25.0, 0.0]]) == [2, 3]
    # Vehicle 1 comes closest now, but held slots are not reshuffled.
    assert _select(sel, [[5.0, 0.0], [30.0, 4.0], [50.0, 0.0]]) == [2, 3]


def test_release_on_distance_crash_offroad_vanish_then_refill_next_step():
    sel = CBVSelector(1, n_cbv=2, radius=60.0, release_radius=80.0)
    xy = np.array([[10.0, 0.0], [20.0, 4.0], [40.0, -4.0]])
    assert _select(sel, xy) == [1, 2]

    # Between the two radii: kept.
    assert not _release(sel, [[70.0, 0.0], [20.0, 4.0], [40.0, -4.0]]).any()
    # Beyond the release radius: slot 0 freed, and left empty for this step when skipped.
    xy_far = np.array([[90.0, 0.0], [20.0, 4.0], [40.0, -4.0]])
    freed = _release(sel, xy_far)
    assert freed.tolist() == [True, False]
    assert _select(sel, xy_far, skip=freed[None]) == [FREE, 2]
    # Next step: refilled by the remaining eligible vehicle (1 is out of radius).
    assert _select(sel, xy_far) == [3, 2]

    assert _release(sel, xy_far, crashed=[False, True, False]).tolist() == [False, True]
    assert _release(sel, xy_far, offroad=[False, False, True]).tolist() == [True, False]
    assert sel.slots[0].tolist() == [FREE, FREE]

    _select(sel, xy)
    # Vehicle 2 disappears (e.g. removed from the road): its slot no longer holds a vehicle.
    assert _release(sel, xy, alive=[True, False, True]).tolist() == [False, True]


def test_each_world_selects_from_its_own_row():
    """200 random straight-road worlds selected together give each world's selection alone (release and fill)."""
    rng = np.random.default_rng(3)
    E, N, n = 200, 12, 2
    lanes_y = rng.choice([0.0, 4.0, 8.0, 12.0], (E, N)) + rng.normal(0, 0.5, (E, N))
    xy = _t(np.stack([rng.uniform(-80, 80, (E, N)), lanes_y], -1))
    vel = _t(np.stack([rng.uniform(15, 30, (E, N)), rng.normal(0, 0.5, (E, N))], -1))
    available = torch.as_tensor(rng.random((E, N)) < 0.9)
    available[:, 0] = False
    crashed, offroad = torch.as_tensor(rng.random((E, N)) < 0.1), torch.as_tensor(rng.random((E, N)) < 0.05)
    held = np.where(rng.random((E, n)) < 0.5, rng.integers(1, N, (E, n)), FREE)
    held[:, 1] = np.where(held[:, 1] == held[:, 0], FREE, held[:, 1])
    alive = torch.ones(E, N, dtype=torch.bool)
    yaw = _t(rng.uniform(-0.1, 0.1, E))
    together = CBVSelector(E, n, 60.0, 80.0)
    together.slots = torch.tensor(held)
    freed = together.release(xy, alive, crashed, offroad)
    slots = together.fill(xy, vel, yaw, available, freed)
    assert (slots != FREE).sum() > E // 2  # most worlds choose someone
    for e in range(0, E, 7):
        alone = CBVSelector(1, n, 60.0, 80.0)
        alone.slots = torch.tensor(held[e:e + 1])
        f = alone.release(xy[e:e + 1], alive[e:e + 1], crashed[e:e + 1], offroad[e:e + 1])
        alone.fill(xy[e:e + 1], vel[e:e + 1], yaw[e:e + 1], available[e:e + 1], f)
        assert freed[e].tolist() == f[0].tolist()
        assert slots[e].tolist() == alone.slots[0].tolist(), e


def test_selector_rejects_bad_config():
    with pytest.raises(ValueError, match="n_cbv"):
        CBVSelector(1, n_cbv=0, radius=60.0, release_radius=80.0)
    with pytest.raises(ValueError, match="cbv_release_radius"):
        CBVSelector(1, n_cbv=2, radius=60.0, release_radius=50.0)


# ---------------------------------------------------------------------------------------------------------
# The env on one highway-env world (world=highway_env, E = 1; few vehicles, short episodes).


def _env(scenario: str = "highway", *overrides: str, **kwargs) -> BatchedTrafficEnv:
    cfg = compose([f"env={scenario}", "model.horizon=20", *overrides])
    return make_batched_env(cfg, batch=1, world="highway_env", **kwargs)


def _world(env: BatchedTrafficEnv):
    """The env's one highway-env ``World``."""
    return env.world.worlds[0]


def _lane_plan(env: BatchedTrafficEnv, speed: dict[int, float]) -> torch.Tensor:
    """``[1, n, T, 6]``: each held CBV drives along its lane's centre line at ``speed[vehicle id]``, from where
    it is now (highway-env's own lane geometry, re-planned every decision step)."""
    world = _world(env)
    by_id = dict(zip(world.ids().tolist(), world.vehicles, strict=True))
    plan = torch.zeros(1, env.n_cbv, env.horizon, 6)
    for k, vid in enumerate(env.selector.slots[0].tolist()):
        if vid < 0:
            continue
        v = by_id[vid]
        s0 = v.lane.local_coordinates(v.position)[0]
        for t in range(env.horizon):
            s = s0 + speed.setdefault(vid, v.speed) * (t + 1) * env.dt
            x, y = v.lane.position(s, 0.0)
            yaw = v.lane.heading_at(s)
            c, si = np.cos(yaw), np.sin(yaw)
            plan[0, k, t] = torch.tensor([x, y, c, si, speed[vid] * c, speed[vid] * si])
    return plan


def _slot0(env: BatchedTrafficEnv) -> int:
    return int(env.selector.slots[0, 0])


@pytest.mark.parametrize("scenario", [s for s in scenarios() if s not in junctions()])  # junctions: test_junctions
def test_check_env_specs(scenario):
    env = _env(scenario, "env.highway.vehicles_count=6")
    check_env_specs(env, seed=0, break_when_any_done="both")
    td = env.reset()
    assert td.get(("agents", "mask")).shape == (1, env.n_cbv)
    assert td.get(("scene", "agents")).shape[-1] == 8
    # Slot -> Scene row is recoverable from the Scene's own cbv_slot field.
    index, cbv_slot = td.get(("agents", "agent_index"))[0], td.get(("scene", "cbv_slot"))[0]
    for k in range(env.n_cbv):
        if td.get(("agents", "mask"))[0, k]:
            assert cbv_slot[index[k]] == k
            assert td.get(("scene", "agent_id"))[0, index[k]] == td.get(("agents", "vehicle_id"))[0, k]
        else:
            assert not (cbv_slot == k).any()


def test_same_seed_same_observations_different_seed_different():
    env = _env("highway", "env.highway.vehicles_count=6", "env.duration=5")

    def run(seed):
        env.set_seed(seed)
        td = env.reset()
        first = td.clone()
        for _ in range(3):
            td.set(("agents", "action"), constant_velocity_action(td, env.horizon))
            td = step_mdp(env.step(td))
        return first, td

    a0, a3 = run(3)
    b0, b3 = run(3)
    c0, _ = run(4)
    assert (a0 == b0).all() and (a3 == b3).all()
    assert not torch.equal(a0.get(("scene", "agents")), c0.get(("scene", "agents")))


def test_constant_velocity_action_keeps_each_cbvs_speed_and_heading():
    env = _env("highway", "env.highway.vehicles_count=6", "env.duration=5")
    td = env.reset()
    plan = constant_velocity_action(td, env.horizon, env.dt)  # [1, n, T, 6]
    assert plan.shape == (1, env.n_cbv, env.horizon, 6)
    for k in range(env.n_cbv):
        if not td["agents", "mask"][0, k]:
            assert not plan[0, k].any()
            continue
        v = _world(env).vehicle(int(td["agents", "vehicle_id"][0, k]))
        due = env.dt * torch.arange(1, env.horizon + 1)
        c, s = math.cos(v.heading), math.sin(v.heading)
        assert torch.allclose(plan[0, k, :, 0], torch.tensor(v.position[0] + v.speed * c * due).float(), atol=1e-3)
        assert torch.allclose(plan[0, k, :, 1], torch.tensor(v.position[1] + v.speed * s * due).float(), atol=1e-3)
        assert torch.allclose(plan[0, k, :, 4], torch.tensor(v.speed * c).float().expand(env.horizon), atol=1e-4)


def test_cbv_tracking_a_lane_plan_keeps_lane_and_speed():
    # Release only on infractions so that one CBV is held for the whole 10 s.
    env = _env("highway", "env.highway.vehicles_count=5", "env.duration=12", cbv_release_radius=1e4, seed=1)
    td = env.reset()
    vid = _slot0(env)
    assert vid > 0
    v = _world(env).vehicle(vid)
    lane = v.lane_index
    # Start it off the plan: 0.3 m left of the centre line, 0.02 rad off, planned 0.8 m/s faster.
    v.position = v.lane.position(v.lane.local_coordinates(v.position)[0], 0.3)
    v.heading += 0.02
    speed: dict[int, float] = {vid: v.speed + 0.8}
    worst_lat = worst_dv = 0.0
    for _ in range(20):  # 10 s at 0.5 s
        td.set(("agents", "action"), _lane_plan(env, speed))
        td = env.step(td)
        nxt = td.get("next")
        assert _slot0(env) == vid and not nxt.get(("agents", "done"))[0, 0]
        lat = v.lane.local_coordinates(v.position)[1]
        worst_lat = max(worst_lat, abs(lat))
        worst_dv = max(worst_dv, abs(v.speed - speed[vid]))
        assert v.lane_index == lane and v.on_road and not v.crashed
        assert abs(nxt.get(("agents", "distance"))[0, 0, 0] - speed[vid] * 0.5) < 0.5
        td = step_mdp(td)
    assert worst_lat < 0.5, worst_lat
    assert worst_dv < 1.0, worst_dv
    assert abs(lat) < 0.1 and abs(v.speed - speed[vid]) < 0.2  # and it has converged
    print(f"CBV lane plan over 10 s: max |lateral offset| {worst_lat:.3f} m, max |speed error| {worst_dv:.3f} m/s")


def test_slot_freed_on_collision_and_refilled():
    env = _env("highway", "env.highway.vehicles_count=10", "env.duration=10", "reward=sparse", seed=0)
    td = env.reset()
    vid = _slot0(env)
    world = _world(env)
    v = world.vehicle(vid)
    # A stopped obstacle 25 m ahead of the CBV on its lane; the CBV is told to keep its speed.
    s = v.lane.local_coordinates(v.position)[0]
    world.road.objects.append(Obstacle(world.road, v.lane.position(s + 25.0, 0.0)))
    speed: dict[int, float] = {}
    for step in range(10):  # noqa: B007 - read after the loop
        td.set(("agents", "action"), _lane_plan(env, speed))
        # As TorchRL's collectors step: a slot's done triggers a reset of that slot only.
        td, td_next = env.step_and_maybe_reset(td)
        nxt = td.get("next")
        if nxt.get(("agents", "done"))[0, 0]:
            break
        td = td_next
    else:
        pytest.fail("the CBV never collided")
    assert step <= 4
    assert v.crashed
    assert nxt.get(("agents", "collision"))[0, 0, 0] and nxt.get(("agents", "terminated"))[0, 0, 0]
    # The sparse reward: the collision counts once, at the frame it happens.
    assert nxt.get(("agents", "reward"))[0, 0, 0] == env.reward_model.weights["collision"]
    assert not nxt.get(("agents", "mask"))[0, 0] and nxt.get(("agents", "agent_index"))[0, 0] == -1
    assert not nxt.get("done").any()
    # The slot's done made TorchRL ask for a reset of that slot only: the episode goes on.
    td = td_next
    assert td.get(("scene", "time"))[0] == nxt.get(("scene", "time"))[0] == 0.5 * (step + 1)
    assert (td.get(("scene", "agents")) == nxt.get(("scene", "agents"))).all()
    # Slot 0 stays empty in that observation and is refilled by another vehicle on a later step.
    for _ in range(10):
        td.set(("agents", "action"), constant_velocity_action(td, env.horizon))
        td, td_next = env.step_and_maybe_reset(td)
        assert not td.get(("next", "done")).any()
        td = td_next
        if td.get(("agents", "mask"))[0, 0]:
            break
    else:
        pytest.fail("slot 0 was never refilled")
    assert int(td.get(("agents", "vehicle_id"))[0, 0]) not in (vid, -1)


def test_released_cbv_goes_back_to_idm_in_its_current_lane():
    env = _env("highway", "env.highway.vehicles_count=6", "env.n_cbv=1", seed=2)
    td = env.reset()
    vid = _slot0(env)
    world = _world(env)
    v = world.vehicle(vid)
    start_lane = v.lane_index
    side = -1 if start_lane[2] > 0 else 1  # towards an existing neighbour lane
    target = (start_lane[0], start_lane[1], start_lane[2] + side)
    lane = world.road.network.get_lane(target)
    for _ in range(6):  # 3 s: drive into the neighbour lane's centre line at constant speed
        s0 = lane.local_coordinates(v.position)[0]
        s = s0 + v.speed * env.dt * torch.arange(1, env.horizon + 1, dtype=torch.float64).numpy()
        xy = np.array([lane.position(float(u), 0.0) for u in s])
        plan = np.zeros((1, 1, env.horizon, 6))
        plan[0, 0, :, :2], plan[0, 0, :, 2], plan[0, 0, :, 4] = xy, 1.0, v.speed
        td.set(("agents", "action"), torch.tensor(plan, dtype=torch.float32))
        td = step_mdp(env.step(td))
    assert v.lane_index == target
    # Release it (shrink the neighbourhood), then let one step run without a plan for it. MOBIL is off for
    # it, so that only a stale lane target (the lane it started in) could pull it back.
    v.enable_lane_change = False
    env.selector.radius = env.selector.release_radius = 1.0
    td = step_mdp(env.step(td))
    assert not td.get(("agents", "mask"))[0, 0]
    td = step_mdp(env.step(td))
    assert v.target_lane_index == v.lane_index == target
    assert abs(lane.local_coordinates(v.position)[1]) < 0.5


def test_dense_reward_of_a_clean_lane_following_step():
    # reward=dense (the default): a CBV on its lane centre at constant speed earns, per frame, lane
    # alignment 0.5 * 0.25, centring 0.6 * 0.05 / exp(-0.5), velocity 0.1 * v and time -0.1.
    env = _env("highway", "env.highway.vehicles_count=5", "env.duration=12", cbv_release_radius=1e4, seed=1)
    assert env.reward_model.name == "dense"
    td = env.reset()
    vid = _slot0(env)
    v = _world(env).vehicle(vid)
    speed = {vid: v.speed}
    for _ in range(6):  # let the PID settle on the centre line
        td.set(("agents", "action"), _lane_plan(env, speed))
        td = step_mdp(env.step(td))
    td.set(("agents", "action"), _lane_plan(env, speed))
    reward = env.step(td).get(("next", "agents", "reward"))[0, 0, 0].item()
    per_frame = 0.5 * 0.25 + 0.6 * 0.05 / math.exp(-0.5) + 0.1 * speed[vid] - 0.1
    assert reward == pytest.approx(5 * per_frame, rel=0.02)


@pytest.mark.slow
def test_cbv_control_idm_leaves_the_cbvs_to_the_worlds_idm():
    """algo=idm: slots are held as usual, but no override is applied: the world evolves exactly as one that
    nothing drives, whatever the action says; the policy's own control moves the CBVs elsewhere."""
    from forsim.envs.world import World

    def run(cbv_control):
        env = _env("highway", "env.highway.vehicles_count=8", "env.duration=4", cbv_control=cbv_control)
        env.set_seed(11)
        td = env.reset()
        held, states = 0, []
        while True:
            plan = constant_velocity_action(td, env.horizon)
            plan[..., 1] += 3.0  # a plan a CBV would only follow by leaving its lane
            td.set(("agents", "action"), plan)
            td = env.step(td)
            held += int(td.get(("next", "agents", "mask")).sum())
            states.append(_world(env).state())
            if td.get(("next", "done")).any():
                return env, held, states
            td = step_mdp(td)

    env, held, states = run("idm")
    assert held > 0 and env.cbv_control == "idm"
    world = World(env.env_cfg, seed=11)
    for ids, rows in states:
        for _ in range(env.frames):
            world.step_frame()
        expected_ids, expected = world.state()
        assert np.array_equal(ids, expected_ids) and np.array_equal(rows, expected)
    _, _, driven = run("policy")
    assert not all(np.array_equal(a[1], b[1]) for a, b in zip(states, driven, strict=True))
    with pytest.raises(ValueError, match="cbv_control='pid'"):
        _env("highway", cbv_control="pid")


def test_make_batched_env_takes_cbv_control_from_the_algo():
    assert make_batched_env(compose(["algo=idm"]), batch=1).cbv_control == "idm"
    assert make_batched_env(compose(["algo=rift"]), batch=1).cbv_control == "policy"
