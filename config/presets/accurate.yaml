# Preset: accuracy first: the largest variant (U128, 128-D descriptors) with the paper's
# accuracy protocol (4096 keypoints, NMS radius 2). Needs a GPU for camera rate; on a CPU
# expect about one frame per second or less at 480x640.
#   clidd-extractor --ros-args --params-file config/presets/accurate.yaml
/**:
  ros__parameters:
    variant: "U128"
    weights: ""
    device: "auto"
    backend: "auto"
    max_keypoints: 4096
    nms_radius: 2
    score_threshold: -.inf
    max_image_size: 0             # 0 = the input size
    descriptor_encoding: "float32"
    qos_depth: 1
    publish_debug_image: false
