# RoboPanoptes: 9 revolute joints, 21 body cameras and one external top-down camera.
# Numbers from docs/robot.md (joint table and camera table at the home pose, policy order).
# Everything at the home pose (all joints 0 rad), base frame, metres; the format is in
# src/panoptes/robot/layout.py. Joints are 4.75 cm apart from 3.05 cm above the base, axes alternating
# x / -y. Side cameras sit 2.51 cm above the joint they ride on, 1.84 cm off the centre line.
# Editing a number here changes the description id, so datasets and checkpoints recorded with the old
# geometry are refused.
name: robopanoptes
tip_offset: 0.03  # head length past the last joint
links: {width: 0.034, depth: 0.026, length: 0.0475, mass: 0.045}

# Camera orientations at home: rows of the 3x3 rotation; its columns are the camera's x, y, z
# (MuJoCo's convention: the optical axis is -z, image up is +y). Re-orthonormalised on load.
rotations:
  tip: [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]
  front: [[0.0, 0.887, -0.4617], [-1.0, 0.0, 0.0], [0.0, 0.4617, 0.887]]
  back: [[0.0, 0.887, 0.4617], [-1.0, 0.0, 0.0], [0.0, -0.4617, 0.887]]
  left: [[1.0, 0.0, 0.0], [0.0, 0.9241, 0.3822], [0.0, -0.3822, 0.9241]]
  right: [[1.0, 0.0, 0.0], [0.0, 0.9241, -0.3822], [0.0, 0.3822, 0.9241]]
  px: [[0, 0, -1], [-1, 0, 0], [0, 1, 0]]  # looks along +x
  nx: [[0, 0, 1], [1, 0, 0], [0, 1, 0]]  # looks along -x
  ny: [[-1, 0, 0], [0, 0, 1], [0, 1, 0]]  # looks along -y
  py: [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # looks along +y
  down: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]  # external: optical axis -z (looks down)

# Link k+1 hangs on joint k (limits default to +-pi/2, model radians).
joints:
  - {name: joint0, anchor: [0.0, 0.0, 0.0305], axis: [1.0, 0.0, 0.0]}
  - {name: joint1, anchor: [0.0, 0.0, 0.078], axis: [0.0, -1.0, 0.0]}
  - {name: joint2, anchor: [0.0, 0.0, 0.1255], axis: [1.0, 0.0, 0.0]}
  - {name: joint3, anchor: [0.0, 0.0, 0.173], axis: [0.0, -1.0, 0.0]}
  - {name: joint4, anchor: [0.0, 0.0, 0.2205], axis: [1.0, 0.0, 0.0]}
  - {name: joint5, anchor: [0.0, 0.0, 0.268], axis: [0.0, -1.0, 0.0]}
  - {name: joint6, anchor: [0.0, 0.0, 0.3155], axis: [1.0, 0.0, 0.0]}
  - {name: joint7, anchor: [0.0, 0.0, 0.363], axis: [0.0, -1.0, 0.0]}
  - {name: joint8, anchor: [0.0, 0.0, 0.4105], axis: [1.0, 0.0, 0.0]}

# Body cameras in policy order first, then external ones. ``link`` 0 is the fixed base; the head
# module (link 9) rides on joint8. fovy_deg defaults to 50.
cameras:
  - {name: head_tip, link: 9, position: [-0.002, 0.0, 0.4347], rotation: tip}
  - {name: head_front, link: 9, position: [0.0181, -0.0085, 0.43], rotation: front}
  - {name: head_back, link: 9, position: [-0.0181, -0.0085, 0.43], rotation: back}
  - {name: head_left, link: 9, position: [0.0086, -0.018, 0.43], rotation: left}
  - {name: head_right, link: 9, position: [0.0086, 0.018, 0.43], rotation: right}
  - {name: link8_side1, link: 8, position: [0.0184, 0.0086, 0.3881], rotation: px}
  - {name: link6_side1, link: 6, position: [0.0184, -0.0086, 0.2931], rotation: px}
  - {name: link4_side1, link: 4, position: [0.0184, 0.0086, 0.1981], rotation: px}
  - {name: link2_side1, link: 2, position: [0.0184, -0.0086, 0.1031], rotation: px}
  - {name: link8_side0, link: 8, position: [-0.0184, 0.0086, 0.3881], rotation: nx}
  - {name: link6_side0, link: 6, position: [-0.0184, -0.0086, 0.2931], rotation: nx}
  - {name: link4_side0, link: 4, position: [-0.0184, 0.0086, 0.1981], rotation: nx}
  - {name: link2_side0, link: 2, position: [-0.0184, -0.0086, 0.1031], rotation: nx}
  - {name: link7_side0, link: 7, position: [-0.0086, -0.0184, 0.3406], rotation: ny}
  - {name: link5_side0, link: 5, position: [0.0086, -0.0184, 0.2456], rotation: ny}
  - {name: link3_side0, link: 3, position: [-0.0086, -0.0184, 0.1506], rotation: ny}
  - {name: link1_side0, link: 1, position: [0.0086, -0.0184, 0.0556], rotation: ny}
  - {name: link7_side1, link: 7, position: [-0.0086, 0.0184, 0.3406], rotation: py}
  - {name: link5_side1, link: 5, position: [0.0086, 0.0184, 0.2456], rotation: py}
  - {name: link3_side1, link: 3, position: [-0.0086, 0.0184, 0.1506], rotation: py}
  - {name: link1_side1, link: 1, position: [0.0086, 0.0184, 0.0556], rotation: py}
  - {name: top_down, link: 0, position: [0.0, 0.0, 1.1], rotation: down, external: true}
