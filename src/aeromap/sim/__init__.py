"""Virtual rig: simulated sensors writing the real raw formats."""

MAX_DURATION_S = 7200.0  # a simulation holds its whole truth (1 kHz) in memory: about 1 GB per hour
MAX_SEED = 2 ** 32 - 1
