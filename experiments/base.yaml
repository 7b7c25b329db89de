# The paper's whole-body policy (RoboPanoptes, "Whole-body Visuomotor Policy"), with the authors'
# released values where the paper is silent (see docs/robot.md, "Policy").
# Every experiment inherits this file and overrides only what differs.
task: sweep
robot: robopanoptes
output_dir: runs
encoder:
  name: clip-vit-b16        # frozen CLIP ViT-B/16 class token (768)
  frozen: true
  weights: null             # local file; or set PANOPTES_CLIP_WEIGHTS (see README "Encoder weights")
observation:
  variant: whole-body       # the 21 body cameras, poses from FK
  center_crop: true         # 640x480 -> 480x480 before resizing to the encoder's input
jitter: {enabled: true, brightness: 0.3, contrast: 0.4, saturation: 0.5, hue: 0.08}
pose:
  name: view-linear         # position Linear(3->192) + rotation Linear(6->192)
policy:
  T_o: 2
  T_p: 16
  T_a: 8
  n_layers: 7
  d_model: 768
  n_heads: 8
  d_ff: 3072
  dropout: 0.1
  image_dim: 384
diffusion:
  scheduler: ddim
  train_steps: 50
  inference_steps: 16
  beta_schedule: squaredcos_cap_v2
  prediction_type: epsilon
  clip_sample: true
  input_perturbation: 0.1
blink:
  p: 0.05                   # per camera, per observation step (paper)
  mode: mask                # attention key padding: the same input a failed camera gives at runtime
optim:
  lr: 3.0e-4
  betas: [0.95, 0.999]
  weight_decay: 1.0e-6
  warmup_steps: 2000
  schedule: cosine
ema: {enabled: true, power: 0.75, max_decay: 0.9999}
data:
  path: data/sweep
  batch_size: 32
  num_workers: 2
train:
  max_epochs: 100
  seed: 0
tracking:
  enabled: true
  uri: sqlite:///mlflow.db
  experiment: panoptes-sweep
