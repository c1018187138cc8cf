"""The check of the whole ``params.yaml`` before anything runs (the ``check`` stage).

Each section is parsed by the typed class of the package that reads it
(:data:`m3tr.config.SECTIONS` names them); this module checks, for the ``check`` stage,
the sections that no other part of that stage parses, so that a value a later stage would
refuse fails before anything is trained:

* a top-level section that :data:`m3tr.config.SECTIONS` does not list (e.g. a misspelled ``trian:``)
  is an error, not ignored;
* ``generate``, ``labels``, ``generate_nuscenes``, ``labels_nuscenes``, ``split``,
  ``scenarios``, ``predict``, ``evaluate``, ``complete``, ``stale`` and ``changes`` parse strictly (``evaluate.split``
  is ``val`` or ``test``, ``thresholds_m`` positive and finite, ...);
* every ``complete.models`` entry is a model of ``models:`` (as are ``changes.models`` and
  ``changes.baseline``, of the ``av2`` dataset; ``stale.datasets`` are AV2-layout datasets),
  ``split.datasets`` has an entry
  for every dataset of ``datasets:`` and ``evaluate.dims`` for every dataset a model is
  evaluated on.

The ``datasets:`` and ``models:`` sections are the study's (:func:`m3tr.study.check_study`);
``model:``, ``train:`` and ``base:`` are each model's training's
(:func:`m3tr.training.config.check_training`).
"""

from __future__ import annotations

from m3tr.config import ConfigError, Params, check_sections
from m3tr.study import load_datasets, load_models


def _stage_sections() -> dict[str, type]:
    """The sections parsed by one stage each and by no part of ``check`` but this module."""
    from m3tr.changes.config import ChangesConfig, StaleConfig
    from m3tr.completion.config import CompleteConfig
    from m3tr.datasets.config import LabelsConfig
    from m3tr.datasets.nuscenes_config import NuScenesLabelConfig
    from m3tr.evaluation.config import EvaluateConfig
    from m3tr.scenarios.config import ScenariosConfig
    from m3tr.splits.config import SplitConfig
    from m3tr.synth.config import GenerateConfig
    from m3tr.synth.nuscenes_config import NuScenesLayoutConfig
    from m3tr.training.config import PredictConfig

    return {"generate": GenerateConfig, "labels": LabelsConfig, "generate_nuscenes": NuScenesLayoutConfig,
            "labels_nuscenes": NuScenesLabelConfig, "split": SplitConfig, "scenarios": ScenariosConfig,
            "predict": PredictConfig, "evaluate": EvaluateConfig, "complete": CompleteConfig, "stale": StaleConfig,
            "changes": ChangesConfig}


def check_params(params: Params) -> None:
    """What the ``check`` stage checks besides the study and the trainings (see the module).

    Raises:
        ConfigError: an unknown section, a value a stage would refuse (named by key path), a
            ``complete.models`` entry that is no model of ``models:``, or a dataset without its
            ``split.datasets`` or ``evaluate.dims`` entry.
    """
    where = params.where
    check_sections(params.data, where)
    sections = {name: params.section(cls, name) for name, cls in _stage_sections().items() if name in params}
    models = params.get("models") or {}
    datasets = load_datasets(params) if "datasets" in params else {}  # (their names are checked first)
    if "complete" in sections:
        unknown = [m for m in sections["complete"].models if m not in models]
        if unknown:
            raise ConfigError(f"{where}:complete.models: unknown model(s) {unknown}; models in {where}: {sorted(models)}")
        specs = load_models(params)
        other = [m for m in sections["complete"].models if specs[m].dataset != "av2"]
        if other:  # complete@<model> completes a val log of the av2 dataset (dvc.yaml: data/labels/av2)
            raise ConfigError(f"{where}:complete.models: {other} are not models of the dataset 'av2'; the completion "
                              f"runs on its AV2-layout val logs (a study without it sets complete.models: [])")
    if "stale" in sections:  # stale@<dataset> reads the dataset's AV2 map JSON
        bad = [d for d in sections["stale"].datasets if datasets.get(d) is None or datasets[d].kind != "av2"]
        if bad:
            raise ConfigError(f"{where}:stale.datasets: {bad} are not AV2-layout datasets of the datasets: section; "
                              f"stale priors are made from AV2 map JSON ([] for none)")
    if "changes" in sections and sections["changes"].models:  # changes@<model> scores av2's stale priors
        cfg = sections["changes"]
        unknown = [m for m in (*cfg.models, cfg.baseline) if m not in models]
        if unknown:
            raise ConfigError(f"{where}:changes: unknown model(s) {unknown} (changes.models, changes.baseline); "
                              f"models in {where}: {sorted(models)}")
        specs = load_models(params)
        other = [m for m in (*cfg.models, cfg.baseline) if specs[m].dataset != "av2"]
        if other:
            raise ConfigError(f"{where}:changes: {other} are not models of the dataset 'av2'; change detection runs on "
                              f"its stale val priors (a study without it sets changes.models: [])")
        if "av2" not in (sections["stale"].datasets if "stale" in sections else ("av2",)):
            raise ConfigError(f"{where}:stale.datasets: must list av2 while changes.models is not empty "
                              f"(changes@<model> reads data/stale/av2)")
    if "split" in sections:  # split@<dataset> runs for every dataset
        missing = [d for d in datasets if d not in sections["split"].datasets]
        if missing:
            raise ConfigError(f"{where}:split.datasets: no entry for dataset(s) {missing} of the datasets: section; "
                              f"entries: {sorted(sections['split'].datasets)}")
    if "evaluate" in sections:  # model@<model> scores with the dimensions of its model's dataset
        evaluated = {spec.dataset for spec in load_models(params).values()} if models else set()
        missing = sorted(d for d in evaluated if d not in sections["evaluate"].dims)
        if missing:
            raise ConfigError(f"{where}:evaluate.dims: no entry for dataset(s) {missing} that models are evaluated on; "
                              f"entries: {sorted(sections['evaluate'].dims)}")
