# Everything emulated: servos from `panoptes hw emulator` (two of them: one leader, one follower)
# and 21 fake cameras through the real capture processes and shared memory. Start two emulators,
# one with --wave for the leader, then:
#   panoptes teleop record --config hardware_drivers/configs/emulated.yaml \
#     --set follower.port=/dev/pts/A --set leader.port=/dev/pts/B
robot: robopanoptes

follower:
  name: follower
  port: /dev/pts/FOLLOWER     # replace with the emulator's port, or use --set
  calibration: calibration/emulated_identity.json
  approach_velocity: 2.0

leader:
  name: leader
  port: /dev/pts/LEADER
  calibration: calibration/emulated_identity_leader.json

cameras:
  devices:
    - {name: head_tip, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: head_front, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: head_back, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: head_left, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: head_right, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link8_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link6_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link4_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link2_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link8_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link6_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link4_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link2_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link7_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link5_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link3_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link1_side0, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link7_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link5_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}
    - {name: link3_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96], rotate_180: true}
    - {name: link1_side1, source: fake, width: 640, height: 480, crop: [480, 480], resize: [96, 96]}

teleop:
  output: data/emulated
