"""The study: which models the DVC graph trains on which datasets, and the plan ``check`` validates.

The study's definition in ``params.yaml`` is read here, once, for every stage and package:

* ``datasets:`` (:class:`DatasetSpec`): every dataset of the study, its layout (``kind``),
  root and whether it is synthetic;
* ``models:`` (:class:`ModelSpec`): a model name (the ``model@<name>`` DVC stage) -> which
  method (a preset of the ``model:`` section), which training regime, which scenarios and
  which dataset. Method presets are small override dicts
  of the ``model:`` section (:data:`METHOD_PRESETS`), never copies of it; a model entry can add
  its own overrides of the ``model:`` and ``train:`` sections, e.g.::

      models:
        m3tr_expert_ego_lane_masked:
          method: m3tr
          regime: expert
          scenarios: [ego_lane_masked]
          dataset: av2
          train: {epochs: 8}

  Scenario lists left empty mean "every scenario the dataset's scenario cache defines".
* the **plan**: the report tables do not know model names: each table row asks for a *role*
  — a (method, regime, scenario) combination on a dataset, e.g. "the MapEX expert of
  ``ego_lane_masked`` on av2" — and :func:`resolve_roles` finds the model of the plan that
  plays it. Roles follow the paper's tables: ``maptrv2`` (no prior; it is also the expert of
  the ``no_prior`` scenario), MapEX and M3TR experts of every evaluated scenario, the M3TR
  generalist (map masking as augmentation), the naive generalist (ablation) and the query
  encoder variants B and C without MMP (experts of ``ego_lane_masked``).

:func:`check_study` (the ``check`` stage) validates the study before anything runs: a model
on a dataset the ``datasets:`` section lacks or with a scenario its layout does not define,
a role no model plays, a naive generalist with another optimizer-step budget than its
generalist (table 2 compares them; the released configs fix its iterations to the
generalist's). It returns the plan that ``check`` writes (:func:`write_plan`):
``reports/study_plan.json`` for the ``tables`` stage and one ``reports/plan/<model>.json``
per model for that model's stages, which read them (:func:`planned_model`), so that DVC
runs ``check`` before them. (The other sections of a model, ``train:`` and ``model:``, are
the training's to check: :func:`m3tr.training.config.check_training`.)

The ``base:`` section (the shared prior-free base each dataset's models fine-tune from,
:class:`m3tr.training.config.BaseConfig`) enters the plan as each model's ``base`` entry
(:func:`base_plan`: whether it is enabled and the base's budget), so that a change of the
base re-plans, and re-trains, the models that start from it; ``check`` also writes one
``reports/plan/base/<dataset>.json`` per dataset, read by ``base@<dataset>``.

This module reads no other section's class and imports no other package of ``m3tr``: the
report and the evaluation read the study through it without knowing the training or the
model.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

from m3tr.config import Checked, ConfigError, FieldError, Params, Unique, from_dict
from m3tr.constants import CLASS_SCENARIOS, SCENARIOS, check_scenarios
from m3tr.io import read_json, write_json

log = logging.getLogger(__name__)

Method = Literal["maptrv2", "mapex", "m3tr", "m3tr_b_smp", "m3tr_c_smp"]
Regime = Literal["expert", "generalist", "generalist_naive", "no_prior"]

#: Overrides of the ``model:`` section that define each method (nested like params.yaml).
#: ``point_encoder`` is the prior-query encoder (``none``: no prior queries; A: MapEX;
#: B: + learned prior embedding; C: M3TR point query encoder); ``o2m_prior`` chooses
#: whether the O2M group carries the prior too (``mmp``) or not (``smp``).
METHOD_PRESETS: dict[str, dict[str, Any]] = {
    "maptrv2": {"point_encoder": "none"},
    "mapex": {"point_encoder": "A", "o2m_prior": "smp"},
    "m3tr": {"point_encoder": "C", "o2m_prior": "mmp"},
    "m3tr_b_smp": {"point_encoder": "B", "o2m_prior": "smp"},
    "m3tr_c_smp": {"point_encoder": "C", "o2m_prior": "smp"},
}


#: The folder under ``models/`` (and ``checkpoints/``) of the shared prior-free bases, one per dataset.
BASE_DIR = "base"
#: The method of the shared base: the detector without a prior.
BASE_METHOD = "maptrv2"


#: The dataset layouts the project reads (:mod:`m3tr.datasets`).
Kind = Literal["av2", "nuscenes"]


@dataclass(frozen=True)
class DatasetSpec(Checked):
    """One entry of the ``datasets:`` section: a dataset of the study.

    Attributes:
        kind: its layout: ``av2`` (the AV2 sensor dataset, ``{root}/{train,val,test}/{log_id}/``)
            or ``nuscenes`` (``{root}/{version}/*.json``, ``{root}/maps/expansion/*.json``).
        root: the dataset root.
        version: the nuScenes table version (folder under ``root``); only for ``nuscenes``.
        synthetic: whether it is the bundled synthetic world (null: not said; the tables
            then call it "unknown origin").
    """

    kind: Kind
    root: str
    version: str | None = None
    synthetic: bool | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind == "nuscenes" and not self.version:
            raise FieldError("version", "kind 'nuscenes' needs the table version (e.g. v1.0-trainval)")
        if self.kind != "nuscenes" and self.version is not None:
            raise FieldError("version", f"is for kind 'nuscenes' only, got kind {self.kind!r}")


#: What a model or dataset name may be: it names files and folders (``models/<name>/``,
#: ``reports/plan/<name>.json``, ``data/labels/<dataset>/``), so never a path.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_]+")


def check_names(section: dict, where: str, what: str) -> None:
    """Every key of ``section`` is an identifier (:data:`NAME_PATTERN`), never a path.

    Raises:
        ConfigError: naming the key, e.g. ``params.yaml:models.'../x': a model name is ...``.
    """
    for name in section:
        if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
            raise ConfigError(f"{where}.{name}: a {what} name is an identifier (letters, digits and _, "
                              f"[A-Za-z0-9_]+) since it names files and folders, got {name!r}")


def _named_entries(params: Params, section_name: str, cls: type, what: str, expected: str) -> dict[str, Any]:
    """A section of named entries (``datasets:``, ``models:``) parsed once per :class:`Params`:
    ``{name: cls}`` in file order; names are identifiers (:func:`check_names`)."""
    where = f"{params.where}:{section_name}"

    def parse() -> dict[str, Any]:
        section = params.get(section_name)
        if not isinstance(section, dict) or not section:
            raise ConfigError(f"{where}: expected a non-empty mapping of {expected}, got {section!r}")
        check_names(section, where, what)
        return {str(name): from_dict(cls, entry, f"{where}.{name}") for name, entry in section.items()}
    return params.parsed(section_name, parse)


def load_datasets(params: Params) -> dict[str, DatasetSpec]:
    """Parse the ``datasets:`` section: ``{name: DatasetSpec}`` in ``params.yaml`` order.

    Raises:
        ConfigError: the section is missing or empty, or an entry is malformed (named by key path).
    """
    return _named_entries(params, "datasets", DatasetSpec, "dataset", "datasets")


def dataset_spec(name: str, params: Params, kind: str | None = None) -> DatasetSpec:
    """The :class:`DatasetSpec` called ``name`` (of layout ``kind``, when given).

    Raises:
        ConfigError: an unknown name (naming the known ones), or another layout than ``kind``.
    """
    datasets = load_datasets(params)
    if name not in datasets:
        raise ConfigError(f"{params.where}:datasets.{name}: no such dataset; datasets present: {sorted(datasets)}")
    spec = datasets[name]
    if kind is not None and spec.kind != kind:
        raise ConfigError(f"{params.where}:datasets.{name}.kind is {spec.kind!r}; expected {kind!r} here")
    return spec


@dataclass(frozen=True)
class ModelSpec(Checked):
    """One entry of the ``models:`` section: a model to train, predict and evaluate.

    Attributes:
        method: the method preset (:data:`METHOD_PRESETS`).
        regime: ``expert`` (exactly one scenario), ``generalist`` (map masking as
            augmentation: every training sample under every scenario, the n-fold pairs),
            ``generalist_naive`` (training samples split into disjoint parts, part i under
            scenario i) or ``no_prior`` (required by ``maptrv2``). What an epoch passes
            over is ``train.epoch_over`` (:class:`TrainConfig`).
        dataset: key of the ``datasets:`` section (tables under ``data/*/<dataset>/``).
        scenarios: the training scenarios; empty: every scenario of the dataset's cache.
        eval_scenarios: the scenarios ``predict`` writes and ``evaluate`` scores; empty:
            the training scenarios, and every scenario for ``no_prior`` models.
        model: extra overrides of the ``model:`` section (after the method preset).
        train: extra overrides of the ``train:`` section.
    """

    method: Method
    regime: Regime
    dataset: str = "av2"
    scenarios: Annotated[tuple[str, ...], Unique()] = ()
    eval_scenarios: tuple[str, ...] = ()
    model: dict[str, Any] = field(default_factory=dict)
    train: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        super().__post_init__()
        check_scenarios(self.scenarios, "scenarios")
        check_scenarios(self.eval_scenarios, "eval_scenarios")
        if self.method == "maptrv2" and self.regime != "no_prior":
            raise FieldError("regime", f"method 'maptrv2' has no prior and needs regime 'no_prior', got {self.regime!r}")
        if self.method != "maptrv2" and self.regime == "no_prior":
            raise FieldError("regime", f"regime 'no_prior' is for method 'maptrv2', got method {self.method!r}")
        if self.regime == "expert" and len(self.scenarios) != 1:
            raise FieldError("scenarios", f"regime 'expert' needs exactly one scenario, got {list(self.scenarios)}")
        if self.regime == "no_prior" and self.scenarios not in ((), ("no_prior",)):
            raise FieldError("scenarios", f"regime 'no_prior' trains on scenario 'no_prior' only, got {list(self.scenarios)}")

    @property
    def uses_prior(self) -> bool:
        return self.method != "maptrv2"


def base_spec(dataset: str) -> ModelSpec:
    """What the shared base of ``dataset`` is: the prior-free detector (:data:`BASE_METHOD`)."""
    return ModelSpec(method=BASE_METHOD, regime="no_prior", dataset=dataset)


def load_models(params: Params) -> dict[str, ModelSpec]:
    """Parse the ``models:`` section (once per :class:`~m3tr.config.Params`): ``{name: ModelSpec}``."""
    return _named_entries(params, "models", ModelSpec, "model", "model names")


def model_spec(name: str, params: Params) -> ModelSpec:
    """The :class:`ModelSpec` called ``name``; an unknown name raises naming the known ones."""
    specs = load_models(params)
    if name not in specs:
        raise ConfigError(f"unknown model {name!r}; models in params.yaml: {sorted(specs)}")
    return specs[name]


#: Scenarios the paper evaluates per dataset layout (besides ``no_prior``).
EVAL_SCENARIOS: dict[str, tuple[str, ...]] = {
    "av2": ("ego_lane_masked", "ego_road_masked", "boundaries_only", "centerlines_only"),
    "nuscenes": ("boundaries_only", "centerlines_only"),
}
#: Scenarios a dataset layout defines (nuScenes-style data has no lane topology).
KIND_SCENARIOS: dict[str, tuple[str, ...]] = {"av2": SCENARIOS, "nuscenes": CLASS_SCENARIOS}
#: The scenario of the query-encoder ablation.
ABLATION_SCENARIO = "ego_lane_masked"


@dataclass(frozen=True)
class Role:
    """What one table row needs: a model of ``method`` trained in ``regime`` on ``dataset``.

    Attributes:
        dataset: key of the ``datasets:`` section.
        method: method preset name (``maptrv2``, ``mapex``, ``m3tr``, ``m3tr_b_smp``, ``m3tr_c_smp``).
        regime: ``expert``, ``generalist``, ``generalist_naive`` or ``no_prior``.
        scenario: the expert's training scenario (``None`` for the other regimes).
    """

    dataset: str
    method: str
    regime: str
    scenario: str | None = None

    def describe(self) -> str:
        what = f"{self.method} {self.regime}"
        if self.scenario:
            what += f" of scenario {self.scenario}"
        return f"{what} on dataset {self.dataset}"


@dataclass(frozen=True)
class PlannedModel:
    """A model of the plan: its name and what it is.

    Attributes:
        name: key of the ``models:`` section (and of ``models/<name>/``, ``metrics/<name>.json``).
        dataset, method, regime: as in :class:`Role`.
        scenarios: training scenarios; empty means every scenario of the dataset.
        epochs: training epochs (after the model's own ``train`` overrides).
        budget: the ``train:`` settings that decide its number of optimizer steps
            (:func:`model_budget`).
        base: the shared base it starts from (:func:`base_plan`): ``{"enabled": false}``
            (from scratch) or ``{"enabled": true, "checkpoint": ..., "budget": {...}}``.
    """

    name: str
    dataset: str
    method: str
    regime: str
    scenarios: tuple[str, ...] = ()
    epochs: int | None = None
    budget: dict[str, Any] = field(default_factory=dict)
    base: dict[str, Any] = field(default_factory=lambda: {"enabled": False})

    @property
    def steps(self) -> int | None:
        """Its optimizer steps where the budget caps them (:func:`budget_steps`)."""
        return budget_steps(self.budget)

    @property
    def base_steps(self) -> int | None:
        """The optimizer steps of the base it starts from (None: from scratch, or not capped)."""
        return budget_steps(self.base["budget"]) if self.base.get("enabled") else None

    def plays(self, role: Role) -> bool:
        if (self.dataset, self.method, self.regime) != (role.dataset, role.method, role.regime):
            return False
        return role.scenario is None or self.scenarios == (role.scenario,)


@dataclass(frozen=True)
class Plan:
    """Every planned model plus the datasets they are trained on.

    Attributes:
        models: ``{name: PlannedModel}`` in ``params.yaml`` order.
        datasets: the ``datasets:`` section.
    """

    models: dict[str, PlannedModel]
    datasets: dict[str, DatasetSpec] = field(default_factory=dict)

    def kind(self, dataset: str) -> str:
        return self.datasets[dataset].kind

    def synthetic(self, dataset: str) -> bool | None:
        return self.datasets[dataset].synthetic

    def dataset_label(self, dataset: str) -> str:
        synthetic = self.synthetic(dataset)
        nature = "synthetic" if synthetic else ("real" if synthetic is False else "unknown origin")
        return f"{dataset} ({nature}, {self.kind(dataset)} layout)"

    def to_json(self) -> dict[str, Any]:
        """The plan as JSON-ready mappings (what :meth:`from_json` reads back)."""
        return {
            "datasets": {name: dataclasses.asdict(d) for name, d in self.datasets.items()},
            "models": {name: _model_json(m) for name, m in self.models.items()},
        }

    @classmethod
    def from_json(cls, data: dict[str, Any], where: str = "study plan") -> Plan:
        """The plan of :meth:`to_json` (e.g. ``reports/study_plan.json``, written by ``check``).

        Raises:
            ConfigError: the mapping is not such a plan (naming ``where``).
        """
        try:
            datasets = {name: from_dict(DatasetSpec, d, f"{where}:datasets.{name}") for name, d in data["datasets"].items()}
            models = {name: PlannedModel(name=name, dataset=m["dataset"], method=m["method"], regime=m["regime"],
                                         scenarios=tuple(m["scenarios"]), epochs=m["epochs"], budget=dict(m["budget"]),
                                         base=dict(m["base"]))
                      for name, m in data["models"].items()}
        except (KeyError, TypeError, AttributeError, ConfigError) as err:
            raise ConfigError(f"{where}: not a study plan written by the check stage ({type(err).__name__}: {err}); "
                              f"run dvc repro check") from err
        return cls(models=models, datasets=datasets)


def _model_json(m: PlannedModel) -> dict[str, Any]:
    return {"dataset": m.dataset, "method": m.method, "regime": m.regime, "scenarios": list(m.scenarios),
            "epochs": m.epochs, "budget": m.budget, "base": m.base}


#: The ``train:`` settings that decide how many optimizer steps a training takes (its budget).
BUDGET_KEYS: tuple[str, ...] = ("epochs", "epoch_over", "batch_size", "grad_accum_steps", "effective_batch_size",
                                "max_steps_per_epoch", "max_train_samples")


def model_budget(spec: ModelSpec, params: Params) -> dict[str, Any]:
    """The budget of a model: :data:`BUDGET_KEYS` of ``train:`` with the model's own ``train`` overrides.

    A key that neither sets is ``None`` (the ``train:`` section's default). The training's
    own parse of the section (:func:`m3tr.training.config.train_config`, run by the ``check``
    stage) checks the values; this only reads them.
    """
    train = {**(params.get("train") or {}), **spec.train}
    return {key: train.get(key) for key in BUDGET_KEYS}


def budget_steps(budget: dict[str, Any]) -> int | None:
    """Optimizer steps of a budget capped by ``max_steps_per_epoch``: ``epochs x max_steps_per_epoch``
    (the training's count where an epoch holds at least that many steps); None when not capped."""
    if budget.get("max_steps_per_epoch") is None or budget.get("epochs") is None:
        return None
    return int(budget["epochs"]) * int(budget["max_steps_per_epoch"])


def base_plan(params: Params) -> dict[str, Any]:
    """The shared base as the plan records it: ``{"enabled": false}``, or ``enabled``, ``checkpoint``
    and its budget (:data:`BUDGET_KEYS` of ``train:`` with ``base.train``'s overrides).

    The ``base:`` section is read as written; its own parse
    (:func:`m3tr.training.config.check_base`, run by ``check``) checks it.
    """
    section = params.get("base") or {}
    if not section.get("enabled"):
        return {"enabled": False}
    train = {**(params.get("train") or {}), **(section.get("train") or {})}
    return {"enabled": True, "checkpoint": section.get("checkpoint", "last"),
            "budget": {key: train.get(key) for key in BUDGET_KEYS}}


def dataset_base_plan(dataset: str, params: Params) -> dict[str, Any]:
    """The base of ``dataset`` as planned: :func:`base_plan`, or ``{"enabled": false}`` when no
    model of ``models:`` is trained on the dataset (nothing would start from it)."""
    if not any(spec.dataset == dataset for spec in load_models(params).values()):
        return {"enabled": False}
    return base_plan(params)


def load_plan(params: Params) -> Plan:
    """Read the ``models:`` and ``datasets:`` sections into a :class:`Plan`.

    Raises:
        ConfigError: a model entry is malformed (unknown method, regime or scenario, or a key
            the ``models:`` schema does not have), names a dataset absent from ``datasets:``,
            or an evaluated scenario its dataset's layout does not define.
    """
    where = params.where
    datasets = load_datasets(params)
    specs = load_models(params)
    models: dict[str, PlannedModel] = {}
    for name, spec in specs.items():
        if spec.dataset not in datasets:
            raise ConfigError(
                f"{where}:models.{name}.dataset: unknown dataset {spec.dataset!r}; "
                f"datasets in params.yaml: {sorted(datasets)}"
            )
        kind = datasets[spec.dataset].kind
        allowed = KIND_SCENARIOS[kind]
        for key in ("scenarios", "eval_scenarios"):
            bad = [s for s in getattr(spec, key) if s not in allowed]
            if bad:
                raise ConfigError(
                    f"{where}:models.{name}.{key}: scenario(s) {bad} are not defined for dataset "
                    f"{spec.dataset!r} ({kind} layout); defined: {list(allowed)}"
                )
        budget = model_budget(spec, params)
        models[name] = PlannedModel(
            name=name,
            dataset=spec.dataset,
            method=spec.method,
            regime=spec.regime,
            scenarios=tuple(spec.scenarios),
            epochs=budget["epochs"],
            budget=budget,
            base=base_plan(params),
        )
    return Plan(models=models, datasets=datasets)


def table_roles(dataset: str, kind: str) -> dict[str, list[Role]]:
    """The roles each table needs for one dataset, ``{table key: [Role, ...]}``.

    Args:
        dataset: dataset key.
        kind: its layout (``av2`` or ``nuscenes``); selects the evaluated scenarios and
            the AV2-only tables (masking ablation, query-encoder ablation, all elements).
    """
    scenarios = EVAL_SCENARIOS.get(kind, ())
    main = [Role(dataset, "maptrv2", "no_prior")]
    for method in ("mapex", "m3tr"):
        main += [Role(dataset, method, "expert", s) for s in scenarios]
    main.append(Role(dataset, "m3tr", "generalist"))
    if kind != "av2":
        return {"nuscenes_map_completion": main}
    return {
        "av2_map_completion": main,
        "av2_no_augmentation_ablation": [Role(dataset, "m3tr", "generalist"), Role(dataset, "m3tr", "generalist_naive")],
        "av2_query_encoder_ablation": [
            Role(dataset, method, "expert", ABLATION_SCENARIO) for method in ("mapex", "m3tr_b_smp", "m3tr_c_smp", "m3tr")
        ],
        "av2_all_elements": main,
    }


def resolve_roles(plan: Plan, roles: list[Role]) -> dict[Role, PlannedModel]:
    """The planned model playing each role.

    Several candidates: the generalist with the most training scenarios wins (empty
    scenarios = every scenario), otherwise the first in ``params.yaml`` order.

    Raises:
        ConfigError: a role no planned model plays, naming the role and the planned models.
    """
    out: dict[Role, PlannedModel] = {}
    missing = []
    for role in roles:
        candidates = [m for m in plan.models.values() if m.plays(role)]
        if not candidates:
            missing.append(role)
            continue
        if role.regime in ("generalist", "generalist_naive"):
            candidates.sort(key=lambda m: -(len(m.scenarios) or len(SCENARIOS) + 1))
        out[role] = candidates[0]
    if missing:
        lines = "; ".join(r.describe() for r in missing)
        planned = ", ".join(f"{m.name} ({m.method} {m.regime} {list(m.scenarios)} {m.dataset})" for m in plan.models.values())
        raise ConfigError(
            f"params.yaml:models: the report tables need a model the graph does not train: {lines}. "
            f"Add it to the models: section. Planned models: {planned}"
        )
    return out


def report_datasets(plan: Plan, datasets: list[str] | tuple[str, ...]) -> list[str]:
    """Check the ``tables.datasets`` list against the plan; returns it as a list."""
    unknown = [d for d in datasets if d not in plan.datasets]
    if unknown:
        raise ConfigError(f"params.yaml:tables.datasets: unknown dataset(s) {unknown}; datasets: {sorted(plan.datasets)}")
    return list(datasets)


def check_naive_budget(generalist: PlannedModel, naive: PlannedModel) -> None:
    """The naive generalist must take the generalist's optimizer steps (table 2 compares them).

    Both train on the same samples, so equal step-deciding settings and scenarios give equal
    steps. With ``epoch_over: pairs`` the generalist's epoch is n times the naive
    generalist's, so they match only while ``max_steps_per_epoch`` caps both: a warning.

    Raises:
        ConfigError: a step-deciding setting or the scenarios differ, naming them.
    """
    diffs = [f"train.{k} ({generalist.budget[k]!r} vs {naive.budget[k]!r})"
             for k in generalist.budget if generalist.budget[k] != naive.budget.get(k)]
    if set(generalist.scenarios) != set(naive.scenarios):
        diffs.append(f"scenarios ({list(generalist.scenarios)} vs {list(naive.scenarios)}; empty: all)")
    if diffs:
        raise ConfigError(
            f"params.yaml:models: the naive generalist {naive.name!r} must train as many optimizer steps as the "
            f"generalist {generalist.name!r} it is compared with in table 2 (the released configs give it the "
            f"generalist's iterations), but they differ in {', '.join(diffs)}. Give models.{naive.name} the "
            f"generalist's settings"
        )
    if generalist.budget.get("epoch_over") == "pairs" and generalist.budget.get("max_steps_per_epoch") is None:
        log.warning(
            "train.epoch_over is 'pairs': an epoch of the generalist %r is n passes of the naive generalist %r's, "
            "so it trains n times the steps; set train.epoch_over: samples (epochs over the base data, the "
            "paper's count) or cap both with train.max_steps_per_epoch", generalist.name, naive.name,
        )


#: The stages of the ``synthetic:`` section, by the layout of the world each writes.
SYNTHETIC_STAGES: dict[str, str] = {"generate": "av2", "generate_nuscenes": "nuscenes"}


def check_synthetic(params: Params, datasets: dict[str, DatasetSpec]) -> None:
    """The ``synthetic:`` section against the ``datasets:`` section (the ``check`` stage runs it).

    ``synthetic.<stage>`` maps names to the roots the synthetic stages write
    (:data:`SYNTHETIC_STAGES`). A dataset with ``synthetic: true`` reads a root written here
    by the stage of its layout, and no other dataset does; a ``generate_nuscenes`` entry is
    named after the nuScenes dataset whose table version it writes.

    Raises:
        ConfigError: the section is malformed, or a dataset and the section disagree (named).
    """
    section = params.get("synthetic")
    if not isinstance(section, dict) or set(section) != set(SYNTHETIC_STAGES):
        raise ConfigError(f"{params.where}:synthetic: expected a mapping with the keys {sorted(SYNTHETIC_STAGES)}, "
                          f"got {section!r}")
    written: dict[str, tuple[str, str]] = {}
    for stage, layout in SYNTHETIC_STAGES.items():
        entries = section.get(stage) or {}
        if not isinstance(entries, dict):
            raise ConfigError(f"{params.where}:synthetic.{stage}: expected a mapping {{name: root}}, got {entries!r}")
        for name, root in entries.items():
            if not isinstance(root, str) or not root:
                raise ConfigError(f"{params.where}:synthetic.{stage}.{name}: expected the root it writes, got {root!r}")
            if stage == "generate_nuscenes" and (name not in datasets or datasets[name].kind != "nuscenes"):
                raise ConfigError(f"{params.where}:synthetic.generate_nuscenes.{name}: not a nuScenes dataset of the "
                                  f"datasets: section (its table version names the tables written)")
            written[os.path.normpath(root)] = (stage, layout)
    for name, spec in datasets.items():
        root = os.path.normpath(spec.root)
        if spec.synthetic and root not in written:
            raise ConfigError(f"{params.where}:datasets.{name}: synthetic: true, but no entry of synthetic: writes its "
                              f"root {spec.root!r}; add synthetic.{_stage_of(spec.kind)}.{name}: {spec.root} "
                              f"or set synthetic: false")
        if spec.synthetic and written[root][1] != spec.kind:
            raise ConfigError(f"{params.where}:datasets.{name}: root {spec.root!r} is written by synthetic.{written[root][0]} "
                              f"in the {written[root][1]} layout, not {spec.kind!r}")
        if not spec.synthetic and root in written:
            raise ConfigError(f"{params.where}:datasets.{name}: root {spec.root!r} is a synthetic world "
                              f"(synthetic.{written[root][0]}) but synthetic is {spec.synthetic!r}; set synthetic: true "
                              f"or point root at the real data")


def left_out(plan: dict[str, Any]) -> list[str]:
    """What a study of fewer datasets leaves out, one line each: the layouts it has no dataset
    of (and so no table of), and datasets it trains but does not report (``plan``: :func:`check_study`'s)."""
    kinds = {d["kind"] for d in plan["datasets"].values()}
    lines = [f"no dataset of the {kind} layout: its tables ({', '.join(table_roles(kind, kind))}) say so and hold no "
             f"numbers of ours" for kind in ("av2", "nuscenes") if kind not in kinds]
    lines += [f"dataset {name!r} is trained but not reported (tables.datasets: {plan['report']})"
              for name in plan["datasets"] if name not in plan["report"]]
    return lines


def _stage_of(kind: str) -> str:
    return next(stage for stage, layout in SYNTHETIC_STAGES.items() if layout == kind)


def check_study(params: Params, report: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Validate the study before anything runs; returns the plan.

    The ``check`` stage runs this and the training's own check of every model's sections
    (:func:`m3tr.training.config.check_training`: their ``train`` / ``model`` overrides, the
    camera encoder's ImageNet weights).

    Args:
        params: ``params.yaml``, loaded.
        report: the datasets whose tables are written (``tables.datasets``).

    Returns:
        ``{"datasets": {...}, "models": {name: {...}}, "report": [dataset, ...],
        "tables": {table: {role: model name}}}``: :meth:`Plan.to_json`, the datasets the
        tables report and the assignment the ``tables`` stage will use.

    Raises:
        ConfigError: an unknown method, regime, scenario or dataset, a table role no model
            plays, or a naive generalist with another step budget than its generalist
            (:func:`check_naive_budget`); the message names it.
    """
    plan = load_plan(params)
    if "split" in (params.get("predict") or {}):
        raise ConfigError(
            "params.yaml:predict.split: the predicted split is evaluate.split (one parameter for "
            "predict and evaluate); remove predict.split"
        )
    tables: dict[str, dict[str, str]] = {}
    for dataset in report_datasets(plan, report):
        for table, roles in table_roles(dataset, plan.kind(dataset)).items():
            assigned = resolve_roles(plan, roles)
            tables.setdefault(table, {}).update({r.describe(): m.name for r, m in assigned.items()})
            if table == "av2_no_augmentation_ablation":
                by_regime = {r.regime: m for r, m in assigned.items()}
                check_naive_budget(by_regime["generalist"], by_regime["generalist_naive"])
    return {**plan.to_json(), "report": list(report), "tables": tables}


def write_plan(plan: dict[str, Any], out: str | Path, model_dir: str | Path) -> None:
    """Write the plan of :func:`check_study`: the whole plan to ``out``, each model's entry to
    ``model_dir/<model>.json`` (what that model's stages read; it changes only with that model)
    and each dataset's base to ``model_dir/base/<dataset>.json`` (read by ``base@<dataset>``)."""
    write_json(out, plan)
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    for stale in model_dir.glob("*.json"):
        if stale.stem not in plan["models"]:
            stale.unlink()
    for name, entry in plan["models"].items():
        write_json(model_dir / f"{name}.json", {"name": name, **entry})
    base_dir = model_dir / BASE_DIR
    base_dir.mkdir(exist_ok=True)
    for stale in base_dir.glob("*.json"):
        if stale.stem not in plan["datasets"]:
            stale.unlink()
    bases = {m["dataset"]: m["base"] for m in plan["models"].values()}
    for dataset in plan["datasets"]:
        write_json(base_dir / f"{dataset}.json", {"dataset": dataset, **bases.get(dataset, {"enabled": False})})


def read_plan(path: str | Path, report: list[str] | tuple[str, ...] | None = None) -> Plan:
    """The plan ``check`` wrote to ``path`` (``reports/study_plan.json``).

    Args:
        path: the plan file.
        report: the datasets the caller reports; they must be the plan's (else the plan is stale).

    Raises:
        MissingFileError: no plan file (``check`` has not run).
        ConfigError: not a plan, or one checked for other report datasets.
    """
    data = _read_json(path)
    if report is not None and list(report) != list(data.get("report", [])):
        raise ConfigError(f"{path}: the plan was checked for tables.datasets = {data.get('report')}, not {list(report)}; "
                          f"run dvc repro check (or stages/check.py)")
    return Plan.from_json(data, str(path))


def planned_model(name: str, params: Params, plan_path: str | Path) -> PlannedModel:
    """Model ``name`` of ``params`` as the ``check`` stage planned it (``reports/plan/<name>.json``).

    What a model's stages call first: they read the plan ``check`` wrote, so DVC runs
    ``check`` before them, and a plan of other parameters is not taken for this one.

    Raises:
        ConfigError: an unknown model (naming the known ones), a plan file of another
            model, or one whose dataset, method, regime or scenarios are not the model's now.
        MissingFileError: no plan file (``check`` has not run).
    """
    spec = model_spec(name, params)
    data = _read_json(plan_path)
    if data.get("name") != name:
        raise ConfigError(f"{plan_path}: the plan entry of model {data.get('name')!r}, not of {name!r}")
    planned = Plan.from_json({"datasets": {}, "models": {name: data}}, str(plan_path)).models[name]
    if (planned.dataset, planned.method, planned.regime, planned.scenarios) != (
            spec.dataset, spec.method, spec.regime, tuple(spec.scenarios)):
        raise ConfigError(f"{plan_path}: planned for other parameters of model {name!r} than {params.where}'s; "
                          f"run dvc repro check (or stages/check.py)")
    return planned


def planned_base(dataset: str, params: Params, plan_path: str | Path) -> dict[str, Any]:
    """The base of ``dataset`` as ``check`` planned it (``reports/plan/base/<dataset>.json``).

    Raises:
        ConfigError: a plan file of another dataset, or one of other ``base:`` parameters.
        MissingFileError: no plan file (``check`` has not run).
    """
    planned = _read_json(plan_path)
    if planned.get("dataset") != dataset:
        raise ConfigError(f"{plan_path}: the base plan of dataset {planned.get('dataset')!r}, not of {dataset!r}")
    entry = {k: v for k, v in planned.items() if k != "dataset"}
    if entry != dataset_base_plan(dataset, params):
        raise ConfigError(f"{plan_path}: planned for other base: parameters than {params.where}'s; "
                          f"run dvc repro check (or stages/check.py)")
    return entry


def _read_json(path: str | Path) -> dict[str, Any]:
    return read_json(path, "study plan not found (written by the check stage: dvc repro check)")
