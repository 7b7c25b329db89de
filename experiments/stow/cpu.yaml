# The whole-body policy (Stow task) under the cpu compute profile: trains in minutes on 2 cores.
#   panoptes train --experiment experiments/stow/cpu.yaml
inherit: whole_body.yaml
profile: ../cpu.yaml
