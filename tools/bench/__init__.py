"""`fidex bench`: every method on the same simulated frames, in one run."""
