"""Training: regimes, data, trainer resume, DDP equivalence, prediction tables, parameters."""

from __future__ import annotations

import copy
import json
import os
import shutil
from typing import get_args

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from m3tr import tracking
from m3tr.config import ConfigError, Params
from m3tr.constants import CLASSES
from m3tr.evaluation.pipeline import training_record
from m3tr.study import Method, load_models, model_spec
from m3tr.training import pipeline
from m3tr.training.config import VALIDATION_EVALUATE_KEYS, TrainConfig, model_section, train_config
from m3tr.training.data import MapDataset, MapTables, TablePaths, collate
from m3tr.training.samplers import EpochSampler, regime_pairs
from m3tr.training.trainer import lr_factor, param_groups
from training_world import SCENARIOS, TRAIN, ddp_worker, make_world


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    return root, make_world(root)


@pytest.fixture(scope="module")
def tables(world):
    root, _ = world
    return MapTables(TablePaths.for_dataset("tiny", root / "data"), num_points=6, point_dims=3)


def test_split_samples_keep_every_nth_sample_of_each_log_in_time_order(tables):
    from m3tr.evaluation.config import every_nth_per_log

    every = tables.split_samples("train")
    thinned = tables.split_samples("train", load_interval=2)
    keep = every_nth_per_log(tables.log_ids[every], tables.timestamps_ns[every], 2)
    assert thinned.tolist() == every[keep].tolist() and 0 < len(thinned) < len(every)
    assert tables.split_samples("train", max_samples=1, load_interval=2).tolist() == thinned[:1].tolist()


# ---------------------------------------------------------------- regimes / samplers
def _pairs(tables, regime, scenarios):
    idx = tables.split_samples("train")
    s, k = regime_pairs(regime, tables.defined[idx], tables.scenario_names, scenarios, seed=3)
    return [(str(tables.sample_ids[idx[i]]), tables.scenario_names[j]) for i, j in zip(s, k)]


def test_generalist_epoch_shows_every_sample_under_every_defined_scenario_once(tables):
    pairs = _pairs(tables, "generalist", tables.scenario_names)
    sampler = EpochSampler(len(pairs), shuffle=True, seed=0)
    for epoch in (0, 1):
        sampler.set_epoch(epoch)
        seen = [pairs[i] for i in sampler]
        expected = {(s, c) for s in TRAIN for c in SCENARIOS if not (s == "s1" and c == "ego_lane_masked")}
        assert len(seen) == len(expected) == 11
        assert set(seen) == expected
    # shuffled, and differently per epoch
    sampler.set_epoch(0)
    first = list(sampler)
    sampler.set_epoch(1)
    assert first != list(sampler) and first != sorted(first)


def test_naive_generalist_shows_each_sample_under_exactly_one_scenario(tables):
    pairs = _pairs(tables, "generalist_naive", ["ego_lane_masked", "boundaries_only"])
    samples = [s for s, _ in pairs]
    assert sorted(samples) == sorted(TRAIN)  # each exactly once
    assert {c for _, c in pairs} == {"ego_lane_masked", "boundaries_only"}  # parts are disjoint and both used
    assert ("s1", "ego_lane_masked") not in pairs  # undefined pair never used


def test_expert_and_no_prior_pairs(tables):
    assert sorted(_pairs(tables, "expert", ["ego_lane_masked"])) == [(s, "ego_lane_masked") for s in ("s0", "s2", "s3")]
    assert sorted(_pairs(tables, "no_prior", [])) == [(s, "no_prior") for s in TRAIN]
    with pytest.raises(ValueError, match="exactly one"):
        _pairs(tables, "expert", ["ego_lane_masked", "no_prior"])
    with pytest.raises(ValueError, match="not in the scenario cache"):
        _pairs(tables, "expert", ["no_dividers"])


def test_sampler_shards_are_disjoint_cover_the_epoch_and_resume_mid_epoch():
    n, world = 11, 2
    shards = [EpochSampler(n, seed=5, rank=r, world_size=world) for r in range(world)]
    for s in shards:
        s.set_epoch(4)
    got = [list(s) for s in shards]
    assert len(got[0]) == len(got[1]) == 6  # padded to equal length
    assert set(got[0]) | set(got[1]) == set(range(n))
    order = shards[0].epoch_indices(4)
    assert got[0] == order[0::2].tolist() and got[1] == order[1::2].tolist()
    shards[0].set_epoch(4, start=3)
    assert list(shards[0]) == got[0][3:] and len(shards[0]) == 3


# ---------------------------------------------------------------- data
def test_tables_resample_gt_and_fill_prior_from_the_scenario_cache(tables):
    s = int(np.nonzero(tables.sample_ids == "s0")[0][0])
    lo, hi = tables.offsets[s], tables.offsets[s + 1]
    assert hi - lo == 6 and tables.points.shape[1:] == (6, 3)
    line = tables.points[lo]  # divider_dashed of s0: x from -28 to 28, equally spaced
    np.testing.assert_allclose(line[:, 0], np.linspace(-28, 28, 6), atol=1e-4)
    crossing = tables.points[hi - 1]  # closed polygon: first point not repeated
    assert tables.closed[hi - 1] and not np.allclose(crossing[0], crossing[-1])
    k = tables.scenario_names.index("boundaries_only")
    assert tables.in_prior[k, lo:hi].tolist() == [False, False, True, True, False, False]
    k = tables.scenario_names.index("ego_lane_masked")
    assert tables.in_prior[k, lo:hi].tolist() == [False, True, False, True, False, True]
    assert not tables.in_prior[tables.scenario_names.index("no_prior")].any()


def test_n_fold_dataset_indexes_without_copying(tables):
    pairs = regime_pairs("generalist", tables.defined, tables.scenario_names, tables.scenario_names)
    ds = MapDataset(tables, *pairs, lidar=True, cache_lidar=True)
    a, b = ds[0], ds[1]  # same sample, two scenarios
    assert a["sample_id"] == b["sample_id"] and a["scenario"] != b["scenario"]
    assert np.shares_memory(a["gt_points"].numpy(), tables.points)
    assert a["lidar_points"] is b["lidar_points"]  # cached once per sample
    with pytest.raises(ValueError, match="not defined"):
        MapDataset(tables, np.array([1]), np.array([tables.scenario_names.index("ego_lane_masked")]))


def test_collate_follows_the_batch_contract(tables):
    ds = MapDataset(tables, np.array([0, 2]), np.array([1, 1]), lidar_range_m=(-30, -15, -5, 30, 15, 3))
    batch = collate([ds[0], ds[1]])
    assert batch["sample_id"] == ["s0", "s2"] and batch["scenario"] == ["boundaries_only"] * 2
    for i in range(2):
        m = batch["gt_labels"][i].shape[0]
        assert batch["gt_labels"][i].dtype == torch.int64
        assert batch["gt_points"][i].shape == (m, 6, 3) and batch["gt_points"][i].dtype == torch.float32
        assert batch["gt_closed"][i].dtype == torch.bool and batch["gt_in_prior"][i].shape == (m,)
        pts = batch["lidar_points"][i]
        assert pts.shape[1] == 4 and pts.dtype == torch.float32 and (pts[:, 3] == 200).any()


# ---------------------------------------------------------------- parameters
def test_models_section_is_strict_and_presets_override_the_model_section(world):
    _, params = world
    with pytest.raises(ConfigError, match="unknown key"):
        load_models(Params({"models": {"x": {"method": "m3tr", "regime": "expert", "scenarios": ["no_prior"], "typo": 1}}}))
    with pytest.raises(ConfigError, match="needs regime 'no_prior'"):
        load_models(Params({"models": {"x": {"method": "maptrv2", "regime": "expert", "scenarios": ["no_prior"]}}}))
    with pytest.raises(ConfigError, match="exactly one scenario"):
        load_models(Params({"models": {"x": {"method": "m3tr", "regime": "expert"}}}))
    with pytest.raises(ConfigError, match="unknown model"):
        model_spec("nope", Params(params))
    # the paper's methods, written out by hand: (point query encoder, O2M prior) per method; the base
    # section sets B + mmp, so a method that leaves a key alone keeps the base's value
    base = {**params, "model": {**params["model"], "point_encoder": "B", "o2m_prior": "mmp"}}
    expected = {
        "maptrv2": ("none", "mmp"),  # no prior queries; the O2M setting is unused
        "mapex": ("A", "smp"),
        "m3tr": ("C", "mmp"),
        "m3tr_b_smp": ("B", "smp"),
        "m3tr_c_smp": ("C", "smp"),
    }
    assert set(get_args(Method)) == set(expected)
    for method, (encoder, o2m_prior) in expected.items():
        regime = "no_prior" if method == "maptrv2" else "generalist"
        spec = load_models(Params({"models": {"x": {"method": method, "regime": regime}}}))["x"]
        raw = model_section(spec, Params(base))
        assert (raw["point_encoder"], raw["o2m_prior"]) == (encoder, o2m_prior), method
        assert raw["embed_dim"] == params["model"]["embed_dim"] and raw["bev_size"] == params["model"]["bev_size"]
    spec = load_models(Params({"models": {"x": {"method": "m3tr", "regime": "generalist", "train": {"epochs": 7}}}}))["x"]
    assert train_config(spec, Params(params)).epochs == 7
    with pytest.raises(ConfigError, match=r"params:models.x.train: unknown key\(s\) \['epoch'\]"):
        train_config(load_models(Params({"models": {"x": {"method": "m3tr", "regime": "generalist", "train": {"epoch": 7}}}}))["x"],
                     Params(params), "x")
    # a model's own override of the model section is checked against the model schema, by path
    spec = load_models(Params({"models": {"x": {"method": "m3tr", "regime": "generalist", "model": {"lidar": {"cnn_block": 1}}}}}))
    with pytest.raises(ConfigError, match=r"params:models.x.model.lidar: unknown key\(s\) \['cnn_block'\]"):
        model_section(spec["x"], Params(params), "x")
    # and its scenarios by field, named once
    with pytest.raises(ConfigError, match=r"^params:models.x.scenarios: unknown scenario\(s\) \['lanes'\]"):
        load_models(Params({"models": {"x": {"method": "m3tr", "regime": "expert", "scenarios": ["lanes"]}}}))


def test_lr_schedule_and_backbone_group():
    cfg = TrainConfig(warmup_steps=10, warmup_start_factor=0.25, min_lr_ratio=0.01, backbone_prefixes=("enc.trunk",))
    assert lr_factor(0, 100, cfg) == pytest.approx(0.25)
    assert lr_factor(10, 100, cfg) == pytest.approx(1.0)
    assert lr_factor(55, 100, cfg) == pytest.approx(0.01 + 0.99 * 0.5)
    assert lr_factor(100, 100, cfg) == pytest.approx(0.01)
    model = torch.nn.ModuleDict({"enc": torch.nn.ModuleDict({"trunk": torch.nn.Linear(2, 2)}), "head": torch.nn.Linear(2, 2)})
    groups = {g["name"]: g for g in param_groups(model, cfg)}
    assert groups["backbone"]["lr"] == pytest.approx(cfg.lr * 0.1) and len(groups["backbone"]["params"]) == 2
    assert groups["default"]["lr"] == pytest.approx(cfg.lr) and len(groups["default"]["params"]) == 2


# ---------------------------------------------------------------- training
def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=True)["model"]


def _assert_same_weights(a, b, atol=0.0):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k].float(), b[k].float(), atol=atol, rtol=0), k


class _Kill(RuntimeError):
    pass


def test_killed_training_resumes_to_the_same_weights(world, tmp_path, monkeypatch):
    root, params = world
    params = copy.deepcopy(params)
    params["model"]["dropout"] = 0.1  # random streams must be restored too
    params["train"].update(epochs=2, checkpoint_every_steps=2, batch_size=2)
    name = "m3tr_generalist"  # 11 pairs: 6 steps per epoch
    ref = pipeline.train_model(name, Params(params), root / "data", tmp_path / "ref", track=False,
                               checkpoints_root_dir=tmp_path / "ref_checkpoints")  # its finished state apart

    def kill_at(step):
        def hook(s):
            if s == step:
                raise _Kill(f"killed after step {s}")
        return hook

    with pytest.raises(_Kill):  # killed mid-epoch 2: last checkpoint is step 8
        pipeline.train_model(name, Params(params), root / "data", tmp_path / "run", track=False, on_step=kill_at(9))
    # the resume state lives outside the outputs (DVC deletes models/<name> before a re-run)
    work = list((tmp_path / "checkpoints" / name).iterdir())
    assert len(work) == 1 and not (tmp_path / "run" / name / "checkpoint.pt").exists()
    state = torch.load(work[0] / "checkpoint.pt", weights_only=True)
    assert (state["epoch"], state["global_step"], state["position"]) == (1, 8, 4)
    assert work[0].name == state["fingerprint"]
    out = pipeline.train_model(name, Params(params), root / "data", tmp_path / "run", track=False)
    assert out["global_step"] == ref["global_step"] == 12 and out["resumed_from_step"] == 8
    assert out["step_losses"] == ref["step_losses"][8:]
    _assert_same_weights(_weights(tmp_path / "ref" / name / "checkpoint.pt"), _weights(tmp_path / "run" / name / "checkpoint.pt"))
    _assert_same_weights(_weights(tmp_path / "ref" / name / "best.pt"), _weights(tmp_path / "run" / name / "best.pt"))
    # finished: the resume state holds the finished training, marked as such, and nothing else
    assert (work[0] / pipeline.FINISHED).is_file() and out["restored_from"] is None
    names = {f.name for f in work[0].iterdir()}
    assert pipeline.FINISHED in names and names <= {pipeline.FINISHED, *pipeline.KEPT_FILES}, names
    # a finished training with the same parameters and data does not train again
    again = pipeline.train_model(name, Params(params), root / "data", tmp_path / "run", track=False)
    assert again["step_losses"] == [] and again["global_step"] == 12 and again["restored_from"] == str(work[0])
    # other code (e.g. a changed model) or another configuration start afresh
    monkeypatch.setattr(pipeline, "code_fingerprint", lambda: "other code")
    assert len(pipeline.train_model(name, Params(params), root / "data", tmp_path / "run", track=False)["step_losses"]) == 12
    params["train"]["lr"] = 1e-4
    fresh = pipeline.train_model(name, Params(params), root / "data", tmp_path / "run", track=False)
    assert len(fresh["step_losses"]) == 12
    # only the latest finished training of the model is kept
    kept = list((tmp_path / "checkpoints" / name).iterdir())
    assert len(kept) == 1 and (kept[0] / pipeline.FINISHED).is_file() and kept[0].name != work[0].name


def _train_once(world, tmp_path, **train):
    root, params = world
    params = copy.deepcopy(params)
    params["train"].update(epochs=1, max_steps_per_epoch=2, val_every_epochs=0, **train)
    out = pipeline.train_model("maptrv2", Params(params), root / "data", tmp_path / "models", track=False)
    assert len(out["step_losses"]) == 2
    (kept,) = (tmp_path / "checkpoints" / "maptrv2").iterdir()
    return params, out, kept


def test_a_finished_training_is_restored_into_its_deleted_outputs(world, tmp_path, caplog):
    """What a re-run of model@<model> for its evaluation's parameters alone does: DVC has deleted
    models/<model>/; the kept finished state puts the same files back (hard links where the file
    system allows) and nothing trains."""
    root, _ = world
    params, first, kept = _train_once(world, tmp_path)
    out_dir = tmp_path / "models" / "maptrv2"
    written = {f.name: f.read_bytes() for f in out_dir.iterdir()}
    assert set(written) == {"checkpoint.pt", "best.pt", "run.json", "config.json"}
    mtime = (kept / "checkpoint.pt").stat().st_mtime_ns
    shutil.rmtree(out_dir)
    with caplog.at_level("INFO", logger="m3tr.training.pipeline"):
        again = pipeline.train_model("maptrv2", Params(params), root / "data", tmp_path / "models", track=False)
    assert again["step_losses"] == [] and again["restored_from"] == str(kept)
    assert again["history"] == first["history"] and again["global_step"] == first["global_step"]
    assert {f.name: f.read_bytes() for f in out_dir.iterdir()} == written
    assert (kept / "checkpoint.pt").stat().st_mtime_ns == mtime  # the kept state is not rewritten
    assert os.path.samefile(kept / "best.pt", out_dir / "best.pt")  # a link, not a second copy (tmp is one file system)
    assert "restored from" in caplog.text


@pytest.mark.parametrize("damage", ["truncated checkpoint", "other fingerprint", "bad marker"])
def test_a_damaged_kept_training_is_ignored_and_the_model_trains(world, tmp_path, caplog, damage):
    root, _ = world
    params, _, kept = _train_once(world, tmp_path)
    shutil.rmtree(tmp_path / "models" / "maptrv2")
    if damage == "truncated checkpoint":
        data = (kept / "best.pt").read_bytes()
        (kept / "best.pt").unlink()  # not the output's inode: the kept file alone is damaged
        (kept / "best.pt").write_bytes(data[: len(data) // 2])
    elif damage == "other fingerprint":
        state = torch.load(kept / "checkpoint.pt", weights_only=True)
        (kept / "checkpoint.pt").unlink()
        torch.save({**state, "fingerprint": "0" * 32}, kept / "checkpoint.pt")
    else:
        (kept / pipeline.FINISHED).write_text(json.dumps({"fingerprint": kept.name, "files": ["../../params.yaml"]}))
    with caplog.at_level("WARNING", logger="m3tr.training.pipeline"):
        again = pipeline.train_model("maptrv2", Params(params), root / "data", tmp_path / "models", track=False)
    assert "kept finished training in" in caplog.text and "is ignored" in caplog.text
    assert len(again["step_losses"]) == 2 and again["restored_from"] is None
    assert (kept / pipeline.FINISHED).is_file()  # trained again and kept afresh
    pipeline.load_trained(tmp_path / "models" / "maptrv2")


def test_tied_validations_keep_the_latest_epoch_as_best(world, tmp_path, monkeypatch):
    """Every validation gives mAP^C 0.0 (a tiny budget): best.pt is the last epoch, and run.json
    says so. MLflow gets AP and mAP in percent, run.json keeps the fractions."""
    root, params = world
    params = copy.deepcopy(params)
    params["train"].update(epochs=3, val_every_epochs=1, max_steps_per_epoch=1)
    seen = []

    def flat_validation(predictions, tables, sample_index, scenarios):
        seen.append(len(seen) + 1)
        return {"val/mAP_C": 0.0, "val/mAP": 0.25}

    class Recorder(tracking.Run):
        logged: list = []

        def log_metrics(self, metrics, step=None):
            self.logged.append((dict(metrics), step))

    monkeypatch.setattr(tracking.Run, "disabled", classmethod(lambda cls: Recorder()))
    out = pipeline.train_model("maptrv2", Params(params), root / "data", tmp_path, track=False, evaluate=flat_validation)
    assert seen == [1, 2, 3]
    epochs = [(m, step) for m, step in Recorder.logged if "val/mAP" in m]
    assert [(m["val/mAP"], m["val/mAP_C"], m["train/epoch"]) for m, _ in epochs] == [(25.0, 0.0, e) for e in (1, 2, 3)]
    assert 0.0 < epochs[0][0]["lr"] < 1e-2  # a learning rate is not a percentage
    record = json.loads((tmp_path / "maptrv2" / "run.json").read_text())
    assert [h["val/mAP"] for h in record["history"]] == [0.25] * 3
    assert out["best_epoch"] == record["best_epoch"] == 3 and record["best_value"] == 0.0
    best = torch.load(tmp_path / "maptrv2" / "best.pt", weights_only=True)
    assert best["epoch"] == 3
    _assert_same_weights(_weights(tmp_path / "maptrv2" / "checkpoint.pt"), _weights(tmp_path / "maptrv2" / "best.pt"))
    # what the evaluate stage copies into the metrics file for the tables: the run, not the plan
    assert training_record(record) == {
        "epochs": 3, "steps": out["global_step"], "best_epoch": 3, "best_metric": "val/mAP_C", "fine_tuned": False,
        "base_steps": None, "bev": {"encoder": "lidar_bev", "sensors": ["lidar"], "backbone": None}}
    assert out["global_step"] == 3 * record["steps_per_epoch"]


def test_resume_fingerprint_covers_what_the_training_reads(world):
    """Every parameter of model@<model>'s training that changes the weights changes the fingerprint
    (the camera losses' and the budget's keys included); the evaluated split, the bootstrap
    settings and the neutral train keys do not."""
    import yaml

    from conftest import REPO

    root, params = world
    name = "m3tr_generalist"

    def fp(edit=None):
        data = copy.deepcopy(params)
        if edit:
            edit(data)
        loaded = Params(data)
        return pipeline.fingerprint(pipeline.resolve_job(name, loaded, root / "data"), params=loaded)

    base = fp()
    changed = {
        "train.epoch_over": lambda d: d["train"].update(epoch_over="samples"),
        "train.effective_batch_size": lambda d: d["train"].update(effective_batch_size=4),
        "model.loss.seg_classes": lambda d: d["model"].setdefault("loss", {}).update(seg_classes=1),
        "model.loss.seg_thickness_px": lambda d: d["model"].setdefault("loss", {}).update(seg_thickness_px=3),
        "model.camera.require_weights": lambda d: d["model"].setdefault("camera", {}).update(require_weights=False),
        "models.<name>.train": lambda d: d["models"][name].setdefault("train", {}).update(epochs=5),
        "evaluate.thresholds_m": lambda d: d.setdefault("evaluate", {}).update(thresholds_m=[1.0]),
    }
    for key, edit in changed.items():
        assert fp(edit) != base, key
    unchanged = {
        "evaluate.split": lambda d: d.setdefault("evaluate", {}).update(split="test"),
        "evaluate.bootstrap_samples": lambda d: d.setdefault("evaluate", {}).update(bootstrap_samples=7),
        "evaluate.ci_level": lambda d: d.setdefault("evaluate", {}).update(ci_level=0.9),
        "evaluate.bootstrap_unit": lambda d: d.setdefault("evaluate", {}).update(bootstrap_unit="log"),
        "train.num_workers": lambda d: d["train"].update(num_workers=3),
    }
    for key, edit in unchanged.items():
        assert fp(edit) == base, key
    # the evaluate keys in the fingerprint reach model@ through its plan file: check, which writes
    # it, declares them (and model@ declares no section the plan carries but the evaluation's evaluate:)
    graph = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    check_params = {p for p in graph["check"]["params"] if isinstance(p, str)}
    assert {f"evaluate.{k}" for k in VALIDATION_EVALUATE_KEYS} <= check_params
    assert {"model", "train", "base"} <= check_params
    assert graph["model"]["do"]["params"] == ["models.${key}", "predict", "evaluate"]


def test_ddp_two_gloo_processes_match_single_process(world, tmp_path):
    root, params = world
    params = copy.deepcopy(params)
    params["train"].update(epochs=1, batch_size=1, grad_accum_steps=1)
    name = "m3tr_generalist_2"  # 8 pairs
    torch.multiprocessing.spawn(ddp_worker, args=(2, str(root / "data"), str(tmp_path), params, name), nprocs=2, join=True)
    ddp = [json.loads((tmp_path / f"rank{r}.json").read_text())["step_losses"] for r in range(2)]
    assert ddp[0] == ddp[1]  # every rank logs the same (all-reduced) loss
    single_params = copy.deepcopy(params)
    single_params["train"]["grad_accum_steps"] = 2
    single = pipeline.train_model(name, Params(single_params), root / "data", tmp_path / "single", track=False)
    assert len(ddp[0]) == len(single["step_losses"]) == 4  # 8 pairs: 4 steps of 2
    np.testing.assert_allclose(ddp[0], single["step_losses"], rtol=1e-5)
    # parameters agree; BatchNorm running statistics are rank 0's (DDP broadcasts its buffers)
    params_only = lambda sd: {k: v for k, v in sd.items() if "running_" not in k and "num_batches" not in k}  # noqa: E731
    _assert_same_weights(params_only(_weights(tmp_path / "models_ddp" / name / "checkpoint.pt")),
                         params_only(_weights(tmp_path / "single" / name / "checkpoint.pt")), atol=1e-5)


# ---------------------------------------------------------------- prediction
def test_predict_writes_every_eval_scenario(world, tmp_path):
    root, params = world
    params = copy.deepcopy(params)
    params["train"].update(epochs=1, max_steps_per_epoch=1)
    for name in ("maptrv2", "m3tr_expert"):
        pipeline.train_model(name, Params(params), root / "data", tmp_path / "models", track=False)
        path = pipeline.predict_model(name, Params(params), root / "data", tmp_path / "models", tmp_path / "pred")
        full = pq.read_table(path).to_pandas()
        q = params["model"]["num_queries"]
        # both decodings: one argmax row per query, max_num top-k rows over query x class
        top = full[full.decoding == "topk"]
        assert (top.groupby(["sample_id", "scenario"]).size() == min(50, q * len(CLASSES))).all()
        assert set(full.decoding) == {"argmax", "topk"}
        table = full[full.decoding == "argmax"]
        for _, rows in table.groupby(["sample_id", "scenario"]):
            assert sorted(rows["query"]) == list(range(q))
        if name == "maptrv2":  # no prior: one run per sample, written under every defined scenario
            counts = table.groupby(["sample_id", "scenario"]).size()
            assert set(counts.index) == {(s, c) for s in ("s4", "s5") for c in SCENARIOS} and (counts == q).all()
            for s in ("s4", "s5"):
                a = table[(table.sample_id == s) & (table.scenario == "no_prior")]
                b = table[(table.sample_id == s) & (table.scenario == "boundaries_only")]
                np.testing.assert_array_equal(a.score.to_numpy(), b.score.to_numpy())
            assert not table.from_prior_query.any()
        else:  # expert: its own scenario only; prior elements come from prior queries
            assert set(table.scenario) == {"ego_lane_masked"} and len(table) == 2 * q
            assert table.groupby("sample_id").from_prior_query.sum().tolist() == [3, 3]
        assert all(len(p) == params["model"]["num_points"] for p in table.points)


def test_cameras_are_padded_to_one_size_with_their_calibration(tmp_path, tables):
    import pyarrow as pa
    import pyarrow.feather as feather
    from PIL import Image

    from m3tr.datasets.sensors import SensorFiles

    log_dir = tmp_path / "train" / "log0"
    names = ["ring_front_center", "ring_side_left"]
    sizes = {"ring_front_center": (40, 30), "ring_side_left": (30, 40)}  # (height, width): one portrait
    paths = []
    for n in names:
        d = log_dir / "sensors" / "cameras" / n
        d.mkdir(parents=True)
        h, w = sizes[n]
        Image.fromarray(np.full((h, w, 3), 255, np.uint8)).save(d / "1.jpg")
        paths.append(str(d / "1.jpg"))
    (log_dir / "calibration").mkdir()
    feather.write_feather(pa.table({"sensor_name": names, "qw": [1.0, 1.0], "qx": [0.0, 0.0], "qy": [0.0, 0.0],
                                    "qz": [0.0, 0.0], "tx_m": [1.5, 0.5], "ty_m": [0.0, 0.9], "tz_m": [1.6, 1.6]}),
                          log_dir / "calibration" / "egovehicle_SE3_sensor.feather")
    feather.write_feather(pa.table({"sensor_name": names, "fx_px": [20.0, 21.0], "fy_px": [20.0, 21.0],
                                    "cx_px": [15.0, 20.0], "cy_px": [20.0, 15.0], "height_px": [40, 30],
                                    "width_px": [30, 40]}), log_dir / "calibration" / "intrinsics.feather")
    t = copy.copy(tables)
    t.camera_names = [names] * len(tables.sample_ids)
    t.camera_paths = [paths] * len(tables.sample_ids)
    item = MapDataset(t, np.array([0]), np.array([0]), lidar=False, cameras=True, sensors=SensorFiles())[0]
    assert item["images"].shape == (2, 3, 40, 40)
    assert item["images"][0, :, :, :30].min() > 0.95 and item["images"][0, :, :, 30:].max() == 0  # padded right
    assert item["images"][1, :, :30].min() > 0.95 and item["images"][1, :, 30:].max() == 0  # padded below
    assert item["intrinsics"][1, 0, 2] == 20.0 and item["ego_from_camera"][1, 1, 3] == pytest.approx(0.9)
    assert item["image_hw"].tolist() == [[40, 30], [30, 40]]  # each camera's own size, for the image-view targets
    assert collate([item, item])["image_hw"].shape == (2, 2, 2)


def test_read_lidar_turns_nuscenes_sweeps_into_the_label_frame(tmp_path):
    """A nuScenes sweep (x right, y forward) is read in the label frame (x forward, y left)."""
    from m3tr.datasets.sensors import read_lidar

    path = tmp_path / "sweep.pcd.bin"
    np.array([[1.0, 5.0, 0.5, 7.0, 0.0]], dtype=np.float32).tofile(path)
    np.testing.assert_allclose(read_lidar(path), [[5.0, -1.0, 0.5, 7.0]])
    (tmp_path / "bad.bin").write_bytes(b"\x00" * 8)
    with pytest.raises(ValueError, match="bad.bin"):
        read_lidar(tmp_path / "bad.bin")


def test_backbone_parameters_get_the_backbone_learning_rate():
    """The camera ResNet's parameters land in the backbone group (lr x backbone_lr_mult)."""
    import dataclasses

    from m3tr.model import build_model
    from m3tr.model.config import CameraLSSConfig, ModelConfig
    from m3tr.training.config import TrainConfig
    from m3tr.training.trainer import param_groups

    model_cfg = ModelConfig(bev_encoder="camera_lss", camera=CameraLSSConfig(backbone="resnet18"))
    model, _ = build_model(model_cfg)
    groups = {g["name"]: g for g in param_groups(model, TrainConfig())}
    resnet = {id(p) for p in model.bev_encoder.backbone.parameters()}
    assert {id(p) for p in groups["backbone"]["params"]} == resnet
    assert groups["backbone"]["lr"] == pytest.approx(TrainConfig().lr * TrainConfig().backbone_lr_mult)
    assert dataclasses.replace(TrainConfig()).backbone_prefixes == ("bev_encoder.backbone",)


def test_fused_optimizer_makes_the_plain_adamw_update():
    """build_optimizer's fused AdamW updates the parameters as the plain one does (float rounding)."""
    from m3tr.training.config import TrainConfig
    from m3tr.training.trainer import build_optimizer, param_groups

    cfg = TrainConfig(lr=2e-3, weight_decay=0.01)
    torch.manual_seed(0)
    fused_model = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.ReLU(), torch.nn.Linear(16, 3))
    plain_model = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.ReLU(), torch.nn.Linear(16, 3))
    plain_model.load_state_dict(fused_model.state_dict())
    fused = build_optimizer(fused_model, cfg, torch.device("cpu"))
    plain = torch.optim.AdamW(param_groups(plain_model, cfg), lr=cfg.lr, weight_decay=cfg.weight_decay)
    assert fused.param_groups[0]["fused"] and not plain.param_groups[0]["fused"]
    for step in range(20):
        x = torch.randn(32, 6, generator=torch.Generator().manual_seed(step))
        for model, opt in ((fused_model, fused), (plain_model, plain)):
            opt.zero_grad()
            model(x).square().mean().backward()
            opt.step()
    start = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.ReLU(), torch.nn.Linear(16, 3))
    for (name, a), b in zip(fused_model.state_dict().items(), plain_model.state_dict().values()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5, msg=name)
    assert any(float((a - b).abs().max()) > 1e-3 for a, b in zip(fused_model.state_dict().values(), start.state_dict().values()))


def test_deterministic_mode_is_set_without_importing_inductor():
    """The trainer's deterministic switch is torch's own (deterministic, warn only), and it does
    not import ``torch._inductor`` as ``torch.use_deterministic_algorithms`` does (2.6 s of
    start-up per training process)."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys, torch\n"
            "from m3tr.training.trainer import use_deterministic_algorithms\n"
            "before = torch.are_deterministic_algorithms_enabled()\n"
            "use_deterministic_algorithms()\n"
            "print(before, torch.are_deterministic_algorithms_enabled(),\n"
            "      torch.is_deterministic_algorithms_warn_only_enabled(), 'torch._inductor' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout.split()
    assert out == ["False", "True", "True", "False"]


def test_a_training_process_does_not_import_dynamo(tmp_path):
    """A training (the pipeline's, with its optimizer, schedule, checkpoints and validation)
    leaves ``torch._dynamo`` unimported: torch.optim's AdamW imports it on its first call (2.7 s
    of start-up per training process), the trainer's optimizer does not."""
    import subprocess
    import sys
    from pathlib import Path

    code = ("import sys\n"
            "from pathlib import Path\n"
            "sys.path.insert(0, 'tests')\n"
            "from training_world import make_world\n"
            "from m3tr.config import Params\n"
            "from m3tr.training import pipeline\n"
            "root = Path(sys.argv[1])\n"
            "params = make_world(root)\n"
            "params['train'].update(epochs=2, max_steps_per_epoch=2, checkpoint_every_steps=1)\n"
            "out = pipeline.train_model('m3tr_generalist', Params(params), root / 'data', root / 'models', track=False)\n"
            "print(out['global_step'], 'torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1]).stdout.split()
    assert out == ["4", "False"]


def test_each_plan_file_carries_its_models_training_and_a_stale_one_is_refused(tmp_path):
    """``check`` writes each model's training identity into its plan file, which model@ depends
    on for its training instead of the model:/train:/base: sections: a change of one model's training
    changes its plan file only, a neutral train key changes none, and a plan written for other
    parameters is refused naming the file."""
    import yaml

    from conftest import REPO
    from m3tr.study import check_study, write_plan
    from m3tr.training.config import check_planned_training, plan_training

    params = yaml.safe_load((REPO / "params.yaml").read_text())
    report = params["tables"]["datasets"]

    def plans(data, folder):
        write_plan(plan_training(check_study(Params(data), report), Params(data)), folder / "study_plan.json", folder / "plan")
        return {p.name: p.read_text() for p in (folder / "plan").glob("*.json")}

    before = plans(params, tmp_path / "a")
    name = "m3tr_expert_ego_lane_masked"
    check_planned_training(name, Params(params), tmp_path / "a" / "plan" / f"{name}.json")

    edited = copy.deepcopy(params)
    edited["models"][name].setdefault("train", {})["lr"] = 1e-3
    after = plans(edited, tmp_path / "b")
    assert [k for k in before if before[k] != after[k]] == [f"{name}.json"]
    stale = rf"{name}\.json: planned for other parameters .*differ in models\.{name}, train\); run dvc repro check"
    with pytest.raises(ConfigError, match=stale):
        check_planned_training(name, Params(edited), tmp_path / "a" / "plan" / f"{name}.json")

    neutral = copy.deepcopy(params)
    neutral["train"]["num_workers"] = 3
    assert plans(neutral, tmp_path / "c") == before

    validation = copy.deepcopy(params)
    validation["evaluate"]["thresholds_m"] = [1.0]
    changed = plans(validation, tmp_path / "d")
    assert all(changed[k] != before[k] for k in before if k != "base")


def test_linking_a_file_onto_a_link_of_itself_leaves_no_temporary_name(tmp_path):
    src = tmp_path / "a" / "best.pt"
    src.parent.mkdir()
    src.write_bytes(b"weights")
    dst = tmp_path / "b" / "best.pt"
    dst.parent.mkdir()
    pipeline._link_or_copy(src, dst)
    pipeline._link_or_copy(dst, src)  # back onto the same file: a rename between two links would be a no-op
    assert sorted(f.name for f in src.parent.iterdir()) == ["best.pt"]
    assert sorted(f.name for f in dst.parent.iterdir()) == ["best.pt"]
    assert src.read_bytes() == dst.read_bytes() == b"weights"
