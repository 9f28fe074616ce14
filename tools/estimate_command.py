"""`fidex estimate`: images in, one JSON object per image out (JSON Lines on stdout)."""

from __future__ import annotations

import argparse
import json
import sys
from contextlib import ExitStack
from pathlib import Path

import cv2
import numpy as np

from fidex_graph.vision.camera import CameraError, load_camera_yaml
from fidex_graph.graph.config import FORMULATIONS, EstimatorConfig
from fidex_graph.vision.detection import REFINEMENTS
from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.vision.images import ImageError, read_image
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.recordings import RecordingError, read_encoders
from fidex_graph.solve.report import frame_json
from fidex_graph.model.objects import UnknownObjectError, load_objects
from fidex_graph.model.robot_model import RobotModelError
from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex.service.rerun_view import SPAWN_VIEWER, RerunUnavailable, RerunView
from fidex.service.sim_loading import SimUnavailable, load_sim

EXAMPLES = """
examples:
  fidex estimate --demo                          render a scene of the simulated SO-100 and estimate it
  fidex estimate photo.png --camera cam.yaml     one calibrated photo
  fidex estimate *.png --camera cam.yaml --encoders readings.jsonl
  fidex estimate photo.png                       uncalibrated camera: the focal length is estimated too
  fidex estimate *.png --camera cam.yaml --rerun run.rrd      also record a Rerun view (`rerun run.rrd`)
  fidex estimate *.png --rerun 127.0.0.1:9876    send it to a running Rerun viewer (bare --rerun spawns one)
  fidex estimate photo.png --camera cam.yaml --objects puck,cube    also locate the marked objects
  fidex estimate --demo --objects all            the simulated arm with the puck and the cube on its table

--encoders takes a .json object {"shoulder_pan": 0.1, ...} (rad) applied to every image, or a
.jsonl file with one such object per image, in order. Readings are angles under the current
calibration: true angle = reading + offset, and the offsets are estimated.

--objects NAMES (comma-separated, or all: robots/objects, docs/objects.md) locates each object seen
in the robot's base frame from the same image and adds it under "objects" with its sigmas; an
object not seen is absent.

--rerun (pip install 'fidex[viz]') shows each image with the detected and reprojected corners, the
robot's meshes posed by the estimate with the camera's frustum, and every joint's estimate with its
sigma, reading and offset over the images (docs/rerun.md). It takes FILE.rrd, HOST:PORT or a
rerun+http:// URL; a word after it that is none of these is read as an image, and a viewer spawned.
"""



DESCRIPTION = ("Estimate the camera pose in the robot base frame, every joint angle with its sigma and, "
               "given encoder readings, each encoder's offset, from single images. Prints one JSON object "
               "per image (docs/estimate-json.md).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("images", nargs="*", type=Path, help="image files (PNG, JPEG, ...)")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder with a URDF and "
                        "exoskeleton.toml (default: so100)")
    parser.add_argument("--camera", type=Path, help="OpenCV calibration YAML (camera_matrix, "
                        "distortion_coefficients, image_width, image_height); without it the focal length is "
                        "estimated and frames are marked degraded")
    parser.add_argument("--encoders", type=Path, help="encoder readings, .json (all images) or .jsonl (one line "
                        "per image)")
    parser.add_argument("--formulation", choices=FORMULATIONS, default="corners",
                        help="marker factors: corner reprojection (default) or one PnP pose prior per board")
    parser.add_argument("--refinement", choices=sorted(REFINEMENTS), default="contour",
                        help="ArUco corner refinement (default: contour, chosen by measurement)")
    parser.add_argument("--corner-sigma", type=float, default=EstimatorConfig.marker_corner_sigma_px,
                        metavar="PX", help="corner noise sigma in pixels (default: %(default)s)")
    parser.add_argument("--demo", action="store_true", help="render the simulated SO-100 (MuJoCo, with backlash and "
                        "miscalibrated encoders) and estimate it; prints the truth beside the estimate on stderr")
    parser.add_argument("--seed", type=int, default=16, help="scene seed for --demo (default: %(default)s)")
    parser.add_argument("--save-image", type=Path, metavar="PNG", help="with --demo, also write the rendered image")
    parser.add_argument("--objects", metavar="NAMES", default="",
                        help="objects to locate too: names under robots/objects, comma-separated, or all")
    parser.add_argument("--rerun", nargs="?", const=SPAWN_VIEWER, metavar="ADDRESS|FILE.rrd",
                        help="also show the estimates in Rerun: write FILE.rrd, send to a viewer at HOST:PORT, "
                        "or spawn a viewer when given alone")


def rerun_target(args) -> str | None:
    """Where --rerun goes (None: spawn a viewer); an image path that argparse took for its value goes
    back to the images."""
    value = args.rerun
    if value == SPAWN_VIEWER:
        return None
    if not value.endswith(".rrd") and ":" not in value:
        args.images.insert(0, Path(value))
        return None
    return value


def run(args) -> int:
    target = rerun_target(args) if args.rerun is not None else None
    if not args.images and not args.demo:
        print("fidex estimate: give one or more images, or --demo", file=sys.stderr)
        return 2
    if args.corner_sigma <= 0:
        print("fidex estimate: --corner-sigma must be positive", file=sys.stderr)
        return 2
    try:
        robot = load_robot(args.robot)
        camera = load_camera_yaml(args.camera) if args.camera else None
        encoders = read_encoders(args.encoders, len(args.images)) if args.encoders else None
        objects = load_objects(args.objects, robot) if args.objects else ()
    except (UnknownRobotError, UnknownObjectError, SpecError, RobotModelError, CameraError, RecordingError) as err:
        print(f"fidex estimate: {err}", file=sys.stderr)
        return 2
    config = EstimatorConfig.for_robot(robot, formulation=args.formulation, marker_corner_sigma_px=args.corner_sigma)
    with ExitStack() as closing:
        view = None
        if args.rerun is not None:
            try:
                view = closing.enter_context(open_view(robot, target, camera, objects))
            except RerunUnavailable as err:
                print(f"fidex estimate: {err}", file=sys.stderr)
                return 2
        if args.demo:
            return run_demo(robot, config, args, view, objects)
        return estimate_images(robot, camera, config, args, encoders, view, objects)


def open_view(robot, target: str | None, camera, objects=()) -> RerunView:
    view = RerunView(robot, target, camera, objects=objects)
    if target is not None and target.endswith(".rrd"):
        print(f"fidex estimate: recording to {target} (open it with `rerun {target}`)", file=sys.stderr)
    return view


def estimate_images(robot, camera, config: EstimatorConfig, args, encoders, view, objects=()) -> int:
    pipeline = FramePipeline(robot, camera, config, args.refinement, objects)
    failures = 0
    for index, path in enumerate(args.images):
        try:
            image = read_image(path)
        except ImageError as err:
            print(f"fidex estimate: {err}", file=sys.stderr)
            failures += 1
            continue
        readings = encoders[index] if encoders else None
        try:
            result = pipeline.process(image, readings)
        except (CameraError, ValueError) as err:
            print(f"fidex estimate: {path}: {err}", file=sys.stderr)
            failures += 1
            continue
        print(json.dumps(frame_json(str(path), robot.name, result)), flush=True)
        if view is not None:
            view.log_frame(index, image, result.observations, result.estimate, readings)
    return 1 if failures else 0


def run_demo(robot, config: EstimatorConfig, args, view=None, objects=()) -> int:
    """Render the simulated arm (seeded faults and pose, the objects on its table), estimate it,
    and compare with the truth."""
    try:
        sim = load_sim()
    except SimUnavailable as err:
        print(f"fidex estimate: {err}", file=sys.stderr)
        return 1
    try:
        world = sim.sample_world(robot, np.random.default_rng(args.seed), objects=tuple(objects))
    except sim.SimWorldError as err:  # objects this robot's world cannot place (no [fingers], a ceiling)
        print(f"fidex estimate: {err}", file=sys.stderr)
        return 2
    names = robot.model.joint_names
    with world:
        image, readings = world.render(), world.encoder_readings()
        true_angles, true_offsets = world.link_angles(), world.faults.offsets_rad
        true_base_T_camera, camera = world.base_T_camera, world.camera
        true_objects = world.base_T_objects()
    if args.save_image:
        cv2.imwrite(str(args.save_image), image)
        print(f"rendered scene written to {args.save_image}", file=sys.stderr)
    result = FramePipeline(robot, camera, config, args.refinement, objects).process(image, readings)
    print(json.dumps(frame_json(f"demo-seed-{args.seed}", robot.name, result)))
    if view is not None:
        view.camera = camera
        view.log_frame(0, image, result.observations, result.estimate, readings)
    estimate = result.estimate
    if not estimate.joints:
        print(f"demo: {estimate.status}: {'; '.join(estimate.reasons)}", file=sys.stderr)
        return 1
    print(f"\n{'joint':<14}{'true':>9}{'estimate':>10}{'error':>8}{'sigma':>8}   "
          f"{'offset':>8}{'estimate':>10}   (degrees)", file=sys.stderr)
    for j, name in enumerate(names):
        true, est = np.degrees(true_angles[j]), np.degrees(estimate.joints[name])
        print(f"{name:<14}{true:>9.2f}{est:>10.2f}{est - true:>8.2f}{np.degrees(estimate.joint_sigmas[name]):>8.2f}   "
              f"{np.degrees(true_offsets[j]):>8.2f}{np.degrees(estimate.offsets[name]):>10.2f}", file=sys.stderr)
    for name, located in sorted(estimate.objects.items()):
        off_mm = np.linalg.norm(located.base_T_object[:3, 3] - true_objects[name][:3, 3]) * 1e3
        print(f"{name}: position error {off_mm:.2f} mm (sigma {np.linalg.norm(located.sigmas[1]) * 1e3:.2f} mm), "
              f"{located.markers} markers", file=sys.stderr)
    for name in sorted(set(true_objects) - set(estimate.objects)):
        print(f"{name}: not seen", file=sys.stderr)
    error_mm = np.linalg.norm(estimate.base_T_camera[:3, 3] - true_base_T_camera[:3, 3]) * 1e3
    print(f"camera position error {error_mm:.2f} mm; boards {', '.join(estimate.boards)}; status {estimate.status}"
          f"{' (' + '; '.join(estimate.reasons) + ')' if estimate.reasons else ''}; "
          f"{result.total_ms:.1f} ms from image to estimate", file=sys.stderr)
    return 0
