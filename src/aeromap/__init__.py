"""aeromap: lidar mapping from a multicopter (record, localize, map)."""

__version__ = "0.1.0"

#: How aeromap names itself in the files it writes (LAS generating software, Parquet producer).
SOFTWARE = f"aeromap {__version__}"
