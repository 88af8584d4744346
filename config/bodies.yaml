# Rigid bodies for `calib-ros track` and the tracker node (calib_ros/tracking/bodies.py).
# Lengths in metres, angles in radians. Each body: name (topics /tracker/<name>/...), kind
# (aruco: ArUco/AprilTag fiducials of a cv2.aruco dictionary; dots: bright or dark dots told
# apart by their inter-marker distances, which must all differ), markers in the body's frame,
# optional origin_offset (the body origin in the coordinates the markers are written in).
# A pose needs at least 3 non-collinear points: 3 markers with points: center (default, the
# marker centres), or 1 marker with points: corners (4 corners; small markers' refined
# corners are biased inwards by ~0.2 px, centres are not).
version: 1
bodies:
  - name: pendulum
    kind: aruco
    dictionary: DICT_4X4_50        # or DICT_APRILTAG_36h11, DICT_5X5_100, ...
    marker_size: 0.045             # side of the black square
    points: center                 # or corners
    markers:                       # id, centre, orientation (rotation vector) in the body
      - {id: 0, position: [-0.03, -0.03, 0.0], rotvec: [-0.185, 0.185, 0.0]}
      - {id: 1, position: [0.03, -0.03, -0.01], rotvec: [-0.185, -0.185, 0.0]}
      - {id: 2, position: [0.03, 0.03, 0.0], rotvec: [0.185, -0.185, 0.0]}
      - {id: 3, position: [-0.03, 0.03, -0.01], rotvec: [0.185, 0.185, 0.0]}
  - name: wand
    kind: dots
    diameter: 0.014
    polarity: bright               # or dark
    markers:
      - [0.0, 0.0, 0.0]
      - [0.118, 0.0, 0.0]
      - [-0.016, 0.078, 0.0]
      - [0.023, 0.091, -0.033]
    origin_offset: [0.031, 0.042, -0.008]   # body origin near the dots' centroid
