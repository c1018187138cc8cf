"""A study on real data follows the data it reads: the AV2-only graph of a real-layout root.

The root holds the real Argoverse 2 log of ``tests/fixtures`` twice, as the AV2 layout lays
out a download: under ``val/`` as it is, and under ``train/`` as a second log (its id
changed in its folder and map file names), split by folder (``method: original``). The
study has only ``datasets.av2`` and no synthetic world. Then: no synthetic stage and no
nuScenes stage is in the graph; a changed ``generate.seed`` leaves the trained model up to
date; a changed LiDAR sweep re-runs the label conversion, the base and the training.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.feather as feather
import pytest
import yaml

from test_pipeline import dvc, ran_stages, sh, tiny_clone

pytestmark = pytest.mark.slow

TRAIN_LOG = "00000000-0000-4000-8000-000000000001"


def real_layout_root(real_av2_log: Path, root: Path) -> Path:
    (root / "val").mkdir(parents=True)
    shutil.copytree(real_av2_log, root / "val" / real_av2_log.name)
    train = root / "train" / TRAIN_LOG
    shutil.copytree(real_av2_log, train)
    for path in (train / "map").iterdir():
        path.rename(path.with_name(path.name.replace(real_av2_log.name, TRAIN_LOG)))
    return root


@pytest.fixture(scope="module")
def study(tmp_path_factory, real_av2_log) -> tuple[Path, Path]:
    tmp = tmp_path_factory.mktemp("real")
    data_root = real_layout_root(real_av2_log, tmp / "av2")
    clone = tiny_clone(tmp / "m3tr")
    params = yaml.safe_load((clone / "params.yaml").read_text())
    params["datasets"] = {"av2": {"kind": "av2", "root": str(data_root), "synthetic": False}}
    params["synthetic"] = {"generate": {}, "generate_nuscenes": {}}
    params["models"] = {k: v for k, v in params["models"].items() if v["dataset"] == "av2"}
    params["tables"]["datasets"] = ["av2"]
    params["split"]["datasets"] = {"av2": {"method": "original"}}
    (clone / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    sh(["git", "add", "-A"], clone)
    sh(["git", "commit", "-qm", "AV2-only study on a real-layout root"], clone)
    proc = dvc("repro", "model@maptrv2", cwd=clone, timeout=1200)
    assert {"convert_labels@av2", "check_data@av2", "base@av2", "model@maptrv2"} <= ran_stages(proc.stdout)
    return clone, data_root


def test_the_graph_has_no_synthetic_and_no_other_dataset_stage(study):
    clone, _ = study
    stages = dvc("stage", "list", "--name-only", cwd=clone).stdout.split()
    assert "convert_labels@av2" in stages and "model@maptrv2" in stages
    assert not [s for s in stages if s.startswith("generate") or s.endswith("@nuscenes")], stages
    report = json.loads((clone / "data" / "check" / "av2.json").read_text())
    assert report["split_method"] == "original"
    assert report["splits"]["train"]["samples"] == report["splits"]["val"]["samples"] == 2
    models = json.loads((clone / "data" / "check" / "av2.models.json").read_text())
    assert models["maptrv2"]["encoder"] == "lidar_bev" and models["maptrv2"]["sensors"] == ["LiDAR sweeps"]


def test_a_changed_generate_seed_leaves_the_training_up_to_date(study):
    clone, _ = study
    params = yaml.safe_load((clone / "params.yaml").read_text())
    params["generate"]["seed"] = 12345
    (clone / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    status = json.loads(dvc("status", "model@maptrv2", "--with-deps", "--json", cwd=clone).stdout or "{}")
    assert status == {}, status


def test_a_changed_sweep_retrains(study):
    clone, data_root = study
    sweep = sorted((data_root / "train" / TRAIN_LOG / "sensors" / "lidar").glob("*.feather"))[0]
    table = feather.read_table(sweep)
    x = table["x"].to_numpy()
    table = table.set_column(table.schema.get_field_index("x"), "x", pa.array((x + 0.5).astype(x.dtype)))
    feather.write_feather(table, sweep)
    status = json.loads(dvc("status", "model@maptrv2", "--with-deps", "--json", cwd=clone).stdout or "{}")
    assert "convert_labels@av2" in status, status
    ran = ran_stages(dvc("repro", "model@maptrv2", cwd=clone, timeout=1200).stdout)
    assert {"convert_labels@av2", "base@av2", "model@maptrv2"} <= ran, ran
