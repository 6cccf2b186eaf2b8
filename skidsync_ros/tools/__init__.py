"""Command-line tools of skidsync_ros (offline phase, experiment)."""
