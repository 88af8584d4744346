# bodies of `calib-ros synth tracking` (see config/bodies.yaml)
version: 1
bodies:
- name: pendulum
  kind: aruco
  dictionary: DICT_4X4_50
  marker_size: 0.045
  points: center
  markers:
  - id: 0
    position: [-0.03, -0.03, 0.0]
    rotvec: [-0.18512012242326523, 0.18512012242326523, 0.0]
  - id: 1
    position: [0.03, -0.03, -0.01]
    rotvec: [-0.18512012242326523, -0.18512012242326523, 0.0]
  - id: 2
    position: [0.03, 0.03, 0.0]
    rotvec: [0.18512012242326523, -0.18512012242326523, 0.0]
  - id: 3
    position: [-0.03, 0.03, -0.01]
    rotvec: [0.18512012242326523, 0.18512012242326523, 0.0]
- name: helix
  kind: aruco
  dictionary: DICT_4X4_50
  marker_size: 0.045
  points: center
  markers:
  - id: 4
    position: [-0.03, -0.03, 0.0]
    rotvec: [-0.18512012242326523, 0.18512012242326523, 0.0]
  - id: 5
    position: [0.03, -0.03, -0.01]
    rotvec: [-0.18512012242326523, -0.18512012242326523, 0.0]
  - id: 6
    position: [0.03, 0.03, 0.0]
    rotvec: [0.18512012242326523, -0.18512012242326523, 0.0]
  - id: 7
    position: [-0.03, 0.03, -0.01]
    rotvec: [0.18512012242326523, 0.18512012242326523, 0.0]
