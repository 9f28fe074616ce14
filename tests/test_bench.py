"""`fidex bench`: its scores against hand-made truths, and a tiny run writing every output."""

import json
from pathlib import Path

import numpy as np
import pytest

from fidex.tools.bench.metrics import failed, mask_iou, score

pytestmark = pytest.mark.integration

STATE_KEYS = {"method", "mask_iou", "ee_trans_mm", "ee_rot_deg", "joint_l2_rad", "cam_trans_mm", "cam_rot_deg",
              "ms_per_frame", "fail_rate", "frames"}


def test_mask_iou():
    a = np.zeros((4, 4), bool)
    b = np.zeros((4, 4), bool)
    a[:2] = True
    b[1:3] = True
    assert mask_iou(a, b) == pytest.approx(4 / 12)
    assert mask_iou(a, a) == 1.0


def test_scores_of_a_perfect_and_an_off_estimate(so100):
    angles = np.array([0.3, -1.2, 1.4, 0.6, -0.4, 0.5])
    camera = np.eye(4)
    camera[:3, 3] = [0.4, -0.3, 0.5]
    mask = np.ones((3, 3), bool)
    perfect = score(so100, angles, camera, mask, angles, camera, mask, 1.0)
    assert perfect.joint_l2_rad == 0 and perfect.ee_trans_mm == 0 and perfect.cam_trans_mm == 0
    assert perfect.mask_iou == 1.0 and not failed(perfect, np.ones(6, bool))
    off = angles.copy()
    off[0] += np.radians(6)
    moved = camera.copy()
    moved[0, 3] += 0.01
    wrong = score(so100, angles, camera, mask, off, moved, mask, 1.0)
    assert wrong.cam_trans_mm == pytest.approx(10.0)
    assert wrong.joint_l2_rad == pytest.approx(np.radians(6))
    # Turning the pan by 6 deg moves the end effector along a circle of its distance to the pan axis.
    assert wrong.ee_trans_mm > 10
    assert failed(wrong, np.ones(6, bool)) and not failed(wrong, np.zeros(6, bool))
    nothing = score(so100, angles, camera, mask, None, None, None, 1.0)
    assert not nothing.answered and failed(nothing, np.zeros(6, bool))


def test_a_tiny_run_writes_every_output(so100, tmp_path: Path):
    from fidex.tools.bench.methods import Methods
    from fidex.tools.bench.report import write_plots, write_report, write_results
    from fidex.tools.bench.run import BenchSize, extrinsics, robustness, state_estimation, state_rows

    size = BenchSize(worlds=1, poses_per_world=3, robustness_frames=1, hand_eye_worlds=1)
    methods = Methods(so100)
    quiet = lambda *args: None  # noqa: E731
    state = state_estimation(so100, methods, 5, size, quiet)
    results = {"state_estimation": state_rows(state, methods.names),
               "robustness": robustness(so100, methods, 5, size, quiet),
               "extrinsics": extrinsics(so100, methods, 5, size, quiet),
               "corner_noise_px": state.corner_noise_px, "recovered_corner_noise_px": state.recovered_noise_px,
               "seed": 5}
    write_results(tmp_path, results)
    write_report(tmp_path, results, "tiny")
    write_plots(tmp_path, state, methods.names)
    loaded = json.loads((tmp_path / "results.json").read_text())
    rows = {row["method"]: row for row in loaded["state_estimation"]}
    assert set(rows) == {"ours_enc", "ours_noenc", "just_enc", "fidex_baseline", "crlb"}
    assert all(STATE_KEYS <= set(row) for row in rows.values())
    assert rows["ours_enc"]["frames"] == 3 and rows["ours_enc"]["mask_iou"] > 0.9
    assert {r["condition"] for r in loaded["robustness"]} >= {"1_boards_occluded", "3_boards_occluded",
                                                               "4_boards_occluded", "upside_down"}
    assert {r["method"] for r in loaded["extrinsics"]} == {"handeye_tsai", "handeye_park", "handeye_daniilidis",
                                                           "ours_single_image"}
    assert 0.05 < loaded["corner_noise_px"] < 1.0
    assert "## State estimation" in (tmp_path / "REPORT.md").read_text()
    assert (tmp_path / "error_vs_distance.png").stat().st_size > 1000
    assert (tmp_path / "error_vs_boards.png").stat().st_size > 1000


def test_latency_of_the_services_on_loopback(so100):
    from fidex.tools.bench.latency import ENCODER_RATE_HZ, latency

    measured = latency(so100, 0, 3, lambda *args: None)
    # Every frame stepped reached the outside subscriber, and at least one fused the actuator's readings.
    assert measured["frames"] == 3 and measured["frames_with_encoders"] >= 1
    # Latencies are measured after what they start from, and a p90 is at least the median; how small
    # they are is the bench's table, not a test.
    assert 0 < measured["image_to_state_published_ms"] <= measured["image_to_state_published_p90_ms"]
    assert 0 <= measured["encoder_to_estimator_ms"] <= measured["encoder_to_estimator_p90_ms"]
    # The readings flowed, and no faster than the actuator's schedule (a slow machine only lowers it).
    assert 0 < measured["encoder_rate_hz"] <= 1.1 * ENCODER_RATE_HZ


TRACKING_KEYS = {"joint_median_deg", "joint_p90_deg", "ee_median_mm", "camera_base_covered_mm", "answered",
                 "within_3_sigma", "update_ms_median", "frames"}


def test_the_tracking_table_in_results_and_report(so100, tmp_path: Path):
    """A short recording (the base board covered, then a link board, then the camera bumped) through
    every tracking row, written and read back as `fidex bench` does."""
    from fidex.tools.bench.report import write_report, write_results
    from fidex.tools.bench.tracking import METHODS, TrackingSize, tracking

    size = TrackingSize(recordings=1, seconds=1.5, long_run_frames=40)
    results = {"state_estimation": [], "robustness": [], "extrinsics": [], "corner_noise_px": 0.25,
               "recovered_corner_noise_px": 0.4, "tracking": tracking(so100, 0, size, lambda *args: None)}
    write_results(tmp_path, results)
    write_report(tmp_path, results, "tiny")
    loaded = json.loads((tmp_path / "results.json").read_text())["tracking"]
    rows = {row["method"]: row for row in loaded["rows"]}
    assert tuple(rows) == METHODS == ("per_frame", "fixed_lag", "batch")
    for row in rows.values():
        assert row["frames"] == loaded["frames"] > 40
        assert all(np.isfinite(row[key]) for key in TRACKING_KEYS), row
    # History carries the camera while the base board is covered; the batch answers every frame it was given.
    assert rows["fixed_lag"]["answered"] == 1.0 and rows["batch"]["answered"] == 1.0
    assert rows["fixed_lag"]["answered_base_covered"] == 1.0 and rows["batch"]["answered_base_covered"] == 1.0
    assert rows["batch"]["camera_base_covered_mm"] < 2.0 and rows["fixed_lag"]["camera_base_covered_mm"] < 2.0
    # The batch is one solve, so it has no per-frame p99; a causal method's p99 is at least its median.
    assert rows["batch"]["update_ms_p99"] is None
    assert 0 < rows["fixed_lag"]["update_ms_median"] <= rows["fixed_lag"]["update_ms_p99"]
    assert len(rows["batch"]["offset_errors_final_deg"]) == 1 and len(rows["batch"]["play_errors_deg"]) == 1
    long_run = loaded["long_run"]
    # Under 1000 frames the first and last thousand are the whole run: one median, and the p99 above it.
    assert long_run["frames"] == 40
    assert long_run["first_1000_median_ms"] == long_run["last_1000_median_ms"] == long_run["median_ms"]
    assert 0 < long_run["median_ms"] <= long_run["p99_ms"]
    assert long_run["first_1000_median_cpu_ms"] == long_run["median_cpu_ms"] <= long_run["p99_cpu_ms"]
    report = (tmp_path / "REPORT.md").read_text()
    assert "## Tracking" in report and "| batch |" in report and "Long run (40 frames" in report


def test_the_grasp_table_in_its_report_and_a_bad_count_refused(tmp_path: Path, capsys):
    from fidex.tools.bench.report import write_grasp_plot, write_grasp_report, write_report
    from fidex.tools.cli import main

    rows = [{"method": "naive", "grasps": 4, "success": 0.25, "lifted": 1, "grasp_error_mm": 41.5},
            {"method": "ours_delta", "grasps": 4, "success": 1.0, "lifted": 4, "grasp_error_mm": None}]
    grasp = {"rows": rows, "unreachable": 1, "unseen": 0, "trials": []}
    text = write_grasp_report(tmp_path, grasp, "header").read_text()
    assert "| naive | 25.0% | 1 | 4 | 41.50 |" in text and "| ours_delta | 100.0% | 4 | 4 | – |" in text
    assert "passed over: 1 with the puck out of the plan's reach, 0 with" in text
    report = write_report(tmp_path, {"state_estimation": [], "robustness": [], "extrinsics": [], "corner_noise_px": 0.25,
                                     "recovered_corner_noise_px": 0.4, "grasp": grasp}, "tiny").read_text()
    assert "## Grasping" in report and "| naive | 25.0% | 1 | 4 | 41.50 |" in report and "`grasp.png`" in report
    assert write_grasp_plot(tmp_path, rows).stat().st_size > 1000
    assert main(["bench", "--grasp", "0", "--out", str(tmp_path)]) == 2
    assert capsys.readouterr().err.strip() == "fidex bench: --grasp must be >= 1"
