"""Virtual rig: simulated sensors writing the real raw formats."""
