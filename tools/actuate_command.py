"""`fidex actuate`: the actuator process, the arm's servos on Zenoh."""

from __future__ import annotations

import argparse
import contextlib
import sys
import threading

import numpy as np

from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.model.robot_model import RobotModelError
from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex_graph.synthetic.scenes import scene_camera
from fidex.service.actuator import BACKENDS, BackendError, DeviceError, SafetyLimits, open_device
from fidex.service.actuator.lerobot_calibration import CalibrationError
from fidex.service.actuator.safety import SafetyConfigError
from fidex.service.actuator_service import ActuatorService, ActuatorSettings
from fidex.service.sim_loading import SimUnavailable, load_sim
from fidex.service.zenoh_args import (DEFAULT_LISTEN, ZenohConfigError, ZenohSessionError, add_zenoh_arguments, open_session,
                               zenoh_config)
from fidex.tools.cli_shell import stop_on_signals

# The private sim world is only read, never rendered, by the actuator: its camera is kept small and cheap.
SIM_IMAGE_SIZE = (320, 180)

EXAMPLES = """
examples:
  fidex actuate --backend sim --no-estimator                    a private simulated arm (nothing renders it)
  fidex actuate --backend sim-world -m client -e tcp/127.0.0.1:7447
                                                                the servos of a running `fidex sim` world
  fidex actuate --backend feetech --port /dev/ttyACM0 --robot-id my_arm
  fidex actuate --backend feetech --port /dev/ttyACM0 --calibration my_arm.json -e tcp/192.168.1.10:7447

Readings go out on fidex/<robot>/encoders in the servos' calibrated frame (not corrected by the
estimator's offsets), commands on fidex/<robot>/command are bounded by the URDF limits, --max-step
and --max-velocity, and the arm holds its position when commands stop for --command-timeout or
the estimator's liveliness token disappears for --estimate-timeout (--no-estimator: never).
By default the actuator connects to tcp/127.0.0.1:7447, where `fidex serve` listens. Ctrl-C or
SIGTERM holds the position and stops. See docs/actuator.md.
"""


DESCRIPTION = ("Own the arm's servos: publish their readings on fidex/<robot>/encoders and apply the "
               "commands on fidex/<robot>/command through the safety envelope.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=sorted(BACKENDS), required=True, help="the device behind the arm")
    parser.add_argument("--port", help="serial port of the servo bus (feetech, lerobot), e.g. /dev/ttyACM0")
    parser.add_argument("--calibration", help="LeRobot calibration JSON of the arm (feetech)")
    parser.add_argument("--robot-id", help="LeRobot robot id, for its calibration at LeRobot's default place")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--rate", type=float, default=ActuatorSettings.rate_hz, metavar="HZ",
                        help="encoder publication rate, >= 50 (default: %(default)s Hz)")
    parser.add_argument("--max-step", type=float, default=SafetyLimits.max_step_rad, metavar="RAD",
                        help="largest move of a target from the present reading (default: %(default)s rad)")
    parser.add_argument("--max-velocity", type=float, default=SafetyLimits.max_velocity_rad_s, metavar="RAD/S",
                        help="largest target speed between commands (default: %(default)s rad/s)")
    parser.add_argument("--command-timeout", type=float, default=SafetyLimits.command_stale_after_s, metavar="S",
                        help="hold after this long without a command (default: %(default)s s)")
    parser.add_argument("--estimate-timeout", type=float, default=SafetyLimits.estimate_stale_after_s, metavar="S",
                        help="hold after the estimator has been gone this long (default: %(default)s s)")
    parser.add_argument("--no-estimator", action="store_true",
                        help="let commands through without a running estimator")
    parser.add_argument("--seed", type=int, default=0, help="sim world seed (default: %(default)s)")
    add_zenoh_arguments(parser, listen=(), connect=DEFAULT_LISTEN, identity="actuator")


def run(args) -> int:
    try:
        robot = load_robot(args.robot)
        limits = SafetyLimits.from_robot(robot, max_step_rad=args.max_step,
                                         max_velocity_rad_s=args.max_velocity,
                                         command_stale_after_s=args.command_timeout,
                                         estimate_stale_after_s=args.estimate_timeout)
        settings = ActuatorSettings(rate_hz=args.rate, watch_estimator=not args.no_estimator)
        config = zenoh_config(args)
        options = _device_options(args)
    except (ValueError, UnknownRobotError, SpecError, RobotModelError, SafetyConfigError, ZenohConfigError) as err:
        print(f"fidex actuate: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = stop_on_signals(stop)
    try:
        with contextlib.ExitStack() as stack:
            try:
                session = stack.enter_context(open_session(config))
            except ZenohSessionError as err:
                print(f"fidex actuate: {err}", file=sys.stderr)
                return 1
            physics = None
            if args.backend == "sim":
                try:
                    world = stack.enter_context(_sim_world(robot, args.seed))
                except SimUnavailable as err:
                    print(f"fidex actuate: {err}", file=sys.stderr)
                    return 1
                options["world"], physics = world, world.step
            elif args.backend == "sim-world":
                options["session"] = session
            try:
                device = open_device(args.backend, robot, **options)
                stack.enter_context(device)
            except (BackendError, CalibrationError, DeviceError) as err:
                print(f"fidex actuate: {err}", file=sys.stderr)
                return 2
            try:
                with ActuatorService(session, robot, device, limits, settings, physics=physics) as service:
                    service.run(stop)
            except DeviceError as err:
                print(f"fidex actuate: {err}", file=sys.stderr)
                return 1
        return 0
    finally:
        restore()


def _device_options(args) -> dict:
    """The open_device options the flags give; open_device refuses those its backend does not take."""
    given = {"port": args.port, "calibration": args.calibration, "robot_id": args.robot_id}
    return {name: value for name, value in given.items() if value is not None}


def _sim_world(robot, seed: int):
    return load_sim().sample_world_at_scale(robot, np.random.default_rng(seed), scene_camera(*SIM_IMAGE_SIZE))
