# A four-camera rig (a front and a rear stereo pair): one extractor batching the cameras, one
# matcher for the two stereo pairs and each camera's consecutive frames (bags/rig_room has these topics: /cam0/image ... /cam3/image).
#   clidd-extractor --ros-args --params-file config/rig.yaml
#   clidd-matcher --ros-args --params-file config/rig.yaml
#   clidd-bag play bags/rig_room
# Only the rig's parameters are set here; everything else keeps the defaults of
# config/extractor.yaml and config/matcher.yaml.
clidd_extractor:
  ros__parameters:
    cameras: ["cam0", "cam1", "cam2", "cam3"]
    # the frames of one instant: rig_room's cameras are exposed 2 ms apart (0 .. 6 ms)
    sync_slop: 0.01
    # a camera whose frame has not come this long after the first one of its set is left out
    sync_timeout: 0.05
clidd_matcher:
  ros__parameters:
    mode: "rig"
    cameras: ["cam0", "cam1", "cam2", "cam3"]
    # the front pair and the rear pair (left:right)
    pairs: ["cam0:cam1", "cam2:cam3"]
    sequential: true
    slop: 0.01
