# Paper profile (M3TR, ICCV 2025 / MapTRv2 AV2 settings): overrides of params.yaml only.
# Needs local ImageNet weights of the ResNet-50: -S model.camera.weights_path=/path/resnet50.pth
# (the check stage says how to get them; nothing is downloaded). docs/benchmark.md lists the rules.
model:
  bev_encoder: camera_lss
  bev_size: [100, 200]         # 0.3 m cells over 60 m x 30 m
  embed_dim: 256
  num_heads: 8
  ffn_dim: 512
  decoder_layers: 6
  num_queries: 70
  o2m_k: 5                     # 350 one-to-many queries
  num_points: 20
  deform_points: 4
  dropout: 0.1
  camera:
    backbone: resnet50
    image_scale: 0.3            # AV2 2048x1550 images -> 614x465 (MapTRv2 AV2 setting)
    feature_stride: 16
    feature_channels: 80
    depth_m: [1.0, 35.0, 0.5]   # MapTRv2 AV2 grid_config depth bins
    bev_channels: 256
  loss:                         # MapTRv2's aux_seg (bev_seg, pv_seg, seg_classes=1) and LSS depth loss
    seg_classes: 1
    seg_thickness_px: 3
    pv_seg: 2.0
    pv_seg_pos_weight: 1.0
    depth: 3.0
tables:
  profile: paper
# The paper's schedule, epochs counted over the base training samples (epoch_over: samples):
# AV2 experts and MapTRv2 24, the AV2 generalist 54; nuScenes experts and MapTRv2 110, the
# nuScenes generalist 224. The naive generalist takes the generalist's optimizer steps (the
# released configs fix its iterations): same epochs over the same samples. Per-model budgets
# of the released configs are the models: overrides below (docs/benchmark.md).
train:
  epochs: 24
  epoch_over: samples
  batch_size: 8                # per GPU, the released samples_per_gpu
  effective_batch_size: 32     # 8 x 4 GPUs; 1 GPU accumulates 4 batches, 2 GPUs 2, 4 GPUs 1
  max_steps_per_epoch: null
  val_max_samples: null
  val_every_epochs: 1          # every epoch on the whole val split
  warmup_steps: 200            # released AV2 configs: warmup_iters=200, warmup_ratio=1/3
  lr: 6.0e-4
  min_lr_ratio: 0.001
  cache_lidar: false           # the whole sweep is read for the depth targets: do not keep 100k+ in memory
base:
  enabled: false               # the paper trains every model from scratch (no shared base)
models:
  m3tr_generalist: {train: {epochs: 54}}
  m3tr_generalist_naive: {train: {epochs: 54}}
  # the AV2 MapEX baseline config (m3tr_av2_3d_r50_24ep_expert_baseline.py): 6 per GPU, lr 4.5e-4
  mapex_expert_ego_lane_masked: {train: {batch_size: 6, effective_batch_size: 24, lr: 4.5e-4}}
  mapex_expert_ego_road_masked: {train: {batch_size: 6, effective_batch_size: 24, lr: 4.5e-4}}
  mapex_expert_boundaries_only: {train: {batch_size: 6, effective_batch_size: 24, lr: 4.5e-4}}
  mapex_expert_centerlines_only: {train: {batch_size: 6, effective_batch_size: 24, lr: 4.5e-4}}
  # nuScenes experts (m3tr_nusc_r50_110ep_expert*.py): 110 epochs, warmup_iters=500
  nuscenes_maptrv2: {train: {epochs: 110, warmup_steps: 500}}
  nuscenes_mapex_expert_boundaries_only: {train: {epochs: 110, warmup_steps: 500}}
  nuscenes_mapex_expert_centerlines_only: {train: {epochs: 110, warmup_steps: 500}}
  nuscenes_m3tr_expert_boundaries_only: {train: {epochs: 110, warmup_steps: 500}}
  nuscenes_m3tr_expert_centerlines_only: {train: {epochs: 110, warmup_steps: 500}}
  nuscenes_m3tr_generalist: {train: {epochs: 224}}
