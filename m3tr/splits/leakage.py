"""Geographic leakage of a split: how close val/test samples lie to training samples.

Following Lilja et al. ("Localization Is All You Evaluate", CVPR 2024), a val or test
sample *leaks* if a training sample of the same city lies within ``radius_m`` (5 m) of it in
the city frame (ego positions, x/y only). Nearest-neighbour distances come from a
:class:`scipy.spatial.cKDTree` over the city's training positions. Samples in split
``drop`` count neither as training samples nor as evaluated ones.
"""

from __future__ import annotations

import numpy as np
import polars as pl
from scipy.spatial import cKDTree

#: Edges (metres) of the reported distance histogram; the last bin is open-ended.
HISTOGRAM_EDGES_M: tuple[float, ...] = (0.0, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0, 500.0)
QUANTILES: tuple[float, ...] = (0.05, 0.25, 0.5, 0.75, 0.95)


def nearest_train_distance(positions: pl.DataFrame, split_col: str = "split") -> np.ndarray:
    """Distance (metres) of every sample to the nearest training sample of its city.

    Args:
        positions: ``city, x, y`` and ``split_col`` (one row per sample).
        split_col: column holding the sample's split.

    Returns:
        (N,) float64 in row order; ``inf`` where the city has no training sample.
    """
    out = np.full(positions.height, np.inf)
    frame = positions.with_row_index("_row")
    for _, part in frame.group_by("city"):
        train = part.filter(pl.col(split_col) == "train")
        if train.height == 0:
            continue
        tree = cKDTree(np.column_stack([train["x"].to_numpy(), train["y"].to_numpy()]))
        dist, _ = tree.query(np.column_stack([part["x"].to_numpy(), part["y"].to_numpy()]), k=1)
        out[part["_row"].to_numpy()] = dist
    return out


def leakage_report(
    positions: pl.DataFrame, split_col: str = "split", radius_m: float = 5.0
) -> dict[str, float | int | dict | None]:
    """Leakage metrics of one split assignment.

    Args:
        positions: ``city, x, y`` and ``split_col`` per sample.
        split_col: column holding the split (``train``/``val``/``test``/``drop``).
        radius_m: leak radius.

    Returns:
        Flat ``<split>/<name>`` keys for val and test: ``n_samples``, ``leak_share@{r}m``
        (null without samples), ``n_leaked``, ``distance_m`` (quantiles, mean, min over
        finite distances), ``histogram`` (``{"lo-hi": count}``, ``inf`` distances in the
        last, open bin), ``n_no_train_in_city``; plus ``train/n_samples``, ``drop/n_samples``.
    """
    dist = nearest_train_distance(positions, split_col)
    splits = positions[split_col].to_numpy()
    out: dict = {
        "train/n_samples": int((splits == "train").sum()),
        "drop/n_samples": int((splits == "drop").sum()),
    }
    r = f"{radius_m:g}"
    edges = np.array(HISTOGRAM_EDGES_M + (np.inf,))
    labels = [f"{lo:g}-{hi:g}" for lo, hi in zip(edges[:-1], edges[1:])]
    for split in ("val", "test"):
        d = dist[splits == split]
        finite = d[np.isfinite(d)]
        leaked = int((d < radius_m).sum())
        out[f"{split}/n_samples"] = int(d.size)
        out[f"{split}/n_leaked@{r}m"] = leaked
        out[f"{split}/leak_share@{r}m"] = leaked / d.size if d.size else None
        out[f"{split}/n_no_train_in_city"] = int(d.size - finite.size)
        out[f"{split}/distance_m"] = (
            {f"p{round(q * 100):02d}": float(np.quantile(finite, q)) for q in QUANTILES}
            | {"mean": float(finite.mean()), "min": float(finite.min())}
            if finite.size
            else None
        )
        counts = np.bincount(np.searchsorted(edges[1:-1], d, side="right"), minlength=len(labels))
        out[f"{split}/histogram"] = dict(zip(labels, (int(c) for c in counts)))
    return out
