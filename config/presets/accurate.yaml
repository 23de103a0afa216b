# Preset: accuracy first, with the paper's accuracy protocol (4096 keypoints, NMS radius 2).
# The variant is the one `variant: auto` puts first with no budget: the fastest variant that
# no slower one beats beyond the noise of the real pose pairs (the paired-bootstrap figures
# in clidd_ros/weights/manifest.json); a larger variant is not surely a more accurate one.
# On a CPU expect a few frames per second at 480x640; a GPU for camera rate.
#   clidd-extractor --ros-args --params-file config/presets/accurate.yaml
/**:
  ros__parameters:
    variant: "M64"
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
