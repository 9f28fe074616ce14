"""The `fidex estimate` JSON object: a contract other programs read (docs/estimate-json.md).

Only add keys; never rename or drop one. Units: radians, metres, pixels, milliseconds.
"""

from __future__ import annotations

import numpy as np

from fidex_graph.solve.pipeline import FrameResult

SCHEMA = "fidex.estimate/1"


def _matrix(m: np.ndarray | None):
    return None if m is None else np.asarray(m, float).tolist()


def frame_json(image: str, robot: str, result: FrameResult) -> dict:
    estimate = result.estimate
    out = {
        "schema": SCHEMA,
        "image": image,
        "robot": robot,
        "status": estimate.status,
        "reason": "; ".join(estimate.reasons),
        "reasons": list(estimate.reasons),
        "joints": estimate.joints,
        "joint_sigmas": estimate.joint_sigmas,
        "unobserved_joints": estimate.unobserved_joints,
        "base_T_camera": _matrix(estimate.base_T_camera),
        "camera_sigmas": None,
        "camera_matrix": _matrix(estimate.camera_matrix),
        "boards": estimate.boards,
        "markers_detected": result.markers_detected,
        "rejected_markers": estimate.rejected_markers,
        "corner_shift_px": estimate.corner_shift_px,
        "residual_rms_px": estimate.residual_rms_px,
        "iterations": estimate.iterations,
        "detect_ms": round(result.detect_ms, 3),
        "solve_ms": round(estimate.solve_ms, 3),
        "estimate_ms": round(estimate.estimate_ms, 3),
        "total_ms": round(result.total_ms, 3),
    }
    if estimate.camera_covariance is not None:
        sigmas = np.sqrt(np.clip(np.diag(estimate.camera_covariance), 0, None))
        out["camera_sigmas"] = {"rotation_rad": sigmas[:3].tolist(), "translation_m": sigmas[3:].tolist()}
    if estimate.focal_sigma_px is not None:
        out["focal_sigma_px"] = estimate.focal_sigma_px
    if estimate.offsets is not None:
        out["offsets"] = estimate.offsets
        out["offset_sigmas"] = estimate.offset_sigmas
    if estimate.cameras:
        out["cameras"] = {name: _camera_json(camera) for name, camera in estimate.cameras.items()}
    if estimate.objects:
        out["objects"] = {name: _object_json(located) for name, located in sorted(estimate.objects.items())}
    if estimate.smoothed:
        out.update(smoothed=True, predicted=estimate.predicted, lag_s=estimate.lag_s, guided_markers=result.guided_markers)
        if estimate.play is not None:
            out["play"] = estimate.play
            out["play_sigmas"] = estimate.play_sigmas
    return out


def _camera_json(camera) -> dict:
    rotation, translation = camera.sigmas
    out = {"base_T_camera": _matrix(camera.base_T_camera),
           "camera_sigmas": {"rotation_rad": rotation.tolist(), "translation_m": translation.tolist()},
           "camera_matrix": _matrix(camera.camera_matrix), "boards": list(camera.boards),
           "corner_shift_px": camera.corner_shift_px, "rejected_markers": list(camera.rejected_markers)}
    if camera.focal_sigma_px is not None:
        out["focal_sigma_px"] = camera.focal_sigma_px
    return out


def _object_json(located) -> dict:
    rotation, translation = located.sigmas
    out = {"base_T_object": _matrix(located.base_T_object),
           "sigmas": {"rotation_rad": rotation.tolist(), "translation_m": translation.tolist()},
           "markers": located.markers, "boards": list(located.boards)}
    if located.rejected_markers:
        out["rejected_markers"] = list(located.rejected_markers)
    if located.reasons:
        out["reasons"] = list(located.reasons)
    return out
