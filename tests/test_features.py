"""Featurizer: frame invariance, masking, batching and broadcasting, map geometry."""

import math

import pytest
import torch
from omegaconf import OmegaConf

from forsim.features import AgentInput, LaneInput, _Map, featurize, to_agent, to_world
from forsim.scene import (
    MAP_FIELDS,
    MAX_BRANCHES,
    ROLE_AV,
    ROLE_BACKGROUND,
    ROLE_PAD,
    Scene,
    polyline_position,
    project_to_polyline,
)

CFG = OmegaConf.create(dict(n_neighbors=6, n_lanes=5, lane_points=12, lane_spacing=5.0, n_ref=3,
                            ref_points=16, ref_spacing=5.0))
FLOAT_KEYS = ["agent", "neighbors", "lanes", "lane_attr", "refs", "ref_attr"]
MASK_KEYS = ["agent_valid", "neighbor_valid", "neighbor_mask", "neighbor_index", "lane_point_valid", "lane_mask",
             "lane_index", "ref_point_valid", "ref_mask", "ref_index", "center"]


def make_scene(agents, n_lanes=4, width=4.0, x0=-100.0, x1=200.0, spacing=2.0, H=6, N=8, L=6, curve=0.0,
               missing_history=()):
    """A hand-built Scene: ``n_lanes`` parallel lanes ``width`` apart along x (bent into an arc of
    curvature ``curve`` [1/m] if nonzero), padded to L lanes; ``agents`` = [(x, y, yaw, v)] driving at
    constant speed, padded to N; agent 0 is the AV. ``missing_history``: (agent, frame) pairs absent."""
    P = int(round((x1 - x0) / spacing)) + 1
    s = torch.linspace(x0, x1, P)
    lanes = torch.zeros(L, P, 2)
    for i in range(n_lanes):
        offset = i * width
        if curve == 0.0:
            lanes[i, :, 0], lanes[i, :, 1] = s, offset
        else:  # arc around (0, 1 / curve): lane i at radius 1 / curve - offset
            r = 1.0 / curve - offset
            a = s * curve
            lanes[i, :, 0], lanes[i, :, 1] = r * torch.sin(a), 1.0 / curve - r * torch.cos(a)
    lane_valid = torch.arange(L) < n_lanes
    idx = torch.arange(L)
    agents_t = torch.zeros(N, H, 8)
    agent_valid = torch.zeros(N, H, dtype=torch.bool)
    role = torch.full((N,), ROLE_PAD)
    t = (torch.arange(H) - (H - 1)) * 0.1
    for n, (x, y, yaw, v) in enumerate(agents):
        agents_t[n, :, 0] = x + v * math.cos(yaw) * t
        agents_t[n, :, 1] = y + v * math.sin(yaw) * t
        agents_t[n, :, 2], agents_t[n, :, 3] = yaw, v
        agents_t[n, :, 4], agents_t[n, :, 5], agents_t[n, :, 6], agents_t[n, :, 7] = 5.0, 2.0, 0.3 * n, 0.01 * n
        agent_valid[n] = True
        role[n] = ROLE_AV if n == 0 else ROLE_BACKGROUND
    for n, h in missing_history:
        agent_valid[n, h] = False
    return Scene(
        agents=agents_t, agent_valid=agent_valid, role=role, cbv_slot=torch.full((N,), -1), agent_id=torch.arange(N),
        lanes=lanes, lane_point_valid=lane_valid[:, None].expand(L, P).clone(), lane_valid=lane_valid,
        lane_width=torch.full((L,), width), lane_speed_limit=torch.linspace(25.0, 30.0, L),
        lane_left=torch.where((idx > 0) & lane_valid, idx - 1, -1),
        lane_right=torch.where(idx < n_lanes - 1, idx + 1, -1), lane_successor=torch.full((L,), -1),
        lane_branches=torch.full((L, MAX_BRANCHES), -1), lane_s0=torch.zeros(L), lane_length=torch.full((L,), x1 - x0),
        time=torch.tensor(0.0), batch_size=[],
    )


TRAFFIC = [(0.0, 4.1, 0.0, 25.0), (12.0, 0.2, 0.01, 22.0), (-20.0, 8.3, -0.02, 28.0), (35.0, 11.8, 0.0, 20.0),
           (-7.0, 0.5, 0.05, 24.0), (60.0, 4.3, 0.0, 26.0)]


def rigid(scene: Scene, angle: float, tx: float, ty: float) -> Scene:
    """The same scene with the whole world rotated by ``angle`` and translated by (tx, ty)."""
    c, s = math.cos(angle), math.sin(angle)
    out = scene.clone()
    x, y = scene.agents[..., 0], scene.agents[..., 1]
    out.agents[..., 0], out.agents[..., 1] = c * x - s * y + tx, s * x + c * y + ty
    out.agents[..., 2] = scene.agents[..., 2] + angle
    lx, ly = scene.lanes[..., 0], scene.lanes[..., 1]
    out.lanes = torch.stack([c * lx - s * ly + tx, s * lx + c * ly + ty], dim=-1)
    return out


def assert_same(a, b, atol=0.0):
    for key in FLOAT_KEYS:
        torch.testing.assert_close(a[key], b[key], atol=atol, rtol=0.0, msg=key)
    for key in MASK_KEYS:
        assert torch.equal(a[key], b[key]), key


# On a bent polyline, a point inside the bend has two almost equidistant segment feet, up to
# d * (angle between segments) apart in arc length (here 4 m * 2 m / 300 m): rounding decides, so the
# lane crops may shift by that much along the lane.
@pytest.mark.parametrize("curve, atol", [(0.0, 1e-4), (1.0 / 300.0, 0.05)])
def test_invariant_to_rigid_transform(curve, atol):
    scene = make_scene(TRAFFIC, curve=curve)
    centers = torch.arange(len(TRAFFIC))
    f = featurize(scene.unsqueeze(0).expand(len(TRAFFIC)), centers, CFG)
    g = featurize(rigid(scene, 0.9, 123.4, -56.7).unsqueeze(0).expand(len(TRAFFIC)), centers, CFG)
    assert_same(f, g, atol=atol)
    for key in ("agent", "neighbors"):
        torch.testing.assert_close(f[key], g[key], atol=1e-4, rtol=0.0)
    # World pose of the centre is carried along, in the transformed world.
    assert torch.allclose(g["origin"][:, 2], f["origin"][:, 2] + 0.9)


def test_agent_frame_contents():
    scene = make_scene(TRAFFIC)
    f = featurize(scene, torch.tensor(1), CFG)  # centre at (12, 0.2) heading 0.01 on lane 0
    now = f["agent"][-1]
    assert torch.allclose(now[[AgentInput.X, AgentInput.Y, AgentInput.SIN]], torch.zeros(3), atol=1e-6)
    assert now[AgentInput.COS] == pytest.approx(1.0) and now[AgentInput.VX] == pytest.approx(22.0)
    # Neighbours nearest first, the AV among them; indices map back into the scene.
    idx = f["neighbor_index"][f["neighbor_mask"]]
    d = torch.hypot(scene.agents[idx, -1, 0] - 12.0, scene.agents[idx, -1, 1] - 0.2)
    assert torch.all(d[1:] >= d[:-1]) and 0 in idx.tolist() and 1 not in idx.tolist()
    # Lanes start lane_points // 4 points behind the projection; refs start at it.
    own = (f["lane_index"] == 0).nonzero().item()
    assert f["lanes"][own, 0, LaneInput.X] == pytest.approx(-(CFG.lane_points // 4) * CFG.lane_spacing, abs=0.1)
    assert f["refs"][0, 0, LaneInput.X] == pytest.approx(0.0, abs=0.1)
    assert f["ref_index"].tolist() == [0, -1, 1]
    assert torch.allclose(f["ref_attr"][0], torch.tensor([4.0, 25.0]))


def test_missing_references_and_neighbours_are_masked():
    # Two agents only (fewer than n_neighbors), centre on the leftmost lane 0: no left reference;
    # the other agent lacks two history frames.
    scene = make_scene([(0.0, 4.0, 0.0, 25.0), (10.0, 0.0, 0.0, 20.0)], missing_history=[(0, 1), (0, 2)])
    f = featurize(scene, torch.tensor(1), CFG)
    assert f["ref_mask"].tolist() == [True, False, True] and f["ref_index"][1] == -1
    assert not f["ref_point_valid"][1].any() and torch.all(f["refs"][1] == 0) and torch.all(f["ref_attr"][1] == 0)
    assert f["ref_point_valid"][0].all() and f["ref_point_valid"][2].all()
    assert f["neighbor_mask"].tolist() == [True] + [False] * (CFG.n_neighbors - 1)
    assert f["neighbor_index"].tolist() == [0] + [-1] * (CFG.n_neighbors - 1)
    assert not f["neighbor_valid"][1:].any() and torch.all(f["neighbors"][1:] == 0)
    assert f["neighbor_valid"][0].tolist() == [True, False, False, True, True, True]
    assert torch.all(f["neighbors"][0, 1:3] == 0) and torch.all(f["neighbors"][0, 3:, AgentInput.COS] == 1)
    # Four lanes exist, n_lanes = 5: the fifth is masked and zero.
    assert f["lane_mask"].tolist() == [True] * 4 + [False] and f["lane_index"][-1] == -1
    assert not f["lane_point_valid"][-1].any() and torch.all(f["lanes"][-1] == 0)
    # Padding agents (not present now) are never neighbours, even if they are the nearest slots.
    scene.agents[2:, :, :2] = 10.0
    assert torch.equal(featurize(scene, torch.tensor(1), CFG)["neighbor_mask"], f["neighbor_mask"])


def test_lane_points_past_the_polyline_are_masked():
    scene = make_scene(TRAFFIC, x1=80.0)  # lanes end 20 m ahead of the agent at x = 60
    f = featurize(scene, torch.tensor(5), CFG)
    ahead = f["refs"][0, :, 0]
    valid = f["ref_point_valid"][0]
    assert valid.any() and not valid.all()
    assert torch.all(ahead[valid] <= 20.0 + 1e-3) and torch.all(f["refs"][0][~valid] == 0)
    # Past the end of every lane: no reference line has a point ahead, so all are missing.
    g = featurize(make_scene(TRAFFIC, x1=55.0), torch.tensor(5), CFG)
    assert not g["ref_mask"].any() and torch.all(g["ref_index"] == -1) and torch.all(g["refs"] == 0)
    assert g["lane_mask"].any()  # the lanes behind are still there


def test_reference_continues_on_successor_lane():
    scene = make_scene([(0.0, 4.1, 0.0, 25.0), (12.0, 0.0, 0.0, 22.0)])
    # Lane 0 becomes two lanes: lane 0 up to x = 50 (full lane length 150), lane 4 beyond it.
    xs = scene.lanes[0, :, 0]
    scene.lanes[4] = scene.lanes[0]
    scene.lane_point_valid[0] = xs <= 50.0
    scene.lane_point_valid[4] = xs >= 50.0
    scene.lane_valid[4] = True
    scene.lane_length[0], scene.lane_s0[4], scene.lane_length[4] = 150.0, 0.0, 150.0
    scene.lane_successor[0] = 4
    f = featurize(scene, torch.tensor(1), CFG)  # centre at x = 12 on lane 0
    assert f["ref_index"][0] == 0 and f["ref_point_valid"][0].all()
    expected = torch.arange(CFG.ref_points) * CFG.ref_spacing
    assert torch.allclose(f["refs"][0, :, 0], expected, atol=1e-3)
    scene.lane_successor[0] = -1
    g = featurize(scene, torch.tensor(1), CFG)
    assert g["ref_point_valid"][0].sum() == 8  # 0 .. 35 m ahead of x = 12, up to x = 50


def stacked_scenes():
    a = make_scene(TRAFFIC)
    b = rigid(make_scene(TRAFFIC[:4], n_lanes=3, curve=1 / 200.0), 0.3, 5.0, 2.0)
    c = make_scene(TRAFFIC[2:], n_lanes=2)
    return [a, b, c], torch.tensor([1, 2, 0])


def test_batch_equals_one_by_one():
    scenes, centers = stacked_scenes()
    batch = featurize(torch.stack(scenes), centers, CFG)
    for i, (scene, c) in enumerate(zip(scenes, centers, strict=True)):
        assert_same(batch[i], featurize(scene, c, CFG))
    # Several centres per scene: [3, 2] pairs.
    pairs = torch.tensor([[1, 0], [2, 3], [0, 1]])
    grid = featurize(torch.stack(scenes).unsqueeze(1).expand(3, 2), pairs, CFG)
    for i in range(3):
        for j in range(2):
            assert_same(grid[i, j], featurize(scenes[i], pairs[i, j], CFG))


def test_branches_share_a_broadcast_map():
    scenes, centers = stacked_scenes()
    G = 4
    full = []
    for scene in scenes:
        branch = scene.unsqueeze(0).expand(G).clone()
        branch.agents[..., :2] += torch.randn(G, 1, 1, 2)  # each branch moves its agents
        full.append(branch)
    full = torch.stack(full)  # Scene [3, G]
    # The same branches with one map per real state: agents [3, G, ...], map [3, 1, ...].
    shared = full[:, :1].clone()
    fields = {k: getattr(shared, k) for k in MAP_FIELDS}
    view = Scene(agents=full.agents, agent_valid=full.agent_valid, role=full.role, cbv_slot=full.cbv_slot,
                 agent_id=full.agent_id, time=full.time, batch_size=[], **fields)
    center = centers[:, None].expand(3, G)
    assert_same(featurize(view, center, CFG), featurize(full, center, CFG))
    # One map for all branches of one state: agents [G, ...], map [...].
    one = Scene(agents=full.agents[0], agent_valid=full.agent_valid[0], role=full.role[0], cbv_slot=full.cbv_slot[0],
                agent_id=full.agent_id[0], time=full.time[0], batch_size=[],
                **{k: getattr(scenes[0], k) for k in fields})
    assert_same(featurize(one, center[0], CFG), featurize(full[0], center[0], CFG))


def random_polylines(n=5, P=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    heading = torch.cumsum(torch.randn(n, P, generator=g) * 0.3, dim=-1)
    step = 1.0 + torch.rand(n, P, generator=g) * 3.0
    xy = torch.cumsum(torch.stack([step * torch.cos(heading), step * torch.sin(heading)], -1), dim=1)
    valid = torch.ones(n, P, dtype=torch.bool)
    valid[1, :4] = False  # leading and trailing padding
    valid[2, -7:] = False
    valid[3, 1:] = False  # a single point: no segment
    return xy, valid


def test_map_geometry_matches_scene_helpers():
    xy, valid = random_polylines()
    geo = _Map(xy[None], valid[None])
    q = torch.randn(1, 50, 2, generator=torch.Generator().manual_seed(1)) * 20 + xy[0, 10]
    s, d, h = geo.project(q[..., 0], q[..., 1])  # [1, 50, n]
    s_ref, d_ref, h_ref = project_to_polyline(q[0, :, None, :], xy, valid)
    torch.testing.assert_close(s[0], s_ref, atol=1e-4, rtol=0)
    torch.testing.assert_close(d[0].abs(), d_ref.abs(), atol=1e-4, rtol=0)
    # Where the nearest point is a vertex two segments tie: compare heading and side elsewhere.
    cum = torch.cat([geo.start[0], geo.length[0, :, None]], dim=-1)  # arc length of every vertex
    interior = (s[0, :, :, None] - cum).abs().amin(-1) > 1e-3
    assert interior.float().mean() > 0.2
    torch.testing.assert_close(h[0][interior], h_ref[interior], atol=1e-5, rtol=0)
    torch.testing.assert_close(d[0][interior], d_ref[interior], atol=1e-4, rtol=0)
    lanes = torch.tensor([0, 1, 2, 4])
    s_q = torch.rand(4, 40, generator=torch.Generator().manual_seed(2)) * geo.length[0, lanes, None] * 1.2 - 2.0
    pos, unit, inside = geo.sample(lanes[:, None].expand(4, 40), s_q)
    pos_ref, h_ref = polyline_position(xy[lanes, None], valid[lanes, None], s_q)
    torch.testing.assert_close(pos, pos_ref, atol=1e-4, rtol=0)
    torch.testing.assert_close(torch.atan2(unit[..., 1], unit[..., 0]), h_ref, atol=1e-5, rtol=0)
    assert torch.equal(inside, (s_q >= 0) & (s_q <= geo.length[0, lanes, None]))


def test_frame_round_trip():
    g = torch.Generator().manual_seed(0)
    yaw = torch.rand(3, 5, generator=g) * 6 - 3
    traj = torch.cat([torch.randn(3, 5, 7, 2, generator=g) * 50, torch.cos(yaw)[..., None, None].expand(3, 5, 7, 1),
                      torch.sin(yaw)[..., None, None].expand(3, 5, 7, 1), torch.randn(3, 5, 7, 2, generator=g)], -1)
    origin, oyaw = torch.randn(3, 5, 2, generator=g) * 100, torch.rand(3, 5, generator=g) * 6 - 3
    local = to_agent(traj, origin, oyaw)
    torch.testing.assert_close(to_world(local, origin, oyaw), traj, atol=1e-4, rtol=0)
    # Heading in the agent frame is the yaw difference; speed is preserved.
    torch.testing.assert_close(torch.atan2(local[..., 3], local[..., 2]),
                               torch.remainder(yaw - oyaw + math.pi, 2 * math.pi)[..., None].expand(3, 5, 7) - math.pi,
                               atol=1e-4, rtol=0)
    torch.testing.assert_close(local[..., 4:].norm(dim=-1), traj[..., 4:].norm(dim=-1))
    # A point straight ahead of an agent facing +y lies on its x axis.
    ahead = torch.tensor([[[1.0, 12.0, 0.0, 1.0, 0.0, 3.0]]])
    torch.testing.assert_close(to_agent(ahead, torch.tensor([[1.0, 2.0]]), torch.tensor([math.pi / 2])),
                               torch.tensor([[[10.0, 0.0, 1.0, 0.0, 3.0, 0.0]]]), atol=1e-5, rtol=0)


@pytest.mark.parametrize("block", [1, 3 * 6 * 151])  # rows of L x P = 6 x 151 segments: 1 or 3 per block
def test_blocked_featurize_matches_whole(block, monkeypatch):
    import forsim.features as features

    scenes, centers = stacked_scenes()
    grid = torch.stack(scenes).unsqueeze(1).expand(3, 4)
    pairs = torch.tensor([[1, 0, 2, 3], [2, 3, 0, 1], [0, 1, 2, 3]])
    whole = featurize(grid, pairs, CFG)
    shared = Scene(**{k: getattr(grid, k) for k in ("agents", "agent_valid", "role", "cbv_slot", "agent_id", "time")},
                   **{k: getattr(torch.stack(scenes), k)[:, None] for k in MAP_FIELDS}, batch_size=[])
    monkeypatch.setattr(features, "BLOCK_ELEMENTS", block)
    assert_same(featurize(grid, pairs, CFG), whole)
    assert_same(featurize(shared, pairs, CFG), whole)  # map [3, 1]: 4 rows per map, split within a map
    assert featurize(grid[:0, :0], pairs[:0, :0], CFG)["refs"].shape == (0, 0, CFG.n_ref, CFG.ref_points, 4)


def test_lanes_and_points_padded_invalid_change_no_feature():
    # env=mix pads every scenario's lanes to one shape: a padded Scene featurizes exactly as the unpadded one
    # (featurize cuts what no state uses, so the padding costs nothing either).
    from forsim.config import compose
    from forsim.envs.world import World
    from forsim.scene import MAP_FIELDS

    cfg = compose(["env=merge"])
    world = World(cfg.env, seed=3)
    for _ in range(20):
        world.step_frame()
    scene = world.scene()
    L, P = scene.lanes.shape[-3:-1]
    pad_l, pad_p = 16, 40

    def padded(x: torch.Tensor, name: str) -> torch.Tensor:
        fill = -1 if x.dtype == torch.int64 else 0
        if name in ("lanes", "lane_point_valid"):
            x = torch.cat([x, x.new_full((L, pad_p, *x.shape[2:]), fill)], 1)
        return torch.cat([x, x.new_full((pad_l, *x.shape[1:]), fill)], 0)

    big = scene.clone()
    for name in MAP_FIELDS:
        setattr(big, name, padded(getattr(scene, name), name))
    assert big.lanes.shape == (L + pad_l, P + pad_p, 2)
    center = torch.arange(int(scene.agent_valid[:, -1].sum()))
    a, b = featurize(scene, center, cfg.model), featurize(big, center, cfg.model)
    for key in a.keys():
        assert torch.equal(a[key], b[key]), key
