# The whole-body policy (Unbox task) under the cpu compute profile: trains in minutes on 2 cores.
#   panoptes train --experiment experiments/unbox/cpu.yaml
inherit: whole_body.yaml
profile: ../cpu.yaml
