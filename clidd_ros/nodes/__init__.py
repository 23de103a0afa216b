"""ROS 2 nodes: thin rclpy glue over the ROS-free core."""
from ..runtime import configure_fastdds, configure_openmp

configure_openmp()  # before a node module imports torch (see clidd_ros.runtime)
configure_fastdds()  # before rclpy.init creates the participant (see clidd_ros.runtime)
