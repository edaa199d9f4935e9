"""Road networks of straight lanes as tensors, batched over worlds: highway-env's ``StraightLane`` geometry.

A ``Road`` holds ``La`` lane slots per world (batch ``[E]``; padded slots have ``valid`` False). Lane ``l`` of
world ``e`` runs from ``start[e, l]`` along the unit vector ``direction[e, l]`` for ``length[e, l]`` metres, as
highway-env's ``StraightLane(start, end)``:

    lon = (p - start) . direction                       (``StraightLane.local_coordinates``)
    lat = (p - start) . (-direction_y, direction_x)      (left of the direction is ``lat < 0`` in highway-env's
                                                          y-down screen frame: its ``LANE_LEFT`` is ``id - 1``)
    position(lon, lat) = start + lon direction + lat (-direction_y, direction_x)

Topology per lane: ``left`` / ``right`` (the lane ``id - 1`` / ``id + 1`` of the same ``(from, to)`` road,
highway-env's ``RoadNetwork.side_lanes``), ``successor`` (where ``next_lane`` takes a vehicle without a route
at the lane's end; -1 if none) and ``edge`` (an id of the ``(from, to)`` road, for ``is_same_road``); -1 pads.

Which highway-env roads this covers: those whose lanes are all ``StraightLane`` (``highway-v0``'s
``straight_road_network``). The merge's ramp (a ``SineLane``), the roundabout's and the intersection's
``CircularLane`` arcs are not: :func:`from_network` refuses them by name.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import tensorclass

from forsim.scene import LANE_END_MARGIN, wrap_to_pi

NO_LANE = -1


@tensorclass
class Road:
    """Straight lanes of ``E`` worlds (see the module docstring); every field ``[E, La]`` (``[E, La, 2]``)."""

    start: torch.Tensor
    direction: torch.Tensor
    length: torch.Tensor
    width: torch.Tensor
    speed_limit: torch.Tensor
    left: torch.Tensor
    right: torch.Tensor
    successor: torch.Tensor
    edge: torch.Tensor
    valid: torch.Tensor

    @property
    def heading(self) -> torch.Tensor:
        """``[E, La]`` each lane's heading [rad] (``StraightLane.heading``)."""
        return torch.atan2(self.direction[..., 1], self.direction[..., 0])

    def position(self, lane: torch.Tensor, lon: torch.Tensor, lat: torch.Tensor | float = 0.0) -> torch.Tensor:
        """``[E, M, 2]`` world points at ``(lon, lat)`` [m] on lanes ``lane [E, M]``."""
        start, direction = take_lanes(self.start, lane), take_lanes(self.direction, lane)
        normal = torch.stack((-direction[..., 1], direction[..., 0]), -1)
        return start + lon[..., None] * direction + torch.as_tensor(lat, dtype=lon.dtype)[..., None] * normal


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
        ``(lon, lat)``, each ``[E, M, La]`` [m] (``StraightLane.local_coordinates``).
    """
    dx = xy[..., 0, None] - road.start[:, None, :, 0]  # [E, M, La] (x and y apart: no trailing dim of 2)
    dy = xy[..., 1, None] - road.start[:, None, :, 1]
    ux, uy = road.direction[:, None, :, 0], road.direction[:, None, :, 1]
    lon = dx * ux + dy * uy
    lat = -dx * uy + dy * ux
    return lon, lat


def lane_distance(road: Road, lon: torch.Tensor, lat: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` highway-env's ``AbstractLane.distance``: ``|lat| + max(lon - length, 0) + max(-lon, 0)`` [m]."""
    length = road.length[:, None]
    return lat.abs() + (lon - length).clamp(min=0.0) + (-lon).clamp(min=0.0)


def closest_lane(road: Road, lon: torch.Tensor, lat: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """``[E, M]`` highway-env's ``RoadNetwork.get_closest_lane_index(position, heading)``: the lane of least
    ``distance + |wrap(yaw - lane heading)|`` (heading weight 1), the first of equals, over valid lanes.

    Args:
        lon, lat: ``[E, M, La]`` (:func:`lane_frame`).  yaw: ``[E, M]`` [rad].
    """
    angle = wrap_to_pi(yaw[..., None] - road.heading[:, None]).abs()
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
    """``[E, M, La]`` highway-env's ``AbstractLane.is_reachable_from``: ``|lat| <= 2 width`` and
    ``0 <= lon < length + LANE_END_MARGIN`` (no lane is ``forbidden`` on a straight road)."""
    width, length = road.width[:, None], road.length[:, None]
    return (lat.abs() <= 2 * width) & (lon >= 0.0) & (lon < length + LANE_END_MARGIN) & road.valid[:, None]


def after_end(road: Road, lon: torch.Tensor) -> torch.Tensor:
    """``[E, M, La]`` highway-env's ``AbstractLane.after_end``: ``lon > length - LANE_END_MARGIN / 2``."""
    return lon > road.length[:, None] - LANE_END_MARGIN / 2


# --- from highway-env ----------------------------------------------------------------------------------


def network_keys(network) -> list[tuple]:
    """highway-env lane indices ``(from, to, id)`` in graph order: the lane slots of :func:`from_network`."""
    return [(f, t, i) for f, tos in network.graph.items() for t, lanes in tos.items() for i in range(len(lanes))]


def from_network(network, lanes: int | None = None, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu") -> Road:
    """A highway-env ``RoadNetwork`` of straight lanes as a one-world ``Road`` (batch ``[1]``), lane slots in
    :func:`network_keys` order, padded to ``lanes`` slots.

    Raises:
        ValueError: a lane is not a ``StraightLane`` (the batched world does not model it), or ``lanes`` is
            fewer than the network has.
    """
    from highway_env.road.lane import StraightLane
    from highway_env.vehicle.kinematics import Vehicle

    keys = network_keys(network)
    n = len(keys) if lanes is None else int(lanes)
    if n < len(keys):
        raise ValueError(f"the road has {len(keys)} lanes, more than the {n} lane slots asked for")
    objects = [network.get_lane(k) for k in keys]
    curved = sorted({type(lane).__name__ for lane in objects if type(lane) is not StraightLane})
    if curved:
        raise ValueError(f"the batched road models straight lanes only; this network has {curved} lanes")
    index = {k: j for j, k in enumerate(keys)}
    edges = {k[:2]: e for e, k in enumerate(dict.fromkeys(k[:2] for k in keys))}
    out = {name: np.zeros(n) for name in ("length", "width", "speed_limit")}
    out.update(start=np.zeros((n, 2)), direction=np.tile([1.0, 0.0], (n, 1)))
    topology = {name: np.full(n, NO_LANE) for name in ("left", "right", "successor", "edge")}
    for j, (key, lane) in enumerate(zip(keys, objects, strict=True)):
        f, t, i = key
        out["start"][j], out["direction"][j] = lane.start, lane.direction
        out["length"][j], out["width"][j] = lane.length, lane.width_at(0.0)
        out["speed_limit"][j] = Vehicle.MAX_SPEED if lane.speed_limit is None else lane.speed_limit
        topology["left"][j] = index.get((f, t, i - 1), NO_LANE) if i > 0 else NO_LANE
        topology["right"][j] = index.get((f, t, i + 1), NO_LANE)
        nxt = network.next_lane(key, route=None, position=lane.position(lane.length, 0.0))
        topology["successor"][j] = NO_LANE if nxt == key else index[nxt]
        topology["edge"][j] = edges[key[:2]]
    fields = {k: torch.as_tensor(v, dtype=dtype, device=device)[None] for k, v in out.items()}
    fields.update({k: torch.as_tensor(v, dtype=torch.int64, device=device)[None] for k, v in topology.items()})
    valid = torch.zeros(1, n, dtype=torch.bool, device=device)
    valid[0, : len(keys)] = True
    return Road(**fields, valid=valid, batch_size=[1], device=device)
