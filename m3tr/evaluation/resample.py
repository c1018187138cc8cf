"""Batched arc-length resampling of ragged element sets (no Python loop over elements or points).

The result equals :func:`m3tr.geometry.resample_polyline` applied to each element (to
floating-point rounding): arc length is measured in all ``D`` given dimensions, an open
polyline gets ``num`` points from its first to its last vertex, a closed polygon gets
``num`` points spaced ``perimeter / num`` apart starting at its first vertex, its closing
edge included and the first point not repeated; a repeated closing vertex in the input
(``allclose(first, last)``) is ignored. MapTR measures arc length with Shapely, i.e. in the
xy plane only; for 3D data we follow ``resample_polyline`` (full 3D arc length) so that the
evaluation samples elements exactly as the training targets do.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

NDArrayFloat = NDArray[np.floating]
NDArrayInt = NDArray[np.integer]


def _allclose_rows(a: NDArrayFloat, b: NDArrayFloat) -> NDArray[np.bool_]:
    """Row-wise ``np.allclose(a[i], b[i])`` with numpy's default tolerances."""
    return np.all(np.abs(a - b) <= 1e-8 + 1e-5 * np.abs(b), axis=1)


def resample_ragged(
    points: NDArrayFloat,
    offsets: NDArrayInt,
    closed: NDArray[np.bool_],
    num: int,
    coordinate_major: bool = False,
) -> NDArrayFloat:
    """Resample ``E`` ragged polylines to ``num`` points each by arc length.

    Args:
        points: (N, D) vertices of all elements, concatenated.
        offsets: (E + 1,) start of each element in ``points``; element ``e`` is
            ``points[offsets[e]:offsets[e + 1]]`` and has at least one vertex.
        closed: (E,) whether each element is a closed polygon.
        num: number of output points per element, >= 2.
        coordinate_major: return the (E, D, num) array itself instead of its (E, num, D) view.

    Returns:
        (E, num, D) float64 array, a view of a contiguous (E, D, num) array (or that array
        with ``coordinate_major``). A zero-length element gives ``num`` copies of its point.
    """
    pts = np.asarray(points, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    closed = np.asarray(closed, dtype=bool)
    n_elem = len(offsets) - 1
    dim = pts.shape[1] if pts.ndim == 2 else 0
    if num < 2:
        raise ValueError(f"num must be >= 2, got {num}")
    if n_elem == 0:
        out = np.zeros((0, dim, num))
        return out if coordinate_major else out.transpose(0, 2, 1)
    counts = np.diff(offsets)
    if np.any(counts < 1):
        raise ValueError("every element needs at least one vertex")
    starts = offsets[:-1]
    ends = offsets[1:] - 1
    # Closed polygons: drop a repeated closing vertex, then append the first vertex.
    drop_last = closed & (counts > 1) & _allclose_rows(pts[starts], pts[ends])
    kept = counts - drop_last
    new_counts = kept + closed
    new_offsets = np.concatenate([[0], np.cumsum(new_counts)])
    total_pts = int(new_offsets[-1])
    elem_of = np.repeat(np.arange(n_elem), new_counts)
    local = np.arange(total_pts) - new_offsets[:-1][elem_of]
    src = starts[elem_of] + local
    closing_slot = closed[elem_of] & (local == kept[elem_of])
    src[closing_slot] = starts[elem_of][closing_slot]
    verts = pts[src]

    # Cumulative arc length per element.
    seg = np.zeros(total_pts)
    step_sq = np.zeros(total_pts - 1)
    for d in range(dim):
        delta = np.diff(verts[:, d])
        step_sq += delta * delta
    seg[1:] = np.sqrt(step_sq)
    seg[new_offsets[:-1]] = 0.0
    cum_global = np.cumsum(seg)
    cum = cum_global - cum_global[new_offsets[:-1]][elem_of]
    total_len = cum[new_offsets[1:] - 1]

    # Target arc lengths, as resample_polyline computes them.
    idx = np.arange(num, dtype=np.float64)
    step = np.where(closed, total_len / num, total_len / (num - 1))
    targets = idx[None, :] * step[:, None]
    open_rows = ~closed
    targets[open_rows, -1] = total_len[open_rows]

    # Segment of every target without a search: count, per element, the vertices whose
    # arc length is <= each target (a_v = number of targets before vertex v).
    step_v = step[elem_of]
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(step_v > 0, np.ceil(cum / np.where(step_v > 0, step_v, 1.0)), 0.0)
    a = np.clip(a, 0, num).astype(np.int64)
    flat_t = targets.ravel()
    base = elem_of * num
    a -= (a > 0) & (flat_t[base + np.maximum(a - 1, 0)] >= cum)  # exact against the targets
    a += (a < num) & (flat_t[base + np.minimum(a, num - 1)] < cum)
    hist = np.bincount(elem_of * (num + 1) + a, minlength=n_elem * (num + 1)).reshape(n_elem, num + 1)
    first = new_offsets[:-1][:, None]
    last_seg = np.maximum(new_offsets[1:] - 2, new_offsets[:-1])[:, None]
    seg_idx = np.cumsum(hist[:, :num], axis=1)
    seg_idx += first - 1
    np.minimum(seg_idx, last_seg, out=seg_idx)
    np.maximum(seg_idx, first, out=seg_idx)
    # Per-vertex segment (vertex v to v + 1) length and coordinate step; 0 at an element's
    # last vertex, which only a single-vertex element uses as its segment.
    is_last = np.zeros(total_pts, dtype=bool)
    is_last[new_offsets[1:] - 1] = True
    seg_len = np.zeros(total_pts)
    seg_len[:-1] = np.diff(cum)
    seg_len[is_last] = 0.0
    positive = seg_len > 0
    safe_len = np.where(positive, seg_len, 1.0)
    frac = targets
    frac -= cum.take(seg_idx)
    frac /= safe_len.take(seg_idx)
    frac *= positive.take(seg_idx)
    np.clip(frac, 0.0, 1.0, out=frac)
    out = np.empty((n_elem, dim, num))
    for d in range(dim):
        coord = np.ascontiguousarray(verts[:, d])
        delta = np.zeros(total_pts)
        delta[:-1] = np.diff(coord)
        delta[is_last] = 0.0
        step_d = delta.take(seg_idx)
        step_d *= frac
        np.add(coord.take(seg_idx), step_d, out=out[:, d, :])
    return out if coordinate_major else out.transpose(0, 2, 1)
