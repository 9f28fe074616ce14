"""`fidex demo`: its child processes, targets, run and pictures."""
