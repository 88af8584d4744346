# generator: calib_ros 0.1.0
# date: 2026-12-13T16:33:58+00:00
# source: synthetic ground truth (calib-ros synth tracking)
image_width: 640
image_height: 480
camera_name: right
camera_matrix:
  rows: 3
  cols: 3
  data: [626.2, 0.0, 317.1, 0.0, 625.1, 242.8, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.243, 0.095, -0.00038, 0.00051, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [0.9998695030123472, 0.005969723696332467, 0.015011307232599757, -0.005999735493195732, 0.9999800902982657, 0.0019550399187877867, -0.014999337313819652, -0.002044848664770334, 0.9998854126719143]
projection_matrix:
  rows: 3
  cols: 4
  data: [610.4400292185423, 0.0, 313.6703300476074, -73.25280350622509, 0.0, 610.4400292185423, 240.2712287902832, 0.0, 0.0, 0.0, 1.0, 0.0]
