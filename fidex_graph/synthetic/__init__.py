"""Worlds with a known truth, for tests, benchmarks and measurements: nothing here estimates.

`scenes` samples a robot state and a camera that sees it and renders the image of its boards
(`sample_scene`, `render_scene`, `project_corners` for the exact corners); `trajectories` joins
random working poses by minimum-jerk moves; `recording` turns a trajectory into a corner-level
recording with noise and gear play; `charuco` renders ChArUco views through a lens for camera
calibration. Imports the model and vision layers (and OpenCV to draw), never graph or solve, so
what it produces cannot lean on the estimator it is used to test.
"""

from fidex_graph.synthetic.charuco import render_board_view, sample_board_pose
from fidex_graph.synthetic.recording import CornerRecording, corner_recording
from fidex_graph.synthetic.scenes import Scene, SceneError, project_corners, render_scene, sample_scene, simulated_encoders
from fidex_graph.synthetic.trajectories import Trajectory, waypoint_trajectory

__all__ = ["CornerRecording", "Scene", "SceneError", "Trajectory", "corner_recording", "project_corners",
           "render_board_view", "render_scene", "sample_board_pose", "sample_scene", "simulated_encoders",
           "waypoint_trajectory"]
