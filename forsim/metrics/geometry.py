"""Box geometry of the interaction metrics (2D-TTC, ACT): batched numpy over any leading dims.

A box is ``[..., 5]`` = ``(x, y, yaw, length, width)`` as in ``forsim.sim.collision``: its centre [m],
heading [rad] and extent [m]; a velocity is ``[..., 2]`` [m/s] in the world frame. Boxes keep their
heading and move at constant velocity (pure translation):

- ``ttc_2d``: the 2D time to collision (Guo et al. 2023), the first time the two oriented boxes touch,
  0 if they already overlap, ``inf`` if they never touch.
- ``act``: the anticipated collision time (Venthuruthiyil & Chunchu 2022), the shortest distance between
  the two boxes (``box_distance``) over its closing rate (minus its time derivative), where that rate is
  positive (``inf`` elsewhere); 0 for overlapping boxes.
"""

from __future__ import annotations

import numpy as np
import torch

from forsim.sim.collision import boxes_intersect

_EPS = 1e-9


def _frames(boxes: np.ndarray):
    """The frames of ``boxes [..., 5]``: longitudinal and lateral unit axes ``[..., 2]`` each, half length
    and half width ``[...]`` [m]."""
    yaw = boxes[..., 2]
    e = np.stack([np.cos(yaw), np.sin(yaw)], -1)  # longitudinal axis
    n = np.stack([-np.sin(yaw), np.cos(yaw)], -1)  # lateral axis
    return e, n, 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """``[..., 5]`` boxes -> ``[..., 4, 2]`` corners in order (front-left, rear-left, rear-right,
    front-right), so corner k to corner k+1 (mod 4) is an edge."""
    e, n, hl, hw = _frames(boxes)
    sl = np.array([1.0, -1.0, -1.0, 1.0])
    sw = np.array([1.0, 1.0, -1.0, -1.0])
    return (boxes[..., None, :2] + (sl[:, None] * hl[..., None, None]) * e[..., None, :]
            + (sw[:, None] * hw[..., None, None]) * n[..., None, :])


def velocity(yaw: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """``[..., 2]`` world-frame velocity: the speed along the heading."""
    return np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)


def ttc_2d(a: np.ndarray, b: np.ndarray, va: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """2D time to collision of oriented boxes moving at constant velocity (headings kept).

    ``a, b [..., 5]`` boxes, ``va, vb [..., 2]`` velocities (broadcast). The Minkowski sum of two
    rectangles is bounded by the slabs of their four edge normals, so the boxes touch exactly when
    the relative position is inside all four slabs: each slab gives an interval of times, their
    intersection's start is the TTC. Returns ``[...]`` seconds: 0 if they overlap now (touching
    counts, as in ``boxes_intersect``), ``inf`` if they never touch in the future.
    """
    ea, na, hla, hwa = _frames(a)
    eb, nb, hlb, hwb = _frames(b)
    axes = np.stack(np.broadcast_arrays(ea, na, eb, nb), -2)  # [..., 4, 2]

    def extent(u, hl, hw):  # half-extent of a box with axes u (its e, n) along the 4 axes
        return hl[..., None] * np.abs((axes * u[0][..., None, :]).sum(-1)) + \
            hw[..., None] * np.abs((axes * u[1][..., None, :]).sum(-1))

    h = extent((ea, na), hla, hwa) + extent((eb, nb), hlb, hwb)
    p = (axes * (b[..., None, :2] - a[..., None, :2])).sum(-1)
    q = (axes * (vb - va)[..., None, :]).sum(-1)
    still = np.abs(q) < _EPS
    inside = np.abs(p) <= h
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-h - p) / q, (h - p) / q
    lo = np.where(still, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(still, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    enter, leave = lo.max(-1), hi.min(-1)
    return np.where((enter <= leave) & (leave >= 0.0), np.maximum(enter, 0.0), np.inf)


def _point_segment(p: np.ndarray, s: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Closest point to ``p`` on segments ``s -> e`` (all ``[..., 2]``, broadcast)."""
    d = e - s
    t = np.clip(((p - s) * d).sum(-1) / np.maximum((d * d).sum(-1), _EPS), 0.0, 1.0)
    return s + t[..., None] * d


def box_distance(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shortest distance between oriented boxes ``a, b [..., 5]`` and the unit vector from the closest
    point of ``a`` to that of ``b``. For disjoint convex polygons the closest pair involves a vertex of
    one of them: the minimum over the 32 vertex-edge pairs. Overlapping boxes give 0 (normal 0).
    Returns ``distance [...]``, ``normal [..., 2]``."""
    a, b = np.broadcast_arrays(a, b)
    ca, cb = box_corners(a), box_corners(b)  # [..., 4, 2]
    na, nb = np.roll(ca, -1, axis=-2), np.roll(cb, -1, axis=-2)
    # vertices of a against edges of b: vector from the vertex (on a) to the closest point (on b)
    on_b = _point_segment(ca[..., :, None, :], cb[..., None, :, :], nb[..., None, :, :])
    v1 = (on_b - ca[..., :, None, :]).reshape(*a.shape[:-1], 16, 2)
    on_a = _point_segment(cb[..., :, None, :], ca[..., None, :, :], na[..., None, :, :])
    v2 = (cb[..., :, None, :] - on_a).reshape(*a.shape[:-1], 16, 2)
    vec = np.concatenate([v1, v2], -2)
    dist = np.linalg.norm(vec, axis=-1)
    k = dist.argmin(-1)
    best = np.take_along_axis(dist, k[..., None], -1)[..., 0]
    normal = np.take_along_axis(vec, k[..., None, None], -2)[..., 0, :] / np.maximum(best, _EPS)[..., None]
    overlap = boxes_intersect(torch.from_numpy(np.array(a, dtype=np.float64)),
                              torch.from_numpy(np.array(b, dtype=np.float64))).numpy()
    best = np.where(overlap, 0.0, best)
    normal = np.where(overlap[..., None], 0.0, normal)
    return best, normal


def act(a: np.ndarray, b: np.ndarray, va: np.ndarray, vb: np.ndarray) -> np.ndarray:
    """Anticipated collision time ``[...]`` [s]: box-to-box distance over its closing rate
    ``-d(distance)/dt = -normal . (vb - va)`` under constant velocities (pure translation); ``inf``
    where the boxes are not closing in, 0 where they overlap."""
    dist, normal = box_distance(a, b)
    closing = -(normal * (vb - va)).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        value = np.where(closing > _EPS, dist / closing, np.inf)
    return np.where(dist <= 0.0, 0.0, value)
