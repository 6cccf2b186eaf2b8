"""``python -m skidsync_ros.tools.experiment``: the ``experiment`` command."""

from skidsync_ros.tools.experiment.cli import console_main

if __name__ == '__main__':
    console_main()
