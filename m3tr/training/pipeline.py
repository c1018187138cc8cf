"""Train and predict one entry of the ``models:`` section (what ``stages/model.py`` calls).

Outputs of :func:`train_model` under ``<models_root>/<name>/``: ``checkpoint.pt`` (the
final training state), ``best.pt`` (weights of the best validation epoch + the model
configuration), ``run.json`` (MLflow run id, epochs, parameters). :func:`predict_model`
writes ``<predictions_root>/<name>/predictions.parquet``.

A training in progress keeps its resume state outside those outputs, in
``<checkpoints_root>/<name>/<fingerprint>/`` (``checkpoint.pt``, ``best.pt``; default
``checkpoints/`` beside ``models/``, in the repository itself for a queued ``dvc exp run``):
DVC deletes ``models/<name>`` before it re-runs ``model@<name>``, so a killed ``dvc repro``
or ``dvc exp run`` resumes from there on the next run of the same command. The folder is
named by :func:`fingerprint`, the identity of everything the training reads (its
parameters, the stage's tables and sensor files, the code), so a checkpoint of other
parameters or data is never resumed.

When a model's training has finished, the folder keeps the finished state: the files of
``models/<name>/`` (hard links where the file system allows, so no second copy on disk)
and ``finished.json`` naming them and the fingerprint, written last. The next
:func:`train_model` of the same fingerprint (``model@<name>`` re-run because only
``predict:`` or ``evaluate:`` changed) restores ``models/<name>/`` from it instead of
training (:func:`restore_finished`); a kept state that does not load or is of another
fingerprint is logged, removed and trained again. Only the latest finished fingerprint of a
model is kept: a training that finishes removes the finished states of its other
fingerprints (interrupted ones stay, to be resumed, and are logged). The base keeps none:
``base@<dataset>`` re-runs only when its training does.

The shared prior-free base of a dataset (the ``base:`` section) trains the same way with
:func:`train_base` into ``<models_root>/base/<dataset>/`` (resume state in
``<checkpoints_root>/base/<dataset>/<fingerprint>/``). With the base enabled, every model of
the dataset starts from its checkpoint (:func:`m3tr.training.init.load_matching`: the tensors
whose name and shape match) and trains its own budget; the base's checkpoint is one of the
training's inputs (:meth:`Job.input_files`, its fingerprint), and its path, MLflow run and
content digest are in the model's ``run.json`` (``init``) and MLflow run (``init.*`` tags).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import torch

from m3tr import tracking
from m3tr.config import ConfigError, Params, flatten, from_dict, to_dict
from m3tr.errors import InputError
from m3tr.evaluation.config import EvaluateConfig
from m3tr.io import write_json
from m3tr.model.config import ModelConfig, dataset_kwargs
from m3tr.schema import write_table
from m3tr.study import BASE_DIR, ModelSpec, base_spec, dataset_base_plan, model_spec
from m3tr.training.checkpoint import load_checkpoint
from m3tr.training.config import (
    PredictConfig,
    TrainConfig,
    base_config,
    base_train_config,
    model_section,
    predict_config,
    train_config,
    training_identity,
)
from m3tr.training.data import MapDataset, MapTables, TablePaths
from m3tr.training.ddp import DistContext, broadcast_object, init_distributed
from m3tr.training.predict import predict
from m3tr.training.samplers import regime_pairs
from m3tr.training.trainer import BEST, CHECKPOINT, Trainer, seed_everything

log = logging.getLogger(__name__)

#: ``(predictions, tables, sample_index, scenarios) -> {"val/mAP_C": ..., ...}``
EvaluateFn = Callable[[pa.Table, MapTables, np.ndarray, list[str]], dict[str, float]]


@dataclass(frozen=True)
class Job:
    """Everything one model's training needs, parsed from the parameters once (:func:`resolve_job`).

    Attributes:
        name: the model (``models:`` key) or the base (``base/<dataset>``).
        spec: its ``models:`` entry.
        model_raw: its ``model:`` section after the method preset and its overrides, as written
            (what the checkpoint's configuration and the training identity record).
        train: its ``train:`` section after its overrides.
        paths: the tables it reads.
        model_config: ``model_raw`` parsed.
        evaluate: the ``evaluate:`` section the validation reads (None: the study has none; the
            validation then takes the defaults with the model's point dimensions).
        init_from: the checkpoint it starts from (the shared base), if any.
    """

    name: str
    spec: ModelSpec
    model_raw: dict[str, Any]
    train: TrainConfig
    paths: TablePaths
    model_config: ModelConfig
    evaluate: EvaluateConfig | None = None
    init_from: Path | None = None

    def input_files(self) -> list[Path]:
        """Every file the training reads besides the sensor files, fingerprinted by content
        (:func:`fingerprint`): the tables and the checkpoint it starts from (``init_from``),
        so that a checkpoint of other inputs is never resumed."""
        return self.paths.files() + ([self.init_from] if self.init_from is not None else [])


def evaluate_config(params: Params) -> EvaluateConfig | None:
    """The ``evaluate:`` section, parsed strictly (once); None when the study has none."""
    return params.section(EvaluateConfig, "evaluate") if "evaluate" in params else None


def _job(name: str, spec: ModelSpec, train: TrainConfig, params: Params, paths: TablePaths) -> Job:
    model_raw = model_section(spec, params, name)
    model_cfg = from_dict(ModelConfig, model_raw, f"model (method {spec.method!r}, model {name!r})")
    return Job(name, spec, model_raw, train, paths, model_cfg, evaluate_config(params))


def resolve_job(name: str, params: Params, data_root: str | Path = "data") -> Job:
    """Parse the parameters of model ``name`` (all sections strictly: bad keys fail before any work)."""
    spec = model_spec(name, params)
    datasets = params.get("datasets") or {}
    if datasets and spec.dataset not in datasets:
        raise ConfigError(f"models.{name}.dataset: {spec.dataset!r} is not in the datasets section {sorted(datasets)}")
    return _job(name, spec, train_config(spec, params, name), params, TablePaths.for_dataset(spec.dataset, data_root))


def resolve_base_job(dataset: str, params: Params, data_root: str | Path = "data") -> Job:
    """The shared base of ``dataset``: the prior-free method preset on ``model:``, trained on
    ``train:`` with ``base.train``'s overrides (:func:`m3tr.training.config.base_train_config`)."""
    return _job(f"{BASE_DIR}/{dataset}", base_spec(dataset), base_train_config(params), params,
                TablePaths.for_dataset(dataset, data_root))


def base_dir(dataset: str, models_root: str | Path) -> Path:
    """``<models_root>/base/<dataset>/``: the outputs of ``base@<dataset>``."""
    return Path(models_root) / BASE_DIR / dataset


def base_checkpoint(dataset: str, params: Params, models_root: str | Path) -> Path | None:
    """The base checkpoint the models of ``dataset`` start from (None: the base is disabled).

    Raises:
        MissingFileError: the base is enabled but ``base@<dataset>`` has not trained it (or
            trained it disabled): run ``dvc repro base@<dataset>``.
    """
    from m3tr.errors import MissingFileError

    cfg = base_config(params)
    if not cfg.enabled:
        return None
    folder = base_dir(dataset, models_root)
    path = folder / (BEST if cfg.checkpoint == "best" else CHECKPOINT)
    if not path.is_file():
        raise MissingFileError(f"{path}: base.enabled is true but the base of dataset {dataset!r} is not trained; "
                               f"run dvc repro base@{dataset} (stages/base.py)")
    return path


def bev_record(model_cfg) -> dict[str, Any]:
    """What ``run.json`` records of the model's BEV encoder: ``encoder`` (``lidar_bev`` or
    ``camera_lss``), ``sensors`` it reads at prediction (``lidar``, ``cameras``) and the
    camera ``backbone`` (``None`` for the LiDAR encoder)."""
    kwargs = dataset_kwargs(model_cfg)
    camera = model_cfg.bev_encoder == "camera_lss"
    return {"encoder": model_cfg.bev_encoder, "sensors": [s for s in ("lidar", "cameras") if kwargs[s]],
            "backbone": model_cfg.camera.backbone if camera else None}


def training_scenarios(spec: ModelSpec, tables: MapTables) -> list[str]:
    if spec.regime == "no_prior":
        return ["no_prior"]
    return list(spec.scenarios) or list(tables.scenario_names)


def eval_scenarios(spec: ModelSpec, tables: MapTables) -> list[str]:
    """The scenarios a model is predicted and evaluated on (see :class:`ModelSpec`)."""
    if spec.eval_scenarios:
        return list(spec.eval_scenarios)
    if spec.regime == "no_prior":
        return list(tables.scenario_names)
    return training_scenarios(spec, tables)


def build_train_set(job: Job, tables: MapTables) -> MapDataset:
    """The regime's (sample, scenario) pairs of the training split."""
    train_idx = tables.split_samples("train", job.train.max_train_samples)
    scen = training_scenarios(job.spec, tables)
    s_local, k = regime_pairs(job.spec.regime, tables.defined[train_idx], tables.scenario_names, scen, job.train.seed)
    ds = MapDataset(tables, train_idx[s_local], k, **dataset_kwargs(job.model_config, job.train.cache_lidar, training=True))
    log.info("%s: %d training pairs (%d samples x scenarios %s, regime %s)", job.name, len(ds), len(train_idx),
             scen, job.spec.regime)
    return ds


#: Source files whose code defines what a checkpoint means (model, losses, matching, data,
#: loop, validation metric, parsing): the library code a training depends on.
_CODE_ROOT = Path(__file__).resolve().parents[1]
_CODE_FILES = ("model", "training", "evaluation", "geometry.py", "datasets/av2.py",
               "datasets/nuscenes.py", "datasets/sensors.py", "study.py", "schema.py", "config.py", "constants.py")


def code_fingerprint() -> str:
    """MD5 over the sources that define the computation: a checkpoint written by other code
    (e.g. before a change to the model) is not resumed."""
    digest = hashlib.md5()
    for name in _CODE_FILES:
        path = _CODE_ROOT / name
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            digest.update(str(f.relative_to(_CODE_ROOT)).encode())
            digest.update(f.read_bytes())
    return digest.hexdigest()


def _file_digest(path: Path) -> str:
    digest = hashlib.md5()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def sensor_fingerprint(tables: MapTables) -> str:
    """MD5 over the size of every sensor file the samples table names (missing: -1).

    The samples table (fingerprinted by content) holds the files' paths; their sizes stand
    in for their contents, which are too large to hash at every start (and their modification
    times change when DVC checks them out)."""
    digest = hashlib.md5()
    files = [p for p in tables.lidar_paths if p] + [p for paths in tables.camera_paths for p in paths]
    for path in files:
        try:
            size = os.stat(path).st_size
        except OSError:
            size = -1
        digest.update(f"{size},".encode())
    return digest.hexdigest()


def fingerprint(job: Job, tables: MapTables | None = None, params: Params | None = None) -> str:
    """Identity of a training: everything that determines its weights.

    That is :func:`~m3tr.training.config.training_identity` (the model's ``models:`` entry, the
    ``model:`` and ``train:`` sections as the model sees them, the validation's ``evaluate:``
    keys), the contents of :meth:`Job.input_files`, the sizes of the
    sensor files (:func:`sensor_fingerprint`, with ``tables``) and the code
    (:func:`code_fingerprint`) -- the training's part of the parameters and dependencies of
    ``model@<model>``.
    """
    blob = json.dumps(training_identity(job.spec, job.model_raw, job.train, params), sort_keys=True)
    parts = [blob] + [_file_digest(p) for p in job.input_files()]
    if tables is not None:
        parts.append(sensor_fingerprint(tables))
    parts.append(code_fingerprint())
    return hashlib.md5("\n".join(parts).encode()).hexdigest()


def checkpoints_root(models_root: str | Path) -> Path:
    """Default root of the resume state: ``checkpoints/`` beside ``models_root``; inside a
    temporary ``dvc exp run`` workspace (``<repo>/.dvc/tmp/exps/<tmp>/...``) the same place
    in the repository itself, which outlives the workspace."""
    return tracking.outside_exp_workspace(Path(models_root).resolve().parent / "checkpoints")


def checkpoint_dir(name: str, fp: str, root: str | Path) -> Path:
    """``<root>/<name>/<fingerprint>/``: the resume state of one training."""
    return Path(root) / name / fp


#: The marker of a finished training's kept state (written last): its fingerprint and files.
FINISHED = "finished.json"
#: The files of ``models/<name>/`` a finished training keeps beside its resume state.
KEPT_FILES = (CHECKPOINT, BEST, "run.json", "config.json", tracking.RECORD)


def restore_finished(name: str, out_dir: Path, work_dir: Path, fp: str) -> dict[str, Any] | None:
    """``out_dir`` restored from the finished training kept in ``work_dir`` (fingerprint ``fp``).

    The kept files are linked into ``out_dir`` (copied where hard links fail), replacing
    files of the same name there; nothing else in ``out_dir`` is touched.

    Returns:
        The kept ``run.json`` (the training's summary); None when ``work_dir`` holds no finished
        training, or one that does not load or is of another fingerprint (logged and removed:
        the training then runs).
    """
    marker = work_dir / FINISHED
    if not marker.is_file():
        return None
    try:
        kept = json.loads(marker.read_text())
        if not isinstance(kept, dict) or kept.get("fingerprint") != fp:
            raise InputError(f"{marker}: written for fingerprint {kept.get('fingerprint') if isinstance(kept, dict) else kept!r}")
        files = kept.get("files")
        if not isinstance(files, list) or not set(files) <= set(KEPT_FILES) or "run.json" not in files:
            raise InputError(f"{marker}: files {files!r} are not a finished training's (some of {list(KEPT_FILES)})")
        for file_name in (CHECKPOINT, BEST):
            if file_name in files and load_checkpoint(work_dir / file_name, require=("model",)).get("fingerprint") != fp:
                raise InputError(f"{work_dir / file_name}: written for another fingerprint")
        summary = json.loads((work_dir / "run.json").read_text())
        if not isinstance(summary, dict) or not isinstance(summary.get("history"), list):
            raise InputError(f"{work_dir / 'run.json'}: not a training's run.json (no history)")
    except (InputError, OSError, ValueError) as err:
        log.warning("%s: the kept finished training in %s is ignored and removed (%s); training again", name, work_dir, err)
        shutil.rmtree(work_dir, ignore_errors=True)
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    for file_name in files:
        _link_or_copy(work_dir / file_name, out_dir / file_name)
    log.info("%s: the finished training of fingerprint %s restored from %s (nothing to train)", name, fp, work_dir)
    return summary


def _keep_finished(name: str, out_dir: Path, work_dir: Path, fp: str) -> None:
    """Keep the outputs of the finished training in ``work_dir`` (see :func:`restore_finished`),
    then remove the finished states of the model's other fingerprints."""
    files = [f for f in KEPT_FILES if (out_dir / f).is_file()]
    for file_name in files:
        _link_or_copy(out_dir / file_name, work_dir / file_name)
    write_json(work_dir / FINISHED, {"fingerprint": fp, "files": files})
    for other in sorted(work_dir.parent.iterdir()):
        if other.is_dir() and other.name != fp and (other / FINISHED).is_file():
            shutil.rmtree(other, ignore_errors=True)
            log.info("%s: the finished training of fingerprint %s removed (only the latest is kept)", name, other.name)


def _seed_from_outputs(out_dir: Path, work_dir: Path, fp: str) -> None:
    """A finished training of the same fingerprint in ``out_dir`` (run by hand, not by DVC)
    is continued from there: nothing to train again."""
    if (work_dir / CHECKPOINT).is_file() or not (out_dir / CHECKPOINT).is_file():
        return
    if load_checkpoint(out_dir / CHECKPOINT).get("fingerprint") != fp:
        return
    work_dir.mkdir(parents=True, exist_ok=True)
    for name in (CHECKPOINT, BEST):
        if (out_dir / name).is_file():
            _link_or_copy(out_dir / name, work_dir / name)
    if (out_dir / tracking.RECORD).is_file():  # its recorded run, continued (a copy: the record is rewritten)
        shutil.copyfile(out_dir / tracking.RECORD, work_dir / tracking.RECORD)


def _link_or_copy(src: Path, dst: Path) -> None:
    """``dst`` with the content of ``src`` (a hard link where the file system allows); nothing
    to do when ``dst`` already is ``src`` (a rename onto another link of the same file would
    leave the temporary name behind)."""
    if dst.exists() and os.path.samefile(src, dst):
        return
    tmp = dst.with_name(f".{dst.name}.tmp")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copy2(src, tmp)
    os.replace(tmp, dst)


def default_evaluate(job: Job, config: EvaluateConfig | None) -> EvaluateFn:
    """Validation metrics through :mod:`m3tr.evaluation` (tables read once).

    The returned function gives ``val/mAP_C`` and ``val/mAP`` (means over the scenarios)
    and ``val/<scenario>/mAP_C``, ``val/<scenario>/mAP``. Evaluation parameters come from
    ``config`` (the ``evaluate:`` section, :attr:`Job.evaluate`) when it has an entry for the
    dataset, else the defaults with the model's point dimensions.
    """
    from m3tr.evaluation.evaluate import EvalParams, evaluate_scenario
    from m3tr.schema import read_table

    eval_params = EvalParams(dims=job.model_config.point_dims)
    if config is not None and job.spec.dataset in config.dims:
        eval_params = config.params_for(job.spec.dataset)
    gt = read_table(job.paths.instances, "instances")
    scen_table = read_table(job.paths.scenarios, "scenarios")
    ss_table = read_table(job.paths.scenario_samples, "scenario_samples")

    def evaluate(predictions: pa.Table, tables: MapTables, sample_index: np.ndarray, scenarios: list[str]):
        samples = [str(s) for s in tables.sample_ids[sample_index]]
        out: dict[str, float] = {}
        per: dict[str, list[float]] = {"mAP_C": [], "mAP": []}
        for scen in scenarios:
            res = evaluate_scenario(gt, predictions, scen_table, ss_table, scen, eval_params, samples=samples)
            values = {"mAP_C": res["completion"]["mAP"], "mAP": res["all"]["mAP"]}
            for key, value in values.items():
                if value is not None:
                    out[f"val/{scen}/{key}"] = float(value)
                    per[key].append(float(value))
        out.update({f"val/{k}": float(np.mean(v)) for k, v in per.items() if v})
        return out

    return evaluate


def make_validator(job: Job, tables: MapTables, evaluate: EvaluateFn | None):
    """``(model, epoch) -> metrics`` on the val split under the model's eval scenarios
    (``evaluate``, default :func:`default_evaluate` with :attr:`Job.evaluate`)."""
    if job.train.val_every_epochs == 0 or not (tables.split == "val").any():
        return None
    evaluate = evaluate or default_evaluate(job, job.evaluate)
    val_idx = tables.split_samples("val", job.train.val_max_samples)
    scen = eval_scenarios(job.spec, tables)
    kwargs = dataset_kwargs(job.model_config, job.train.cache_lidar)

    def validate(model, epoch: int) -> dict[str, float]:
        device = next(model.parameters()).device
        preds = predict(model, tables, val_idx, scen, job.spec.uses_prior, device,
                        batch_size=job.train.batch_size, dataset_kwargs=kwargs, progress=False)
        return evaluate(preds, tables, val_idx, scen)

    return validate


def train_model(
    name: str,
    params: Params,
    data_root: str | Path = "data",
    models_root: str | Path = "models",
    track: bool = True,
    evaluate: EvaluateFn | None = None,
    on_step: Callable[[int], None] | None = None,
    ctx: DistContext | None = None,
    checkpoints_root_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Train model ``name`` of the ``models:`` section (resuming a matching checkpoint).

    Args:
        name: key of the ``models:`` section.
        params: ``params.yaml``, loaded once by the stage.
        data_root: where ``labels/``, ``split/``, ``scenarios/`` are.
        models_root: outputs go to ``<models_root>/<name>/``.
        track: log to MLflow (rank 0 only).
        evaluate: validation metrics function (default: :func:`default_evaluate`).
        on_step: hook called after every optimizer step.
        ctx: DDP context (default: from the ``torchrun`` environment).
        checkpoints_root_dir: root of the resume state (default :func:`checkpoints_root`);
            the training resumes from ``<root>/<name>/<fingerprint>/checkpoint.pt``, or, when
            that folder keeps a finished training, restores ``<models_root>/<name>/`` from it
            without training (:func:`restore_finished`).

    Returns:
        The content of ``run.json`` (also written, by rank 0) plus ``step_losses`` (the
        loss of every optimizer step of this call), ``resumed_from_step`` (None for a
        fresh start) and ``restored_from`` (the kept finished state restored instead of
        training, else None).
    """
    job = resolve_job(name, params, data_root)
    job = dataclasses.replace(job, init_from=base_checkpoint(job.spec.dataset, params, models_root))
    return _train_job(job, params, Path(models_root) / name, models_root, track, evaluate, on_step, ctx,
                      checkpoints_root_dir, keep_finished=True)


def train_base(
    dataset: str,
    params: Params,
    data_root: str | Path = "data",
    models_root: str | Path = "models",
    track: bool = True,
    evaluate: EvaluateFn | None = None,
    on_step: Callable[[int], None] | None = None,
    ctx: DistContext | None = None,
    checkpoints_root_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Train the shared prior-free base of ``dataset`` into ``<models_root>/base/<dataset>/``
    (resuming a matching checkpoint), as :func:`train_model` trains a model.

    With ``base.enabled: false``, or when no model of ``models:`` is trained on the dataset,
    nothing is trained: ``run.json`` says so (``{"enabled": false}``) and the folder holds
    nothing else, so that the models, which depend on it, do not re-run.

    Returns:
        As :func:`train_model`, with ``enabled``; only ``enabled`` and ``dataset`` when disabled.
    """
    out_dir = base_dir(dataset, models_root)
    base_config(params)  # parsed strictly
    if not dataset_base_plan(dataset, params)["enabled"]:
        if out_dir.exists():
            shutil.rmtree(out_dir)
        summary = {"enabled": False, "dataset": dataset}
        if os.environ.get("RANK", "0") == "0":
            write_json(out_dir / "run.json", summary)
        log.info("base of %s: not trained (base.enabled: false, or no model on the dataset)", dataset)
        return summary
    job = resolve_base_job(dataset, params, data_root)
    summary = _train_job(job, params, out_dir, models_root, track, evaluate, on_step, ctx, checkpoints_root_dir)
    return {"enabled": True, **summary}


def _train_job(job: Job, params: Params, out_dir: Path, models_root: str | Path, track: bool, evaluate: EvaluateFn | None,
               on_step: Callable[[int], None] | None, ctx: DistContext | None,
               checkpoints_root_dir: str | Path | None, keep_finished: bool = False) -> dict[str, Any]:
    """Train ``job`` into ``out_dir`` (what :func:`train_model` and :func:`train_base` share);
    with ``keep_finished``, restore it from a kept finished training of its fingerprint
    instead, and keep the finished state when it has trained."""
    name = job.name
    ctx = ctx or init_distributed(job.train.device)
    model_cfg = job.model_config
    tables = MapTables(job.paths, model_cfg.num_points, model_cfg.point_dims)
    train_set = build_train_set(job, tables)
    fp = fingerprint(job, tables, params)
    root = Path(checkpoints_root_dir) if checkpoints_root_dir is not None else checkpoints_root(models_root)
    work_dir = checkpoint_dir(name, fp, root)
    if keep_finished:
        restored = broadcast_object(restore_finished(name, out_dir, work_dir, fp) if ctx.is_main else None, ctx)
        if restored is not None:
            return {**restored, "step_losses": [], "resumed_from_step": None, "restored_from": str(work_dir)}
    if ctx.is_main:
        _prepare_work_dir(name, out_dir, work_dir, fp, root)

    from m3tr.model import build_model

    seed_everything(job.train.seed)
    model, criterion = build_model(model_cfg)
    init = _init_from(model, job.init_from) if job.init_from is not None else None
    config = {"name": name, "model": job.model_raw, "train": to_dict(job.train), "spec": to_dict(job.spec)}
    run = _start_run(job, tables, work_dir, fp, init) if track and ctx.is_main else tracking.Run.disabled()
    trainer = Trainer(model, criterion, train_set, job.train, work_dir, ctx=ctx,
                      validate=make_validator(job, tables, evaluate),
                      run=run, fingerprint=fp, config=config, on_step=on_step)
    try:
        result = trainer.fit()
    except BaseException:
        run.end("KILLED")
        raise
    summary = _run_summary(job, tables, train_set, trainer, result, run, ctx, config)
    summary["init"] = init
    if ctx.is_main:
        _write_outputs(out_dir, work_dir, summary, config, run)
        if keep_finished:
            _keep_finished(name, out_dir, work_dir, fp)
        else:
            _remove_work_dir(work_dir)
    summary["step_losses"] = result.step_losses
    summary["resumed_from_step"] = result.resumed_from_step
    summary["restored_from"] = None
    return summary


def _init_from(model: torch.nn.Module, path: Path) -> dict[str, Any]:
    """Start ``model`` from the checkpoint at ``path`` (:func:`m3tr.training.init.load_matching`);
    what ``run.json`` and MLflow record of it: the checkpoint's path, MLflow run, step and digest,
    and how many tensors were copied."""
    from m3tr.training.init import load_matching

    state = load_checkpoint(path, require=("model",))
    report = load_matching(model, state["model"])
    base_run = path.parent / "run.json"
    source = json.loads(base_run.read_text()) if base_run.is_file() else {}
    return {"checkpoint": str(path), "md5": _file_digest(path), "run_id": state.get("run_id"),
            "model": source.get("model"), "global_step": source.get("global_step"), **report.summary(),
            "kept_tensors": list(report.kept)}


def _prepare_work_dir(name: str, out_dir: Path, work_dir: Path, fp: str, root: Path) -> None:
    """Seed the resume state from the outputs of an identical finished run; log interrupted others."""
    _seed_from_outputs(out_dir, work_dir, fp)
    others = sorted(d.name for d in (root / name).glob("*")
                    if d.is_dir() and d.name != fp and not (d / FINISHED).is_file())
    if others:
        log.info("%s: %d interrupted training(s) of other parameters or data kept in %s (delete to free space)",
                 name, len(others), root / name)


def _start_run(job: Job, tables: MapTables, work_dir: Path, fp: str, init: dict[str, Any] | None = None) -> tracking.Run:
    """The training's MLflow run: the run of the resumed checkpoint (same fingerprint), or a new one."""
    resume_id = None
    ckpt = work_dir / CHECKPOINT
    if ckpt.is_file():
        state = load_checkpoint(ckpt)
        if state.get("fingerprint") == fp:
            resume_id = state.get("run_id")
    s = job.spec
    tags = {"method": s.method, "regime": s.regime, "scenario": ",".join(training_scenarios(s, tables)),
            "model_name": job.name, "m3tr.role": "base" if job.name.startswith(f"{BASE_DIR}/") else "model"}
    if init is not None:
        tags.update({"init.checkpoint": init["checkpoint"], "init.md5": init["md5"], "init.run_id": init["run_id"],
                     "init.global_step": init["global_step"], "init.copied_tensors": init["copied"]})
    params = {"model": job.model_raw, "train": to_dict(job.train), "spec": to_dict(s)}
    if job.train.mlflow == "tables":
        return tracking.RecordedRun(work_dir / tracking.RECORD, s.dataset, job.name, tags, params)
    return tracking.start_run(s.dataset, job.name, tags=tags, params=params, resume_run_id=resume_id)


def _run_summary(job: Job, tables: MapTables, train_set: MapDataset, trainer: Trainer, result, run: tracking.Run,
                 ctx: DistContext, config: dict[str, Any]) -> dict[str, Any]:
    """The content of ``run.json``: what was trained, its budget, its best epoch and history."""
    return {
        "model": job.name,
        "run_id": run.run_id,
        "mlflow": ("recorded" if isinstance(run, tracking.RecordedRun) else "live") if run.enabled else None,
        "tracking_uri": tracking.tracking_uri() if run.enabled else None,
        "experiment": tracking.experiment_name(job.spec.dataset) if run.enabled else None,
        "method": job.spec.method,
        "regime": job.spec.regime,
        "dataset": job.spec.dataset,
        "train_scenarios": training_scenarios(job.spec, tables),
        "eval_scenarios": eval_scenarios(job.spec, tables),
        "epochs": job.train.epochs,
        "epoch_over": job.train.epoch_over,
        "epoch_items": trainer.epoch_items,
        "steps_per_epoch": trainer.steps_per_epoch,
        "total_steps": trainer.total_steps,
        "effective_batch": job.train.batch_size * ctx.world_size * trainer.accum,
        "global_step": result.global_step,
        "train_pairs": len(train_set),
        "train_samples": train_set.num_samples,
        "world_size": ctx.world_size,
        "bev": bev_record(job.model_config),
        "best_epoch": result.best_epoch,
        "best_value": result.best_value,
        "best_metric": f"val/{job.train.best_metric}",
        "history": result.history,
        "params": flatten(config),
    }


def _write_outputs(out_dir: Path, work_dir: Path, summary: dict[str, Any], config: dict[str, Any],
                   run: tracking.Run) -> None:
    """The DVC output ``models/<name>/`` (checkpoints, ``run.json``, ``config.json``), logged to the run."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for file_name in (CHECKPOINT, BEST):
        if (work_dir / file_name).is_file():
            _link_or_copy(work_dir / file_name, out_dir / file_name)
    write_json(out_dir / "run.json", _jsonable(summary))
    write_json(out_dir / "config.json", _jsonable(config))
    run.log_artifact(out_dir / "config.json")
    run.log_artifact(out_dir / BEST, "checkpoints")
    run.log_artifact(out_dir / "run.json")
    run.end()
    if isinstance(run, tracking.RecordedRun):  # replayed into MLflow by the tables stage
        shutil.copyfile(run.path, out_dir / tracking.RECORD)


def _remove_work_dir(work_dir: Path) -> None:
    """The resume state of a finished training removed (nothing is left to resume), and its
    parent folders where empty."""
    shutil.rmtree(work_dir, ignore_errors=True)
    for empty in (work_dir.parent, work_dir.parent.parent):
        try:
            empty.rmdir()
        except OSError:
            break


def _jsonable(obj):
    return json.loads(json.dumps(obj, default=lambda v: v.item() if hasattr(v, "item") else str(v)))


def load_trained(model_dir: str | Path, which: str = "best", device: str | torch.device = "cpu"):
    """Rebuild a trained model from ``best.pt`` / ``checkpoint.pt``: ``(model, config dict)``."""
    from m3tr.model import build_model

    path = Path(model_dir) / (BEST if which == "best" else CHECKPOINT)
    state = load_checkpoint(path, map_location=device, require=("model", "config"))
    config = state["config"]
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        raise InputError(f"{path}: the checkpoint's config holds no model section (config.model); train the model again")
    model, _ = build_model(from_dict(ModelConfig, config["model"], f"{path}:config.model"))
    model.load_state_dict(state["model"])
    return model.to(device).eval(), config


def predict_model(
    name: str,
    params: Params,
    data_root: str | Path = "data",
    models_root: str | Path = "models",
    predictions_root: str | Path = "predictions",
) -> Path:
    """Write ``<predictions_root>/<name>/predictions.parquet`` for every eval scenario of the model.

    The model is rebuilt from its checkpoint's own configuration; the parameters give the
    ``predict:`` section and the model's dataset and scenarios.
    """
    pcfg: PredictConfig = predict_config(params)
    job = resolve_job(name, params, data_root)
    ecfg = job.evaluate or EvaluateConfig()
    split = ecfg.split
    device = torch.device("cuda" if pcfg.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if pcfg.device == "auto" else pcfg.device))
    model, config = load_trained(Path(models_root) / name, pcfg.checkpoint, device)
    model_cfg = model.cfg
    tables = MapTables(job.paths, model_cfg.num_points, model_cfg.point_dims)
    idx = tables.split_samples(split, pcfg.max_samples, ecfg.load_interval)
    scen = eval_scenarios(job.spec, tables)
    table = predict(model, tables, idx, scen, job.spec.uses_prior, device, pcfg.batch_size, pcfg.score_threshold,
                    pcfg.max_num, dataset_kwargs(model_cfg, cache_lidar=False))
    out = Path(predictions_root) / name / "predictions.parquet"
    write_table(table, out, "predictions")
    log.info("%s: %d predictions for %d samples x %d scenarios -> %s", name, table.num_rows, len(idx), len(scen), out)
    return out


def training_curves(history: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The per-epoch curves of a training (``run.json``'s ``history``) as plot rows (DVC's
    ``plots/train`` and ``plots/val``).

    Returns:
        ``(loss, validation)``: per epoch ``epoch``, ``step`` (optimizer steps so far) and
        ``train_loss`` (the epoch's mean loss); per validated epoch ``epoch``, ``step``,
        ``val_mAP_C`` and ``val_mAP`` in percent (``history`` holds fractions).
    """
    def value(v: Any, scale: float = 1.0) -> float | None:
        return None if v is None else scale * float(v)

    loss = [{"epoch": int(h["epoch"]), "step": int(h["step"]), "train_loss": value(h.get("train/epoch_loss"))}
            for h in history]
    validation = [{"epoch": int(h["epoch"]), "step": int(h["step"]), "val_mAP_C": value(h.get("val/mAP_C"), 100.0),
                   "val_mAP": value(h.get("val/mAP"), 100.0)} for h in history if "val/mAP_C" in h or "val/mAP" in h]
    return loss, validation
