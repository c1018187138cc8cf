"""Typed configuration of training and prediction: the ``train:`` and ``predict:`` sections.

The study's models (``models:``: method presets, regimes, scenarios, datasets) are
:mod:`m3tr.study`; a model's training reads :func:`train_config` (``train:`` with the model's
own overrides) and :func:`model_section` (``model:`` with its method preset and overrides).
:func:`check_training` parses both for every model before anything runs (the ``check``
stage), and checks the camera encoder's ImageNet weights.

The ``base:`` section (:class:`BaseConfig`) is the shared prior-free base every model of a
dataset fine-tunes from: the ``maptrv2`` method preset of the ``model:`` section (no prior),
trained once per dataset on :func:`base_train_config` (``train:`` with ``base.train``'s
overrides). Fine-tuning from it is a CPU-budget deviation from the paper, which trains every
model from scratch (``profiles/paper.yaml`` disables it; ``docs/benchmark.md``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from m3tr.config import Checked, ConfigError, FieldError, Params, Range, from_dict, merge_overrides, to_dict
from m3tr.study import BASE_DIR, METHOD_PRESETS, ModelSpec, base_spec, load_models


@dataclass(frozen=True)
class TrainConfig(Checked):
    """The ``train:`` section: optimisation, schedule, checkpoints and validation.

    What an epoch is (``epoch_over``):

    * ``pairs``: one pass over the regime's (sample, scenario) pairs. The generalist's
      epoch is then n times an expert's (every sample under each of its n scenarios) and
      the naive generalist's is an expert's (each sample under one scenario).
    * ``samples``: one pass over the *base data*, as many items as the regime has distinct
      training samples, the count the paper uses (experts 24 AV2 / 110 nuScenes epochs,
      the generalist 54 / 224). The items are read from one seeded stream of shuffled pair
      permutations that continues from epoch to epoch, so the generalist sees each of its
      n-fold pairs once every n epochs, as MapTRv2's iteration-based runner does over the
      n-fold dataset. The generalist and the naive generalist train on the same samples,
      so they take the same optimizer steps per epoch (the released configs fix the naive
      generalist's iterations to the generalist's).

    Attributes:
        epochs: training epochs (see ``epoch_over``).
        epoch_over: ``pairs`` or ``samples``, what one epoch passes over.
        batch_size: samples per process and forward pass.
        grad_accum_steps: forward passes accumulated per optimizer step (effective batch =
            batch_size x grad_accum_steps x processes).
        effective_batch_size: samples per optimizer step over all processes; when set,
            the accumulation is derived at run time as ``effective_batch_size / (batch_size
            x processes)`` (an error where that is not a whole number) and
            ``grad_accum_steps`` must stay 1. Null: ``grad_accum_steps`` as given.
        lr: AdamW learning rate of the non-backbone parameters.
        weight_decay: AdamW weight decay.
        backbone_lr_mult: learning-rate factor of parameters whose name starts with one of
            ``backbone_prefixes``.
        backbone_prefixes: parameter-name prefixes of the (image) backbone.
        warmup_steps: linear warm-up length in optimizer steps.
        warmup_start_factor: learning-rate factor at step 0 of the warm-up.
        min_lr_ratio: final learning-rate factor of the cosine schedule.
        grad_clip_norm: maximum global gradient norm (0 disables clipping).
        amp: mixed precision (float16 autocast + gradient scaling) on CUDA; ignored on CPU.
        seed: seed of model initialisation, shuffling and every random number generator.
        deterministic: deterministic algorithms (CPU training is then reproducible bit
            for bit on the same machine and thread count).
        device: ``auto`` takes CUDA when present.
        mlflow: ``live``: the training's MLflow run is written while it trains (watch it in
            the MLflow UI); ``tables``: the training records the same run in
            ``models/<model>/mlflow_run.json`` without importing MLflow, and the ``tables``
            stage writes it to MLflow (:func:`m3tr.tracking.replay`), saving each training
            process MLflow's start-up (``docs/performance.md``). The weights do not depend on it.
        num_workers: DataLoader worker processes.
        cache_lidar: keep every loaded LiDAR sweep in memory (per process).
        checkpoint_every_steps: also write the resume checkpoint every N optimizer steps
            (0: only at the end of every epoch).
        log_every_steps: per-step losses go to MLflow every N optimizer steps (sent in one
            request at each checkpoint, not one request per step).
        val_every_epochs: validate every N epochs (0: never; the last checkpoint is best).
        val_max_samples: validate on at most this many val samples (null: all).
        max_steps_per_epoch: cap the optimizer steps of an epoch (null: the whole epoch).
        max_train_samples: train on at most this many training samples (null: all).
        best_metric: validation metric that picks ``best.pt`` (higher is better; a tie goes to the later epoch).
    """

    epochs: Annotated[int, Range(ge=1)] = 12
    epoch_over: Literal["pairs", "samples"] = "pairs"
    batch_size: Annotated[int, Range(ge=1)] = 2
    grad_accum_steps: Annotated[int, Range(ge=1)] = 1
    effective_batch_size: Annotated[int | None, Range(ge=1)] = None
    lr: Annotated[float, Range(ge=0.0)] = 6e-4
    weight_decay: Annotated[float, Range(ge=0.0)] = 0.01
    backbone_lr_mult: Annotated[float, Range(ge=0.0)] = 0.1
    backbone_prefixes: tuple[str, ...] = ("bev_encoder.backbone",)
    warmup_steps: Annotated[int, Range(ge=0)] = 50
    warmup_start_factor: Annotated[float, Range(gt=0.0, le=1.0)] = 1.0 / 3.0
    min_lr_ratio: Annotated[float, Range(ge=0.0)] = 1e-3
    grad_clip_norm: Annotated[float, Range(ge=0.0)] = 35.0
    amp: bool = True
    seed: int = 0
    deterministic: bool = True
    device: Literal["auto", "cpu", "cuda"] = "auto"
    mlflow: Literal["live", "tables"] = "live"
    num_workers: Annotated[int, Range(ge=0)] = 0
    cache_lidar: bool = True
    checkpoint_every_steps: Annotated[int, Range(ge=0)] = 0
    log_every_steps: Annotated[int, Range(ge=1)] = 1
    val_every_epochs: Annotated[int, Range(ge=0)] = 1
    val_max_samples: Annotated[int | None, Range(ge=1)] = None
    max_steps_per_epoch: Annotated[int | None, Range(ge=1)] = None
    max_train_samples: Annotated[int | None, Range(ge=1)] = None
    best_metric: Literal["mAP_C", "mAP"] = "mAP_C"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.effective_batch_size is not None and self.grad_accum_steps != 1:
            raise FieldError(
                "grad_accum_steps",
                f"is derived from train.effective_batch_size ({self.effective_batch_size}); leave it at 1, "
                f"got {self.grad_accum_steps}",
            )

    def accumulation(self, world_size: int = 1) -> int:
        """Forward passes per optimizer step on ``world_size`` processes.

        Raises:
            ConfigError: ``effective_batch_size`` is not a multiple of ``batch_size x world_size``.
        """
        if self.effective_batch_size is None:
            return self.grad_accum_steps
        per_pass = self.batch_size * world_size
        if self.effective_batch_size % per_pass:
            raise ConfigError(
                f"train.effective_batch_size {self.effective_batch_size} is not a multiple of "
                f"train.batch_size {self.batch_size} x {world_size} process(es) = {per_pass}; "
                f"change train.batch_size or the number of processes"
            )
        return self.effective_batch_size // per_pass

    def effective_batch(self, world_size: int = 1) -> int:
        """Samples per optimizer step over all processes."""
        return self.batch_size * world_size * self.accumulation(world_size)


@dataclass(frozen=True)
class PredictConfig(Checked):
    """The ``predict:`` section. The predicted split is ``evaluate.split`` (the split the
    evaluation scores; one parameter for both stages).

    Attributes:
        checkpoint: ``best`` (best validation metric) or ``last``.
        batch_size: samples per forward pass.
        device: ``auto`` takes CUDA when present.
        score_threshold: drop predictions scoring below this (0 keeps all O2O queries,
            which average precision needs).
        max_samples: predict at most this many samples of the split (null: all).
        max_num: predictions per sample of the ``topk`` decoding (the highest scores over
            O2O query x class, MapTRv2's ``max_num``: 50 in the released AV2 configs), the
            rows AP over all elements is computed from.
    """

    checkpoint: Literal["best", "last"] = "best"
    batch_size: Annotated[int, Range(ge=1)] = 4
    device: Literal["auto", "cpu", "cuda"] = "auto"
    score_threshold: Annotated[float, Range(ge=0.0, lt=1.0)] = 0.0
    max_samples: Annotated[int | None, Range(ge=1)] = None
    max_num: Annotated[int, Range(ge=1)] = 50


@dataclass(frozen=True)
class BaseConfig(Checked):
    """The ``base:`` section: the shared prior-free base of each dataset.

    When enabled, the ``base@<dataset>`` stage trains the ``maptrv2`` method preset of the
    ``model:`` section (no prior) once per dataset into ``models/base/<dataset>/``, and
    every model of that dataset starts from it: every tensor whose name and shape match is
    copied (:func:`m3tr.training.init.load_matching`), the prior-query encoders and
    anything else the base lacks keep their fresh initialisation. Then each model trains
    its own ``train:`` budget (the fine-tune).

    Attributes:
        enabled: train the bases and fine-tune every model from its dataset's base (false:
            every model trains from scratch and ``base@<dataset>`` only records that).
        checkpoint: the base's weights the models start from: ``last`` (the end of its
            training) or ``best`` (its best validation epoch).
        train: overrides of the ``train:`` section for the base's training (its budget:
            ``epochs``, ``max_steps_per_epoch``, ``warmup_steps``, ...), parsed strictly.
    """

    enabled: bool = False
    checkpoint: Literal["best", "last"] = "last"
    train: dict[str, Any] = field(default_factory=dict)


def base_config(params: Params) -> BaseConfig:
    """The ``base:`` section (absent: disabled), parsed strictly (once)."""
    return params.parsed((BaseConfig, "base"),
                         lambda: from_dict(BaseConfig, params.get("base") or {}, f"{params.where}:base"))


def base_train_config(params: Params) -> TrainConfig:
    """The base's training: the ``train:`` section with ``base.train``'s overrides, parsed strictly (once)."""
    def parse() -> TrainConfig:
        merged = merge_overrides(params.get("train", {}) or {}, base_config(params).train,
                                 f"{params.where}:base.train", TrainConfig)
        return from_dict(TrainConfig, merged, f"{params.where}:base.train")
    return params.parsed((TrainConfig, "base.train"), parse)


def train_config(spec: ModelSpec, params: Params, name: str | None = None) -> TrainConfig:
    """The ``train:`` section with the spec's overrides, parsed strictly.

    An override key that ``train:`` does not have is an error naming its path
    (``params.yaml:models.<name>.train.<key>``).
    """
    merged = merge_overrides(params.get("train", {}) or {}, spec.train,
                             f"{params.where}:models.{name or '<model>'}.train", TrainConfig)
    return from_dict(TrainConfig, merged, f"{params.where}:train")


def predict_config(params: Params) -> PredictConfig:
    """The ``predict:`` section (absent: the defaults), parsed strictly (once)."""
    return params.parsed((PredictConfig, "predict"),
                         lambda: from_dict(PredictConfig, params.get("predict", {}), f"{params.where}:predict"))


def model_section(spec: ModelSpec, params: Params, name: str | None = None) -> dict[str, Any]:
    """The raw ``model:`` section with the method preset and the spec's overrides applied.

    An override key that the ``model:`` schema does not have is an error naming its path
    (``params.yaml:models.<name>.model.<key>``); the result is parsed strictly by the
    model's config class.
    """
    from m3tr.model.config import ModelConfig

    if "model" not in params:
        raise ConfigError(f"{params.where}: section 'model' missing")
    where = f"{params.where}:models.{name or '<model>'}.model"
    base = merge_overrides(params.get("model") or {}, METHOD_PRESETS[spec.method], f"method preset {spec.method!r}", ModelConfig)
    return merge_overrides(base, spec.model, where, ModelConfig)


def check_camera_weights(params: Params) -> None:
    """Every model on the camera encoder has a valid local ImageNet state dict, where required.

    Raises:
        ConfigError: ``model.camera.weights_path`` unset (naming the models and saying how to
            get the file) or not a state dict of the configured backbone.
    """
    if "model" not in params:
        return
    sections = {name: model_section(spec, params, name) for name, spec in load_models(params).items()}
    cameras = {name: raw for name, raw in sections.items() if raw.get("bev_encoder") == "camera_lss"}
    if not cameras:
        return  # (the model package, and torch with it, is imported only for camera models)
    from m3tr.model.config import ModelConfig

    missing: dict[str, list[str]] = {}
    given: dict[tuple[str, str], list[str]] = {}
    for name, raw in cameras.items():
        cam = from_dict(ModelConfig, raw, f"params.yaml:model (model {name!r})").camera
        if cam.weights_path is not None:
            given.setdefault((cam.weights_path, cam.backbone), []).append(name)
        elif cam.require_weights:
            missing.setdefault(cam.backbone, []).append(name)
    from m3tr.model.bev.camera_lss import check_backbone_weights, weights_howto

    for backbone, names in missing.items():
        which = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        raise ConfigError(
            f"params.yaml:model.camera.weights_path is not set, but {len(names)} model(s) ({which}) use the camera encoder "
            f"(bev_encoder: camera_lss) whose {backbone} backbone starts from ImageNet weights, as in MapTRv2 and "
            f"M3TR. {weights_howto(backbone)}"
        )
    for (path, backbone), names in given.items():
        try:
            check_backbone_weights(path, backbone)
        except (FileNotFoundError, ValueError) as err:
            raise ConfigError(f"{err} (model(s) {names})") from err


def check_training(params: Params) -> None:
    """Parse every model's ``train:`` and ``model:`` sections strictly and check the camera weights.

    Raises:
        ConfigError: an override key the section does not have, a value out of its range, or a
            camera model without valid local ImageNet weights (:func:`check_camera_weights`).
    """
    from m3tr.model.config import ModelConfig

    specs = load_models(params)
    for name, spec in specs.items():
        train_config(spec, params, name)
        if "model" in params:
            from_dict(ModelConfig, model_section(spec, params, name), f"{params.where}:models.{name}.model")
    check_base(params, specs)
    check_camera_weights(params)


def check_base(params: Params, specs: dict[str, ModelSpec]) -> None:
    """The ``base:`` section and the base's training parse; no model is called ``base``
    (``models/base/`` holds the bases).

    Raises:
        ConfigError: naming the key (``params.yaml:base.<key>``, ``params.yaml:base.train.<key>``).
    """
    from m3tr.model.config import ModelConfig

    where = params.where
    cfg = base_config(params)
    base_train_config(params)
    if BASE_DIR in specs:
        raise ConfigError(f"{where}:models.{BASE_DIR}: the name {BASE_DIR!r} is taken by the shared bases "
                          f"(models/{BASE_DIR}/<dataset>/); rename the model")
    if cfg.enabled and "model" in params:
        for dataset in sorted({s.dataset for s in specs.values()}):
            from_dict(ModelConfig, model_section(base_spec(dataset), params, f"{BASE_DIR}/{dataset}"),
                      f"{where}:model (the base of {dataset})")


#: ``train:`` keys that do not change the weights (not part of :func:`training_identity`).
NEUTRAL_TRAIN_KEYS = ("num_workers", "log_every_steps", "device", "mlflow")
#: The ``evaluate:`` keys the validation reads (it picks ``best.pt``); the split and the
#: bootstrap settings are read by the evaluation only and change no weights.
VALIDATION_EVALUATE_KEYS = ("thresholds_m", "num_sample_points", "dims", "max_predictions_per_sample")


def training_identity(spec: ModelSpec, model_raw: dict[str, Any] | None, train: TrainConfig,
                      params: Params | None) -> dict[str, Any]:
    """Every parameter that decides a training's weights, as JSON: the model's ``models:``
    entry (``spec``), its ``model:`` section after the method preset and overrides, its
    ``train:`` section after overrides (without :data:`NEUTRAL_TRAIN_KEYS`) and the
    validation's ``evaluate:`` keys (:data:`VALIDATION_EVALUATE_KEYS`).

    The ``check`` stage writes it into each model's plan file (``training``), which is what
    ``model@<model>`` depends on for its training instead of the ``model:``, ``train:`` and
    ``base:`` sections: the plan changes only when the model's own training does, and
    ``dvc.lock`` holds one hash per model instead of a copy of those sections (the tiny
    study's lock a fifth shorter; DVC rewrites the whole lock after every stage). The stage
    also depends on the whole ``predict:`` and ``evaluate:`` sections, for its evaluation; the
    training's resume fingerprint hashes the same mapping
    (:func:`m3tr.training.pipeline.fingerprint`), so a re-run for the evaluation's keys alone
    finds its finished training kept under that fingerprint and does not train again.
    """
    evaluate = params.get("evaluate") if params is not None else None
    if isinstance(evaluate, dict):
        evaluate = {k: v for k, v in evaluate.items() if k in VALIDATION_EVALUATE_KEYS}
    train_dict = {k: v for k, v in to_dict(train).items() if k not in NEUTRAL_TRAIN_KEYS}
    return json.loads(json.dumps({"spec": to_dict(spec), "model": model_raw, "train": train_dict, "evaluate": evaluate},
                                 sort_keys=True, default=str))


def model_training_identity(name: str, params: Params, spec: ModelSpec | None = None) -> dict[str, Any]:
    """:func:`training_identity` of model ``name`` of ``params`` (what ``check`` plans); ``spec``:
    its parsed ``models:`` entry, if the caller has it."""
    spec = spec or load_models(params)[name]
    model_raw = model_section(spec, params, name) if "model" in params else None  # a study without one trains nothing
    return training_identity(spec, model_raw, train_config(spec, params, name), params)


def plan_training(plan: dict[str, Any], params: Params) -> dict[str, Any]:
    """The plan of :func:`m3tr.study.check_study` with each model's :func:`training_identity`
    added (``training``)."""
    specs = load_models(params)
    for name, entry in plan["models"].items():
        entry["training"] = model_training_identity(name, params, specs[name])
    return plan


def check_planned_training(name: str, params: Params, plan_path: str | Path) -> None:
    """Fail unless the plan file of model ``name`` (its ``training``, written by ``check``) is
    what ``params`` says now: a stage run by hand after an edit of ``params.yaml`` must not
    train on a plan that ``check`` wrote for other parameters.

    Raises:
        ConfigError: naming the plan file, the parts that differ and how to refresh it.
    """
    try:
        planned = json.loads(Path(plan_path).read_text()).get("training")
    except (OSError, ValueError, AttributeError) as err:
        raise ConfigError(f"{plan_path}: not a plan file of the check stage ({err}); run dvc repro check") from err
    now = model_training_identity(name, params)
    if planned != now:
        sections = {"spec": f"models.{name}", "model": "model", "train": "train", "evaluate": "evaluate"}
        differ = [sections[k] for k in sections if now.get(k) != (planned or {}).get(k)]
        raise ConfigError(f"{plan_path}: planned for other parameters of model {name!r} than {params.where}'s "
                          f"(they differ in {', '.join(differ) or 'the plan format'}); run dvc repro check "
                          f"(or stages/check.py)")
