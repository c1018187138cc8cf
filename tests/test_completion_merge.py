"""The merge of per-sample pieces into one city-frame map: clustering, fused geometry, scores."""

from __future__ import annotations

import numpy as np
import pytest
import shapely

from m3tr.completion.config import CompleteConfig
from m3tr.completion.merge import MergeConfig, Piece, merge_pieces, patch_polygon
from m3tr.config import from_dict
from m3tr.datasets.instances import clip_polylines, enumerate_paths
from m3tr.errors import ConfigError
from m3tr.evaluation.chamfer import chamfer_distance
from m3tr.geometry import resample_polyline

X_RANGE, Y_RANGE = (-30.0, 30.0), (-15.0, 15.0)


def _pose(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    pose[:2, 3] = (x, y)
    return pose


def _seen(points: np.ndarray, pose: np.ndarray, closed: bool = False) -> list[np.ndarray]:
    """The city-frame pieces of ``points`` inside the patch of ``pose`` (the label clipper)."""
    ego = (points - pose[:3, 3]) @ pose[:3, :3]
    out = clip_polylines(ego, np.array([0, len(ego)]), np.array([closed]), (X_RANGE[0], Y_RANGE[0], X_RANGE[1], Y_RANGE[1]))
    return [p @ pose[:3, :3].T + pose[:3, 3] for p in out.pieces]


def _line(x0: float, x1: float, y: float, n: int = 41) -> np.ndarray:
    return np.stack([np.linspace(x0, x1, n), np.full(n, y), np.zeros(n)], axis=1)


def test_pieces_of_one_long_line_merge_into_its_seen_extent():
    truth = _line(0.0, 200.0, 5.0)
    poses = [_pose(50.0), _pose(80.0), _pose(110.0)]
    pieces = [Piece("divider_solid", "predicted", s, _seen(truth, p)[0], False, k)
              for k, (p, s) in enumerate(zip(poses, (0.9, 0.8, 0.7)))]
    merged = merge_pieces(pieces, [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses])
    assert len(merged) == 1
    m = merged[0]
    assert (m.n_samples, m.n_members, m.closed) == (3, 3, False)
    assert m.points[:, 0].min() == pytest.approx(20.0, abs=1.0) and m.points[:, 0].max() == pytest.approx(140.0, abs=1.0)
    np.testing.assert_allclose(m.points[:, 1], 5.0, atol=1e-9)
    assert (np.diff(m.points[:, 0]) > 0).all()  # in order along the anchor
    assert m.score == pytest.approx(0.8 * 3 / (3 + MergeConfig().score_samples))  # every sample saw it and predicted it


def test_reversed_and_parallel_pieces():
    poses = [_pose(0.0), _pose(5.0)]
    patches = [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses]
    a = Piece("boundary", "predicted", 0.9, _line(-20.0, 20.0, 0.0), False, 0)
    b = Piece("boundary", "predicted", 0.8, _line(25.0, -10.0, 0.1), False, 1)  # reversed, 10 cm off, cut short
    c = Piece("boundary", "predicted", 0.7, _line(-20.0, 20.0, 3.5), False, 1)  # the next line
    merged = merge_pieces([a, b, c], patches)
    assert sorted(m.n_members for m in merged) == [1, 2]
    pair = next(m for m in merged if m.n_members == 2)
    assert pair.points[:, 0].min() == pytest.approx(-20.0, abs=1.0) and pair.points[:, 0].max() == pytest.approx(25.0, abs=1.0)


def test_a_branch_that_parts_is_another_element():
    """A turning centerline path shares 40 m with a straight one, then parts: two elements."""
    poses = [_pose(0.0), _pose(4.0)]
    patches = [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses]
    straight = _line(-30.0, 30.0, 0.0)
    turn = np.vstack([_line(-30.0, 10.0, 0.0, 21), [[10.0 + 2.0 * k, 2.5 * k, 0.0] for k in range(1, 6)]])
    for first, second in ((straight, turn), (turn, straight)):
        merged = merge_pieces([Piece("centerline", "predicted", 0.8, first, False, 0),
                               Piece("centerline", "predicted", 0.8, second, False, 1)], patches)
        assert len(merged) == 2


def test_merge_does_not_depend_on_scores():
    """The same pieces with other scores give the same clusters and geometry (time order)."""
    truth = [_line(-100.0, 100.0, y) for y in (0.0, 3.5, 7.0)]
    poses = [_pose(x) for x in np.arange(-60.0, 61.0, 10.0)]
    patches = [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses]
    pieces = [Piece("divider_dashed", "predicted", 0.5, piece, False, k)
              for k, pose in enumerate(poses) for line in truth for piece in _seen(line, pose)]
    rng = np.random.default_rng(0)
    other = [Piece(p.cls, p.source, float(rng.uniform(0.2, 0.9)), p.points, p.closed, p.sample) for p in pieces]
    a, b = merge_pieces(pieces, patches), merge_pieces(other, patches)
    assert len(a) == len(b) == 3
    for ea in a:
        eb = min(b, key=lambda e: abs(np.median(e.points[:, 1]) - np.median(ea.points[:, 1])))
        np.testing.assert_allclose(ea.points, eb.points, atol=1e-9)


def test_fused_geometry_is_score_weighted():
    patches = [patch_polygon(_pose(0.0), X_RANGE, Y_RANGE)] * 2
    a = Piece("centerline", "predicted", 0.9, _line(-20.0, 20.0, 0.0), False, 0)
    b = Piece("centerline", "predicted", 0.3, _line(-20.0, 20.0, 0.4), False, 1)
    (m,) = merge_pieces([a, b], patches)
    np.testing.assert_allclose(m.points[:, 1], 0.4 * 0.3 / 1.2, atol=1e-9)


def test_rings_align_start_and_orientation():
    square = np.array([[10.0, -6.0, 0.0], [14.0, -6.0, 0.0], [14.0, 6.0, 0.0], [10.0, 6.0, 0.0]])
    other = (square[[2, 1, 0, 3]] + [0.2, 0.0, 0.0])  # another start, reversed, 20 cm off
    poses = [_pose(0.0), _pose(3.0)]
    pieces = [Piece("ped_crossing", "predicted", 0.6, square, True, 0),
              Piece("ped_crossing", "predicted", 0.6, other, True, 1)]
    (m,) = merge_pieces(pieces, [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses])
    assert m.closed and m.n_members == 2
    fused = shapely.Polygon(m.points[:, :2])
    assert fused.symmetric_difference(shapely.Polygon(square[:, :2] + [0.1, 0.0])).area < 0.5


def test_sources_are_merged_apart_and_prior_scores_one():
    patches = [patch_polygon(_pose(0.0), X_RANGE, Y_RANGE)]
    line = _line(-20.0, 20.0, 2.0)
    merged = merge_pieces([Piece("divider_dashed", "prior", 1.0, line, False, 0, (7,)),
                           Piece("divider_dashed", "predicted", 0.5, line + [0, 0.1, 0], False, 0)], patches)
    one = 0.5 / (1 + MergeConfig().score_samples)  # one sample saw it
    assert [(m.source, m.score, m.lanelet_ids) for m in merged] == [("prior", 1.0, (7,)), ("predicted", one, ())]


def test_score_counts_samples_that_saw_it_without_predicting_it():
    truth = _line(-20.0, 20.0, 0.0)
    poses = [_pose(0.0), _pose(2.0), _pose(4.0), _pose(300.0)]  # the last patch is far away
    patches = [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses]
    (m,) = merge_pieces([Piece("boundary", "predicted", 0.6, truth, False, 0)], patches, MergeConfig(score_samples=0.0))
    assert m.score == pytest.approx(0.6 / 3)
    assert merge_pieces([Piece("boundary", "predicted", 0.05, truth, False, 0)], patches) == []  # below threshold


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """The evaluation's Chamfer distance (both resampled to its 100 points by arc length)."""
    return chamfer_distance(resample_polyline(a, 100), resample_polyline(b, 100))


def test_consecutive_clusters_of_a_centerline_chain_into_one_path():
    """The model puts a lane 1.2 m aside from sample 3 on: two clusters (1.2 m > chamfer_m) that
    follow each other are chained into one element of the whole length, which matches the long
    ground-truth path within the AP thresholds where neither cluster did."""
    truth = _line(0.0, 200.0, 0.0, 201)
    poses = [_pose(x) for x in (30.0, 60.0, 90.0, 120.0, 150.0, 170.0)]
    patches = [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses]
    pieces = [Piece("centerline", "predicted", 0.5, piece + [0.0, 1.2 if k >= 3 else 0.0, 0.0], False, k)
              for k, pose in enumerate(poses) for piece in _seen(truth, pose)]
    merged = merge_pieces(pieces, patches)
    assert len(merged) == 1
    (m,) = merged
    assert (m.n_samples, m.n_members) == (6, 6)
    assert m.points[0, 0] == pytest.approx(0.0, abs=1.0) and m.points[-1, 0] == pytest.approx(200.0, abs=1.0)
    assert _chamfer(m.points, truth) < 1.0
    apart = merge_pieces(pieces, patches, MergeConfig(chain_chamfer_m=1.0))  # 1.2 m: not the same lane here
    assert len(apart) == 2 and min(_chamfer(e.points, truth) for e in apart) > 1.5


def test_a_fork_is_not_chained_across():
    """A divider that forks chains into neither branch; a centerline path that forks gives one
    path into each branch, each from the start of the trunk, and none from one branch into the other.
    (The three pieces come from one sample: three elements of it.)"""
    patches = [patch_polygon(_pose(0.0), (-100.0, 100.0), (-50.0, 50.0))]
    trunk = _line(-60.0, 0.0, 0.0, 61)
    left = np.array([[k * np.cos(0.25), k * np.sin(0.25), 0.0] for k in range(41)])  # from its end, 14 degrees off
    right = left * [1.0, -1.0, 1.0]
    for cls in ("divider_dashed", "centerline"):
        pieces = [Piece(cls, "predicted", 0.5, p, False, 0) for p in (trunk, left, right)]
        merged = merge_pieces(pieces, patches)
        if cls == "divider_dashed":
            assert len(merged) == 3
            continue
        assert len(merged) == 2
        for m, branch in zip(sorted(merged, key=lambda e: e.points[-1, 1]), (right, left)):
            assert m.points[0, 0] == pytest.approx(-60.0, abs=0.5)
            np.testing.assert_allclose(m.points[-1], branch[-1], atol=1e-6)
            assert m.n_members == 2  # the trunk and its branch, not the other branch


def test_a_divider_cut_in_two_chains_either_way_round():
    """The model gives one divider as two queries of one sample (never one cluster), the second
    reversed, 30 cm aside and overlapping the first by 1 m: one element."""
    patches = [patch_polygon(_pose(0.0), X_RANGE, Y_RANGE)]
    a = Piece("divider_solid", "predicted", 0.5, _line(-28.0, 2.0, 0.0), False, 0)
    b = Piece("divider_solid", "predicted", 0.5, _line(29.0, 1.0, 0.3), False, 0)
    (m,) = merge_pieces([a, b], patches)
    assert sorted([m.points[0, 0], m.points[-1, 0]]) == pytest.approx([-28.0, 29.0])
    assert (m.n_samples, m.n_members) == (1, 2)


def test_exact_pieces_chain_into_the_root_to_leaf_paths_of_the_seen_lane_graph():
    """The dropped prior elements are the benchmark's centerline paths, cut per patch: merged,
    they are the root-to-leaf paths of the lane graph within the union of the patches (every
    path from its root, also a turning path first seen in a later patch)."""
    lanes = {
        1: _line(-200.0, 0.0, 0.0, 201),
        2: _line(0.0, 200.0, 0.0, 201),
        3: np.array([[float(k), 0.1 * k ** 2 / 4, 0.0] for k in range(0, 61)]),  # turns off at x = 0
    }
    succ, pred = {1: [2, 3]}, {2: [1], 3: [1]}
    poses = [_pose(x) for x in np.arange(-150.0, 151.0, 10.0)]
    patches = [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses]

    def path_points(path: list[int]) -> np.ndarray:
        return np.vstack([lanes[lid] if n == 0 else lanes[lid][1:] for n, lid in enumerate(path)])

    pieces = []
    for k, pose in enumerate(poses):  # per sample: the paths clipped to the patch, near-duplicates removed
        kept: list[np.ndarray] = []
        for path in enumerate_paths(set(lanes), succ, pred, 64, np.inf)[0]:
            for piece in _seen(path_points(path), pose):
                sig = resample_polyline(piece[:, :2], 20)
                if all(np.abs(resample_polyline(q[:, :2], 20) - sig).max() >= 0.5 for q in kept):
                    kept.append(piece)
        pieces += [Piece("centerline", "prior", 1.0, p, False, k) for p in kept]
    region = shapely.union_all(patches)
    truth = [np.asarray(shapely.intersection(shapely.LineString(path_points(p)[:, :2]), region).coords)
             for p in ([1, 2], [1, 3])]
    merged = merge_pieces(pieces, patches)
    assert len(merged) == 2

    def apart(a: np.ndarray, b: np.ndarray) -> float:  # the farthest point of either from the other
        return max(shapely.distance(shapely.points(p[:, :2]), shapely.LineString(q[:, :2])).max() for p, q in ((a, b), (b, a)))

    for t in truth:
        assert not np.isnan(t).any() and min(apart(t, m.points) for m in merged) < 0.1


def test_confidence_grows_with_the_samples_that_saw_it():
    """The same per-sample score from more samples (each of which saw the element) scores higher."""
    truth = _line(-20.0, 20.0, 0.0)
    scores = []
    for n in (1, 2, 4, 8):
        poses = [_pose(0.5 * k) for k in range(n)]
        pieces = [Piece("divider_dashed", "predicted", 0.5, truth, False, k) for k in range(n)]
        (m,) = merge_pieces(pieces, [patch_polygon(p, X_RANGE, Y_RANGE) for p in poses])
        scores.append(m.score)
    assert scores == sorted(scores) and len(set(scores)) == 4
    assert scores[-1] == pytest.approx(0.5 * 8 / (8 + MergeConfig().score_samples))


def test_merge_config_checks_values():
    with pytest.raises(ConfigError, match=r"^chamfer_m: must be > 0.0, got 0.0$"):
        MergeConfig(chamfer_m=0.0)
    with pytest.raises(ConfigError, match=r"score_threshold: must be in \[0.0, 1.0\], got 1.5"):
        MergeConfig(score_threshold=1.5)
    with pytest.raises(ConfigError, match=r"^chain_angle_deg: must be in \[0.0, 90.0\], got 120.0$"):
        MergeConfig(chain_angle_deg=120.0)
    with pytest.raises(ConfigError, match=r"^params.yaml:complete.merge.max_gap_m: must be > 0.0, got -1.0$"):
        from_dict(CompleteConfig, {"merge": {"max_gap_m": -1.0}}, "params.yaml:complete")
    with pytest.raises(ConfigError, match=r"^params.yaml:complete.cases: case names must not repeat"):
        from_dict(CompleteConfig, {"cases": [{"name": "a"}, {"name": "a"}]}, "params.yaml:complete")
    with pytest.raises(ConfigError, match=r"^params.yaml:complete.cases\[0\].drop.classes: unknown class\(es\) \['lanes'\]"):
        from_dict(CompleteConfig, {"cases": [{"name": "a", "drop": {"classes": ["lanes"]}}]}, "params.yaml:complete")
