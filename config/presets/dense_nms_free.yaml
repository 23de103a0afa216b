# Preset: the paper's dense setting (its last table): NMS off, up to 10000 keypoints; the most
# discriminative matching, at the price of clustered keypoints in textured areas (prefer NMS
# for 3-D reconstruction). Feature messages are large: int8 descriptors keep them 4x smaller.
#   clidd-extractor --ros-args --params-file config/presets/dense_nms_free.yaml
/**:
  ros__parameters:
    variant: "M64"
    weights: ""
    device: "auto"
    backend: "auto"
    max_keypoints: 10000
    nms_radius: 0                 # 0 = no non-maximum suppression
    score_threshold: -.inf
    max_image_size: 0             # 0 = the input size
    descriptor_encoding: "int8"
    qos_depth: 1
    publish_debug_image: false
