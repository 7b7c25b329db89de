# Paper row: w/o Blink Training ablation (no random camera dropout in training), Stow task.
#   panoptes train --experiment experiments/stow/no_blink.yaml
inherit: whole_body.yaml
blink: {p: 0.0}
