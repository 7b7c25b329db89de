# Paper row: Top-down Camera baseline (one static external camera), Unbox task.
#   panoptes train --experiment experiments/unbox/top_down.yaml
inherit: whole_body.yaml
observation: {variant: top-down}
