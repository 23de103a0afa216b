# Every parameter of the matcher node with its default.
#   clidd-matcher --ros-args --params-file config/matcher.yaml
# (installed: share/clidd_ros/config). `/**` applies to any node name / namespace.
/**:
  ros__parameters:
    # sequential: each frame against the previous one on `features`; pair: `features0` against
    # `features1`, approximately time-synchronised; rig: the sets of `<cam>/features` of the
    # cameras, matched as pairs and sequential say. One of: sequential, pair, rig. Read-only: set
    # it at start-up (--ros-args -p / --params-file).
    mode: "sequential"
    # Matching rule: auto (per variant, the settings measured for its shipped weights on real
    # pairs, from the weights manifest; dual_softmax with the values below for a variant without
    # them), dual_softmax (the paper's) or mnn (mutual nearest neighbours) with the values below.
    # One of: auto, dual_softmax, mnn.
    method: "auto"
    # Dual-softmax temperature t (scores are softmax(t S) twice).
    temperature: 20.0
    # dual_softmax: minimum match probability; mnn: minimum cosine similarity (0 disables).
    threshold: 0.01
    # mnn only: Lowe ratio test on descriptor distances; 0 disables.
    ratio: 0.0
    # torch threads for matching, set for the whole process at configure: matching is
    # memory-bound, and with the other core of a 2-core CPU busy one thread was about 1.5x faster
    # than two; 0 keeps torch's default. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    threads: 1
    # mode pair: largest stamp difference (s) of two frames paired; mode rig: of the frames of one
    # set.
    slop: 0.05
    # mode pair: frames kept per side while waiting for a partner; mode rig: sets kept open.
    # Read-only: set it at start-up (--ros-args -p / --params-file).
    sync_queue_size: 10
    # Publish `matches/debug_image` (side-by-side lines); subscribes to the image topic(s) only
    # when true (not in mode rig). Read-only: set it at start-up (--ros-args -p / --params-file).
    publish_debug_image: false
    # mode rig: the cameras; each subscribes `<name>/features`. Read-only: set it at start-up
    # (--ros-args -p / --params-file).
    cameras: ["cam0", "cam1"]
    # mode rig: camera pairs (CAMERA:CAMERA) matched within each set, published on
    # `<a>/<b>/matches`; [""] = none. Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    pairs: ["cam0:cam1"]
    # mode rig: also match each camera's frame with its previous one, published on
    # `<cam>/matches`. Read-only: set it at start-up (--ros-args -p / --params-file).
    sequential: false
    # mode rig: seconds a set waits for its missing cameras before it is matched without them (its
    # frames counted as unsynced). Read-only: set it at start-up (--ros-args -p / --params-file).
    sync_timeout: 0.05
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
    # ~/change_state (docs/lifecycle.md); false = configure and activate at start-up.
    # Read-only: set it at start-up (--ros-args -p / --params-file).
    managed: false
