"""GTSAM keys of the per-frame graph.

| letter | variable | type |
|---|---|---|
| c | base_T_camera, the camera pose in the robot base frame | Pose3 |
| q | joint angle j (rad), model order | double |
| o | encoder offset j (rad): true angle = reading + offset | double |
| f | focal length (px), only when the intrinsics are unknown | double |
| s | inward corner shift of the detector (px), one per image | double |
"""

from __future__ import annotations

import gtsam


def camera_key() -> int:
    return gtsam.symbol("c", 0)


def joint_key(j: int) -> int:
    return gtsam.symbol("q", j)


def offset_key(j: int) -> int:
    return gtsam.symbol("o", j)


def focal_key() -> int:
    return gtsam.symbol("f", 0)


def shift_key() -> int:
    return gtsam.symbol("s", 0)


def key_name(key: int) -> str:
    """Human-readable key for error messages, e.g. 'q3'."""
    return gtsam.DefaultKeyFormatter(key)
