# Every parameter of the matcher node with its default.
#   clidd-matcher --ros-args --params-file config/matcher.yaml
# (installed: share/clidd_ros/config). `/**` applies to any node name / namespace.
/**:
  ros__parameters:
    # sequential: each frame against the previous one on `features`; pair: `features0` against
    # `features1`, approximately time-synchronised. One of: sequential, pair. Read-only: set it at
    # start-up (--ros-args -p / --params-file).
    mode: "sequential"
    # Matching rule: dual_softmax (the paper's) or mnn (mutual nearest neighbours). One of:
    # dual_softmax, mnn.
    method: "dual_softmax"
    # Dual-softmax temperature t (scores are softmax(t S) twice).
    temperature: 20.0
    # dual_softmax: minimum match probability; mnn: minimum cosine similarity (0 disables).
    threshold: 0.01
    # mnn only: Lowe ratio test on descriptor distances; 0 disables.
    ratio: 0.0
    # mode pair: largest stamp difference (s) of two frames paired.
    slop: 0.05
    # mode pair: frames kept per side while waiting for a partner. Read-only: set it at start-up
    # (--ros-args -p / --params-file).
    sync_queue_size: 10
    # Publish `matches/debug_image` (side-by-side lines); subscribes to the image topic(s) only
    # when true. Read-only: set it at start-up (--ros-args -p / --params-file).
    publish_debug_image: false
    # Subscription history depth (keep last N). The default 1 with best_effort is ROS's
    # sensor-data QoS. Read-only: set it at start-up (--ros-args -p / --params-file).
    qos_depth: 1
    # Subscription reliability (a reliable subscription does not receive from best-effort
    # publishers). One of: best_effort, reliable. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    qos_reliability: "best_effort"
    # Seconds between /diagnostics messages. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    diagnostics_period: 1.0
    # Run as a lifecycle (managed) node: start unconfigured and wait for configure / activate on
    # ~/change_state (README, Managed nodes); false = configure and activate at start-up.
    # Read-only: set it at start-up (--ros-args -p / --params-file).
    managed: false
