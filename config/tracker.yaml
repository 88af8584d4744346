# Parameters of tracker_node (calib_ros.ros.tracker_node); defaults shown unless noted.
#   tracker_node --ros-args -r __ns:=/stereo --params-file config/tracker.yaml
# The /** wildcard applies them to the node whatever its name and namespace.
# Values are read once at start-up (read-only afterwards: restart to change).
# File paths: package://<pkg>/<path> (the package share folder), absolute, or relative
# to the working directory, else to this file's folder.
/**:
  ros__parameters:
    # Calibration: exactly one of calibration_dir or use_camera_info.
    calibration_dir: ""          # folder with left.yaml, right.yaml, stereo.yaml (calibrator `save`)
    use_camera_info: true        # (default false) take the calibrator's camera_info + extrinsics
    left_camera_info_topic: "calibrator/left/camera_info"   # latched, as calibrator_node publishes them
    right_camera_info_topic: "calibrator/right/camera_info"
    extrinsics_topic: "calibrator/extrinsics"     # TransformStamped: right optical frame in left
    # Bodies and frames.
    bodies_file: "package://calib_ros/config/bodies.yaml"   # (required; default "")
    world_file: ""               # world frame YAML (frame_id, t, R or rvec); "" = left optical frame
    left_frame_id: "left_camera_optical_frame"      # world frame id without world_file
    # Inputs: relative to the node namespace; a topic ending in /compressed
    # subscribes sensor_msgs/CompressedImage. Remapping works too (-r left/image_raw:=...).
    left_topic: "left/image_raw"
    right_topic: "right/image_raw"
    slop: 0.005                  # s, largest left/right stamp difference (0 = exact)
    max_pending: 30              # unpaired images kept per side
    queue_size: 1                # stereo frames waiting for the tracker (1 = latest wins)
    # Estimation.
    sigma_px: 0.0                # pixel noise, px (0 = estimated online)
    k_sigma: 3.0                 # outlier threshold, sigmas
    max_position_sigma_m: 0.05   # a less certain pose is reported lost
    window_s: 0.25               # kinematics window, s
    degree: 2                    # local polynomial degree (2 or 3)
    mode: "causal"               # causal (live, no delay) | centered (twist/accel delayed window_s/2)
    # Outputs: <topic_prefix>/<body>/{pose,pose_cov,twist,accel}, <topic_prefix>/points.
    topic_prefix: "tracker"
    publish_points: true
    status_topic: "/diagnostics"
    status_period_s: 1.0
    log_period_s: 5.0
