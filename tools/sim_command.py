"""`fidex sim`: the simulated SO-100 as its own process, its camera and servos on Zenoh."""

from __future__ import annotations

import argparse
import logging
import sys
import threading

import numpy as np

from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.model.grasping import GraspError
from fidex_graph.model.objects import load_objects
from fidex_graph.model.robot_model import RobotModelError
from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex_graph.synthetic.scenes import scene_camera
from fidex.service.sim_loading import SimUnavailable, load_sim
from fidex.service.zenoh_args import ZenohSessionError, add_zenoh_arguments, open_session, zenoh_config
from fidex.tools.cli_shell import image_size, stop_on_signals

DEFAULT_SEED = 16  # a world whose camera sees all six boards (as `fidex estimate --demo`'s)

EXAMPLES = """
examples:
  fidex sim                                   the world, listening on tcp/127.0.0.1:7447
  fidex actuate --backend sim-world           its servos behind the actuator's safety envelope
  fidex serve --camera-source zenoh -l tcp/127.0.0.1:7448 -e tcp/127.0.0.1:7447
                                              the estimator watching its camera
  fidex sim --seed 3 --resolution 640x360 --fps 15
  fidex sim --objects puck,cube               objects on the table (--objects all: every shipped one)
  fidex sim --cameras 2                       two cameras 90 degrees apart, on fidex/so100/camera/cam0/image
                                              and fidex/so100/camera/cam1/image

One world (a seed fixes its faults, scene and start pose) shared by every process: frames on
fidex/<robot>/camera/image (raw BGR8, docs/protocol.md), intrinsics from fidex/<robot>/camera/info,
the servo bus on fidex/<robot>/sim/servos and fidex/<robot>/sim/goal, and the ground truth from
fidex/<robot>/sim/truth. With --cameras N > 1, the cameras are named cam0 ... and each has its own
fidex/<robot>/camera/<name>/image and .../info (cam0 is the seed's camera, the others stand 90 degrees
apart around the arm, all rendered from one instant with one stamp; rendering takes N times as long).
Physics runs in real time. Ctrl-C or SIGTERM stops it.
"""


DESCRIPTION = ("Simulate the SO-100 with its faults in real time and put its camera and servos on Zenoh, "
               "so `fidex serve` and `fidex actuate` in other processes share one arm.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="world seed (default: %(default)s)")
    parser.add_argument("--resolution", default="1280x720", metavar="WxH",
                        help="image size; the focal length and the camera distance scale with the width "
                             "(default: %(default)s)")
    parser.add_argument("--fps", type=float, default=10.0,
                        help="frame-rate cap (default: %(default)s; rendering 1280x720 on the CPU takes ~0.17 s)")
    parser.add_argument("--physics-rate", type=float, default=100.0, metavar="HZ",
                        help="physics ticks and servo readings per second (default: %(default)s)")
    parser.add_argument("--cameras", type=int, default=1, metavar="N",
                        help="cameras around the arm, 90 degrees apart in azimuth (default: %(default)s, on "
                             "fidex/<robot>/camera/image; N > 1: named cam0, cam1, ..., each on "
                             "fidex/<robot>/camera/<name>/image)")
    parser.add_argument("--objects", default="", metavar="NAMES",
                        help="objects on the table, comma-separated names under robots/objects/ or paths, or 'all' "
                             "(default: none); their true poses come with the truth")
    add_zenoh_arguments(parser, identity="world")


def run(args) -> int:
    try:
        robot = load_robot(args.robot)
        camera = scene_camera(*image_size(args.resolution, "--resolution"))
        if args.fps <= 0 or args.physics_rate < 50:
            raise ValueError("--fps must be positive and --physics-rate at least 50 Hz (the encoders' rate)")
        if args.cameras < 1:
            raise ValueError(f"--cameras must be 1 or more, not {args.cameras}")
        config = zenoh_config(args)
        objects = load_objects(args.objects, robot)
    except (ValueError, UnknownRobotError, SpecError, RobotModelError) as err:
        print(f"fidex sim: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = stop_on_signals(stop)
    try:
        try:
            sim = load_sim()
            world = sim.sample_world_at_scale(robot, np.random.default_rng(args.seed), camera, objects=objects)
            # the extra cameras from a stream of their own: the seed's world stays the one it always was
            cameras = None if args.cameras == 1 else sim.camera_ring(world, np.random.default_rng([args.seed, 1]),
                                                                      args.cameras)
        except SimUnavailable as err:
            print(f"fidex sim: {err}", file=sys.stderr)
            return 1
        except (sim.PlacementError, GraspError) as err:  # nowhere to put the objects, or an arm that cannot grasp
            print(f"fidex sim: {err}", file=sys.stderr)
            return 2
        from fidex.service.sim_world_service import SimWorldService  # with MuJoCo, now loaded
        with world:
            try:
                session = open_session(config)
            except ZenohSessionError as err:
                print(f"fidex sim: {err}", file=sys.stderr)
                return 1
            with session, SimWorldService(session, world, fps=args.fps, physics_hz=args.physics_rate,
                                                  cameras=cameras) as service:
                frames = service.run(stop)
        logging.getLogger(__name__).info("simulated %s stopped after %d frames", robot.name, frames)
        return 0
    finally:
        restore()
