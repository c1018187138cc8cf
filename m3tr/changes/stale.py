"""Stale map priors: a log's true map with recent road changes undone, and the list of changes.

The sensors of a log see its true map (its own AV2 map JSON). A stale prior is that map as
it was before the road changed: the map a vehicle carries when its map is out of date.
:func:`stale_archive` makes one from the true map's JSON dictionary, with the changes as
ground truth (:class:`MapChange`), by type (named by what happened on the road,
:data:`m3tr.changes.config.CHANGE_TYPES`):

* ``divider_shifted``: a divider between two lanes was re-striped 0.5-2 m to one side
  (``stale.shift_m``, at most 40 % of the narrower lane). The prior has the old position;
  every lane-boundary vertex on the divider moves, so the segments before and after taper
  into it and the centerlines beside it move by half.
* ``divider_type_changed``: a white divider between two lanes of one direction turned
  dashed <-> solid; the prior has the old type.
* ``crossing_removed``: a crossing was removed; the prior still has it (a crossing of
  ``stale.crossing_width_m`` across every lane beside a lane segment's middle).
* ``crossing_added``: a crossing was painted; the prior lacks it.
* ``lane_added``: a lane segment was added at the right edge of a road of two or more
  lanes in its direction (a re-striped shoulder); the prior lacks it, and its neighbour's
  right boundary carries the added lane's edge mark (the road edge before).
* ``boundary_moved``: a stretch of road edge (``stale.stretch_m``) moved 0.5-2 m in or
  out, tapered to zero at its ends; the prior has the old edge (the lane marks stay).

Candidates are elements within ``stale.near_m`` of the log's trajectory; each changes with
its type's rate, and changes stay ``stale.min_spacing_m`` apart. The same seed, log id and
map give the same stale prior.
"""

from __future__ import annotations

import copy
import hashlib
from dataclasses import dataclass, field

import numpy as np
import shapely
from numpy.typing import NDArray

from m3tr.changes.config import CHANGE_TYPES, StaleConfig

NDArrayFloat = NDArray[np.float64]

#: Lane mark types that make a divider (the rest: ``NONE``, ``UNKNOWN``).
_NO_MARK = ("NONE", "UNKNOWN")
_WHITE_SWAP = {"DASHED_WHITE": "SOLID_WHITE", "SOLID_WHITE": "DASHED_WHITE"}
_SAME_POINT_M = 0.05
_SIDES = ("left", "right")


@dataclass
class MapChange:
    """One change of a log's map: made for a stale prior (:func:`stale_archive`) or annotated
    on a real log (:mod:`m3tr.changes.tbv`).

    Attributes:
        change_id: ``<log_id>:<n>``. change_type: one of :data:`CHANGE_TYPES` (a stale
            prior's) or :data:`~m3tr.constants.ANNOTATED_ONLY_CHANGE_TYPES` (annotated only).
        av2_ids: the map elements changed (lane segment, crossing or drivable-area ids; none
            for an annotated change).
        offset_m: signed lateral displacement (left of the element's direction positive;
            0 where nothing moved or the displacement is not known).
        detail: what changed in words (e.g. ``DASHED_WHITE -> SOLID_WHITE``).
        prior_xy: (N, 2) the changed geometry as the prior has it (city frame; empty where
            the prior lacks it). true_xy: (M, 2) as the road has it now.
    """

    change_id: str
    change_type: str
    av2_ids: tuple[int, ...]
    offset_m: float
    detail: str
    prior_xy: NDArrayFloat = field(default_factory=lambda: np.zeros((0, 2)))
    true_xy: NDArrayFloat = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def where_xy(self) -> NDArrayFloat:
        return np.concatenate([self.prior_xy, self.true_xy])


def _pts(points: list[dict]) -> NDArrayFloat:
    return np.array([[p["x"], p["y"], p.get("z", 0.0)] for p in points], dtype=np.float64).reshape(-1, 3)


def _dicts(points: NDArrayFloat) -> list[dict]:
    return [{"x": round(float(x), 2), "y": round(float(y), 2), "z": round(float(z), 2)} for x, y, z in points]


def _normals(xy: NDArrayFloat) -> NDArrayFloat:
    """(N, 2) unit left normals of a polyline at its vertices."""
    t = np.gradient(xy, axis=0) if len(xy) > 1 else np.array([[1.0, 0.0]])
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def _densify(pts: NDArrayFloat, step_m: float) -> NDArrayFloat:
    """The polyline with points inserted so that no segment is longer than ``step_m`` (vertices kept)."""
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b[:2] - a[:2]) / step_m)))
        u = np.arange(1, n + 1)[:, None] / n
        out.append(a + u * (b - a))
    return np.concatenate(out)


def _seed(seed: int, log_id: str) -> np.random.Generator:
    return np.random.default_rng([seed, int.from_bytes(hashlib.sha256(log_id.encode()).digest()[:8], "little")])


class _Picker:
    """Draws the candidates that change, keeping changes apart and each element changed once."""

    def __init__(self, cfg: StaleConfig, trajectory_xy: NDArrayFloat, rng: np.random.Generator) -> None:
        self.cfg, self.rng = cfg, rng
        xy = np.asarray(trajectory_xy, dtype=np.float64)[:, :2]
        self.trajectory = shapely.LineString(xy) if len(xy) > 1 else shapely.Point(xy[0])
        self.placed: list[shapely.Geometry] = []
        self.touched: set[int] = set()

    def near(self, xy: NDArrayFloat) -> bool:
        geom = shapely.LineString(xy[:, :2]) if len(xy) > 1 else shapely.Point(xy[0, :2])
        return bool(self.trajectory.distance(geom) <= self.cfg.near_m)

    def draw(self, candidates: dict[str, tuple[list, object]]) -> list:
        """The candidates ``(ids, xy, payload)`` that change, as ``(type, candidate)`` in a random order.

        Each candidate changes with its type's rate; the candidates of all types are drawn in
        one random order, so that no type takes the places of the others.
        """
        pool = [(kind, c) for kind, (cands, _) in candidates.items() for c in cands
                if self.rng.random() < self.cfg.rate(kind)]
        chosen = []
        for k in self.rng.permutation(len(pool)):
            kind, (ids, xy, payload) = pool[int(k)]
            if self.touched & set(ids):
                continue
            geom = shapely.LineString(xy[:, :2]) if len(xy) > 1 else shapely.Point(xy[0, :2])
            if any(geom.distance(g) < self.cfg.min_spacing_m for g in self.placed):
                continue
            self.placed.append(geom)
            self.touched |= set(ids)
            chosen.append((kind, (ids, xy, payload)))
        return chosen


class _Lanes:
    """Lane segments of an archive: boundaries grouped where two segments share one (a divider)."""

    def __init__(self, archive: dict) -> None:
        self.segments = archive["lane_segments"]
        groups: dict[frozenset, list[tuple[str, str]]] = {}
        for key, ls in sorted(self.segments.items()):
            for side in _SIDES:
                pts = _pts(ls[f"{side}_lane_boundary"])
                ends = frozenset((round(float(p[0]), 1), round(float(p[1]), 1)) for p in (pts[0], pts[-1]))
                groups.setdefault(ends, []).append((key, side))
        self.groups = [g for g in groups.values()]

    def boundary(self, member: tuple[str, str]) -> NDArrayFloat:
        key, side = member
        return _pts(self.segments[key][f"{side}_lane_boundary"])

    def mark(self, member: tuple[str, str]) -> str:
        key, side = member
        return self.segments[key][f"{side}_lane_mark_type"]

    def is_divider(self, group: list[tuple[str, str]]) -> bool:
        """Two segments side by side share it, it is marked, neither is in a junction."""
        if len(group) < 2:
            return False
        for key, side in group:
            ls = self.segments[key]
            if ls["is_intersection"] or ls[f"{side}_neighbor_id"] is None or self.mark((key, side)) in _NO_MARK:
                return False
        return True

    def width_m(self, key: str) -> float:
        ls = self.segments[key]
        left, right = _pts(ls["left_lane_boundary"]), _pts(ls["right_lane_boundary"])
        from m3tr.geometry import resample_polyline

        return float(np.linalg.norm(resample_polyline(left, 8)[:, :2] - resample_polyline(right, 8)[:, :2], axis=1).mean())

    def centerline(self, key: str) -> NDArrayFloat:
        from m3tr.geometry import resample_polyline

        ls = self.segments[key]
        left, right = _pts(ls["left_lane_boundary"]), _pts(ls["right_lane_boundary"])
        return 0.5 * (resample_polyline(left, 20) + resample_polyline(right, 20))


def _shift_vertices(archive: dict, ref_xy: NDArrayFloat, shift_xy: NDArrayFloat) -> None:
    """Move every lane-boundary vertex of ``archive`` that lies on a vertex of ``ref_xy`` by its shift."""
    for ls in archive["lane_segments"].values():
        for side in _SIDES:
            pts = _pts(ls[f"{side}_lane_boundary"])
            d = np.linalg.norm(pts[:, None, :2] - ref_xy[None], axis=2)
            hit = d.min(axis=1) < _SAME_POINT_M
            if hit.any():
                pts[hit, :2] += shift_xy[d[hit].argmin(axis=1)]
                ls[f"{side}_lane_boundary"] = _dicts(pts)


def _ring(crossing: dict) -> NDArrayFloat:
    return np.concatenate([_pts(crossing["edge1"]), _pts(crossing["edge2"])[::-1]])


def stale_archive(archive: dict, log_id: str, trajectory_xy: NDArrayFloat,
                  cfg: StaleConfig = StaleConfig()) -> tuple[dict, list[MapChange]]:
    """The stale prior of a log's map and its changes (module docstring).

    Args:
        archive: the log's AV2 map dictionary (``lane_segments``, ``pedestrian_crossings``,
            ``drivable_areas``), not modified.
        log_id: the log (seeds the draws and names the changes).
        trajectory_xy: (T, 2+) the log's ego positions in the city frame.
        cfg: the ``stale:`` parameters.

    Returns:
        The stale map dictionary (same format) and the changes, in :data:`CHANGE_TYPES` order.
    """
    rng = _seed(cfg.seed, log_id)
    stale = copy.deepcopy(archive)
    picker = _Picker(cfg, trajectory_xy, rng)
    changes: list[MapChange] = []

    def add(change_type: str, ids, offset: float, detail: str, prior_xy, true_xy) -> None:
        changes.append(MapChange(f"{log_id}:{len(changes)}", change_type, tuple(int(i) for i in ids), float(offset), detail,
                                 np.asarray(prior_xy, dtype=np.float64).reshape(-1, 2),
                                 np.asarray(true_xy, dtype=np.float64).reshape(-1, 2)))

    lanes = _Lanes(stale)
    dividers = [g for g in lanes.groups if lanes.is_divider(g)]
    state = {"next_id": 1 + max([int(k) for layer in ("lane_segments", "pedestrian_crossings", "drivable_areas")
                                 for k in stale[layer]] or [0])}

    def shift_divider(ids, xy, group) -> None:
        lo, hi = cfg.shift_m
        limit = 0.4 * min(lanes.width_m(k) for k, _ in group)
        offset = float(rng.choice([-1.0, 1.0]) * min(rng.uniform(lo, hi), limit))
        ref = xy[:, :2].copy()
        _shift_vertices(stale, ref, _normals(ref) * offset)
        add("divider_shifted", ids, offset, f"{offset:+.2f} m", ref + _normals(ref) * offset, ref)

    def change_type(ids, xy, group) -> None:
        old = lanes.mark(group[0])
        for key, side in group:
            stale["lane_segments"][key][f"{side}_lane_mark_type"] = _WHITE_SWAP[old]
        add("divider_type_changed", ids, 0.0, f"{_WHITE_SWAP[old]} (prior) -> {old} (road)", xy[:, :2], xy[:, :2])

    def keep_crossing(ids, xy, key) -> None:
        crossing = _crossing_across(stale, lanes, key, cfg.crossing_width_m, state["next_id"])
        if crossing is not None:
            stale["pedestrian_crossings"][str(state["next_id"])] = crossing
            add("crossing_removed", (state["next_id"], *ids), 0.0, f"crossing {state['next_id']} across lane segment {key}",
                _ring(crossing)[:, :2], np.zeros((0, 2)))
            state["next_id"] += 1

    def drop_crossing(ids, ring, key) -> None:
        del stale["pedestrian_crossings"][key]
        add("crossing_added", ids, 0.0, f"crossing {key}", np.zeros((0, 2)), ring[:, :2])

    def drop_lane(ids, center, key) -> None:
        added = stale["lane_segments"].pop(key)
        nb = stale["lane_segments"][str(added["left_neighbor_id"])]
        nb["right_neighbor_id"] = None
        nb["right_lane_mark_type"] = added["right_lane_mark_type"]
        for ls in stale["lane_segments"].values():
            ls["successors"] = [s for s in ls["successors"] if s != int(key)]
            ls["predecessors"] = [s for s in ls["predecessors"] if s != int(key)]
        add("lane_added", ids, 0.0, f"lane segment {key} (its neighbour's edge mark in the prior: "
            f"{added['right_lane_mark_type']})", _pts(nb["right_lane_boundary"])[:, :2], center[:, :2])

    def move_edge(ids, xy, payload) -> None:
        key, idx, ring = payload
        lo, hi = cfg.shift_m
        offset = float(rng.choice([-1.0, 1.0]) * rng.uniform(lo, hi))
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        u = arc / max(arc[-1], 1e-9)
        taper = np.clip(3.0 * np.minimum(u, 1.0 - u), 0.0, 1.0)
        outward = -_normals(xy) if shapely.LinearRing(ring[:, :2]).is_ccw else _normals(xy)
        moved = ring.copy()
        moved[idx, :2] += outward * (offset * taper)[:, None]
        stale["drivable_areas"][key]["area_boundary"] = _dicts(moved)
        add("boundary_moved", ids, offset, f"{offset:+.2f} m (outward positive)", moved[idx, :2], xy)

    candidates = {
        "divider_shifted": ([(tuple(int(k) for k, _ in g), lanes.boundary(g[0]), g) for g in dividers
                             if picker.near(lanes.boundary(g[0]))], shift_divider),
        "divider_type_changed": ([(tuple(int(k) for k, _ in g), lanes.boundary(g[0]), g) for g in dividers
                                  if len({lanes.mark(m) for m in g}) == 1 and lanes.mark(g[0]) in _WHITE_SWAP
                                  and picker.near(lanes.boundary(g[0]))], change_type),
        "crossing_removed": (_crossing_slots(stale, lanes, cfg, picker), keep_crossing),
        "crossing_added": ([((int(k),), _ring(c), k) for k, c in sorted(stale["pedestrian_crossings"].items())
                            if picker.near(_ring(c))], drop_crossing),
        "lane_added": (_added_lanes(stale, lanes, picker), drop_lane),
        "boundary_moved": (_edge_stretches(stale, cfg, picker), move_edge),
    }
    for kind, (ids, xy, payload) in picker.draw(candidates):
        candidates[kind][1](ids, xy, payload)
    changes.sort(key=lambda c: (CHANGE_TYPES.index(c.change_type), c.change_id))
    return stale, changes


def _crossing_across(archive: dict, lanes: _Lanes, key: str, width_m: float, crossing_id: int) -> dict | None:
    """A crossing across every lane beside lane segment ``key`` at its middle (``None``: too narrow)."""
    center = lanes.centerline(key)
    m = len(center) // 2
    c = center[m]
    t = center[min(m + 1, len(center) - 1), :2] - center[max(m - 1, 0), :2]
    t = t / max(np.linalg.norm(t), 1e-9)
    n = np.array([-t[1], t[0]])
    seen, todo, offsets = set(), [key], []
    while todo:
        k = todo.pop()
        if k in seen or k not in archive["lane_segments"]:
            continue
        seen.add(k)
        ls = archive["lane_segments"][k]
        for side in _SIDES:
            pts = _densify(_pts(ls[f"{side}_lane_boundary"]), 0.5)
            rel = pts[:, :2] - c[:2]
            near = np.abs(rel @ t) < 1.0
            offsets.extend((rel[near] @ n).tolist())
            if ls[f"{side}_neighbor_id"] is not None:
                todo.append(str(ls[f"{side}_neighbor_id"]))
    if not offsets or max(offsets) - min(offsets) < 2.0:
        return None
    lo, hi = min(offsets), max(offsets)
    z = float(c[2])
    edge = lambda along: np.array([[*(c[:2] + t * along + n * lo), z], [*(c[:2] + t * along + n * hi), z]])  # noqa: E731
    return {"edge1": _dicts(edge(-width_m / 2)), "edge2": _dicts(edge(width_m / 2)), "id": crossing_id}


def _crossing_slots(archive: dict, lanes: _Lanes, cfg: StaleConfig, picker: _Picker) -> list:
    """Candidate places of a crossing the road lost: the middle of a lane segment outside
    junctions, long enough and clear of the crossings there are."""
    rings = [shapely.Polygon(_ring(c)[:, :2]) for c in archive["pedestrian_crossings"].values()]
    cands = []
    for key, ls in sorted(archive["lane_segments"].items()):
        center = lanes.centerline(key)
        length = float(np.linalg.norm(np.diff(center[:, :2], axis=0), axis=1).sum())
        if ls["is_intersection"] or length < 3 * cfg.crossing_width_m or not picker.near(center):
            continue
        mid = center[len(center) // 2: len(center) // 2 + 1]
        if any(shapely.Point(mid[0, :2]).distance(r) < 2 * cfg.crossing_width_m for r in rings):
            continue
        cands.append(((int(key),), mid, key))
    return cands


def _added_lanes(archive: dict, lanes: _Lanes, picker: _Picker) -> list:
    """Candidate added lanes: a lane segment at a road's right edge with a neighbour of its
    direction on the left (a dashed white divider between them)."""
    cands = []
    for key, ls in sorted(archive["lane_segments"].items()):
        n = ls["left_neighbor_id"]
        nb = archive["lane_segments"].get(str(n)) if n is not None else None
        if (ls["is_intersection"] or ls["right_neighbor_id"] is not None or nb is None
                or nb["right_neighbor_id"] != int(key) or ls["left_lane_mark_type"] != "DASHED_WHITE"
                or not picker.near(lanes.centerline(key))):
            continue
        cands.append(((int(key), int(n)), lanes.centerline(key), key))
    return cands


def _edge_stretches(archive: dict, cfg: StaleConfig, picker: _Picker) -> list:
    """Candidate road-edge stretches: ``stretch_m`` pieces of a drivable area's outline near
    the trajectory that no other drivable area touches (the outline of the road, not a seam)."""
    areas = {k: _pts(a["area_boundary"]) for k, a in sorted(archive["drivable_areas"].items())}
    polys = {k: shapely.Polygon(p[:, :2]) for k, p in areas.items() if len(p) >= 3}
    cands = []
    for key, pts in areas.items():
        if key not in polys:
            continue
        others = shapely.union_all([p for k, p in polys.items() if k != key]) if len(polys) > 1 else shapely.Point()
        ring = _densify(np.concatenate([pts, pts[:1]]), 1.0)[:-1]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ring[:, :2], axis=0), axis=1))])
        n_stretch = int(arc[-1] // cfg.stretch_m)
        for s in range(n_stretch):
            idx = np.flatnonzero((arc >= s * cfg.stretch_m) & (arc <= (s + 1) * cfg.stretch_m))
            if len(idx) < 3:
                continue
            xy = ring[idx, :2]
            if not picker.near(xy) or (not others.is_empty and shapely.LineString(xy).distance(others) < 1.0):
                continue
            cands.append(((int(key),), xy, (key, idx, ring)))
    return cands
