"""The bag jobs of `clidd-bag` that need no ROS graph: process a bag (:mod:`.process`), record
images or a video into one (:mod:`.record`), describe one (:mod:`.info`) and render the
fixture bags (:mod:`.fixtures`). Never imports rclpy: playing and recording live topics is
:mod:`clidd_ros.rosio.bags`."""
