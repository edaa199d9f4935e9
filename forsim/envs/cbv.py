"""Choice of the critical background vehicles (CBVs): which background vehicles the traffic policy drives.

Batched torch over plain tensors (``E`` worlds x ``N`` vehicle slots at one instant, slot 0 the AV's), so it is
unit-tested with hand-made positions and knows nothing of either world; :class:`CBVSelector` is the one selector
of both (``forsim.envs.batched``).

Eligibility (a vehicle may *become* a CBV): it is available (background, not crashed, on the road), it is
within ``radius`` of the AV, and it is ahead of the AV in the AV's lane or anywhere in an adjacent lane.
The lane relation is read from the offset in the AV's lane frame (x along ``ref_yaw``, the heading of the
AV's lane, so that an AV changing lane does not tilt the frame): same lane if ``|lat| < lane_width / 2``,
adjacent if ``lane_width / 2 <= |lat| < 1.5 lane_width``.

Criticality score (higher = more likely to interact with the AV), with relative position ``p`` and
relative velocity ``v`` (vehicle minus AV, world frame):

    t_ca  = clip(-p.v / |v|^2, 0, horizon)          time to closest approach  [s]
    d_ca  = |p + v t_ca|                             distance at closest approach  [m]
    score = exp(-d_ca / dist_scale - t_ca / time_scale)   in (0, 1]

A vehicle that is close now scores near 1 (t_ca = 0, d_ca = |p|); one closing in from afar scores by how
close it will get and how soon; one drifting away has t_ca = 0 and scores by its current distance.

At junctions (``cbv_routes``: ``env=roundabout``, ``env=intersection``) the lane relation misses the
vehicles that matter: those coming from another approach whose route crosses or merges with the AV's.
There each vehicle's *path* is given: the points it reaches along its planned route (highway-env's
``vehicle.route``) every ``step`` seconds over ``horizon``, at its current speed (at least
``MIN_PATH_SPEED``: a vehicle waiting at a give-way line still counts). Then

    conflict  = min over path points i, j of |p_av(i) - p(j)| < conflict_radius   (the routes meet)
    eligible  = available, within ``radius`` and (ahead in the AV's lane, adjacent, or in conflict and
                not behind the AV in its lane)
    d_ca, t_ca = min over k of |p(k) - p_av(k)| and the time of that k   (closest approach along the paths)

and the criticality score is the formula above with these ``d_ca`` and ``t_ca`` (on a straight road at
constant speeds the two coincide).

Slots: a CBV keeps its slot until it leaves the AV's neighbourhood (distance > ``release_radius``),
collides, leaves the road, or disappears; then the slot is freed (the per-slot done of that step) and
refilled by ``fill`` on a later call, with the most critical eligible vehicles in score order, lowest free
slot first.
"""

from __future__ import annotations

import torch

FREE = -1
MIN_PATH_SPEED = 2.0  # [m/s] the slowest a path assumes (a vehicle stopped at a junction will move off)
CONFLICT_RADIUS = 3.0  # [m] paths closer than this at some points meet (lanes are 4 m wide)


def lane_frame(rel: torch.Tensor, ref_yaw: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Offsets ``rel [..., N, 2]`` [m] (vehicle minus AV) in the AV's lane frame of heading ``ref_yaw [...]``
    [rad]: ``(lon, lat)``, each ``[..., N]``, along and left of the frame's x axis [m]."""
    c, s = torch.cos(ref_yaw)[..., None], torch.sin(ref_yaw)[..., None]
    return rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c


def lane_relation(lon: torch.Tensor, lat: torch.Tensor, lane_width: float = 4.0
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(same, adjacent)`` bool, the shape of ``lon, lat``: in the AV's lane, in a lane next to it."""
    same = lat.abs() < 0.5 * lane_width
    return same, ~same & (lat.abs() < 1.5 * lane_width)


def eligible(rel: torch.Tensor, ref_yaw: torch.Tensor, available: torch.Tensor, radius: float,
             lane_width: float = 4.0) -> torch.Tensor:
    """``[..., N]`` bool: may become a CBV by the lane rule (available, within ``radius`` [m], ahead in the AV's
    lane or in an adjacent lane). ``rel [..., N, 2]`` vehicle minus AV [m], ``ref_yaw [...]`` [rad]."""
    return _lane_rule(*lane_frame(rel, ref_yaw), available, radius, lane_width)


def _lane_rule(lon: torch.Tensor, lat: torch.Tensor, available: torch.Tensor, radius: float,
               lane_width: float) -> torch.Tensor:
    """:func:`eligible` from the offsets in the AV's lane frame."""
    same, adjacent = lane_relation(lon, lat, lane_width)
    return available & (torch.hypot(lon, lat) <= radius) & ((same & (lon > 0)) | adjacent)


def closest_approach(rel: torch.Tensor, rel_vel: torch.Tensor, horizon: float = 5.0
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d_ca [m], t_ca [s])``, each ``[...]``, at constant velocities: ``rel, rel_vel [..., 2]`` vehicle minus AV."""
    vv = (rel_vel * rel_vel).sum(-1)
    t_ca = (-(rel * rel_vel).sum(-1) / vv.clamp(min=1e-9)).clamp(0.0, horizon)
    return (rel + rel_vel * t_ca[..., None]).norm(dim=-1), t_ca


def closest_approach_along(av_path: torch.Tensor, paths: torch.Tensor, step: float
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(d_ca [m], t_ca [s])``, each ``[..., N]``: the closest approach along the paths, ``min_k |p(k) - p_av(k)|``
    at ``t_ca = k step``. ``av_path [..., K, 2]``, ``paths [..., N, K, 2]`` at times 0, ``step``, ... [s]."""
    d, k = (paths - av_path[..., None, :, :]).norm(dim=-1).min(-1)
    return d, k * step


def score(d_ca: torch.Tensor, t_ca: torch.Tensor, dist_scale: float = 10.0, time_scale: float = 2.0) -> torch.Tensor:
    """The criticality score ``exp(-d_ca / dist_scale - t_ca / time_scale)`` in (0, 1] (module docstring)."""
    return torch.exp(-d_ca / dist_scale - t_ca / time_scale)


def criticality(rel: torch.Tensor, rel_vel: torch.Tensor, horizon: float = 5.0, dist_scale: float = 10.0,
                time_scale: float = 2.0) -> torch.Tensor:
    """The criticality score of ``rel, rel_vel [..., 2]`` (vehicle minus AV, [m], [m/s]): ``[...]`` in (0, 1]."""
    return score(*closest_approach(rel, rel_vel, horizon), dist_scale, time_scale)


def path_conflict(av_path: torch.Tensor, paths: torch.Tensor, radius: float = CONFLICT_RADIUS) -> torch.Tensor:
    """``[..., N]`` bool: the path comes within ``radius`` [m] of the AV's at some pair of points, whenever each
    reaches it (routes that cross or merge). ``av_path [..., K, 2]``, ``paths [..., N, K, 2]`` [m]."""
    gap = (paths[..., :, :, None, :] - av_path[..., None, None, :, :]).norm(dim=-1)  # [..., N, K, K]
    return gap.amin((-2, -1)) < radius


def path_criticality(av_path: torch.Tensor, paths: torch.Tensor, step: float, dist_scale: float = 10.0,
                     time_scale: float = 2.0) -> torch.Tensor:
    """The criticality score with the closest approach along the paths (:func:`closest_approach_along`): ``[..., N]``
    in (0, 1]."""
    return score(*closest_approach_along(av_path, paths, step), dist_scale, time_scale)


class CBVSelector:
    """The CBV slots of ``E`` worlds: ``slots [E, n]`` the vehicle slot held by each CBV slot, ``FREE`` where empty.

    Call :meth:`release` after each decision step's physics (it frees slots and says which), then :meth:`fill` to
    assign free slots for the next decision step, passing ``skip=`` the slots released this step so that they are
    refilled one step later (the observation after a release shows the slot empty, which keeps each slot's
    trajectory boundaries clean). Each world's selection reads its own row only (tested)."""

    def __init__(self, batch: int, n_cbv: int, radius: float, release_radius: float, lane_width: float = 4.0,
                 horizon: float = 5.0, dist_scale: float = 10.0, time_scale: float = 2.0, device="cpu"):
        if n_cbv < 1:
            raise ValueError(f"n_cbv must be >= 1, got {n_cbv}")
        if release_radius < radius:
            raise ValueError(f"cbv_release_radius ({release_radius}) must be >= cbv_radius ({radius})")
        self.n_cbv, self.radius, self.release_radius, self.lane_width = n_cbv, radius, release_radius, lane_width
        self.horizon, self.dist_scale, self.time_scale = horizon, dist_scale, time_scale
        self.slots = torch.full((batch, n_cbv), FREE, dtype=torch.int64, device=device)

    def release(self, xy: torch.Tensor, alive: torch.Tensor, crashed: torch.Tensor,
                offroad: torch.Tensor) -> torch.Tensor:
        """Free the slots whose CBV left the AV's neighbourhood (``> release_radius``), crashed, went off the road
        or vanished. ``xy [E, N, 2]`` (slot 0 the AV), the flags ``[E, N]``. Returns ``[E, n]`` bool: freed now."""
        held = self.slots != FREE
        slot = self.slots.clamp(min=0)
        far = (xy.gather(1, slot[..., None].expand(-1, -1, 2)) - xy[:, :1]).norm(dim=-1) > self.release_radius
        bad = (~alive | crashed | offroad).gather(1, slot) | far
        freed = held & bad
        self.slots[freed] = FREE
        return freed

    def fill(self, xy: torch.Tensor, vel: torch.Tensor, ref_yaw: torch.Tensor, available: torch.Tensor,
             skip: torch.Tensor | None = None, paths: torch.Tensor | None = None, path_step: float = 0.5,
             routes: torch.Tensor | None = None) -> torch.Tensor:
        """Give the free slots (but ``skip [E, n]``) to the most critical eligible vehicles not yet held, lowest
        free slot first. ``xy, vel [E, N, 2]`` (slot 0 the AV); ``ref_yaw [E]`` the heading of the AV's lane;
        ``available [E, N]`` (background, not crashed, on the road); at junctions ``paths [E, N, K, 2]`` every
        vehicle's path along its route (the AV's first), points ``path_step`` [s] apart (``Worlds.route_paths``),
        read in the worlds ``routes [E]`` (default all; ``env=mix``: the junctions). Returns ``slots``."""
        E, N = available.shape
        rel, rel_vel = xy - xy[:, :1], vel - vel[:, :1]
        lon, lat = lane_frame(rel, ref_yaw)
        ok = _lane_rule(lon, lat, available, self.radius, self.lane_width)
        d_ca, t_ca = closest_approach(rel, rel_vel, self.horizon)
        if paths is not None:  # the junction rule: routes that meet, not from behind in the AV's lane
            along = (torch.ones(E, dtype=torch.bool, device=ok.device) if routes is None else routes)[:, None]
            same, _ = lane_relation(lon, lat, self.lane_width)
            near = torch.hypot(lon, lat) <= self.radius
            ok |= along & available & near & ~(same & (lon <= 0)) & path_conflict(paths[:, 0], paths)
            d_path, t_path = closest_approach_along(paths[:, 0], paths, path_step)
            d_ca = torch.where(along, d_path.to(d_ca.dtype), d_ca)
            t_ca = torch.where(along, t_path.to(t_ca.dtype), t_ca)
        held = torch.zeros(E, N + 1, dtype=torch.bool, device=ok.device)
        held.scatter_(1, torch.where(self.slots >= 0, self.slots, N), True)
        ok &= ~held[:, :N]
        ranking = torch.where(ok, score(d_ca, t_ca, self.dist_scale, self.time_scale), -1.0)
        ranked = torch.sort(-ranking.double(), dim=1, stable=True).indices  # most critical first
        n_ok = ok.sum(1, keepdim=True)
        free = self.slots == FREE
        if skip is not None:
            free &= ~skip
        rank = free.long().cumsum(1) - 1  # the r-th free slot takes the r-th candidate
        take = free & (rank < n_ok)
        chosen = ranked.gather(1, rank.clamp(min=0, max=N - 1))
        self.slots = torch.where(take, chosen, self.slots)
        return self.slots
