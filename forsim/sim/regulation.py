"""highway-env's ``RegulatedRoad`` (``highway_env/road/regulation.py``), the intersection's right of way, batched in
torch over ``[E, N]`` vehicles (:class:`forsim.sim.traffic.Traffic`) on a :class:`forsim.sim.road.Road`.

Every ``int(1 / dt / REGULATION_FREQUENCY)`` road steps (:func:`regulation_period`; ``RegulatedRoad.step`` counts the
steps since the road was made, the intersection's 3 s of warm-up traffic included, and enforces after the frame's
``road.act()``, before the vehicles move) highway-env runs ``enforce_road_rules``:

1. unfreeze: every yielding vehicle whose ``yield_timer`` reached ``YIELD_DURATION * REGULATION_FREQUENCY`` gets
   ``target_speed = lane.speed_limit`` (its current lane's) and stops yielding. ``YIELD_DURATION`` is 0 and a
   yielding vehicle's timer starts at 0, so every yielding vehicle is unfrozen: no timer is kept here;
2. freeze: for every pair ``i < j`` of ``road.vehicles`` that ``is_conflict_possible`` (:func:`conflicts`), the
   vehicle ``respect_priorities`` picks (:func:`yielders`) gets ``target_speed = 0`` and yields. highway-env
   freezes only a ``ControlledVehicle`` that is not an ``MDPVehicle``: every forsim vehicle is an ``IDMVehicle``.

Neither step reads what the other pairs decided (the predictions use the speed, not the target speed), so the pairs
are tested all at once (:func:`enforce_road_rules`). Crashed vehicles take part, as in highway-env's loop over
``road.vehicles``; padded slots (``alive`` False) do not.

Constants are highway-env 1.12's, under its names.
"""

from __future__ import annotations

import numpy as np
import torch

from forsim.sim.bicycle import VEHICLE_LENGTH, VEHICLE_WIDTH
from forsim.sim.road import Road, lane_frame, take_lanes
from forsim.sim.traffic import Traffic, route_entry

REGULATION_FREQUENCY = 2  # [Hz] RegulatedRoad.REGULATION_FREQUENCY: road rules enforced twice a second
YIELD_DURATION = 0.0  # [s] RegulatedRoad.YIELD_DURATION: a yielding vehicle is unfrozen at the next enforcement
HORIZON = 3.0  # [s] is_conflict_possible's horizon: predicted at STEP, 2 STEP, ... < HORIZON (11 times)
STEP = 0.25  # [s] is_conflict_possible's step
CONFLICT_DISTANCE = VEHICLE_LENGTH  # [m] is_conflict_possible's pre-check: boxes tested only within v1.LENGTH
BOX_LENGTH = 1.5 * VEHICLE_LENGTH  # [m] is_conflict_possible's box: 1.5 LENGTH along the heading
BOX_WIDTH = 0.9 * VEHICLE_WIDTH  # [m] ... by 0.9 WIDTH across

# utils.rect_corners(include_midpoints=True, include_center=True), in its order: the 4 corners, the centre, the
# midpoints of the rear and front edges, then of the two sides, in units of (length / 2, width / 2)
_BOX_POINTS = ((-1.0, -1.0), (-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (0.0, 0.0), (-1.0, 0.0), (1.0, 0.0), (0.0, -1.0),
               (0.0, 1.0))


def regulation_period(dt: float) -> int:
    """``int(1 / dt / REGULATION_FREQUENCY)``: the road steps of ``dt`` [s] between two ``enforce_road_rules``
    (``RegulatedRoad.step``: due where the road's step count, counted after the increment, is a multiple of it)."""
    return int(1 / dt / REGULATION_FREQUENCY)


def prediction_times(horizon: float = HORIZON, step: float = STEP, dtype: torch.dtype = torch.float64,
                     device: torch.device | str = "cpu") -> torch.Tensor:
    """``[K]`` ``np.arange(step, horizon, step)`` [s], is_conflict_possible's times (K = 11 for 3 s by 0.25 s)."""
    return torch.as_tensor(np.arange(step, horizon, step), dtype=dtype, device=device)


def predict_constant_speed(traffic: Traffic, road: Road,
                           times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """highway-env's ``ControlledVehicle.predict_trajectory_constant_speed(times)`` for every vehicle.

    The vehicle's lon on its current lane (``traffic.lane``, ``lane.local_coordinates``) plus ``speed t`` is laid
    along its route (``RoadNetwork.position_heading_along_route(route, lon, 0, lane_index)`` with ``route =
    self.route or [self.lane_index]``): from the route's head (``route_head``; no route, or none left: the current
    lane), the head's lane being ``route_lane`` where the head is entry 0 and has a lane id, else the road's lane
    with the current lane's id (``_get_route_head_with_id``); while an entry follows and ``lon > lane.length``,
    ``lon -= lane.length`` and the next entry. The point is then ``lane.position(lon, 0)`` and
    ``lane.heading_at(lon)`` (:meth:`Road.position`, :meth:`Road.heading_at`), extrapolated past the last lane's
    end (straight on, or on round the circle) or before a lane's start (a negative lon), as highway-env's lanes do.

    The route is laid from its head whether or not the head is the current road: after ``next_lane`` has popped
    the current road (``follow_road``, half a ``LANE_END_MARGIN`` before the lane's end) the vehicle's lon on its
    current lane is laid along the next road from that road's start, as highway-env does.

    One departure: where the head road has fewer lanes than the current lane's id, highway-env raises an
    ``IndexError`` (``_get_route_head_with_id`` compares the id with the *current* road's lane count); here the
    road's last lane is taken. No road with a ``RegulatedRoad`` (the intersection: one lane a road) has one.

    Args:
        traffic: ``[E, N]`` (``x, y`` [m], ``speed`` [m/s], ``lane``, ``route``, ``route_head``, ``route_lane``).
        road: ``[E]``.
        times: ``[K]`` [s] (:func:`prediction_times`).
    Returns:
        ``(xy [E, N, K, 2] [m], heading [E, N, K] [rad])``; padded slots (``alive`` False) hold garbage.
    """
    E, N = traffic.x.shape
    times = torch.as_tensor(times, dtype=traffic.speed.dtype, device=traffic.speed.device)
    K = times.shape[0]
    lane = traffic.lane.clamp(min=0)
    lon_all, _ = lane_frame(road, traffic.xy)  # [E, N, La]
    start_lon = lon_all.gather(2, lane[..., None])[..., 0]
    lon = start_lon[..., None] + traffic.speed[..., None] * times  # [E, N, K]

    route = traffic.route  # [E, N, R]
    R = route.shape[-1]
    current_id = lane - take_lanes(road.edge_lane0, take_lanes(road.edge, lane))  # lane_index[2]
    has_route = route_entry(route, traffic.route_head) >= 0 if R else torch.zeros_like(traffic.alive)
    planned = traffic.route_lane >= 0

    def route_lane(position: torch.Tensor) -> torch.Tensor:
        """``[E, N, K]`` the lane slot of route entry ``position [E, N, K]`` (``_get_route_head_with_id``)."""
        edge = route.gather(2, position.clamp(max=R - 1)).clamp(min=0) if R else torch.zeros_like(position)
        flat = edge.reshape(E, N * K)
        count = take_lanes(road.edge_lanes, flat).reshape(E, N, K)
        first = take_lanes(road.edge_lane0, flat).reshape(E, N, K)
        out = first + torch.minimum(current_id[..., None], count - 1)
        out = torch.where((position == 0) & planned[..., None], traffic.route_lane[..., None], out)
        return torch.where(has_route[..., None], out, lane[..., None])

    position = traffic.route_head[..., None].expand(E, N, K)
    on = route_lane(position)
    length = road.length
    for _ in range(max(R - 1, 0)):  # each pass moves on at most one road: a route has at most R of them
        nxt = position + 1
        follows = (nxt < R) & (route.gather(2, nxt.clamp(max=R - 1)) >= 0) & has_route[..., None]
        lane_length = take_lanes(length, on.reshape(E, N * K)).reshape(E, N, K)
        move = follows & (lon > lane_length)
        lon = torch.where(move, lon - lane_length, lon)
        position = torch.where(move, nxt, position)
        on = torch.where(move, route_lane(position), on)

    flat_lane, flat_lon = on.reshape(E, N * K), lon.reshape(E, N * K)
    xy = road.position(flat_lane, flat_lon).reshape(E, N, K, 2)
    heading = road.heading_at(flat_lane, flat_lon).reshape(E, N, K)
    return xy, heading


def _corners_inside(center_a: torch.Tensor, angle_a: torch.Tensor, center_b: torch.Tensor,
                    angle_b: torch.Tensor) -> torch.Tensor:
    """``[Q]`` ``utils.has_corner_inside(rect_a, rect_b)`` for ``Q`` pairs of ``BOX_LENGTH x BOX_WIDTH`` boxes
    (``center [Q, 2]`` [m], ``angle [Q]`` [rad]): some of box a's 9 points (``rect_corners`` with midpoints and
    centre) is ``point_in_rotated_rectangle`` of box b.

    highway-env's ``point_in_rotated_rectangle`` turns ``point - center`` by ``+angle`` (``r = [[c, -s], [s, c]]``,
    ``ru = r.dot(point - center)``), not by ``-angle`` into the box's frame: the box it tests against is box b
    mirrored about its centre's axis lines, which coincides with box b only where its heading is a multiple of
    pi / 2. Kept as is: it is what decides who yields.
    """
    points = torch.tensor(_BOX_POINTS, dtype=center_a.dtype, device=center_a.device)
    qx, qy = points[:, 0] * (BOX_LENGTH / 2), points[:, 1] * (BOX_WIDTH / 2)  # [9]
    ca, sa = torch.cos(angle_a)[:, None], torch.sin(angle_a)[:, None]
    px = ca * qx - sa * qy + center_a[:, 0, None]  # [Q, 9] rect_corners: rotation @ corners + center
    py = sa * qx + ca * qy + center_a[:, 1, None]
    dx, dy = px - center_b[:, 0, None], py - center_b[:, 1, None]
    cb, sb = torch.cos(angle_b)[:, None], torch.sin(angle_b)[:, None]
    ux, uy = cb * dx - sb * dy, sb * dx + cb * dy
    inside = (ux >= -BOX_LENGTH / 2) & (ux <= BOX_LENGTH / 2) & (uy >= -BOX_WIDTH / 2) & (uy <= BOX_WIDTH / 2)
    return inside.any(-1)


def conflicts(traffic: Traffic, road: Road, horizon: float = HORIZON, step: float = STEP) -> torch.Tensor:
    """highway-env's ``RegulatedRoad.is_conflict_possible(v1, v2, horizon, step)`` for every pair of alive
    vehicles: at some time of ``np.arange(step, horizon, step)`` [s] of both vehicles' constant-speed predictions
    (:func:`predict_constant_speed`) the centres are within ``v1.LENGTH`` (``CONFLICT_DISTANCE``, the fast
    pre-check: ``norm(p2 - p1) > LENGTH`` skips the time) and ``utils.rotated_rectangles_intersect`` of the
    ``1.5 LENGTH x 0.9 WIDTH`` boxes at the predicted positions and headings (``has_corner_inside`` both ways,
    with highway-env's rotation, :func:`_corners_inside`). The verdict is symmetric in the pair.

    The pairs whose predicted paths' bounding boxes come within the pre-check's distance are gathered first, then
    their pair-times within it (``nonzero``: a few of the ``E N (N - 1) K / 2``), and only those get the box test.

    Returns:
        ``[E, N, N]`` bool, symmetric, False on the diagonal and for padded slots.
    """
    E, N = traffic.x.shape
    times = prediction_times(horizon, step, traffic.speed.dtype, traffic.speed.device)
    xy, heading = predict_constant_speed(traffic, road, times)  # [E, N, K, 2], [E, N, K]
    first, second = torch.triu_indices(N, N, 1, device=xy.device)  # the P = N (N - 1) / 2 pairs i < j
    alive = traffic.alive[:, first] & traffic.alive[:, second]  # [E, P]
    # Only pairs whose predicted paths' bounding boxes come within the pre-check's distance can pass it at some
    # time (exact: a point pair within it lies in both boxes grown by it): a few of the E P pairs
    low, high = xy.amin(2), xy.amax(2)  # [E, N, 2]
    apart = ((low[:, first] - high[:, second]).amax(-1) > CONFLICT_DISTANCE) \
        | ((low[:, second] - high[:, first]).amax(-1) > CONFLICT_DISTANCE)
    e, p = (alive & ~apart).nonzero(as_tuple=True)  # [C] candidate pairs
    i, j = first[p], second[p]
    gap = xy[e, j] - xy[e, i]  # [C, K, 2]
    near = torch.sqrt(gap[..., 0] * gap[..., 0] + gap[..., 1] * gap[..., 1]) <= CONFLICT_DISTANCE  # [C, K]
    c, k = near.nonzero(as_tuple=True)  # -> Q pair-times
    e, p = e[c], p[c]
    i, j = first[p], second[p]
    c1, c2 = xy[e, i, k], xy[e, j, k]  # [Q, 2]
    h1, h2 = heading[e, i, k], heading[e, j, k]  # [Q]
    hit = _corners_inside(c1, h1, c2, h2) | _corners_inside(c2, h2, c1, h1)
    pair = torch.zeros(E, first.shape[0], dtype=torch.bool, device=xy.device)
    pair[e[hit], p[hit]] = True
    out = torch.zeros(E, N, N, dtype=torch.bool, device=xy.device)
    out[:, first, second] = pair
    return out | out.transpose(1, 2)


def yielders(traffic: Traffic, road: Road, conflict: torch.Tensor, order: torch.Tensor | None = None) -> torch.Tensor:
    """The vehicles highway-env's ``RegulatedRoad.respect_priorities(v1, v2)`` makes yield, over every pair in
    ``conflict``: of a pair ``(v1, v2)`` the one on the lane of lower ``lane.priority`` (``Road.priority`` of the
    current lane); at equal priorities the one behind: ``v1`` if ``v1.front_distance_to(v2) >
    v2.front_distance_to(v1)``, else ``v2`` (``front_distance_to``: ``(cos yaw, sin yaw) . (other - self)`` [m]).

    Each pair is taken as ``(v1, v2)`` in highway-env's ``road.vehicles`` order, given by ``order [E, N]`` (each
    slot's rank; default the slot order). It differs from the slot order where slots are vehicle ids (the
    intersection's AV, id 0, comes after the vehicles of the reset in ``road.vehicles``), and it matters at an
    exact tie of the two front distances (then ``v2`` yields): two vehicles head on along one straight road, as on
    the intersection's opposite approaches, tie.

    Args:
        conflict: ``[E, N, N]`` bool (:func:`conflicts`), symmetric.
    Returns:
        ``[E, N]`` bool.
    """
    priority = take_lanes(road.priority, traffic.lane)  # [E, N]
    dx = traffic.x[:, None, :] - traffic.x[:, :, None]  # [E, i, j] other - self
    dy = traffic.y[:, None, :] - traffic.y[:, :, None]
    front = torch.cos(traffic.yaw)[..., None] * dx + torch.sin(traffic.yaw)[..., None] * dy  # i's of j
    p1, p2 = priority[:, :, None], priority[:, None, :]
    first_yields = (p1 < p2) | ((p1 == p2) & (front > front.transpose(1, 2)))  # [E, i, j]
    if order is None:
        pairs = torch.triu(conflict, 1)
    else:
        pairs = conflict & (order[:, :, None] < order[:, None, :])  # (i, j): i before j in road.vehicles
    return (pairs & first_yields).any(2) | (pairs & ~first_yields).any(1)


def enforce_road_rules(traffic: Traffic, road: Road, yielding: torch.Tensor, due: torch.Tensor,
                       order: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """highway-env's ``RegulatedRoad.enforce_road_rules`` in the worlds ``due``: every alive vehicle that was
    yielding is unfrozen (``target_speed = lane.speed_limit`` of its current lane, ``Road.speed_limit``: a lane
    without a limit reads ``Vehicle.MAX_SPEED`` there, where highway-env would set None), then every vehicle of
    :func:`yielders` over :func:`conflicts` (crashed ones included) is frozen (``target_speed = 0``, yielding).
    Other worlds, and padded slots, are left as they are.

    Args:
        traffic: ``[E, N]``; its ``target_speed`` [m/s] is the one before the rules.
        yielding: ``[E, N]`` bool, highway-env's ``is_yielding`` before the rules.
        due: ``[E]`` bool, the worlds whose road enforces its rules in this step (:func:`regulation_period`).
        order: ``[E, N]`` each slot's rank in ``road.vehicles`` (:func:`yielders`).
    Returns:
        ``(target_speed [E, N] [m/s], yielding [E, N] bool)``.
    """
    target_speed, yielding = traffic.target_speed, yielding.to(torch.bool)
    worlds = due.nonzero(as_tuple=True)[0]
    if worlds.numel() == 0:
        return target_speed.clone(), yielding.clone()
    E = traffic.batch_size[0]
    every = worlds.numel() == E
    sub_traffic = traffic if every else traffic[worlds]
    sub_road = road if every else road[worlds]
    sub_yielding = yielding if every else yielding[worlds]
    sub_order = order if (every or order is None) else order[worlds]
    alive = sub_traffic.alive
    limit = take_lanes(sub_road.speed_limit, sub_traffic.lane).to(target_speed.dtype)
    speed = torch.where(sub_yielding & alive, limit, sub_traffic.target_speed)
    frozen = yielders(sub_traffic, sub_road, conflicts(sub_traffic, sub_road), sub_order) & alive
    speed = torch.where(frozen, torch.zeros_like(speed), speed)
    now_yielding = torch.where(alive, frozen, sub_yielding)
    if every:
        return speed, now_yielding
    target_speed, yielding = target_speed.clone(), yielding.clone()
    target_speed[worlds], yielding[worlds] = speed, now_yielding
    return target_speed, yielding
