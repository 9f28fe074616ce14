"""bench_estimator's per-scene records and compare_runs: a run against itself, and against copies
with one known change each."""

import copy
import json

import numpy as np
import pytest

from scripts import bench_estimator, compare_runs


@pytest.fixture(scope="module")
def frames():
    records = []
    summary = bench_estimator.run(2, 4, lambda done, total: None, records.append)
    assert summary["scenes"] == 2 and [r["scene"] for r in records] == [0, 1]
    return records


def test_each_scene_records_its_corners_and_every_methods_estimate(frames):
    for record in frames:
        assert set(record["methods"]) == set(bench_estimator.METHODS)
        assert record["corners_px"] and all(np.shape(c) == (4, 2) for c in record["corners_px"].values())
        estimate = record["methods"]["corners_enc"]
        assert len(estimate["joints_rad"]) == 6 and np.shape(estimate["base_T_camera"]) == (4, 4)
    json.dumps(frames)  # what --frames writes


def test_a_run_compared_with_itself_differs_in_nothing(frames):
    comparison = compare_runs.compare(frames, frames)
    assert (comparison.only_a, comparison.only_b, comparison.corner_px) == (0, 0, 0.0)
    assert all((d.compared, d.status_changed, d.joint_rad, d.camera_mm) == (2, 0, 0.0, 0.0)
               for d in comparison.methods.values())


def test_known_changes_are_measured(frames):
    changed = copy.deepcopy(frames)
    marker = next(iter(changed[1]["corners_px"]))
    del changed[1]["corners_px"][marker]
    first = next(iter(changed[0]["corners_px"]))
    changed[0]["corners_px"][first][2][1] += 0.25
    changed[0]["methods"]["corners_noenc"]["joints_rad"][3] += 1e-4
    pose = np.array(changed[1]["methods"]["pose_priors_enc"]["base_T_camera"])
    pose[0, 3] += 0.002
    changed[1]["methods"]["pose_priors_enc"]["base_T_camera"] = pose.tolist()
    changed[1]["methods"]["corners_enc"]["status"] = "degraded" if frames[1]["methods"]["corners_enc"]["status"] \
        != "degraded" else "ok"
    comparison = compare_runs.compare(frames, changed)
    assert (comparison.only_a, comparison.only_b) == (1, 0)
    assert comparison.corner_px == pytest.approx(0.25)
    assert comparison.methods["corners_noenc"].joint_rad == pytest.approx(1e-4)
    assert comparison.methods["pose_priors_enc"].camera_mm == pytest.approx(2.0)
    assert comparison.methods["corners_enc"].status_changed == 1
    assert comparison.methods["corners_enc"].joint_rad == 0.0


def test_runs_of_other_scenes_are_refused(frames, tmp_path, capsys):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    a.write_text("".join(json.dumps(r) + "\n" for r in frames))
    b.write_text(json.dumps(frames[0]) + "\n")
    assert compare_runs.main([str(a), str(a)]) == 0
    assert "| corners_enc | 2 | 0 | 0.00e+00 |" in capsys.readouterr().out
    assert compare_runs.main([str(a), str(b)]) == 2
    assert "different scenes" in capsys.readouterr().err
