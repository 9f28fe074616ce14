"""`fidex smooth`: recordings in, every frame's state and the calibration out (docs/smooth.md)."""

PER_EPISODE = "per-episode"  # what a bare `fidex smooth --rerun` stands for: EPISODE_RRD in each episode's folder
EPISODE_RRD = "rerun.rrd"
