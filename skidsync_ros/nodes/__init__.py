"""ROS 2 nodes of skidsync_ros: message conversion, parameters, timers and services only."""
