# Compute profile for this 2-core CPU: a policy that trains in minutes.
# Applied right after base.yaml (as a `profile`), so a variant's own changes still win.
#   panoptes train --experiment experiments/sweep/cpu.yaml
encoder:
  name: efficientnet-lite0  # ImageNet weights shipped in a PyPI package: works offline
  input_size: 96
data:
  feature_cache: true       # encode every frame once; train on cached features
  feature_precision: auto   # bf16 on an AMX CPU: 1.9x faster cache build (628 vs 338 images/s), and the
                            # precision the inference engine runs the encoder at there; fp32 elsewhere
                            # (bf16 without AMX fell to 17 images/s on an AVX2 EPYC, panoptes/cpu.py)
  batch_size: 64
  num_workers: 0
policy:
  n_layers: 4
  d_model: 256
  n_heads: 4
  d_ff: 1024
  image_dim: 128
  dropout: 0.1
diffusion:
  # Predict the clean action chunk instead of the noise. Measured on the demo's 16 sweep-easy demos
  # (in-sample sampled-action error after 800 steps at batch 64, holding the pose scores 0.216 rad):
  # epsilon 0.257 rad, sample 0.052 rad (held-out 0.283 vs 0.096). The paper's configuration
  # (base.yaml) keeps epsilon; minutes of CPU training do not reach its regime.
  prediction_type: sample
optim:
  lr: 1.0e-3
  warmup_steps: 100
train:
  max_epochs: 45
  limit_val_batches: 2       # sampled-action error runs the full denoising loop: keep validation short
  log_every_n_steps: 5
