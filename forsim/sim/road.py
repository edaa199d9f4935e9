"""Road networks as tensors, batched over worlds: highway-env's ``StraightLane`` and ``SineLane`` geometry.

A ``Road`` holds ``La`` lane slots per world (batch ``[E]``; padded slots have ``valid`` False). Lane ``l`` of
world ``e`` runs from ``start[e, l]`` along the unit vector ``direction[e, l]`` for ``length[e, l]`` metres, as
highway-env's ``StraightLane(start, end)``, its centre line shifted sideways by ``amplitude sin(pulsation lon +
phase)`` as ``SineLane`` (amplitude 0: a straight lane):

    lon = (p - start) . direction                                   (``StraightLane.local_coordinates``)
    lat = (p - start) . (-direction_y, direction_x) - offset(lon)    (``SineLane.local_coordinates``; left of the
                                                                     direction is ``lat < 0`` in highway-env's
                                                                     y-down screen frame: its ``LANE_LEFT`` is
                                                                     ``id - 1``)
    offset(lon) = amplitude sin(pulsation lon + phase)               [m]
    position(lon, lat) = start + lon direction + (lat + offset(lon)) (-direction_y, direction_x)
    heading_at(lon) = atan2(direction) + atan(amplitude pulsation cos(pulsation lon + phase))   [rad]

Topology per lane: ``left`` / ``right`` (the lane ``id - 1`` / ``id + 1`` of the same ``(from, to)`` road,
highway-env's ``RoadNetwork.side_lanes``), ``successor`` (where ``next_lane`` takes a vehicle without a route
at the lane's end; -1 if none), ``edge`` (an id of the ``(from, to)`` road, for ``is_same_road``; -1 pads) and
``forbidden`` (``AbstractLane.forbidden``: MOBIL never changes into it, as the merge's ramp).

The centre line's arc-length table ``arc_lon, arc_s, arc_x, arc_y [E, La, T]`` is ``forsim.envs.world``'s lane map
table (2 points for a straight lane, one every ``CURVED_SAMPLE_STEP`` for a curved one, then padded past the end
with points no query reaches), so that the Scene export resamples lanes as ``World`` does; ``arc_length [E, La]``
is a lane's full arc length.

Static obstacles (highway-env's ``road.objects``: the merge's ``Obstacle`` at the end of its acceleration lane)
are ``obstacle_xy [E, O, 2]``, ``obstacle_lane [E, O]`` and ``obstacle_valid [E, O]``; :mod:`forsim.sim.traffic`
makes them front vehicles and collision partners. ``O`` may be 0.

Which highway-env roads this covers: those whose lanes are all ``StraightLane`` or ``SineLane`` (``highway-v0``,
the merges). The roundabout's and the intersection's ``CircularLane`` arcs are not: :func:`network_arrays`
refuses them by name.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import tensorclass

from forsim.scene import LANE_END_MARGIN, wrap_to_pi

NO_LANE = -1
CURVED_SAMPLE_STEP = 0.5  # [m] between samples of a curved lane's centre line in the arc-length table
OBSTACLE_SIZE = 2.0  # [m] highway-env's RoadObject.LENGTH = RoadObject.WIDTH (an Obstacle's square box)
LANE_FIELDS = ("start", "direction", "length", "width", "speed_limit", "amplitude", "pulsation", "phase", "left",
               "right", "successor", "edge", "forbidden", "valid", "arc_lon", "arc_s", "arc_x", "arc_y", "arc_length")
OBSTACLE_FIELDS = ("obstacle_xy", "obstacle_lane", "obstacle_valid")


@tensorclass
class Road:
    """Lanes of ``E`` worlds (see the module docstring); every lane field ``[E, La]`` (``[E, La, 2]``,
    ``[E, La, T]``), the obstacles ``[E, O]`` (``[E, O, 2]``)."""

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
    valid: torch.Tensor
    arc_lon: torch.Tensor
    arc_s: torch.Tensor
    arc_x: torch.Tensor
    arc_y: torch.Tensor
    arc_length: torch.Tensor
    obstacle_xy: torch.Tensor
    obstacle_lane: torch.Tensor
    obstacle_valid: torch.Tensor
    curved: bool = False  # some lane has an amplitude: else the sine terms are skipped (highway: a third faster)

    @property
    def heading(self) -> torch.Tensor:
        """``[E, La]`` each lane's straight heading [rad] (``StraightLane.heading``; a sine lane's mean heading)."""
        return torch.atan2(self.direction[..., 1], self.direction[..., 0])

    def position(self, lane: torch.Tensor, lon: torch.Tensor, lat: torch.Tensor | float = 0.0) -> torch.Tensor:
        """``[E, M, 2]`` world points at ``(lon, lat)`` [m] on lanes ``lane [E, M]`` (``lane.position``)."""
        start, direction = take_lanes(self.start, lane), take_lanes(self.direction, lane)
        normal = torch.stack((-direction[..., 1], direction[..., 0]), -1)
        side = torch.as_tensor(lat, dtype=lon.dtype, device=lon.device)
        if self.curved:
            side = side + self.offset(lane, lon)
        return start + lon[..., None] * direction + side[..., None] * normal

    def offset(self, lane: torch.Tensor, lon: torch.Tensor) -> torch.Tensor:
        """``[E, M]`` a sine lane's centre-line offset ``amplitude sin(pulsation lon + phase)`` [m] on lanes
        ``lane [E, M]`` at ``lon [E, M]`` (0 on straight lanes)."""
        return take_lanes(self.amplitude, lane) * torch.sin(take_lanes(self.pulsation, lane) * lon
                                                            + take_lanes(self.phase, lane))

    def heading_at(self, lane: torch.Tensor, lon: torch.Tensor) -> torch.Tensor:
        """``[E, M]`` ``lane.heading_at(lon)`` [rad] on lanes ``lane [E, M]`` at ``lon [E, M]`` [m]."""
        if not self.curved:
            return take_lanes(self.heading, lane)
        slope = take_lanes(self.amplitude, lane) * take_lanes(self.pulsation, lane) \
            * torch.cos(take_lanes(self.pulsation, lane) * lon + take_lanes(self.phase, lane))
        return take_lanes(self.heading, lane) + torch.atan(slope)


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
        ``(lon, lat)``, each ``[E, M, La]`` [m] (``StraightLane`` / ``SineLane.local_coordinates``).
    """
    dx = xy[..., 0, None] - road.start[:, None, :, 0]  # [E, M, La] (x and y apart: no trailing dim of 2)
    dy = xy[..., 1, None] - road.start[:, None, :, 1]
    ux, uy = road.direction[:, None, :, 0], road.direction[:, None, :, 1]
    lon = dx * ux + dy * uy
    lat = -dx * uy + dy * ux
    if road.curved:
        lat = lat - road.amplitude[:, None] * torch.sin(road.pulsation[:, None] * lon + road.phase[:, None])
    return lon, lat


def lane_headings(road: Road, lon: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` every lane's ``heading_at(lon)`` [rad] at ``lon [E, M, La]`` (:func:`lane_frame`)."""
    if not road.curved:
        return road.heading[:, None].expand_as(lon)
    slope = road.amplitude[:, None] * road.pulsation[:, None] \
        * torch.cos(road.pulsation[:, None] * lon + road.phase[:, None])
    return road.heading[:, None] + torch.atan(slope)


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


def interp(x: torch.Tensor, xp: torch.Tensor, fp: torch.Tensor) -> torch.Tensor:
    """``np.interp`` row by row: ``x [B, Q]`` on the increasing tables ``xp, fp [B, T]`` -> ``[B, Q]`` (the end
    values beyond the ends). torch has no ``interp``: ``searchsorted`` then the linear blend."""
    T = xp.shape[-1]
    j = (torch.searchsorted(xp.contiguous(), x.contiguous(), right=True) - 1).clamp(0, T - 2)
    x0, x1 = xp.gather(-1, j), xp.gather(-1, j + 1)
    f0, f1 = fp.gather(-1, j), fp.gather(-1, j + 1)
    w = ((x - x0) / (x1 - x0)).clamp(0.0, 1.0)
    return f0 + w * (f1 - f0)


def arc_length_at(road: Road, lon: torch.Tensor) -> torch.Tensor:
    """``[E, La]`` the arc length [m] along each lane at its longitudinal coordinate ``lon [E, La]`` (beyond the
    ends: plus the excess), as ``World``'s ``_LaneMap.arc_length``."""
    E, La = lon.shape
    clipped = torch.minimum(lon.clamp(min=0.0), road.length)
    s = interp(clipped.reshape(E * La, 1), road.arc_lon.reshape(E * La, -1), road.arc_s.reshape(E * La, -1))
    return s.reshape(E, La) + lon - clipped


def centre_points(road: Road, s: torch.Tensor) -> torch.Tensor:
    """``[E, La, P, 2]`` each lane's centre line at arc lengths ``s [E, La, P]`` [m] (within ``[0, arc_length]``),
    interpolated in its table as ``World``'s lane map."""
    E, La, P = s.shape
    flat, tab = s.reshape(E * La, P), road.arc_s.reshape(E * La, -1)
    x = interp(flat, tab, road.arc_x.reshape(E * La, -1))
    y = interp(flat, tab, road.arc_y.reshape(E * La, -1))
    return torch.stack((x, y), -1).reshape(E, La, P, 2)


# --- from highway-env ----------------------------------------------------------------------------------


def network_keys(network) -> list[tuple]:
    """highway-env lane indices ``(from, to, id)`` in graph order: the lane slots of :func:`network_arrays`."""
    return [(f, t, i) for f, tos in network.graph.items() for t, lanes in tos.items() for i in range(len(lanes))]


def table_points(lane) -> int:
    """The points of a highway-env lane's arc-length table: 2 on a ``StraightLane``, else one per
    ``CURVED_SAMPLE_STEP`` (``World``'s lane map)."""
    from highway_env.road.lane import StraightLane

    return 2 if type(lane) is StraightLane else max(2, math.ceil(lane.length / CURVED_SAMPLE_STEP) + 1)


def centre_table(lane, points: int) -> dict[str, np.ndarray]:
    """A highway-env lane's centre-line table ``lon, s, x, y`` ``[points]`` (:func:`table_points` real points,
    then padded: lon and s on by 1 m a point, x and y along the last segment)."""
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


def network_arrays(network, lanes: int | None = None, points: int | None = None, objects=()) -> dict[str, np.ndarray]:
    """A highway-env ``RoadNetwork`` (of straight and sine lanes) and its static ``objects`` as the fields of a
    one-world :class:`Road` (NumPy, no batch dimension): lane slots in :func:`network_keys` order, padded to
    ``lanes`` slots and ``points`` table points (default: as many as the network needs).

    Raises:
        ValueError: a lane is neither a ``StraightLane`` nor a ``SineLane`` (the batched world does not model it),
            or ``lanes`` / ``points`` are fewer than the network needs.
    """
    from highway_env.road.lane import SineLane, StraightLane
    from highway_env.vehicle.kinematics import Vehicle

    keys = network_keys(network)
    n = len(keys) if lanes is None else int(lanes)
    if n < len(keys):
        raise ValueError(f"the road has {len(keys)} lanes, more than the {n} lane slots asked for")
    objects_ = [network.get_lane(k) for k in keys]
    other = sorted({type(lane).__name__ for lane in objects_ if type(lane) not in (StraightLane, SineLane)})
    if other:
        raise ValueError(f"the batched road models straight and sine lanes only; this network has {other} lanes")
    T = max(table_points(lane) for lane in objects_) if points is None else int(points)
    index = {k: j for j, k in enumerate(keys)}
    edges = {k[:2]: e for e, k in enumerate(dict.fromkeys(k[:2] for k in keys))}
    out = {name: np.zeros(n) for name in ("length", "width", "speed_limit", "amplitude", "pulsation", "phase",
                                          "arc_length")}
    out.update(start=np.zeros((n, 2)), direction=np.tile([1.0, 0.0], (n, 1)))
    out.update({name: np.tile(np.arange(T, dtype=np.float64), (n, 1)) for name in ("arc_lon", "arc_s", "arc_x")})
    out["arc_y"] = np.zeros((n, T))
    out.update({name: np.full(n, NO_LANE) for name in ("left", "right", "successor", "edge")})
    out["forbidden"], out["valid"] = np.zeros(n, bool), np.arange(n) < len(keys)
    for j, (key, lane) in enumerate(zip(keys, objects_, strict=True)):
        f, t, i = key
        out["start"][j], out["direction"][j] = lane.start, lane.direction
        out["length"][j], out["width"][j] = lane.length, lane.width_at(0.0)
        out["speed_limit"][j] = Vehicle.MAX_SPEED if lane.speed_limit is None else lane.speed_limit
        if isinstance(lane, SineLane):
            out["amplitude"][j], out["pulsation"][j], out["phase"][j] = lane.amplitude, lane.pulsation, lane.phase
        out["forbidden"][j] = bool(lane.forbidden)
        table = centre_table(lane, T)
        out["arc_lon"][j], out["arc_s"][j] = table["lon"], table["s"]
        out["arc_x"][j], out["arc_y"][j] = table["xy"][:, 0], table["xy"][:, 1]
        out["arc_length"][j] = table["s"][table_points(lane) - 1]
        out["left"][j] = index.get((f, t, i - 1), NO_LANE) if i > 0 else NO_LANE
        out["right"][j] = index.get((f, t, i + 1), NO_LANE)
        nxt = network.next_lane(key, route=None, position=lane.position(lane.length, 0.0))
        out["successor"][j] = NO_LANE if nxt == key else index[nxt]
        out["edge"][j] = edges[key[:2]]
    out["obstacle_xy"] = np.array([o.position for o in objects], dtype=np.float64).reshape(-1, 2)
    out["obstacle_lane"] = np.array([index[tuple(network.get_closest_lane_index(o.position, o.heading))]
                                     for o in objects], dtype=np.int64)
    out["obstacle_valid"] = np.ones(len(objects), bool)
    return out


def road_from_arrays(arrays: list[dict[str, np.ndarray]], dtype: torch.dtype = torch.float64,
                     device: torch.device | str = "cpu") -> Road:
    """A ``Road`` of ``E = len(arrays)`` worlds from :func:`network_arrays` outputs of the same shapes."""

    def field(name):
        value = np.stack([a[name] for a in arrays])
        kind = {"b": torch.bool, "i": torch.int64}.get(value.dtype.kind, dtype)
        return torch.as_tensor(value, device=device).to(kind)

    return Road(**{name: field(name) for name in LANE_FIELDS + OBSTACLE_FIELDS},
                curved=any(bool(np.any(a["amplitude"] != 0)) for a in arrays), batch_size=[len(arrays)], device=device)


def from_network(network, lanes: int | None = None, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu", objects=()) -> Road:
    """A highway-env ``RoadNetwork`` as a one-world ``Road`` (batch ``[1]``): :func:`network_arrays`."""
    return road_from_arrays([network_arrays(network, lanes, objects=objects)], dtype, device)
