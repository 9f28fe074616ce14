"""`fidex smooth`: recordings in, every frame's state and the calibration out (docs/smooth.md)."""
