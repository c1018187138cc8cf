"""A hand-made tiny world for the training tests: tables + LiDAR feathers in a temporary directory.

Six samples (four train, two val) of a straight road: two dividers, two boundaries, a
centerline and a pedestrian crossing, shifted per sample; LiDAR returns lie on the
painted elements (bright) and on the ground (dark). Scenarios ``ego_lane_masked``
(undefined for sample ``s1``), ``boundaries_only`` and ``no_prior``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather

from m3tr.config import Params
from m3tr.schema import write_table

TRAIN = ["s0", "s1", "s2", "s3"]
VAL = ["s4", "s5"]
SCENARIOS = ["ego_lane_masked", "boundaries_only", "no_prior"]

TINY_MODEL = {
    "bev_encoder": "lidar_bev",
    "pc_range_m": [-30.0, -15.0, -5.0, 30.0, 15.0, 3.0],
    "bev_size": [12, 24],
    "embed_dim": 16,
    "num_heads": 2,
    "ffn_dim": 32,
    "decoder_layers": 1,
    "deform_points": 2,
    "num_queries": 8,
    "o2m_k": 1,
    "num_points": 6,
    "point_dims": 3,
    "lidar": {"pillar_channels": 8, "cnn_channels": 8, "cnn_blocks": 1},
}


def tiny_model_dir(root: Path, **overrides) -> Path:
    """``root/best.pt``: a randomly initialised tiny model (seed 0) of :data:`TINY_MODEL` with
    prior queries and 12 queries, ``overrides`` on top (e.g. ``point_encoder="none"``: prior-free)."""
    import torch

    from m3tr.config import from_dict
    from m3tr.model import build_model
    from m3tr.model.config import ModelConfig
    from m3tr.training.checkpoint import save_checkpoint

    raw = {**TINY_MODEL, "point_encoder": "C", "o2m_prior": "mmp", "num_queries": 12, **overrides}
    torch.manual_seed(0)
    model, _ = build_model(from_dict(ModelConfig, raw, "test model"))
    root.mkdir(parents=True, exist_ok=True)
    save_checkpoint(root / "best.pt", {"model": model.state_dict(), "config": {"model": raw}})
    return root


def _elements(shift: float):
    x = np.linspace(-28, 28, 8)
    line = lambda y: np.stack([x, np.full_like(x, y), np.zeros_like(x)], 1)  # noqa: E731
    xc = 10.0 + shift
    crossing = np.array([[xc, -6, 0], [xc + 3, -6, 0], [xc + 3, 6, 0], [xc, 6, 0]], dtype=float)
    return [
        ("divider_dashed", line(1.75 + 0.2 * shift), False, [1]),
        ("divider_solid", line(-1.75 + 0.2 * shift), False, [2]),
        ("boundary", line(5.5), False, [1]),
        ("boundary", line(-5.5), False, [2]),
        ("centerline", line(0.0 + 0.2 * shift), False, [1]),
        ("ped_crossing", crossing, True, []),
    ]


def _in_prior(scenario: str, cls: str, lanelets: list[int]) -> bool:
    if scenario == "no_prior":
        return False
    if scenario == "boundaries_only":
        return cls == "boundary"
    return 1 not in lanelets  # ego lane (lanelet 1) masked


def make_world(root: Path, n_points: int = 300) -> dict:
    """Write the tables under ``root/data`` and LiDAR under ``root/sensors``; return params."""
    root = Path(root)
    ids = TRAIN + VAL
    rng = np.random.default_rng(0)
    samples, inst_rows, scen_rows, ss_rows = [], [], [], []
    for i, sid in enumerate(ids):
        lidar_rel = f"sensors/{sid}.feather"
        elements = _elements(shift=float(i % 3))
        pts = []
        for _cls, p, closed, _ in elements:
            seg = np.linspace(0, 1, n_points // len(elements))
            xy = p[:-1] if closed else p
            idx = (seg * (len(xy) - 1)).astype(int).clip(0, len(xy) - 2)
            frac = seg * (len(xy) - 1) - idx
            pts.append(xy[idx] + (xy[idx + 1] - xy[idx]) * frac[:, None])
        lit = np.concatenate(pts)
        ground = np.stack([rng.uniform(-30, 30, n_points), rng.uniform(-15, 15, n_points), np.zeros(n_points)], 1)
        xyz = np.concatenate([lit, ground]).astype(np.float32)
        intensity = np.concatenate([np.full(len(lit), 200), np.full(n_points, 10)]).astype(np.uint8)
        (root / "sensors").mkdir(parents=True, exist_ok=True)
        feather.write_feather(
            pa.table({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": intensity,
                      "laser_number": np.zeros(len(xyz), np.uint8), "offset_ns": np.zeros(len(xyz), np.int32)}),
            root / lidar_rel,
        )
        samples.append({
            "sample_id": sid, "log_id": f"log{i // 2}", "city": "TEST", "timestamp_ns": 1000 * i,
            "city_from_ego": np.eye(4).reshape(-1).tolist(), "original_split": "train",
            "dataset_root": str(root), "lidar_path": lidar_rel, "camera_names": [], "camera_paths": [],
            "ego_lanelet_id": 1, "ego_lane_lanelet_ids": [1], "ego_road_lanelet_ids": [1, 2],
        })
        for j, (cls, p, closed, lanelets) in enumerate(elements):
            inst_rows.append({"sample_id": sid, "instance_id": j, "cls": cls, "points": p.astype(np.float32).tolist(),
                              "closed": closed, "lanelet_ids": lanelets})
        for scen in SCENARIOS:
            defined = not (sid == "s1" and scen == "ego_lane_masked")
            flags = [_in_prior(scen, cls, lan) for cls, _, _, lan in elements]
            ss_rows.append({"sample_id": sid, "scenario": scen, "defined": defined,
                            "n_prior": sum(flags) if defined else 0, "n_masked": len(flags) - sum(flags) if defined else 0})
            if defined:
                for j, f in enumerate(flags):
                    scen_rows.append({"sample_id": sid, "scenario": scen, "instance_id": j, "in_prior": f})
    data = root / "data"
    write_table(pa.Table.from_pylist(samples), data / "labels/tiny/samples.parquet", "samples")
    write_table(pa.Table.from_pylist(inst_rows), data / "labels/tiny/instances.parquet", "instances")
    splits = [{"sample_id": s, "log_id": f"log{ids.index(s) // 2}", "split": "train" if s in TRAIN else "val"} for s in ids]
    write_table(pa.Table.from_pylist(splits), data / "split/tiny/sample_splits.parquet", "sample_splits")
    write_table(pa.Table.from_pylist(scen_rows), data / "scenarios/tiny/scenarios.parquet", "scenarios")
    write_table(pa.Table.from_pylist(ss_rows), data / "scenarios/tiny/scenario_samples.parquet", "scenario_samples")
    return {
        "datasets": {"tiny": {"kind": "av2", "root": str(root)}},
        "model": dict(TINY_MODEL),
        "train": {"epochs": 2, "batch_size": 2, "warmup_steps": 2, "val_every_epochs": 0, "device": "cpu",
                  "log_every_steps": 1},
        "predict": {"batch_size": 2, "device": "cpu"},
        "evaluate": {"split": "val"},  # the split predict predicts
        "models": {
            "maptrv2": {"method": "maptrv2", "regime": "no_prior", "dataset": "tiny"},
            "m3tr_expert": {"method": "m3tr", "regime": "expert", "scenarios": ["ego_lane_masked"], "dataset": "tiny"},
            "m3tr_generalist": {"method": "m3tr", "regime": "generalist", "dataset": "tiny"},
            "m3tr_generalist_2": {"method": "m3tr", "regime": "generalist", "dataset": "tiny",
                                  "scenarios": ["boundaries_only", "no_prior"]},
        },
    }


def ddp_worker(rank: int, world_size: int, data_root: str, out_root: str, params: dict, name: str) -> None:
    """One process of a gloo DDP training (started by ``torch.multiprocessing.spawn``)."""
    import json

    import torch
    import torch.distributed as dist

    from m3tr.training import pipeline

    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=f"file://{out_root}/pg_init", rank=rank, world_size=world_size)
    try:
        out = pipeline.train_model(name, Params(params), data_root=data_root, models_root=Path(out_root) / "models_ddp",
                                   track=False)
        Path(out_root, f"rank{rank}.json").write_text(json.dumps({"step_losses": out["step_losses"]}))
    finally:
        dist.destroy_process_group()
