# generator: calib_ros 0.1.0
# date: 2026-12-13T16:33:58+00:00
# source: synthetic ground truth (calib-ros synth tracking)
image_width: 640
image_height: 480
camera_name: left
camera_matrix:
  rows: 3
  cols: 3
  data: [631.5, 0.0, 322.6, 0.0, 629.8, 237.4, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.252, 0.104, 0.00045, -0.00062, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 2.931706391323327e-15, 7.305787919076323e-15, -2.915038476987257e-15, 0.9999979999789165, -0.002000009541713809, -7.31272681298023e-15, 0.002000009541713813, 0.9999979999789165]
projection_matrix:
  rows: 3
  cols: 4
  data: [610.4400292185423, 0.0, 313.6703300476074, 0.0, 0.0, 610.4400292185423, 240.2712287902832, 0.0, 0.0, 0.0, 1.0, 0.0]
