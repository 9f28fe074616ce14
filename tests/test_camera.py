"""Lens distortion both ways, against OpenCV's forward model of where a lens puts a ray."""

import cv2
import numpy as np
import pytest

from fidex_graph.vision.camera import CameraIntrinsics

K = np.array([[900.0, 0, 641.3], [0, 903.0, 358.2], [0, 0, 1]])


@pytest.mark.parametrize("distortion", [[-0.12, 0.03, 0.001, -0.0005, 0.0], [0.08, -0.02, 0, 0, 0.004, 0.01, 0, 0]])
def test_distort_puts_ideal_pixels_where_the_lens_does(distortion):
    camera = CameraIntrinsics(K, np.array(distortion), 1280, 720)
    rng = np.random.default_rng(3)
    rays = np.column_stack([rng.uniform(-0.6, 0.6, 300), rng.uniform(-0.35, 0.35, 300), np.ones(300)])
    as_taken, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, camera.distortion)
    ideal = rays[:, :2] * [K[0, 0], K[1, 1]] + K[:2, 2]
    assert np.abs(camera.distort(ideal) - as_taken.reshape(-1, 2)).max() < 1e-9
    assert np.abs(camera.undistort(camera.distort(ideal)) - ideal).max() < 1e-3


def test_without_distortion_both_ways_are_the_identity():
    camera = CameraIntrinsics.pinhole(900.0, 1280, 720)
    pixels = np.array([[10.0, 20.0], [1200.5, 700.25]])
    assert np.array_equal(camera.distort(pixels), pixels) and np.array_equal(camera.undistort(pixels), pixels)
    assert camera.distort(np.zeros((0, 2))).shape == (0, 2)
