# Paper row: Head Camera baseline (the tip camera only), Stow task.
#   panoptes train --experiment experiments/stow/head.yaml
inherit: whole_body.yaml
observation: {variant: head}
