"""Chamfer distance between resampled map elements, batched over candidate pairs.

Chamfer distance as in MapTR: ``(mean_p min_g |p - g| + mean_g min_p |p - g|) / 2``.
Only pairs that can matter are computed exactly: a pair whose bounding boxes are farther
apart than the largest threshold, or whose cheaper lower bound (each point's distance to
the other element's bounding box, averaged the same way) exceeds it, has a Chamfer
distance above every threshold and is dropped; this never changes a match (see
:mod:`m3tr.evaluation.ap`). The remaining pairs are computed with one float32 batched
matrix product per chunk on coordinates centred at the prediction, together with a
rigorous error interval (:func:`chamfer_batch_bounded`). A pair whose interval leaves a
decision open (it contains a threshold, or overlaps the interval of another candidate of
the same prediction) is recomputed in float64 from explicit point differences (the
formula of ``scipy.spatial.distance.cdist``), so every decision is that of exact
arithmetic on the resampled points.
"""

from __future__ import annotations

import numpy as np
import torch
from numpy.typing import NDArray

NDArrayFloat = NDArray[np.floating]
NDArrayInt = NDArray[np.integer]

#: Pruning margin on lower bounds (metres); far above float64 rounding of the bounds.
PRUNE_MARGIN_M = 1e-9
#: Allowance for float32 rounding in the point-to-box bound (metres).
LB_MARGIN_M = 1e-3
#: Unit roundoff of float32.
U32 = 2.0**-24
#: Bound factor on the error of a float32 squared distance, relative to (|p| + |g|)^2
#: (5-term dot products of rounded features need about 8 u; twice that for margin).
GAMMA_D2 = 16 * U32


def chamfer_distance(a: NDArrayFloat, b: NDArrayFloat) -> float:
    """Chamfer distance between two point sets (reference form, one pair).

    Args:
        a: (N, D) points.
        b: (M, D) points.

    Returns:
        The symmetric Chamfer distance in the units of the points.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
    return float((d.min(1).mean() + d.min(0).mean()) / 2)


def box_gap(
    lo_a: NDArrayFloat, hi_a: NDArrayFloat, lo_b: NDArrayFloat, hi_b: NDArrayFloat
) -> NDArrayFloat:
    """Euclidean distance between axis-aligned boxes, row-wise.

    Args:
        lo_a, hi_a, lo_b, hi_b: (K, D) box corners.

    Returns:
        (K,) distance (0 where the boxes overlap).
    """
    gap = np.maximum(np.maximum(lo_a - hi_b, lo_b - hi_a), 0.0)
    sq = gap[:, 0] * gap[:, 0]
    for d in range(1, gap.shape[1]):
        sq += gap[:, d] * gap[:, d]
    return np.sqrt(sq)


def _point_box_mean(pts: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """(B,) mean distance of (B, D, N) points (coordinate-major) to (B, D) boxes."""
    gap = torch.clamp(lo[:, :, None] - pts, min=0.0) + torch.clamp(pts - hi[:, :, None], min=0.0)
    return gap.square_().sum(1).sqrt_().mean(-1)


def chamfer_lower_bound(
    a: torch.Tensor, b: torch.Tensor, a_lo, a_hi, b_lo, b_hi
) -> torch.Tensor:
    """Lower bound of the Chamfer distance from point-to-box distances.

    Every point of ``b`` lies in ``b``'s box, so ``min_g |p - g| >= dist(p, box(b))``.

    Args:
        a: (B, D, N) points, coordinate-major; b: (B, D, M) points; ``*_lo``, ``*_hi``:
            (B, D) their boxes.

    Returns:
        (B,) bound, <= the Chamfer distance of each pair (up to the rounding of the dtype).
    """
    return (_point_box_mean(a, b_lo, b_hi) + _point_box_mean(b, a_lo, a_hi)) / 2


def _sq_norm(x: torch.Tensor) -> torch.Tensor:
    out = x[..., 0].square()
    for d in range(1, x.shape[-1]):
        out = out + x[..., d].square()
    return out[..., None]


def chamfer_batch(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Chamfer distance of B pairs in float64 through one batched matrix product.

    Coordinates are centred at the mean of ``a`` first, which keeps the rounding of
    ``|p|^2 + |g|^2 - 2 p.g`` far below the recheck margin for map-sized elements.

    Args:
        a: (B, N, D) points; b: (B, M, D) points.

    Returns:
        (B,) float64 Chamfer distances.
    """
    a = a.double()
    b = b.double()
    centre = a.mean(1, keepdim=True)
    a = a - centre
    b = b - centre
    ones_a = torch.ones_like(a[..., :1])
    ones_b = torch.ones_like(b[..., :1])
    fa = torch.cat([a, _sq_norm(a), ones_a], -1)
    fb = torch.cat([-2.0 * b, ones_b, _sq_norm(b)], -1)
    d2 = torch.bmm(fa, fb.transpose(1, 2))
    row = d2.amin(2).clamp_min(0.0).sqrt().mean(1)
    col = d2.amin(1).clamp_min(0.0).sqrt().mean(1)
    return (row + col) / 2


def chamfer_batch_bounded(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Chamfer distance of B pairs from a float32 batched product, with a rigorous interval.

    Coordinates are centred at the mean of ``a`` (float64), rounded to float32, and
    ``d2 = |p|^2 + |g|^2 - 2 p.g`` is one batched product of 5-vectors. With
    ``r = max|p| + max|g|`` (centred), every float32 entry is within
    ``e = GAMMA_D2 * r^2`` of the exact squared distance of the rounded points, hence every
    row/column minimum too; the rounding of the points moves distances by at most
    ``2 u r``. The true Chamfer distance lies in ``[lo, hi]`` computed from ``min -+ e``.

    Args:
        a: (B, N, D) points; b: (B, M, D) points.

    Returns:
        ``(cd, lo, hi)``, each (B,) float64.
    """
    a = a.double()
    b = b.double()
    centre = a.mean(1, keepdim=True)
    a = a - centre
    b = b - centre
    radius = _sq_norm(a)[..., 0].amax(1).sqrt() + _sq_norm(b)[..., 0].amax(1).sqrt()
    a32, b32 = a.float(), b.float()
    fa = torch.cat([a32, _sq_norm(a32), torch.ones_like(a32[..., :1])], -1)
    fb = torch.cat([-2.0 * b32, torch.ones_like(b32[..., :1]), _sq_norm(b32)], -1)
    d2 = torch.bmm(fa, fb.transpose(1, 2))
    e = (GAMMA_D2 * radius * radius)[:, None]

    def mean_dist(m: torch.Tensor) -> torch.Tensor:  # (3, B): value, lower, upper
        m = m.double()
        return torch.stack([m, m - e, m + e]).clamp_min_(0.0).sqrt_().mean(-1)

    cd, lo, hi = (mean_dist(d2.amin(2)) + mean_dist(d2.amin(1))) / 2
    slack = 2.0 * U32 * radius
    return cd, lo - slack, hi + slack


def chamfer_batch_exact(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Chamfer distance of B pairs from explicit point differences (float64, slower).

    Args:
        a: (B, N, D) points; b: (B, M, D) points.

    Returns:
        (B,) float64 Chamfer distances.
    """
    d = torch.cdist(a.double(), b.double(), compute_mode="donot_use_mm_for_euclid_dist")
    return (d.amin(2).mean(1) + d.amin(1).mean(1)) / 2


def pair_chamfer(
    pred_pts: NDArrayFloat,
    gt_pts: NDArrayFloat,
    pi: NDArrayInt,
    gj: NDArrayInt,
    max_dist: float,
    thresholds: tuple[float, ...] = (),
    chunk: int = 128,
) -> tuple[NDArrayInt, NDArrayInt, NDArrayFloat]:
    """Chamfer distances of candidate pairs, dropping pairs that cannot be within ``max_dist``.

    Args:
        pred_pts: (P, N, D) resampled predictions.
        gt_pts: (G, N, D) resampled ground truth.
        pi: (K,) prediction index of each candidate pair.
        gj: (K,) ground-truth index of each candidate pair.
        max_dist: the largest threshold (metres); pairs provably farther are dropped.
        thresholds: decision thresholds; a pair whose float32 interval contains one is
            recomputed from explicit differences in float64.
        chunk: pairs per batched product.

    Returns:
        ``(pi, gj, cd)`` of the kept pairs; ``cd`` (K',) float64.
    """
    pi = np.asarray(pi, dtype=np.int64)
    gj = np.asarray(gj, dtype=np.int64)
    if len(pi) == 0:
        return pi, gj, np.zeros(0)
    limit = max_dist + PRUNE_MARGIN_M
    pred_cm = np.ascontiguousarray(pred_pts.transpose(0, 2, 1))
    gt_cm = np.ascontiguousarray(gt_pts.transpose(0, 2, 1))
    p_lo, p_hi = pred_cm.min(-1), pred_cm.max(-1)
    g_lo, g_hi = gt_cm.min(-1), gt_cm.max(-1)
    keep = box_gap(p_lo[pi], p_hi[pi], g_lo[gj], g_hi[gj]) <= limit
    pi, gj = pi[keep], gj[keep]
    pred_t = torch.from_numpy(np.ascontiguousarray(pred_pts, dtype=np.float64))
    gt_t = torch.from_numpy(np.ascontiguousarray(gt_pts, dtype=np.float64))
    # Coordinate-major float32 copies for the point-to-box bound (rounding: LB_MARGIN_M).
    pred_cm = torch.from_numpy(pred_cm.astype(np.float32))
    gt_cm = torch.from_numpy(gt_cm.astype(np.float32))
    plo_t, phi_t = torch.from_numpy(p_lo.astype(np.float32)), torch.from_numpy(p_hi.astype(np.float32))
    glo_t, ghi_t = torch.from_numpy(g_lo.astype(np.float32)), torch.from_numpy(g_hi.astype(np.float32))
    n = len(pi)
    out_cd = np.full(n, np.inf)
    out_lo = np.full(n, np.inf)
    out_hi = np.full(n, np.inf)
    big = 8 * chunk
    with torch.no_grad():
        for s in range(0, n, big):
            ip = torch.from_numpy(pi[s : s + big])
            ig = torch.from_numpy(gj[s : s + big])
            lb = chamfer_lower_bound(pred_cm[ip], gt_cm[ig], plo_t[ip], phi_t[ip], glo_t[ig], ghi_t[ig])
            live = torch.nonzero(lb <= limit + LB_MARGIN_M).flatten()
            if len(live) == 0:
                continue
            ip, ig = ip[live], ig[live]
            parts = [
                chamfer_batch_bounded(pred_t[ip[c : c + chunk]], gt_t[ig[c : c + chunk]])
                for c in range(0, len(ip), chunk)
            ]
            idx = s + live.numpy()
            out_cd[idx] = torch.cat([p[0] for p in parts]).numpy()
            out_lo[idx] = torch.cat([p[1] for p in parts]).numpy()
            out_hi[idx] = torch.cat([p[2] for p in parts]).numpy()
        recheck = _undecided(pi, out_lo, out_hi, tuple(thresholds) + (limit,), limit)
        if recheck.any():
            where = np.flatnonzero(recheck)
            for c in range(0, len(where), chunk):
                sel = where[c : c + chunk]
                ip, ig = torch.from_numpy(pi[sel]), torch.from_numpy(gj[sel])
                out_cd[sel] = chamfer_batch_exact(pred_t[ip], gt_t[ig]).numpy()
    kept = out_cd <= limit
    return pi[kept], gj[kept], out_cd[kept]


def _undecided(
    pi: NDArrayInt, lo: NDArrayFloat, hi: NDArrayFloat, thresholds: tuple[float, ...], limit: float
) -> NDArray[np.bool_]:
    """Pairs whose interval ``[lo, hi]`` leaves a decision open: it contains a threshold,
    or it overlaps the interval of another pair of the same prediction (which of the
    two is closer could then differ from the exact order). Pairs above ``limit`` never
    matter."""
    live = lo <= limit
    undecided = np.zeros(len(pi), dtype=bool)
    for t in thresholds:
        undecided |= live & (lo <= t) & (hi >= t)
    idx = np.flatnonzero(live)
    if len(idx) > 1:
        order = idx[np.lexsort((lo[idx], pi[idx]))]
        grp = pi[order]
        lo_s, hi_s = lo[order], hi[order]
        # running max of hi within each prediction's group (groups are contiguous)
        start = np.flatnonzero(np.r_[True, grp[1:] != grp[:-1]])
        group_of = np.repeat(np.arange(len(start)), np.diff(np.r_[start, len(grp)]))
        shifted = np.minimum(hi_s, 1e3) + group_of * 2e3
        run_max = np.maximum.accumulate(shifted) - group_of * 2e3
        same_prev = np.r_[False, grp[1:] == grp[:-1]]
        overlaps_prev = same_prev & (lo_s <= np.r_[-np.inf, run_max[:-1]] + 1e-6)
        same_next = np.r_[grp[1:] == grp[:-1], False]
        overlaps_next = same_next & (hi_s + 1e-6 >= np.r_[lo_s[1:], np.inf])
        undecided[order[overlaps_prev | overlaps_next]] = True
    return undecided
