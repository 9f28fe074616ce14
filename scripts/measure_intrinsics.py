"""Measure `fidex intrinsics` on simulated ChArUco captures through lenses with known distortion.

For each lens: 20 views of the printed ChArUco board at 1280x720 (fidex_graph.synthetic.charuco:
an ideal pinhole render resampled through the lens), calibrated by the same code the command
runs; then held-out robot scenes (fidex_graph.synthetic.scenes, rendered the same way through the
lens) estimated by FramePipeline with the calibrated intrinsics and with the true ones.

    python -m scripts.measure_intrinsics [--views 20] [--scenes 12] [--seed 0]

Prints one table row per lens: focal and principal-point errors, held-out reprojection RMS and
the model chosen, and the median joint and camera errors of the robot estimates through each
set of intrinsics.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.charuco import DEFAULT_CHARUCO
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.vision.intrinsics import board_detector, calibrate, detect_view, screen_views
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.model.robots import load_robot
from fidex_graph.synthetic.scenes import render_scene, sample_scene, simulated_encoders
from fidex_graph.synthetic.charuco import board_texture, lens_canvas, render_board_view, sample_board_pose, through_lens

SIZE = (1280, 720)
K_TRUE = np.array([[905.0, 0.0, 652.3], [0.0, 900.0, 347.8], [0.0, 0.0, 1.0]])
LENSES = {
    # a webcam's barrel distortion, the standard model's five coefficients
    "webcam (standard)": np.array([-0.30, 0.12, 0.0008, -0.0005, -0.02]),
    # a wider lens whose distortion only the rational model holds
    "wide (rational)": np.array([-0.05, 0.02, 0.0006, -0.0004, 0.001, 0.30, 0.03, 0.002]),
}


def calibration_views(camera: CameraIntrinsics, views: int, rng: np.random.Generator):
    canvas, texture, detector = lens_canvas(camera), board_texture(DEFAULT_CHARUCO), board_detector(DEFAULT_CHARUCO)
    out = []
    while len(out) < views:
        image = render_board_view(DEFAULT_CHARUCO, texture, sample_board_pose(DEFAULT_CHARUCO, camera, rng), canvas, rng)
        view = detect_view(image, f"view{len(out)}", DEFAULT_CHARUCO, detector)
        if view is not None:
            out.append(view)
    return out


def robot_errors(robot, camera: CameraIntrinsics, estimated: CameraIntrinsics, scenes: int, rng: np.random.Generator):
    """Median joint error (deg, all joints) and camera position error (mm) over held-out scenes,
    estimated through the true and through the calibrated intrinsics, with encoders."""
    canvas = lens_canvas(camera)
    results = {"true": ([], []), "calibrated": ([], [])}
    pipelines = {"true": FramePipeline(robot, camera, EstimatorConfig.for_robot(robot)),
                 "calibrated": FramePipeline(robot, estimated, EstimatorConfig.for_robot(robot))}
    for _ in range(scenes):
        scene = sample_scene(robot, rng, canvas.ideal)
        image = through_lens(canvas, render_scene(robot, scene, rng))
        readings, _ = simulated_encoders(robot, scene.angles, rng)
        encoders = dict(zip(robot.model.joint_names, readings.tolist()))
        for name, pipeline in pipelines.items():
            estimate = pipeline.process(image, encoders).estimate
            if not estimate.joints:
                continue
            joints = np.array([estimate.joints[n] for n in robot.model.joint_names])
            results[name][0].append(np.degrees(np.abs(joints - scene.angles)))
            results[name][1].append(np.linalg.norm(estimate.base_T_camera[:3, 3] - scene.base_T_camera[:3, 3]) * 1e3)
    return {name: (float(np.median(np.concatenate(j))), float(np.median(c))) for name, (j, c) in results.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=20)
    parser.add_argument("--scenes", type=int, default=12)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    robot = load_robot("so100")
    print(f"{args.views} views at {SIZE[0]}x{SIZE[1]}, true fx {K_TRUE[0, 0]}, fy {K_TRUE[1, 1]}, "
          f"principal point ({K_TRUE[0, 2]}, {K_TRUE[1, 2]}); {args.scenes} held-out robot scenes; seed {args.seed}")
    print(f"{'lens':<19}{'model':>10}{'fx err':>9}{'fy err':>9}{'pp err':>9}{'held-out':>10}"
          f"{'joints true/cal':>17}{'camera true/cal':>18}{'s':>6}")
    for k, (lens, distortion) in enumerate(LENSES.items()):
        start = time.perf_counter()
        rng = np.random.default_rng([args.seed, k])
        camera = CameraIntrinsics(K_TRUE, distortion, *SIZE)
        screened = screen_views(calibration_views(camera, args.views, rng), 1.5, 20.0)
        result = calibrate(screened.kept, SIZE)
        matrix = result.camera.camera_matrix
        fx, fy = (matrix[0, 0] / K_TRUE[0, 0] - 1) * 100, (matrix[1, 1] / K_TRUE[1, 1] - 1) * 100
        pp = np.hypot(*(matrix[:2, 2] - K_TRUE[:2, 2]))
        errors = robot_errors(robot, camera, result.camera, args.scenes, rng)
        (joint_true, camera_true), (joint_cal, camera_cal) = errors["true"], errors["calibrated"]
        print(f"{lens:<19}{result.model:>10}{fx:>8.3f}%{fy:>8.3f}%{pp:>6.2f} px{result.heldout_rms_px[result.model]:>7.3f} px"
              f"{joint_true:>8.3f}/{joint_cal:.3f}°{camera_true:>9.2f}/{camera_cal:.2f} mm"
              f"{time.perf_counter() - start:>6.0f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
