"""Road networks as tensors, batched over worlds: highway-env's ``StraightLane``, ``SineLane`` and ``CircularLane``.

A ``Road`` holds ``La`` lane slots per world (batch ``[E]``; padded slots have ``valid`` False). Lane ``l`` of
world ``e`` is either straight-or-sine (``circular[e, l]`` False) or a circle arc (``circular[e, l]`` True).

A straight-or-sine lane runs from ``start[e, l]`` along the unit vector ``direction[e, l]`` for ``length[e, l]``
metres, as highway-env's ``StraightLane(start, end)``, its centre line shifted sideways by ``amplitude
sin(pulsation lon + phase)`` as ``SineLane`` (amplitude 0: a straight lane):

    lon = (p - start) . direction                                   (``StraightLane.local_coordinates``)
    lat = (p - start) . (-direction_y, direction_x) - offset(lon)    (``SineLane.local_coordinates``; left of the
                                                                     direction is ``lat < 0`` in highway-env's
                                                                     y-down screen frame: its ``LANE_LEFT`` is
                                                                     ``id - 1``)
    offset(lon) = amplitude sin(pulsation lon + phase)               [m]
    position(lon, lat) = start + lon direction + (lat + offset(lon)) (-direction_y, direction_x)
    heading_at(lon) = atan2(direction) + atan(amplitude pulsation cos(pulsation lon + phase))   [rad]

A circular lane (``CircularLane(center, radius, start_phase, end_phase, clockwise)``) turns about ``center[e, l]``
at ``radius[e, l]`` [m] from the polar angle ``start_phase[e, l]`` [rad], with ``turn[e, l]`` = highway-env's
``CircularLane.direction`` (+1 if ``clockwise``: the polar angle grows, clockwise on highway-env's y-down screen;
-1 otherwise):

    phi(lon) = turn lon / radius + start_phase                       [rad] the polar angle about the centre
    position(lon, lat) = center + (radius - turn lat) (cos phi, sin phi)          (``CircularLane.position``)
    heading_at(lon) = phi(lon) + turn pi / 2                         [rad] (not wrapped, as highway-env's)
    lon = turn (start_phase + wrap_to_pi(atan2(p - center) - start_phase) - start_phase) radius
    lat = turn (radius - |p - center|)                               (``CircularLane.local_coordinates``)
    length = radius (end_phase - start_phase) turn                   [m] (``CircularLane.length``)

``wrap_to_pi`` is highway-env's (``((x + pi) mod 2 pi) - pi``, in ``[-pi, pi)``): a point's ``lon`` on a circular
lane lies in ``[-pi radius, pi radius)`` and jumps by ``2 pi radius`` across the ray from the centre opposite
the start (polar angle ``start_phase + pi``). A circular lane's ``start`` is its start point ``position(0, 0)``
and its ``direction`` its unit tangent there (``heading_at(0)``), so that ``start``, ``direction`` and
:attr:`Road.heading` read as the lane's start frame on every lane; its ``amplitude`` is 0 (no sine offset). Other
lanes have ``radius`` 1, ``turn`` 1, ``center`` and ``start_phase`` 0: the circle terms stay finite where
:func:`torch.where` discards them. ``curved`` / ``circular_any`` (some lane of the batch has an amplitude / is
circular) let the straight-only highway skip the sine / circle terms.

Topology per lane: ``left`` / ``right`` (the lane ``id - 1`` / ``id + 1`` of the same ``(from, to)`` road,
highway-env's ``RoadNetwork.side_lanes``), ``successor`` (where ``next_lane`` takes a vehicle without a route
at the lane's end; -1 if none), ``successor_turns_back`` (that successor starts more than 90 degrees against the
lane's end heading: the U-turn onto the opposite approach at an intersection's outer node, which ``World``'s lane
map drops, ``_LaneMap._turns_back``), ``edge`` (an id of the ``(from, to)`` road, for ``is_same_road``; -1 pads)
``forbidden`` (``AbstractLane.forbidden``: MOBIL never changes into it, as the merge's ramp) and ``priority``
(``AbstractLane.priority``, an integer, 0 by default and on padding: ``RegulatedRoad.respect_priorities`` makes the
vehicle on the lane of lower priority yield, :mod:`forsim.sim.regulation`; the intersection's are 3 for the
horizontal road's straight lanes and right turns, 2 for its left turns, 1 and 0 for the vertical road's).

Routing (vehicles with a route): the ``(from, to)`` roads are ``Ed`` edge slots in ``edge`` id order (padded:
``edge_lanes`` 0, the rest -1), each from node ``edge_from [E, Ed]`` to node ``edge_to [E, Ed]`` (ids into
:func:`network_arrays`' ``nodes``), its lanes the slots ``edge_lane0 + id`` for ``id < edge_lanes [E, Ed]``.
``next_on_edge [E, La, Ed]`` is the lane slot a vehicle at the end of lane ``l`` goes to when its route's next road
is edge ``k``: highway-env's ``RoadNetwork.next_lane(index, route, position)`` with that road known and no lane
id (``next_lane_given_next_road``: the same lane id if both roads have as many lanes, else the next road's lane
closest to the lane's end point); -1 where edge ``k`` does not leave lane ``l``'s end node.

The centre line's arc-length table ``arc_lon, arc_s, arc_x, arc_y [E, La, T]`` (2 points for a straight lane, one
every ``CURVED_SAMPLE_STEP`` for a sine or circular one, then padded past the end with points no query reaches) is
what the Scene export resamples lanes in (:func:`forsim.sim.crop.crop_lanes`, for either world: ``World`` reads
its network with :func:`network_arrays` too); ``arc_length [E, La]`` is a lane's full arc length (on a curved lane
the sum of its table's chords, a little under ``length``).

Static obstacles (highway-env's ``road.objects``: the merge's ``Obstacle`` at the end of its acceleration lane)
are ``obstacle_xy [E, O, 2]``, ``obstacle_lane [E, O]`` and ``obstacle_valid [E, O]``; :mod:`forsim.sim.traffic`
makes them front vehicles and collision partners. ``O`` may be 0.

Which highway-env roads this covers: those whose lanes are all ``StraightLane``, ``SineLane`` or ``CircularLane``
(``highway-v0``, the merges, the roundabouts, the intersection); :func:`network_arrays` refuses any other lane
type by name. The vehicles' routes are not road geometry: not here.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import tensorclass

from forsim.scene import LANE_END_MARGIN, wrap_to_pi

NO_LANE = -1
NO_NODE = -1
CURVED_SAMPLE_STEP = 0.5  # [m] between samples of a curved lane's centre line in the arc-length table
OBSTACLE_SIZE = 2.0  # [m] highway-env's RoadObject.LENGTH = RoadObject.WIDTH (an Obstacle's square box)
# A padding slot's value of each field (and a lane's before network_arrays fills it): ``[La]`` / ``[La, 2]`` lane
# fields, the arc-length table ``[La, T]`` (lon, s and x on by 1 m a point, y 0), the edges ``[Ed]``, the routing
# table ``[La, Ed]`` and the obstacles ``[O]`` / ``[O, 2]``. Radius and turn 1: a circle's terms stay finite.
LANE_PAD = {"start": (0.0, 0.0), "direction": (1.0, 0.0), "length": 0.0, "width": 0.0, "speed_limit": 0.0,
            "amplitude": 0.0, "pulsation": 0.0, "phase": 0.0, "left": NO_LANE, "right": NO_LANE,
            "successor": NO_LANE, "edge": NO_LANE, "forbidden": False, "priority": 0, "valid": False,
            "arc_length": 0.0, "circular": False, "center": (0.0, 0.0), "radius": 1.0, "start_phase": 0.0, "turn": 1.0,
            "successor_turns_back": False}
ARC_FIELDS = ("arc_lon", "arc_s", "arc_x", "arc_y")
EDGE_PAD = {"edge_from": NO_NODE, "edge_to": NO_NODE, "edge_lane0": NO_LANE, "edge_lanes": 0}
OBSTACLE_PAD = {"obstacle_xy": (0.0, 0.0), "obstacle_lane": 0, "obstacle_valid": False}
# Every per-world field but the obstacles' (the lanes', the routing table's and the edges'): what a reset copies.
LANE_FIELDS = ("start", "direction", "length", "width", "speed_limit", "amplitude", "pulsation", "phase", "left",
               "right", "successor", "edge", "forbidden", "priority", "valid", "arc_lon", "arc_s", "arc_x", "arc_y",
               "arc_length", "circular", "center", "radius", "start_phase", "turn", "successor_turns_back",
               "next_on_edge", "edge_from", "edge_to", "edge_lane0", "edge_lanes")
OBSTACLE_FIELDS = tuple(OBSTACLE_PAD)


@tensorclass
class Road:
    """Lanes of ``E`` worlds (see the module docstring); every lane field ``[E, La]`` (``[E, La, 2]``,
    ``[E, La, T]``), the routing table ``[E, La, Ed]``, the edges ``[E, Ed]``, the obstacles ``[E, O]``
    (``[E, O, 2]``)."""

    start: torch.Tensor
    direction: torch.Tensor
    length: torch.Tensor
    width: torch.Tensor
    speed_limit: torch.Tensor
    amplitude: torch.Tensor
    pulsation: torch.Tensor
    phase: torch.Tensor
    left: torch.Tensor
    right: torch.Tensor
    successor: torch.Tensor
    edge: torch.Tensor
    forbidden: torch.Tensor
    priority: torch.Tensor
    valid: torch.Tensor
    arc_lon: torch.Tensor
    arc_s: torch.Tensor
    arc_x: torch.Tensor
    arc_y: torch.Tensor
    arc_length: torch.Tensor
    circular: torch.Tensor
    center: torch.Tensor
    radius: torch.Tensor
    start_phase: torch.Tensor
    turn: torch.Tensor
    successor_turns_back: torch.Tensor
    next_on_edge: torch.Tensor
    edge_from: torch.Tensor
    edge_to: torch.Tensor
    edge_lane0: torch.Tensor
    edge_lanes: torch.Tensor
    obstacle_xy: torch.Tensor
    obstacle_lane: torch.Tensor
    obstacle_valid: torch.Tensor
    curved: bool = False  # some lane has an amplitude: else the sine terms are skipped (highway: a third faster)
    circular_any: bool = False  # some lane is circular: else the circle terms are skipped

    @property
    def heading(self) -> torch.Tensor:
        """``[E, La]`` each lane's straight heading [rad] (``StraightLane.heading``; a sine lane's mean heading, a
        circular lane's heading at its start, wrapped): :meth:`heading_at` and :func:`lane_headings` give a
        curved lane's heading at a ``lon``."""
        return torch.atan2(self.direction[..., 1], self.direction[..., 0])

    def position(self, lane: torch.Tensor, lon: torch.Tensor, lat: torch.Tensor | float = 0.0) -> torch.Tensor:
        """``[E, M, 2]`` world points at ``(lon, lat)`` [m] on lanes ``lane [E, M]`` (``lane.position``)."""
        start, direction = take_lanes(self.start, lane), take_lanes(self.direction, lane)
        normal = torch.stack((-direction[..., 1], direction[..., 0]), -1)
        lat = torch.as_tensor(lat, dtype=lon.dtype, device=lon.device)
        side = lat + self.offset(lane, lon) if self.curved else lat
        xy = start + lon[..., None] * direction + side[..., None] * normal
        if not self.circular_any:
            return xy
        turn, radius = take_lanes(self.turn, lane), take_lanes(self.radius, lane)
        phi = turn * lon / radius + take_lanes(self.start_phase, lane)
        arc = take_lanes(self.center, lane) + (radius - lat * turn)[..., None] * torch.stack((phi.cos(), phi.sin()), -1)
        return torch.where(take_lanes(self.circular, lane)[..., None], arc, xy)

    def offset(self, lane: torch.Tensor, lon: torch.Tensor) -> torch.Tensor:
        """``[E, M]`` a sine lane's centre-line offset ``amplitude sin(pulsation lon + phase)`` [m] on lanes
        ``lane [E, M]`` at ``lon [E, M]`` (0 on straight and circular lanes: their amplitude is 0)."""
        return take_lanes(self.amplitude, lane) * torch.sin(take_lanes(self.pulsation, lane) * lon
                                                            + take_lanes(self.phase, lane))

    def heading_at(self, lane: torch.Tensor, lon: torch.Tensor) -> torch.Tensor:
        """``[E, M]`` ``lane.heading_at(lon)`` [rad] on lanes ``lane [E, M]`` at ``lon [E, M]`` [m]."""
        heading = take_lanes(self.heading, lane)
        if self.curved:
            slope = take_lanes(self.amplitude, lane) * take_lanes(self.pulsation, lane) \
                * torch.cos(take_lanes(self.pulsation, lane) * lon + take_lanes(self.phase, lane))
            heading = heading + torch.atan(slope)
        if not self.circular_any:
            return heading
        turn = take_lanes(self.turn, lane)
        psi = circle_heading(turn, take_lanes(self.radius, lane), take_lanes(self.start_phase, lane), lon)
        return torch.where(take_lanes(self.circular, lane), psi, heading)


def circle_heading(turn: torch.Tensor, radius: torch.Tensor, start_phase: torch.Tensor,
                   lon: torch.Tensor) -> torch.Tensor:
    """``CircularLane.heading_at(lon)`` [rad]: ``phi + turn pi / 2`` with ``phi = turn lon / radius + start_phase``
    (broadcast shapes; not wrapped, as highway-env's)."""
    return turn * lon / radius + start_phase + math.pi / 2 * turn


def take_lanes(field: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
    """``field [E, La, ...]`` at lanes ``lane [E, M]`` (-1 reads lane 0: mask the result) -> ``[E, M, ...]``."""
    index = lane.clamp(min=0)
    if field.dim() == 2:
        return torch.gather(field, 1, index)
    return torch.gather(field, 1, index[..., None].expand(*index.shape, field.shape[-1]))


def lane_frame(road: Road, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every point in every lane's frame.

    Args:
        xy: ``[E, M, 2]`` world points [m].
    Returns:
        ``(lon, lat)``, each ``[E, M, La]`` [m] (``StraightLane`` / ``SineLane`` / ``CircularLane.local_coordinates``).
    """
    dx = xy[..., 0, None] - road.start[:, None, :, 0]  # [E, M, La] (x and y apart: no trailing dim of 2)
    dy = xy[..., 1, None] - road.start[:, None, :, 1]
    ux, uy = road.direction[:, None, :, 0], road.direction[:, None, :, 1]
    lon = dx * ux + dy * uy
    lat = -dx * uy + dy * ux
    if road.curved:
        lat = lat - road.amplitude[:, None] * torch.sin(road.pulsation[:, None] * lon + road.phase[:, None])
    if not road.circular_any:
        return lon, lat
    cx = xy[..., 0, None] - road.center[:, None, :, 0]
    cy = xy[..., 1, None] - road.center[:, None, :, 1]
    start, turn, radius = road.start_phase[:, None], road.turn[:, None], road.radius[:, None]
    # highway-env's order of operations: the polar angle wrapped about the start phase, then back to an angle
    phi = start + wrap_to_pi(torch.atan2(cy, cx) - start)
    circular = road.circular[:, None]
    lon = torch.where(circular, turn * (phi - start) * radius, lon)
    lat = torch.where(circular, turn * (radius - torch.sqrt(cx * cx + cy * cy)), lat)
    return lon, lat


def lane_headings(road: Road, lon: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` every lane's ``heading_at(lon)`` [rad] at ``lon [E, M, La]`` (:func:`lane_frame`)."""
    heading = road.heading[:, None]
    if road.curved:
        slope = road.amplitude[:, None] * road.pulsation[:, None] \
            * torch.cos(road.pulsation[:, None] * lon + road.phase[:, None])
        heading = heading + torch.atan(slope)
    if not road.circular_any:
        return heading.expand_as(lon)
    psi = circle_heading(road.turn[:, None], road.radius[:, None], road.start_phase[:, None], lon)
    return torch.where(road.circular[:, None], psi, heading)


def lane_distance(road: Road, lon: torch.Tensor, lat: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` highway-env's ``AbstractLane.distance``: ``|lat| + max(lon - length, 0) + max(-lon, 0)`` [m]."""
    length = road.length[:, None]
    return lat.abs() + (lon - length).clamp(min=0.0) + (-lon).clamp(min=0.0)


def closest_lane(road: Road, lon: torch.Tensor, lat: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """``[E, M]`` highway-env's ``RoadNetwork.get_closest_lane_index(position, heading)``: the lane of least
    ``distance + |wrap(yaw - lane.heading_at(lon))|`` (heading weight 1), the first of equals, over valid lanes.

    Args:
        lon, lat: ``[E, M, La]`` (:func:`lane_frame`).  yaw: ``[E, M]`` [rad].
    """
    angle = wrap_to_pi(yaw[..., None] - lane_headings(road, lon)).abs()
    cost = lane_distance(road, lon, lat) + angle
    cost = torch.where(road.valid[:, None], cost, torch.full_like(cost, math.inf))
    return cost.argmin(-1)


def on_lane(road: Road, lon: torch.Tensor, lat: torch.Tensor, margin: float = 0.0) -> torch.Tensor:
    """``[E, M, La]`` highway-env's ``AbstractLane.on_lane``: ``|lat| <= width / 2 + margin`` and
    ``-LANE_END_MARGIN <= lon < length + LANE_END_MARGIN``."""
    width, length = road.width[:, None], road.length[:, None]
    return ((lat.abs() <= width / 2 + margin) & (lon >= -LANE_END_MARGIN) & (lon < length + LANE_END_MARGIN)
            & road.valid[:, None])


def reachable(road: Road, lon: torch.Tensor, lat: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` highway-env's ``AbstractLane.is_reachable_from``: not ``forbidden``, ``|lat| <= 2 width`` and
    ``0 <= lon < length + LANE_END_MARGIN``."""
    width, length = road.width[:, None], road.length[:, None]
    return ((lat.abs() <= 2 * width) & (lon >= 0.0) & (lon < length + LANE_END_MARGIN) & road.valid[:, None]
            & ~road.forbidden[:, None])


def after_end(road: Road, lon: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` highway-env's ``AbstractLane.after_end``: ``lon > length - LANE_END_MARGIN / 2``."""
    return lon > road.length[:, None] - LANE_END_MARGIN / 2


# --- the centre line by arc length (the Scene export) ----------------------------------------------------


def _bracket(x: torch.Tensor, xp: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where ``x [..., Q]`` falls in the increasing tables ``xp [..., T]`` (the same leading dims): the segments'
    first and second points ``j, j + 1`` and the blend weight ``w`` in ``[0, 1]`` (0 / 1 beyond the ends)."""
    T = xp.shape[-1]
    j = (torch.searchsorted(xp.contiguous(), x.contiguous(), right=True) - 1).clamp(0, T - 2)
    k = j + 1
    x0 = xp.gather(-1, j)
    w = ((x - x0) / (xp.gather(-1, k) - x0)).clamp(0.0, 1.0)
    return j, k, w


def _blend(fp: torch.Tensor, j: torch.Tensor, k: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    f0 = fp.gather(-1, j)
    return f0 + w * (fp.gather(-1, k) - f0)


def interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """``np.interp`` row by row: ``x [..., Q]`` on the increasing tables ``xp, fp [..., T]`` (the same leading dims)
    -> ``[..., Q]`` (the end values beyond the ends). torch has no ``interp``: ``searchsorted`` then the linear
    blend."""
    return _blend(fp, *_bracket(x, xp))


def arc_length_at(road: Road, lon: torch.Tensor) -> torch.Tensor:
    """``[E, La]`` the arc length [m] along each lane at its longitudinal coordinate ``lon [E, La]`` (beyond the
    ends: plus the excess), interpolated in its centre-line table."""
    clipped = torch.minimum(lon.clamp(min=0.0), road.length)
    return interp(clipped[..., None], road.arc_lon, road.arc_s)[..., 0] + lon - clipped


def centre_points(road: Road, s: torch.Tensor) -> torch.Tensor:
    """``[E, La, P, 2]`` each lane's centre line at arc lengths ``s [E, La, P]`` [m] (within ``[0, arc_length]``),
    interpolated in its table (the Scene's lane points, :func:`forsim.sim.crop.crop_lanes`)."""
    where = _bracket(s, road.arc_s)
    return torch.stack((_blend(road.arc_x, *where), _blend(road.arc_y, *where)), -1)


# --- from highway-env ----------------------------------------------------------------------------------


def network_keys(network) -> list[tuple]:
    """highway-env lane indices ``(from, to, id)`` in graph order: the lane slots of :func:`network_arrays`."""
    return [(f, t, i) for f, tos in network.graph.items() for t, lanes in tos.items() for i in range(len(lanes))]


def table_points(lane) -> int:
    """The points of a highway-env lane's arc-length table: 2 on a ``StraightLane``, else (a ``SineLane``, a
    ``CircularLane``) one per ``CURVED_SAMPLE_STEP``."""
    from highway_env.road.lane import StraightLane

    return 2 if type(lane) is StraightLane else max(2, math.ceil(lane.length / CURVED_SAMPLE_STEP) + 1)


def centre_table(lane, points: int) -> dict[str, np.ndarray]:
    """A highway-env lane's centre-line table ``lon, s, x, y`` ``[points]`` (:func:`table_points` real points,
    ``lane.position(lon, 0)`` at even ``lon`` from 0 to ``lane.length``, ``s`` the sum of the chords; then padded:
    lon and s on by 1 m a point, x and y along the last segment)."""
    n = table_points(lane)
    if n > points:
        raise ValueError(f"a lane needs {n} table points, more than the {points} the road was built with")
    lon = np.linspace(0.0, lane.length, n)
    xy = np.array([lane.position(float(u), 0.0) for u in lon], dtype=np.float64)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    extra = np.arange(1, points - n + 1, dtype=np.float64)
    step = (xy[-1] - xy[-2]) / max(np.linalg.norm(xy[-1] - xy[-2]), 1e-12)
    return {"lon": np.concatenate([lon, lon[-1] + extra]), "s": np.concatenate([s, s[-1] + extra]),
            "xy": np.concatenate([xy, xy[-1] + extra[:, None] * step])}


def _full(value, *shape: int) -> np.ndarray:
    """``shape`` (then the value's own) filled with a ``LANE_PAD``-style value: bool, int64 or float64."""
    value = np.asarray(value)
    dtype = {"b": bool, "i": np.int64}.get(value.dtype.kind, np.float64)
    return np.broadcast_to(value, (*shape, *value.shape)).astype(dtype)


def network_arrays(network, lanes: int | None = None, points: int | None = None, objects=(),
                   edges: int | None = None) -> dict:
    """A highway-env ``RoadNetwork`` (of straight, sine and circular lanes) and its static ``objects`` as the fields
    of a one-world :class:`Road` (NumPy, no batch dimension): lane slots in :func:`network_keys` order, padded to
    ``lanes`` slots, ``points`` table points and ``edges`` edge slots (default: as many as the network needs; edges:
    ``lanes`` where that is given, which no network exceeds, so that roads padded to the same lane slots stack).

    Besides the fields (``LANE_FIELDS``, ``OBSTACLE_FIELDS``, NumPy arrays) the dict holds the names behind the ids:
    ``keys`` (each lane slot's ``(from, to, id)``), ``edges`` (each edge slot's ``(from, to)``) and ``nodes``
    (``edge_from`` / ``edge_to`` index it).

    Raises:
        ValueError: a lane is none of ``StraightLane``, ``SineLane`` and ``CircularLane`` (the batched world does
            not model it), or ``lanes`` / ``points`` / ``edges`` are fewer than the network needs.
    """
    from highway_env.road.lane import CircularLane, SineLane, StraightLane
    from highway_env.vehicle.kinematics import Vehicle

    keys = network_keys(network)
    n = len(keys) if lanes is None else int(lanes)
    if n < len(keys):
        raise ValueError(f"the road has {len(keys)} lanes, more than the {n} lane slots asked for")
    objects_ = [network.get_lane(k) for k in keys]
    other = sorted({type(lane).__name__ for lane in objects_
                    if type(lane) not in (StraightLane, SineLane, CircularLane)})
    if other:
        raise ValueError(f"the batched road models straight, sine and circular lanes only; this network has {other} "
                         f"lanes")
    T = max(table_points(lane) for lane in objects_) if points is None else int(points)
    index = {k: j for j, k in enumerate(keys)}
    roads = list(dict.fromkeys(k[:2] for k in keys))
    edge_id = {road: e for e, road in enumerate(roads)}
    Ed = (len(roads) if lanes is None else n) if edges is None else int(edges)
    if Ed < len(roads):
        raise ValueError(f"the road has {len(roads)} (from, to) edges, more than the {Ed} edge slots asked for")
    nodes = list(dict.fromkeys(node for road in roads for node in road))
    node_id = {node: i for i, node in enumerate(nodes)}
    out = {name: _full(value, n) for name, value in LANE_PAD.items()}
    out.update({name: np.tile(np.arange(T, dtype=np.float64), (n, 1)) for name in ARC_FIELDS[:3]})
    out["arc_y"] = np.zeros((n, T))
    out["valid"] = np.arange(n) < len(keys)
    out["next_on_edge"] = np.full((n, Ed), NO_LANE, dtype=np.int64)
    out.update({name: _full(value, Ed) for name, value in EDGE_PAD.items()})
    for e, (f, t) in enumerate(roads):
        out["edge_from"][e], out["edge_to"][e] = node_id[f], node_id[t]
        out["edge_lane0"][e], out["edge_lanes"][e] = index[(f, t, 0)], len(network.graph[f][t])
    for j, (key, lane) in enumerate(zip(keys, objects_, strict=True)):
        f, t, i = key
        if type(lane) is CircularLane:
            heading = lane.heading_at(0.0)
            out["start"][j], out["direction"][j] = lane.position(0.0, 0.0), (math.cos(heading), math.sin(heading))
            out["circular"][j], out["center"][j], out["radius"][j] = True, lane.center, lane.radius
            out["start_phase"][j], out["turn"][j] = lane.start_phase, lane.direction
        else:
            out["start"][j], out["direction"][j] = lane.start, lane.direction
        out["length"][j], out["width"][j] = lane.length, lane.width_at(0.0)
        out["speed_limit"][j] = Vehicle.MAX_SPEED if lane.speed_limit is None else lane.speed_limit
        if type(lane) is SineLane:
            out["amplitude"][j], out["pulsation"][j], out["phase"][j] = lane.amplitude, lane.pulsation, lane.phase
        out["forbidden"][j] = bool(lane.forbidden)
        out["priority"][j] = int(lane.priority)
        table = centre_table(lane, T)
        out["arc_lon"][j], out["arc_s"][j] = table["lon"], table["s"]
        out["arc_x"][j], out["arc_y"][j] = table["xy"][:, 0], table["xy"][:, 1]
        out["arc_length"][j] = table["s"][table_points(lane) - 1]
        out["left"][j] = index.get((f, t, i - 1), NO_LANE) if i > 0 else NO_LANE
        out["right"][j] = index.get((f, t, i + 1), NO_LANE)
        end = lane.position(lane.length, 0.0)
        nxt = network.next_lane(key, route=None, position=end)
        if nxt != key:
            out["successor"][j] = index[nxt]
            # World's _LaneMap._turns_back
            out["successor_turns_back"][j] = math.cos(network.get_lane(nxt).heading_at(0.0)
                                                      - lane.heading_at(lane.length)) < 0.0
        out["edge"][j] = edge_id[key[:2]]
        for e, road in enumerate(roads):
            if road[0] == t:  # next_lane drops the route's first road, the current one, then follows the next
                out["next_on_edge"][j, e] = index[network.next_lane(key, route=[(f, t, None), (*road, None)],
                                                                    position=end)]
    out["obstacle_xy"] = np.array([o.position for o in objects], dtype=np.float64).reshape(-1, 2)
    out["obstacle_lane"] = np.array([index[tuple(network.get_closest_lane_index(o.position, o.heading))]
                                     for o in objects], dtype=np.int64)
    out["obstacle_valid"] = np.ones(len(objects), bool)
    out.update(keys=keys, edges=roads, nodes=nodes)
    return out


def pad_arrays(arrays: dict, lanes: int, points: int, edges: int, obstacles: int) -> dict[str, np.ndarray]:
    """:func:`network_arrays`' fields (``LANE_FIELDS``, ``OBSTACLE_FIELDS``) padded to ``lanes`` lane slots,
    ``points`` table points, ``edges`` edge slots and ``obstacles`` obstacles, with the padding values
    ``network_arrays`` pads with (``LANE_PAD``, ``EDGE_PAD``, ``OBSTACLE_PAD``; a table goes on past its end as
    :func:`centre_table` pads it). A field the dict lacks (one from before it existed) is all padding."""
    La, T = len(arrays["valid"]), arrays["arc_s"].shape[1]
    Ed = len(arrays["edge_from"]) if "edge_from" in arrays else 0
    out = {}
    for name, value in LANE_PAD.items():
        own = np.asarray(arrays[name]) if name in arrays else _full(value, La)
        out[name] = np.concatenate([own, _full(value, lanes - La).astype(own.dtype)])
    # the table past its end: lon and s on by 1 m a point, x and y on along the last segment
    extra = np.arange(1, points - T + 1, dtype=np.float64)
    xy = np.stack([arrays["arc_x"], arrays["arc_y"]], -1)  # [La, T, 2]
    chord = xy[:, -1] - xy[:, -2]
    step = chord / np.maximum(np.linalg.norm(chord, axis=-1, keepdims=True), 1e-12)
    tail_xy = xy[:, -1, None] + extra[:, None] * step[:, None]
    table = {"arc_lon": arrays["arc_lon"][:, -1, None] + extra, "arc_s": arrays["arc_s"][:, -1, None] + extra,
             "arc_x": tail_xy[..., 0], "arc_y": tail_xy[..., 1]}
    for name in ARC_FIELDS:
        pad = np.zeros((lanes - La, points)) if name == "arc_y" else np.tile(np.arange(points, dtype=np.float64),
                                                                              (lanes - La, 1))
        out[name] = np.concatenate([np.concatenate([arrays[name], table[name]], 1), pad])
    route = np.full((lanes, edges), NO_LANE, dtype=np.int64)
    if Ed:
        route[:La, :Ed] = arrays["next_on_edge"]
    out["next_on_edge"] = route
    for name, value in EDGE_PAD.items():
        own = np.asarray(arrays[name]) if name in arrays else _full(value, 0)
        out[name] = np.concatenate([own, _full(value, edges - Ed).astype(own.dtype)])
    O = len(arrays["obstacle_valid"])
    for name, value in OBSTACLE_PAD.items():
        own = np.asarray(arrays[name]).reshape(O, *np.shape(value))
        out[name] = np.concatenate([own, _full(value, obstacles - O).astype(own.dtype)])
    return out


def road_from_arrays(arrays: list[dict[str, np.ndarray]], dtype: torch.dtype = torch.float64,
                     device: torch.device | str = "cpu") -> Road:
    """A ``Road`` of ``E = len(arrays)`` worlds from :func:`network_arrays` outputs, each padded (:func:`pad_arrays`)
    to the batch's most lane slots, table points, edge slots and obstacles (a no-op where the shapes agree)."""
    size = [max(f(a) for a in arrays) for f in (lambda a: len(a["valid"]), lambda a: a["arc_s"].shape[1],
                                                lambda a: len(a.get("edge_from", ())),
                                                lambda a: len(a["obstacle_valid"]))]
    padded = [pad_arrays(a, *size) for a in arrays]

    def field(name):
        value = np.stack([a[name] for a in padded])
        kind = {"b": torch.bool, "i": torch.int64}.get(value.dtype.kind, dtype)
        return torch.as_tensor(value, device=device).to(kind)

    return Road(**{name: field(name) for name in LANE_FIELDS + OBSTACLE_FIELDS},
                curved=any(bool(np.any(a["amplitude"] != 0)) for a in padded),
                circular_any=any(bool(np.any(a["circular"])) for a in padded), batch_size=[len(arrays)], device=device)


def from_network(network, lanes: int | None = None, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu", objects=()) -> Road:
    """A highway-env ``RoadNetwork`` as a one-world ``Road`` (batch ``[1]``): :func:`network_arrays`."""
    return road_from_arrays([network_arrays(network, lanes, objects=objects)], dtype, device)
