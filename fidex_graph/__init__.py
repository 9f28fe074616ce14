"""fidex_graph: robot state from one image of a robot wearing a fiducial exoskeleton.

Data flows one way through this package:
image -> detection -> measurements -> graph -> estimate.
Nothing here talks to a network or a serial port.
"""
