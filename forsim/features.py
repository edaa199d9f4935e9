"""Scene -> inputs centred on one agent, in that agent's frame (its current x, y, yaw), batched over
any number of (scene, centre agent) pairs. Pure torch; serves the real and the virtual world.

Batch dims broadcast (right-aligned, like torch): the agent fields' batch dims (``agents.shape[:-3]``),
the map fields' batch dims (``lanes.shape[:-3]``) and ``center.shape`` give the output batch ``[S...]``.
So B x G virtual branches that share one map per real state pass agents ``[B, G, N, H, F]`` with lanes
``[B, 1, L, P, 2]`` (a view, e.g. ``scene.lanes.unsqueeze(1)``; a Scene with ``batch_size=[]`` may hold
such fields), and the map-only work (arc lengths, tangents) runs once per map. Large batches run in
blocks of rows (``BLOCK_ELEMENTS``), which only bounds memory and keeps the work in cache.

Output TensorDict (batch ``[S...]``), features laid out as ``AgentInput`` / ``LaneInput``; every padded
entry is 0 and has a False mask beside it:

- ``agent [S, H, AGENT_FEATURES]``, ``agent_valid [S, H]``: the centre's history.
- ``neighbors [S, K, H, AGENT_FEATURES]``, ``neighbor_valid [S, K, H]``, ``neighbor_mask [S, K]`` (a
  neighbour is present now), ``neighbor_index [S, K]`` (agent index in the scene, -1 if none): the K
  nearest other agents at the current frame (the AV included), nearest first.
- ``lanes [S, M, lane_points, LANE_FEATURES]``, ``lane_point_valid [S, M, lane_points]``,
  ``lane_mask [S, M]``, ``lane_attr [S, M, LANE_ATTRS]``, ``lane_index [S, M]``: the M nearest lanes,
  resampled every ``lane_spacing`` from ``lane_points // 4`` points behind the agent's projection.
- ``refs [S, R, ref_points, LANE_FEATURES]``, ``ref_point_valid``, ``ref_mask [S, R]``,
  ``ref_attr [S, R, LANE_ATTRS]``, ``ref_index [S, R]``: reference lines (R = n_ref: current lane =
  closest lane with heading, then its left and right neighbours; -1 / masked where missing), from
  the agent's projection forward every ``ref_spacing``, continued on the lane's successors. Where a
  neighbour is missing and the current lane branches at its end (``Scene.lane_branches``: a junction's
  other turns, a roundabout's exit), that slot is the current lane continued on a branch instead
  (``ref_index`` then names the current lane), so the planner's lateral candidates are the turns.
  Where the centre's route (``Scene.agent_route``) takes a branch at its current lane's end, the current
  line (ref 0) follows the route, and the side slots may take the successor and the other branch.
- ``center [S]``, ``origin [S, 3]``: the centre's index and its world pose (x, y, yaw), for
  :func:`to_world`.
"""

from __future__ import annotations

import math
from enum import IntEnum

import torch
from tensordict import TensorDict

from forsim.scene import AgentFeature, Scene, lane_distance, trim_lanes

__all__ = [
    "AgentInput",
    "LaneInput",
    "AGENT_FEATURES",
    "LANE_FEATURES",
    "LANE_ATTRS",
    "featurize",
    "to_agent",
    "to_world",
]


class AgentInput(IntEnum):
    """Index of each per-frame agent feature in ``neighbors[..., AGENT_FEATURES]`` (agent frame)."""

    X = 0
    Y = 1
    COS = 2
    SIN = 3
    VX = 4
    VY = 5
    LENGTH = 6
    WIDTH = 7
    ACC = 8
    STEER = 9


class LaneInput(IntEnum):
    """Index of each per-point lane feature (agent frame); lane attributes are (width, speed limit)."""

    X = 0
    Y = 1
    COS = 2
    SIN = 3


AGENT_FEATURES = len(AgentInput)
LANE_FEATURES = len(LaneInput)
LANE_ATTRS = 2
MAX_SUCCESSORS = 2  # reference lines continue over at most this many successor lanes
END_GAP = 0.05  # [m] the most a curved lane's polyline falls short of its arc length (1 m chords: ~1 cm)


# Both transforms rotate the three 2-D vectors of a point (position, heading, velocity) as one complex
# multiply (``_to_frame``: a single pass over the points, ~6x faster than rotating x/y slices and
# stacking them; the forward simulation moves every branch's candidates and predictions at every re-plan).


def to_agent(traj: torch.Tensor, origin_xy: torch.Tensor, origin_yaw: torch.Tensor) -> torch.Tensor:
    """World-frame trajectory points ``[..., T, 6]`` (x, y, cos, sin, vx, vy) -> the frame at pose
    ``origin_xy [..., 2]``, ``origin_yaw [...]`` (the leading dims of ``traj`` without T)."""
    rel = traj.clone()
    rel[..., :2] -= origin_xy[..., None, :]
    rot = torch.polar(torch.ones_like(origin_yaw), -origin_yaw)[..., None, None]
    return _to_frame(rel.unflatten(-1, (3, 2)), rot).flatten(-2)


def to_world(traj: torch.Tensor, origin_xy: torch.Tensor, origin_yaw: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_agent`: agent-frame points ``[..., T, 6]`` -> world frame."""
    rot = torch.polar(torch.ones_like(origin_yaw), origin_yaw)[..., None, None]
    out = _to_frame(traj.unflatten(-1, (3, 2)), rot).flatten(-2)
    out[..., :2] += origin_xy[..., None, :]
    return out


def _mget(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Per-map lookup: ``x [Bo, L, *tail]`` at ``index [B, *r]``, where the B = Bo * Gi rows are
    grouped by map (row b uses map b // Gi) -> ``[B, *r, *tail]``."""
    Bo = x.shape[0]
    rows = torch.arange(Bo, device=x.device)[:, None]
    return x[rows, index.reshape(Bo, -1)].reshape(*index.shape, *x.shape[2:])


def _to_frame(v: torch.Tensor, rot: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v [..., 2]`` by the complex unit ``rot`` (broadcast against ``v[..., 0]``)."""
    return torch.view_as_real(torch.view_as_complex(v.contiguous()) * rot)


class _Map:
    """Map-only quantities, computed once per map and shared by every centre agent on it, as flat x /
    y planes (the fast layout for per-segment work; the Scene's ``[..., 2]`` layout is not).

    From ``lanes [Bo, L, P, 2]`` and ``point_valid [Bo, L, P]``; valid points are assumed contiguous
    (the Scene export crops lanes). Segment j runs from point j to point j + 1: start point ``ax``/``ay``,
    unit tangent ``ux``/``uy``, length ``seg_len``, arc length ``start`` at its start (from the first
    valid point), all ``[Bo, L, P - 1]``; ``first``/``last [Bo, L]`` the valid segments' range
    (``last = -1`` without any), ``length [Bo, L]`` the polyline's arc length."""

    def __init__(self, lanes: torch.Tensor, point_valid: torch.Tensor):
        Bo, L, P = point_valid.shape
        x, y = lanes[..., 0].contiguous(), lanes[..., 1].contiguous()
        dx, dy = x[..., 1:] - x[..., :-1], y[..., 1:] - y[..., :-1]
        seg_len = torch.hypot(dx, dy)
        valid = point_valid[..., 1:] & point_valid[..., :-1] & (seg_len > 1e-6)
        seg_len.mul_(valid)
        inv = 1.0 / seg_len.clamp_min(1e-6)
        # Invalid segments become far-away unit-length-0 horizontal ones: the projection then needs no
        # mask pass per query, and sampling never reaches them (it clamps to first .. last).
        self.ux, self.uy = (dx * inv).masked_fill_(~valid, 1.0), (dy * inv).masked_fill_(~valid, 0.0)
        self.x, self.y = x, y
        self.ax, self.ay = x[..., :-1], y[..., :-1].masked_fill(~valid, 1e15)
        cum = seg_len.cumsum(-1)
        self.seg_len, self.start, self.length = seg_len, cum - seg_len, cum[..., -1]
        self.first = valid.to(torch.uint8).argmax(-1)
        self.last = self.first + valid.sum(-1) - 1
        # One sorted key per map for searchsorted over all its lanes: segment start + a per-lane offset
        # (float32 suffices: a rounding near a vertex only picks the adjacent segment, and the offset
        # along it is then taken in the lane's own arc length).
        self.base = (self.length + 1.0).cumsum(-1) - (self.length + 1.0)
        self.key = (self.start + self.base[..., None]).view(Bo, L * (P - 1))
        self.Bo, self.L, self.P = Bo, L, P

    def project(self, px: torch.Tensor, py: torch.Tensor):
        """Frenet coordinates of points ``px, py [Bo, Gi]`` on every lane: ``s, d, heading [Bo, Gi, L]``
        (``s`` on the cropped polyline), as :func:`forsim.scene.project_to_polyline`: nearest segment,
        end segments extended, ``s = 0, d = inf, heading = 0`` without a valid segment."""
        def lane(t):
            return t[:, None]  # [Bo, 1, L, P - 1] against points [Bo, Gi, 1, 1]

        rx, ry = px[..., None, None] - lane(self.ax), py[..., None, None] - lane(self.ay)
        ux, uy, seg_len = lane(self.ux), lane(self.uy), lane(self.seg_len)
        t = torch.addcmul(rx * ux, ry, uy)
        cross = torch.addcmul(ux * ry, uy, rx, value=-1.0)
        off = t - torch.minimum(t.clamp_min(0.0), seg_len)
        jk = torch.addcmul(off * off, cross, cross).argmin(-1, keepdim=True)  # [Bo, Gi, L, 1]

        def at(v):
            return torch.take_along_dim(v, jk, dim=-1).squeeze(-1)

        t_j, cross_j, len_j = at(t), at(cross), at(seg_len)
        j = jk.squeeze(-1)
        lo = torch.where(j == self.first[:, None], -torch.inf, 0.0)
        hi = torch.where(j == self.last[:, None], torch.inf, len_j)
        t_c = torch.maximum(torch.minimum(t_j, hi), lo)
        dist = torch.hypot(t_j - t_c, cross_j)
        ok = (self.last >= 0)[:, None]
        s = torch.where(ok, at(lane(self.start)) + t_c, 0.0)
        d = torch.where(ok, torch.where(cross_j >= 0, dist, -dist), torch.inf)
        heading = torch.where(ok, torch.atan2(at(uy), at(ux)), 0.0)
        return s, d, heading

    def sample(self, lane: torch.Tensor, s: torch.Tensor):
        """Points at arc length ``s [B, ...]`` on lane ``lane`` (valid indices, broadcastable to ``s``),
        the B = Bo * Gi rows grouped by map; beyond the ends the end segments extend linearly.
        Returns ``xy`` and unit tangent ``[B, ..., 2]``, and ``inside [B, ...]`` (0 <= s <= length)."""
        B, n = s.shape[0], self.P - 1
        row = torch.arange(self.Bo, device=s.device).repeat_interleave(B // self.Bo)
        glane = row.view(B, *(1,) * (s.dim() - 1)) * self.L + lane  # lane index over all maps
        length = torch.take(self.length, glane)
        inside = (s >= 0) & (s <= length)
        v = torch.minimum(s.clamp_min(0.0), length) + torch.take(self.base, glane)
        seg = torch.searchsorted(self.key, v.reshape(self.Bo, -1), right=True).view(v.shape) - 1
        j = torch.minimum(torch.maximum(seg - lane * n, torch.take(self.first, glane)),
                          torch.take(self.last, glane).clamp_min(0))
        gs = glane * n + j
        ux, uy = torch.take(self.ux, gs), torch.take(self.uy, gs)
        offset = s - torch.take(self.start, gs)
        gp = gs + glane  # the segment's start point in [Bo, L, P]
        x, y = torch.take(self.x, gp), torch.take(self.y, gp)
        return (torch.stack([torch.addcmul(x, offset, ux), torch.addcmul(y, offset, uy)], dim=-1),
                torch.stack([ux, uy], dim=-1), inside)


def _nearest(dist: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k smallest finite entries of ``dist [B, n]``, nearest first: ``index [B, k]``, ``found``
    mask ``[B, k]`` (padded with index 0, found False, when fewer exist)."""
    m = min(k, dist.shape[-1])
    d, index = dist.topk(m, dim=-1, largest=False)
    if m < k:
        d = torch.cat([d, d.new_full((d.shape[0], k - m), torch.inf)], dim=-1)
        index = torch.cat([index, index.new_zeros((d.shape[0], k - m))], dim=-1)
    return index, torch.isfinite(d)


def _split_batch(scene: Scene, center: torch.Tensor):
    """Batch shape S and its split into map-varying outer dims and map-shared inner dims (where the
    map's broadcast shape is 1)."""
    map_dims = scene.lanes.shape[:-3]
    S = torch.broadcast_shapes(scene.agents.shape[:-3], map_dims, center.shape)
    mshape = (1,) * (len(S) - len(map_dims)) + tuple(map_dims)
    k = len(S)
    while k > 0 and mshape[k - 1] == 1:
        k -= 1
    return S, k


def _masked(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    return torch.where(valid.unsqueeze(-1), x, 0.0)


# featurize runs over blocks of (scene, centre) rows whose per-(row, lane segment) work holds at most
# this many elements: the same result, bounded memory for tens of thousands of virtual branches, and
# working sets that stay in cache (large batches otherwise run ~25% slower per row).
BLOCK_ELEMENTS = 1 << 18


def _route_next(route, current, succ, b0, b1) -> torch.Tensor:
    """``[B, 1]`` the lane the centre's route takes at the end of its current lane, where that is a branch
    (``b0`` / ``b1``); -1 where it has no route there, stays on the successor ``succ``, or the lane after
    ``current`` on the route is none of its ways on. ``route [B, ROUTE_LANES]`` or None; others ``[B, 1]``."""
    if route is None:
        return torch.full_like(current, -1)
    after = torch.where((route[:, :-1] == current) & (current >= 0), route[:, 1:], -1).amax(-1, keepdim=True)
    return torch.where((after >= 0) & (after != succ) & ((after == b0) | (after == b1)), after, -1)


def _alternatives(on_route, succ, b0, b1) -> tuple[torch.Tensor, torch.Tensor]:
    """The ways on a side slot may take (``[B, 1]`` each, valid ones first): the branches ``b0``, ``b1``, or,
    where the route takes one of them (``on_route``), the successor and the other branch."""
    takes = on_route >= 0
    a0 = torch.where(takes, succ, b0)
    a1 = torch.where(takes, torch.where(b0 == on_route, b1, b0), b1)
    return torch.where(a0 >= 0, a0, a1), torch.where(a0 >= 0, a1, -1)


def featurize(scene: Scene, center: torch.Tensor, cfg_model) -> TensorDict:
    """Featurize (scene, centre agent) pairs; see the module docstring for shapes and broadcasting.

    ``center [S...]`` int64: index of the centre agent in ``scene.agents[..., N, :, :]``. ``cfg_model``:
    n_neighbors, n_lanes, lane_points, lane_spacing, n_ref, ref_points, ref_spacing (``cfg.model``).
    """
    S, k = _split_batch(scene, center)
    Bo = math.prod(S[:k])
    F_in, (N, H) = scene.agents.shape[-1], scene.agents.shape[-3:-1]
    agents = scene.agents.expand(*S, N, H, F_in).reshape(-1, N, H, F_in)
    agent_valid = scene.agent_valid.expand(*S, N, H).reshape(-1, N, H)
    center = center.expand(S).reshape(-1)
    B = center.shape[0]
    Gi = B // max(Bo, 1)

    def map_field(x: torch.Tensor, tail: int) -> torch.Tensor:
        # [*map, *tail] -> [Bo, *tail]; a copy only where the map has a 1 among the outer dims.
        x = x.reshape((1,) * (len(S) - (x.dim() - tail)) + x.shape)
        return x.expand(*S[:k], *x.shape[k:]).reshape(Bo, *x.shape[len(S):])

    route = None
    if scene.agent_route is not None:  # the centre's route lanes [B, R]
        R_route = scene.agent_route.shape[-1]
        rows = torch.arange(B, device=center.device)
        route = scene.agent_route.expand(*S, N, R_route).reshape(-1, N, R_route)[rows, center]
    # Lanes no state of the batch has, and points past every lane's last valid one, change no output:
    # they are cut (a highway Scene padded to a junction's shape, env=mix, then costs what it does alone).
    scene = trim_lanes(scene)
    pv = scene.lane_point_valid
    maps = [map_field(scene.lanes, 3), map_field(pv, 2)] + [
        map_field(x, 1) for x in (scene.lane_valid, scene.lane_s0, scene.lane_length, scene.lane_left,
                                  scene.lane_right, scene.lane_successor)] + [map_field(scene.lane_branches, 2)] + [
        map_field(x, 1) for x in (scene.lane_width, scene.lane_speed_limit)]
    # Blocks of whole maps with all their rows, or of rows of one map when it alone is too many.
    rows = max(1, BLOCK_ELEMENTS // pv.shape[-2:].numel())
    if Gi <= rows:
        per = rows // max(Gi, 1)
        blocks = [(m, min(m + per, Bo), m * Gi, min(m + per, Bo) * Gi) for m in range(0, Bo, per)]
    else:
        blocks = [(m, m + 1, m * Gi + r, m * Gi + min(r + rows, Gi)) for m in range(Bo) for r in range(0, Gi, rows)]
    if B == 0:  # an empty batch: featurize one blank row for the output layout, keep none of it
        blank = [torch.zeros((1, *x.shape[1:]), dtype=x.dtype, device=x.device) for x in (agents, agent_valid, *maps)]
        return _featurize_rows(blank[0], blank[1], center.new_zeros(1), blank[2:], cfg_model)[:0].reshape(S)
    parts = [_featurize_rows(agents[r0:r1], agent_valid[r0:r1], center[r0:r1], [x[m0:m1] for x in maps], cfg_model,
                             None if route is None else route[r0:r1])
             for m0, m1, r0, r1 in blocks]
    return (parts[0] if len(parts) == 1 else torch.cat(parts)).reshape(S)


def _featurize_rows(agents, agent_valid, center, maps, cfg_model, route=None) -> TensorDict:
    """featurize on flat rows: ``agents [B, N, H, F]``, ``agent_valid [B, N, H]``, ``center [B]``, the map
    fields ``[Bo, L, ...]`` of their Bo maps (rows grouped by map, B / Bo rows each) and the centres'
    route lanes ``route [B, ROUTE_LANES]`` (or None)."""
    lanes, lane_point_valid, lane_valid, lane_s0, lane_length, lane_left, lane_right, lane_succ, branches = maps[:9]
    lane_attr = torch.stack(maps[9:], dim=-1)  # width, speed limit
    (B, N, H, _), (Bo, L) = agents.shape, lane_valid.shape
    Gi, dev = B // max(Bo, 1), center.device
    rows = torch.arange(B, device=dev)

    # Centre pose; rot rotates world vectors into its frame.
    cur = agents[:, :, -1, :]  # [B, N, F]
    me = cur[rows, center]
    xy0, yaw0 = me[:, AgentFeature.X : AgentFeature.Y + 1], me[:, AgentFeature.YAW]
    rot = torch.polar(torch.ones_like(yaw0), -yaw0)

    # K nearest other agents present now; histories of the centre and the neighbours, centre frame.
    K = cfg_model.n_neighbors
    dist = torch.linalg.vector_norm(cur[..., AgentFeature.X : AgentFeature.Y + 1] - xy0[:, None], dim=-1)
    others = agent_valid[:, :, -1] & (torch.arange(N, device=dev) != center[:, None])
    nidx, neighbor_mask = _nearest(torch.where(others, dist, torch.inf), K)
    idx = torch.cat([center[:, None], nidx], dim=-1)  # [B, 1 + K]
    hist, hist_valid = agents[rows[:, None], idx], agent_valid[rows[:, None], idx]  # [B, 1 + K, H(, F)]
    hist_valid[:, 1:] &= neighbor_mask[..., None]
    r = rot[:, None, None]
    pos = _to_frame(hist[..., AgentFeature.X : AgentFeature.Y + 1] - xy0[:, None, None], r)
    heading = torch.view_as_real(torch.polar(torch.ones_like(yaw0)[:, None, None].expand(B, K + 1, H),
                                             hist[..., AgentFeature.YAW] - yaw0[:, None, None]))
    vel = heading * hist[..., AgentFeature.SPEED, None]
    rest = hist[..., AgentFeature.LENGTH : AgentFeature.STEER + 1]  # LENGTH, WIDTH, ACC, STEER as they are
    feats = _masked(torch.cat([pos, heading, vel, rest], dim=-1), hist_valid)

    # The centre's coordinates on every lane: [B, L] (s on the full lane, as forsim.scene's lane_coordinates).
    geo = _Map(lanes, lane_point_valid)
    s_local, d, lane_heading = (t.reshape(B, L) for t in geo.project(xy0[:, 0].view(Bo, Gi), xy0[:, 1].view(Bo, Gi)))
    lane_valid_b, s0_b, length_b = (x.repeat_interleave(Gi, dim=0) for x in (lane_valid, lane_s0, lane_length))
    s_full = s_local + s0_b

    # M nearest lanes (no heading term), resampled from lane_points // 4 points behind the projection.
    M, Q = cfg_model.n_lanes, cfg_model.lane_points
    ldist = torch.where(lane_valid_b, lane_distance(s_full, d, lane_heading, length_b), torch.inf)
    lidx, lane_mask = _nearest(ldist, M)
    steps = (torch.arange(Q, device=dev, dtype=lanes.dtype) - Q // 4) * cfg_model.lane_spacing
    ls = s_local.gather(1, lidx)[..., None] + steps  # [B, M, Q]
    lxy, lunit, inside = geo.sample(lidx[..., None], ls)
    lane_pv = inside & lane_mask[..., None]
    lane_mask &= lane_pv.any(-1)  # a lane with no point in the window is missing
    r = rot[:, None, None]
    lane_feats = _masked(torch.cat([_to_frame(lxy - xy0[:, None, None], r), _to_frame(lunit, r)], -1), lane_pv)
    lattr = _masked(_mget(lane_attr, lidx), lane_mask)

    # Reference lines: closest lane with heading, then its left and right neighbours; where a neighbour
    # is missing, the current lane taking one of the other branches at its end (first_hop) instead.
    R, Qr = cfg_model.n_ref, cfg_model.ref_points
    hdist = torch.where(lane_valid_b, lane_distance(s_full, d, lane_heading, length_b, yaw0[:, None]), torch.inf)
    current = torch.where(torch.isfinite(hdist.amin(-1)), hdist.argmin(-1), -1)[:, None]
    cur_c = current.clamp_min(0)
    side = [torch.where(current >= 0, _mget(x, cur_c), -1) for x in (lane_left, lane_right)]
    b0, b1 = (torch.where(current >= 0, _mget(branches[..., k], cur_c), -1) for k in range(2))
    # The centre's route picks the current line's way on at the lane's end: ref 0 takes it, and the
    # ways it does not take (the successor among them) are the alternatives the side slots may take.
    succ_c = torch.where(current >= 0, _mget(lane_succ, cur_c), -1)
    on_route = _route_next(route, current, succ_c, b0, b1)
    b0, b1 = _alternatives(on_route, succ_c, b0, b1)
    left_branch = (side[0] < 0) & (b0 >= 0)
    right_branch = (side[1] < 0) & torch.where(left_branch, b1, b0).ge(0)
    first_hop = torch.cat([on_route, torch.where(left_branch, b0, -1),
                           torch.where(right_branch, torch.where(left_branch, b1, b0), -1)], dim=-1)
    side = [torch.where(left_branch, current, side[0]), torch.where(right_branch, current, side[1])]
    ref_index = torch.cat([current, *side], dim=-1)[:, :R]
    first_hop = first_hop[:, :R]
    if R > 3:
        ref_index = torch.cat([ref_index, ref_index.new_full((B, R - 3), -1)], dim=-1)
        first_hop = torch.cat([first_hop, first_hop.new_full((B, R - 3), -1)], dim=-1)
    ref_c = ref_index.clamp_min(0)
    ref_mask = (ref_index >= 0) & _mget(lane_valid, ref_c)
    steps = torch.arange(Qr, device=dev, dtype=lanes.dtype) * cfg_model.ref_spacing
    rs = s_local.gather(1, ref_c)[..., None] + steps  # [B, R, Qr] on the reference lane's polyline
    lane = ref_c[..., None].expand(B, R, Qr)
    # Past a lane's end (on the full highway-env lane), continue on its successor (from the reference's
    # own lane: on its branch, where it takes one).
    # A curved lane's polyline is a few mm shorter than its arc length (lane_length): points in that gap
    # (END_GAP) move on too, to the successor's start, so that a line has no hole at a hand-over.
    hop = first_hop[..., None].expand(B, R, Qr)
    for _ in range(MAX_SUCCESSORS):
        s0_l, len_l, succ = _mget(lane_s0, lane), _mget(lane_length, lane), _mget(lane_succ, lane)
        succ = torch.where((hop >= 0) & (lane == ref_c[..., None]), hop, succ)
        beyond = (rs + s0_l > len_l - END_GAP) & (succ >= 0)
        succ = succ.clamp_min(0)
        rs = torch.where(beyond, (rs + s0_l - len_l - _mget(lane_s0, succ)).clamp_min(0.0), rs)
        lane = torch.where(beyond, succ, lane)
    rxy, runit, rin = geo.sample(lane, rs)
    ref_pv = rin & ref_mask[..., None] & _mget(lane_valid, lane)
    ref_mask &= ref_pv.any(-1)  # so is a reference line with no point ahead
    ref_index = torch.where(ref_mask, ref_index, -1)
    ref_feats = _masked(torch.cat([_to_frame(rxy - xy0[:, None, None], r), _to_frame(runit, r)], -1), ref_pv)
    rattr = _masked(_mget(lane_attr, ref_c), ref_mask)

    return TensorDict(
        agent=feats[:, 0], agent_valid=hist_valid[:, 0],
        neighbors=feats[:, 1:], neighbor_valid=hist_valid[:, 1:], neighbor_mask=neighbor_mask,
        neighbor_index=torch.where(neighbor_mask, nidx, -1),
        lanes=lane_feats, lane_point_valid=lane_pv, lane_mask=lane_mask, lane_attr=lattr,
        lane_index=torch.where(lane_mask, lidx, -1),
        refs=ref_feats, ref_point_valid=ref_pv, ref_mask=ref_mask, ref_attr=rattr, ref_index=ref_index,
        center=center, origin=torch.cat([xy0, yaw0[:, None]], dim=-1),
        batch_size=[B],
    )
