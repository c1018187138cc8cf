"""The change-detection figure of one log: the stale prior with its changes, what each score
judges outdated, and the true map (city frame; every sample's prior pieces drawn)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from m3tr.changes.stale import MapChange
from m3tr.completion.local import LogSamples, SamplePrior
from m3tr.geometry import transform_points
from m3tr.maps.prior import PriorMap

_CHANGE_COLOURS = {"divider_shifted": "tab:red", "divider_type_changed": "tab:orange", "crossing_removed": "tab:purple",
                   "crossing_added": "tab:green", "lane_added": "tab:blue", "boundary_moved": "tab:brown"}


def change_figure(log_id: str, samples: LogSamples, priors: list[SamplePrior], changes: list[MapChange], rows: list[dict],
                  true_map: PriorMap, threshold: float, path: Path, model: str, baseline: str) -> None:
    """Four panels: stale prior (outdated pieces red, the changes outlined), the prior model's
    and the baseline's decisions at ``threshold``, the true map."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pieces = []  # (city points, closed, row)
    by_key = {(r["sample_id"], r["element"]): r for r in rows}
    for s, (sid, pose) in enumerate(zip(samples.sample_ids, samples.city_from_ego)):
        for j, inst in enumerate(priors[s].kept):
            pts = transform_points(pose, inst.points)[:, :2]
            pieces.append((np.vstack([pts, pts[:1]]) if inst.closed else pts, by_key[(sid, j)]))
    ego = samples.city_from_ego[:, :2, 3]
    xy = np.concatenate([p for p, _ in pieces] + [ego])
    lo, hi = xy.min(0) - 5.0, xy.max(0) + 5.0
    aspect = (hi[1] - lo[1]) / max(hi[0] - lo[0], 1.0)
    fig, axes = plt.subplots(1, 4, figsize=(20, max(4.0, min(12.0, 5.0 * aspect))), squeeze=False)

    def frame(ax, title):
        ax.plot(ego[:, 0], ego[:, 1], color="0.5", linewidth=2.5, alpha=0.4)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x (m, city frame)")

    ax = axes[0][0]
    for pts, r in pieces:
        ax.plot(pts[:, 0], pts[:, 1], color="tab:red" if r["outdated"] else "0.35", linewidth=1.6 if r["outdated"] else 0.7,
                alpha=0.8)
    seen = set()
    for c in changes:
        for geom, style in ((c.true_xy, "-"), (c.prior_xy, ":")):
            if len(geom):
                ax.plot(geom[:, 0], geom[:, 1], linestyle=style, color=_CHANGE_COLOURS[c.change_type], linewidth=4.0,
                        alpha=0.45, label=c.change_type if c.change_type not in seen else None)
                seen.add(c.change_type)
    n_out = sum(r["outdated"] for _, r in pieces)
    frame(ax, f"stale prior: {len(changes)} changes, {n_out} outdated pieces (red)")
    ax.legend(loc="upper right", fontsize=7)
    ax.set_ylabel("y (m)")
    for ax, key, name in ((axes[0][1], "score_model", model), (axes[0][2], "score_baseline", f"baseline {baseline}")):
        tp = fp = fn = 0
        for pts, r in pieces:
            score = r[key]
            if not np.isfinite(score):
                ax.plot(pts[:, 0], pts[:, 1], color="0.8", linewidth=0.6)
                continue
            flagged = score >= threshold
            colour = ("tab:red" if r["outdated"] else "tab:purple") if flagged else ("tab:orange" if r["outdated"] else "0.6")
            tp += flagged and r["outdated"]
            fp += flagged and not r["outdated"]
            fn += (not flagged) and r["outdated"]
            ax.plot(pts[:, 0], pts[:, 1], color=colour, linewidth=1.6 if flagged or r["outdated"] else 0.6, alpha=0.85)
        frame(ax, f"{name}, score >= {threshold:g}: {tp} found (red), {fp} false (purple), {fn} missed (orange)")
    ax = axes[0][3]
    e = true_map.elements
    for group in (e.dividers, e.boundaries, e.crossings):
        for k in range(len(group.offsets) - 1):
            p = group.points[group.offsets[k]:group.offsets[k + 1], :2]
            if group.closed[k]:
                p = np.vstack([p, p[:1]])
            if len(p) and (p[:, 0].max() >= lo[0] and p[:, 0].min() <= hi[0] and p[:, 1].max() >= lo[1] and p[:, 1].min() <= hi[1]):
                ax.plot(p[:, 0], p[:, 1], color="0.3", linewidth=0.7)
    frame(ax, "true map (dividers, boundaries, crossings)")
    fig.suptitle(f"change detection, log {log_id}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
