"""Procedural road networks with AV2 map semantics.

A city is a jittered grid of junctions; some grid roads are removed (4-way junctions become
3-way), some are one-way, some bend. Each road gets 1-3 lanes per direction, one lane width,
a shoulder between the outer lane boundary and the kerb, and is cut into lane segments of
about ``segment_length_m``. Junctions get connector lanes for straight, left and right
movements (``is_intersection = True``, mark type ``NONE``), a drivable-area polygon with
rounded kerb corners and, at some approaches, pedestrian crossings and stop lines. Some
roads also get a mid-block crossing. Crossing rates (``crossing_probability`` per junction
approach, ``midblock_crossing_probability`` per ``midblock_crossing_spacing_m`` of road)
are set so that crossings have about the share of map elements they have on real AV2 maps
(docs/benchmark.md, *Pedestrian crossings*).

Lane-mark semantics follow Argoverse 2: ``DASHED_WHITE`` between same-direction lanes,
``SOLID_WHITE`` between same-direction lanes on the approach to a junction and on painted
road edges, ``SOLID_YELLOW`` / ``DOUBLE_SOLID_YELLOW`` between opposite directions, ``NONE``
inside junctions and at unpainted road edges. Neighbour ids follow AV2 too: the lane across
the centre line is the ``left_neighbor_id`` of the innermost lane of each direction.

Besides the vector map, a :class:`CityMap` carries the paint polygons (strokes, dashes,
zebra bars, stop lines) that the sensor renderers draw into the ground texture.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import Polygon

from m3tr.errors import ConfigError
from m3tr.geometry import NDArrayFloat
from m3tr.synth.config import GenerateConfig
from m3tr.synth.ground import GroundModel

logger = logging.getLogger(__name__)

DASHED_WHITE = "DASHED_WHITE"
SOLID_WHITE = "SOLID_WHITE"
SOLID_YELLOW = "SOLID_YELLOW"
DOUBLE_SOLID_YELLOW = "DOUBLE_SOLID_YELLOW"
NONE = "NONE"

LINE_WIDTH_M = 0.15
DOUBLE_LINE_GAP_M = 0.12
DASH_ON_M = 3.0
DASH_OFF_M = 6.0
CROSSWALK_BAR_M = 0.5
CROSSWALK_GAP_M = 0.6
STOP_LINE_WIDTH_M = 0.4
APPROACH_LENGTH_M = 18.0
CORNER_RADIUS_M = 5.0
#: mid-block crossings keep this far from a road's ends (its junction crossings and stop lines).
MIDBLOCK_CLEARANCE_M = 10.0

#: city codes, one per city index (AV2 uses three-letter codes such as PIT, MIA).
CITY_CODES: tuple[str, ...] = tuple(f"S{chr(ord('A') + i)}{chr(ord('Z') - i)}" for i in range(26))


@dataclass
class LaneSegment:
    """One AV2 lane segment; boundaries are (N, 2) city xy in driving order (equal N)."""

    id: int
    left: NDArrayFloat
    right: NDArrayFloat
    left_mark: str
    right_mark: str
    is_intersection: bool
    predecessors: list[int] = field(default_factory=list)
    successors: list[int] = field(default_factory=list)
    left_neighbor_id: int | None = None
    right_neighbor_id: int | None = None
    lane_type: str = "VEHICLE"

    @property
    def centerline(self) -> NDArrayFloat:
        """(N, 2) mean of the two boundaries."""
        return 0.5 * (self.left + self.right)


@dataclass
class PedCrossing:
    """A pedestrian crossing: two (2, 2) edges across the road."""

    id: int
    edge1: NDArrayFloat
    edge2: NDArrayFloat

    @property
    def polygon(self) -> NDArrayFloat:
        return np.concatenate([self.edge1, self.edge2[::-1]], axis=0)


@dataclass
class DrivableArea:
    """A drivable-area polygon, (N, 2) city xy without repeated first vertex."""

    id: int
    boundary: NDArrayFloat


@dataclass
class Paint:
    """A painted polygon (N, 2) on the road surface; ``color`` is 'white' or 'yellow'."""

    polygon: NDArrayFloat
    color: str


@dataclass
class CityMap:
    """The vector map, paint and terrain of one synthetic city."""

    name: str
    index: int
    ground: GroundModel
    lanes: dict[int, LaneSegment]
    crossings: dict[int, PedCrossing]
    drivable_areas: dict[int, DrivableArea]
    paint: list[Paint]
    hotspots: NDArrayFloat
    bounds: tuple[float, float, float, float]
    junction_degrees: list[int] = field(default_factory=list)


# ----------------------------------------------------------------------------- curves


def _tangents(points: NDArrayFloat) -> NDArrayFloat:
    d = np.gradient(points, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _arc_length(points: NDArrayFloat) -> NDArrayFloat:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def _hermite(p0, t0, p1, t1, num: int) -> NDArrayFloat:
    """Cubic Hermite curve between p0 and p1 with unit tangents t0, t1 scaled by the chord."""
    k = np.linalg.norm(p1 - p0)
    s = np.linspace(0.0, 1.0, num)[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h10 * (t0 * k) + h01 * p1 + h11 * (t1 * k)


def _stroke(left: NDArrayFloat, right: NDArrayFloat) -> NDArrayFloat:
    return np.concatenate([left, right[::-1]], axis=0)


class _RefLine:
    """A densely sampled reference curve with offset evaluation by (station, lateral offset)."""

    def __init__(self, points: NDArrayFloat, straight: bool) -> None:
        self.points = points
        self.straight = straight
        self.cum = _arc_length(points)
        self.length = float(self.cum[-1])
        tang = _tangents(points)
        self.normals = np.stack([-tang[:, 1], tang[:, 0]], axis=1)

    def stations(self, s0: float, s1: float, spacing: float) -> NDArrayFloat:
        if self.straight:
            return np.array([s0, s1])
        num = max(2, int(np.ceil((s1 - s0) / spacing)) + 1)
        return np.linspace(s0, s1, num)

    def at(self, s: NDArrayFloat, d: float | NDArrayFloat) -> NDArrayFloat:
        """Points at stations ``s`` (M,) offset by ``d`` to the left; returns (M, 2)."""
        s = np.atleast_1d(np.asarray(s, dtype=np.float64))
        x = np.interp(s, self.cum, self.points[:, 0])
        y = np.interp(s, self.cum, self.points[:, 1])
        nx = np.interp(s, self.cum, self.normals[:, 0])
        ny = np.interp(s, self.cum, self.normals[:, 1])
        nrm = np.maximum(np.hypot(nx, ny), 1e-9)
        d = np.asarray(d, dtype=np.float64)
        return np.stack([x + nx / nrm * d, y + ny / nrm * d], axis=1)

    def tangent(self, s: float) -> NDArrayFloat:
        """Unit tangent at station ``s``."""
        nx = np.interp(s, self.cum, self.normals[:, 0])
        ny = np.interp(s, self.cum, self.normals[:, 1])
        t = np.array([ny, -nx])
        return t / np.linalg.norm(t)


# ----------------------------------------------------------------------------- roads


@dataclass
class _Road:
    id: int
    a: int
    b: int
    curve: NDArrayFloat  # untrimmed, node a -> node b
    curved: bool
    nf: int = 1
    nb: int = 1
    width: float = 3.5
    shoulder: float = 0.5
    centre_mark: str = SOLID_YELLOW
    edge_mark: str = SOLID_WHITE
    ref: _RefLine | None = None
    stations: NDArrayFloat | None = None
    fwd: list[list[int]] = field(default_factory=list)  # [lane j][piece k], k in a->b order
    bwd: list[list[int]] = field(default_factory=list)

    @property
    def two_way(self) -> bool:
        return self.nb > 0

    @property
    def left_ext(self) -> float:
        """Extent of the lanes left of the reference line (a -> b direction)."""
        return self.nb * self.width if self.two_way else self.nf * self.width / 2

    @property
    def right_ext(self) -> float:
        return self.nf * self.width if self.two_way else self.nf * self.width / 2

    def fwd_offsets(self, j: int) -> tuple[float, float]:
        top = 0.0 if self.two_way else self.nf * self.width / 2
        return top - j * self.width, top - (j + 1) * self.width

    def bwd_offsets(self, j: int) -> tuple[float, float]:
        # (left, right) in the driving direction b -> a, as offsets in the a -> b frame
        return j * self.width, (j + 1) * self.width


@dataclass
class _End:
    road: _Road
    at_start: bool  # the road's a-end touches the node

    def outward_untrimmed(self) -> NDArrayFloat:
        """Unit direction of the untrimmed road curve leaving the node."""
        c = self.road.curve
        v = c[1] - c[0] if self.at_start else c[-2] - c[-1]
        return v / np.linalg.norm(v)

    def half_extent(self) -> float:
        return max(self.road.left_ext, self.road.right_ext) + self.road.shoulder


def _grid(cfg: GenerateConfig, rng: np.random.Generator, origin: NDArrayFloat):
    mean_block = 0.5 * (cfg.block_size_m[0] + cfg.block_size_m[1])
    n = max(1, int(round(cfg.city_size_m / mean_block)))
    spacing = cfg.city_size_m / n
    jitter = 0.5 * (cfg.block_size_m[1] - cfg.block_size_m[0]) / 2 + 0.05 * spacing
    ij = np.stack(np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij"), -1).reshape(-1, 2)
    nodes = origin + ij * spacing + rng.uniform(-jitter, jitter, ij.shape)
    index = {tuple(v): k for k, v in enumerate(ij.tolist())}
    edges = []
    for (i, j), k in index.items():
        if (i + 1, j) in index:
            edges.append((k, index[(i + 1, j)]))
        if (i, j + 1) in index:
            edges.append((k, index[(i, j + 1)]))
    return nodes, edges


def _connected(num_nodes: int, edges: list[tuple[int, int]]) -> bool:
    adj = [[] for _ in range(num_nodes)]
    for u, v in edges:
        adj[u].append(v)
        adj[v].append(u)
    seen = {0}
    stack = [0]
    while stack:
        u = stack.pop()
        for v in adj[u]:
            if v not in seen:
                seen.add(v)
                stack.append(v)
    return len(seen) == num_nodes


def _drop_edges(nodes, edges, fraction, rng):
    target = int(round(fraction * len(edges)))
    edges = list(edges)
    deg = np.zeros(len(nodes), int)
    for u, v in edges:
        deg[u] += 1
        deg[v] += 1
    removed = 0
    candidates = list(edges)
    for idx in rng.permutation(len(candidates)):
        if removed >= target:
            break
        u, v = candidates[idx]
        if deg[u] <= 3 or deg[v] <= 3:
            continue
        trial = [e for e in edges if e != (u, v)]
        if not _connected(len(nodes), trial):
            continue
        edges = trial
        deg[u] -= 1
        deg[v] -= 1
        removed += 1
    return edges


def _curve(p0, p1, bulge: float) -> NDArrayFloat:
    chord = p1 - p0
    length = np.linalg.norm(chord)
    if bulge == 0.0:
        num = max(2, int(np.ceil(length / 2.0)) + 1)
        s = np.linspace(0, 1, num)[:, None]
        return p0 + s * chord
    normal = np.array([-chord[1], chord[0]]) / length
    ctrl = 0.5 * (p0 + p1) + normal * bulge * length * 2  # quadratic: apex at half the control offset
    s = np.linspace(0, 1, max(3, int(np.ceil(length / 1.0)) + 1))[:, None]
    return (1 - s) ** 2 * p0 + 2 * (1 - s) * s * ctrl + s**2 * p1


def _sync_ends(ends_at: dict[int, list[_End]], road: _Road) -> None:
    for node in (road.a, road.b):
        for end in ends_at[node]:
            if end.road is road:
                end.at_start = node == road.a


def _can_be_one_way(ends_at: dict[int, list[_End]], road: _Road) -> bool:
    """Every node keeps, for each incoming road, an outgoing road other than it."""
    for node in (road.a, road.b):
        ends = ends_at[node]
        for e_in in ends:
            if not _has_in(e_in):
                continue
            if not any(e_out.road is not e_in.road and _has_out(e_out) for e_out in ends):
                return False
    return True


def _has_in(end: _End) -> bool:
    """Lanes arrive at the node through this end."""
    return end.road.nb > 0 if end.at_start else end.road.nf > 0


def _has_out(end: _End) -> bool:
    return end.road.nf > 0 if end.at_start else end.road.nb > 0


class _Ids:
    def __init__(self, base: int) -> None:
        self.next = base

    def __call__(self) -> int:
        self.next += 1
        return self.next


def _random_roads(cfg: GenerateConfig, nodes: np.ndarray, edges: list[tuple[int, int]],
                  rng: np.random.Generator) -> list[_Road]:
    """One road per grid edge: its curve (straight or bulged), lanes per direction, lane width,
    shoulder, centre and edge marks, drawn from ``rng`` (first every road's curve, then the rest)."""
    roads: list[_Road] = []
    for k, (u, v) in enumerate(edges):
        curved = rng.random() < cfg.curved_fraction
        bulge = float(rng.uniform(0.05, 0.1) * rng.choice([-1, 1])) if curved else 0.0
        roads.append(_Road(id=k, a=u, b=v, curve=_curve(nodes[u], nodes[v], bulge), curved=curved))
    lo, hi = cfg.lanes_per_direction
    for road in roads:
        road.nf = int(rng.integers(lo, hi + 1))
        road.nb = road.nf if rng.random() < 0.7 else int(rng.integers(lo, hi + 1))
        road.width = float(rng.uniform(*cfg.lane_width_m))
        road.shoulder = float(rng.uniform(0.3, 1.2))
        road.centre_mark = DOUBLE_SOLID_YELLOW if rng.random() < cfg.double_yellow_probability else SOLID_YELLOW
        road.edge_mark = SOLID_WHITE if rng.random() < cfg.edge_line_probability else NONE
    return roads


def _one_way_roads(roads: list[_Road], ends_at: dict[int, list[_End]], cfg: GenerateConfig,
                   rng: np.random.Generator) -> None:
    """Make ``cfg.one_way_fraction`` of the roads one-way (either direction), where the junctions
    at both ends still let traffic through (:func:`_can_be_one_way`)."""
    hi = cfg.lanes_per_direction[1]
    for road in roads:
        if rng.random() >= cfg.one_way_fraction:
            continue
        saved = (road.a, road.b, road.curve, road.nf, road.nb)
        if rng.random() < 0.5:  # drive b -> a: swap the ends
            road.a, road.b, road.curve = road.b, road.a, road.curve[::-1].copy()
        road.nf = max(road.nf, road.nb, min(2, hi))
        road.nb = 0
        _sync_ends(ends_at, road)
        if not _can_be_one_way(ends_at, road):
            road.a, road.b, road.curve, road.nf, road.nb = saved
            _sync_ends(ends_at, road)


def _setbacks(ends_at: dict[int, list[_End]]) -> dict[tuple[int, bool], float]:
    """How far each road end stops short of its node (metres, by road id and end): enough for
    the other roads of the junction to pass at their angle, plus the corner radius."""
    setback: dict[tuple[int, bool], float] = {}
    for ends in ends_at.values():
        dirs = [e.outward_untrimmed() for e in ends]
        for i, e in enumerate(ends):
            need = e.half_extent() + 2.0
            for j, f in enumerate(ends):
                if i == j:
                    continue
                cos = float(np.clip(dirs[i] @ dirs[j], -1, 1))
                theta = np.arccos(cos)
                if theta > np.deg2rad(150):
                    continue
                theta = max(theta, np.deg2rad(30))
                need = max(need, f.half_extent() / np.sin(theta) + e.half_extent() / np.tan(theta))
            setback[(e.road.id, e.at_start)] = need + CORNER_RADIUS_M
    return setback


def _build_road(road: _Road, setback: dict[tuple[int, bool], float], cfg: GenerateConfig, rng: np.random.Generator,
                ids: _Ids, cross_ids: _Ids, lanes: dict[int, LaneSegment], paint: list[Paint],
                crossings: dict[int, PedCrossing], drivable: dict[int, DrivableArea], area_ids: _Ids) -> None:
    """A road between its setbacks: its lane segments and paint, its mid-block crossings
    and its drivable area.

    Raises:
        ConfigError: the blocks are too short for the road's lanes (naming ``generate.block_size_m``).
    """
    full = _RefLine(road.curve, straight=not road.curved)
    s0 = setback[(road.id, True)]
    s1 = full.length - setback[(road.id, False)]
    if s1 - s0 < 12.0:
        raise ConfigError(
            f"generate.block_size_m = {list(cfg.block_size_m)} is too small for roads of up to "
            f"{2 * cfg.lanes_per_direction[1]} lanes of {cfg.lane_width_m[1]} m; use larger blocks"
        )
    keep = (full.cum > s0) & (full.cum < s1)
    pts = np.concatenate([full.at(np.array([s0]), 0.0), full.points[keep], full.at(np.array([s1]), 0.0)])
    road.ref = _RefLine(pts, straight=not road.curved)
    _build_road_lanes(road, cfg, ids, lanes, paint)
    _midblock_crossings(road, cfg, rng, cross_ids, paint, crossings)
    da = _stroke(road.ref.at(road.ref.stations(0.0, road.ref.length, 3.0), road.left_ext + road.shoulder),
                 road.ref.at(road.ref.stations(0.0, road.ref.length, 3.0), -road.right_ext - road.shoulder))
    drivable[area_ids()] = DrivableArea(area_ids.next, da)


def generate_city(cfg: GenerateConfig, index: int, rng: np.random.Generator) -> CityMap:
    """Generate city number ``index`` from ``rng``.

    Returns:
        The city's lane segments, crossings, drivable areas, paint and terrain.
    """
    ground = GroundModel.random(rng, cfg.max_slope)
    origin = np.round(rng.uniform(500.0, 5000.0, 2), 0)
    nodes, edges = _grid(cfg, rng, origin)
    edges = _drop_edges(nodes, edges, cfg.drop_edge_fraction, rng)
    roads = _random_roads(cfg, nodes, edges, rng)
    ends_at: dict[int, list[_End]] = {n: [] for n in range(len(nodes))}
    for road in roads:
        ends_at[road.a].append(_End(road, True))
        ends_at[road.b].append(_End(road, False))
    _one_way_roads(roads, ends_at, cfg, rng)
    setback = _setbacks(ends_at)

    ids = _Ids((index + 1) * 10_000_000)
    lanes: dict[int, LaneSegment] = {}
    paint: list[Paint] = []
    crossings: dict[int, PedCrossing] = {}
    drivable: dict[int, DrivableArea] = {}
    cross_ids = _Ids((index + 1) * 10_000_000 + 5_000_000)
    area_ids = _Ids((index + 1) * 10_000_000 + 8_000_000)
    midblock_rng = np.random.default_rng(rng.integers(2**63))
    for road in roads:
        _build_road(road, setback, cfg, midblock_rng, ids, cross_ids, lanes, paint, crossings, drivable, area_ids)
    for node, ends in ends_at.items():
        _build_junction(node, ends, nodes, cfg, rng, ids, cross_ids, lanes, paint, crossings, drivable, area_ids)

    hotspots = origin + rng.uniform(0.15, 0.85, (cfg.hotspots_per_city, 2)) * cfg.city_size_m
    xy = np.concatenate([a.boundary for a in drivable.values()])
    bounds = (float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max()))
    city = CityMap(
        name=CITY_CODES[index], index=index, ground=ground, lanes=lanes, crossings=crossings,
        drivable_areas=drivable, paint=paint, hotspots=hotspots, bounds=bounds,
        junction_degrees=[len(ends) for ends in ends_at.values()],
    )
    logger.debug("city %s: %d lane segments, %d crossings, %d drivable areas", city.name, len(lanes), len(crossings), len(drivable))
    return city


def _pieces(length: float, target: float) -> NDArrayFloat:
    approach = min(APPROACH_LENGTH_M, length / 4)
    middle = length - 2 * approach
    n = max(1, int(round(middle / target)))
    return np.concatenate([[0.0], approach + np.linspace(0.0, middle, n + 1), [length]])


def _paint_line(ref: _RefLine, s0: float, s1: float, d: float, mark: str, paint: list[Paint]) -> None:
    if mark == NONE:
        return
    if mark == DOUBLE_SOLID_YELLOW:
        for side in (-1, 1):
            off = d + side * (DOUBLE_LINE_GAP_M + LINE_WIDTH_M * 0.8) / 2
            _paint_line(ref, s0, s1, off, "_THIN_YELLOW", paint)
        return
    width = LINE_WIDTH_M * (0.8 if mark == "_THIN_YELLOW" else 1.0)
    color = "yellow" if "YELLOW" in mark else "white"
    if mark == DASHED_WHITE:
        period = DASH_ON_M + DASH_OFF_M
        start = np.floor(s0 / period) * period
        intervals = [(max(a, s0), min(a + DASH_ON_M, s1)) for a in np.arange(start, s1, period)]
    else:
        intervals = [(s0, s1)]
    for a, b in intervals:
        if b - a < 0.2:
            continue
        s = ref.stations(a, b, 1.0)
        paint.append(Paint(_stroke(ref.at(s, d + width / 2), ref.at(s, d - width / 2)), color))


def _build_road_lanes(road: _Road, cfg: GenerateConfig, ids: _Ids, lanes: dict, paint: list) -> None:
    ref = road.ref
    st = _pieces(ref.length, cfg.segment_length_m)
    road.stations = st
    k_count = len(st) - 1
    road.fwd = [[ids() for _ in range(k_count)] for _ in range(road.nf)]
    road.bwd = [[ids() for _ in range(k_count)] for _ in range(road.nb)]

    def fwd_mark(k: int) -> str:  # between forward lanes: solid on the last piece before the junction
        return SOLID_WHITE if k == k_count - 1 else DASHED_WHITE

    def bwd_mark(k: int) -> str:  # backward lanes reach their junction at piece 0
        return SOLID_WHITE if k == 0 else DASHED_WHITE

    for k in range(k_count):
        s = ref.stations(st[k], st[k + 1], 3.0)
        for j in range(road.nf):
            dl, dr = road.fwd_offsets(j)
            if j == 0:
                lm = road.centre_mark if road.two_way else road.edge_mark
            else:
                lm = fwd_mark(k)
            rm = road.edge_mark if j == road.nf - 1 else fwd_mark(k)
            left_nb = road.fwd[j - 1][k] if j > 0 else (road.bwd[0][k] if road.two_way else None)
            right_nb = road.fwd[j + 1][k] if j < road.nf - 1 else None
            pred = [road.fwd[j][k - 1]] if k > 0 else []
            succ = [road.fwd[j][k + 1]] if k < k_count - 1 else []
            lanes[road.fwd[j][k]] = LaneSegment(
                road.fwd[j][k], ref.at(s, dl), ref.at(s, dr), lm, rm, False, pred, succ, left_nb, right_nb
            )
        for j in range(road.nb):
            dl, dr = road.bwd_offsets(j)
            lm = road.centre_mark if j == 0 else bwd_mark(k)
            rm = road.edge_mark if j == road.nb - 1 else bwd_mark(k)
            left_nb = road.bwd[j - 1][k] if j > 0 else road.fwd[0][k]
            right_nb = road.bwd[j + 1][k] if j < road.nb - 1 else None
            pred = [road.bwd[j][k + 1]] if k < k_count - 1 else []
            succ = [road.bwd[j][k - 1]] if k > 0 else []
            sr = s[::-1]
            lanes[road.bwd[j][k]] = LaneSegment(
                road.bwd[j][k], ref.at(sr, dl), ref.at(sr, dr), lm, rm, False, pred, succ, left_nb, right_nb
            )
        # paint each distinct boundary once, dashes phased by road station
        a, b = st[k], st[k + 1]
        if road.two_way:
            _paint_line(ref, a, b, 0.0, road.centre_mark, paint)
            for j in range(1, road.nf):
                _paint_line(ref, a, b, road.fwd_offsets(j)[0], fwd_mark(k), paint)
            for j in range(1, road.nb):
                _paint_line(ref, a, b, road.bwd_offsets(j)[0], bwd_mark(k), paint)
            _paint_line(ref, a, b, road.fwd_offsets(road.nf - 1)[1], road.edge_mark, paint)
            _paint_line(ref, a, b, road.bwd_offsets(road.nb - 1)[1], road.edge_mark, paint)
        else:
            _paint_line(ref, a, b, road.fwd_offsets(0)[0], road.edge_mark, paint)
            for j in range(1, road.nf):
                _paint_line(ref, a, b, road.fwd_offsets(j)[0], fwd_mark(k), paint)
            _paint_line(ref, a, b, road.fwd_offsets(road.nf - 1)[1], road.edge_mark, paint)


def _end_lanes(end: _End, lanes: dict) -> tuple[list[LaneSegment], list[LaneSegment]]:
    """(incoming, outgoing) lane segments at a road end, each ordered leftmost first."""
    road = end.road
    if end.at_start:
        incoming = [lanes[ids[0]] for ids in road.bwd]
        outgoing = [lanes[ids[0]] for ids in road.fwd]
    else:
        incoming = [lanes[ids[-1]] for ids in road.fwd]
        outgoing = [lanes[ids[-1]] for ids in road.bwd]
    return incoming, outgoing


def _end_frame(end: _End) -> tuple[NDArrayFloat, NDArrayFloat, NDArrayFloat]:
    """(mouth centre, outward unit vector, outward-left unit normal) of a trimmed road end."""
    ref = end.road.ref
    if end.at_start:
        p = ref.at(np.array([0.0]), 0.0)[0]
        u = ref.tangent(0.0)
    else:
        p = ref.at(np.array([ref.length]), 0.0)[0]
        u = -ref.tangent(ref.length)
    n = np.array([-u[1], u[0]])
    return p, u, n


def _end_corners(end: _End) -> tuple[NDArrayFloat, NDArrayFloat]:
    """(outward-right kerb corner, outward-left kerb corner) of a road end."""
    road, ref = end.road, end.road.ref
    left = road.left_ext + road.shoulder
    right = road.right_ext + road.shoulder
    if end.at_start:
        return ref.at(np.array([0.0]), -right)[0], ref.at(np.array([0.0]), left)[0]
    return ref.at(np.array([ref.length]), left)[0], ref.at(np.array([ref.length]), -right)[0]


def _turn(u_in_travel: NDArrayFloat, u_out: NDArrayFloat) -> str | None:
    ang = np.degrees(np.arctan2(u_in_travel[0] * u_out[1] - u_in_travel[1] * u_out[0], u_in_travel @ u_out))
    if abs(ang) > 150:
        return None
    if ang > 35:
        return "left"
    if ang < -35:
        return "right"
    return "straight"


def _build_junction(node, ends, nodes, cfg, rng, ids, cross_ids, lanes, paint, crossings, drivable, area_ids) -> None:
    """The junction at a grid node: connector lanes between its road ends, its drivable area
    and, where three or more roads meet, crossings and stop lines on the approaches."""
    frames = [_end_frame(e) for e in ends]
    for i in range(len(ends)):
        _connect_lanes(i, ends, frames, lanes, ids)
    drivable[area_ids()] = DrivableArea(area_ids.next, _junction_area(ends, frames))
    if len(ends) < 3:
        return
    for e in ends:
        _approach_paint(e, cfg, rng, cross_ids, lanes, paint, crossings)


def _connect_lanes(i: int, ends: list[_End], frames: list, lanes: dict[int, LaneSegment], ids: _Ids) -> None:
    """Connector lanes from the lanes entering the junction at end ``i`` to the ends they may
    turn into: straight from every lane, left from the leftmost, right from the rightmost (a lane
    without a move takes the nearer turn); Hermite curves between the lane boundaries."""
    incoming, _ = _end_lanes(ends[i], lanes)
    if not incoming:
        return
    travel_in = -frames[i][1]
    moves: dict[str, list[int]] = {"left": [], "right": [], "straight": []}
    for j, e_out in enumerate(ends):
        if j == i or not _end_lanes(e_out, lanes)[1]:
            continue
        kind = _turn(travel_in, frames[j][1])
        if kind is not None:
            moves[kind].append(j)
    n_in = len(incoming)
    for li, lane in enumerate(incoming):
        allowed = [("straight", j) for j in moves["straight"]]
        if li == 0:
            allowed += [("left", j) for j in moves["left"]]
        if li == n_in - 1:
            allowed += [("right", j) for j in moves["right"]]
        if not allowed:
            kind = "left" if (li < n_in / 2 and moves["left"]) or not moves["right"] else "right"
            allowed = [(kind, j) for j in moves[kind]]
        for kind, j in allowed:
            outgoing = _end_lanes(ends[j], lanes)[1]
            lo = {"straight": min(li, len(outgoing) - 1), "left": 0, "right": len(outgoing) - 1}[kind]
            target = outgoing[lo]
            t_in = _unit(lane.left[-1] - lane.left[-2])
            t_out = _unit(target.left[1] - target.left[0])
            chord = np.linalg.norm(target.centerline[0] - lane.centerline[-1])
            num = max(4, int(np.ceil(chord / 2.5)) + 1)
            left = _hermite(lane.left[-1], t_in, target.left[0], t_out, num)
            right = _hermite(lane.right[-1], t_in, target.right[0], t_out, num)
            cid = ids()
            lanes[cid] = LaneSegment(cid, left, right, NONE, NONE, True, [lane.id], [target.id])
            lane.successors.append(cid)
            target.predecessors.append(cid)


def _junction_area(ends: list[_End], frames: list) -> NDArrayFloat:
    """(K, 2) outline of the junction's drivable area: the road mouths joined by rounded kerb
    corners (counter-clockwise, not closed)."""
    order = np.argsort([np.arctan2(f[1][1], f[1][0]) for f in frames])
    ring: list[NDArrayFloat] = []
    for a_pos, ia in enumerate(order):
        ib = order[(a_pos + 1) % len(order)]
        right_a, left_a = _end_corners(ends[ia])
        ua = frames[ia][1]
        ring += [right_a, right_a + 0.5 * ua, left_a + 0.5 * ua, left_a]
        right_b, _ = _end_corners(ends[ib])
        ub = frames[ib][1]
        # corner where the two kerb lines meet: left_a + s*ua == right_b + t*ub
        mat = np.stack([ua, -ub], axis=1)
        if len(order) > 1 and abs(np.linalg.det(mat)) > 1e-3:
            s, t = np.linalg.solve(mat, right_b - left_a)
            if 0 < s < 40 and 0 < t < 40:
                ctrl = left_a + s * ua
                w = np.linspace(0, 1, 8)[1:-1, None]
                ring += list((1 - w) ** 2 * left_a + 2 * (1 - w) * w * ctrl + w**2 * right_b)
    poly = Polygon(np.array(ring))
    if not poly.is_valid:
        poly = shapely.convex_hull(poly)
    poly = shapely.geometry.polygon.orient(poly, 1.0)
    return np.asarray(poly.exterior.coords)[:-1]


def _approach_paint(e: _End, cfg: GenerateConfig, rng: np.random.Generator, cross_ids: _Ids,
                    lanes: dict[int, LaneSegment], paint: list[Paint], crossings: dict[int, PedCrossing]) -> None:
    """On a road's approach to a junction: a pedestrian crossing (``cfg.crossing_probability``)
    with its bars, and the stop line across the incoming lanes (behind the crossing)."""
    road, ref = e.road, e.road.ref
    depth = float(rng.uniform(3.0, 4.5))
    has_crossing = rng.random() < cfg.crossing_probability
    sign = 1.0 if e.at_start else -1.0
    base = 0.0 if e.at_start else ref.length
    gap = 1.0
    if has_crossing:
        _add_crossing(road, base + sign * gap, base + sign * (gap + depth), cross_ids, paint, crossings)
        stop_at = base + sign * (gap + depth + 1.0 + STOP_LINE_WIDTH_M / 2)
    else:
        stop_at = base + sign * (gap + STOP_LINE_WIDTH_M / 2)
    incoming = _end_lanes(e, lanes)[0]
    if incoming:
        if e.at_start:
            d0, d1 = 0.0, road.nb * road.width
        else:
            top = 0.0 if road.two_way else road.nf * road.width / 2
            d0, d1 = top - road.nf * road.width, top
        s = np.array([stop_at - STOP_LINE_WIDTH_M / 2, stop_at + STOP_LINE_WIDTH_M / 2])
        paint.append(Paint(_stroke(ref.at(s, np.full(2, d1)), ref.at(s, np.full(2, d0))), "white"))


def _midblock_crossings(road: _Road, cfg: GenerateConfig, rng: np.random.Generator, cross_ids: _Ids,
                        paint: list[Paint], crossings: dict[int, PedCrossing]) -> None:
    """Mid-block crossings of a road: its length between the approach zones (the junction
    crossing and stop line at either end) is cut into slots of about
    ``cfg.midblock_crossing_spacing_m``; each slot gets a crossing with probability
    ``cfg.midblock_crossing_probability``, at a random station of its middle half."""
    lo, hi = MIDBLOCK_CLEARANCE_M, road.ref.length - MIDBLOCK_CLEARANCE_M
    n_slots = int((hi - lo) // cfg.midblock_crossing_spacing_m)
    if n_slots < 1:
        return
    width = (hi - lo) / n_slots
    for k in range(n_slots):
        if rng.random() >= cfg.midblock_crossing_probability:
            continue
        depth = float(rng.uniform(3.0, 4.5))
        s_near = lo + width * (k + float(rng.uniform(0.25, 0.75))) - depth / 2
        _add_crossing(road, s_near, s_near + depth, cross_ids, paint, crossings)


def _add_crossing(road: _Road, s_near: float, s_far: float, cross_ids: _Ids, paint: list[Paint],
                  crossings: dict[int, PedCrossing]) -> None:
    """A pedestrian crossing across the whole road (kerb to kerb) between stations ``s_near``
    and ``s_far`` of its reference line, with its zebra bars."""
    ref = road.ref
    left = road.left_ext + road.shoulder
    right = road.right_ext + road.shoulder
    e1 = ref.at(np.array([s_near, s_near]), np.array([-right, left]))
    e2 = ref.at(np.array([s_far, s_far]), np.array([-right, left]))
    cid = cross_ids()
    crossings[cid] = PedCrossing(cid, e1, e2)
    d = -right + 0.3
    s = np.array([min(s_near, s_far), max(s_near, s_far)])
    while d + CROSSWALK_BAR_M < left - 0.3:
        paint.append(Paint(_stroke(ref.at(s, d + CROSSWALK_BAR_M), ref.at(s, d)), "white"))
        d += CROSSWALK_BAR_M + CROSSWALK_GAP_M


def _unit(v: NDArrayFloat) -> NDArrayFloat:
    return v / max(float(np.linalg.norm(v)), 1e-9)
