# m3tr default profile: the synthetic world, CPU, the whole study on a small machine.
# Profiles (profiles/*.yaml) are small override sets on top of this file:
#   dvc exp run $(m3tr profile tiny)      or      m3tr profile tiny --apply && dvc repro
# Every section is parsed strictly: an unknown key is an error naming it.

# The datasets of the study (any non-empty subset: a study of one dataset has no stage of the
# other). `root` is the dataset root the label stage reads; the synthetic world is generated
# into data/synth/. Point `root` at a real download, set `synthetic: false` and remove its
# entry of synthetic: below to run the same study on real data (README, "Real data").
datasets:
  av2:
    kind: av2            # AV2 sensor-dataset layout ({root}/{train,val,test}/{log_id}/...)
    root: data/synth/av2
    synthetic: true
  nuscenes:
    kind: nuscenes       # nuScenes layout ({root}/{version}/*.json, {root}/maps/expansion/*.json)
    root: data/synth/nuscenes
    version: v1.0-synthetic
    synthetic: true

# The synthetic worlds the study writes, one stage each, as {name: root written}:
# generate@<name> writes the AV2-layout world of the generate: section; generate_nuscenes@<name>
# rewrites generate_nuscenes.source in the nuScenes layout, with the table version of
# datasets.<name>. A study that reads only real data lists none (`generate: {}` and
# `generate_nuscenes: {}`): its graph has no synthetic stage. check: a dataset with
# synthetic: true has its root here, and no other dataset does.
synthetic:
  generate:
    av2: data/synth/av2
  generate_nuscenes:
    nuscenes: data/synth/nuscenes

# The synthetic world in the AV2 sensor layout, written to data/synth/av2 (m3tr/synth/config.py:
# GenerateConfig). Sensors (1 LiDAR sweep + the ring cameras = one sample) every keyframe_every-th pose.
generate:
  seed: 0
  num_cities: 4
  city_size_m: 1000.0            # side of each city's square road grid (~1 km^2)
  block_size_m: [150.0, 220.0]   # junction spacing range
  drop_edge_fraction: 0.15       # removed grid roads (4-way -> 3-way junctions)
  one_way_fraction: 0.2
  curved_fraction: 0.3
  lanes_per_direction: [1, 3]
  lane_width_m: [2.8, 3.9]
  segment_length_m: 30.0
  crossing_probability: 1.0      # pedestrian crossing per junction approach (1: every leg of a junction)
  midblock_crossing_probability: 0.8   # mid-block crossing per slot of road between junction approaches
  midblock_crossing_spacing_m: 12.0    # slot length (at most one mid-block crossing each)
  edge_line_probability: 0.6     # painted SOLID_WHITE road edges (else NONE: kerb only)
  double_yellow_probability: 0.5
  logs_per_city: 16
  hotspots_per_city: 3           # logs start near these points: logs of a city overlap
  hotspot_radius_m: 200.0
  log_duration_s: 15.0
  pose_rate_hz: 10.0
  keyframe_every: 5              # 2 Hz samples from 10 Hz poses
  speed_mps: [6.0, 12.0]
  lane_change_probability: 0.15
  split_fractions: {train: 0.7, val: 0.15, test: 0.15}   # original split, random by log
  map_margin_m: 80.0             # local map of a log: elements this close to its trajectory
  cameras: [ring_front_center, ring_front_left, ring_front_right, ring_rear_left, ring_rear_right, ring_side_left, ring_side_right]
  image_size_px: [320, 240]      # landscape ring cameras (width, height)
  front_portrait: true           # ring_front_center is 240 x 320 (portrait), as in AV2
  camera_offset_ms: 3.0          # camera k fires k * 3 ms after the sweep
  jpeg_quality: 90
  lidar_beams: 32
  lidar_azimuth_steps: 720
  lidar_max_range_m: 100.0
  texture_res_m: 0.05
  view_range_m: 100.0
  vehicles_per_log: 25
  ground_height_res_m: 1.0
  max_slope: 0.03
  kerb_height_m: 0.15
  workers: 2                     # processes; the output does not depend on it

# Label conversion of AV2-style roots (m3tr/datasets/config.py: LabelsConfig):
# map JSON -> Lanelet2 -> five-class vector instances per sample in the ego frame.
labels:
  label_style: m3tr              # m3tr (5 classes) | maptrv2 (one divider class, stored as divider_solid; no centerlines)
  mixed_mark_as: solid           # DASH_SOLID_* / SOLID_DASH_* markings -> solid | dashed
  patch:
    x_range_m: [-30.0, 30.0]     # ego frame, x forward
    y_range_m: [-15.0, 15.0]
  merge_distance_m: 0.05         # map points closer than this are one Lanelet2 point
  min_divider_length_m: 1.0
  divider_boundary_rule: sample_min_distance   # dividers duplicating a boundary: sample_min_distance (released M3TR:
                                 # per sample, pieces coming closer than the distance to a boundary) | log_entirely_within
  divider_boundary_distance_m: 0.5   # (dropped pieces stay, with their lanelets, in mask_sources.parquet)
  boundary_lanelet_distance_m: 1.0   # a boundary piece lists the lanelets this close
  min_boundary_length_m: 0.5
  min_centerline_length_m: 1.0
  crossing_clip: closed         # crossings cut by the patch: closed along its border | open (released M3TR AV2:
                                 # the outline inside the patch inset by 0.2 m; docs/benchmark.md, fidelity item 4)
  centerline:
    max_paths: 64                # cap on root-to-leaf paths per sample (reported in the summary)
    max_seconds: 0.05            # time cap of the path enumeration per sample
    dedup_distance_m: 0.5
    dedup_points: 20
  ego_match_distance_m: 1.0
  ego_match_heading_deg: 45.0
  map_margin_m: 50.0             # samples farther outside their map's extent are skipped (and reported)
  sample_source: lidar           # lidar (one sample per sweep) | poses (every pose_stride-th ego pose)
  pose_stride: 10
  max_samples_per_log: 0         # 0 = all
  comparison_samples: 500        # samples of the comparison with MapTRv2-style labels (0 = all)
  comparison_distance_m: 1.0
  workers: 0                     # processes, one log each (0 = every core); the tables do not depend on it

# The synthetic world rewritten in the nuScenes layout (m3tr/synth/nuscenes_config.py:
# NuScenesLayoutConfig); the table version is datasets.nuscenes.version.
generate_nuscenes:
  source: data/synth/av2         # AV2-layout root read (the nuScenes-layout root written: synthetic.generate_nuscenes)
  keyframe_every: 1              # every n-th AV2 sweep is a sample (the rest sweeps); the synthetic world's sweeps are 2 Hz already
  split_seed: 0                  # random scene -> split assignment ({version}/scene_splits.json)
  split_fractions: {train: 0.7, val: 0.15, test: 0.15}
  edge_tolerance_m: 0.5          # marked lane boundaries this close to the drivable-area outline are road edges
  canvas_margin_m: 50.0          # the global frame = city frame shifted so the map starts this far from 0

# nuScenes-layout roots -> five-class instances (m3tr/datasets/nuscenes_config.py:
# NuScenesLabelConfig). 2D, label frame = LiDAR frame rotated to x forward.
labels_nuscenes:
  patch_size_m: [60.0, 30.0]     # x (forward) length, y (left) width: MapTRv2's 30 m x 60 m patch
  dashed_segment_types: [DOUBLE_DASHED_WHITE]   # lane_divider segment types -> divider_dashed; others solid, NIL dropped
  merge_dividers: false          # true: join same-class divider pieces meeting end to end (released M3TR: separate)
  min_divider_length_m: 1.0
  centerline_resolution_m: 1.0   # arcline discretization step
  max_centerline_paths: 64       # cap on root-to-leaf paths per sample (hits reported in the summary)
  min_centerline_length_m: 1.0
  dedupe_tolerance_m: 0.5
  max_samples: null              # null = all samples

# Train/val/test split and its geographic leakage (m3tr/splits/config.py: SplitConfig).
# method: original (the dataset's own, leaky) | published (split files) | zones (zones.yaml)
#         | auto_zones (val/test rectangles chosen per city; the synthetic world).
# Real AV2 with the published geographic split: method: published,
#   published_dir: tests/fixtures/splits/lilja_geo/argoverse2 (or method: zones with its zones.yaml).
split:
  leak_radius_m: 5.0             # a val/test sample this close to a train sample leaks
  datasets:
    av2:
      method: auto_zones
      published_dir: null        # {train,val,test}.txt, one id per line
      published_unit: log        # log (AV2 files) | sample (nuScenes files: sample tokens)
      strict: false              # error (not warning) on ids missing from the data / left unassigned
      zones: null                # zones file (city -> split -> polygons) for method: zones
      drop_leaky_train: false    # train logs entering a val/test zone -> split 'drop'
      auto:
        fractions: [0.7, 0.15, 0.15]   # target sample shares per city (train, val, test)
        cell_m: 25.0             # grid of rectangle edges (coarsened to <= 24 lines per axis)
        max_zones_per_split: 3
        cut_penalty: 4.0         # weight of samples of logs a zone cuts vs distance to the target
        margin_m: 5.0            # logs this close to a zone count as cut
        ensure_nonempty: true    # force one zone for a split that would be empty (tiny worlds)
    nuscenes:
      method: auto_zones
      published_unit: sample

# Map-prior scenario cache (m3tr/scenarios/config.py: ScenariosConfig).
scenarios:
  names: [ego_lane_masked, ego_road_masked, boundaries_only, centerlines_only, no_prior, no_centerlines, no_ped_crossings, no_boundaries, no_dividers]
  ego_scenarios: auto            # auto: only where samples have ego lanelets (not nuScenes-style) | on | off
  mask_distance_m: 0.5           # masked divider -> boundary, masked element -> crossing propagation
  mask_boundaries_by_lanelet: false   # ego scenarios: also mask boundaries listing an ego lane/road lanelet
  workers: 0                     # processes for the ego scenarios, by groups of logs (0 = every core)

# The detector (m3tr/model/config.py). point_encoder: none = MapTRv2, A + smp = MapEX,
# C + mmp = M3TR. Default: a LiDAR-pillar BEV small enough to train on 2 CPU cores.
model:
  bev_encoder: lidar_bev       # lidar_bev | camera_lss
  pc_range_m: [-30.0, -15.0, -5.0, 30.0, 15.0, 3.0]   # x_min, y_min, z_min, x_max, y_max, z_max (ego)
  bev_size: [25, 50]           # H (along y), W (along x): 1.2 m cells (the best of the CPU budget trials)
  bev_levels: 1
  embed_dim: 64
  num_heads: 4
  ffn_dim: 128
  decoder_layers: 2
  deform_points: 4
  dropout: 0.0
  num_queries: 30              # one-to-one queries (prior element j -> slot j)
  o2m_k: 2                     # one-to-many repetitions (o2m_k * num_queries queries)
  num_points: 10               # points per element (the paper profile uses 20)
  point_dims: 3                # 3 = x, y, z (AV2-style), 2 = x, y (nuScenes-style)
  point_encoder: C             # none | A | B | C
  o2m_prior: mmp               # smp | mmp
  lidar:
    pillar_channels: 32
    cnn_channels: 64
    cnn_blocks: 2
    intensity_scale: 0.00392156862745098   # 1/255: AV2 / nuScenes intensities are 0..255
  camera:
    backbone: resnet50
    weights_path: null         # local torchvision state_dict (ImageNet); nothing is downloaded
    require_weights: true      # check fails for a camera model without weights_path (false: from scratch)
    image_scale: 1.0
    feature_stride: 16
    feature_channels: 64
    depth_m: [1.0, 60.0, 1.0]
    bev_channels: 128
  loss:
    cls: 2.0
    pts: 5.0
    dir: 0.005
    seg: 1.0                   # BEV segmentation
    seg_pos_weight: 4.0
    seg_classes: 5             # 5: one channel per class | 1: MapTRv2's one-class mask (paper profile)
    seg_thickness_px: 1        # line width of the BEV mask in cells (MapTRv2: 3)
    pv_seg: 0.0                # image-view segmentation, camera encoder only (MapTRv2: 2.0)
    pv_seg_pos_weight: 1.0
    pv_seg_thickness_px: 1
    depth: 0.0                 # LiDAR depth supervision, camera encoder only (MapTRv2: 3.0)
    o2m: 1.0
    focal_alpha: 0.25
    focal_gamma: 2.0
    cost_cls: 2.0
    cost_pts: 5.0

# Training (m3tr/training/config.py: TrainConfig). AdamW + warm-up/cosine schedule,
# checkpoints every epoch (checkpoints/<name>/<fingerprint>/ while training: a killed
# dvc repro / dvc exp run resumes from there), best.pt by validation mAP^C (of tied epochs, the latest).
# Multi-GPU: torchrun --nproc_per_node N stages/model.py --model NAME ... (rank 0 alone predicts and scores).
# The default budget is each model's fine-tune from its dataset's shared base (base: below):
# epochs over the base training samples in the paper's ratios (experts and MapTRv2 24, the AV2
# generalist 54, the nuScenes generalist 224 vs 110 for experts): 4 epochs of 75 optimizer steps
# for experts and MapTRv2 (300 steps), 9 for the AV2 generalist and the naive generalist
# (675 steps; 54/24 = 2.25), 8 for the nuScenes generalist (600 steps; 224/110 = 2.04), their
# models: overrides. The paper profile (profiles/paper.yaml) trains from scratch, whole epochs.
train:
  epochs: 4
  epoch_over: samples          # pairs: an epoch passes over the regime's (sample, scenario) pairs |
                               # samples: over the base training samples (the paper's count)
  batch_size: 2                # per process
  grad_accum_steps: 1          # effective batch = batch_size x grad_accum_steps x processes
  effective_batch_size: null   # set: grad_accum_steps derived per number of processes (paper: 32)
  lr: 2.0e-3                   # the paper's 6e-4 (profiles/paper.yaml) learns too slowly in the CPU budget
  weight_decay: 0.01
  backbone_lr_mult: 0.1        # parameters under backbone_prefixes (the camera ResNet)
  backbone_prefixes: [bev_encoder.backbone]
  warmup_steps: 20
  warmup_start_factor: 0.3333
  min_lr_ratio: 0.1
  grad_clip_norm: 35.0
  amp: true                    # float16 autocast on CUDA only
  seed: 0
  deterministic: true
  device: auto                 # auto | cpu | cuda
  mlflow: live                 # live: each training writes its MLflow run as it trains | tables: it records the run
                               # (models/<model>/mlflow_run.json) and the tables stage writes it (no MLflow start per training)
  num_workers: 0
  cache_lidar: true            # keep every (cropped) LiDAR sweep in memory
  checkpoint_every_steps: 0    # also checkpoint every N optimizer steps (0: per epoch only)
  log_every_steps: 1
  val_every_epochs: 4          # and always after the last epoch: experts validate once, the generalists 3 times
  val_max_samples: 40          # validation subset (null: the whole val split); model@ scores all
  max_steps_per_epoch: 75      # null: the whole epoch (epoch_over; 672 steps at batch 2 on the default world)
  max_train_samples: null
  best_metric: mAP_C           # mAP_C | mAP (mean over the model's eval scenarios)

# The shared prior-free base of each dataset (m3tr/training/config.py: BaseConfig): the
# maptrv2 preset of model: (no prior), trained once per dataset by base@<dataset> into
# models/base/<dataset>/ on train: with the overrides below; every model of the dataset then
# starts from it (every tensor whose name and shape match; the prior-query encoders as
# initialised) and trains its own train: budget. A CPU-budget deviation from the paper, which
# trains every model from scratch (profiles/paper.yaml: enabled: false; docs/benchmark.md).
base:
  enabled: true
  checkpoint: last             # last | best: the base's weights the models start from
  train:                       # overrides of train: for the base: 5 x 500 = 2,500 optimizer steps
    epochs: 5
    max_steps_per_epoch: 500
    warmup_steps: 100
    val_every_epochs: 5        # one validation, at the end

# Prediction of the evaluated split, evaluate.split (m3tr/training/config.py: PredictConfig):
# predictions/<name>/predictions.parquet, every eval scenario of the model.
predict:
  checkpoint: best             # best | last
  batch_size: 4
  device: auto
  score_threshold: 0.0         # 0 keeps every O2O query (AP needs the low scores too)
  max_samples: null
  max_num: 50                  # top-k decoding (AP over all elements): highest scores over query x class
                               # (MapTRv2's NMS-free coder); mAP^C reads the argmax rows (one class per query)

# Evaluation (m3tr/evaluation/config.py: EvaluateConfig): MapTR's Chamfer AP and M3TR's
# mAP^C per scenario -> metrics/<name>.json (with precision-recall curves).
evaluate:
  thresholds_m: [0.5, 1.0, 1.5]
  num_sample_points: 100       # arc-length resampling of every element
  dims:                        # distance dimensions per dataset (3: x, y, z; 2: x, y)
    av2: 3
    nuscenes: 2
  max_predictions_per_sample: null   # top-K by score per sample; null: all
  split: val                   # val | test: the split model@ predicts and scores
  load_interval: 1             # every n-th sample of each log (time order) of that split; real AV2 as released: 4
                               # (the released val/test configs: load_interval=4, 10 Hz sweeps -> 2.5 Hz)
  # Confidence intervals (m3tr/evaluation/bootstrap.py): paired bootstrap over the split's
  # samples; every model is resampled identically, so the tables give intervals of differences.
  bootstrap_samples: 1000      # resamples B (0: no intervals)
  bootstrap_seed: 0
  ci_level: 0.95
  bootstrap_unit: sample       # sample | log (resample whole logs: wider, for correlated samples)
  prior_merge_m: 1.0           # MapTRv2 merged with the kept prior after the fact (claim 1c): its predictions
                               # this close (Chamfer) to a kept prior element of their class removed; null: none

# The trained models (m3tr/training/config.py: ModelSpec): name -> method preset
# (maptrv2 | mapex | m3tr | m3tr_b_smp | m3tr_c_smp; overrides of `model:`), regime
# (expert | generalist | generalist_naive | no_prior), scenarios (expert: exactly one;
# empty: every scenario of the dataset), dataset, optional eval_scenarios and
# per-model `model:` / `train:` overrides.
models:
  maptrv2:
    method: maptrv2
    regime: no_prior
    dataset: av2
  m3tr_expert_ego_lane_masked:
    method: m3tr
    regime: expert
    scenarios: [ego_lane_masked]
    dataset: av2
  m3tr_generalist:
    method: m3tr
    regime: generalist
    dataset: av2
    train: {epochs: 9}         # 54/24 of an expert's epochs (the paper's AV2 ratio)
  # The rest of the study (every model a report table needs; `check` verifies the list).
  # AV2-style experts of the evaluated scenarios (the no_prior expert is maptrv2):
  m3tr_expert_ego_road_masked:
    method: m3tr
    regime: expert
    scenarios: [ego_road_masked]
    dataset: av2
  m3tr_expert_boundaries_only:
    method: m3tr
    regime: expert
    scenarios: [boundaries_only]
    dataset: av2
  m3tr_expert_centerlines_only:
    method: m3tr
    regime: expert
    scenarios: [centerlines_only]
    dataset: av2
  mapex_expert_ego_lane_masked:
    method: mapex
    regime: expert
    scenarios: [ego_lane_masked]
    dataset: av2
  mapex_expert_ego_road_masked:
    method: mapex
    regime: expert
    scenarios: [ego_road_masked]
    dataset: av2
  mapex_expert_boundaries_only:
    method: mapex
    regime: expert
    scenarios: [boundaries_only]
    dataset: av2
  mapex_expert_centerlines_only:
    method: mapex
    regime: expert
    scenarios: [centerlines_only]
    dataset: av2
  # Ablations: generalist without masking augmentation; query encoders B and C without MMP.
  m3tr_generalist_naive:
    method: m3tr
    regime: generalist_naive
    dataset: av2
    train: {epochs: 9}         # the generalist's optimizer steps (check enforces it)
  m3tr_b_smp_expert_ego_lane_masked:
    method: m3tr_b_smp
    regime: expert
    scenarios: [ego_lane_masked]
    dataset: av2
  m3tr_c_smp_expert_ego_lane_masked:
    method: m3tr_c_smp
    regime: expert
    scenarios: [ego_lane_masked]
    dataset: av2
  # nuScenes-style study (no ego-lane scenarios): 7 scenarios for the generalist.
  nuscenes_maptrv2:
    method: maptrv2
    regime: no_prior
    dataset: nuscenes
  nuscenes_mapex_expert_boundaries_only:
    method: mapex
    regime: expert
    scenarios: [boundaries_only]
    dataset: nuscenes
  nuscenes_mapex_expert_centerlines_only:
    method: mapex
    regime: expert
    scenarios: [centerlines_only]
    dataset: nuscenes
  nuscenes_m3tr_expert_boundaries_only:
    method: m3tr
    regime: expert
    scenarios: [boundaries_only]
    dataset: nuscenes
  nuscenes_m3tr_expert_centerlines_only:
    method: m3tr
    regime: expert
    scenarios: [centerlines_only]
    dataset: nuscenes
  nuscenes_m3tr_generalist:
    method: m3tr
    regime: generalist
    dataset: nuscenes
    train: {epochs: 8}         # 224/110 of an expert's epochs, rounded (the paper's nuScenes ratio)

# The report stage (`tables`): the paper's six tables, figures, reports/index.html.
tables:
  profile: default             # printed on every table; profiles set their own name
  datasets: [av2, nuscenes]    # datasets whose tables are filled (the others say so)
  paper_results: reports/paper/m3tr_results.yaml   # the paper's numbers, each with the table it comes from
  qualitative:
    dataset: av2
    sample_id: null            # null: the evaluated sample with the most map elements
    scenarios: [ego_lane_masked, ego_road_masked, boundaries_only, centerlines_only]
    score_threshold: 0.3
  mlflow: true                 # metrics into the training runs, parent run, tables as artifacts
  ladder: reports/ladder/ladder.json   # the budget ladder (m3tr ladder summarise); absent: no ladder column / plot

# Map completion of one log (`m3tr complete`, m3tr/completion/config.py: CompleteConfig):
# the log's own map JSON is the prior, each case drops part of it, the model completes the
# rest per sample and the samples are merged into one city-frame map, scored against what
# was dropped (completion/<model>/<case>/, metrics/completion/<model>.json; docs/completion.md).
complete:
  models: [m3tr_generalist]    # keys of models: (one complete@<model> stage each; [] for none)
  split: val                   # the log is taken from this split of the av2 dataset
  log_id: null                 # null: the split's first log by id
  cases:
    - name: no_centerlines
      drop: {classes: [centerline]}
    - name: ego_lane_masked
      drop: {scenario: ego_lane_masked}   # per sample, the benchmark's ego-lane mask
  merge:
    chamfer_m: 1.0             # pieces within this Chamfer distance on their common part are one element,
    max_gap_m: 3.0             # ... no point of one farther than this from the other (about a lane width),
    min_overlap_m: 1.0         # ... and that common part at least this long
    step_m: 1.0                # point spacing of the test, bin width of the fused polylines
    score_threshold: 0.1       # predicted per-sample elements below this are not merged
    min_seen_m: 5.0            # a sample saw an element when its patch holds this much of it
    chain_chamfer_m: 1.5       # elements that follow each other chain where they run side by side this close (half a lane)
    chain_angle_deg: 30.0      # ... and their directions there differ by at most this
    chain_max_paths: 64        # cap on the chained centerline paths per class and source (reported)
    score_samples: 2.0         # added to the samples that saw an element in its score: more samples, more confidence
  drivable_outline: auto       # Lanelet2 priors: drivable-area outline as boundary (auto: maps without road_border)
  device: auto

# Stale priors (`stale@<dataset>`, m3tr/changes/config.py: StaleConfig): every log of `split` of
# each AV2-layout dataset of `datasets` gets its map as it was before the road changed, with the
# changes as ground truth (data/stale/<dataset>/<log_id>/<map file>, .../changes.parquet;
# docs/completion.md). The sensors see the true map. changes@<model> reads av2's.
stale:
  datasets: [av2]              # [] for none (e.g. a study without an AV2-layout dataset; then changes.models: [])
  split: val
  seed: 0
  rates:                       # chance that each candidate (within near_m of the trajectory) changes
    divider_shifted: 0.2       # re-striped to one side: the prior has the old position
    divider_type_changed: 0.2  # white dashed <-> solid: the prior has the old type
    crossing_removed: 0.5      # the prior still has a crossing the road lost (candidates: lane-segment middles clear of crossings)
    crossing_added: 0.2        # the prior lacks a new crossing
    lane_added: 0.2            # the prior lacks a lane added at a road's right edge
    boundary_moved: 0.2        # a road-edge stretch moved: the prior has the old edge
  near_m: 20.0
  shift_m: [0.5, 2.0]          # divider shift (at most 40 % of its narrower lane) and road-edge move
  stretch_m: 30.0              # length of a moved road-edge stretch (tapered to zero at its ends)
  crossing_width_m: 4.0
  min_spacing_m: 15.0          # changes of a log this far apart (each outdated element has one cause)

# Change detection on the stale priors (`changes@<model>`, m3tr/changes/config.py: ChangesConfig):
# every prior element scored for being outdated by the prior model's own queries and by a
# prior-free baseline; AP per change type with paired bootstrap intervals (evaluate.bootstrap_*).
changes:
  models: [m3tr_generalist]    # prior models scored, one changes@<model> stage each ([] for none)
  baseline: maptrv2            # prior-free model: its predictions' disagreement with the prior
  displacement_scale_m: 1.0    # score = 1 - p * exp(-d / scale): d the Chamfer distance to the prior element
  threshold: 0.5               # outdated score at which an element is judged outdated
  outdated_m: 0.25             # truth: a prior element with a point this far from every true element of its class
  attribution_m: 3.0           # an outdated element's change: the nearest within this distance (else other)
  point_spacing_m: 0.5
  annotation_m: 2.0            # annotated logs (m3tr changes, TbV): outdated within this of a change of its class
  device: auto
