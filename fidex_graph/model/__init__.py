"""The robot before any image: its kinematics, its boards and the facts fidex knows about it.

The bottom layer. A `Robot` bundles the URDF's kinematic model (`RobotModel`, forward kinematics
and Jacobians in numpy), the exoskeleton spec (which fiducial board sits where on which link) and
robot.toml's facts; `load_robot` finds all three by name or folder. Objects that carry boards of
their own (object.toml: a shape, boards on its faces, a grasp) load with `load_objects`. Rigid
transforms and the link meshes live here too. Imports numpy, OpenCV's ArUco dictionaries, yourdfpy and trimesh, and no other
layer of fidex_graph.
"""

from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec, SpecError, load_spec
from fidex_graph.model.objects import ObjectSpec, UnknownObjectError, available_objects, load_object, load_objects
from fidex_graph.model.robot_facts import RobotFacts
from fidex_graph.model.robot_model import RobotModel, RobotModelError
from fidex_graph.model.robots import Robot, UnknownRobotError, available_robots, load_bare_robot, load_robot

__all__ = ["BoardSpec", "ExoskeletonSpec", "ObjectSpec", "Robot", "RobotFacts", "RobotModel", "RobotModelError",
           "SpecError", "UnknownObjectError", "UnknownRobotError", "available_objects", "available_robots",
           "load_bare_robot", "load_link_meshes", "load_object", "load_objects", "load_robot", "load_spec"]


def __getattr__(name: str):
    if name == "load_link_meshes":  # imported on use: an estimator needs no meshes
        from fidex_graph.model.meshes import load_link_meshes
        return load_link_meshes
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
