# Compute profile for this 2-core CPU: a policy that trains in minutes.
# Applied right after base.yaml (as a `profile`), so a variant's own changes still win.
#   panoptes train --experiment experiments/sweep/cpu.yaml
encoder:
  name: efficientnet-lite0  # ImageNet weights shipped in a PyPI package: works offline
  input_size: 96
data:
  feature_cache: true       # encode every frame once; train on cached features
  batch_size: 64
  num_workers: 0
policy:
  n_layers: 4
  d_model: 256
  n_heads: 4
  d_ff: 1024
  image_dim: 128
  dropout: 0.1
optim:
  lr: 1.0e-3
  warmup_steps: 100
train:
  max_epochs: 10
  limit_val_batches: 2       # sampled-action error runs the full denoising loop: keep validation short
  log_every_n_steps: 5
