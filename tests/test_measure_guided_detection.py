"""scripts/measure_guided_detection.py: its visibility test, its perturbed predictions, and a short run
on real MuJoCo renders."""

import numpy as np

from fidex_graph.model.transforms import invert, rotation_angle
from scripts import measure_guided_detection as tool


def test_seen_fraction_counts_the_pixels_inside_the_quad_that_show_the_board():
    seen = np.full((40, 60), -1, np.int32)
    seen[:, :30] = 2  # board 2 on the left half, something else on the right
    quad = np.array([[20.0, 10.0], [39.0, 10.0], [39.0, 29.0], [20.0, 29.0]])  # columns 20..39
    assert tool._seen_fraction(seen, quad, 2) == 0.5
    assert tool._seen_fraction(seen, quad - (15.0, 0.0), 2) == 1.0
    assert tool._seen_fraction(seen, quad, 1) == 0.0


def test_predictions_are_off_by_the_setting():
    frame = tool.Frame(None, {}, set(), {}, {}, {}, np.zeros(6), np.eye(4), None)
    perturbation = tool.Perturbation(joint_sigma_deg=0.5, camera_mm=2.0, camera_deg=0.1)
    joint_errors = []
    for seed in range(200):
        angles, base_T_camera = tool.predicted_state(frame, perturbation, np.random.default_rng(seed))
        moved = invert(frame.base_T_camera) @ base_T_camera
        assert abs(np.linalg.norm(moved[:3, 3]) * 1e3 - 2.0) < 1e-9
        assert abs(np.degrees(rotation_angle(moved[:3, :3])) - 0.1) < 1e-9
        joint_errors.extend(np.degrees(angles))
    assert 0.45 < np.std(joint_errors) < 0.55


def test_a_short_run_prints_every_prediction_with_no_false_id(capsys):
    tool.main(["--scenes", "2", "--hanging", "1", "--repeats", "1", "--no-ablation"])
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.split(" | ")[0][2:] in tool.SETTINGS]
    assert [row.split(" | ")[0][2:] for row in rows] == list(tool.SETTINGS)
    for row in rows:
        cells = row.split(" | ")
        visible, first, guided = int(cells[1]), float(cells[2].rstrip(" %")), float(cells[3].rstrip(" %"))
        assert visible > 50 and first <= guided
        assert cells[5] == "0 / 0"  # false ids, first pass / guided
