"""Merging the per-sample local maps of a log into one map in the city frame.

Every sample of a log sees the map through its ego patch (a rectangle in the city frame),
so the same element reaches the merge as several pieces: clipped differently at the patch
edges, shifted by the model's errors, with different scores. The rule (per class and per
source, ``prior`` and ``predicted`` never merged with each other):

1. **Order.** Pieces are visited sample by sample in time order, within a sample by
   descending score (ties: table order), as a vehicle would extend its map; predicted
   pieces below ``score_threshold`` are left out. (Visiting all pieces by score instead
   made the result depend on the scores where elements share long stretches, such as
   centerline paths before a fork: the same pieces with other scores merged differently.)
2. **Same element.** A piece joins the existing cluster of its class and source that is
   closest to it and has no member from the piece's sample (the elements of one sample are
   distinct elements), if, *where both were seen* - the piece clipped to the cluster's
   seen region (the union of its members' patches) and the cluster's fused geometry
   clipped to the piece's patch:

   (a) both parts are at least ``min_overlap_m`` long;
   (b) leaving out the points of either part that lie beyond an end of the other (a piece
       the model cut short, an element that goes on out of the other's view), every point
       lies within ``max_gap_m`` of the other part - so a centerline path that turns off a
       straight one, with a long common stretch, stays its own element - and the points
       left cover at least ``min_overlap_m`` on both sides;
   (c) the Chamfer distance of those points (the mean of the two directed mean
       point-to-curve distances, 2D, points every ``step_m``) is at most ``chamfer_m``.

   Otherwise it starts a cluster. Comparing only the commonly seen part is what lets a
   60 m piece join a 200 m element it is part of.
3. **Fused geometry** (recomputed when a member joins), score-weighted:

   * *polylines*: the cluster's fused geometry so far is the anchor (its first member for
     a new cluster), extended by straight lines along its end directions far enough to
     reach every member; every member's points (every ``step_m``) are located by arc
     length on the extended anchor and averaged per ``step_m`` bin with their member's
     score as weight; the bins, in order, are the fused polyline. This aligns point order
     and direction, lets the fused element reach as far as any member does, and makes
     the geometry depend on the scores only through the weights.
   * *rings* (crossings, closed boundaries): the members that are closed and whose
     perimeter is at least :data:`RING_COMPLETE_FRACTION` of the largest (views that saw
     the whole ring) are resampled to the same number of points, each rotated and, if
     needed, reversed to best match the anchor (the first of them), and averaged point-wise
     with their scores as weights. Members cut by their patch only vote.

4. **Chains** (per class and source, open elements only): a cluster ends where the model's
   pieces stop agreeing (a junction it sees poorly, two pieces of one sample), so one
   element of the map reaches the merge as several clusters that follow each other. They
   are chained where one follows the other:

   (a) *continues*: the end of ``x`` and the start of ``y`` lie within ``max_gap_m`` of the
       other, each brings a part of its own (``min_overlap_m``), their directions at the
       end of ``x`` differ by at most ``chain_angle_deg``, and the stretch where they run
       side by side is one (Chamfer distance at most ``chain_chamfer_m``, by rule 2's (b)
       and (c)), or, where they barely overlap, ``y`` starts at most ``chain_chamfer_m``
       off the line of ``x``. The chain blends the common stretch linearly from ``x`` into
       ``y``.
   (b) *branches* (centerlines): ``y`` starts within ``chain_chamfer_m`` of ``x`` before its
       end, in its direction, runs beside it (within ``max_gap_m``, Chamfer distance at
       most ``chain_chamfer_m``) and parts from it. The chain follows ``x`` to where the
       two run closest on the common stretch (the last such point: the fork, where two
       paths coincide up to it) and ``y`` from there; ``y``'s stretch before it is left
       to ``x``.
   (c) *joins* (centerlines): ``x`` ends on ``y``, the reverse of (b).

   Centerlines become the root-to-leaf paths of this successor graph, every cluster cut
   where a path leaves or enters it, enumerated as a sample's centerline paths are
   (:func:`m3tr.datasets.instances.enumerate_paths`, at most ``chain_max_paths``): on
   exact pieces (the dropped prior elements) these are the benchmark's centerline paths
   of the log's lane graph within the union of its patches. Dividers and boundaries have
   no direction: either end may continue into either end, and a link is used only where
   it is the one link of both ends it joins (at a fork nothing is chained).
5. **Attributes.** ``n_samples``: the samples that have a member; ``n_members``; ``score``:
   1 for prior elements; for predicted ones the sum, over the samples that saw the
   element (a member, or a patch holding at least ``min(min_seen_m, half its length)`` of
   it), of the best member score in that sample (0 where a sample saw it and predicted
   nothing), divided by the number of those samples plus ``score_samples``. So an element
   predicted once among ten samples that saw it scores low, and one predicted with score
   s by each of the n samples that saw it scores s n / (n + ``score_samples``): an element
   seen by many samples gains confidence over one seen by few.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Annotated, Literal

import numpy as np
import shapely
from numpy.typing import NDArray

from m3tr.config import Checked, Range
from m3tr.constants import MapClass
from m3tr.datasets.instances import enumerate_paths
from m3tr.geometry import polyline_length, resample_polyline

log = logging.getLogger(__name__)

NDArrayFloat = NDArray[np.float64]

#: A closed member shapes a ring's geometry when its perimeter is at least this share of the largest.
RING_COMPLETE_FRACTION = 0.8
#: Arc lengths closer than this to an end of an element are its end (where chained paths leave or enter it).
SNAP_M = 1e-6
#: Distances within this of the least one are as close (where a chained path switches at a fork).
SNAP_CLOSE_M = 0.01
#: Patches are grown by this much when clipping to them (points on the patch edge stay inside).
EDGE_M = 1e-3


@dataclass(frozen=True)
class MergeConfig(Checked):
    """Parameters of the merge (``complete.merge`` in ``params.yaml``).

    Attributes:
        chamfer_m: two pieces within this Chamfer distance on their common part are one element...
        max_gap_m: ... if no point of either common part (beside the other) is farther than
            this from it: about a lane width (a branch that leaves an element, e.g. a turning
            centerline path, is another element).
        min_overlap_m: the common part must be at least this long on both sides.
        step_m: point spacing of the overlap test and bin width of the fused polylines.
        score_threshold: predicted per-sample elements below this score are not merged.
        min_seen_m: a sample saw an element when its patch holds this much of it (or half of it).
        chain_chamfer_m: one element continues another, or branches off it, where they run
            side by side within this Chamfer distance (rule 4): about half a lane width, so
            a stretch is nearer its own lane than the next one.
        chain_angle_deg: ... and their directions there differ by at most this.
        chain_max_paths: at most this many chained centerline paths per class and source.
        score_samples: the score's count of samples that saw an element is increased by
            this (rule 5): confidence grows with the number of samples that saw it.
    """

    chamfer_m: Annotated[float, Range(gt=0.0)] = 1.0
    max_gap_m: Annotated[float, Range(gt=0.0)] = 3.0
    min_overlap_m: Annotated[float, Range(gt=0.0)] = 1.0
    step_m: Annotated[float, Range(gt=0.0)] = 1.0
    score_threshold: Annotated[float, Range(ge=0.0, le=1.0)] = 0.1
    min_seen_m: Annotated[float, Range(gt=0.0)] = 5.0
    chain_chamfer_m: Annotated[float, Range(gt=0.0)] = 1.5
    chain_angle_deg: Annotated[float, Range(ge=0.0, le=90.0)] = 30.0
    chain_max_paths: Annotated[int, Range(ge=1)] = 64
    score_samples: Annotated[float, Range(ge=0.0)] = 2.0


@dataclass
class Piece:
    """One per-sample element in the city frame.

    Attributes:
        cls: class name. source: ``prior`` or ``predicted``. score: in [0, 1].
        points: (N, 3) city-frame metres (closed: first point not repeated).
        closed: a ring / polygon. sample: index of its sample (into the patches).
        lanelet_ids: the map lanelets it came from (prior elements).
    """

    cls: str
    source: str
    score: float
    points: NDArrayFloat
    closed: bool
    sample: int
    lanelet_ids: tuple[int, ...] = ()


@dataclass
class MergedElement:
    """One element of the merged map (city frame)."""

    cls: str
    source: str
    score: float
    points: NDArrayFloat
    closed: bool
    n_samples: int
    n_members: int
    lanelet_ids: tuple[int, ...] = ()


def _geom(points: NDArrayFloat, closed: bool):
    xy = np.asarray(points, dtype=np.float64)[:, :2]
    if closed and len(xy) >= 3:
        return shapely.LinearRing(xy)
    return shapely.LineString(xy if len(xy) >= 2 else np.vstack([xy, xy]))


def _directed(src, dst, step_m: float) -> tuple[NDArrayFloat, NDArray[np.bool_]]:
    """Distances of ``src``'s points (every ``step_m``) to the curve ``dst``, and which of
    them lie beyond an end of ``dst`` (their nearest point on it is an end point)."""
    pts = shapely.points(shapely.get_coordinates(shapely.segmentize(src, step_m)))
    dist = shapely.distance(pts, dst)
    ends = shapely.boundary(dst)
    if ends.is_empty:  # a ring has no end
        return dist, np.zeros(len(dist), dtype=bool)
    nearest = shapely.get_coordinates(shapely.shortest_line(pts, dst)).reshape(-1, 2, 2)[:, 1]
    beyond = shapely.distance(shapely.points(nearest), ends) < 1e-6
    return dist, beyond & (dist > 1e-6)


def _compare(a, b, cfg: MergeConfig) -> float | None:
    """Chamfer distance of two (multi)line geometries where they run side by side, ``None``
    where they are not one element (rules (b) and (c) of the module docstring)."""
    ab, ab_beyond = _directed(a, b, cfg.step_m)
    ba, ba_beyond = _directed(b, a, cfg.step_m)
    if (~ab_beyond).sum() * cfg.step_m < cfg.min_overlap_m or (~ba_beyond).sum() * cfg.step_m < cfg.min_overlap_m:
        return None
    ab, ba = ab[~ab_beyond], ba[~ba_beyond]
    if max(ab.max(), ba.max()) > cfg.max_gap_m:
        return None
    return 0.5 * (float(ab.mean()) + float(ba.mean()))


@dataclass
class _Cluster:
    members: list[Piece]
    samples: set[int]
    seen: object
    geometry: NDArrayFloat
    closed: bool
    line: object = field(init=False)
    bbox: NDArrayFloat = field(init=False)

    def __post_init__(self) -> None:
        self.refresh_shape()

    def refresh_shape(self) -> None:
        self.line = _geom(self.geometry, self.closed)
        self.bbox = np.asarray(shapely.bounds(self.line))


def _fuse_polyline(members: list[Piece], step_m: float, anchor: NDArrayFloat) -> NDArrayFloat:
    """Score-weighted mean of the members per ``step_m`` bin of arc length along ``anchor``
    (extended straight beyond its ends far enough to reach every member)."""
    if len(anchor) < 2 or polyline_length(anchor) == 0:
        return anchor.copy()
    pts, w = [], []
    for m in members:
        n = max(2, int(np.ceil(polyline_length(m.points) / step_m)) + 1)
        pts.append(resample_polyline(m.points, n))
        w.append(np.full(n, max(m.score, 1e-6)))
    pts, w = np.concatenate(pts), np.concatenate(w)
    a = anchor[:, :2]
    reach = float(np.linalg.norm(pts[:, None, :2] - a[[0, -1]][None], axis=2).max()) + step_m
    d0, d1 = a[0] - a[1], a[-1] - a[-2]
    d0, d1 = d0 / (np.linalg.norm(d0) or 1.0), d1 / (np.linalg.norm(d1) or 1.0)
    ext = shapely.LineString(np.vstack([a[0] + reach * d0, a, a[-1] + reach * d1]))
    s = shapely.line_locate_point(ext, shapely.points(pts[:, :2]))
    bins, inverse = np.unique(np.floor(s / step_m).astype(np.int64), return_inverse=True)
    sums = np.zeros((len(bins), pts.shape[1]))
    np.add.at(sums, inverse, w[:, None] * pts)
    weights = np.bincount(inverse, weights=w, minlength=len(bins))
    return sums / weights[:, None]  # bins are sorted: the fused points follow the anchor


def _fuse_ring(members: list[Piece], step_m: float) -> NDArrayFloat:
    rings = [m for m in members if m.closed and len(m.points) >= 3]
    perimeter = {id(m): polyline_length(m.points, closed=True) for m in rings}
    largest = max(perimeter.values())
    full = [m for m in rings if perimeter[id(m)] >= RING_COMPLETE_FRACTION * largest]
    anchor = full[0]  # the first complete view (time order): the result depends on scores only as weights
    n = max(8, int(np.ceil(perimeter[id(anchor)] / step_m)))
    ref = resample_polyline(anchor.points, n, closed=True)
    total = np.zeros_like(ref)
    weight = 0.0
    for m in full:
        r = resample_polyline(m.points, n, closed=True)
        best = None
        for cand in (r, r[::-1]):
            # mean distance of every cyclic shift at once: (n shifts, n points)
            shifted = np.stack([np.roll(cand, -k, axis=0) for k in range(n)])
            err = np.linalg.norm(shifted[:, :, :2] - ref[None, :, :2], axis=2).mean(axis=1)
            k = int(np.argmin(err))
            if best is None or err[k] < best[0]:
                best = (float(err[k]), shifted[k])
        w = max(m.score, 1e-6)
        total += w * best[1]
        weight += w
    return total / weight


def _fuse(members: list[Piece], step_m: float, anchor: NDArrayFloat) -> tuple[NDArrayFloat, bool]:
    if any(m.closed and len(m.points) >= 3 for m in members):
        return _fuse_ring(members, step_m), True
    return _fuse_polyline(members, step_m, anchor), False


def _same(piece: Piece, pline, patch, cluster: _Cluster, cfg: MergeConfig) -> float | None:
    """Chamfer distance of a piece and a cluster on their commonly seen part (:func:`_compare`),
    ``None`` where they are not the same element."""
    a = shapely.intersection(pline, cluster.seen)
    b = shapely.intersection(cluster.line, patch)
    if a.is_empty or b.is_empty or a.length < cfg.min_overlap_m or b.length < cfg.min_overlap_m:
        return None
    return _compare(a, b, cfg)


def merge_pieces(pieces: list[Piece], patches: list, cfg: MergeConfig = MergeConfig()) -> list[MergedElement]:
    """Merge per-sample pieces into one map (the rule of the module docstring).

    Args:
        pieces: the per-sample elements in the city frame.
        patches: per sample, its ego patch as a shapely ``Polygon`` in the city frame.
        cfg: merge parameters.

    Returns:
        The merged elements, prior first, then predicted by descending score.
    """
    grown = [shapely.buffer(p, EDGE_M, join_style="mitre") for p in patches]
    keep = [p for p in pieces if p.source == "prior" or p.score >= cfg.score_threshold]
    order = sorted(range(len(keep)), key=lambda i: (keep[i].sample, -keep[i].score, i))
    clusters: dict[tuple[str, str], list[_Cluster]] = {}
    for i in order:
        piece = keep[i]
        if len(piece.points) < 2:
            continue
        pline = _geom(piece.points, piece.closed)
        patch = grown[piece.sample]
        pb = np.asarray(shapely.bounds(pline))
        best = None
        for c in clusters.setdefault((piece.cls, piece.source), []):
            if piece.sample in c.samples:  # one sample's elements are distinct elements
                continue
            if c.bbox[0] > pb[2] + cfg.chamfer_m or c.bbox[2] < pb[0] - cfg.chamfer_m or \
                    c.bbox[1] > pb[3] + cfg.chamfer_m or c.bbox[3] < pb[1] - cfg.chamfer_m:
                continue
            d = _same(piece, pline, patch, c, cfg)
            if d is not None and d <= cfg.chamfer_m and (best is None or d < best[0]):
                best = (d, c)
        if best is None:
            clusters[(piece.cls, piece.source)].append(
                _Cluster([piece], {piece.sample}, patch, piece.points.copy(), piece.closed and len(piece.points) >= 3))
            continue
        c = best[1]
        c.members.append(piece)
        c.samples.add(piece.sample)
        c.seen = shapely.union(c.seen, patch)
        c.geometry, c.closed = _fuse(c.members, cfg.step_m, c.geometry)
        c.refresh_shape()
    tree = shapely.STRtree(grown)
    out = []
    for (cls, source), group in clusters.items():
        lines = [c for c in group if not c.closed and c.line.length >= cfg.min_overlap_m]
        geoms = [c.geometry for c in lines]
        chain = _centerline_paths if cls == MapClass.CENTERLINE.value else _continued_lines
        elements = [(c.members, c.geometry, c.closed) for c in group if c.closed or c.line.length < cfg.min_overlap_m]
        for parts in chain(geoms, cfg) if geoms else []:
            members = [m for i in dict.fromkeys(i for i, *_ in parts) for m in lines[i].members]
            elements.append((members, _chained(geoms, parts, cfg.step_m), False))
        for members, points, closed in elements:
            score = 1.0 if source == "prior" else _score(members, points, closed, grown, tree, cfg)
            out.append(_merged(cls, source, members, points, closed, score))
    out.sort(key=lambda e: (e.source != "prior", -e.score))
    return out


def _score(members: list[Piece], geometry: NDArrayFloat, closed: bool, patches: list, tree, cfg: MergeConfig) -> float:
    """The score of a predicted element: its members and its geometry (rule 5)."""
    line = _geom(geometry, closed)
    need = min(cfg.min_seen_m, 0.5 * line.length)
    samples = {m.sample for m in members}
    seen = set(samples)
    for k in tree.query(line, predicate="intersects").tolist():
        if shapely.intersection(line, patches[k]).length >= need:
            seen.add(k)
    best = {s: max(m.score for m in members if m.sample == s) for s in samples}
    return float(sum(best.values()) / (len(seen) + cfg.score_samples))


def _merged(cls: str, source: str, members: list[Piece], geometry: NDArrayFloat, closed: bool, score: float) -> MergedElement:
    lanelets = tuple(sorted({i for m in members for i in m.lanelet_ids}))
    return MergedElement(cls, source, score, geometry, closed, len({m.sample for m in members}), len(members), lanelets)


@dataclass(frozen=True)
class _Link:
    """``y`` follows ``x``: a chained path leaves ``x`` at arc length ``cut_x`` and enters ``y``
    at ``cut_y``; the stretch of ``y`` before ``cut_y`` (``y`` turns off ``x``) or of ``x``
    after ``cut_x`` (``x`` joins ``y``) runs along the other one and is left to it."""

    cut_x: float
    cut_y: float
    kind: Literal["continues", "branches", "joins"] = "continues"


#: One part of a chained element: (index of the element, reversed, from, to arc length along it as oriented).
_Part = tuple[int, bool, float, float]


def _cut(points: NDArrayFloat, s0: float, s1: float) -> NDArrayFloat:
    """The part of a polyline between arc lengths ``s0`` and ``s1`` (2D arc length, as shapely's)."""
    cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1))])
    s0 = min(max(0.0, s0), float(cum[-1]))
    s1 = min(max(s0, s1), float(cum[-1]))
    inner = (cum > s0) & (cum < s1)
    s = np.concatenate([[s0], cum[inner], [s1]])
    return np.stack([np.interp(s, cum, points[:, d]) for d in range(points.shape[1])], axis=1)


def _heading(points: NDArrayFloat, s: float, step_m: float) -> NDArrayFloat:
    """Unit xy direction of a polyline around arc length ``s`` (over ``step_m`` either side)."""
    a, b = _cut(points, s - step_m, s + step_m)[[0, -1], :2]
    d = b - a
    return d / (np.linalg.norm(d) or 1.0)


def _aligned(x: NDArrayFloat, s_x: float, y: NDArrayFloat, s_y: float, cfg: MergeConfig) -> bool:
    """The directions of ``x`` at ``s_x`` and ``y`` at ``s_y`` differ by at most ``chain_angle_deg``."""
    cos = float(np.dot(_heading(x, s_x, cfg.step_m), _heading(y, s_y, cfg.step_m)))
    return cos >= np.cos(np.radians(cfg.chain_angle_deg)) - 1e-12


def _beside(x: NDArrayFloat, y: NDArrayFloat, cfg: MergeConfig) -> bool:
    """Two stretches are one: Chamfer distance at most ``chain_chamfer_m`` (:func:`_compare`)."""
    d = _compare(_geom(x, False), _geom(y, False), cfg)
    return d is not None and d <= cfg.chain_chamfer_m


def _continues(x: NDArrayFloat, y: NDArrayFloat, cfg: MergeConfig) -> _Link | None:
    """``y`` continues ``x`` where ``x`` ends: the end of ``x`` and the start of ``y`` run side by
    side (or meet across a gap), and each brings a part of its own (rule 4a)."""
    lx, ly = shapely.LineString(x[:, :2]), shapely.LineString(y[:, :2])
    end, start = shapely.Point(x[-1, :2]), shapely.Point(y[0, :2])
    if shapely.distance(end, ly) > cfg.max_gap_m or shapely.distance(start, lx) > cfg.max_gap_m:
        return None
    s_x, t_y = float(shapely.line_locate_point(lx, start)), float(shapely.line_locate_point(ly, end))
    if s_x < cfg.min_overlap_m or ly.length - t_y < cfg.min_overlap_m or not _aligned(x, lx.length, y, t_y, cfg):
        return None
    if lx.length - s_x < cfg.min_overlap_m or t_y < cfg.min_overlap_m:  # end to start, across a gap
        ahead, offset = _heading(x, lx.length, cfg.step_m), y[0, :2] - x[-1, :2]
        lateral = abs(float(ahead[0] * offset[1] - ahead[1] * offset[0]))
        return _Link(lx.length, 0.0) if lateral <= cfg.chain_chamfer_m else None
    return _Link(lx.length, 0.0) if _beside(_cut(x, s_x, lx.length), _cut(y, 0.0, t_y), cfg) else None


def _branches(x: NDArrayFloat, y: NDArrayFloat, cfg: MergeConfig) -> _Link | None:
    """``y`` branches off ``x``: it starts on ``x`` (before its end), runs along it in its
    direction and parts from it (rule 4b). The path switches from ``x`` to ``y`` where the
    two run closest on their common stretch (the last such point: the fork, where they
    coincide up to it)."""
    lx, ly = shapely.LineString(x[:, :2]), shapely.LineString(y[:, :2])
    start = shapely.Point(y[0, :2])
    s_x = float(shapely.line_locate_point(lx, start))
    if shapely.distance(start, lx) > cfg.chain_chamfer_m or s_x < cfg.min_overlap_m or not _aligned(x, s_x, y, 0.0, cfg):
        return None
    n = max(2, int(np.ceil(ly.length / cfg.step_m)) + 1)
    along = np.linspace(0.0, ly.length, n)
    dist = shapely.distance(shapely.line_interpolate_point(ly, along), lx)
    off = dist > cfg.max_gap_m
    if not off.any():  # y stays beside x: it does not part from it
        return None
    common = int(np.argmax(off))  # y's points before this one run beside x
    parts = float(along[common - 1]) if common else 0.0
    if ly.length - parts < cfg.min_overlap_m:
        return None
    if parts >= cfg.min_overlap_m:
        e_x = float(shapely.line_locate_point(lx, shapely.line_interpolate_point(ly, parts)))
        if e_x - s_x >= cfg.min_overlap_m and not _beside(_cut(x, s_x, e_x), _cut(y, 0.0, parts), cfg):
            return None
    close = dist[:max(common, 1)]
    k = int(np.flatnonzero(close <= close.min() + SNAP_CLOSE_M)[-1])  # where they run closest, the last such point
    t_y = float(along[k])
    return _Link(float(shapely.line_locate_point(lx, shapely.line_interpolate_point(ly, t_y))), t_y, "branches")


def _centerline_link(x: NDArrayFloat, y: NDArrayFloat, cfg: MergeConfig) -> _Link | None:
    """``y`` follows ``x`` in the successor graph of centerline paths (rule 4a, b or c), and where."""
    link = _continues(x, y, cfg) or _branches(x, y, cfg)  # y continues x, or turns off it
    if link is not None:
        return link
    joins = _branches(y[::-1], x[::-1], cfg)  # x joins y: reversed, x turns off y
    if joins is None:
        return None
    return _Link(polyline_length(x[:, :2]) - joins.cut_y, polyline_length(y[:, :2]) - joins.cut_x, "joins")


def _join(x: NDArrayFloat, y: NDArrayFloat, step_m: float) -> NDArrayFloat:
    """``x`` continued by ``y``: ``x`` up to where ``y`` starts, their common stretch blended
    linearly from ``x`` into ``y``, then ``y`` beyond the end of ``x``."""
    lx, ly = shapely.LineString(x[:, :2]), shapely.LineString(y[:, :2])
    s_x = float(shapely.line_locate_point(lx, shapely.Point(y[0, :2])))
    t_y = float(shapely.line_locate_point(ly, shapely.Point(x[-1, :2])))
    n = max(2, int(np.ceil(max(lx.length - s_x, t_y) / step_m)) + 1)
    w = np.linspace(0.0, 1.0, n)[:, None]
    common = (1.0 - w) * resample_polyline(_cut(x, s_x, lx.length), n) + w * resample_polyline(_cut(y, 0.0, t_y), n)
    return np.vstack([_cut(x, 0.0, s_x)[:-1], common, _cut(y, t_y, ly.length)[1:]])


def _snap(s: float, length: float) -> float:
    """An arc length within ``SNAP_M`` of an end is that end."""
    return 0.0 if s < SNAP_M else length if s > length - SNAP_M else s


def _centerline_paths(lines: list[NDArrayFloat], cfg: MergeConfig) -> list[list[_Part]]:
    """Centerline elements chained into the root-to-leaf paths of their successor graph.

    Every element is cut where a path leaves it (another one turns off it) or enters it
    (another one joins it); its stretches follow each other, and a link leads from the
    stretch a path leaves to the one it enters. The paths are enumerated as the benchmark
    enumerates a sample's centerline paths (:func:`m3tr.datasets.instances.enumerate_paths`).
    """
    lengths = [polyline_length(p[:, :2]) for p in lines]
    geoms = [_geom(p, False) for p in lines]
    tree = shapely.STRtree(geoms)
    links = []
    for i in range(len(lines)):
        for j in sorted(int(k) for k in tree.query(geoms[i], predicate="dwithin", distance=cfg.max_gap_m)):
            link = None if j == i else _centerline_link(lines[i], lines[j], cfg)
            if link is not None:
                links.append((i, _snap(link.cut_x, lengths[i]), j, _snap(link.cut_y, lengths[j]), link.kind))
    cuts = [{0.0, lengths[i]} for i in range(len(lines))]
    left: list[list[tuple[float, float]]] = [[] for _ in lines]  # stretches that run along another element
    for i, cut_x, j, cut_y, kind in links:
        cuts[i].add(cut_x)
        cuts[j].add(cut_y)
        if kind == "branches" and cut_y > 0.0:
            left[j].append((0.0, cut_y))
        if kind == "joins" and cut_x < lengths[i]:
            left[i].append((cut_x, lengths[i]))
    stretches = [(i, a, b) for i in range(len(lines)) for a, b in zip(sorted(cuts[i])[:-1], sorted(cuts[i])[1:])
                 if not any(lo <= a and b <= hi for lo, hi in left[i])]
    index = {(i, a): k for k, (i, a, _) in enumerate(stretches)}
    ending = {(i, b): k for k, (i, _, b) in enumerate(stretches)}
    succ: dict[int, list[int]] = {k: [] for k in range(len(stretches))}
    for k, (i, _, b) in enumerate(stretches):
        if (i, b) in index:
            succ[k].append(index[(i, b)])
    for i, cut_x, j, cut_y, _ in links:
        if (i, cut_x) in ending and (j, cut_y) in index:
            succ[ending[(i, cut_x)]].append(index[(j, cut_y)])
    pred: dict[int, list[int]] = {k: [] for k in succ}
    for k, nxt in succ.items():
        succ[k] = sorted(set(nxt))
        for m in succ[k]:
            pred[m].append(k)
    paths, n_cut, _ = enumerate_paths(set(succ), succ, pred, cfg.chain_max_paths, math.inf)
    if n_cut:
        log.warning("merge: centerline paths capped at %d (complete.merge.chain_max_paths); %d or more left out",
                    cfg.chain_max_paths, n_cut)
    out = []
    for path in paths:
        parts: list[_Part] = []
        for k in path:
            i, a, b = stretches[k]
            if parts and parts[-1][0] == i and parts[-1][3] == a:
                parts[-1] = (i, False, parts[-1][2], b)
            else:
                parts.append((i, False, a, b))
        out.append(parts)
    covered = {i for parts in out for i, *_ in parts}
    return out + [[(i, False, 0.0, lengths[i])] for i in range(len(lines)) if i not in covered]


def _continued_lines(lines: list[NDArrayFloat], cfg: MergeConfig) -> list[list[_Part]]:
    """Elements without direction (dividers, boundaries) chained where one continues another
    (rule 4a, either end into either end) and that link is the only one of both ends it joins."""
    lengths = [polyline_length(p[:, :2]) for p in lines]
    geoms = [_geom(p, False) for p in lines]
    tree = shapely.STRtree(geoms)
    ends: dict[tuple[int, bool], set[tuple[int, bool]]] = {}  # (index, at its last point) -> linked ends
    for i in range(len(lines)):
        for j in sorted(int(k) for k in tree.query(geoms[i], predicate="dwithin", distance=cfg.max_gap_m)):
            if j <= i:
                continue
            for ri in (False, True):
                for rj in (False, True):
                    if _continues(lines[i][::-1] if ri else lines[i], lines[j][::-1] if rj else lines[j], cfg):
                        a, b = (i, not ri), (j, rj)  # the end of i oriented ri, the start of j oriented rj
                        ends.setdefault(a, set()).add(b)
                        ends.setdefault(b, set()).add(a)
    partner = {a: next(iter(bs)) for a, bs in ends.items() if len(bs) == 1 and len(ends[next(iter(bs))]) == 1}
    chains: list[list[_Part]] = []
    used: set[int] = set()
    free = [i for i in range(len(lines)) if (i, False) not in partner or (i, True) not in partner]
    for i in free + list(range(len(lines))):  # from a free end first; then loops of links, cut at their first
        if i in used:
            continue
        chain: list[_Part] = []
        enter = (i, (i, False) in partner and (i, True) not in partner)  # enter at the free end
        while enter[0] not in used:
            k, at_last = enter
            used.add(k)
            chain.append((k, at_last, 0.0, lengths[k]))  # entered at its last point: reversed
            nxt = partner.get((k, not at_last))
            if nxt is None:
                break
            enter = nxt
        chains.append(chain)
    return chains


def _chained(lines: list[NDArrayFloat], chain: list[_Part], step_m: float) -> NDArrayFloat:
    """The geometry of a chain: its parts joined (:func:`_join`)."""
    points = None
    for i, flip, a, b in chain:
        part = _cut(lines[i][::-1] if flip else lines[i], a, b)
        points = part if points is None else _join(points, part, step_m)
    return points


def patch_polygon(city_from_ego: NDArrayFloat, x_range_m: tuple[float, float], y_range_m: tuple[float, float]):
    """The ego patch (axis-aligned in the ego frame) as a city-frame shapely ``Polygon``."""
    (x0, x1), (y0, y1) = x_range_m, y_range_m
    corners = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    city = corners @ np.asarray(city_from_ego)[:3, :3].T + np.asarray(city_from_ego)[:3, 3]
    return shapely.Polygon(city[:, :2])
