"""`fidex serve`: the estimator daemon, camera frames in and robot state out on Zenoh."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
from pathlib import Path

import numpy as np

from fidex_graph.vision.camera import CameraError, CameraIntrinsics, load_camera_yaml
from fidex_graph.graph.config import CAMERA_MOTIONS, EstimatorConfig, TrackerConfig
from fidex_graph.vision.detection import REFINEMENTS
from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.model.objects import load_objects
from fidex_graph.model.robot_model import RobotModelError
from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex_graph.synthetic.scenes import scene_camera
from fidex.service.estimator_service import EstimatorService, ServiceSettings
from fidex.service.state_estimators import SMOOTHING
from fidex.service.frame_sources import SIM_SOURCE, ZENOH_SOURCE, SourceError, open_source
from fidex.service.rerun_view import SPAWN_VIEWER, RerunUnavailable, RerunView
from fidex.service.ros2 import JOINT_STATE_TYPE_HASH, TYPE_HASH_NOT_SUPPORTED, topic_key
from fidex.service.zenoh_args import ZenohConfigError, ZenohSessionError, add_zenoh_arguments, open_session, zenoh_config
from fidex.tools.cli_shell import image_size, stop_on_signals

EXAMPLES = f"""
examples:
  fidex serve --camera-source sim -v                     a simulated SO-100, state on fidex/so100/state
  fidex serve --camera-source zenoh -m client -e tcp/127.0.0.1:7447
                                                         frames from `fidex sim` (or any fidex.image/1 camera)
  fidex serve --camera-source 0 --camera cam.yaml        the first webcam, calibrated
  fidex serve --camera-source rtsp://cam/stream --uncalibrated -e tcp/192.168.1.10:7447
  fidex serve --camera-source sim --ros2                 also sensor_msgs/JointState for rmw_zenoh
  fidex serve --camera-source 0 --camera cam.yaml --smooth off
  fidex serve --camera-source 0 --camera cam.yaml --objects puck,cube   also fidex/so100/objects/<name>
  fidex serve --camera-source 0 --camera cam.yaml --publish-frames      the frames too, for fidex calibrate --sweep
                                                         every frame on its own
  fidex serve --camera-source 0 --camera cam.yaml --camera-motion moving
                                                         a camera that moves (hand-held, on the arm)

The actuator publishes encoder readings on fidex/<robot>/encoders; while a reading fresher than
--max-encoder-age has arrived, each image is paired with the readings interpolated at its capture
time. By default each state also rests on the frames before it (--smooth fixed-lag): the camera,
the offsets and the gears' play carry over, and frames without boards are predicted. Ctrl-C or SIGTERM stops the
service cleanly. Keys and payloads: docs/protocol.md. With --ros2 the type hash defaults to
Jazzy's (and later); give --ros2-type-hash {TYPE_HASH_NOT_SUPPORTED} for Humble.
"""


DESCRIPTION = ("Estimate the robot's state from every camera frame and publish it on Zenoh "
               "(fidex/<robot>/state), fusing the actuator's encoder readings and tracking their "
               "calibration offsets (fidex/<robot>/offsets).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--camera-source", required=True, metavar="SOURCE",
                        help=f"OpenCV VideoCapture source (device index, video file or stream URL), "
                             f"'{SIM_SOURCE}' for an in-process simulated arm, or '{ZENOH_SOURCE}' for frames on "
                             "fidex/<robot>/camera/image")
    parser.add_argument("--camera", type=Path, metavar="CAMERA.yaml",
                        help="OpenCV calibration YAML of the source (required unless --uncalibrated, sim or zenoh, "
                             "whose camera tells its own)")
    parser.add_argument("--uncalibrated", action="store_true",
                        help="no intrinsics: estimate the focal length in every frame (frames are degraded)")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--rate", type=float, metavar="HZ", help="frame-rate cap (default: as fast as possible)")
    parser.add_argument("--max-encoder-age", type=float, default=ServiceSettings.max_encoder_age_s, metavar="S",
                        help="use an encoder reading only if it arrived at most this long before the image "
                             "(default: %(default)s s)")
    parser.add_argument("--log-every", type=int, default=ServiceSettings.log_every, metavar="N",
                        help="log throughput and latencies every N frames (default: %(default)s; see -v)")
    parser.add_argument("--refinement", choices=sorted(REFINEMENTS), default="contour",
                        help="ArUco corner refinement (default: contour)")
    parser.add_argument("--smooth", choices=SMOOTHING, default=ServiceSettings.smoothing,
                        help="fixed-lag: each state also rests on the frames before it (the camera, the encoder "
                             "offsets and the gear play carried over, frames without boards predicted); off: "
                             "each frame alone (default: %(default)s)")
    parser.add_argument("--camera-motion", choices=CAMERA_MOTIONS, default=TrackerConfig.camera_motion,
                        help="static: one camera pose for the session, a bump re-estimated; moving: a pose per "
                             "frame (default: %(default)s)")
    parser.add_argument("--lag", type=float, default=TrackerConfig.lag_s, metavar="SECONDS",
                        help="history the fixed-lag smoother keeps before folding it into its prior "
                             "(default: %(default)s s)")
    parser.add_argument("--objects", metavar="NAMES", default="",
                        help="also locate these objects (names under robots/objects, comma-separated, or all) and "
                             "publish each one seen on fidex/<robot>/objects/<name> (docs/protocol.md)")
    parser.add_argument("--publish-frames", action="store_true",
                        help="also publish every frame read on fidex/<robot>/camera/image as a Zenoh camera "
                             "(what `fidex calibrate --sweep` looks through); not with --camera-source zenoh")
    parser.add_argument("--sim-resolution", default="1280x720", metavar="WxH",
                        help="sim image size; the focal length scales with the width (900 px at 1280)")
    parser.add_argument("--seed", type=int, default=0, help="sim world seed (default: %(default)s)")
    parser.add_argument("--ros2", action="store_true",
                        help="also publish sensor_msgs/JointState the way rmw_zenoh does (docs/protocol.md)")
    parser.add_argument("--ros2-topic", default="/joint_states", help="ROS 2 topic (default: %(default)s)")
    parser.add_argument("--ros2-domain", type=int, help="ROS domain id (default: $ROS_DOMAIN_ID, else 0)")
    parser.add_argument("--ros2-type-hash", default=JOINT_STATE_TYPE_HASH,
                        help="type hash in the key (default: Jazzy's RIHS01 of JointState)")
    parser.add_argument("--rerun", nargs="?", const=SPAWN_VIEWER, metavar="ADDRESS|FILE.rrd",
                        help="also show every frame in Rerun: write FILE.rrd, send to a viewer at HOST:PORT or a "
                             "rerun+http:// URL, or (bare) spawn one; pip install 'fidex[viz]' (docs/rerun.md)")
    add_zenoh_arguments(parser, identity="estimator")


def run(args) -> int:
    try:
        camera, settings = _check_options(args)
        robot = load_robot(args.robot)
        objects = load_objects(args.objects, robot) if args.objects else ()
        config = zenoh_config(args)
    except (ValueError, UnknownRobotError, SpecError, RobotModelError, CameraError, ZenohConfigError) as err:
        print(f"fidex serve: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = stop_on_signals(stop)
    try:
        try:
            session = open_session(config)
        except ZenohSessionError as err:
            print(f"fidex serve: {err}", file=sys.stderr)
            return 1
        with session:
            try:
                source = open_source(args.camera_source, robot, camera, np.random.default_rng(args.seed),
                                     _sim_camera(args.sim_resolution), session=session, stop=stop)
            except SourceError as err:
                print(f"fidex serve: {err}", file=sys.stderr)
                return 2
            with contextlib.ExitStack() as closing:
                closing.enter_context(source)
                view = None
                if args.rerun is not None:
                    try:
                        view = closing.enter_context(RerunView(
                            robot, None if args.rerun == SPAWN_VIEWER else args.rerun, source.camera,
                            objects=objects))
                    except RerunUnavailable as err:
                        print(f"fidex serve: {err}", file=sys.stderr)
                        return 2
                service = closing.enter_context(EstimatorService(
                    session, robot, source, config=EstimatorConfig.for_robot(robot), settings=settings,
                    refinement=args.refinement, view=view, objects=objects))
                try:
                    service.run(stop)
                except CameraError as err:
                    print(f"fidex serve: {err}", file=sys.stderr)
                    return 1
        return 0
    finally:
        restore()


def _check_options(args) -> tuple[CameraIntrinsics | None, ServiceSettings]:
    sim = args.camera_source == SIM_SOURCE
    if sim and (args.camera or args.uncalibrated):
        raise ValueError("the sim source has its own intrinsics: drop --camera/--uncalibrated")
    if args.camera_source == ZENOH_SOURCE and args.uncalibrated:
        raise ValueError("a zenoh camera tells its intrinsics (or give --camera): drop --uncalibrated")
    if not sim and args.camera_source != ZENOH_SOURCE and not args.camera and not args.uncalibrated:
        raise ValueError(f"--camera CAMERA.yaml is required for camera source {args.camera_source!r} "
                         "(or --uncalibrated to estimate the focal length)")
    if args.camera and args.uncalibrated:
        raise ValueError("--camera and --uncalibrated exclude each other")
    if args.publish_frames and args.camera_source == ZENOH_SOURCE:
        raise ValueError("--publish-frames with --camera-source zenoh would publish the camera's own frames back")
    if args.publish_frames and args.uncalibrated:
        raise ValueError("--publish-frames needs the intrinsics a Zenoh camera answers: give --camera")
    camera = load_camera_yaml(args.camera) if args.camera else None
    domain = args.ros2_domain
    if domain is None:
        try:
            domain = int(os.environ.get("ROS_DOMAIN_ID") or 0)
        except ValueError:
            raise ValueError(f"ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']!r} is not a domain id") from None
    if args.ros2:
        topic_key(args.ros2_topic, domain, args.ros2_type_hash)
    if not args.lag > 0:
        raise ValueError("--lag must be positive")
    settings = ServiceSettings(max_encoder_age_s=args.max_encoder_age, rate_hz=args.rate, log_every=args.log_every,
                               ros2_topic=args.ros2_topic if args.ros2 else None, ros2_domain_id=domain,
                               ros2_type_hash=args.ros2_type_hash, smoothing=args.smooth,
                               tracking=TrackerConfig(camera_motion=args.camera_motion, lag_s=args.lag),
                               publish_frames=args.publish_frames)
    _sim_camera(args.sim_resolution)
    return camera, settings


def _sim_camera(resolution: str) -> CameraIntrinsics:
    return scene_camera(*image_size(resolution, "--sim-resolution"))
