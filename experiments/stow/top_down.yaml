# Paper row: Top-down Camera baseline (one static external camera), Stow task.
#   panoptes train --experiment experiments/stow/top_down.yaml
inherit: whole_body.yaml
observation: {variant: top-down}
