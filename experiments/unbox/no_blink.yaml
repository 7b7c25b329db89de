# Paper row: w/o Blink Training ablation (no random camera dropout in training), Unbox task.
#   panoptes train --experiment experiments/unbox/no_blink.yaml
inherit: whole_body.yaml
blink: {p: 0.0}
