# A second layout, for the tests: RoboPanoptes' modules recombined into a 5-joint snake with the same
# head (5 cameras) and 6 side cameras on links 2-4, plus the top-down camera: 11 body cameras.
# No code knows this file; the tests load it by path (robot: tests/layouts/snake5.yaml).
name: snake5
tip_offset: 0.03
rotations:
  tip: [[-1, 0, 0], [0, 1, 0], [0, 0, -1]]
  front: [[0.0, 0.887, -0.4617], [-1.0, 0.0, 0.0], [0.0, 0.4617, 0.887]]
  back: [[0.0, 0.887, 0.4617], [-1.0, 0.0, 0.0], [0.0, -0.4617, 0.887]]
  left: [[1.0, 0.0, 0.0], [0.0, 0.9241, 0.3822], [0.0, -0.3822, 0.9241]]
  right: [[1.0, 0.0, 0.0], [0.0, 0.9241, -0.3822], [0.0, 0.3822, 0.9241]]
  px: [[0, 0, -1], [-1, 0, 0], [0, 1, 0]]
  nx: [[0, 0, 1], [1, 0, 0], [0, 1, 0]]
  ny: [[-1, 0, 0], [0, 0, 1], [0, 1, 0]]
  py: [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
  down: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
joints:
  - {name: joint0, anchor: [0.0, 0.0, 0.0305], axis: [1.0, 0.0, 0.0]}
  - {name: joint1, anchor: [0.0, 0.0, 0.078], axis: [0.0, -1.0, 0.0]}
  - {name: joint2, anchor: [0.0, 0.0, 0.1255], axis: [1.0, 0.0, 0.0]}
  - {name: joint3, anchor: [0.0, 0.0, 0.173], axis: [0.0, -1.0, 0.0]}
  - {name: joint4, anchor: [0.0, 0.0, 0.2205], axis: [1.0, 0.0, 0.0]}
cameras:
  - {name: head_tip, link: 5, position: [-0.002, 0.0, 0.2447], rotation: tip}
  - {name: head_front, link: 5, position: [0.0181, -0.0085, 0.24], rotation: front}
  - {name: head_back, link: 5, position: [-0.0181, -0.0085, 0.24], rotation: back}
  - {name: head_left, link: 5, position: [0.0086, -0.018, 0.24], rotation: left}
  - {name: head_right, link: 5, position: [0.0086, 0.018, 0.24], rotation: right}
  - {name: link4_side1, link: 4, position: [0.0184, 0.0086, 0.1981], rotation: px}
  - {name: link4_side0, link: 4, position: [-0.0184, 0.0086, 0.1981], rotation: nx}
  - {name: link3_side0, link: 3, position: [-0.0086, -0.0184, 0.1506], rotation: ny}
  - {name: link3_side1, link: 3, position: [-0.0086, 0.0184, 0.1506], rotation: py}
  - {name: link2_side1, link: 2, position: [0.0184, -0.0086, 0.1031], rotation: px}
  - {name: link2_side0, link: 2, position: [-0.0184, -0.0086, 0.1031], rotation: nx}
  - {name: top_down, link: 0, position: [0.0, 0.0, 1.1], rotation: down, external: true}
