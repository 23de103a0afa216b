"""ROS 2 nodes: thin rclpy glue over the ROS-free core."""
