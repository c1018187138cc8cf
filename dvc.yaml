# The m3tr study as one DVC graph. Each stage is a thin script in stages/ over the m3tr
# library; its cmd names every path it reads and writes, and its deps name its code through
# its script's manifest (reports/code/<script>.json, written by the code stage: the script
# and every project module it imports), beside the data it reads (tests/test_dvc_graph.py
# checks both from the source).
stages:
  # The code manifest of every stage script (stages/code.py, m3tr/imports.py): the script and
  # every m3tr module it imports (read with ast, lazy imports included) with their MD5, one
  # reports/code/<script>.json each. Every other stage depends on its script's manifest for
  # its code: a stage re-runs when its script or a module it imports changes, and only then,
  # and dvc.lock keeps one entry for a stage's code instead of one per module
  # (tests/test_dvc_graph.py checks the manifests against the source).
  code:
    cmd: python stages/code.py --stages stages --out reports/code
    deps:
      - stages
      - m3tr
    outs:
      - reports/code:
          cache: false
  # The study check: validates datasets/models/tables and every model's train/model sections
  # before anything is trained; fails the repro naming an unknown method, scenario or dataset,
  # a table role no model plays, a naive generalist with another step budget than its
  # generalist, or a camera model without local ImageNet weights (model.camera.weights_path).
  # Its outputs are the plan the guarded stages read: reports/study_plan.json (tables) and
  # reports/plan/<model>.json (that model's stages; it changes only with that model).
  check:
    cmd: python stages/check.py --out reports/study_plan.json --model-plans reports/plan
    deps:
      - reports/code/check.json
    params:
      - datasets
      - synthetic
      - models
      - model
      - train
      - base
      - tables
      - predict
      - evaluate.split
      - evaluate.thresholds_m
      - evaluate.num_sample_points
      - evaluate.dims
      - evaluate.max_predictions_per_sample
    outs:
      - reports/study_plan.json:
          cache: false
      - reports/plan:
          cache: false
  # The synthetic worlds (m3tr/synth), one stage per entry of synthetic.generate (the AV2
  # sensor layout) and of synthetic.generate_nuscenes (that world in the nuScenes layout). A
  # study on real data lists none: its graph has no synthetic stage and nothing depends on one.
  generate:
    foreach: ${synthetic.generate}
    do:
      cmd: python stages/generate.py --out ${item} --summary data/synth/${key}_summary.json
      deps:
        - reports/code/generate.json
      params:
        - generate
      outs:
        - ${item}
      metrics:
        - data/synth/${key}_summary.json:
            cache: false
  generate_nuscenes:
    foreach: ${synthetic.generate_nuscenes}
    do:
      cmd: python stages/generate_nuscenes.py --dataset ${key} --out ${item}
      deps:
        - reports/code/generate_nuscenes.json
        - ${generate_nuscenes.source}
      params:
        - generate_nuscenes
        - datasets.${key}.version
      outs:
        - ${item}
  # Labels of each dataset (m3tr/datasets): the root of datasets.<name> -> samples, instances,
  # mask sources, and the sensor manifest (sensors.parquet: per log the sensor files its
  # samples name, by path, size and modification time; m3tr/datasets/manifest.py). Every stage
  # that reads sensor files depends on the manifest, not on the root: a changed sweep re-runs
  # them, and nothing after the labels hashes the root again.
  convert_labels:
    foreach: ${datasets}
    do:
      cmd: python stages/convert_labels.py --dataset ${key} --out data/labels/${key}
      deps:
        - reports/code/convert_labels.json
        - ${item.root}
      params:
        - datasets.${key}
        - labels
        - labels_nuscenes
      outs:
        - data/labels/${key}/samples.parquet
        - data/labels/${key}/instances.parquet
        - data/labels/${key}/mask_sources.parquet
        - data/labels/${key}/sensors.parquet
        - data/labels/${key}/label_comparison.md
      metrics:
        - data/labels/${key}/summary.json:
            cache: false
        - data/labels/${key}/label_comparison.json:
            cache: false
  # Train/val/test split of each dataset of the datasets: section and its geographic leakage
  # (m3tr/splits). The per-city maps go to reports/figures/split/<dataset>/ (committed: cache: false).
  split:
    foreach: ${datasets}
    do:
      cmd: >-
        python stages/split.py --dataset ${key} --labels data/labels/${key} --out data/split/${key}
        --figures reports/figures/split/${key}
      deps:
        - reports/code/split.json
        - data/labels/${key}/samples.parquet
      params:
        - split.leak_radius_m
        - split.datasets.${key}
      outs:
        - data/split/${key}/log_splits.parquet
        - data/split/${key}/sample_splits.parquet
        - data/split/${key}/zones.yaml
        - data/split/${key}/leakage.md
        - reports/figures/split/${key}:
            cache: false
      metrics:
        - data/split/${key}/leakage.json:
            cache: false
  # Map-prior scenario cache of each dataset: in-prior / masked per sample x scenario x instance (m3tr/scenarios).
  scenarios:
    foreach: ${datasets}
    do:
      cmd: >-
        python stages/scenarios.py --dataset ${key} --labels data/labels/${key} --split data/split/${key}
        --out data/scenarios/${key}
      deps:
        - reports/code/scenarios.json
        - data/labels/${key}/samples.parquet
        - data/labels/${key}/instances.parquet
        - data/labels/${key}/mask_sources.parquet
        - data/split/${key}/sample_splits.parquet
      params:
        - scenarios
      outs:
        - data/scenarios/${key}/scenarios.parquet
        - data/scenarios/${key}/scenario_samples.parquet
        - data/scenarios/${key}/report.md
      metrics:
        - data/scenarios/${key}/report.json:
            cache: false
  # Each dataset's data checked against the models that read it (m3tr/study_data.py): every
  # split a model reads has samples, its training scenarios are defined, its sensors exist
  # (LiDAR for lidar_bev, images and calibration for camera_lss). A study that cannot train
  # fails here, naming the model, before any training. data/check/<dataset>.json (samples
  # and sensors per split) is what the base and the trainings depend on; <dataset>.models.json
  # says per model what it reads.
  check_data:
    foreach: ${datasets}
    do:
      cmd: >-
        python stages/check_data.py --dataset ${key} --plan reports/study_plan.json --data data --out data/check
      deps:
        - reports/code/check_data.json
        - reports/study_plan.json
        - data/labels/${key}/samples.parquet
        - data/labels/${key}/sensors.parquet
        - data/split/${key}/sample_splits.parquet
        - data/split/${key}/leakage.json
        - data/scenarios/${key}/scenario_samples.parquet
      params:
        - evaluate.split
      outs:
        - data/check/${key}.json:
            cache: false
        - data/check/${key}.models.json:
            cache: false
  # The shared prior-free base of each dataset (base: section): the maptrv2 preset of model:
  # (no prior), trained once per dataset; every model of the dataset fine-tunes from it
  # (model@ depends on models/base/<dataset>). With base.enabled: false it trains nothing and
  # writes only models/base/<dataset>/run.json saying so (the paper profile: from scratch).
  base:
    foreach: ${datasets}
    do:
      cmd: >-
        python stages/base.py --dataset ${key} --base-plan reports/plan/base/${key}.json --data data --models models
      deps:
        - reports/code/base.json
        - reports/plan/base/${key}.json
        - data/labels/${key}/samples.parquet
        - data/labels/${key}/instances.parquet
        - data/split/${key}/sample_splits.parquet
        - data/scenarios/${key}/scenarios.parquet
        - data/scenarios/${key}/scenario_samples.parquet
        - data/labels/${key}/sensors.parquet
        - data/check/${key}.json
      params:
        - base
        - model
        - train
        - evaluate.thresholds_m
        - evaluate.num_sample_points
        - evaluate.dims
        - evaluate.max_predictions_per_sample
      outs:
        - models/base/${key}
  # ---- The study: one stage per entry of the models: section, which trains the model, then
  # predicts and scores it in the same process (docs/architecture.md, "Stage start-up").
  # Each stage reads only its own model's parameters (models.<name>) and plan file plus the
  # shared sections it uses, so changing one model re-runs only that model's stage and `tables`.
  # data/labels/<dataset>/sensors.parquet stands for the sensor files the samples name (the
  # synthetic world's or a real dataset's, whatever the root).
  model:
    foreach: ${models}
    do:
      cmd: >-
        python stages/model.py --model ${key} --model-plan reports/plan/${key}.json --data data --models models
        --loss-curve plots/train/${key}.json --val-curve plots/val/${key}.json
        --predictions predictions --metrics metrics --bootstrap bootstrap --curves plots/pr
      deps:
        - reports/code/model.json
        - reports/plan/${key}.json
        - data/labels/${item.dataset}/samples.parquet
        - data/labels/${item.dataset}/instances.parquet
        - data/split/${item.dataset}/sample_splits.parquet
        - data/scenarios/${item.dataset}/scenarios.parquet
        - data/scenarios/${item.dataset}/scenario_samples.parquet
        - data/labels/${item.dataset}/sensors.parquet
        - data/check/${item.dataset}.json
        - models/base/${item.dataset}
      # The model:, train:, base: and validation evaluate: parameters reach the training through
      # the plan file (reports/plan/<model>.json: "training", "base"; m3tr.training.config.training_identity),
      # which check rewrites and which changes only with this model's own training: the lock
      # keeps one hash of them per model instead of a copy of those sections. predict: and
      # evaluate: are the evaluation's; a change of them alone re-runs the stage, which restores
      # the finished training kept in checkpoints/<model>/<fingerprint>/ instead of training again.
      params:
        - models.${key}
        - predict
        - evaluate
      outs:
        - models/${key}
        - plots/train/${key}.json
        - plots/val/${key}.json
        - predictions/${key}
        - bootstrap/${key}.parquet
        - plots/pr/${key}
      metrics:
        - metrics/${key}.json:
            cache: false
  # `m3tr complete` on one val log per model of complete.models (m3tr/completion): the log's
  # own map with centerlines dropped, then with the ego lane dropped; the merged completion's
  # AP against what was dropped (city frame) and the per-sample mAP^C of the same cases.
  # `tables` reads metrics/completion/ and the figures it names (through the metrics dep).
  complete:
    foreach: ${complete.models}
    do:
      cmd: >-
        python stages/complete.py --model ${item} --model-plan reports/plan/${item}.json --data data --models models
        --out completion --metrics metrics/completion
      deps:
        - reports/code/complete.json
        - reports/plan/${item}.json
        - models/${item}
        - data/labels/av2/samples.parquet
        - data/labels/av2/instances.parquet
        - data/labels/av2/sensors.parquet
        - data/split/av2/sample_splits.parquet
      params:
        - complete
        - labels
        - scenarios
        - evaluate
        - datasets.av2.root
      outs:
        - completion/${item}
      metrics:
        - metrics/completion/${item}.json:
            cache: false
  # Stale map priors (m3tr/changes/stale.py), per dataset of stale.datasets (AV2 layout; [] for none):
  # every log of stale.split gets its map as it
  # was before the road changed (shifted and re-typed dividers, crossings removed and added, an
  # added lane, a moved road edge), with the changes as ground truth; the sensors see the true map.
  stale:
    foreach: ${stale.datasets}
    do:
      cmd: python stages/stale.py --dataset ${item} --data data --out data/stale/${item} --summary data/stale/${item}_summary.json
      deps:
        - reports/code/stale.json
        - data/labels/${item}/samples.parquet
        - data/labels/${item}/sensors.parquet
        - data/split/${item}/sample_splits.parquet
      params:
        - stale
        - datasets.${item}.root
      outs:
        - data/stale/${item}
      metrics:
        - data/stale/${item}_summary.json:
            cache: false
  # Change detection on the stale priors per model of changes.models (m3tr/changes): each prior
  # element of each sample scored for being outdated by the model's prior queries and by the
  # prior-free baseline (changes.baseline); AP per change type with paired intervals. `tables`
  # reads metrics/changes/ and the figure it names (through the metrics dep).
  changes:
    foreach: ${changes.models}
    do:
      cmd: >-
        python stages/changes.py --model ${item} --model-plan reports/plan/${item}.json --data data --models models
        --stale data/stale/av2 --out changes --metrics metrics/changes
      deps:
        - reports/code/changes.json
        - reports/plan/${item}.json
        - models/${item}
        - models/${changes.baseline}
        - data/stale/av2
        - data/labels/av2/samples.parquet
        - data/labels/av2/sensors.parquet
        - data/split/av2/sample_splits.parquet
      params:
        - changes
        - stale
        - labels
        - evaluate
        - datasets.av2.root
      outs:
        - changes/${item}
      metrics:
        - metrics/changes/${item}.json:
            cache: false
  # The paper's six tables, the figures, reports/index.html and the study's MLflow parent
  # run(s), after writing to MLflow the training runs recorded under models/ (train.mlflow:
  # tables). Reads the plan (which model plays which row), every metrics file (metrics/), the
  # predictions (qualitative figure), the label and split outputs (label-feature table, split
  # maps), the paper's numbers (reports/paper) and the budget ladder's summary, where
  # `m3tr ladder summarise` wrote one (reports/ladder, tables.ladder).
  tables:
    cmd: >-
      python stages/tables.py --plan reports/study_plan.json --metrics metrics --bootstrap bootstrap --data data
      --predictions predictions --models models --reports reports
    deps:
      - reports/code/tables.json
      - reports/study_plan.json
      - metrics
      - models
      - bootstrap
      - predictions
      - data/labels
      - data/split
      - data/scenarios
      - data/check
      - reports/figures/split
      - ${tables.paper_results}
      - reports/ladder
    params:
      - tables
    outs:
      - reports/tables:
          cache: false
      - reports/figures/study
      - reports/index.html

# Precision-recall curves (model@<model>: per scenario, the mAP^C curve of each class,
# averaged over the Chamfer thresholds), training loss and validation mAP (model@<model>:
# per epoch). `dvc plots show` renders them with vega inlined (.dvc/config:
# plots.html_template = vendor/vega/dvc_plots_offline.html): the page opens offline.
plots:
  - plots/pr:
      template: linear
      x: recall
      y: [divider_dashed, divider_solid, boundary, centerline, ped_crossing]
      x_label: recall
      y_label: precision (mAP^C curve, mean over thresholds)
  - plots/train:
      template: linear
      x: step
      y: train_loss
      x_label: optimizer step
      y_label: epoch mean training loss
  - plots/val:
      template: linear
      x: step
      y: [val_mAP_C, val_mAP]
      x_label: optimizer step
      y_label: validation mAP^C / mAP (%)
