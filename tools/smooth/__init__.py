"""`fidex smooth`: recordings in, every frame's state and the calibration out (docs/smooth.md)."""

PER_EPISODE_RRD = "rerun.rrd"  # `fidex smooth --rerun` bare: a recording file in each episode's folder
