"""A simulated SO-100 in MuJoCo with the real arm's faults: the simulated robot backend.

`SimWorld` is the arm, its scene and its camera; `sample_world` makes a seeded one like the
synthetic scenes; `camera_ring` places more cameras around it. See docs/simulation.md.
"""

from fidex.service.sim.faults import ArmFaults, ServoModel
from fidex.service.sim.placement import PlacementError
from fidex.service.sim.style import SceneStyle
from fidex.service.sim.world import SimWorld, SimWorldError, camera_ring, sample_world, sample_world_at_scale

__all__ = ["ArmFaults", "PlacementError", "SceneStyle", "ServoModel", "SimWorld", "SimWorldError", "camera_ring",
           "sample_world",
           "sample_world_at_scale"]
