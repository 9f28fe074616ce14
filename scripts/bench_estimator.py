"""Benchmark of the per-frame estimator on rendered scenes: accuracy, honesty, speed.

    python -m scripts.bench_estimator [--scenes N] [--seed S] [--out results.json] [--frames frames.jsonl]
                                          [--robot NAME]

Every method runs on the same detections of the same rendered images (1280x720, f = 900 px,
camera 0.45-0.8 m away looking down 30-65 deg). Joint errors are taken over the joints the
detected corners make observable: those whose Cramér-Rao bound at the true state, for the
corner noise measured in the same run, is under OBSERVABLE_BOUND_DEG (so a 5 deg error is
at least a 5-sigma event for any method). Prints markdown tables; docs/estimator.md keeps a
run's numbers. --frames writes every scene's detections and estimates, one JSON object a line,
for `python -m scripts.compare_runs` to set two runs side by side (docs/install.md compares
OpenCV 4.x with 5.x that way).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fidex_graph.vision.board_observation import group_by_board
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.vision.corner_noise import debiased_corner_errors, pooled_noise
from fidex_graph.graph.crlb import corner_crlb, efficiency
from fidex_graph.vision.detection import detect_markers, make_detector
from fidex_graph.solve.estimator import FAILED, estimate_frame
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.solve.report import frame_json
from fidex_graph.model.robots import load_robot
from fidex_graph.synthetic.scenes import render_scene, sample_scene, simulated_encoders
from fidex_graph.model.transforms import invert, rotation_angle

OBSERVABLE_BOUND_DEG = 1.0
WRONG_BRANCH_DEG = 5.0

METHODS = {  # EstimatorConfig fields (beyond the robot's offset priors), and whether encoders are given
    "corners_enc": ({"formulation": "corners"}, True),
    "corners_noenc": ({"formulation": "corners"}, False),
    "corners_noshift_enc": ({"formulation": "corners", "model_corner_shift": False}, True),
    "pose_priors_enc": ({"formulation": "pose_priors"}, True),
    "pose_priors_noenc": ({"formulation": "pose_priors"}, False),
}


def camera_T_boards_links(robot, scene) -> dict[str, np.ndarray]:
    camera_T_base = invert(scene.base_T_camera)
    return {link: camera_T_base @ pose for link, pose in robot.model.link_poses(scene.angles).items()}


@dataclass
class Tally:
    joint_errors_deg: list = field(default_factory=list)  # observable joints only
    z_all: list = field(default_factory=list)  # every joint's error / reported sigma
    camera_mm: list = field(default_factory=list)
    camera_deg: list = field(default_factory=list)
    z_bound: list = field(default_factory=list)  # observable joints' error / Cramér-Rao bound
    wrong_branch: int = 0
    answered: int = 0
    frames: int = 0
    solve_ms: list = field(default_factory=list)
    estimate_ms: list = field(default_factory=list)

    def row(self, name: str) -> dict:
        errors = np.abs(self.joint_errors_deg)
        return {
            "method": name, "frames": self.frames,
            "answered": self.answered / max(self.frames, 1),
            "joint_median_deg": float(np.median(errors)) if len(errors) else None,
            "joint_p90_deg": float(np.percentile(errors, 90)) if len(errors) else None,
            "wrong_branch_rate": self.wrong_branch / max(self.answered, 1),
            "within_3_sigma": float(np.mean(np.abs(self.z_all) < 3)) if self.z_all else None,
            "efficiency": efficiency(self.z_bound),
            "camera_median_mm": float(np.median(self.camera_mm)) if self.camera_mm else None,
            "camera_median_deg": float(np.median(self.camera_deg)) if self.camera_deg else None,
            "solve_median_ms": float(np.median(self.solve_ms)) if self.solve_ms else None,
            "estimate_median_ms": float(np.median(self.estimate_ms)) if self.estimate_ms else None,
        }


def run(scenes: int, seed: int, progress, frame_sink=None, robot_name: str = "so100") -> dict:
    """The run's summary; `frame_sink`, if given, is called with each scene's record (frame_record)."""
    robot = load_robot(robot_name)
    model = robot.model
    detector = make_detector(robot.spec)
    tallies = {name: Tally() for name in METHODS}
    pipeline_ms, render_ms, frames = [], [], []
    for index in range(scenes):
        rng = np.random.default_rng([seed, index])
        scene = sample_scene(robot, rng)
        start = time.perf_counter()
        image = render_scene(robot, scene, rng)
        render_ms.append((time.perf_counter() - start) * 1e3)
        readings, _ = simulated_encoders(robot, scene.angles, rng)
        encoders = dict(zip(model.joint_names, readings.tolist()))
        # The full path a user runs, image to JSON text, timed on the default method.
        start = time.perf_counter()
        result = FramePipeline(robot, scene.camera, EstimatorConfig.for_robot(robot)).process(image, encoders)
        json.dumps(frame_json("bench", robot.name, result))
        pipeline_ms.append((time.perf_counter() - start) * 1e3)
        observations = group_by_board(robot.spec, detect_markers(detector, image), scene.camera)
        frames.append((scene, observations, encoders))
        progress(index + 1, 2 * scenes)
    # The bound needs the corner noise, which only the whole run measures.
    pairs = [debiased_corner_errors(observations, scene.camera.camera_matrix, camera_T_boards_links(robot, scene))
             for scene, observations, _ in frames]
    noise_px, recovered_noise_px = pooled_noise([p[0] for p in pairs], [p[1] for p in pairs])
    recovered_share = float(np.mean(np.concatenate([p[1] for p in pairs])))
    for index, (scene, observations, encoders) in enumerate(frames):
        bound = np.full(len(model.joints), np.inf)
        if observations:
            bound = corner_crlb(model, observations, scene.camera.camera_matrix, scene.angles, scene.base_T_camera,
                                noise_px, recovered_noise_px).joint_sigmas
        observable = bound < np.radians(OBSERVABLE_BOUND_DEG)
        estimates = {}
        for name, (fields, with_encoders) in METHODS.items():
            estimates[name] = estimate_frame(model, observations, scene.camera,
                                             (scene.camera.width, scene.camera.height),
                                             encoders if with_encoders else None, EstimatorConfig.for_robot(robot, **fields))
            _score(tallies[name], estimates[name], scene, observable, bound, model)
        if frame_sink is not None:
            frame_sink(frame_record(index, observations, estimates, model))
        progress(scenes + index + 1, 2 * scenes)
    return {
        "corner_noise_px": noise_px,
        "recovered_corner_noise_px": recovered_noise_px,
        "recovered_share": recovered_share,
        "scenes": scenes, "seed": seed, "machine": f"{platform.machine()}, {_cores()} cores, {platform.python_version()}",
        "methods": [tallies[name].row(name) for name in METHODS],
        "image_to_json_median_ms": float(np.median(pipeline_ms)),
        "image_to_json_p90_ms": float(np.percentile(pipeline_ms, 90)),
        "render_median_ms": float(np.median(render_ms)),
    }


def frame_record(index: int, observations, estimates: dict, model) -> dict:
    """One scene's detected corners (undistorted px, by marker id) and each method's estimate
    (status, joints in rad in the model's order, base_T_camera in m)."""
    corners = {str(i): pixels.tolist() for o in observations for i, pixels in zip(o.marker_ids, o.pixels)}
    return {"scene": index, "corners_px": corners,
            "methods": {name: {"status": e.status,
                               "joints_rad": [e.joints[n] for n in model.joint_names] if e.joints else None,
                               "base_T_camera": None if e.base_T_camera is None else e.base_T_camera.tolist()}
                        for name, e in estimates.items()}}


def _score(tally: Tally, estimate, scene, observable: np.ndarray, bound: np.ndarray, model) -> None:
    tally.frames += 1
    if estimate.status == FAILED:
        return
    tally.answered += 1
    tally.solve_ms.append(estimate.solve_ms)
    tally.estimate_ms.append(estimate.estimate_ms)
    angles = np.array([estimate.joints[n] for n in model.joint_names])
    sigmas = np.array([estimate.joint_sigmas[n] for n in model.joint_names])
    errors = np.degrees(angles - scene.angles)
    tally.z_all += (np.radians(errors) / sigmas).tolist()
    tally.joint_errors_deg += errors[observable].tolist()
    tally.z_bound += (np.radians(errors[observable]) / bound[observable]).tolist()
    if np.any(np.abs(errors[observable]) > WRONG_BRANCH_DEG):
        tally.wrong_branch += 1
    difference = invert(scene.base_T_camera) @ estimate.base_T_camera
    tally.camera_mm.append(float(np.linalg.norm(difference[:3, 3]) * 1e3))
    tally.camera_deg.append(float(np.degrees(rotation_angle(difference[:3, :3]))))


def _cores() -> int:
    import os
    return len(os.sched_getaffinity(0))


def markdown(results: dict) -> str:
    lines = [f"{results['scenes']} scenes, seed {results['seed']}, {results['machine']}; "
             f"corner noise {results['corner_noise_px']:.3f} px RMS per coordinate after the common shift "
             f"({results['recovered_corner_noise_px']:.3f} px on the {results['recovered_share']:.0%} of corners "
             "from recovered markers)", "",
             "| method | answered | joint median deg | joint p90 deg | >5 deg frames | within 3 sigma | "
             "efficiency vs CRLB | camera mm | camera deg | LM ms | estimate ms |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for row in results["methods"]:
        lines.append(f"| {row['method']} | {row['answered']:.0%} | {row['joint_median_deg']:.3f} | "
                     f"{row['joint_p90_deg']:.3f} | {row['wrong_branch_rate']:.1%} | {row['within_3_sigma']:.1%} | "
                     f"{row['efficiency']:.2f} | {row['camera_median_mm']:.2f} | {row['camera_median_deg']:.3f} | "
                     f"{row['solve_median_ms']:.1f} | {row['estimate_median_ms']:.1f} |")
    lines += ["", f"image to JSON (detection + corners_enc + JSON): median {results['image_to_json_median_ms']:.1f} ms, "
              f"p90 {results['image_to_json_p90_ms']:.1f} ms; rendering a scene: {results['render_median_ms']:.1f} ms"]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scripts.bench_estimator", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=200, help="rendered scenes (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene sequence (default: %(default)s)")
    parser.add_argument("--out", type=Path, help="also write the results as JSON here")
    parser.add_argument("--frames", type=Path, metavar="JSONL", help="also write every scene's detections and "
                        "estimates here, one JSON object a line (for scripts.compare_runs)")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    args = parser.parse_args(argv)
    if args.scenes < 1:
        parser.error("--scenes must be at least 1")

    def progress(done, total):
        print(f"\rscene {done}/{total}", end="" if done < total else "\n", file=sys.stderr, flush=True)

    if args.frames is None:
        results = run(args.scenes, args.seed, progress, robot_name=args.robot)
    else:
        with args.frames.open("w") as frames:
            results = run(args.scenes, args.seed, progress, lambda record: frames.write(json.dumps(record) + "\n"),
                          args.robot)
    print(markdown(results))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
