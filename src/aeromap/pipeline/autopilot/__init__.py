"""Autopilot flight logs (PX4 ULog, ArduPilot DataFlash) as a source of flight folders.

:mod:`.log` holds the one in-memory form both readers fill (:class:`AutopilotLog`, on the
autopilot's boot clock); :mod:`.ulog` and :mod:`.dataflash` read it with pyulog and
pymavlink's DFReader; :mod:`.events` finds the autopilot's resets and a crash at the end;
:mod:`.flight` writes the flight folder; :mod:`.inspect` summarizes a log for ``aeromap inspect``.
"""
