"""Chamfer distance between resampled map elements, batched over candidate pairs.

Chamfer distance as in MapTR: ``(mean_p min_g |p - g| + mean_g min_p |p - g|) / 2``.
Only pairs that can matter are computed exactly: a pair whose bounding boxes are farther
apart than the largest threshold, or whose lower bound from the boxes of consecutive point
chunks (coarse chunks first, then fine ones) exceeds it, has a Chamfer distance above every
threshold and is dropped; this never changes a match (see :mod:`m3tr.evaluation.ap`). The
remaining pairs are computed with one float32 batched matrix product per few dozen pairs,
on coordinates centred at the middle of the evaluated points, together with a rigorous
error interval (:func:`chamfer_batch_bounded`). A pair whose interval leaves a decision
open (it contains a threshold, or overlaps the interval of another candidate of the same
prediction) is recomputed in float64 from explicit point differences (the formula of
``scipy.spatial.distance.cdist``), so every decision is that of exact arithmetic on the
resampled points. Ego-frame coordinates (tens of metres) keep the float32 intervals far
narrower than the gaps between thresholds; far larger coordinates only send more pairs to
the float64 recheck.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import torch
from numpy.typing import NDArray

NDArrayFloat = NDArray[np.floating]
NDArrayInt = NDArray[np.integer]

#: Pruning margin on lower bounds (metres); far above float64 rounding of the bounds.
PRUNE_MARGIN_M = 1e-9
#: Relative allowance for the float32 rounding of the chunk-box lower bounds (far above
#: the few ulps of their arithmetic; the box corners themselves are rounded outwards).
BOUND_RTOL = 1e-5
#: Points per chunk box of the successive chunk-box lower bounds (coarse first).
CHUNK_POINTS = (20, 10)
#: Pairs per batched float32 product (keeps the (B, N, M) product in cache).
PAIRS_PER_PRODUCT = 32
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


def chunk_boxes(cm: torch.Tensor, chunk_points: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Bounding boxes of consecutive chunks of each element's points, in float32.

    The float32 corners are rounded outwards (one ulp), so each box contains its points.

    Args:
        cm: (E, D, N) float64 points, coordinate-major.
        chunk_points: points per chunk (the last chunk may be shorter).

    Returns:
        ``(lo, hi, weight)``: (E, D, C) float32 box corners and (C,) float32 share of the
        element's points in each chunk.
    """
    e, d, n = cm.shape
    starts = list(range(0, n, chunk_points))
    if n % chunk_points == 0:
        view = cm.view(e, d, n // chunk_points, chunk_points)
        lo, hi = view.amin(-1), view.amax(-1)
    else:
        lo = torch.stack([cm[:, :, s : s + chunk_points].amin(-1) for s in starts], -1)
        hi = torch.stack([cm[:, :, s : s + chunk_points].amax(-1) for s in starts], -1)
    lo = torch.nextafter(lo.float(), torch.tensor(-np.inf, dtype=torch.float32))
    hi = torch.nextafter(hi.float(), torch.tensor(np.inf, dtype=torch.float32))
    weight = torch.tensor(np.diff(np.r_[starts, n]) / n, dtype=torch.float32)
    return lo, hi, weight


def merge_chunk_boxes(
    lo: torch.Tensor, hi: torch.Tensor, weight: torch.Tensor, factor: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Boxes of ``factor`` consecutive chunks merged (the chunk count must be a multiple)."""
    e, d, c = lo.shape
    return (
        lo.view(e, d, c // factor, factor).amin(-1),
        hi.view(e, d, c // factor, factor).amax(-1),
        weight.view(c // factor, factor).sum(-1),
    )


@numba.njit(nogil=True, cache=True)
def chunk_bound_keep(a_lo, a_hi, a_w, b_lo, b_hi, b_w, pi, gj, limit):  # pragma: no cover - compiled
    """Pairs whose chunk-box lower bound of the Chamfer distance is within ``limit``.

    A point in chunk box ``A_i`` is at least ``min_j dist(A_i, B_j)`` from every point of
    ``b`` (each lies in one of the ``B_j``), so the chunk-weighted mean of these box gaps
    bounds ``mean_p min_g |p - g|`` from below, and symmetrically. The float32 corners are
    widened to float64 before subtracting (their differences are exact there), so the
    bound is rigorous up to the float64 rounding of a few sums.

    Args:
        a_lo, a_hi: (P, D, Ca) float32 chunk boxes of the predictions; a_w: (Ca,) chunk
            weights (:func:`chunk_boxes`); b_lo, b_hi, b_w: the same for the ground truth.
        pi, gj: (K,) prediction and ground-truth index of each pair.
        limit: the largest distance that matters.

    Returns:
        (K,) bool, True where the bound does not exceed ``limit``.
    """
    n_pairs = len(pi)
    dim = a_lo.shape[1]
    ca = a_lo.shape[2]
    cb = b_lo.shape[2]
    keep = np.empty(n_pairs, dtype=np.bool_)
    col_best = np.empty(cb)
    for k in range(n_pairs):
        p = pi[k]
        g = gj[k]
        for jb in range(cb):
            col_best[jb] = np.inf
        row = 0.0
        for ia in range(ca):
            best = np.inf
            for jb in range(cb):
                sq = 0.0
                for d in range(dim):
                    gap = max(
                        np.float64(a_lo[p, d, ia]) - np.float64(b_hi[g, d, jb]),
                        np.float64(b_lo[g, d, jb]) - np.float64(a_hi[p, d, ia]),
                        0.0,
                    )
                    sq += gap * gap
                best = min(best, sq)
                col_best[jb] = min(col_best[jb], sq)
            row += a_w[ia] * math.sqrt(best)
        col = 0.0
        for jb in range(cb):
            col += b_w[jb] * math.sqrt(col_best[jb])
        keep[k] = (row + col) / 2 <= limit
    return keep


def _float32_features(c: torch.Tensor, side: str) -> tuple[torch.Tensor, NDArrayFloat]:
    """Product features of centred, float32-rounded points (see :func:`chamfer_batch_bounded`).

    Args:
        c: (E, D, N) float64 points, coordinate-major, centred at the common origin of
            both sides.
        side: ``"a"`` (rows ``p, |p|^2, 1``) or ``"b"`` (rows ``-2 g, 1, |g|^2``).

    Returns:
        ``(features (E, D + 2, N) float32, radius (E,) float64)``: for an ``a`` and a
        ``b`` element, ``features_a^T features_b`` is their (N, M) squared-distance matrix;
        ``radius`` bounds each element's largest distance from the origin (from the
        float32 norms, enlarged far beyond their rounding).
    """
    e, dim, n = c.shape
    out = torch.empty(e, dim + 2, n)
    pts = out[:, :dim]
    pts.copy_(c)
    sq = out[:, dim + 1] if side == "b" else out[:, dim]
    torch.mul(pts[:, 0], pts[:, 0], out=sq)
    for d in range(1, dim):
        sq.addcmul_(pts[:, d], pts[:, d])
    out[:, dim if side == "b" else dim + 1] = 1.0
    radius = sq.amax(-1).double().sqrt().numpy() * (1 + 2.0**-20) if n else np.zeros(e)
    if side == "b":
        pts.mul_(-2.0)
    return out, radius


@numba.njit(nogil=True, cache=True)
def _interval_kernel(row_min, col_min, e, slack):  # pragma: no cover - compiled
    """Chamfer value and rigorous interval of K pairs from their float32 squared minima.

    ``row_min`` (K, N) and ``col_min`` (K, M) hold each pair's row/column minima of the
    float32 squared distances, every one within ``e[k]`` of the exact value; ``slack[k]``
    bounds the effect of rounding the points to float32. Returns ``(cd, lo, hi)``.
    """
    k_pairs, n = row_min.shape
    m = col_min.shape[1]
    cd = np.empty(k_pairs)
    lo = np.empty(k_pairs)
    hi = np.empty(k_pairs)
    for k in range(k_pairs):
        err = e[k]
        terms = np.zeros(3)
        for src, count in ((row_min, n), (col_min, m)):
            value = 0.0
            lower = 0.0
            upper = 0.0
            for i in range(count):
                x = np.float64(src[k, i])
                value += math.sqrt(max(x, 0.0))
                lower += math.sqrt(max(x - err, 0.0))
                upper += math.sqrt(max(x + err, 0.0))
            terms[0] += value / count
            terms[1] += lower / count
            terms[2] += upper / count
        cd[k] = terms[0] / 2
        lo[k] = terms[1] / 2 - slack[k]
        hi[k] = terms[2] / 2 + slack[k]
    return cd, lo, hi


def pair_chamfer(
    pred_pts: NDArrayFloat,
    gt_pts: NDArrayFloat,
    pi: NDArrayInt,
    gj: NDArrayInt,
    max_dist: float,
    thresholds: tuple[float, ...] = (),
    chunk: int = PAIRS_PER_PRODUCT,
) -> tuple[NDArrayInt, NDArrayInt, NDArrayFloat]:
    """Chamfer distances of candidate pairs, dropping pairs that cannot be within ``max_dist``.

    Pruning, cheapest first: bounding-box gap, then the chunk-box lower bound
    (:func:`chunk_bound_keep`) with coarse and then fine chunks. The survivors get the
    float32 product of :func:`chamfer_batch_bounded` (coordinates centred at the middle of
    all given points, features computed once per element), and the pairs whose interval
    leaves a decision open are recomputed from explicit differences in float64.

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
    # Coordinate-major copies (free for the output of resample_ragged).
    pred_cm = np.ascontiguousarray(np.asarray(pred_pts, dtype=np.float64).transpose(0, 2, 1))
    gt_cm = np.ascontiguousarray(np.asarray(gt_pts, dtype=np.float64).transpose(0, 2, 1))
    limit = max_dist + PRUNE_MARGIN_M
    bound_limit = max_dist * (1 + BOUND_RTOL) + PRUNE_MARGIN_M
    p_lo, p_hi = pred_cm.min(2), pred_cm.max(2)
    g_lo, g_hi = gt_cm.min(2), gt_cm.max(2)
    keep = box_gap(p_lo[pi], p_hi[pi], g_lo[gj], g_hi[gj]) <= limit
    pi, gj = pi[keep], gj[keep]
    if len(pi) == 0:
        return pi, gj, np.zeros(0)
    centre = (np.minimum(p_lo.min(0), g_lo.min(0)) + np.maximum(p_hi.max(0), g_hi.max(0))) / 2
    pred_c = torch.from_numpy(pred_cm - centre[None, :, None])
    gt_c = torch.from_numpy(gt_cm - centre[None, :, None])
    with torch.no_grad():
        fine = min(CHUNK_POINTS)
        fine_p, fine_g = chunk_boxes(pred_c, fine), chunk_boxes(gt_c, fine)
        for chunk_points in CHUNK_POINTS:
            if len(pi) == 0:
                break
            factor = chunk_points // fine
            mergeable = chunk_points % fine == 0 and all(f[0].shape[2] % factor == 0 for f in (fine_p, fine_g))
            if mergeable:
                plo, phi, pw = merge_chunk_boxes(*fine_p, factor)
                glo, ghi, gw = merge_chunk_boxes(*fine_g, factor)
            else:
                plo, phi, pw = chunk_boxes(pred_c, chunk_points)
                glo, ghi, gw = chunk_boxes(gt_c, chunk_points)
            keep = chunk_bound_keep(
                plo.numpy(), phi.numpy(), pw.numpy().astype(np.float64),
                glo.numpy(), ghi.numpy(), gw.numpy().astype(np.float64),
                pi, gj, bound_limit,
            )
            pi, gj = pi[keep], gj[keep]
        n = len(pi)
        if n == 0:
            return pi, gj, np.zeros(0)
        fa, p_rad = _float32_features(pred_c, "a")
        fb, g_rad = _float32_features(gt_c, "b")
        n_pts, m_pts = pred_cm.shape[2], gt_cm.shape[2]
        row_min = torch.empty(n, n_pts)
        col_min = torch.empty(n, m_pts)
        ip_all, ig_all = torch.from_numpy(pi), torch.from_numpy(gj)
        a_buf = torch.empty(chunk, fa.shape[1], n_pts)
        b_buf = torch.empty(chunk, fb.shape[1], m_pts)
        d2 = torch.empty(chunk, n_pts, m_pts)
        for s in range(0, n, chunk):
            b = min(chunk, n - s)
            torch.index_select(fa, 0, ip_all[s : s + b], out=a_buf[:b])
            torch.index_select(fb, 0, ig_all[s : s + b], out=b_buf[:b])
            torch.bmm(a_buf[:b].transpose(1, 2), b_buf[:b], out=d2[:b])
            torch.amin(d2[:b], 2, out=row_min[s : s + b])
            torch.amin(d2[:b], 1, out=col_min[s : s + b])
    radius = p_rad[pi] + g_rad[gj]
    out_cd, out_lo, out_hi = _interval_kernel(
        row_min.numpy(), col_min.numpy(), GAMMA_D2 * radius * radius, 2.0 * U32 * radius
    )
    recheck = _undecided(pi, out_lo, out_hi, tuple(thresholds) + (limit,), limit)
    if recheck.any():
        pred_t = torch.from_numpy(pred_cm).transpose(1, 2)
        gt_t = torch.from_numpy(gt_cm).transpose(1, 2)
        where = np.flatnonzero(recheck)
        with torch.no_grad():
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
