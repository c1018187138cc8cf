"""The outputs of a completion, written together into one folder (atomically: all or none).

=====================  ==========================================================
``completed_map.parquet``  the merged map (schema ``completed_map``, city frame)
``local_maps.parquet``     every sample's completed local map (schema ``local_maps``, ego frame)
``completed_map.geojson``  the merged map; WGS84 ``[lon, lat, z]`` when the map frame has an
                           origin, else map-frame metres (``"m3tr:frame": "map"``)
``completed_map.osm``      the merged *predicted* elements with at least ``min_score`` as
                           Lanelet2 linestrings tagged by :data:`m3tr.maps.tags.CLASS_TAGS`
                           (plus ``m3tr:score``, ``m3tr:n_samples``), to open beside the prior
``updated_map.osm``        the prior's Lanelet2 map updated: outdated lanelets and linestrings
                           removed (or tagged ``m3tr:outdated=yes``, ``--update-mode tag``), the
                           kept ones with their ids and tags, the new elements of
                           ``completed_map.osm`` added (:mod:`m3tr.maps.update`)
``completed_map.png``      prior, predicted (``min_score``, over the dropped prior elements in
                           grey) and merged map side by side
``summary.json``           counts, the map's tag report, parameters
=====================  ==========================================================

With ``--detect-changes`` two more (:data:`CHANGE_OUTPUTS`):

=====================  ==========================================================
``prior_changes.parquet``  every prior element of every sample with its outdated score and
                           decision (schema ``prior_changes``, ego frame; ``change``:
                           ``outdated``, ``current``, ``dropped`` by the user, ``not_scored``)
``changes.geojson``        the scored prior elements of every sample in the map frame with
                           ``m3tr:change`` (``outdated`` / ``current``) and ``m3tr:change_score``
=====================  ==========================================================

The lanelets of the elements judged outdated (centerlines, dividers, crossings: their own
lanelets) are outdated in ``updated_map.osm`` as the user's ``--drop-ids`` are.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import numpy as np
import pyarrow as pa

from m3tr.completion.merge import MergedElement
from m3tr.completion.pipeline import CompletionResult
from m3tr.constants import CLASSES
from m3tr.io import atomic_dir, write_json
from m3tr.maps.geo import PLACEHOLDER_ORIGIN, GeoOrigin, av2_city_origin
from m3tr.maps.lanelet2_osm import polylines_to_lanelet_map, write_osm
from m3tr.maps.tags import CLASS_TAGS
from m3tr.schema import POINTS_TYPE, write_table

log = logging.getLogger(__name__)

#: Predicted elements below this merged score are left out of the OSM file and the figure.
DEFAULT_MIN_SCORE = 0.3


def _points_array(points: list[np.ndarray]) -> pa.Array:
    return pa.array([np.asarray(p, dtype=np.float32).reshape(-1, 3).tolist() for p in points], type=POINTS_TYPE)


def local_maps_table(result: CompletionResult) -> pa.Table:
    """Every completed sample's local map: its kept prior elements and the model's elements (ego frame)."""
    cols: dict[str, list] = {k: [] for k in ("sample_id", "timestamp_ns", "source", "cls", "score", "points", "closed",
                                             "lanelet_ids")}

    def add(sid, ts, source, cls, score, pts, closed, lanelets):
        for key, value in zip(cols, (sid, ts, source, cls, score, pts, closed, lanelets)):
            cols[key].append(value)

    for sid, ts, pr, pd in zip(result.samples.sample_ids, result.samples.timestamps_ns.tolist(), result.priors,
                               result.predictions):
        if pd is None:
            continue
        for inst in pr.kept:
            add(sid, ts, "prior", inst.cls, 1.0, inst.points, inst.closed, list(inst.lanelet_ids))
        for label, score, pts in zip(pd.labels.tolist(), pd.scores.tolist(), pd.points):
            cls = CLASSES[label]
            add(sid, ts, "predicted", cls, score, pts, cls == "ped_crossing", [])
    return pa.table({
        "sample_id": pa.array(cols["sample_id"], pa.string()),
        "timestamp_ns": pa.array(cols["timestamp_ns"], pa.int64()),
        "source": pa.array(cols["source"], pa.string()),
        "cls": pa.array(cols["cls"], pa.string()),
        "score": pa.array(cols["score"], pa.float32()),
        "points": _points_array(cols["points"]),
        "closed": pa.array(cols["closed"], pa.bool_()),
        "lanelet_ids": pa.array(cols["lanelet_ids"], pa.list_(pa.int64())),
    })


def completed_map_table(elements: list[MergedElement]) -> pa.Table:
    """The merged map as a ``completed_map`` table (``element_id`` = position in ``elements``)."""
    return pa.table({
        "element_id": pa.array(np.arange(len(elements), dtype=np.int32)),
        "cls": pa.array([e.cls for e in elements], pa.string()),
        "source": pa.array([e.source for e in elements], pa.string()),
        "score": pa.array([e.score for e in elements], pa.float32()),
        "n_samples": pa.array([e.n_samples for e in elements], pa.int32()),
        "n_members": pa.array([e.n_members for e in elements], pa.int32()),
        "points": _points_array([e.points for e in elements]),
        "closed": pa.array([e.closed for e in elements], pa.bool_()),
        "lanelet_ids": pa.array([list(e.lanelet_ids) for e in elements], pa.list_(pa.int64())),
    })


def geojson(elements: list[MergedElement], origin: GeoOrigin | None) -> dict:
    """A GeoJSON FeatureCollection of the merged map (crossings as polygons, the rest as lines)."""
    features = []
    for i, e in enumerate(elements):
        pts = np.asarray(e.points, dtype=np.float64)
        xy = origin.to_wgs84(pts[:, :2]) if origin is not None else pts[:, :2]
        coords = np.column_stack([xy, pts[:, 2]]).round(9 if origin is not None else 4).tolist()
        if e.closed:
            geometry = {"type": "Polygon", "coordinates": [coords + coords[:1]]}
        else:
            geometry = {"type": "LineString", "coordinates": coords}
        features.append({
            "type": "Feature", "id": i, "geometry": geometry,
            "properties": {"cls": e.cls, "source": e.source, "score": round(float(e.score), 4),
                           "n_samples": e.n_samples, "n_members": e.n_members, "lanelet_ids": list(e.lanelet_ids)},
        })
    out: dict = {"type": "FeatureCollection", "features": features}
    if origin is None:
        out["m3tr:frame"] = "map (metres, x east, y north; no geographic origin given)"
    else:
        out["m3tr:origin"] = [origin.lat_deg, origin.lon_deg]
    return out


def osm_origin(result: CompletionResult) -> GeoOrigin:
    """The origin the OSM file is written with: the map's, the AV2 city's, else the placeholder."""
    return result.prior.origin or av2_city_origin(result.samples.city) or PLACEHOLDER_ORIGIN


def write_figure(result: CompletionResult, path: Path, min_score: float) -> None:
    """Prior, predicted and merged map of the log side by side (city frame, the ego path in grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from m3tr.viz import CLASS_STYLE

    prior = [e for e in result.merged if e.source == "prior"]
    predicted = [e for e in result.merged if e.source == "predicted" and e.score >= min_score]
    panels = [("prior (kept)", prior), (f"predicted (score >= {min_score:g})", predicted), ("completed", prior + predicted)]
    xy = np.concatenate([np.asarray(p.exterior.coords) for p in result.patches])
    lo, hi = xy.min(0), xy.max(0)
    aspect = (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0)
    fig, axes = plt.subplots(1, 3, figsize=(15, max(3.5, min(12.0, 5.0 * aspect))), squeeze=False)
    ego = result.samples.city_from_ego[:, :2, 3]
    for k, (ax, (title, elements)) in enumerate(zip(axes[0], panels)):
        seen: set[str] = set()
        if k == 1:  # what was dropped, beside what was predicted
            for i, e in enumerate(result.dropped):
                pts = np.vstack([e.points, e.points[:1]]) if e.closed else e.points
                ax.plot(pts[:, 0], pts[:, 1], color="0.6", linewidth=3.0, alpha=0.45, zorder=1,
                        label="dropped from the prior" if i == 0 else None)
        for e in elements:
            colour, style = CLASS_STYLE[e.cls]
            pts = np.vstack([e.points, e.points[:1]]) if e.closed else e.points
            alpha = 1.0 if e.source == "prior" else float(np.clip(0.35 + e.score, 0.35, 1.0))
            ax.plot(pts[:, 0], pts[:, 1], color=colour, linestyle=style, linewidth=1.4, alpha=alpha,
                    label=e.cls if e.cls not in seen else None)
            seen.add(e.cls)
        ax.plot(ego[:, 0], ego[:, 1], color="0.5", linewidth=2.5, alpha=0.5, label="ego path")
        ax.set_title(f"{title}: {len(elements)}")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, map frame)")
        ax.legend(loc="upper right", fontsize=7)
    axes[0][0].set_ylabel("y (m)")
    fig.suptitle(f"log {result.samples.log_id}: dropped {result.drop.describe()}; model {result.model_dir.name}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: The files of a completion folder, in the order of the module docstring.
OUTPUTS = ("completed_map.parquet", "local_maps.parquet", "completed_map.geojson", "completed_map.osm",
           "updated_map.osm", "completed_map.png", "summary.json")
#: The files a completion with change detection adds.
CHANGE_OUTPUTS = ("prior_changes.parquet", "changes.geojson")


def is_completion_folder(path: str | os.PathLike) -> bool:
    """``path`` is a folder a completion wrote: its ``summary.json`` lists exactly :data:`OUTPUTS`."""
    summary = Path(path) / "summary.json"
    try:
        data = json.loads(summary.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("outputs") in (list(OUTPUTS), list(OUTPUTS + CHANGE_OUTPUTS))


def nothing_predicted_warnings(summary: dict) -> list[str]:
    """Say why ``completed_map.osm`` holds no predicted element, when it holds none: how many
    per-sample pieces there were, how many reached the merge threshold and the output's
    ``--min-score``, and the highest score (instead of an empty file in silence)."""
    if summary["osm"]["elements"]:
        return []
    pieces = summary["pieces"]
    merged = sum(summary["merged"]["by_source"]["predicted"].values())
    threshold = summary["params"]["merge"]["score_threshold"]
    top = pieces.get("predicted_highest_score")
    return [f"completed_map.osm holds no predicted element: of {pieces['predicted']} per-sample predicted pieces "
            f"{pieces.get('predicted_kept', 0)} reached the merge threshold (complete.merge.score_threshold "
            f"{threshold:g}) and none of the {merged} merged elements reached --min-score "
            f"{summary['osm']['min_score']:g}; the highest piece score is "
            + ("none (no piece)" if top is None else f"{top:.3f}")
            + " (lower the thresholds to write weaker elements; the Parquet and GeoJSON outputs hold every merged one)"]


def updated_map(result: CompletionResult, rows: list, mode: str = "remove"):
    """The prior's Lanelet2 map updated by the completion (:mod:`m3tr.maps.update`): outdated
    primitives by the completion's drop, ``rows`` (the OSM rows of the new elements) added."""
    from m3tr.constants import CLASSES
    from m3tr.maps.update import outdated_primitives, scenario_lanelets, updated_lanelet_map
    from m3tr.scenarios.priors import PRIOR_CLASSES

    drop = result.drop
    classes = set(drop.classes)
    if drop.scenario in PRIOR_CLASSES:
        classes |= set(CLASSES) - set(PRIOR_CLASSES[drop.scenario])
    lmap = result.prior.elements.lanelet_map
    outdated = outdated_primitives(lmap, classes, drop.lanelet_ids)
    defined = [p for p in result.priors if p.defined]
    outdated.lanelets |= scenario_lanelets(drop.scenario, [p.labels.ego_lane_lanelet_ids or () for p in defined],
                                           [p.labels.ego_road_lanelet_ids or () for p in defined])
    outdated.lanelets |= detected_lanelets(result)
    return updated_lanelet_map(lmap, outdated, rows, mode)


def change_decisions(result: CompletionResult, sample: int) -> list[str]:
    """Per prior element of a sample: ``outdated``, ``current``, ``dropped`` (by the user) or ``not_scored``."""
    pr, scores = result.priors[sample], result.change_scores[sample]
    user = result.user_dropped[sample]
    out = []
    for k in range(len(pr.labels.instances)):
        if user[k]:
            out.append("dropped")
        elif not np.isfinite(scores[k]):
            out.append("not_scored")
        else:
            out.append("outdated" if pr.dropped[k] else "current")
    return out


def detected_lanelets(result: CompletionResult) -> set[int]:
    """The own lanelets of the elements judged outdated (not boundaries: they list the lanelets beside them)."""
    if result.change_scores is None:
        return set()
    ids: set[int] = set()
    for s, pr in enumerate(result.priors):
        for inst, decision in zip(pr.labels.instances, change_decisions(result, s)):
            if decision == "outdated" and inst.cls != "boundary":
                ids |= {int(i) for i in inst.lanelet_ids}
    return ids


def prior_changes_table(result: CompletionResult) -> pa.Table:
    """The ``prior_changes`` rows: every prior element of every sample with its score and decision."""
    rows = {k: [] for k in ("sample_id", "timestamp_ns", "cls", "points", "closed", "lanelet_ids", "change_score", "change")}
    for s, (sid, ts, pr) in enumerate(zip(result.samples.sample_ids, result.samples.timestamps_ns.tolist(), result.priors)):
        for inst, score, decision in zip(pr.labels.instances, result.change_scores[s], change_decisions(result, s)):
            for key, value in zip(rows, (sid, ts, inst.cls, inst.points, inst.closed, list(inst.lanelet_ids),
                                         float(score), decision)):
                rows[key].append(value)
    return pa.table({
        "sample_id": pa.array(rows["sample_id"], pa.string()),
        "timestamp_ns": pa.array(rows["timestamp_ns"], pa.int64()),
        "cls": pa.array(rows["cls"], pa.string()),
        "points": _points_array(rows["points"]),
        "closed": pa.array(rows["closed"], pa.bool_()),
        "lanelet_ids": pa.array(rows["lanelet_ids"], pa.list_(pa.int64())),
        "change_score": pa.array(rows["change_score"], pa.float32()),
        "change": pa.array(rows["change"], pa.string()),
    })


def changes_geojson(result: CompletionResult, origin: GeoOrigin | None) -> dict:
    """The scored prior elements of every sample (map frame) with ``m3tr:change`` and ``m3tr:change_score``."""
    from m3tr.geometry import transform_points

    features = []
    for s, (sid, pose, pr) in enumerate(zip(result.samples.sample_ids, result.samples.city_from_ego, result.priors)):
        for inst, score, decision in zip(pr.labels.instances, result.change_scores[s], change_decisions(result, s)):
            if decision not in ("outdated", "current"):
                continue
            pts = transform_points(pose, inst.points)
            xy = origin.to_wgs84(pts[:, :2]) if origin is not None else pts[:, :2]
            coords = np.column_stack([xy, pts[:, 2]]).round(9 if origin is not None else 4).tolist()
            geometry = ({"type": "Polygon", "coordinates": [coords + coords[:1]]} if inst.closed
                        else {"type": "LineString", "coordinates": coords})
            features.append({"type": "Feature", "id": len(features), "geometry": geometry,
                             "properties": {"cls": inst.cls, "sample_id": sid, "m3tr:change": decision,
                                            "m3tr:change_score": round(float(score), 4),
                                            "lanelet_ids": [int(i) for i in inst.lanelet_ids]}})
    out: dict = {"type": "FeatureCollection", "features": features}
    if origin is None:
        out["m3tr:frame"] = "map (metres, x east, y north; no geographic origin given)"
    else:
        out["m3tr:origin"] = [origin.lat_deg, origin.lon_deg]
    return out


def write_completion(result: CompletionResult, out_dir: str | os.PathLike, min_score: float = DEFAULT_MIN_SCORE,
                     update_mode: str = "remove") -> dict:
    """Write every output into ``out_dir`` (replaced as a whole, see the module docstring).

    Returns:
        The summary (also ``summary.json``) with the output paths.
    """
    out_dir = Path(out_dir)
    osm_elements = [e for e in result.merged if e.source == "predicted" and e.score >= min_score]
    with atomic_dir(out_dir) as tmp:
        write_table(completed_map_table(result.merged), tmp / "completed_map.parquet", "completed_map")
        write_table(local_maps_table(result), tmp / "local_maps.parquet", "local_maps")
        write_json(tmp / "completed_map.geojson", geojson(result.merged, result.prior.origin), indent=None)
        rows = [(e.points, e.closed, {**CLASS_TAGS[e.cls], "m3tr:source": e.source, "m3tr:score": f"{e.score:.3f}",
                                      "m3tr:n_samples": str(e.n_samples)}) for e in osm_elements]
        write_osm(polylines_to_lanelet_map(rows), tmp / "completed_map.osm", osm_origin(result))
        updated, update_counts = updated_map(result, rows, update_mode)
        write_osm(updated, tmp / "updated_map.osm", osm_origin(result))
        write_figure(result, tmp / "completed_map.png", min_score)
        summary = dict(result.summary)
        summary["outputs"] = list(OUTPUTS)
        if result.change_scores is not None:
            write_table(prior_changes_table(result), tmp / "prior_changes.parquet", "prior_changes")
            write_json(tmp / "changes.geojson", changes_geojson(result, result.prior.origin), indent=None)
            summary["outputs"] += list(CHANGE_OUTPUTS)
        summary["osm"] = {"min_score": min_score, "elements": len(osm_elements), "origin": list(
            (osm_origin(result).lat_deg, osm_origin(result).lon_deg))}
        summary["warnings"] = nothing_predicted_warnings(summary)
        summary["updated_map"] = update_counts
        write_json(tmp / "summary.json", summary)
    log.info("completed map of %s -> %s", result.samples.log_id, out_dir)
    return summary

