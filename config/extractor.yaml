# Every parameter of the extractor node with its default.
#   clidd-extractor --ros-args --params-file config/extractor.yaml
# (installed: share/clidd_ros/config). `/**` applies to any node name / namespace.
/**:
  ros__parameters:
    # Input: `image` (raw sensor_msgs/Image) or `image/compressed`. One of: raw, compressed.
    # Read-only: set it at start-up (--ros-args -p / --params-file).
    transport: "raw"
    # CLIDD variant; changing it loads the new network aside and swaps it in (descriptor dimension
    # 48, 64 or 128). auto = the most accurate variant whose p90 latency meets the budget, timed
    # at the first image's size (see variant_selected). One of: A48, N64, T64, S64, M64, L64,
    # G128, E128, U128, auto.
    variant: "A48"
    # For variant auto: the frame rate to sustain, i.e. a p90 latency budget of 1000 / target_fps
    # ms; 0 = unset (auto needs this or latency_budget_ms).
    target_fps: 0.0
    # For variant auto: the p90 latency budget in ms; wins over target_fps when > 0; 0 = unset.
    latency_budget_ms: 0.0
    # Reported by the node (setting it is refused): the variant auto chose; empty while auto has
    # not chosen yet, or when variant is not auto.
    variant_selected: ""
    # Weights: empty = the shipped weights of the variant (sha256-checked), 'random' = random init
    # (tests only), or a path to a .pt/.pth state dict.
    weights: ""
    # auto (CUDA if present, else CPU, logged), cpu, cuda or cuda:N.
    device: "auto"
    # One of: auto, torch, triton (fused description kernel, needs CUDA; auto picks it there),
    # or a CPU engine: onnxruntime, openvino (pip install .[engines]; graphs cached in
    # ~/.cache/clidd_ros/engines). On the CPU auto times torch and the installed engines on the
    # first frame of each size and input kind and keeps the fastest (logged, /diagnostics
    # backend_auto; $CLIDD_CPU_BACKEND pins it).
    backend: "auto"
    # Most keypoints per image (top scores after NMS).
    max_keypoints: 1024
    # Non-maximum suppression radius in network pixels.
    nms_radius: 2
    # Minimum detection logit; -.inf keeps the max_keypoints best whatever their score.
    score_threshold: -.inf
    # Longer side the network runs at (input resized down); 0 = the input size.
    max_image_size: 0
    # Refine keypoints by a soft-argmax over the NMS window (sub-pixel positions, what the
    # shipped weights are measured with; off gives the authors' integer-pixel keypoints).
    subpixel: true
    # Descriptors on `features`: float32, or int8 (round(127 v), 4x smaller). One of: float32,
    # int8.
    descriptor_encoding: "float32"
    # Always publish `features/debug_image`; when false it is published only while someone
    # subscribes to it.
    publish_debug_image: false
    # Camera rig: the camera names; each subscribes `<name>/image` (or `<name>/image/compressed`)
    # and publishes `<name>/features`, and the frames of one instant go through the network as one
    # batch. [""] = one camera on `image` / `features`. Read-only: set it at start-up (--ros-args
    # -p / --params-file).
    cameras: [""]
    # Camera rig: largest stamp difference (s) of the frames of one set. Read-only: set it at
    # start-up (--ros-args -p / --params-file).
    sync_slop: 0.01
    # Camera rig: seconds a set waits for its missing cameras before it is processed without them
    # (its frames counted as unsynced). Read-only: set it at start-up (--ros-args -p /
    # --params-file).
    sync_timeout: 0.05
    # [width, height] of the camera's images: at start-up the node makes variant auto's and
    # backend auto's choices and a first extraction at this size, and subscribes only then
    # (logged: ready), so no frame of a replay or camera is lost to them. [0, 0] = on the first
    # image: subscribed at once, but that image takes seconds on a new machine and frames
    # meanwhile are dropped. Read-only: set it at start-up (--ros-args -p / --params-file).
    warmup_size: [0, 0]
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
