# Every parameter of the vo node with its default.
#   clidd-vo --ros-args --params-file config/vo.yaml
# (installed: share/clidd_ros/config). `/**` applies to any node name / namespace.
/**:
  ros__parameters:
    # Fixed frame of the trajectory: the first camera's position with REP-103 axes (x forward, y
    # left, z up). Read-only: set it at start-up (--ros-args -p / --params-file).
    odom_frame_id: "odom"
    # Frame whose pose is published; empty = the matches' header frame_id (the camera optical
    # frame). Read-only: set it at start-up (--ros-args -p / --params-file).
    child_frame_id: ""
    # Also broadcast odom -> child on /tf (needs tf2_msgs; without it the node logs that and
    # publishes no TF). Read-only: set it at start-up (--ros-args -p / --params-file).
    publish_tf: true
    # The matches come from rectified images: use CameraInfo P (left 3x3) and no distortion instead
    # of K and D. Read-only: set it at start-up (--ros-args -p / --params-file).
    rectified: false
    # Fewer matches than this: the step fails (pose kept).
    min_matches: 20
    # Fewer essential-matrix inliers passing the cheirality check: the step fails (pose kept).
    min_inliers: 15
    # USAC_MAGSAC inlier threshold in pixels (also the Sampson distance that selects the inliers the
    # pose is refined on).
    threshold_px: 1.0
    # USAC_MAGSAC confidence.
    confidence: 0.999
    # USAC_MAGSAC iterations at most.
    max_iterations: 1000
    # Length of each step's translation (monocular VO cannot observe it; 1 = unit-norm steps).
    scale: 1.0
    # Evaluation only: a PoseStamped topic whose positions at the frames' stamps give each step's
    # length (else `scale` is used). Monocular only. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    ground_truth_topic: ""
    # Metric odometry from a rectified stereo pair: subscribe `<left>/matches` (the left camera's
    # sequential matches), `<left>/<right>/matches` (left:right), `<left>/camera_info` and
    # `<right>/camera_info` (the baseline in the right one's P) instead of `matches` and
    # `camera_info`; `scale` and `rectified` do not apply. Read-only: set it at start-up
    # (--ros-args -p / --params-file).
    stereo: false
    # stereo: the left camera's name (as the matcher's `cameras`). Read-only: set it at start-up
    # (--ros-args -p / --params-file).
    left: "cam0"
    # stereo: the right camera's name. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    right: "cam1"
    # stereo: fewer usable stereo matches at frame 0 than this: the step fails (pose kept).
    min_stereo_points: 15
    # stereo: stereo matches whose rows differ more are outliers; a median above it means the pair
    # is not rectified (the step fails).
    max_row_difference_px: 1.5
    # stereo: stereo matches with less disparity are too far for a metric depth and are not used.
    min_disparity_px: 1.0
    # Subscription history depth of `matches` (keep last N). Read-only: set it at start-up
    # (--ros-args -p / --params-file).
    qos_depth: 10
    # Subscription reliability (a reliable subscription does not receive from best-effort
    # publishers). One of: best_effort, reliable. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    qos_reliability: "reliable"
    # Seconds between /diagnostics messages. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    diagnostics_period: 1.0
    # Run as a lifecycle (managed) node: start unconfigured and wait for configure / activate on
    # ~/change_state (docs/lifecycle.md); false = configure and activate at start-up.
    # Read-only: set it at start-up (--ros-args -p / --params-file).
    managed: false
