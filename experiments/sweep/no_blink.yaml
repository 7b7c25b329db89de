# Paper row: w/o Blink Training ablation (no random camera dropout in training), Sweep task.
#   panoptes train --experiment experiments/sweep/no_blink.yaml
inherit: whole_body.yaml
blink: {p: 0.0}
