"""skidsync_ros: departure synchronisation of skid-steered robot fleets."""

__version__ = '0.1.0'
