"""aeromap: lidar mapping from a multicopter (record, localize, map)."""

import os

__version__ = "0.1.0"

#: How aeromap names itself in the files it writes (LAS generating software, Parquet producer).
SOFTWARE = f"aeromap {__version__}"

# numba's parallel kernels run on OpenMP threads that by default spin after every loop waiting
# for the next one: between aeromap's many short kernels, and beside LAZ compression on the
# same cores, that spinning took a third of a cloud's CPU time. Sleeping threads cost a few
# microseconds per kernel instead. (Read when the OpenMP runtime loads; a value already set wins.)
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
