# The simulated twin (`panoptes hw twin`): the unchanged teleop and rollout commands against the
# MuJoCo task. Start the twin first (it makes /tmp/panoptes-twin/{follower,leader,cameras.json}):
#   panoptes hw twin --task sweep-easy --seed 0
#   panoptes teleop record --config hardware_drivers/configs/twin.yaml   (the leader replays the expert)
#   panoptes rollout --config hardware_drivers/configs/twin.yaml --checkpoint CKPT   (twin: --no-expert)
# Cameras are 96x96 renders; the twin scores each episode as `panoptes sim eval` does.
robot: robopanoptes

follower:
  name: follower
  port: /tmp/panoptes-twin/follower
  calibration: calibration/emulated_identity.json
  approach_velocity: 2.0

leader:
  name: leader
  port: /tmp/panoptes-twin/leader
  calibration: calibration/emulated_identity_leader.json

cameras:
  max_age_s: 0.35            # the twin renders at 10 Hz
  devices:
    - {name: head_tip, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: head_front, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: head_back, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: head_left, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: head_right, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link8_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link6_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link4_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link2_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link8_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link6_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link4_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link2_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link7_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link5_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link3_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link1_side0, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link7_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link5_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link3_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: link1_side1, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}
    - {name: top_down, source: twin, device: /tmp/panoptes-twin/cameras.json, width: 96, height: 96}

teleop:
  control_hz: 30
  obs_hz: 10
  output: data/twin-teleop
  on_interrupt: discard

rollout:
  control_hz: 30
  obs_hz: 10
  max_velocity: 2.0
  max_duration_s: 30
