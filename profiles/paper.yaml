# Paper profile (M3TR, ICCV 2025 / MapTRv2 AV2 settings): overrides of params.yaml only.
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
    bev_channels: 256
tables:
  profile: paper
train:                         # the paper's schedule: 24 epochs on AV2 over the whole training split
  epochs: 24                   # (nuScenes-style models train 54: -S ++models.<name>.train.epochs=54)
  max_steps_per_epoch: null
  val_max_samples: null
  warmup_steps: 500
  lr: 6.0e-4
  min_lr_ratio: 0.001
