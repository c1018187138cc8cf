"""Prediction: run a trained detector over (sample, scenario) pairs into a ``predictions`` table.

A model with prior queries is run once per defined (sample, scenario) pair, since its
prior differs per scenario. A model without prior queries (MapTRv2) gives the same
output under every scenario: it is run once per sample and its rows are written under
each scenario defined for the sample, so that every scenario's mAP^C can be computed.

Every output is decoded twice, as in the released M3TR (MapTRv2) code, and both are written
with their ``decoding``: ``argmax`` (one row per O2O query, its most probable class: the
rows of mAP^C, ``output_to_vecs`` of the released AV2 dataset) and ``topk`` (the ``max_num``
highest scores over query x class: the rows of AP over all elements, MapTRv2's
``MapTRNMSFreeCoder``). ``query`` is the O2O query each row came from.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np
import pyarrow as pa
import torch
from numpy.typing import NDArray
from torch import nn
from tqdm import tqdm

from m3tr.constants import CLASSES, Decoding
from m3tr.schema import POINTS_TYPE, validate
from m3tr.training.data import MapDataset, MapTables, collate, to_device

log = logging.getLogger(__name__)

NO_PRIOR = "no_prior"


def eval_pairs(tables: MapTables, sample_index: NDArray[np.int64], scenarios: Iterable[str]):
    """The defined (sample, scenario) pairs of ``sample_index`` x ``scenarios`` (sample-major)."""
    cols = np.asarray(tables.scenario_index(list(scenarios)), dtype=np.int64)
    sub = tables.defined[np.asarray(sample_index)][:, cols]
    rows, c = np.nonzero(sub)
    return np.asarray(sample_index)[rows], cols[c]


def _rows_table(sample_ids, scenarios, cls_idx, scores, points, from_prior, decoding, query) -> pa.Table:
    """Build the predictions table from flat arrays; points (N, P, 3) float32."""
    n, p = points.shape[:2]
    flat = pa.array(points.reshape(-1).astype(np.float32), type=pa.float32())
    xyz = pa.FixedSizeListArray.from_arrays(flat, 3)
    offsets = pa.array(np.arange(0, (n + 1) * p, p, dtype=np.int32))
    pts = pa.ListArray.from_arrays(offsets, xyz).cast(POINTS_TYPE)
    table = pa.table(
        {
            "sample_id": pa.array(sample_ids, type=pa.string()),
            "scenario": pa.array(scenarios, type=pa.string()),
            "cls": pa.array(np.asarray(CLASSES, dtype=object)[cls_idx] if n else [], type=pa.string()),
            "score": pa.array(scores.astype(np.float32), type=pa.float32()),
            "points": pts,
            "from_prior_query": pa.array(from_prior.astype(bool), type=pa.bool_()),
            "decoding": pa.array(decoding, type=pa.string()),
            "query": pa.array(query.astype(np.int32), type=pa.int32()),
        }
    )
    return validate(table, "predictions")


@torch.no_grad()
def predict(
    model: nn.Module,
    tables: MapTables,
    sample_index: NDArray[np.int64],
    scenarios: Iterable[str],
    uses_prior: bool,
    device: torch.device | str = "cpu",
    batch_size: int = 4,
    score_threshold: float = 0.0,
    max_num: int = 50,
    dataset_kwargs: dict | None = None,
    progress: bool = True,
) -> pa.Table:
    """Predict every defined pair of ``sample_index`` x ``scenarios``.

    Args:
        model: the detector with ``postprocess`` (kept in eval mode here).
        tables: the loaded tables.
        sample_index: samples to predict (indices into ``tables``).
        scenarios: scenarios to write (each defined pair gets its own rows).
        uses_prior: the model reads the prior (run per pair) or not (run per sample).
        device: device of ``model``.
        batch_size: samples per forward pass.
        score_threshold: rows with a lower score are dropped (in both decodings).
        max_num: predictions per sample of the ``topk`` decoding.
        dataset_kwargs: sensor options of :class:`MapDataset` (``lidar``, ``cameras``, ...).
        progress: show a progress bar.

    Returns:
        The ``predictions`` table with ``decoding`` and ``query`` (O2O queries,
        ``from_prior_query`` set per row): per sample, its ``argmax`` rows, then its ``topk`` rows.
    """
    scenarios = list(scenarios)
    s_idx, k_idx = eval_pairs(tables, sample_index, scenarios)
    if uses_prior:
        run_s, run_k = s_idx, k_idx
    else:
        run_s = np.unique(s_idx)
        run_k = np.full(len(run_s), tables.scenario_index([NO_PRIOR])[0], dtype=np.int64)
    dataset = MapDataset(tables, run_s, run_k, **(dataset_kwargs or {}))
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate)
    # scenarios each run's rows are written under
    targets: dict[tuple[int, int], list[str]] = {}
    if uses_prior:
        for s, k in zip(s_idx, k_idx):
            targets[(int(s), int(k))] = [tables.scenario_names[k]]
    else:
        k_nop = int(run_k[0]) if len(run_k) else 0
        for s, k in zip(s_idx, k_idx):
            targets.setdefault((int(s), k_nop), []).append(tables.scenario_names[k])
    was_training = model.training
    model.eval()
    parts: dict[str, list] = {k: [] for k in ("sid", "scen", "cls", "score", "pts", "prior", "dec", "query")}
    pos = 0
    for batch in tqdm(loader, desc="predict", disable=not progress, leave=False, dynamic_ncols=True):
        outputs = model(to_device(batch, device))
        decoded = zip(model.postprocess(outputs), model.postprocess_topk(outputs, max_num))
        for per_decoding in decoded:
            key = (int(run_s[pos]), int(run_k[pos]))
            pos += 1
            for decoding, det in zip((Decoding.ARGMAX.value, Decoding.TOPK.value), per_decoding):
                scores = det["scores"].float().cpu().numpy()
                keep = scores >= score_threshold
                n = int(keep.sum())
                pts = det["points"].float().cpu().numpy()[keep]
                if pts.shape[-1] == 2:
                    pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,), dtype=pts.dtype)], axis=-1)
                fields = {"cls": det["labels"], "prior": det["from_prior_query"], "query": det["query"]}
                fields = {k: v.cpu().numpy()[keep] for k, v in fields.items()}
                for scen in targets[key]:
                    parts["sid"].extend([tables.sample_ids[key[0]]] * n)
                    parts["scen"].extend([scen] * n)
                    parts["dec"].extend([decoding] * n)
                    parts["score"].append(scores[keep])
                    parts["pts"].append(pts)
                    for k, v in fields.items():
                        parts[k].append(v)
    model.train(was_training)
    p = tables.num_points
    cat = lambda xs, shape, dt: np.concatenate(xs) if xs else np.zeros(shape, dtype=dt)  # noqa: E731
    return _rows_table(
        parts["sid"], parts["scen"], cat(parts["cls"], (0,), np.int64), cat(parts["score"], (0,), np.float32),
        cat(parts["pts"], (0, p, 3), np.float32), cat(parts["prior"], (0,), bool), parts["dec"],
        cat(parts["query"], (0,), np.int64),
    )
