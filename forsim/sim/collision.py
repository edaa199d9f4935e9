"""Oriented-box collision tests (separating-axis theorem), batched over any leading dims.

A box is ``[..., 5]`` = ``(x, y, yaw, length, width)`` with its centre at (x, y), as highway-env's
``RoadObject.polygon``. Two rectangles are disjoint iff one of the four edge normals separates
them; along a unit axis ``u`` the projection of a box has half-extent
``L/2 |u . e_long| + W/2 |u . e_lat|``, so no corners are ever built. As in highway-env's
``utils.are_polygons_intersecting``, touching boxes (zero gap) count as intersecting.
"""

from __future__ import annotations

import torch

from forsim.scene import AgentFeature

BOX_X, BOX_Y, BOX_YAW, BOX_LENGTH, BOX_WIDTH = 0, 1, 2, 3, 4

_BOX_FEATURES = [AgentFeature.X, AgentFeature.Y, AgentFeature.YAW, AgentFeature.LENGTH, AgentFeature.WIDTH]


def boxes_from_agents(
    agents: torch.Tensor,
    length_margin: float = 0.0,
    width_margin: float = 0.0,
    speed_margin: float = 0.0,
) -> torch.Tensor:
    """Agent features -> boxes, optionally inflated for safety.

    Args:
        agents: ``[..., F]`` one frame in the ``AgentFeature`` layout.
        length_margin, width_margin: added to the full length / width [m] (half on each side).
        speed_margin: [s] the box is also extended *forward* by ``speed_margin * |speed|`` metres
            (the centre moves forward by half of it), a speed-dependent safety buffer.
    Returns:
        ``[..., 5]`` boxes.
    """
    boxes = agents[..., _BOX_FEATURES]
    if length_margin == 0.0 and width_margin == 0.0 and speed_margin == 0.0:
        return boxes
    return inflate_boxes(
        boxes, length_margin, width_margin, speed_margin * agents[..., AgentFeature.SPEED].abs()
    )


def inflate_boxes(
    boxes: torch.Tensor,
    length_margin: float | torch.Tensor = 0.0,
    width_margin: float | torch.Tensor = 0.0,
    forward_margin: float | torch.Tensor = 0.0,
) -> torch.Tensor:
    """Grow boxes: ``length += length_margin + forward_margin``, ``width += width_margin``.

    ``length_margin`` / ``width_margin`` grow the box symmetrically; ``forward_margin`` ``[...]`` [m]
    extends only the front (the centre shifts forward by half of it).
    Args:
        boxes: ``[..., 5]``.
    Returns:
        ``[..., 5]`` new boxes.
    """
    yaw = boxes[..., BOX_YAW]
    shift = 0.5 * torch.as_tensor(forward_margin, dtype=boxes.dtype, device=boxes.device)
    return torch.stack(
        (
            boxes[..., BOX_X] + shift * torch.cos(yaw),
            boxes[..., BOX_Y] + shift * torch.sin(yaw),
            yaw,
            boxes[..., BOX_LENGTH] + length_margin + 2.0 * shift,
            boxes[..., BOX_WIDTH] + width_margin,
        ),
        dim=-1,
    )


def boxes_intersect(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether oriented boxes overlap (touching counts).

    Args:
        a, b: ``[..., 5]`` boxes, broadcastable against each other.
    Returns:
        ``[...]`` bool (the broadcast batch shape).
    """
    dx = b[..., BOX_X] - a[..., BOX_X]
    dy = b[..., BOX_Y] - a[..., BOX_Y]
    ca, sa = torch.cos(a[..., BOX_YAW]), torch.sin(a[..., BOX_YAW])
    cb, sb = torch.cos(b[..., BOX_YAW]), torch.sin(b[..., BOX_YAW])
    hla, hwa = 0.5 * a[..., BOX_LENGTH], 0.5 * a[..., BOX_WIDTH]
    hlb, hwb = 0.5 * b[..., BOX_LENGTH], 0.5 * b[..., BOX_WIDTH]
    # |cos| and |sin| of the relative yaw: the cross-projections of the two boxes' axes.
    cos_rel = (ca * cb + sa * sb).abs()
    sin_rel = (sa * cb - ca * sb).abs()
    # Centre offset along a's axes and along b's axes.
    da_long = (dx * ca + dy * sa).abs()
    da_lat = (-dx * sa + dy * ca).abs()
    db_long = (dx * cb + dy * sb).abs()
    db_lat = (-dx * sb + dy * cb).abs()
    separated = (
        (da_long > hla + hlb * cos_rel + hwb * sin_rel)
        | (da_lat > hwa + hlb * sin_rel + hwb * cos_rel)
        | (db_long > hlb + hla * cos_rel + hwa * sin_rel)
        | (db_lat > hwb + hla * sin_rel + hwa * cos_rel)
    )
    return ~separated


def pairwise_collisions(boxes: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Every pair of boxes in a set.

    Args:
        boxes: ``[..., N, 5]``.
        valid: optional ``[..., N]`` bool; invalid boxes collide with nothing.
    Returns:
        ``[..., N, N]`` bool, symmetric, diagonal False.
    """
    hits = boxes_intersect(boxes.unsqueeze(-2), boxes.unsqueeze(-3))
    n = boxes.shape[-2]
    hits &= ~torch.eye(n, dtype=torch.bool, device=boxes.device)
    if valid is not None:
        hits &= valid.unsqueeze(-1) & valid.unsqueeze(-2)
    return hits


def collides_with_any(boxes: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """``[..., N, 5]`` boxes -> ``[..., N]`` bool: the box overlaps at least one other valid box."""
    return pairwise_collisions(boxes, valid).any(dim=-1)


def _interval_distance(min_a: torch.Tensor, max_a: torch.Tensor, min_b: torch.Tensor,
                       max_b: torch.Tensor) -> torch.Tensor:
    """highway-env's ``utils.interval_distance``: ``min_b - max_a`` if ``min_a < min_b`` else ``min_a - max_b``."""
    return torch.where(min_a < min_b, min_b - max_a, min_a - max_b)


def sat_collisions(
    boxes: torch.Tensor,
    displacement: torch.Tensor,
    reach: torch.Tensor,
    valid: torch.Tensor,
    static: torch.Tensor | None = None,
    rank: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """highway-env's collision step, ``Road.step``'s ``vehicle.handle_collisions(other, dt)`` for every pair
    ``i < j`` of a set of vehicles in order (``rank [..., N]``, a permutation of ``0 .. N - 1`` per set: each box's
    place in ``road.vehicles``; default the box order), batched.

    Per pair (``a`` = box ``i``, ``b`` = box ``j``), as ``RoadObject._is_colliding`` and
    ``utils.are_polygons_intersecting``:

    1. skip it if the centres are further apart than half the two diagonals plus ``reach[i]`` (``a``'s
       ``speed * dt``);
    2. on each of the 8 edge normals (``a``'s then ``b``'s, in polygon order), the projections' interval
       distance now (``intersecting`` if none is positive) and with ``a``'s interval stretched by the
       relative displacement (``will_intersect`` likewise);
    3. the translation: the first normal of least ``|distance|`` (stretched), pointing from ``b`` to ``a``,
       times that distance.

    ``intersecting`` crashes both. ``will_intersect`` gives ``a`` the impact ``+translation / 2`` and ``b``
    ``-translation / 2`` (applied in the next ``Vehicle.step``, which then marks them crashed); a vehicle in
    several such pairs keeps the last pair's, in highway-env's loop order. Boxes marked ``static`` (highway-env's
    ``Obstacle``s: put them last, as ``road.objects`` are checked after the vehicles) are never paired with each
    other and take no impact; their partner takes the whole translation, not half.

    Args:
        boxes: ``[..., N, 5]``; displacement: ``[..., N, 2]`` each vehicle's ``velocity * dt`` [m];
        reach: ``[..., N]`` ``speed * dt`` [m]; valid, static: ``[..., N]`` bool.
    Returns:
        ``(hit [..., N] bool, impact [..., N, 2], has_impact [..., N] bool)``.
    """
    batch, n = boxes.shape[:-2], boxes.shape[-2]
    boxes, displacement = boxes.reshape(-1, n, 5), displacement.reshape(-1, n, 2)
    reach, valid = reach.reshape(-1, n), valid.reshape(-1, n)
    static = None if static is None else static.reshape(-1, n)
    diagonal = torch.hypot(boxes[..., BOX_LENGTH], boxes[..., BOX_WIDTH])
    x, y = boxes[..., BOX_X], boxes[..., BOX_Y]
    dx, dy = x.unsqueeze(-2) - x.unsqueeze(-1), y.unsqueeze(-2) - y.unsqueeze(-1)  # [B, i, j] (x, y apart: faster)
    radius = (diagonal.unsqueeze(-1) + diagonal.unsqueeze(-2)) / 2 + reach.unsqueeze(-1)
    near = (dx * dx + dy * dy <= radius * radius) & (radius >= 0)  # |gap| <= radius, without the root
    if rank is None:
        rank = torch.arange(n, device=boxes.device).expand(boxes.shape[0], n)
    rank = rank.reshape(-1, n)
    upper = rank.unsqueeze(-1) < rank.unsqueeze(-2)  # [B, i, j]: i before j (a = i, b = j)
    pair = near & upper & valid.unsqueeze(-1) & valid.unsqueeze(-2)
    if static is not None:
        pair &= ~(static.unsqueeze(-1) & static.unsqueeze(-2))
    w, i, j = pair.nonzero(as_tuple=True)
    # Only the pairs close enough to collide (few): [P, ...]
    intersecting, will, translation = _sat_pairs(boxes[w, i], boxes[w, j], displacement[w, i] - displacement[w, j])

    shape = (boxes.shape[0], n, n)
    hit = torch.zeros(shape, dtype=torch.bool, device=boxes.device)
    hit[w, i, j] = intersecting
    hit = (hit | hit.transpose(-1, -2)).any(-1)
    # Each vehicle keeps the impact of the last pair in loop order (i ascending, then j) that gives it one.
    order = torch.where(will, rank[w, i] * n + rank[w, j], -1)
    last = torch.full((boxes.shape[0], n), -1, dtype=torch.int64, device=boxes.device)
    flat = last.view(-1)
    flat.scatter_reduce_(0, w * n + i, order, reduce="amax")
    flat.scatter_reduce_(0, w * n + j, order, reduce="amax")
    impact = torch.zeros(boxes.shape[0], n, 2, dtype=boxes.dtype, device=boxes.device)
    for vehicle, partner, sign in ((i, j, 1.0), (j, i, -1.0)):
        mine = will & (flat[w * n + vehicle] == order)
        share = translation.new_full((len(vehicle), 1), 0.5)
        if static is not None:
            share = torch.where(static[w, partner, None], 1.0, share)
            mine &= ~static[w, vehicle]
        impact[w[mine], vehicle[mine]] = (sign * share * translation)[mine]
    has_impact = (last >= 0) if static is None else (last >= 0) & ~static
    return hit.reshape(batch + (n,)), impact.reshape(batch + (n, 2)), has_impact.reshape(batch + (n,))


def _sat_pairs(a: torch.Tensor, b: torch.Tensor,
               relative: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``utils.are_polygons_intersecting`` for pairs of boxes ``a, b [P, 5]`` and ``a``'s displacement relative
    to ``b`` ``[P, 2]``: ``(intersecting [P], will_intersect [P], translation [P, 2])`` (steps 2-3 above)."""

    def normals(box):  # RoadObject.polygon's edge normals, in order
        c, s = torch.cos(box[:, BOX_YAW]), torch.sin(box[:, BOX_YAW])
        long, lat = torch.stack((c, s), -1), torch.stack((-s, c), -1)
        return [-long, lat, long, -lat]

    def extent(box, normal):  # half the projection of a box on unit axes [P, 8, 2]
        c, s = torch.cos(box[:, BOX_YAW, None]), torch.sin(box[:, BOX_YAW, None])
        along = (normal[..., 0] * c + normal[..., 1] * s).abs()
        across = (-normal[..., 0] * s + normal[..., 1] * c).abs()
        return 0.5 * box[:, BOX_LENGTH, None] * along + 0.5 * box[:, BOX_WIDTH, None] * across

    axes = torch.stack(normals(a) + normals(b), 1)  # [P, 8, 2]
    ca = (a[:, None, :2] * axes).sum(-1)
    cb = (b[:, None, :2] * axes).sum(-1)
    ha, hb = extent(a, axes), extent(b, axes)
    min_a, max_a, min_b, max_b = ca - ha, ca + ha, cb - hb, cb + hb
    intersecting = (_interval_distance(min_a, max_a, min_b, max_b) <= 0).all(-1)
    push = (axes * relative[:, None]).sum(-1)
    min_a = torch.where(push < 0, min_a + push, min_a)
    max_a = torch.where(push < 0, max_a, max_a + push)
    distance = _interval_distance(min_a, max_a, min_b, max_b)
    will = (distance <= 0).all(-1)
    least = distance.abs().argmin(-1)  # the first of equals, as highway-env's strict "<"
    axis = axes[torch.arange(len(least), device=a.device), least]
    towards_a = ((a[:, :2] - b[:, :2]) * axis).sum(-1, keepdim=True) > 0
    translation = distance.abs().gather(-1, least[:, None]) * torch.where(towards_a, axis, -axis)
    return intersecting, will, translation
