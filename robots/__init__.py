"""Robot descriptions as data: one folder per robot with its URDF and exoskeleton.toml."""
