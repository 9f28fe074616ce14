"""Open an arm device by backend name; each backend's modules are imported only when it is chosen.

The feetech and lerobot backends read LeRobot's angles; open_device returns them through the
robot's `[lerobot]` map (fidex.service.actuator.urdf_frame), in the URDF's frame like the others.

- feetech: port; calibration (a LeRobot calibration file) or robot_id (LeRobot's robot id, for its
  file at LeRobot's default place); baudrate; write_calibration (write the file into the servos);
  reply_timeout_ms.
- lerobot: port; robot_id; calibration_dir.
- sim: world (a fidex.service.sim.SimWorld, in this process).
- sim-world: session (an open Zenoh session on which a `fidex sim` world runs); connect_timeout_s.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from pathlib import Path

from fidex_graph.model.robots import Robot
from fidex.service.actuator.device import ArmDevice
from fidex.service.actuator.lerobot_calibration import calibration_path, load_calibration
from fidex.service.actuator.urdf_frame import InUrdfFrame


class BackendError(ValueError):
    """No such backend, or options it cannot take."""


def _feetech(robot: Robot, *, port: str, calibration: str | Path | None = None, robot_id: str | None = None,
             baudrate: int | None = None, write_calibration: bool = False,
             reply_timeout_ms: float | None = None) -> ArmDevice:
    try:
        from fidex.service.actuator.feetech import DEFAULT_BAUDRATE, DEFAULT_REPLY_TIMEOUT_MS, FeetechArm
    except ModuleNotFoundError as err:
        raise BackendError(f"the feetech backend needs {err.name}, which is not installed: "
                           f"pip install 'fidex[feetech]'") from None

    if (calibration is None) == (robot_id is None):
        raise BackendError("feetech: give exactly one of calibration (a file) and robot_id (LeRobot's robot id)")
    path = Path(calibration) if calibration is not None else calibration_path(robot_id)
    return _in_urdf_frame(robot, "feetech", FeetechArm(
        port, load_calibration(path), robot.facts.motor_ids, baudrate=baudrate or DEFAULT_BAUDRATE,
        write_calibration=write_calibration, reply_timeout_ms=reply_timeout_ms or DEFAULT_REPLY_TIMEOUT_MS))


def _lerobot(robot: Robot, *, port: str, robot_id: str, calibration_dir: str | Path | None = None) -> ArmDevice:
    from fidex.service.actuator.lerobot_backend import so_follower_arm

    return _in_urdf_frame(robot, "lerobot", so_follower_arm(port, robot_id, robot.facts.motor_ids,
                                                            None if calibration_dir is None else Path(calibration_dir)))


def _in_urdf_frame(robot: Robot, backend: str, device: ArmDevice) -> ArmDevice:
    if robot.facts.lerobot_map is None:
        raise BackendError(f"backend {backend!r} reads LeRobot's angles, and {robot.name}'s robot.toml has no "
                           "[lerobot] map to turn them into the URDF's (docs/robot-toml.md)")
    return InUrdfFrame(device, robot.facts.lerobot_map)


def _sim(robot: Robot, *, world) -> ArmDevice:
    from fidex.service.actuator.sim_backend import SimArm

    return SimArm(world)


def _sim_world(robot: Robot, *, session, connect_timeout_s: float = 10.0) -> ArmDevice:
    from fidex.service.actuator.sim_world_backend import SimWorldArm

    return SimWorldArm(session, robot.name, robot.model.joint_names, connect_timeout_s)


BACKENDS: dict[str, Callable[..., ArmDevice]] = {"feetech": _feetech, "lerobot": _lerobot, "sim": _sim,
                                                 "sim-world": _sim_world}


def open_device(backend: str, robot: Robot, **options) -> ArmDevice:
    """The (not yet connected) device of `backend` for `robot` (fidex_graph.model.robots.Robot), built from
    the backend's `options`; BackendError for an unknown backend, bad options, or a device whose
    joints are not the robot's."""
    factory = BACKENDS.get(backend)
    if factory is None:
        raise BackendError(f"unknown actuator backend {backend!r} (available: {', '.join(BACKENDS)})")
    try:
        inspect.signature(factory).bind(robot, **options)
    except TypeError as error:
        takes = ", ".join(name for name in inspect.signature(factory).parameters if name != "robot")
        raise BackendError(f"backend {backend!r}: {error} (it takes {takes})") from None
    device = factory(robot, **options)
    if device.joint_names != robot.model.joint_names:
        raise BackendError(f"backend {backend!r} drives joints {device.joint_names}, but {robot.name} has "
                           f"{robot.model.joint_names}")
    return device
