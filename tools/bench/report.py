"""results.json, REPORT.md and the plots of a benchmark run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fidex.tools.bench.control import CORRECTIONS, MIDDLE_POSE_SIGMA_DEG
from fidex.tools.bench.run import StateResults

# The paper's real-arm numbers, for orientation only (a real SO-100, not this simulation).
PAPER = {
    "state_estimation": "joint L2 0.0855 rad (Dr. Robot 3.39); camera 5.3 mm, 0.21 deg; optimisation 42.7 ms "
                        "(Dr. Robot 4.93 s); mask IoU 0.85 with encoders, 0.84 without, 0.78 encoders only",
    "robustness": "with 4 of 5 link boards occluded and no encoders the optimisation can fall into a wrong minimum",
    "control": "end-effector control error 0.21 with delta refinement vs 0.37 commanding through the raw "
               "calibration (about -45 %)",
}
CONTROL_COLUMNS = ("mask_iou", "ee_trans_mm", "ee_rot_deg", "arm_joint_max_deg", "jaw_deg", "corrections", "frames")
TRACKING_COLUMNS = ("joint_median_deg", "joint_p90_deg", "ee_median_mm", "camera_base_covered_mm", "answered",
                    "within_3_sigma", "offset_error_after_deg", "offset_error_final_deg", "play_error_deg",
                    "update_ms_median", "update_ms_p99", "bump_reacquired_frames", "ok_with_camera_over_5mm")
GRASP_COLUMNS = ("success", "lifted", "grasps", "grasp_error_mm")
STATE_COLUMNS = ("mask_iou", "ee_trans_mm", "ee_rot_deg", "joint_l2_rad", "cam_trans_mm", "cam_rot_deg",
                 "ms_per_frame", "fail_rate", "frames")


def write_results(out: Path, results: dict, name: str = "results.json") -> Path:
    path = out / name
    path.write_text(json.dumps(results, indent=2))
    return path


def _cell(value, key: str) -> str:
    if value is None:
        return "–"
    if key in ("frames", "trials", "grasps", "lifted"):
        return str(value)
    if key == "corrections":
        return f"{value:.1f}"
    if key in ("fail_rate", "answered", "within_3_sigma", "success"):
        return f"{value:.1%}"
    if key == "bump_reacquired_frames":  # per recording; None: never
        return ", ".join("never" if v is None else str(v) for v in value)
    if key == "ok_with_camera_over_5mm":
        return str(value)
    return f"{value:.4f}" if abs(value) < 1 else f"{value:.2f}"


def _ms(value) -> str:
    return "–" if value is None else f"{value:.2f} ms"


def _table(rows: list[dict], columns) -> list[str]:
    lines = ["| " + " | ".join(("method",) + tuple(columns)) + " |", "|" + "---|" * (len(columns) + 1)]
    for row in rows:
        lines.append("| " + " | ".join([row["method"]] + [_cell(row.get(c), c) for c in columns]) + " |")
    return lines


def write_grasp_report(out: Path, grasp: dict, header: str) -> Path:
    """GRASP.md: the grasp table of `fidex bench --grasp N` (`grasp`: GraspTable.as_json())."""
    path = out / "GRASP.md"
    path.write_text("\n".join(["# fidex bench --grasp", "", header, "", *_grasp_section(grasp)]))
    return path


def _grasp_section(grasp: dict) -> list[str]:
    return ["## Grasping", "", *_table(grasp["rows"], GRASP_COLUMNS), "",
            f"Seeded placements of the puck in view and within reach; worlds passed over: {grasp['unreachable']} with "
            f"the puck out of the plan's reach, {grasp['unseen']} with the puck not located by the start image. "
            "Every method grasps the same placement from the same start with the same plan, through its own "
            "calibration: naive none, middle_pose LeRobot's manual one (simulated as in the control table), "
            "single_image the start image's offsets, ours the calibration sweep's offsets and play, ours_delta the "
            "same with delta refinement at the grasp pose. `success`: the puck 3 cm or more above where it stood "
            "after the lift and 2 s more; `grasp_error_mm`: median distance of the fingers' holding point from the "
            "puck's grasp frame just before the jaw closes. Plot: `grasp.png`.", "",
            "Paper, real SO-100: 9/10 with its single-image calibration, 4/10 with LeRobot's manual calibration.", ""]


def write_report(out: Path, results: dict, header: str) -> Path:
    lines = ["# fidex bench", "", header, "",
             "All numbers are medians over frames; `fail_rate` is the share of frames with no answer, an observable "
             "joint (Cramér–Rao bound under 1°) more than 5° off, or the camera more than 20 mm off.", "",
             "## State estimation", ""]
    lines += _table(results["state_estimation"], STATE_COLUMNS)
    efficiency = [f"{r['method']} {r['efficiency']:.2f}" for r in results["state_estimation"] if r.get("efficiency")]
    lines += ["", f"Efficiency against the bound (1.0 = the bound): {', '.join(efficiency)}.",
              f"Corner noise measured in this run: {results['corner_noise_px']:.3f} px "
              f"({results['recovered_corner_noise_px']:.3f} px on recovered markers).", "",
              f"Paper, real arm (orientation only): {PAPER['state_estimation']}.", "", "## Robustness", ""]
    conditions = sorted({r["condition"] for r in results["robustness"]}, key=[r["condition"] for r in
                                                                               results["robustness"]].index)
    for condition in conditions:
        rows = [r for r in results["robustness"] if r["condition"] == condition]
        lines += [f"### {condition}", ""] + _table(rows, ("mask_iou", "joint_l2_rad", "answered", "frames")) + [""]
    lines += [f"Paper: {PAPER['robustness']}.", "", "## Extrinsics", ""]
    lines += _table(results["extrinsics"], ("cam_trans_mm", "cam_rot_deg", "trials"))
    lines += ["", "Hand–eye rows: OpenCV calibrateHandEye (eye-to-hand) from 10 arm poses with the gripper board, "
              "the encoder readings as robot poses; ours: one image each, same worlds.", ""]
    if "control" in results:
        lines += ["## Control", ""] + _table(results["control"], CONTROL_COLUMNS)
        lines += ["", "True final pose against the target: end-effector error and the IoU of the robot's masks at "
                  "the two poses, the largest arm joint's error and the jaw's. naive_move sends the target through "
                  "the miscalibrated servos; middle_pose through LeRobot's manual calibration, simulated (each link "
                  f"held by eye within a {MIDDLE_POSE_SIGMA_DEG:g} deg sigma of the middle pose: assumed); "
                  "single_image through the offsets from one image; ours_no_delta through the calibration sweep's "
                  "offsets and play; the last two approach from below and hold the readings at their goal; "
                  "ours_delta then corrects by the estimated error "
                  f"(`corrections`: mean steps taken, at most {CORRECTIONS}).", "",
                  f"Paper, real arm (orientation only): {PAPER['control']}.", ""]
    if "latency" in results:
        latency = results["latency"]
        lines += ["## Latency", "", "| image to state published | state to a subscriber | encoder reading to the "
                  "estimator | encoder rate | frames |", "|---|---|---|---|---|",
                  f"| {_ms(latency['image_to_state_published_ms'])} (p90 {_ms(latency['image_to_state_published_p90_ms'])})"
                  f" | {_ms(latency['state_delivery_ms'])} | {_ms(latency['encoder_to_estimator_ms'])} "
                  f"(p90 {_ms(latency['encoder_to_estimator_p90_ms'])}) | "
                  f"{_cell(latency['encoder_rate_hz'], 'hz')} Hz | {latency['frames']} |", "",
                  "`fidex serve`'s and `fidex actuate`'s services on loopback Zenoh, one simulated arm (1280x720) "
                  "shared in process, a third session subscribing.", ""]
    if "tracking" in results:
        lines += _tracking_section(results["tracking"])
    if "grasp" in results:
        lines += _grasp_section(results["grasp"])
    lines += ["Plots: `error_vs_distance.png`, `error_vs_boards.png`" + (", `grasp.png`." if "grasp" in results else ".")]
    path = out / "REPORT.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _tracking_section(tracking: dict) -> list[str]:
    long_run = tracking["long_run"]
    return ["## Tracking", "", *_table(tracking["rows"], TRACKING_COLUMNS), "",
            f"{tracking['recordings']} simulated recording(s) at 30 Hz, {tracking['frames']} frames, each with the base "
            "board covered for a stretch, then the best-seen link board, then the camera bumped (1°, 5 mm). Joint "
            "errors (deg) over the observable joints (bound under 1°), end effector (mm) and the camera while the "
            "base board is covered (mm) are medians over frames; `answered` and `within_3_sigma` are shares of "
            "frames and of joint errors; offsets (after 300 frames and at the end) and play are the median "
            "|error| over the arm's joints (deg). per_frame and fixed_lag see each frame as it comes, as the "
            "daemon does (update ms per frame); batch solves the whole recording after `fidex smooth`'s causal "
            "pass (its solve's ms per frame). `bump_reacquired_frames`: frames after the bump until the camera is "
            "within 1 mm again, per recording.", "",
            f"Long run ({long_run['frames']} frames of projected corners, the fixed-lag update alone): median "
            f"{_ms(long_run['median_ms'])}, p99 {_ms(long_run['p99_ms'])}; first 1000 frames "
            f"{_ms(long_run['first_1000_median_ms'])}, last 1000 {_ms(long_run['last_1000_median_ms'])} "
            f"(CPU {_ms(long_run['first_1000_median_cpu_ms'])} and {_ms(long_run['last_1000_median_cpu_ms'])}).", ""]


def write_plots(out: Path, state: StateResults, names) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for key, label, bins, filename in (
            ("distance_m", "camera distance (m)", np.linspace(0.4, 0.85, 6), "error_vs_distance.png"),
            ("boards_seen", "boards detected", np.arange(0.5, 8.5, 1.0), "error_vs_boards.png")):
        figure, axis = plt.subplots(figsize=(6.4, 4.0))
        for name in names:
            x = np.array([getattr(r, key) for r in state.records])
            y = np.array([r.scores[name].joint_l2_rad for r in state.records])
            centres, medians = [], []
            for low, high in zip(bins[:-1], bins[1:]):
                chosen = (x >= low) & (x < high) & np.isfinite(y)
                if chosen.any():
                    centres.append((low + high) / 2)
                    medians.append(np.median(y[chosen]))
            axis.plot(centres, medians, marker="o", label=name)
        axis.set_xlabel(label)
        axis.set_ylabel("median joint L2 error (rad)")
        axis.set_yscale("log")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
        figure.tight_layout()
        path = out / filename
        figure.savefig(path, dpi=100)
        plt.close(figure)
        paths.append(path)
    return paths


def write_grasp_plot(out: Path, rows: list[dict]) -> Path:
    """grasp.png: each method's grasp success, and its median grasp-point error beside it."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = [row["method"] for row in rows]
    x = np.arange(len(methods))
    figure, success = plt.subplots(figsize=(6.4, 4.0))
    success.bar(x - 0.2, [100 * row["success"] for row in rows], width=0.4, color="tab:green", label="success (%)")
    success.set_ylabel("grasps lifted and held (%)")
    success.set_ylim(0, 130)  # room above the bars for the legend
    errors = [np.nan if row["grasp_error_mm"] is None else row["grasp_error_mm"] for row in rows]
    error = success.twinx()
    error.bar(x + 0.2, errors, width=0.4, color="tab:grey", label="grasp-point error (mm)")
    error.set_ylabel("median grasp-point error (mm)")
    error.set_ylim(0, 1.3 * max([e for e in errors if np.isfinite(e)], default=1.0))
    success.set_xticks(x, methods, rotation=20)
    success.set_title(f"{rows[0]['grasps'] if rows else 0} puck placements")
    figure.legend(loc="upper center", ncol=2, fontsize="small", bbox_to_anchor=(0.5, 0.88))
    figure.tight_layout()
    path = out / "grasp.png"
    figure.savefig(path, dpi=100)
    plt.close(figure)
    return path
