"""How far detected corners sit from the truth, once the detector's common inward shift is removed.

The benchmarks measure the corner noise this way and feed it to the Cramér-Rao bound.
"""

from __future__ import annotations

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.projection import project
from fidex_graph.model.transforms import transform_points


def debiased_corner_errors(observations: list[BoardObservation], camera_matrix: np.ndarray,
                           camera_T_links: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Detected minus true corners (N, 2, px) after removing the frame's one inward shift, and
    whether each corner belongs to a marker found by board recovery (N,).

    `camera_T_links` holds the true link poses in the camera frame (m).
    """
    if not observations:
        return np.zeros((0, 2)), np.zeros(0, bool)
    true = np.concatenate([project(camera_matrix, transform_points(camera_T_links[o.board.link] @ o.board.link_T_board,
                                                                   o.board_p.reshape(-1, 3)))
                           for o in observations]).reshape(-1, 4, 2)
    detected = np.concatenate([o.pixels for o in observations])
    inward = true.mean(axis=1, keepdims=True) - true
    inward /= np.linalg.norm(inward, axis=2, keepdims=True)
    error = detected - true
    shift = np.sum(error * inward) / inward[..., 0].size
    recovered = np.repeat(np.concatenate([o.recovered for o in observations]), 4)
    return (error - shift * inward).reshape(-1, 2), recovered


def pooled_noise(errors: list[np.ndarray], recovered: list[np.ndarray]) -> tuple[float, float]:
    """RMS per coordinate (px) of refined and of recovered markers' corners over many frames."""
    errors, recovered = np.concatenate(errors), np.concatenate(recovered)
    refined_px = float(np.sqrt(np.mean(errors[~recovered] ** 2)))
    recovered_px = float(np.sqrt(np.mean(errors[recovered] ** 2))) if recovered.any() else refined_px
    return refined_px, recovered_px
