# The whole-body policy (Sweep task) under the cpu compute profile: trains in minutes on 2 cores.
#   panoptes train --experiment experiments/sweep/cpu.yaml
inherit: whole_body.yaml
profile: ../cpu.yaml
