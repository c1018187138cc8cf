"""Geometry shared by labels, model targets and evaluation: arc-length resampling and frames.

Transforms are named by frames: ``city_from_ego`` maps ego-frame points into the city
frame. Poses are 4x4 homogeneous SE(3) matrices.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

NDArrayFloat = NDArray[np.floating]


def resample_polyline(points: NDArrayFloat, num: int, closed: bool = False) -> NDArrayFloat:
    """Resample a polyline to ``num`` points equally spaced by arc length.

    Args:
        points: (N, D) vertices, N >= 1.
        num: number of output points, >= 2.
        closed: treat the polyline as a polygon: the closing edge (last -> first vertex)
            is part of the curve and the output does not repeat the first point
            (spacing = perimeter / num). A repeated closing vertex in the input is ignored.

    Returns:
        (num, D) float64 array. A polyline of zero length gives ``num`` copies of its point.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[0] < 1:
        raise ValueError(f"expected (N, D) points with N >= 1, got shape {pts.shape}")
    if closed:
        if pts.shape[0] > 1 and np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]
        pts = np.concatenate([pts, pts[:1]], axis=0)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = cum[-1]
    if total <= 0.0:
        return np.repeat(pts[:1], num, axis=0)
    if closed:
        s = np.arange(num) * (total / num)
    else:
        s = np.linspace(0.0, total, num)
    return np.stack([np.interp(s, cum, pts[:, d]) for d in range(pts.shape[1])], axis=1)


def canonical_ring(points: NDArrayFloat) -> NDArrayFloat:
    """A polygon's vertices in a canonical order: no repeated closing vertex, counter-clockwise
    in the xy plane, starting at the lexicographically smallest ``(x, y)`` vertex.

    Resampled with ``closed=True``, every vertex order and start of the same polygon then
    gives the same points, so a closed element's target does not depend on how its source
    map listed the ring.

    Args:
        points: (N, D) vertices, D >= 2.

    Returns:
        (N', D) with N' = N, or N - 1 where the input repeated its first vertex.
    """
    pts = np.asarray(points, dtype=np.float64)
    if len(pts) > 1 and np.allclose(pts[0], pts[-1]):
        pts = pts[:-1]
    if len(pts) < 3:
        return pts
    x, y = pts[:, 0], pts[:, 1]
    if float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y)) < 0.0:  # twice the signed area
        pts = pts[::-1]
    start = int(np.lexsort((pts[:, 1], pts[:, 0]))[0])
    return np.roll(pts, -start, axis=0)


def element_points(points: NDArrayFloat, num_points: int, point_dims: int, closed: bool) -> NDArrayFloat:
    """A map element as the model sees it: its first ``point_dims`` coordinates, a closed ring
    from its canonical start (:func:`canonical_ring`), resampled to ``num_points`` points by arc
    length. The training targets, the benchmark's prior queries and ``m3tr complete``'s prior
    queries all come from here, so they agree.
    """
    pts = np.asarray(points, dtype=np.float64)[:, :point_dims]
    if closed:
        pts = canonical_ring(pts)
    return resample_polyline(pts, num_points, closed=closed)


def polyline_length(points: NDArrayFloat, closed: bool = False) -> float:
    """Arc length of a polyline (with its closing edge when ``closed``)."""
    pts = np.asarray(points, dtype=np.float64)
    if closed and len(pts) > 1:
        pts = np.concatenate([pts, pts[:1]], axis=0)
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


def se3_from_quat_translation(qw, qx, qy, qz, tx, ty, tz) -> NDArrayFloat:
    """4x4 SE(3) matrices from unit quaternions (w, x, y, z) and translations.

    Arguments may be scalars or equal-length arrays; returns (4, 4) or (N, 4, 4).
    """
    q = np.stack(np.broadcast_arrays(*map(np.asarray, (qw, qx, qy, qz))), axis=-1).astype(np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rot = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
            2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
            2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    ).reshape(q.shape[:-1] + (3, 3))
    out = np.zeros(q.shape[:-1] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = np.stack(np.broadcast_arrays(*map(np.asarray, (tx, ty, tz))), axis=-1)
    out[..., 3, 3] = 1.0
    return out


def quat_from_rotation(rot: NDArrayFloat) -> NDArrayFloat:
    """Unit quaternions (w, x, y, z), w >= 0, from (..., 3, 3) rotation matrices."""
    r = np.asarray(rot, dtype=np.float64)
    tr = np.trace(r, axis1=-2, axis2=-1)
    w = np.sqrt(np.maximum(0.0, 1 + tr)) / 2
    x = np.sqrt(np.maximum(0.0, 1 + r[..., 0, 0] - r[..., 1, 1] - r[..., 2, 2])) / 2
    y = np.sqrt(np.maximum(0.0, 1 - r[..., 0, 0] + r[..., 1, 1] - r[..., 2, 2])) / 2
    z = np.sqrt(np.maximum(0.0, 1 - r[..., 0, 0] - r[..., 1, 1] + r[..., 2, 2])) / 2
    x = np.copysign(x, r[..., 2, 1] - r[..., 1, 2])
    y = np.copysign(y, r[..., 0, 2] - r[..., 2, 0])
    z = np.copysign(z, r[..., 1, 0] - r[..., 0, 1])
    q = np.stack([w, x, y, z], axis=-1)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def invert_se3(pose: NDArrayFloat) -> NDArrayFloat:
    """Inverse of (..., 4, 4) SE(3) matrices."""
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    out = np.zeros_like(pose)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def transform_points(target_from_source: NDArrayFloat, points: NDArrayFloat) -> NDArrayFloat:
    """Apply a 4x4 SE(3) transform to (N, 3) points (or (N, 2): z taken as 0, 2 columns returned)."""
    pts = np.asarray(points, dtype=np.float64)
    two_d = pts.shape[-1] == 2
    if two_d:
        pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
    out = pts @ target_from_source[:3, :3].T + target_from_source[:3, 3]
    return out[..., :2] if two_d else out


def yaw_from_se3(pose: NDArrayFloat) -> NDArrayFloat:
    """Heading (rad, counter-clockwise from +x) of the x axis of (..., 4, 4) poses."""
    pose = np.asarray(pose)
    return np.arctan2(pose[..., 1, 0], pose[..., 0, 0])
