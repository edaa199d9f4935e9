"""One real (or virtual) traffic state as tensors: agents with history, and the lane map.

A ``Scene`` is a tensorclass, so a batch of scenes is one ``Scene`` with leading batch dims
(``torch.stack``), and the same featurizer, physics and reward serve the real highway-env world
and the virtual forward-simulation branches.

Shapes (``...`` = any batch dims; a single real state has none):

- ``agents``            ``[..., N, H, F]`` float32, F = 8 features (see ``AgentFeature``),
  history oldest first, ``[..., -1, :]`` is the current frame. Agent 0 is always the AV.
- ``agent_valid``       ``[..., N, H]`` bool: the agent existed at that frame.
- ``role``              ``[..., N]`` int64: ``ROLE_AV``, ``ROLE_CBV``, ``ROLE_BACKGROUND``, ``ROLE_PAD``.
- ``cbv_slot``          ``[..., N]`` int64: the CBV slot an agent holds, -1 if none.
- ``agent_id``          ``[..., N]`` int64: stable vehicle id across frames of one episode, -1 padding.
- ``agent_route``       ``[..., N, R]`` int64 (R = ``ROUTE_LANES``) or None: the lanes each agent drives on
  from its current one, as indices into this Scene's lanes: its lane now, then where its planned route
  (highway-env's ``vehicle.route``; without one, ``lane_successor``'s rule) takes it at each lane's end;
  -1 past the route's end or where a lane is not in this Scene. None: no routes known (every agent
  then continues on ``lane_successor``).
- ``lanes``             ``[..., L, P, 2]`` float32: lane centre polylines, resampled at fixed spacing.
- ``lane_point_valid``  ``[..., L, P]`` bool.
- ``lane_valid``        ``[..., L]`` bool.
- ``lane_width``        ``[..., L]`` float32 [m].
- ``lane_speed_limit``  ``[..., L]`` float32 [m/s].
- ``lane_left`` / ``lane_right`` / ``lane_successor``  ``[..., L]`` int64: index of the neighbour
  lane (same direction) in this Scene, -1 if none. Left / right are highway-env's ``LANE_LEFT`` /
  ``LANE_RIGHT`` (lane id - 1 / + 1 on the same road edge), on the ``d < 0`` / ``d > 0`` side.
- ``lane_branches``     ``[..., L, B]`` int64 (B = ``MAX_BRANCHES``): the other lanes a vehicle may take at
  the lane's end besides ``lane_successor`` (a junction's other turns, a roundabout's exit), those in this
  Scene first, in highway-env's graph order; -1 where none (or not in this Scene).
- ``lane_s0``           ``[..., L]`` float32: arc length, along the full highway-env lane, of the
  polyline's first *valid* point (the crop offset): full-lane ``s = lane_s0 + s_polyline``.
- ``lane_length``       ``[..., L]`` float32: length (arc length) of the full highway-env lane, so the
  on-road test keeps highway-env's ``-5 <= s < length + 5`` semantics after cropping.
- ``time``              ``[...]`` float32 [s] since the episode start.

Geometry (batched torch, any leading dims, broadcasting), with highway-env's semantics:

- ``project_to_polyline`` / ``polyline_position``: Frenet coordinates on one polyline and back.
  A polyline's valid points must form one contiguous run; it is extended linearly beyond its first
  and last valid point (like highway-env's straight lanes).
- ``lane_coordinates``: ``(s, d, heading)`` of query points on every lane of a scene, ``s`` on the
  full highway-env lane (``lane_s0`` added).
- ``closest_lane`` / ``closest_lane_coordinates``: ``RoadNetwork.get_closest_lane_index``
  (``lane.distance_with_heading``) over the valid lanes.
- ``on_road``: ``Vehicle.on_road``, i.e. ``on_lane`` of the closest lane.
- ``lane_terms``: what the reward needs of the lanes (offsets to the closest lane, its speed limit,
  off-road), for the real world's executed steps and the forward simulation's virtual ones alike.
- ``straight_lanes`` / ``valid_lanes_first``: cheaper lane sets with the same closest-lane answers
  (straight lanes as their end points; valid lanes only), for the forward simulation.
- ``wrap_to_pi``: angles to ``[-pi, pi]``; ``LANE_END_MARGIN``: ``on_lane``'s margin past a lane's ends.

Sign conventions are highway-env's: ``d = dot(p - a, [-dir_y, dir_x])``, so on the eastbound
highway ``d > 0`` is towards larger ``y`` (lane index + 1, highway-env's "right").
``s`` is always an arc length. Where highway-env's lane is curved the polyline approximates it
(2 m chords of the merge ramp's ``SineLane`` stay within 2.5 mm of it); highway-env measures that
lane's ``s`` along its chord and ``d`` across the chord, and continues the sine wave past its ends, so
there our ``d`` differs by up to ~1 % of ``|d|`` (a few cm past the ends) and ``s`` by up to 0.3 m
(``lane_length`` is the arc length too, so the on-lane test's ends still agree).
"""

from __future__ import annotations

import dataclasses
import math
from enum import IntEnum

import torch
from tensordict import tensorclass


class AgentFeature(IntEnum):
    """Index of each feature in ``Scene.agents[..., F]``."""

    X = 0
    Y = 1
    YAW = 2
    SPEED = 3
    LENGTH = 4
    WIDTH = 5
    ACC = 6  # current longitudinal acceleration command [m/s^2]
    STEER = 7  # current front-wheel steering command [rad]
    # (in the real world: the command applied in the step that led to this frame, 0 at reset)


N_AGENT_FEATURES = len(AgentFeature)

ROLE_PAD = -1
ROLE_AV = 0
ROLE_CBV = 1
ROLE_BACKGROUND = 2


# highway-env's AbstractLane.VEHICLE_LENGTH: how far past either end of a lane ``on_lane`` still counts [m]
# (not the vehicles' length, forsim.sim.VEHICLE_LENGTH = Vehicle.LENGTH, although both are 5 m).
LANE_END_MARGIN = 5.0
LANE_RANK_DECIMALS = 9  # the Scene ranks lanes by distance to the AV rounded to 1e-9 m: a tie of symmetric lanes
# (the intersection's approaches) is then a tie in either world, whose float sums differ in the last bit
# Branches kept per lane end besides the successor: a four-way junction's approach has three ways on.
MAX_BRANCHES = 2
ROUTE_LANES = 4  # lanes of an agent's route kept in a Scene: its lane now and the next three
_EPS = 1e-6


def wrap_to_pi(angle: torch.Tensor, method: str = "remainder") -> torch.Tensor:
    """Angle [rad] wrapped to ``[-pi, pi]``, by either of two roundings of the same function.

    - ``"remainder"``: highway-env's ``utils.wrap_to_pi``, ``((angle + pi) mod 2 pi) - pi``, in
      ``[-pi, pi)``; in float32 it rounds at ``angle + pi``, so small angles lose up to ~2e-7 rad.
    - ``"atan2"``: ``atan2(sin angle, cos angle)``, in ``[-pi, pi]``; exact for small angles.

    The two differ in the last bits of most angles. Each call site keeps the one it has always used
    (the real world's heading offsets and every yaw rate: atan2; the rest: remainder), so that every
    fixed-seed result stays bit-identical.
    """
    if method == "remainder":
        return torch.remainder(angle + math.pi, 2 * math.pi) - math.pi
    if method == "atan2":
        return torch.atan2(torch.sin(angle), torch.cos(angle))
    raise ValueError(f"wrap_to_pi: method={method!r}, expected 'remainder' or 'atan2'")


def _segments(polyline: torch.Tensor, valid: torch.Tensor):
    """Segments of ``polyline [..., P, 2]``: start points, unit directions, lengths, arc length at the
    start of each segment (from the first valid point), validity, and first / last valid segment."""
    a = polyline[..., :-1, :]
    vec = polyline[..., 1:, :] - a
    length = torch.linalg.vector_norm(vec, dim=-1)
    seg_valid = valid[..., :-1] & valid[..., 1:] & (length > _EPS)
    length = torch.where(seg_valid, length, torch.zeros_like(length))
    unit = vec / length.clamp_min(_EPS).unsqueeze(-1)
    start_s = torch.cumsum(length, dim=-1) - length
    n = seg_valid.shape[-1]
    index = torch.arange(n, device=polyline.device)
    first = torch.where(seg_valid, index, n).amin(dim=-1)
    last = torch.where(seg_valid, index, -1).amax(dim=-1)
    return a, unit, length, start_s, seg_valid, first, last


def _take(x: torch.Tensor, j: torch.Tensor) -> torch.Tensor:
    """``x[..., j]`` along the last dim, broadcasting ``x [..., n]`` against ``j [...]``."""
    x = x.reshape((1,) * (j.dim() + 1 - x.dim()) + x.shape)
    return torch.take_along_dim(x, j.unsqueeze(-1), dim=-1).squeeze(-1)


# The nearest segment is searched in blocks of SEGMENT_BLOCK segments: each block's bounding box gives a lower bound
# on the distance to its segments, the distances are computed in the NEAR_BLOCKS nearest blocks only, and a query
# whose next block could hold a segment as near (within BOUND_MARGIN) is searched in full. The chosen segment is
# the full search's (the lowest index of the nearest), so the results are the same to the bit (tested).
SEGMENT_BLOCK = 16
NEAR_BLOCKS = 2
BOUND_MARGIN = 1e-2  # [m] far beyond float32's rounding of the bound and of the distance at a few km
BLOCK_SEARCH_PAIRS = 1024  # (point, polyline) pairs below which the full search is the faster (its fewer torch calls)


def _segment_distances(points: torch.Tensor, a: torch.Tensor, unit: torch.Tensor, length: torch.Tensor,
                       seg_valid: torch.Tensor) -> torch.Tensor:
    """``[..., S]`` squared distance of ``points [..., 2]`` to each valid segment (inf for the others)."""
    rel = points.unsqueeze(-2) - a
    t = (rel * unit).sum(-1)
    cross = unit[..., 0] * rel[..., 1] - unit[..., 1] * rel[..., 0]
    t_clamped = torch.minimum(t.clamp_min(0.0), length)
    return torch.where(seg_valid, (t - t_clamped) ** 2 + cross**2, torch.inf)


def _nearest_segment(points: torch.Tensor, polyline: torch.Tensor, valid: torch.Tensor, a: torch.Tensor,
                     unit: torch.Tensor, length: torch.Tensor, seg_valid: torch.Tensor) -> torch.Tensor:
    """``[...]`` the index of the valid segment nearest to ``points [..., 2]`` (the lowest of equally near ones; 0
    where none is valid): the argmin of :func:`_segment_distances`, searched block by block (``SEGMENT_BLOCK``)."""
    S, B = seg_valid.shape[-1], SEGMENT_BLOCK
    blocks = math.ceil(S / B)
    pairs = math.prod(torch.broadcast_shapes(points.shape[:-1], seg_valid.shape[:-1]))
    if blocks <= NEAR_BLOCKS + 1 or pairs < BLOCK_SEARCH_PAIRS:  # the full search: fewer calls, cheaper when small
        return _segment_distances(points, a, unit, length, seg_valid).argmin(dim=-1)
    # each block's box around its valid points (segment k of block b runs between points bB + k and bB + k + 1):
    # the distance to the box bounds the distance to the block's segments
    pad = blocks * B + 1 - polyline.shape[-2]
    pts = torch.nn.functional.pad(polyline, (0, 0, 0, pad)).unfold(-2, B + 1, B)  # [..., blocks, 2, B + 1]
    ok = torch.nn.functional.pad(valid, (0, pad)).unfold(-1, B + 1, B)[..., None, :]  # [..., blocks, 1, B + 1]
    lo = torch.where(ok, pts, torch.inf).amin(-1)  # [..., blocks, 2]
    hi = torch.where(ok, pts, -torch.inf).amax(-1)
    q = points.unsqueeze(-2)
    outside = torch.maximum(torch.maximum(lo - q, q - hi), torch.zeros((), dtype=q.dtype, device=q.device))
    bound = torch.where(ok.any(-1)[..., 0], outside.norm(dim=-1), torch.inf)  # [..., blocks]; inf: no valid point
    near = torch.topk(bound, NEAR_BLOCKS + 1, dim=-1, largest=False, sorted=True)
    chosen = near.indices[..., :NEAR_BLOCKS].sort(dim=-1).values  # ascending: ties go to the lowest index
    index = (chosen[..., None] * B + torch.arange(B, device=chosen.device)).flatten(-2)
    index = index.clamp(max=S - 1)  # a padded segment (past the end) repeats the last one, which is no nearer
    lead = index.shape[:-1]
    # the chosen segments, gathered by flat row offsets (a broadcast view of the polyline's rows, not a copy)
    table = torch.stack([a[..., 0], a[..., 1], unit[..., 0], unit[..., 1], length, seg_valid.to(length.dtype)], -1)
    rows = torch.arange(math.prod(seg_valid.shape[:-1]), device=index.device).reshape(seg_valid.shape[:-1])
    picked = table.reshape(-1, 6)[rows.broadcast_to(lead)[..., None] * S + index]  # [..., 2 B, 6]
    dist = _segment_distances(points, picked[..., 0:2], picked[..., 2:4], picked[..., 4], picked[..., 5] > 0)
    best, k = dist.min(dim=-1)
    j = index.gather(-1, k[..., None])[..., 0]
    # exact where the next block is farther than the nearest segment found (or no valid block is left out)
    settled = (near.values[..., NEAR_BLOCKS] - BOUND_MARGIN > best.sqrt()) | torch.isinf(near.values[..., NEAR_BLOCKS])
    settled &= torch.isfinite(best) | ~seg_valid.any(-1)
    if not bool(settled.all()):
        bad = (~settled).reshape(-1).nonzero()[:, 0]
        point_rows = torch.arange(math.prod(points.shape[:-1]), device=bad.device).reshape(points.shape[:-1])
        seg = rows.broadcast_to(lead).reshape(-1)[bad]
        full = _segment_distances(points.reshape(-1, 2)[point_rows.broadcast_to(lead).reshape(-1)[bad]],
                                  a.reshape(-1, S, 2)[seg], unit.reshape(-1, S, 2)[seg], length.reshape(-1, S)[seg],
                                  seg_valid.reshape(-1, S)[seg])
        j = j.reshape(-1).clone()
        j[bad] = full.argmin(dim=-1)
        j = j.reshape(lead)
    return torch.where(seg_valid.any(-1), j, 0)


def project_to_polyline(
    points: torch.Tensor, polyline: torch.Tensor, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frenet coordinates of ``points [..., 2]`` on ``polyline [..., P, 2]`` with ``valid [..., P]``.

    Leading dims of ``points`` and ``polyline`` broadcast (points ``[B, Q, 1, 2]`` against lanes
    ``[B, 1, L, P, 2]`` give ``[B, Q, L]``). Returns ``s [...]``: arc length of the projection from the
    first valid point (negative before it, beyond the polyline's length after the last valid point,
    where the end segments are extended linearly); ``d [...]``: signed lateral offset, highway-env's
    ``dot(delta, [-dir_y, dir_x])``; ``heading [...]``: the polyline's tangent heading there. The
    projection is onto the nearest point of the polyline (its nearest segment: :func:`_nearest_segment`). A
    polyline with fewer than two valid points gives ``s = 0``, ``d = inf``, ``heading = 0``.
    """
    a, unit, length, start_s, seg_valid, first, last = _segments(polyline, valid)
    j = _nearest_segment(points, polyline, valid, a, unit, length, seg_valid)  # [...]
    ux, uy = _take(unit[..., 0], j), _take(unit[..., 1], j)
    rel = points - torch.stack([_take(a[..., 0], j), _take(a[..., 1], j)], -1)
    t_j = (rel * torch.stack([ux, uy], -1)).sum(-1)  # as _segment_distances computes it, to the bit
    cross_j = ux * rel[..., 1] - uy * rel[..., 0]
    length_j, start_j = _take(length, j), _take(start_s, j)
    # The first / last valid segment extends to infinity on its open side.
    lo = torch.where(j == first, -torch.inf, 0.0)
    hi = torch.where(j == last, torch.inf, length_j)
    t_j_clamped = torch.maximum(torch.minimum(t_j, hi), lo)
    dist = torch.sqrt((t_j - t_j_clamped) ** 2 + cross_j**2)
    d = torch.where(cross_j >= 0, dist, -dist)
    s = start_j + t_j_clamped
    heading = torch.atan2(uy, ux)
    ok = last >= 0
    s = torch.where(ok, s, 0.0)
    d = torch.where(ok, d, torch.inf)
    heading = torch.where(ok, heading, 0.0)
    return s, d, heading


def polyline_position(
    polyline: torch.Tensor, valid: torch.Tensor, s: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Point ``xy [..., 2]`` and tangent heading ``[...]`` at arc length ``s [...]`` (from the first
    valid point) on ``polyline [..., P, 2]``; the inverse of ``project_to_polyline``.

    ``s`` broadcasts against the polyline's leading dims (for several ``s`` per polyline give the
    polyline a singleton dim: ``polyline[..., None, :, :]`` with ``s [..., Q]``). Beyond the ends the
    end segments are extended linearly. Fewer than two valid points give the first point, heading 0.
    """
    a, unit, length, start_s, seg_valid, first, last = _segments(polyline, valid)
    n = seg_valid.shape[-1]
    index = torch.arange(n, device=polyline.device)
    started = seg_valid & (start_s <= s.unsqueeze(-1))
    j = torch.where(started, index, -1).amax(dim=-1)
    j = torch.where(j < 0, first, j).clamp(0, n - 1)  # before the start: the first segment, extended
    offset = s - _take(start_s, j)
    ux = _take(unit[..., 0], j)
    uy = _take(unit[..., 1], j)
    ok = last >= 0
    offset = torch.where(ok, offset, 0.0)
    x = _take(a[..., 0], j) + offset * ux
    y = _take(a[..., 1], j) + offset * uy
    heading = torch.where(ok, torch.atan2(uy, ux), 0.0)
    return torch.stack([x, y], dim=-1), heading


def lane_coordinates(
    lanes: torch.Tensor, lane_point_valid: torch.Tensor, lane_s0: torch.Tensor, xy: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Coordinates of ``xy [..., Q, 2]`` on every lane ``lanes [..., L, P, 2]``.

    Returns ``s, d, heading [..., Q, L]``; ``s`` is the arc length on the full highway-env lane
    (``lane_s0 [..., L]`` added to the cropped polyline's own arc length).
    """
    s, d, heading = project_to_polyline(
        xy.unsqueeze(-2), lanes.unsqueeze(-4), lane_point_valid.unsqueeze(-3)
    )
    return s + lane_s0.unsqueeze(-2), d, heading


def lane_distance(
    s: torch.Tensor,
    d: torch.Tensor,
    heading: torch.Tensor,
    lane_length: torch.Tensor,
    yaw: torch.Tensor | None = None,
    heading_weight: float = 1.0,
) -> torch.Tensor:
    """highway-env's ``lane.distance_with_heading`` from lane coordinates (all broadcast):
    ``|d| + max(s - length, 0) + max(-s, 0) + heading_weight * |wrap(yaw - heading)|`` (no heading
    term when ``yaw`` is None)."""
    dist = d.abs() + (s - lane_length).clamp_min(0.0) + (-s).clamp_min(0.0)
    if yaw is not None:
        dist = dist + heading_weight * wrap_to_pi(yaw - heading).abs()
    return dist


def closest_lane_coordinates(
    lanes: torch.Tensor,
    lane_point_valid: torch.Tensor,
    lane_valid: torch.Tensor,
    lane_s0: torch.Tensor,
    lane_length: torch.Tensor,
    xy: torch.Tensor,
    yaw: torch.Tensor | None = None,
    heading_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The closest valid lane of each query, as ``RoadNetwork.get_closest_lane_index`` picks it, and
    the query's coordinates on it.

    ``xy [..., Q, 2]``, ``yaw [..., Q]`` or None; lane tensors ``[..., L(, P, 2)]``. Returns
    ``index [..., Q]`` (-1 when the scene has no valid lane) and ``s, d, heading [..., Q]`` on that
    lane (``s`` on the full lane; ``d = inf`` without a lane).
    """
    s, d, heading = lane_coordinates(lanes, lane_point_valid, lane_s0, xy)
    dist = lane_distance(
        s, d, heading, lane_length.unsqueeze(-2), None if yaw is None else yaw.unsqueeze(-1), heading_weight
    )
    dist = torch.where(lane_valid.unsqueeze(-2), dist, torch.inf)
    index = dist.argmin(dim=-1)
    found = lane_valid.any(dim=-1, keepdim=True).expand(index.shape)
    s, d, heading = _take(s, index), _take(d, index), _take(heading, index)
    index = torch.where(found, index, -1)
    d = torch.where(found, d, torch.inf)
    return index, s, d, heading


def closest_lane(
    lanes: torch.Tensor,
    lane_point_valid: torch.Tensor,
    lane_valid: torch.Tensor,
    lane_s0: torch.Tensor,
    lane_length: torch.Tensor,
    xy: torch.Tensor,
    yaw: torch.Tensor | None = None,
    heading_weight: float = 1.0,
) -> torch.Tensor:
    """``[..., Q]`` int64: index of the closest valid lane (see ``closest_lane_coordinates``), -1 if none."""
    return closest_lane_coordinates(
        lanes, lane_point_valid, lane_valid, lane_s0, lane_length, xy, yaw, heading_weight
    )[0]


def on_road(
    lanes: torch.Tensor,
    lane_point_valid: torch.Tensor,
    lane_valid: torch.Tensor,
    lane_s0: torch.Tensor,
    lane_length: torch.Tensor,
    lane_width: torch.Tensor,
    xy: torch.Tensor,
    yaw: torch.Tensor | None = None,
    heading_weight: float = 1.0,
) -> torch.Tensor:
    """``[..., Q]`` bool: highway-env's ``Vehicle.on_road``, i.e. the closest lane's ``on_lane``:
    ``|d| <= width / 2`` and ``-5 <= s < length + 5`` (``s``, ``length`` on the full lane)."""
    index, s, d, _ = closest_lane_coordinates(
        lanes, lane_point_valid, lane_valid, lane_s0, lane_length, xy, yaw, heading_weight
    )
    k = index.clamp_min(0)
    return _on_lane(index >= 0, s, d, _take(lane_width.unsqueeze(-2), k), _take(lane_length.unsqueeze(-2), k))


def _on_lane(found: torch.Tensor, s: torch.Tensor, d: torch.Tensor, width: torch.Tensor,
             length: torch.Tensor) -> torch.Tensor:
    """highway-env's ``lane.on_lane`` from the coordinates on the lane (all ``[...]``, metres):
    ``|d| <= width / 2`` and ``-LANE_END_MARGIN <= s < length + LANE_END_MARGIN``; False where no lane
    was ``found``."""
    return found & (d.abs() <= width / 2) & (s >= -LANE_END_MARGIN) & (s < length + LANE_END_MARGIN)


def lane_terms(
    lanes: torch.Tensor,
    lane_point_valid: torch.Tensor,
    lane_valid: torch.Tensor,
    lane_s0: torch.Tensor,
    lane_length: torch.Tensor,
    lane_width: torch.Tensor,
    lane_speed_limit: torch.Tensor,
    xy: torch.Tensor,
    yaw: torch.Tensor,
    max_elements: int | None = None,
    theta_wrap: str = "remainder",
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """What the reward needs of the lanes, for poses ``xy [*batch, Q, 2]``, ``yaw [*batch, Q]`` (the
    lane tensors' batch dims, ``[*batch, L(, P, 2)]``, then the queries) on their closest lane (with
    heading, ``RoadNetwork.get_closest_lane_index``): each ``[*batch, Q]``

    - ``d`` [m]: the signed lateral offset; ``theta`` [rad]: ``yaw - lane heading``, wrapped by
      ``wrap_to_pi(..., theta_wrap)``; ``v_max`` [m/s]: the lane's speed limit (all 0 without a lane);
    - ``offroad`` bool: not ``Vehicle.on_road`` (not ``on_lane`` of the closest lane, or no lane).

    ``max_elements``: the projection runs in chunks of queries of at most that many
    (queries x lanes x points) elements, bounding its memory (None: one chunk).
    """
    queries = xy.shape[-2]
    chunk = max(1, queries if max_elements is None else max_elements // math.prod(lanes.shape[:-1]))
    parts = [closest_lane_coordinates(lanes, lane_point_valid, lane_valid, lane_s0, lane_length,
                                      xy[..., i:i + chunk, :], yaw[..., i:i + chunk])
             for i in range(0, max(queries, 1), chunk)]
    index, s, d, heading = (torch.cat(x, dim=-1) for x in zip(*parts, strict=True))
    found = index >= 0
    k = index.clamp_min(0)
    offroad = ~_on_lane(found, s, d, lane_width.gather(-1, k), lane_length.gather(-1, k))
    v_max = torch.where(found, lane_speed_limit.gather(-1, k), 0.0)
    theta = torch.where(found, wrap_to_pi(yaw - heading, theta_wrap), 0.0)
    return torch.where(found, d, 0.0), theta, v_max, offroad


@tensorclass
class Scene:
    agents: torch.Tensor
    agent_valid: torch.Tensor
    role: torch.Tensor
    cbv_slot: torch.Tensor
    agent_id: torch.Tensor
    lanes: torch.Tensor
    lane_point_valid: torch.Tensor
    lane_valid: torch.Tensor
    lane_width: torch.Tensor
    lane_speed_limit: torch.Tensor
    lane_left: torch.Tensor
    lane_right: torch.Tensor
    lane_successor: torch.Tensor
    lane_branches: torch.Tensor
    lane_s0: torch.Tensor
    lane_length: torch.Tensor
    time: torch.Tensor
    agent_route: torch.Tensor | None = None  # last: optional, so a Scene may be built without routes

    @property
    def current(self) -> torch.Tensor:
        """``[..., N, F]``: every agent's current frame."""
        return self.agents[..., -1, :]

    @property
    def current_valid(self) -> torch.Tensor:
        """``[..., N]``: agents present at the current frame."""
        return self.agent_valid[..., -1]

    # Geometry on this scene's lanes. ``xy [*batch, *query, 2]`` (``yaw [*batch, *query]``): the
    # scene's batch dims (broadcastable) followed by any query dims; results are ``[*batch, *query]``
    # (``lane_coordinates``: ``[*batch, *query, L]``).

    def _queries(self, xy: torch.Tensor, yaw: torch.Tensor | None):
        nb = len(self.batch_size)
        query = xy.shape[nb:-1]
        flat = xy.reshape(*xy.shape[:nb], -1, 2)
        flat_yaw = None if yaw is None else yaw.reshape(*yaw.shape[:nb], -1)
        return query, flat, flat_yaw

    def _unflatten(self, x: torch.Tensor, query: torch.Size, extra: int = 0) -> torch.Tensor:
        dim = x.dim() - 1 - extra
        return x.reshape(*x.shape[:dim], *query, *x.shape[dim + 1 :])

    def lane_coordinates(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``s, d, heading [*batch, *query, L]`` of ``xy`` on every lane (``s`` on the full lane)."""
        query, flat, _ = self._queries(xy, None)
        out = lane_coordinates(self.lanes, self.lane_point_valid, self.lane_s0, flat)
        return tuple(self._unflatten(x, query, extra=1) for x in out)

    def closest_lane_coordinates(
        self, xy: torch.Tensor, yaw: torch.Tensor | None = None, heading_weight: float = 1.0
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``index, s, d, heading [*batch, *query]`` on the closest valid lane (index -1 if none)."""
        query, flat, flat_yaw = self._queries(xy, yaw)
        out = closest_lane_coordinates(
            self.lanes, self.lane_point_valid, self.lane_valid, self.lane_s0, self.lane_length,
            flat, flat_yaw, heading_weight,
        )
        return tuple(self._unflatten(x, query) for x in out)

    def closest_lane(
        self, xy: torch.Tensor, yaw: torch.Tensor | None = None, heading_weight: float = 1.0
    ) -> torch.Tensor:
        """``[*batch, *query]`` int64: highway-env's closest lane (index into this scene's lanes)."""
        return self.closest_lane_coordinates(xy, yaw, heading_weight)[0]

    def on_road(
        self, xy: torch.Tensor, yaw: torch.Tensor | None = None, heading_weight: float = 1.0
    ) -> torch.Tensor:
        """``[*batch, *query]`` bool: highway-env's ``Vehicle.on_road`` at ``xy`` (heading ``yaw``)."""
        query, flat, flat_yaw = self._queries(xy, yaw)
        out = on_road(
            self.lanes, self.lane_point_valid, self.lane_valid, self.lane_s0, self.lane_length,
            self.lane_width, flat, flat_yaw, heading_weight,
        )
        return self._unflatten(out, query)

    def lane_terms(
        self, xy: torch.Tensor, yaw: torch.Tensor, theta_wrap: str = "remainder"
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``d, theta, v_max, offroad [*batch, *query]``: the reward's lane terms at ``xy`` (heading
        ``yaw``) on this scene's lanes (see the module function ``lane_terms``)."""
        query, flat, flat_yaw = self._queries(xy, yaw)
        out = lane_terms(
            self.lanes, self.lane_point_valid, self.lane_valid, self.lane_s0, self.lane_length,
            self.lane_width, self.lane_speed_limit, flat, flat_yaw, theta_wrap=theta_wrap,
        )
        return tuple(self._unflatten(x, query) for x in out)


# The Scene's map fields (every lane field): what virtual branches share with their real state.
MAP_FIELDS = ("lanes", "lane_point_valid", "lane_valid", "lane_width", "lane_speed_limit", "lane_left", "lane_right",
              "lane_successor", "lane_branches", "lane_s0", "lane_length")


def used_span(lane_valid: torch.Tensor, point_valid: torch.Tensor) -> tuple[int, int]:
    """``(L', P')``: one past the last lane valid in any map of the batch, and one past the last point
    valid on any lane (at least 1 each)."""
    lanes = lane_valid.reshape(-1, lane_valid.shape[-1]).any(0).nonzero()
    points = point_valid.reshape(-1, point_valid.shape[-1]).any(0).nonzero()
    return (int(lanes.max()) + 1 if len(lanes) else 1), (int(points.max()) + 1 if len(points) else 1)


def trim_lanes(scene: Scene) -> Scene:
    """``scene`` without the lanes no state of it has and the points past every lane's last valid one:
    the same answers from every lane query and feature (padding is never valid, and lane indices are
    kept), at the cost of what is used. A Scene padded to a larger shape (``env=mix`` pads every scenario
    to the largest) then costs what it does alone."""
    L, P = scene.lane_point_valid.shape[-2:]
    Lk, Pk = used_span(scene.lane_valid, scene.lane_point_valid)
    Pk = min(P, max(Pk, 2))  # a polyline needs one segment, even an invalid one
    if (Lk, Pk) == (L, P):
        return scene
    fields = {f.name: getattr(scene, f.name) for f in dataclasses.fields(Scene)}
    for name in MAP_FIELDS:
        x = fields[name]
        fields[name] = (x[..., :Lk, :Pk, :] if name == "lanes" else x[..., :Lk, :Pk] if name == "lane_point_valid"
                        else x[..., :Lk, :] if name == "lane_branches" else x[..., :Lk])
    return Scene(**fields, batch_size=scene.batch_size)


# Cheaper lane sets with the same closest-lane answers, for the forward simulation's many lane queries.


def valid_lanes_first(scene: Scene) -> dict[str, torch.Tensor]:
    """The lane fields of ``scene [B]`` that ``lane_terms`` takes, with each state's valid lanes first
    (order kept), trimmed to the largest valid count and to the span of valid points: the same
    closest-lane answers as the full fields (invalid lanes and points never win), at a fraction of the
    projection's cost. (Lane indices into them are not the scene's: no lane graph is kept.)"""
    lane_valid = scene.lane_valid
    count = int(lane_valid.sum(-1).max().clamp_min(1))
    order = torch.argsort((~lane_valid).to(torch.int8), dim=-1, stable=True)[:, :count]
    point_any = scene.lane_point_valid.any(0).any(0)
    cols = point_any.nonzero().squeeze(-1)
    p0, p1 = (int(cols[0]), int(cols[-1]) + 1) if cols.numel() else (0, point_any.shape[0])

    def take(x: torch.Tensor) -> torch.Tensor:
        idx = order.reshape(*order.shape, *(1,) * (x.dim() - 2)).expand(*order.shape, *x.shape[2:])
        return x.gather(1, idx)

    return dict(
        lanes=take(scene.lanes[:, :, p0:p1]), lane_point_valid=take(scene.lane_point_valid[:, :, p0:p1]),
        lane_valid=take(lane_valid), lane_s0=take(scene.lane_s0), lane_length=take(scene.lane_length),
        lane_width=take(scene.lane_width), lane_speed_limit=take(scene.lane_speed_limit),
    )


STRAIGHT_TOLERANCE = 1e-3  # [m] a lane whose points all lie this close to its end-to-end chord is straight


def straight_lanes(scene: Scene, tolerance: float = STRAIGHT_TOLERANCE) -> Scene:
    """``scene`` with every straight lane polyline reduced to its first and last valid point.

    The Scene export resamples every lane at a fixed spacing (141 points for 280 m), also highway-env's
    straight lanes, which it stores as exact lines. A lane whose valid points lie within ``tolerance``
    of the chord between its end points, in order, is that chord: projections, arc lengths, headings,
    the linear extension past the ends and the featurizer's resampling are unchanged (up to the float
    rounding of the exported points), at a fraction of the cost of every lane query of the rollout.
    Curved lanes keep their points; the point dim shrinks to the longest lane still needed (2 when all
    are straight). ``scene [B]``; returns a new Scene sharing the agent fields."""
    lanes, pv = scene.lanes, scene.lane_point_valid  # [B, L, P, 2], [B, L, P]
    n_points = lanes.shape[-2]
    index = torch.arange(n_points, device=lanes.device)
    first = torch.where(pv, index, n_points).amin(-1).clamp(max=n_points - 1)
    last = torch.where(pv, index, -1).amax(-1)
    a = lanes.gather(-2, first[..., None, None].expand(*first.shape, 1, 2))  # [B, L, 1, 2]
    b = lanes.gather(-2, last.clamp_min(0)[..., None, None].expand(*last.shape, 1, 2))
    chord = (b - a).squeeze(-2)
    length = torch.linalg.vector_norm(chord, dim=-1)
    u = chord / length.clamp_min(1e-6).unsqueeze(-1)
    rel = lanes - a
    lon = (rel * u.unsqueeze(-2)).sum(-1)
    lat = (u[..., None, 0] * rel[..., 1] - u[..., None, 1] * rel[..., 0]).abs()
    pairs = pv[..., 1:] & pv[..., :-1]
    straight = ((pv.sum(-1) >= 2) & (length > 1e-6) & ((lat <= tolerance) | ~pv).all(-1)
                & ((lon[..., 1:] - lon[..., :-1] >= -tolerance) | ~pairs).all(-1))
    keep = int(torch.where(straight, 2, last + 1).max().clamp(2, n_points))
    two = torch.cat([a, b], dim=-2)  # [B, L, 2, 2]
    two = torch.cat([two, lanes.new_zeros(*two.shape[:-2], keep - 2, 2)], dim=-2)
    two_valid = index[:keep] < 2
    new_lanes = torch.where(straight[..., None, None], two, lanes[..., :keep, :])
    new_valid = torch.where(straight[..., None], two_valid, pv[..., :keep])
    fields = {f.name: getattr(scene, f.name) for f in dataclasses.fields(Scene)}
    return Scene(**{**fields, "lanes": new_lanes, "lane_point_valid": new_valid}, batch_size=scene.batch_size)
