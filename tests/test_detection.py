"""The tuned marker detector against the exact corners of rendered scenes.

The thresholds sit a little under what scripts/measure_detector.py measured (docs/detector.md):
on these six scenes the tuned detector finds 80 % of the projected markers, OpenCV's
defaults 58 %.
"""

import cv2
import numpy as np
import pytest

from fidex_graph.synthetic import scenes as synthetic
from fidex_graph.vision.detection import detect_markers, make_detector
from scripts.measure_detector import UpscaledDetector

SEEDS = range(6)


@pytest.fixture(scope="module")
def scenes(so100):
    """(image, projected corners) per seed, default render settings."""
    out = []
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        scene = synthetic.sample_scene(so100, rng)
        out.append((synthetic.render_scene(so100, scene, rng), synthetic.project_corners(so100, scene)))
    return out


def by_id(detections):
    return {d.marker_id: d.corners for d in detections}


def test_default_detector_finds_most_markers_at_their_true_corners(so100, scenes):
    detector = make_detector(so100.spec)
    found, projected, errors, debiased = 0, 0, [], []
    for image, truth in scenes:
        detections = detect_markers(detector, image)
        ids = [d.marker_id for d in detections]
        assert len(ids) == len(set(ids))
        assert set(ids) <= set(truth)
        found, projected = found + len(ids), projected + len(truth)
        offsets = np.array([d.corners - truth[d.marker_id] for d in detections])
        towards = np.array([truth[i].mean(axis=0) - truth[i] for i in ids])
        inward = towards / np.linalg.norm(towards, axis=2, keepdims=True)
        shift = np.sum(offsets * inward, axis=2).mean()
        errors.append(np.linalg.norm(offsets, axis=2).ravel())
        debiased.append(np.linalg.norm(offsets - shift * inward, axis=2).ravel())
    assert found >= 0.75 * projected
    assert np.median(np.concatenate(errors)) < 1.0
    # What the estimator sees once it has taken out one inward shift per image.
    assert np.median(np.concatenate(debiased)) < 0.35


def test_board_recovery_only_adds_markers(so100, scenes):
    image, truth = scenes[0]
    plain = by_id(detect_markers(make_detector(so100.spec, recover=False), image))
    recovered = by_id(detect_markers(make_detector(so100.spec), image))
    assert set(plain) < set(recovered) <= set(truth)
    for marker_id, corners in plain.items():
        np.testing.assert_array_equal(recovered[marker_id], corners)
    # The flag names exactly the markers the first pass missed.
    flagged = {d.marker_id for d in detect_markers(make_detector(so100.spec), image) if d.recovered}
    assert flagged == set(recovered) - set(plain)


def test_upscaled_detection_reports_input_image_pixels(so100, scenes):
    """The measurement tool's upscaled path maps corners back with OpenCV's half-pixel convention."""
    image, _ = scenes[0]
    plain = by_id(detect_markers(make_detector(so100.spec), image))
    upscaled = by_id(detect_markers(UpscaledDetector(make_detector(so100.spec), 2.0), image))
    common = set(plain) & set(upscaled)
    assert len(common) >= 0.8 * len(plain)
    differences = np.concatenate([upscaled[i] - plain[i] for i in common])
    assert np.median(np.linalg.norm(differences, axis=1)) < 0.5
    # Inward shifts cancel over a marker's four corners; halving without the half-pixel offsets
    # would leave (+0.25, +0.25) px here.
    assert np.linalg.norm(differences.mean(axis=0)) < 0.1


def test_an_image_without_markers_gives_nothing(so100):
    rng = np.random.default_rng(0)
    everything = tuple(board.name for board in so100.spec.boards)
    scene = synthetic.sample_scene(so100, rng, hidden_boards=everything)
    assert detect_markers(make_detector(so100.spec), synthetic.render_scene(so100, scene, rng)) == []


def test_grey_and_bgr_images_give_the_same_markers(so100, scenes):
    image, _ = scenes[1]
    detector = make_detector(so100.spec)
    from_bgr = by_id(detect_markers(detector, image))
    from_grey = by_id(detect_markers(detector, cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)))
    assert from_bgr and from_bgr.keys() == from_grey.keys()
    for marker_id, corners in from_bgr.items():
        np.testing.assert_array_equal(from_grey[marker_id], corners)


def test_unknown_settings_are_refused(so100):
    with pytest.raises(ValueError, match="refinement"):
        make_detector(so100.spec, "sharpest")
    with pytest.raises(ValueError, match="adaptiveThreshWindow"):
        make_detector(so100.spec, parameters={"adaptiveThreshWindow": 5})
