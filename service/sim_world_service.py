"""The simulated world as a process of its own (`fidex sim`): one SimWorld shared over Zenoh.

Separate processes then see one arm, as they would a real one: the actuator's `sim-world`
backend drives its servos, `fidex serve --camera-source zenoh` watches its camera, and a demo or
test asks it for the truth.

- Physics runs in real time in a thread of its own: every 1 / physics_hz s of wall time it
  advances the world by the wall time elapsed (at most MAX_STEP_S, so a stall does not become a
  jump) and publishes the servo readings (EncoderMessage, calibrated frame) on
  `fidex/<robot>/sim/servos`. Goals (CommandMessage) on `fidex/<robot>/sim/goal` go straight to
  the servos: this is the bus, the actuator in front of it owns the safety envelope.
- The camera runs in the caller's thread (where the world's OpenGL context lives) at up to
  `fps`: it freezes the state under the physics lock, renders outside it, and publishes raw
  BGR8 frames on `fidex/<robot>/camera/image` with an ImageHeader attachment, holding the
  liveliness token `fidex/<robot>/alive/camera`; `fidex/<robot>/camera/info` answers its
  intrinsics and `fidex/<robot>/sim/truth` the true angles, offsets, camera pose and object poses.
- Several cameras (`cameras`: name -> base_T_camera, all with the world's intrinsics): each is
  rendered from the same captured state, so their frames share one instant and one stamp, and
  published on `fidex/<robot>/camera/<name>/image` with its own info and liveliness token; the
  truth then carries every camera's pose by name.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time

import numpy as np
import zenoh

from fidex.service import protocol
from fidex.service.protocol import CommandMessage, EncoderMessage, ProtocolError, SimTruthMessage
from fidex.service.sim.world import SimWorld, SimWorldError
from fidex.service.zenoh_camera import ZenohCamera

log = logging.getLogger(__name__)

MAX_STEP_S = 0.1  # the most simulated time one physics tick catches up


class SimWorldService:
    """`world` on an open Zenoh session; drive it with run(stop_event). The caller keeps both."""

    def __init__(self, session: zenoh.Session, world: SimWorld, *, fps: float | None = 10.0,
                 physics_hz: float = 100.0, cameras: dict[str, np.ndarray] | None = None):
        if fps is not None and fps <= 0 or physics_hz <= 0:
            raise ValueError("fps and physics_hz must be positive")
        if cameras is not None and not cameras:
            raise ValueError("cameras: name at least one, or None for the world's one camera")
        # None: the world's own camera on the unnamed keys; else each named camera's pose (4x4, m)
        self.cameras = None if cameras is None else {name: np.array(pose, float) for name, pose in cameras.items()}
        self.world = world
        self.fps, self.physics_hz = fps, physics_hz
        self.frames = 0
        self._name = world.robot.name
        self._lock = threading.Lock()  # the world's physics state: stepped, commanded, captured, read
        self._servo_seq = 0
        name = self._name
        with contextlib.ExitStack() as declared:
            def declare(entity):
                declared.callback(entity.undeclare)
                return entity

            self._servos = declare(session.declare_publisher(
                protocol.sim_servos_key(name), encoding=protocol.encoding(EncoderMessage), express=True,
                congestion_control=zenoh.CongestionControl.DROP))
            # (publisher, pose): the world's main camera renders a None pose
            self._publishers = [(ZenohCamera(session, name, world.camera), None)] if self.cameras is None else [
                (ZenohCamera(session, name, world.camera, camera), pose) for camera, pose in self.cameras.items()]
            for publisher, _ in self._publishers:
                declared.callback(publisher.close)
            declare(session.declare_subscriber(protocol.sim_goal_key(name), self._on_goal))
            declare(session.declare_queryable(protocol.sim_truth_key(name), self._answer_truth, complete=True))
            self._declared = declared.pop_all()
        keys = [protocol.camera_image_key(name)] if self.cameras is None else [
            protocol.camera_image_key(name, camera) for camera in self.cameras]
        log.info("simulated %s up: %d camera(s) %dx%d on %s, servos on %s at %g Hz", name, len(keys), world.camera.width,
                 world.camera.height, ", ".join(keys), protocol.sim_servos_key(name), physics_hz)

    # -------------------------------------------------------------- physics thread

    def _physics(self, stop: threading.Event) -> None:
        period = 1.0 / self.physics_hz
        last = time.perf_counter()
        behind_logged = False
        while not stop.wait(period):
            now = time.perf_counter()
            elapsed, last = now - last, now
            if elapsed > MAX_STEP_S and not behind_logged:
                log.warning("physics fell %.0f ms behind real time; it catches up at most %.0f ms per tick",
                            elapsed * 1e3, MAX_STEP_S * 1e3)
                behind_logged = True
            with self._lock:
                self.world.step(min(elapsed, MAX_STEP_S))
                readings = self.world.encoder_readings()
            self._servos.put(EncoderMessage(self._name, time.time(), self._servo_seq, readings).to_json())
            self._servo_seq += 1

    def _on_goal(self, sample: zenoh.Sample) -> None:
        try:
            goal = CommandMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            log.warning("ignored a goal: %s", err)
            return
        if goal.robot != self._name:
            log.warning("ignored goal %d for robot %r (this is %r)", goal.seq, goal.robot, self._name)
            return
        try:
            with self._lock:
                self.world.command(goal.targets)
        except SimWorldError as err:
            log.warning("ignored goal %d: %s", goal.seq, err)

    # -------------------------------------------------------------- queryables

    def _answer_truth(self, query: zenoh.Query) -> None:
        with self._lock:
            world = self.world
            names = world.robot.model.joint_names
            truth = SimTruthMessage(self._name, time.time(), world.time, dict(zip(names, world.link_angles().tolist())),
                                    world.true_offsets,
                                    world.base_T_camera if self.cameras is None else next(iter(self.cameras.values())),
                                    world.base_T_objects() if world.objects else None, self.cameras)
        query.reply(protocol.sim_truth_key(self._name), truth.to_json(), encoding=protocol.encoding(SimTruthMessage))

    # -------------------------------------------------------------- camera, in the caller's thread

    def run(self, stop: threading.Event) -> int:
        """Run the physics and the camera until `stop` is set; the number of frames published."""
        physics = threading.Thread(target=self._physics, args=(stop,), name="sim-physics", daemon=True)
        physics.start()
        period = 1.0 / self.fps if self.fps else 0.0
        due = time.perf_counter()
        try:
            while not stop.wait(max(0.0, due - time.perf_counter())):
                due = max(due + period, time.perf_counter())
                with self._lock:
                    self.world.capture()
                    stamp = time.time()
                for publisher, pose in self._publishers:
                    publisher.publish(self.world.render_captured(pose), stamp)
                self.frames += 1
        finally:
            stop.set()
            physics.join()
        return self.frames

    def close(self) -> None:
        self._declared.close()

    def __enter__(self) -> "SimWorldService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
