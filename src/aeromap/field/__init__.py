"""In the field: recorders, the IMU command service, sensor emulators, live status."""
