# The real RoboPanoptes: two arms on two U2D2 adapters, 21 UVC cameras on four PCIe USB cards.
# Replace every port and device path with yours (see ../README.md, "Naming devices"): ports by
# /dev/serial/by-id, cameras by /dev/v4l/by-path (the USB port they are plugged into).
robot: robopanoptes

follower:
  name: follower
  port: /dev/serial/by-id/usb-FTDI_USB__-__Serial_Converter_FOLLOWER-if00-port0
  baudrate: 4000000
  ids: [0, 1, 2, 3, 4, 5, 6, 7, 8]
  model: XC330-M288-T
  operating_mode: 5          # current-based position control
  position_p_gain: 600
  position_i_gain: 0
  position_d_gain: 200
  goal_current: 550
  return_delay_time: 0
  calibration: calibration/follower.json   # relative to this file; `panoptes teleop calibrate --arm follower`
  max_velocity: 6.0          # rad/s between consecutive goals
  approach_velocity: 0.5     # rad/s to the start pose and after a reboot

leader:
  name: leader
  port: /dev/serial/by-id/usb-FTDI_USB__-__Serial_Converter_LEADER-if00-port0
  ids: [0, 1, 2, 3, 4, 5, 6, 7, 8]
  calibration: calibration/leader.json

cameras:
  max_age_s: 0.25            # older frames are invalid (measured latency 15-100 ms)
  stall_restart_s: 2.0
  # Per camera you may also set width/height/fps (640x480 @ 30 by
  # default), fourcc (MJPG), crop: [h, w] (centre crop) and resize: [h, w], applied once at capture
  # and recorded as such, e.g. crop: [480, 480], resize: [224, 224] (what the policy's encoders see).
  devices:                   # policy order; rotate_180 for the eight cameras mounted upside down
    - {name: head_tip, device: /dev/v4l/by-path/pci-0000:03:00.0-usb-0:1:1.0-video-index0}  # policy index 0
    - {name: head_front, device: /dev/v4l/by-path/pci-0000:03:00.0-usb-0:2:1.0-video-index0}  # policy index 1
    - {name: head_back, device: /dev/v4l/by-path/pci-0000:03:00.0-usb-0:3:1.0-video-index0}  # policy index 2
    - {name: head_left, device: /dev/v4l/by-path/pci-0000:03:00.0-usb-0:4:1.0-video-index0}  # policy index 3
    - {name: head_right, device: /dev/v4l/by-path/pci-0000:03:00.0-usb-0:5:1.0-video-index0}  # policy index 4
    - {name: link8_side1, device: /dev/v4l/by-path/pci-0000:03:00.0-usb-0:6:1.0-video-index0, rotate_180: true}  # policy index 5
    - {name: link6_side1, device: /dev/v4l/by-path/pci-0000:04:00.0-usb-0:1:1.0-video-index0}  # policy index 6
    - {name: link4_side1, device: /dev/v4l/by-path/pci-0000:04:00.0-usb-0:2:1.0-video-index0, rotate_180: true}  # policy index 7
    - {name: link2_side1, device: /dev/v4l/by-path/pci-0000:04:00.0-usb-0:3:1.0-video-index0}  # policy index 8
    - {name: link8_side0, device: /dev/v4l/by-path/pci-0000:04:00.0-usb-0:4:1.0-video-index0}  # policy index 9
    - {name: link6_side0, device: /dev/v4l/by-path/pci-0000:04:00.0-usb-0:5:1.0-video-index0, rotate_180: true}  # policy index 10
    - {name: link4_side0, device: /dev/v4l/by-path/pci-0000:04:00.0-usb-0:6:1.0-video-index0}  # policy index 11
    - {name: link2_side0, device: /dev/v4l/by-path/pci-0000:05:00.0-usb-0:1:1.0-video-index0, rotate_180: true}  # policy index 12
    - {name: link7_side0, device: /dev/v4l/by-path/pci-0000:05:00.0-usb-0:2:1.0-video-index0}  # policy index 13
    - {name: link5_side0, device: /dev/v4l/by-path/pci-0000:05:00.0-usb-0:3:1.0-video-index0, rotate_180: true}  # policy index 14
    - {name: link3_side0, device: /dev/v4l/by-path/pci-0000:05:00.0-usb-0:4:1.0-video-index0}  # policy index 15
    - {name: link1_side0, device: /dev/v4l/by-path/pci-0000:05:00.0-usb-0:5:1.0-video-index0, rotate_180: true}  # policy index 16
    - {name: link7_side1, device: /dev/v4l/by-path/pci-0000:05:00.0-usb-0:6:1.0-video-index0, rotate_180: true}  # policy index 17
    - {name: link5_side1, device: /dev/v4l/by-path/pci-0000:06:00.0-usb-0:1:1.0-video-index0}  # policy index 18
    - {name: link3_side1, device: /dev/v4l/by-path/pci-0000:06:00.0-usb-0:2:1.0-video-index0, rotate_180: true}  # policy index 19
    - {name: link1_side1, device: /dev/v4l/by-path/pci-0000:06:00.0-usb-0:3:1.0-video-index0}  # policy index 20

teleop:
  control_hz: 30
  obs_hz: 10
  output: data/teleop
  on_interrupt: ask

rollout:
  control_hz: 30
  obs_hz: 10
  max_velocity: 2.0
  max_duration_s: 60
