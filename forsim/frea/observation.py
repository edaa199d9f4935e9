"""What FREA's networks see, from a ``forsim.scene.Scene``: the CBV policy's observation, the AV's
feasibility observation, the AV's goal point and the AV's safety constraint ``h``.

All functions take a Scene with any batch dims ``[*B]`` (N agents, the AV in row 0 as every Scene
export puts it) and work on the agents' current frame. A vehicle row is ``[x, y, length, width, rel_yaw,
speed]`` (metres, radians, m/s) in the frame of a reference vehicle (its position the origin, its heading
the x axis); missing vehicles are zero rows.

Where the highway-env port differs from FREA's CARLA (``frea/gym_carla``): FREA's goal point is a
waypoint a third of the way along the AV's route buffer (about 8 m ahead); here it is the point
``goal_distance`` metres ahead of the AV along its route lanes in the Scene (``Scene.agent_route``),
straight ahead along its heading when the Scene has no route for it. FREA measures the AV's minimum
bounding-box distance with CARLA's boxes; here "within ``delta``" is the box overlap test
(``forsim.sim.collision``) of both boxes grown by ``delta`` (exact along the boxes' sides, square rather
than round at the corners).
"""

from __future__ import annotations

import torch

from forsim.scene import AgentFeature, Scene, polyline_position, project_to_polyline, wrap_to_pi
from forsim.sim.collision import boxes_from_agents, boxes_intersect, inflate_boxes

AV_ROW = 0  # the Scene export puts the AV first
ROW_SIZE = 6  # [x, y, length, width, rel_yaw, speed]
GOAL_SIZE = 2.0  # [m] FREA's goal "box" (the length and width entries of the goal row)
_ROW_FEATURES = [AgentFeature.X, AgentFeature.Y, AgentFeature.LENGTH, AgentFeature.WIDTH, AgentFeature.YAW,
                 AgentFeature.SPEED]


def relative_rows(frame: torch.Tensor, rows: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Vehicle rows in a reference vehicle's frame.

    Args:
        frame: ``[*B, F]`` the reference vehicle's current ``AgentFeature`` row.
        rows: ``[*B, K, F]`` the vehicles; ``valid`` ``[*B, K]`` which exist.
    Returns:
        ``[*B, K, 6]`` ``[x, y, length, width, rel_yaw, speed]``, zeros where not ``valid``.
    """
    yaw = frame[..., None, AgentFeature.YAW]
    cos, sin = torch.cos(yaw), torch.sin(yaw)
    dx = rows[..., AgentFeature.X] - frame[..., None, AgentFeature.X]
    dy = rows[..., AgentFeature.Y] - frame[..., None, AgentFeature.Y]
    out = torch.stack([cos * dx + sin * dy, -sin * dx + cos * dy, rows[..., AgentFeature.LENGTH],
                       rows[..., AgentFeature.WIDTH], wrap_to_pi(rows[..., AgentFeature.YAW] - yaw, "atan2"),
                       rows[..., AgentFeature.SPEED]], dim=-1)
    return out * valid[..., None]


def nearest_rows(scene: Scene, centre: torch.Tensor, k: int, exclude: torch.Tensor | None = None
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` vehicles nearest to each centre agent (itself and ``exclude`` left out).

    Args:
        centre: ``[*B, Q]`` agent rows; ``exclude``: ``[*B, Q]`` another row to leave out (e.g. the AV).
    Returns:
        ``index [*B, Q, k]`` agent rows and ``valid [*B, Q, k]`` (fewer than ``k`` present: False).
    """
    cur = scene.current  # [*B, N, F]
    present = scene.current_valid & (scene.role >= 0)
    xy = cur[..., [AgentFeature.X, AgentFeature.Y]]
    c_xy = torch.take_along_dim(xy, centre[..., None].clamp_min(0), dim=-2)  # [*B, Q, 2]
    dist = torch.linalg.vector_norm(xy[..., None, :, :] - c_xy[..., :, None, :], dim=-1)  # [*B, Q, N]
    rows = torch.arange(cur.shape[-2], device=cur.device)
    out = ~present[..., None, :] | (rows == centre[..., None])
    if exclude is not None:
        out |= rows == exclude[..., None]
    dist = dist.masked_fill(out, torch.inf)
    dist, index = dist.topk(min(k, dist.shape[-1]), dim=-1, largest=False)
    return index, torch.isfinite(dist)


def _take_agents(scene: Scene, index: torch.Tensor) -> torch.Tensor:
    """``[*B, ..., F]`` current rows of the agents ``index [*B, ...]`` (clamped; mask separately)."""
    cur = scene.current
    flat = index.clamp_min(0).reshape(*index.shape[: cur.dim() - 2], -1)
    rows = torch.take_along_dim(cur, flat[..., None], dim=-2)
    return rows.reshape(*index.shape, cur.shape[-1])


def goal_point(scene: Scene, distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The AV's goal point: ``distance`` [m] ahead of the AV along its route lanes.

    Walks the AV's route (``scene.agent_route[..., 0, :]``, Scene lane indices) from the AV's arc position on
    its current lane; past the route's last lane, that lane's end is extended straight. Without a route:
    ``distance`` ahead along the AV's heading. Returns ``xy [*B, 2]`` and the route's heading there
    ``[*B]`` [rad].
    """
    av = scene.current[..., AV_ROW, :]
    yaw = av[..., AgentFeature.YAW]
    xy0 = av[..., [AgentFeature.X, AgentFeature.Y]]
    straight = xy0 + distance * torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    if scene.agent_route is None:
        return straight, yaw
    route = scene.agent_route[..., AV_ROW, :]  # [*B, R]
    lanes = torch.take_along_dim(scene.lanes, route.clamp_min(0)[..., None, None], dim=-3)  # [*B, R, P, 2]
    point_valid = torch.take_along_dim(scene.lane_point_valid, route.clamp_min(0)[..., None], dim=-2)
    point_valid = point_valid & (route >= 0)[..., None]
    seg = torch.linalg.vector_norm(lanes[..., 1:, :] - lanes[..., :-1, :], dim=-1)
    length = (seg * (point_valid[..., 1:] & point_valid[..., :-1])).sum(-1)  # [*B, R]
    s0, _, _ = project_to_polyline(xy0, lanes[..., 0, :, :], point_valid[..., 0, :])
    remaining = s0 + distance
    goal, heading = straight, yaw
    found = route[..., 0] < 0
    for r in range(route.shape[-1]):
        last = (r + 1 == route.shape[-1]) | (route[..., min(r + 1, route.shape[-1] - 1)] < 0)
        use = ~found & (route[..., r] >= 0) & ((remaining <= length[..., r]) | last)
        xy, h = polyline_position(lanes[..., r, :, :], point_valid[..., r, :], remaining)
        goal = torch.where(use[..., None], xy, goal)
        heading = torch.where(use, h, heading)
        found = found | use
        remaining = remaining - length[..., r]
    return goal, heading


def cbv_observation(scene: Scene, cbv: torch.Tensor, goal_xy: torch.Tensor, goal_yaw: torch.Tensor) -> torch.Tensor:
    """FREA's policy observation (``frea/gym_carla/net.py``, 4 x 6 flattened) of each CBV.

    Args:
        cbv: ``[*B, n]`` the CBVs' agent rows (-1: no CBV, a zero observation).
        goal_xy: ``[*B, 2]``, goal_yaw ``[*B]``: :func:`goal_point`.
    Returns:
        ``[*B, n, 24]``: in the CBV's frame, the CBV, the AV, the vehicle nearest to the CBV (other than the
        AV) as vehicle rows, then the goal ``[x, y, 2, 2, rel_yaw, distance]``.
    """
    me = _take_agents(scene, cbv)  # [*B, n, F]
    has = cbv >= 0
    av = scene.current[..., AV_ROW, :][..., None, :].expand_as(me)
    near, near_valid = nearest_rows(scene, cbv, 1, exclude=torch.full_like(cbv, AV_ROW))
    other = _take_agents(scene, near[..., 0])
    rows = relative_rows(me, torch.stack([me, av, other], dim=-2),
                         torch.stack([has, has, has & near_valid[..., 0]], dim=-1))  # [*B, n, 3, 6]
    goal = torch.zeros_like(me)
    goal[..., AgentFeature.X] = goal_xy[..., None, 0]
    goal[..., AgentFeature.Y] = goal_xy[..., None, 1]
    goal[..., AgentFeature.YAW] = goal_yaw[..., None]
    goal[..., AgentFeature.LENGTH] = goal[..., AgentFeature.WIDTH] = GOAL_SIZE
    goal_row = relative_rows(me, goal[..., None, :], has[..., None])[..., 0, :]
    goal_row[..., 5] = torch.linalg.vector_norm(goal_row[..., :2], dim=-1)
    return torch.cat([rows, goal_row[..., None, :]], dim=-2).flatten(-2)


def _av_index(scene: Scene) -> torch.Tensor:
    """``[*B, 1]`` the AV's row, as the centre of :func:`nearest_rows`."""
    return torch.full(scene.role.shape[:-1] + (1,), AV_ROW, dtype=torch.long, device=scene.role.device)


def av_observation(scene: Scene, k: int = 2) -> torch.Tensor:
    """The feasibility networks' state (FREA's ``ego_obs``, 3 x 6 flattened): in the AV's frame, the AV and its
    ``k`` nearest vehicles as vehicle rows. Returns ``[*B, 6 (k + 1)]``."""
    near, valid = nearest_rows(scene, _av_index(scene), k)  # [*B, 1, k]
    av = scene.current[..., AV_ROW, :]
    rows = torch.cat([av[..., None, :], _take_agents(scene, near[..., 0, :])], dim=-2)
    ok = torch.cat([torch.ones_like(valid[..., 0, :1]), valid[..., 0, :]], dim=-1)
    return relative_rows(av, rows, ok).flatten(-2)


def nearest_distance(scene: Scene) -> torch.Tensor:
    """``[*B]`` [m] centre distance from the AV to its nearest vehicle (inf if none)."""
    near, valid = nearest_rows(scene, _av_index(scene), 1)
    other = _take_agents(scene, near[..., 0, 0])
    av = scene.current[..., AV_ROW, :]
    d = torch.hypot(other[..., AgentFeature.X] - av[..., AgentFeature.X],
                    other[..., AgentFeature.Y] - av[..., AgentFeature.Y])
    return torch.where(valid[..., 0, 0], d, torch.inf)


def boxes_within(a: torch.Tensor, b: torch.Tensor, delta: float) -> torch.Tensor:
    """Whether the boxes of agent rows ``a`` and ``b`` ``[..., F]`` come within ``delta`` [m] (overlap: 0 m)."""
    grown = [inflate_boxes(boxes_from_agents(x), delta, delta) for x in (a, b)]
    return boxes_intersect(*grown)


def av_violates(scene: Scene, delta: float, k: int = 3) -> torch.Tensor:
    """``[*B]`` bool: FREA's constraint is violated, the AV's box within ``delta`` [m] of one of its ``k``
    nearest vehicles' boxes (``HJ_Reachability.py``: ``min_dis <= min_dis_threshold``)."""
    near, valid = nearest_rows(scene, _av_index(scene), k)
    others = _take_agents(scene, near[..., 0, :])  # [*B, k, F]
    av = scene.current[..., AV_ROW, :][..., None, :]
    return (boxes_within(av, others, delta) & valid[..., 0, :]).any(-1)


def constraint(violated: torch.Tensor, unsafe: float, safe: float) -> torch.Tensor:
    """FREA's ``h``: ``unsafe`` (M = 18) where the constraint is violated, else ``safe`` (-1); float32."""
    return torch.where(violated, float(unsafe), float(safe))
