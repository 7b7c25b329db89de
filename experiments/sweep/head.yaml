# Paper row: Head Camera baseline (the tip camera only), Sweep task.
#   panoptes train --experiment experiments/sweep/head.yaml
inherit: whole_body.yaml
observation: {variant: head}
