# Paper row: Head Camera baseline (the tip camera only), Unbox task.
#   panoptes train --experiment experiments/unbox/head.yaml
inherit: whole_body.yaml
observation: {variant: head}
