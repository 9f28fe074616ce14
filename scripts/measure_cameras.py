"""What a second and a third camera bring to one instant's estimate: MuJoCo renders of the same poses.

    python -m scripts.measure_cameras [--views N] [--seed K]

Each view is a seeded `sample_world` (the arm at rest at a sampled pose, its camera `cam0` as the
synthetic scenes place one) with two more cameras 90 degrees apart around the arm (`camera_ring`:
cam1 on the front side of cam0, cam2 on the other side), all 1280x720, f = 900 px, rendered from
the same instant. Every camera's image goes through the same detector (`FramePipeline.observe`);
then each camera alone (`estimate_frame`), cam0+cam1 and cam0+cam1+cam2 (`estimate_views`) are
solved, with the encoder readings and without them, on the same views; cam1+cam2 (180 degrees
apart, either side of the arm) for comparison.

Columns: views answered (not failed, with readings); views where every joint is observable from the
images alone, by the solve without readings: every sigma under EstimatorConfig.unobserved_sigma_rad
(0.2 rad, what the estimator calls observed: no joint in `unobserved_joints`), and every sigma under
DesignSettings.observable_deg (1 deg, what fidex design and the issue's 9.3 % count), then the same
1 deg for the five arm joints alone (the jaw's board is small); joint error over all joints with readings and without, median and p90
(deg); each camera's pose error against the truth (median translation mm / rotation deg); the
camera-to-camera pose error of cam0_T_cam1 (for the single cameras: from their two separate
solves). A second table asks what the geometry alone allows: the same solves without readings on
ideal corners (every marker of every board turned less than 80 degrees from the camera and inside
the image, nothing occluded, Gaussian noise of IDEAL_NOISE_PX), i.e. a perfect detector and an arm
that hides nothing. Then the issue's targets against the numbers. docs/cameras.md keeps a run's table.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from fidex_graph.design.settings import DesignSettings
from fidex_graph.model.robots import load_robot
from fidex_graph.model.transforms import invert, rotation_angle
from fidex_graph.solve.cameras import CameraView
from fidex_graph.solve.estimator import FAILED, estimate_frame, estimate_views
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.synthetic.recording import corner_observations
from fidex_graph.synthetic.scenes import Scene
from fidex.service.sim_loading import load_sim

CAMERAS = ("cam0", "cam1", "cam2")
# The rows: which cameras each solve sees. A single camera goes through estimate_frame.
COMBINATIONS = (("cam0",), ("cam1",), ("cam2",), ("cam0", "cam1"), ("cam1", "cam2"), ("cam0", "cam1", "cam2"))
# The targets (issue 20)
TARGET_ALL_OBSERVABLE = 0.95
TARGET_ERROR_RATIO = 0.7
TARGET_CAMERA_MM, TARGET_CAMERA_DEG = 1.0, 0.05
OBSERVABLE_DEG = DesignSettings().observable_deg
IDEAL_NOISE_PX = 0.3  # about the detector's random corner error on renders (docs/estimator.md: 0.22-0.46 px)


@dataclass
class Row:
    """One combination's results over the views."""

    answered: list[bool] = field(default_factory=list)
    all_observable: list[bool] = field(default_factory=list)  # every sigma under unobserved_sigma_rad, no readings
    all_within_deg: list[bool] = field(default_factory=list)  # every sigma under observable_deg, no readings
    arm_within_deg: list[bool] = field(default_factory=list)  # the same, the gripper aside
    estimate_ms: list[float] = field(default_factory=list)
    joint_observable: list[np.ndarray] = field(default_factory=list)  # (n,) bool per view: sigma < 0.2 rad, no readings
    ideal_observable: list[np.ndarray] = field(default_factory=list)  # the same on ideal corners
    errors_deg: list[np.ndarray] = field(default_factory=list)  # per answered view, every joint, with readings
    errors_free_deg: list[np.ndarray] = field(default_factory=list)  # the same without readings
    camera_errors: dict[str, list[tuple[float, float]]] = field(default_factory=dict)  # name -> (mm, deg) per view
    relative_errors: list[tuple[float, float]] = field(default_factory=list)  # cam0_T_cam1 (mm, deg) per view
    median_error_by_view: list[float] = field(default_factory=list)  # nan where not answered


def pose_error(estimated: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) between two 4x4 poses."""
    return (float(np.linalg.norm(estimated[:3, 3] - truth[:3, 3]) * 1e3),
            float(np.degrees(rotation_angle(invert(estimated)[:3, :3] @ truth[:3, :3]))))


def solve(robot, config, views: list[CameraView], readings):
    """The estimate and each camera's pose by name (None when failed)."""
    if len(views) == 1:
        view = views[0]
        estimate = estimate_frame(robot.model, view.observations, view.camera, view.image_size, readings, config)
        poses = {} if estimate.status == FAILED else {view.name: estimate.base_T_camera}
    else:
        estimate = estimate_views(robot.model, views, readings, config)
        poses = {name: camera.base_T_camera for name, camera in estimate.cameras.items()}
    return estimate, poses


def observed(robot, estimate) -> np.ndarray:
    """(n,) bool: the joints an estimate does not list as unobserved (none, when it failed)."""
    return np.array([estimate.status != FAILED and n not in estimate.unobserved_joints for n in robot.model.joint_names])


def ideal_views(robot, angles: np.ndarray, ring: dict[str, np.ndarray], camera, rng) -> dict[str, CameraView]:
    """Each camera's view of the arm at `angles` (rad) as a perfect detector would give it with
    nothing occluded: the projected corners of every board facing it, plus IDEAL_NOISE_PX noise."""
    return {name: CameraView(name, corner_observations(robot, Scene(angles, base_T_camera, camera), rng, IDEAL_NOISE_PX),
                             camera, (camera.width, camera.height)) for name, base_T_camera in ring.items()}


def measure(view_count: int, seed: int, say) -> dict[tuple[str, ...], Row]:
    robot = load_robot("so100")
    sim = load_sim()
    rows = {combination: Row() for combination in COMBINATIONS}
    for v in range(view_count):
        with sim.sample_world(robot, np.random.default_rng([seed, v])) as world:
            ring = sim.camera_ring(world, np.random.default_rng([seed, v, 1]), len(CAMERAS))
            images = {name: world.render(pose) for name, pose in ring.items()}
            readings, truth = world.encoder_readings(), world.link_angles()
            camera = world.camera
        pipeline = FramePipeline(robot, camera)
        config = pipeline.config
        views = {name: CameraView(name, pipeline.observe(image).observations, camera, (camera.width, camera.height))
                 for name, image in images.items()}
        ideal = ideal_views(robot, truth, ring, camera, np.random.default_rng([seed, v, 2]))
        single_poses = {}
        for combination, row in rows.items():
            chosen = [views[name] for name in combination]
            estimate, poses = solve(robot, config, chosen, readings)
            free, _ = solve(robot, config, chosen, None)
            answered = estimate.status != FAILED
            row.answered.append(answered)
            row.estimate_ms.append(estimate.estimate_ms)
            sigmas_deg = {n: np.degrees(s) for n, s in free.joint_sigmas.items()} if free.status != FAILED else {}
            row.all_observable.append(free.status != FAILED and not free.unobserved_joints)
            row.joint_observable.append(observed(robot, free))
            row.ideal_observable.append(observed(robot, solve(robot, config, [ideal[n] for n in combination], None)[0]))
            row.all_within_deg.append(bool(sigmas_deg) and max(sigmas_deg.values()) < OBSERVABLE_DEG)
            row.arm_within_deg.append(bool(sigmas_deg) and max(s for n, s in sigmas_deg.items() if n != "gripper")
                                      < OBSERVABLE_DEG)
            if answered:
                error = np.degrees(np.abs([estimate.joints[n] for n in robot.model.joint_names] - truth))
                row.errors_deg.append(error)
                row.median_error_by_view.append(float(np.median(error)))
            else:
                row.median_error_by_view.append(np.nan)
            if free.status != FAILED:
                row.errors_free_deg.append(np.degrees(np.abs([free.joints[n] for n in robot.model.joint_names]
                                                             - truth)))
            for name, pose in poses.items():
                row.camera_errors.setdefault(name, []).append(pose_error(pose, ring[name]))
            if len(combination) == 1:
                single_poses.update(poses)
            elif {"cam0", "cam1"} <= set(poses):
                row.relative_errors.append(pose_error(invert(poses["cam0"]) @ poses["cam1"],
                                                      invert(ring["cam0"]) @ ring["cam1"]))
        if {"cam0", "cam1"} <= set(single_poses):
            rows[("cam0",)].relative_errors.append(pose_error(invert(single_poses["cam0"]) @ single_poses["cam1"],
                                                              invert(ring["cam0"]) @ ring["cam1"]))
        seen = ", ".join(f"{name} {len(view.observations)} boards" for name, view in views.items())
        say(f"view {v + 1}/{view_count}: {seen}")
    return rows


def _median_p90(values) -> str:
    values = np.concatenate(values) if values else np.array([])
    return "-" if not len(values) else f"{np.median(values):.3f} / {np.percentile(values, 90):.3f}"


def _pose_median(errors: list[tuple[float, float]]) -> str:
    if not errors:
        return "-"
    errors = np.array(errors)
    return f"{np.median(errors[:, 0]):.2f} / {np.median(errors[:, 1]):.3f}"


def table(rows: dict[tuple[str, ...], Row]) -> str:
    lines = ["| cameras | answered | every joint σ < 0.2 rad | every joint σ < 1° | arm joints σ < 1° | joint error deg, "
             "readings (median / p90) | without readings | " + " | ".join(f"{name} mm / deg" for name in CAMERAS)
             + " | cam0→cam1 mm / deg | estimate ms |",
             "|---|---|---|---|---|---|---|" + "---|" * len(CAMERAS) + "---|---|"]
    for combination, row in rows.items():
        cameras = [_pose_median(row.camera_errors.get(name, [])) if name in combination else "" for name in CAMERAS]
        relative = _pose_median(row.relative_errors)
        if combination == ("cam0",) and row.relative_errors:
            relative += " (cam0, cam1 solved apart)"
        lines.append(f"| {'+'.join(combination)} | {np.mean(row.answered):.0%} | {np.mean(row.all_observable):.0%} | "
                     f"{np.mean(row.all_within_deg):.0%} | {np.mean(row.arm_within_deg):.0%} | "
                     f"{_median_p90(row.errors_deg)} | {_median_p90(row.errors_free_deg)} | " + " | ".join(cameras)
                     + f" | {relative} | {np.median(row.estimate_ms):.1f} |")
    return "\n".join(lines)


def joint_table(rows: dict[tuple[str, ...], Row], names: list[str], ideal: bool = False) -> str:
    """Per joint, the share of views where the images alone observe it (sigma < 0.2 rad), then every joint;
    `ideal`: on the ideal corners."""
    lines = ["| cameras | " + " | ".join(names) + " | every joint |", "|---|" + "---|" * (len(names) + 1)]
    for combination, row in rows.items():
        observed_by_view = np.array(row.ideal_observable if ideal else row.joint_observable)
        share = list(np.mean(observed_by_view, axis=0)) + [np.mean(np.all(observed_by_view, axis=1))]
        lines.append(f"| {'+'.join(combination)} | " + " | ".join(f"{s:.0%}" for s in share) + " |")
    return "\n".join(lines)


def verdicts(rows: dict[tuple[str, ...], Row]) -> str:
    """The issue's targets for two cameras about 90 degrees apart, against the numbers."""
    pair, a, b = rows[("cam0", "cam1")], rows[("cam0",)], rows[("cam1",)]
    observable, within = np.mean(pair.all_observable), np.mean(pair.all_within_deg)
    # the same views for all three: those every one of them answered
    by_view = np.array([a.median_error_by_view, b.median_error_by_view, pair.median_error_by_view])
    same = np.all(np.isfinite(by_view), axis=0)
    medians = np.median(by_view[:, same], axis=1)
    ratio = medians[2] / min(medians[0], medians[1])
    relative = np.median(np.array(pair.relative_errors), axis=0)
    cam0, cam1 = (np.median(np.array(pair.camera_errors[n]), axis=0) for n in ("cam0", "cam1"))
    lines = [
        f"- every joint observable with cam0+cam1 (target >= {TARGET_ALL_OBSERVABLE:.0%} of views): sigma < 0.2 rad in "
        f"{observable:.0%} ({'met' if observable >= TARGET_ALL_OBSERVABLE else 'NOT met'}), sigma < 1 deg in "
        f"{within:.0%} ({'met' if within >= TARGET_ALL_OBSERVABLE else 'NOT met'})",
        f"- median joint error with readings on the {same.sum()} views all three answered: cam0 {medians[0]:.3f} deg, "
        f"cam1 {medians[1]:.3f} deg, cam0+cam1 {medians[2]:.3f} deg = {ratio:.2f}x the better single camera "
        f"(target <= {TARGET_ERROR_RATIO}x): {'met' if ratio <= TARGET_ERROR_RATIO else 'NOT met'}",
        f"- camera poses with cam0+cam1 (median): cam0 {cam0[0]:.2f} mm / {cam0[1]:.3f} deg, cam1 {cam1[0]:.2f} mm / "
        f"{cam1[1]:.3f} deg, cam0->cam1 {relative[0]:.2f} mm / {relative[1]:.3f} deg (target {TARGET_CAMERA_MM} mm / "
        f"{TARGET_CAMERA_DEG} deg): "
        + ("met" if max(cam0[0], cam1[0], relative[0]) <= TARGET_CAMERA_MM
           and max(cam0[1], cam1[1], relative[1]) <= TARGET_CAMERA_DEG else "NOT met"),
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=40, help="rendered instants (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the instants (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.views < 1:
        parser.error("--views must be at least 1")
    started = time.time()
    load = os.getloadavg()
    rows = measure(args.views, args.seed, lambda line: print(line, file=sys.stderr))
    print(f"{args.views} views, seed {args.seed}; {platform.machine()}, Python {platform.python_version()}, "
          f"{os.cpu_count()} cores, load {load[0]:.2f} at the start and {os.getloadavg()[0]:.2f} at the end, "
          f"{time.time() - started:.0f} s, {time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC\n")
    print(table(rows))
    print("\nEach joint observed by the images alone (sigma < 0.2 rad, no readings), share of views:\n")
    names = load_robot("so100").model.joint_names
    print(joint_table(rows, names))
    print(f"\nThe same on ideal corners (every facing board's markers, nothing occluded, {IDEAL_NOISE_PX} px noise):\n")
    print(joint_table(rows, names, ideal=True))
    print()
    print(verdicts(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
