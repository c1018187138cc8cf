"""Change detection: how likely each prior element of a sample is outdated, and the truth of it.

Two scores per prior element (:func:`element_scores`), both in [0, 1], higher = more likely
outdated, with ``s = displacement_scale_m``:

* **the prior model's** (M3TR, MapEX): what its prior query made of the element. Prior
  element ``j`` is O2O query ``j``; with ``p`` the query's probability of the element's class
  and ``d`` the Chamfer distance between the query's refined element and the prior element,
  ``1 - p * exp(-d / s)``: a query that keeps the element where it is, with its class, says
  it is current; one that moves it, changes its class or lowers its score says it is not.
* **the baseline's**: a prior-free model (MapTRv2) sees only the sensors; ``1 - max_k
  score_k * exp(-d_k / s)`` over its predictions ``k`` of the element's class, ``d_k`` their
  Chamfer distance to the element: the prior disagrees with what the sensors show.

The ground truth (:func:`outdated_elements`): a prior element of a sample is outdated when
one of its points (every ``point_spacing_m`` along it) lies farther than ``outdated_m``
from every true element of its class in the same sample (the true map's labels, cut by the
same rule). Its change is the nearest change of the log's list within ``attribution_m``
that affects its class (:data:`CHANGE_CLASSES`; else the nearest within that distance: a
side effect, e.g. a crossing whose outline ends at a moved road edge), ``other`` without one.

On a log whose changes are annotated and that has no true map (TbV,
:mod:`m3tr.changes.tbv`) the truth comes from the annotations
(:func:`annotated_outdated`): a prior element is outdated when it comes within
``annotation_m`` of an annotated change whose type outdates its class
(:data:`CHANGE_CLASSES`), measured from its centre where the change is an area (a crossing:
the crossings of one junction touch each other at their corners); its change is the nearest
such change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from numpy.typing import NDArray

from m3tr.changes.config import ChangesConfig
from m3tr.changes.stale import MapChange
from m3tr.completion.local import SamplePrediction
from m3tr.constants import CLASS_INDEX, CLASSES, DIVIDER_CLASSES
from m3tr.datasets.instances import Instance
from m3tr.evaluation.chamfer import chamfer_distance
from m3tr.geometry import element_points, resample_polyline, transform_points

NDArrayFloat = NDArray[np.float64]

@dataclass
class ElementTruth:
    """Per prior element of one sample: outdated or not, and the change behind it.

    Attributes:
        outdated: (M,) bool. change_type, change_id: (M,) the change (``none`` / ``""`` where
            current, ``other`` / ``""`` where no change is near).
        distance_m: (M,) the largest distance of a point of the element from the true elements of its class.
    """

    outdated: NDArray[np.bool_]
    change_type: list[str]
    change_id: list[str]
    distance_m: NDArrayFloat


def _geometry(inst: Instance) -> shapely.Geometry:
    xy = inst.points[:, :2]
    if inst.closed and len(xy) >= 3:
        return shapely.LinearRing(xy)
    return shapely.LineString(xy) if len(xy) > 1 else shapely.Point(xy[0])


def _test_points(inst: Instance, spacing_m: float) -> NDArrayFloat:
    pts = inst.points[:, :2]
    if inst.closed:
        pts = np.concatenate([pts, pts[:1]])
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0
    return resample_polyline(pts, max(2, int(np.ceil(length / spacing_m)) + 1))


def outdated_elements(prior: list[Instance], truth: list[Instance], city_from_ego: NDArrayFloat,
                      changes: list[MapChange], cfg: ChangesConfig = ChangesConfig()) -> ElementTruth:
    """The ground truth of one sample's prior elements (module docstring).

    Args:
        prior: the stale prior's elements of the sample (ego frame).
        truth: the true map's elements of the sample (ego frame, the same cut).
        city_from_ego: (4, 4) the sample's pose (changes are in the city frame).
        changes: the log's changes.
    """
    by_class = {c: shapely.union_all([_geometry(t) for t in truth if t.cls == c]) for c in CLASSES}
    where = [(c, shapely.LineString(c.where_xy) if len(c.where_xy) > 1 else shapely.Point(c.where_xy[0]))
             for c in changes if len(c.where_xy)]
    outdated, kinds, ids, dist = [], [], [], []
    for inst in prior:
        target = by_class[inst.cls]
        pts = _test_points(inst, cfg.point_spacing_m)
        d = float(np.max(shapely.distance(shapely.points(pts), target))) if not target.is_empty else np.inf
        dist.append(d)
        is_out = d > cfg.outdated_m
        outdated.append(is_out)
        if not is_out:
            kinds.append("none")
            ids.append("")
            continue
        city = shapely.LineString(transform_points(city_from_ego, inst.points)[:, :2]) if len(inst.points) > 1 else \
            shapely.Point(transform_points(city_from_ego, inst.points)[0, :2])
        near = [(city.distance(g), c) for c, g in where]
        near = [(d_c, c) for d_c, c in near if d_c <= cfg.attribution_m]
        own = [(d_c, c) for d_c, c in near if inst.cls in CHANGE_CLASSES.get(c.change_type, ())]
        if own or near:
            best = min(own or near, key=lambda x: x[0])[1]
            kinds.append(best.change_type)
            ids.append(best.change_id)
        else:
            kinds.append("other")
            ids.append("")
    return ElementTruth(np.asarray(outdated, dtype=bool), kinds, ids, np.asarray(dist, dtype=np.float64))


#: The classes of prior elements that a change of each type outdates: what an outdated element is
#: explained by (:func:`outdated_elements`) and, where the truth comes
#: from annotated changes (:func:`annotated_outdated`): what the stale priors of
#: :mod:`m3tr.changes.stale` change for each type (a shifted divider moves the centerlines
#: beside it; an added crossing leaves a gap, nothing in the prior is outdated by it).
CHANGE_CLASSES: dict[str, tuple[str, ...]] = {
    "divider_shifted": (*DIVIDER_CLASSES, "centerline"),
    "divider_type_changed": DIVIDER_CLASSES,
    "crossing_removed": ("ped_crossing",),
    "crossing_added": (),
    "lane_added": (*DIVIDER_CLASSES, "boundary", "centerline"),
    "boundary_moved": ("boundary", *DIVIDER_CLASSES),
    "lane_geometry_changed": (*DIVIDER_CLASSES, "boundary", "centerline"),
}
_CROSSING_CHANGES = ("crossing_removed", "crossing_added")


def _change_geometry(change: MapChange) -> shapely.Geometry | None:
    """Where a change is (city frame): the area of a crossing (the hull of its outline, in any
    vertex order), else the line through its points."""
    xy = change.prior_xy if len(change.prior_xy) else change.true_xy
    if not len(xy):
        return None
    if change.change_type in _CROSSING_CHANGES and len(xy) >= 3:
        return shapely.MultiPoint(xy).convex_hull
    return shapely.LineString(xy) if len(xy) > 1 else shapely.Point(xy[0])


def annotated_outdated(prior: list[Instance], city_from_ego: NDArrayFloat, changes: list[MapChange],
                       cfg: ChangesConfig = ChangesConfig()) -> ElementTruth:
    """The ground truth of one sample's prior elements from a log's annotated changes (module docstring).

    Args:
        prior: the prior's elements of the sample (ego frame).
        city_from_ego: (4, 4) the sample's pose (changes are in the city frame).
        changes: the log's annotated changes.

    Returns:
        Per element: outdated or not, the nearest change that outdates it (``none`` / ``""``
        for a current element) and its distance to that change (from its centre to an area;
        inf where no change outdates its class).
    """
    where = [(c, g) for c in changes if (g := _change_geometry(c)) is not None]
    outdated, kinds, ids, dist = [], [], [], []
    for inst in prior:
        pts = transform_points(city_from_ego, inst.points)[:, :2]
        if inst.closed and len(pts) >= 3:
            city, centre = shapely.LinearRing(pts), shapely.Polygon(pts).centroid
        else:
            city = shapely.LineString(pts) if len(pts) > 1 else shapely.Point(pts[0])
            centre = city.centroid
        near = [(float((centre if isinstance(g, shapely.Polygon) else city).distance(g)), c) for c, g in where
                if inst.cls in CHANGE_CLASSES[c.change_type]]
        d, best = min(near, key=lambda x: x[0]) if near else (np.inf, None)
        is_out = best is not None and d <= cfg.annotation_m
        outdated.append(is_out)
        kinds.append(best.change_type if is_out else "none")
        ids.append(best.change_id if is_out else "")
        dist.append(d)
    return ElementTruth(np.asarray(outdated, dtype=bool), kinds, ids, np.asarray(dist, dtype=np.float64))


def prior_model_scores(prior: list[Instance], pred: SamplePrediction, num_points: int, point_dims: int,
                       scale_m: float) -> NDArrayFloat:
    """(M,) the prior model's outdated scores (NaN for elements beyond its queries)."""
    out = np.full(len(prior), np.nan)
    if pred.prior_probs is None:
        raise ValueError("the model has no prior queries: it cannot score prior elements (use it as the baseline)")
    for j in range(min(len(prior), pred.n_prior_given)):
        inst = prior[j]
        given = element_points(inst.points, num_points, point_dims, inst.closed)[:, :2]
        d = chamfer_distance(given, pred.prior_points[j][:, :2])
        out[j] = 1.0 - float(pred.prior_probs[j, CLASS_INDEX[inst.cls]]) * np.exp(-d / scale_m)
    return out


def baseline_scores(prior: list[Instance], pred: SamplePrediction, num_points: int, point_dims: int,
                    scale_m: float) -> NDArrayFloat:
    """(M,) the prior-free baseline's outdated scores: disagreement of its predictions with each prior element."""
    out = np.ones(len(prior))
    labels = np.asarray(pred.labels)
    for j, inst in enumerate(prior):
        same = np.flatnonzero(labels == CLASS_INDEX[inst.cls])
        if not len(same):
            continue
        given = element_points(inst.points, num_points, point_dims, inst.closed)[:, :2]
        agree = max(float(pred.scores[k]) * np.exp(-chamfer_distance(given, pred.points[k][:, :2]) / scale_m) for k in same)
        out[j] = 1.0 - agree
    return out


@dataclass(frozen=True)
class Detection:
    """How a completion judges prior elements outdated (``m3tr complete --detect-changes``).

    Attributes:
        threshold: an element whose outdated score (the prior model's) reaches this is dropped.
        displacement_scale_m: see the module docstring.
    """

    threshold: float = 0.5
    displacement_scale_m: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.threshold <= 1.0:  # also NaN
            raise ValueError(f"change threshold must be in [0, 1], got {self.threshold}")
        if not self.displacement_scale_m > 0.0:
            raise ValueError(f"displacement scale must be > 0 m, got {self.displacement_scale_m}")


def detect_outdated(priors: list, preds: list, num_points: int, point_dims: int,
                    detection: Detection) -> tuple[list, list[NDArrayFloat]]:
    """Score every kept prior element of every sample and drop those judged outdated.

    Args:
        priors: per sample, its :class:`~m3tr.completion.local.SamplePrior`.
        preds: the prior model's :class:`SamplePrediction` per sample with the kept prior
            given (``None`` for skipped samples).

    Returns:
        The priors with the outdated elements dropped as well, and per sample the outdated
        score of each of its prior elements (NaN: dropped before, not scored or skipped).
    """
    from m3tr.completion.local import SamplePrior

    out, scores = [], []
    for pr, pd in zip(priors, preds):
        s = np.full(len(pr.labels.instances), np.nan)
        if pd is None:
            out.append(pr)
            scores.append(s)
            continue
        kept = np.flatnonzero(~pr.dropped)
        s[kept] = prior_model_scores(pr.kept, pd, num_points, point_dims, detection.displacement_scale_m)
        dropped = pr.dropped | (np.nan_to_num(s, nan=-1.0) >= detection.threshold)
        out.append(SamplePrior(pr.labels, dropped, pr.defined))
        scores.append(s)
    return out, scores
