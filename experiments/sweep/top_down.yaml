# Paper row: Top-down Camera baseline (one static external camera), Sweep task.
#   panoptes train --experiment experiments/sweep/top_down.yaml
inherit: whole_body.yaml
observation: {variant: top-down}
