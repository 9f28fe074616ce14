"""GTSAM keys of the estimation graphs: one image's, and a recording's.

| letter | variable | type | index |
|---|---|---|---|
| c | base_T_camera, the camera pose in the robot base frame | Pose3 | camera * CAMERA_STRIDE + camera segment (0 for one image) |
| q | joint angle j (rad), model order | double | frame * MAX_JOINTS + j |
| v | joint velocity j (rad/s), constant-velocity motion only | double | frame * MAX_JOINTS + j |
| o | encoder offset j (rad): true angle = reading + offset | double | segment * MAX_JOINTS + j |
| p | gear play j (rad): half the free travel between motor and link | double | segment * MAX_JOINTS + j |
| k | reading scale j (rad per reading unit), when a recording's units are unknown | double | j |
| f | focal length (px), only when the intrinsics are unknown | double | camera |
| s | inward corner shift of the detector (px) | double | camera * CAMERA_STRIDE + frame |
| b | base_T_object, an object's pose in the robot base frame | Pose3 | segment * MAX_OBJECTS + object |

One image is frame 0 and segment 0 throughout, so `q3` is joint 3 of that image; in a
recording `q1203` is frame 12's joint 3. A segment is a stretch of frames sharing one value
of a slowly changing variable (the camera, the offsets, the play). Several cameras seeing the
robot at once (fidex_graph.solve.estimator.estimate_views) each have their own pose, focal length
and corner shift, told apart by the camera's index in the caller's list; camera 0's keys are the
ones a one-camera graph has always used.
"""

from __future__ import annotations

import gtsam

MAX_JOINTS = 100  # joints per robot the frame-major indices leave room for
# Tangent dimension of each kind of variable; every kind not listed is a double.
DIMENSIONS = {"c": 6, "b": 6}
MAX_OBJECTS = 1000  # objects per scene the segment-major indices leave room for
# Segments (frames) per camera the camera-major indices leave room for; a symbol's index has 56
# bits, so this leaves room for some 70 000 cameras.
CAMERA_STRIDE = 10**12


def _indexed(letter: str, index: int, j: int) -> int:
    if not 0 <= j < MAX_JOINTS:
        raise ValueError(f"joint index {j} outside 0..{MAX_JOINTS - 1}")
    return gtsam.symbol(letter, index * MAX_JOINTS + j)


def _camera_major(letter: str, camera: int, index: int) -> int:
    if camera < 0 or not 0 <= index < CAMERA_STRIDE:
        raise ValueError(f"camera {camera} / index {index} outside 0.. and 0..{CAMERA_STRIDE - 1}")
    return gtsam.symbol(letter, camera * CAMERA_STRIDE + index)


def camera_key(segment: int = 0, camera: int = 0) -> int:
    """base_T_camera of camera `camera` (its index among the image's cameras) in static stretch `segment`."""
    return _camera_major("c", camera, segment)


def joint_key(j: int, frame: int = 0) -> int:
    return _indexed("q", frame, j)


def velocity_key(j: int, frame: int) -> int:
    return _indexed("v", frame, j)


def offset_key(j: int, segment: int = 0) -> int:
    return _indexed("o", segment, j)


def play_key(j: int, segment: int = 0) -> int:
    return _indexed("p", segment, j)


def scale_key(j: int) -> int:
    return _indexed("k", 0, j)


def focal_key(camera: int = 0) -> int:
    return gtsam.symbol("f", camera)


def shift_key(frame: int = 0, camera: int = 0) -> int:
    """The corner shift of camera `camera`'s image in frame `frame`: each image has its own."""
    return _camera_major("s", camera, frame)


def object_key(index: int, segment: int = 0) -> int:
    """Object `index` (its place in the caller's list of objects) in static stretch `segment`."""
    if not 0 <= index < MAX_OBJECTS:
        raise ValueError(f"object index {index} outside 0..{MAX_OBJECTS - 1}")
    return gtsam.symbol("b", segment * MAX_OBJECTS + index)


def dimension(key: int) -> int:
    """The tangent dimension of the variable behind `key`."""
    return DIMENSIONS.get(chr(gtsam.Symbol(key).chr()), 1)


def is_pose(key: int) -> bool:
    return dimension(key) == 6
