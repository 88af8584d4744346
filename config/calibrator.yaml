# Parameters of calibrator_node (calib_ros.ros.calibrator_node); defaults shown.
#   calibrator_node --ros-args -r __ns:=/stereo --params-file config/calibrator.yaml
# The /** wildcard applies them to the node whatever its name and namespace.
# Values are read once at start-up (read-only afterwards: restart to change).
/**:
  ros__parameters:
    # Target (same names as `calib-ros calibrate`): inner corners, sizes in metres.
    board: "chessboard"          # chessboard | charuco
    cols: 9
    rows: 6
    square: 0.025
    marker: 0.0                  # ChArUco marker side (charuco only)
    dictionary: "DICT_5X5_100"   # ChArUco dictionary
    # Model and solver.
    model: "plumb_bob"           # plumb_bob | rational_polynomial
    robust: true
    detector: "auto"             # auto | classic | sb
    coarse_scale: 1.0            # e.g. 0.5 to search at half resolution first
    # Inputs: relative to the node namespace; a topic ending in /compressed
    # subscribes sensor_msgs/CompressedImage. Remapping works too (-r left/image_raw:=...).
    left_topic: "left/image_raw"
    right_topic: "right/image_raw"
    swap: false                  # true: the left_topic images come from the right camera
    slop: 0.005                  # s, largest left/right stamp difference (0 = exact)
    max_pending: 30              # unpaired images kept per side
    queue_size: 1                # stereo frames waiting for the detector (1 = latest wins)
    # Collection and automatic solve.
    auto_calibrate: true
    min_views: 15
    max_views: 40
    auto_retry_views: 5          # new views before another automatic attempt
    max_motion_px: 2.0           # drop views moving faster (px per frame at 30 Hz, 640 px wide; x width/640 beyond)
    min_sharpness: 0.1           # drop blurred views (0 = off)
    # Quality gate.
    gate_max_rms_px: 1.0
    gate_max_epipolar_px: 1.0
    gate_min_tilt_deg: 15.0
    gate_min_coverage_x: 0.5
    gate_min_coverage_y: 0.5
    gate_min_coverage_size: 0.2
    gate_min_coverage_skew: 0.3
    # Outputs.
    output_dir: ""               # folder for the `save` service ("" = refuse to save)
    left_frame_id: ""            # "" = the images' header.frame_id
    right_frame_id: ""
    left_camera_name: "left"
    right_camera_name: "right"
    publish_tf_static: true      # extrinsics on /tf_static (tf2_msgs/TFMessage)
    annotate_rate_hz: 5.0        # ~/left/annotated, ~/right/annotated while subscribed
    # Results are published under the node's own name (~/left/camera_info,
    # ~/right/camera_info, ~/extrinsics): never on the driver's topics.
    # Driver hand-off (optional, asynchronous), as ROS camera_calibration's commit.
    commit_to_driver: false
    driver_left_service: "left/set_camera_info"     # the driver's camera_info_manager services
    driver_right_service: "right/set_camera_info"
    driver_timeout_s: 5.0
    serve_set_camera_info: false # true: serve ~/left/set_camera_info, ~/right/set_camera_info
    # Status.
    status_topic: "/diagnostics"
    status_period_s: 1.0
    log_period_s: 5.0
    solve_timeout_s: 300.0
