"""From an image to board observations: the camera, marker detection and each board's PnP poses.

The first arrow of the data flow (image → detections → board observations): OpenCV finds the
exoskeleton's ArUco markers (`detect_markers`, or `guided_detect` where a predicted state says
markers should be), `group_by_board` turns them into one `BoardObservation` per board with its pose
hypotheses, and `CameraIntrinsics` holds the pinhole camera they are seen through. Also here: which
boards a camera can see from a state, a first focal length from the boards alone, and camera
calibration from ChArUco views (`fidex intrinsics`). Imports numpy, OpenCV and the model layer only.
"""

from fidex_graph.vision.board_observation import BoardObservation, PoseHypothesis, board_pose_hypotheses, group_by_board
from fidex_graph.vision.camera import CameraError, CameraIntrinsics, load_camera_yaml, save_camera_yaml
from fidex_graph.vision.detection import MarkerDetection, MarkerDetector, detect_markers, make_detector
from fidex_graph.vision.focal import focal_from_boards
from fidex_graph.vision.guided_detection import GuidedSettings, expected_markers, guided_detect
from fidex_graph.vision.images import ImageError, read_image
from fidex_graph.vision.intrinsics import CalibrationError, calibrate

__all__ = ["BoardObservation", "CalibrationError", "CameraError", "CameraIntrinsics", "GuidedSettings", "ImageError",
           "MarkerDetection", "MarkerDetector", "PoseHypothesis", "board_pose_hypotheses", "calibrate", "detect_markers",
           "expected_markers", "focal_from_boards", "group_by_board", "guided_detect", "load_camera_yaml", "make_detector",
           "read_image", "save_camera_yaml"]
