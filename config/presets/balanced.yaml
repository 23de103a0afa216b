# Preset: the paper's runtime protocol (1024 keypoints, NMS radius 2) at 15 Hz.
#   clidd-extractor --ros-args --params-file config/presets/balanced.yaml
# variant "auto" picks the most accurate variant whose p90 latency on this device and image
# size meets 1000 / target_fps ms (timed on the first image, <= 10 s, then cached).
/**:
  ros__parameters:
    variant: "auto"
    target_fps: 15.0
    latency_budget_ms: 0.0        # 0 = use target_fps
    weights: ""
    device: "auto"
    backend: "auto"
    max_keypoints: 1024
    nms_radius: 2
    score_threshold: -.inf
    max_image_size: 0             # 0 = the input size
    descriptor_encoding: "float32"
    qos_depth: 1
    publish_debug_image: false
