# Preset: the fastest useful extractor for a small CPU / embedded board at camera rate.
#   clidd-extractor --ros-args --params-file config/presets/embedded_fast.yaml
# variant "auto" times the variants on the first image, or at start-up with
# -p "warmup_size:=[WIDTH, HEIGHT]" (<= 10 s, cached per device and image
# size in ~/.cache/clidd_ros/variant_timings.json) and keeps the most accurate one whose p90
# latency meets 1000 / target_fps ms; when none does it takes the fastest and says so in the
# log and diagnostics. Network input capped at 640 px (longer side) and 512 keypoints to stay light.
/**:
  ros__parameters:
    variant: "auto"
    target_fps: 30.0
    latency_budget_ms: 0.0        # 0 = use target_fps
    weights: ""
    device: "auto"
    backend: "auto"
    max_keypoints: 512
    nms_radius: 2
    score_threshold: -.inf
    max_image_size: 640
    descriptor_encoding: "int8"   # 4x smaller messages
    qos_depth: 1
    publish_debug_image: false
