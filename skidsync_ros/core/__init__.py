"""
Pure algorithms of skidsync_ros.

Nothing in this subpackage imports rclpy: the model, the tube synthesis, the forbidden
windows, the scheduler, the simulation physics and the control law are all tested without
ROS. The ROS glue lives in ``skidsync_ros.nodes``.
"""
