"""The rclpy side of the tools: a bag played onto and recorded from live topics
(:mod:`.bags`) and the demo's run of the nodes (:mod:`.demo`). Above :mod:`clidd_ros.bagtools`
and the core; the command lines in :mod:`clidd_ros.tools` call it."""
from ..runtime import configure_fastdds

configure_fastdds()  # before rclpy.init creates the participant (see clidd_ros.runtime)
