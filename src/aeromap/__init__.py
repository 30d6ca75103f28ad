"""aeromap: lidar mapping from a multicopter (record, localize, map)."""

__version__ = "0.1.0"
