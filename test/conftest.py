"""Shared pytest set-up: DDS discovery stays on this machine, figures render headless."""

import os

# Set before rclpy is imported anywhere: DDS must never send traffic off this machine.
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
os.environ.setdefault('MPLBACKEND', 'Agg')
