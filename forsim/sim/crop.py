"""The Scene's lane crop, batched over ``E`` worlds: the one implementation both real worlds export lanes with.

``forsim.envs.world.World`` (one highway-env world) calls :func:`crop_lanes` with ``E = 1`` on its network read as a
float64 :class:`forsim.sim.road.Road`; ``forsim.envs.torch_world.TorchWorld`` calls it on its ``E`` worlds' road. Each
lane is cropped to ``[s_av - crop_back, s_av - crop_back + (points - 1) spacing]`` of arc length around the AV's
projection ``s_av`` on it (its highway-env ``local_coordinates`` as an arc length in its centre-line table,
:func:`forsim.sim.road.arc_length_at`) and resampled every ``spacing`` in that table
(:func:`forsim.sim.road.centre_points`): a point is kept if it lies on the lane or is the first one beyond an
end, clamped onto that end (so the lane's exact ends are end points). The ``max_lanes`` lanes nearest the AV by
highway-env's ``lane.distance`` (rounded to ``LANE_RANK_DECIMALS``, the first in map order of equals) with at least
two points in the window are kept.
"""

from __future__ import annotations

import math

import torch

from forsim.scene import LANE_RANK_DECIMALS
from forsim.sim.road import Road, arc_length_at, centre_points, lane_distance, lane_frame


def crop_lanes(road: Road, av_xy: torch.Tensor, successor: torch.Tensor, branches: torch.Tensor,
               spacing: torch.Tensor, crop_back: torch.Tensor, points: torch.Tensor, max_lanes: int,
               pad_points: int) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """The Scene's lane fields around each world's AV (module docstring).

    Args:
        road: ``E`` worlds of ``La`` lane slots (padded slots, ``valid`` False, are never kept); any float dtype,
            the crop itself is computed in float64.
        av_xy: ``[E, 2]`` the AV's position [m].
        successor: ``[E, La]`` int64 each lane's successor in the Scene (a lane slot; -1: none), U-turns dropped.
        branches: ``[E, La, B]`` int64 the other ways on at each lane's end (lane slots; -1 pads).
        spacing: ``[E]`` float [m] between resampled points.
        crop_back: ``[E]`` float [m] of lane kept behind the AV's projection.
        points: ``[E]`` int64 the crop's own points per world (``crop_back + crop_ahead`` every ``spacing``, plus
            one), at most ``pad_points``: the points past them are invalid.
        max_lanes: ``L``, the lanes kept.
        pad_points: ``P``, the points of every exported lane.

    Returns:
        ``(fields, remap)``. ``fields``: the Scene's lane fields, batch ``[E]``: ``lanes [E, L, P, 2]`` float32 [m]
        (0 at invalid points), ``lane_point_valid [E, L, P]`` bool, ``lane_valid [E, L]`` bool (the kept lanes first,
        nearest first), ``lane_width``, ``lane_speed_limit`` ``[E, L]`` float32 [m, m/s], ``lane_left``,
        ``lane_right``, ``lane_successor`` ``[E, L]`` and ``lane_branches [E, L, B]`` int64 (Scene lane indices, -1:
        none or not kept; a lane's branches in the Scene first, in map order), ``lane_s0 [E, L]`` float32 [m] (the
        arc length of the first valid point), ``lane_length [E, L]`` float32 [m] (the lane's full arc length); the
        padding lanes are 0 / False / -1. ``remap [E, La + 1]`` int64: each lane slot's Scene index (-1 if not
        kept; the last column maps -1 to -1).
    """
    E, La = road.valid.shape
    L, P = int(max_lanes), int(pad_points)
    f64 = torch.float64
    lon, lat = lane_frame(road, av_xy[:, None])  # [E, 1, La]: the AV on every lane
    lon, lat = lon.to(f64), lat.to(f64)
    distance = lane_distance(road, lon, lat)[:, 0]  # highway-env's lane.distance, to rank the lanes by
    lon = lon[:, 0]
    s_av = arc_length_at(road, lon.to(road.length.dtype)).to(f64)
    step = spacing.to(f64)[:, None, None]  # [E, 1, 1]
    grid = torch.arange(P, dtype=f64, device=road.valid.device)
    s = (s_av - crop_back.to(f64)[:, None])[..., None] + step * grid  # [E, La, P]
    length = road.arc_length.to(f64)[..., None]
    eps = 1e-3 * step
    # a point is kept if it is on the lane or the first one beyond an end (clamped onto that end), and one of the
    # world's own points
    point_ok = (s + step > eps) & (s - step < length - eps) & (grid < points[:, None, None])
    s = torch.minimum(s.clamp(min=0.0), length)
    xy = centre_points(road, s.to(road.arc_s.dtype))  # [E, La, P, 2]
    candidate = (point_ok.sum(-1) >= 2) & road.valid
    rank = torch.where(candidate, torch.round(distance, decimals=LANE_RANK_DECIMALS), math.inf)
    order = torch.sort(rank, dim=1, stable=True).indices[:, :L]  # [E, min(La, L)]: the candidates first
    kept = candidate.gather(1, order)  # [E, L] a prefix: the Scene's valid lanes
    if order.shape[1] < L:  # fewer lane slots than Scene lanes: the rest pad (slot 0, not kept)
        order = torch.cat([order, order.new_zeros(E, L - order.shape[1])], 1)
        kept = torch.cat([kept, kept.new_zeros(E, L - kept.shape[1])], 1)
    remap = torch.full((E, La + 1), -1, dtype=torch.int64, device=order.device)
    remap.scatter_(1, torch.where(kept, order, La), torch.arange(L, device=order.device).expand(E, L))
    remap[:, La] = -1  # where the lanes not kept were scattered

    at = order[..., None].expand(E, L, P)
    kept_s = s.gather(1, at)
    kept_pts = point_ok.gather(1, at) & kept[..., None]
    lanes = (xy.gather(1, order[..., None, None].expand(E, L, P, 2)) * kept_pts[..., None]).float()
    first = kept_pts.to(torch.int8).argmax(-1, keepdim=True)
    s0 = (kept_s.gather(2, first)[..., 0] * kept).float()
    # per lane: the float fields, then the topology as Scene indices (-1 reads remap's last column, -1)
    floats = torch.stack([road.width, road.speed_limit, road.arc_length], -1)
    floats = (floats.gather(1, order[..., None].expand(E, L, 3)) * kept[..., None]).float()
    floats = floats.permute(2, 0, 1).contiguous()  # [3, E, L]: each field contiguous
    ids = torch.cat([torch.stack([road.left, road.right, successor], -1), branches], -1)  # [E, La, 3 + B]
    ids = ids.gather(1, order[..., None].expand(E, L, ids.shape[-1])).remainder(La + 1)  # -1 -> La
    ids = torch.where(kept[..., None], remap.gather(1, ids.reshape(E, -1)).reshape(ids.shape), -1)
    scene_branches = ids[..., 3:]
    scene_branches = scene_branches.gather(-1, torch.argsort((scene_branches < 0).to(torch.int8), dim=-1,
                                                             stable=True))
    ids = ids[..., :3].permute(2, 0, 1).contiguous()  # [3, E, L]
    fields = dict(
        lanes=lanes, lane_point_valid=kept_pts, lane_valid=kept, lane_width=floats[0], lane_speed_limit=floats[1],
        lane_left=ids[0], lane_right=ids[1], lane_successor=ids[2], lane_branches=scene_branches, lane_s0=s0,
        lane_length=floats[2],
    )
    return fields, remap
