"""The actuator process behind `fidex actuate`: one ArmDevice on Zenoh.

At `rate_hz` it reads the servos and publishes an EncoderMessage on `fidex/<robot>/encoders`.
Each CommandMessage on `fidex/<robot>/command` passes through safety.safe_command before it
reaches the device; a refused one is logged and nothing is sent. A safety.Watchdog fed by the
command stream and by the estimator's liveliness token (`fidex/<robot>/alive/estimator`) makes
the arm hold its position when either goes quiet: each joint's last target is sent once more, not
its reading, since a servo under load rests short of its target by a steady error (~0.03 rad on
the SO-100's elbow), and the reading as the new target would let the arm sag by that error again.
The service holds the liveliness token `fidex/<robot>/alive/actuator` while it runs.

Frames: readings are published as the device gives them, in its calibrated frame, and command
targets are sent in that same frame; the offsets the estimator publishes (true angle = reading +
offset) are checked and kept (`offsets`), and they place the URDF's limits, which bound true
angles, in that frame (SafetyLimits.in_calibrated_frame). They change neither readings nor
targets: the estimator estimates them against these very readings, and a commander converts
true angles itself (docs/protocol.md, docs/actuator.md).

Time: wire stamps are UNIX seconds (time.time()); staleness and command intervals are measured
on `clock` (time.monotonic by default), in seconds.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from fidex_graph.model.robots import Robot
from fidex.service import protocol
from fidex.service.actuator import ArmDevice, DeviceError, SafetyLimits, Watchdog, check_offsets, safe_command
from fidex.service.protocol import CommandMessage, EncoderMessage, OffsetsMessage, ProtocolError

log = logging.getLogger(__name__)

MIN_RATE_HZ = 50.0  # the estimator pairs images with readings at most 0.1 s old (docs/protocol.md)


@dataclass(frozen=True)
class ActuatorSettings:
    rate_hz: float = 100.0  # encoder read and publication rate (Hz), at least MIN_RATE_HZ
    watch_estimator: bool = True  # hold while the estimator's liveliness token is absent

    def __post_init__(self):
        if not (math.isfinite(self.rate_hz) and self.rate_hz >= MIN_RATE_HZ):
            raise ValueError(f"rate {self.rate_hz} Hz: the encoders must be published at >= {MIN_RATE_HZ:g} Hz")


class ActuatorService:
    """Publishes the device's readings and forwards safe commands to it; use as a context manager.

    `device` must be connected. `physics`, for a simulated arm, is called each step with the
    seconds of `clock` time since the previous step, before the servos are read.
    """

    def __init__(self, session: zenoh.Session, robot: Robot, device: ArmDevice, limits: SafetyLimits,
                 settings: ActuatorSettings = ActuatorSettings(), physics: Callable[[float], None] | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.robot = robot
        self.settings = settings
        self._session = session
        self._device = device
        self._limits = limits
        self._physics = physics
        self._clock = clock
        self._watchdog = Watchdog(limits.command_stale_after_s,
                                  limits.estimate_stale_after_s if settings.watch_estimator else math.inf)
        # Zenoh's callback threads and the read loop share the device, the latest reading and the hold state.
        self._lock = threading.Lock()
        self._seq = 0
        self._last_step_s: float | None = None
        self._last_sent_s: float | None = None
        self._estimator_alive = False
        self._holding = True  # connect() leaves the servos holding their present position
        self._device_error: str | None = None  # why the last read failed; None while the device answers
        self.offsets: dict[str, float] = {}  # rad, the latest accepted estimator offsets, per joint
        with self._lock:
            self._reading = device.read()
        self._targets = dict(self._reading)  # rad, every joint's latest target: connect() holds the present position
        name = robot.name
        with contextlib.ExitStack() as declared:
            self._publisher = session.declare_publisher(
                protocol.encoders_key(name), encoding=protocol.encoding(EncoderMessage), express=True,
                congestion_control=zenoh.CongestionControl.DROP)
            declared.callback(self._publisher.undeclare)
            declared.callback(session.declare_subscriber(protocol.command_key(name), self._on_command).undeclare)
            declared.callback(session.declare_subscriber(protocol.offsets_key(name), self._on_offsets).undeclare)
            declared.callback(session.liveliness().declare_subscriber(
                protocol.estimator_alive_key(name), self._on_estimator, history=True).undeclare)
            declared.callback(session.liveliness().declare_token(protocol.actuator_alive_key(name)).undeclare)
            self._declared = declared.pop_all()
        log.info("actuator for %s up: publishing %s at %g Hz", name, protocol.encoders_key(name), settings.rate_hz)

    # -------------------------------------------------------------- the read loop

    def step(self) -> EncoderMessage | None:
        """Advance the physics (sim), read the servos, publish the reading, hold if the watchdog says so.

        A device that fails to read (a bus unplugged, a simulated world restarting) is said once and
        retried every step; nothing is published and no command passes meanwhile (None is returned),
        and the arm is held where it is as soon as the device answers again.
        """
        with self._lock:
            now = self._clock()
            if self._physics is not None and self._last_step_s is not None:
                self._physics(now - self._last_step_s)
            self._last_step_s = now
            stamp = time.time()
            try:
                self._reading = self._device.read()
            except DeviceError as err:
                if self._device_error is None:
                    log.error("the device stopped answering (%s): no readings, no commands until it does", err)
                self._device_error = str(err)
                return None
            if self._device_error is not None:
                self._device_error = None
                # The arm may have been moved or powered down meanwhile: hold where it is now.
                self._targets = dict(self._reading)
                self._hold("the device answers again: holding position", logging.WARNING)
            message = EncoderMessage(self.robot.name, stamp, self._seq, self._reading)
            self._seq += 1
            if self._estimator_alive:
                self._watchdog.estimate_received(now)
            reasons = self._watchdog.hold_reasons(now)
            if reasons and not self._holding:
                self._hold(f"holding position: {'; '.join(reasons)}")
        self._publisher.put(message.to_json())
        return message

    def run(self, stop_event: threading.Event) -> int:
        """Step at `rate_hz` until `stop_event` is set; the number of readings published."""
        period = 1.0 / self.settings.rate_hz
        due = time.perf_counter()
        done = 0
        while not stop_event.wait(max(0.0, due - time.perf_counter())):
            due = max(due + period, time.perf_counter() - period)  # after a stall, catch up by one step, not more
            done += self.step() is not None
        return done

    def _hold(self, why: str, level: int = logging.WARNING) -> None:
        """Send every joint's latest target again (lock held)."""
        try:
            self._device.send(self._targets)
        except DeviceError as err:  # the next step reads again, and holds once the device answers
            log.error("could not hold position: %s", err)
            self._device_error = str(err)
            return
        self._holding = True
        self._last_sent_s = None
        log.log(level, "%s", why)

    # -------------------------------------------------------------- Zenoh's callback threads

    def _on_command(self, sample: zenoh.Sample) -> None:
        try:
            command = CommandMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            log.warning("rejected command (not decodable): %s", err)
            return
        if command.robot != self.robot.name:
            log.warning("rejected command %d: it is for robot %r, this is %r", command.seq, command.robot,
                        self.robot.name)
            return
        with self._lock:
            now = self._clock()
            self._watchdog.command_received(now)
            if self._estimator_alive:
                self._watchdog.estimate_received(now)
            reasons = self._watchdog.hold_reasons(now)
            if self._device_error is not None:
                reasons.append(f"the device is not answering ({self._device_error})")
            if reasons:
                log.warning("rejected command %d: holding (%s)", command.seq, "; ".join(reasons))
                return
            # Without a previous command the step bound alone limits the move.
            dt = self._limits.command_stale_after_s if self._last_sent_s is None else now - self._last_sent_s
            limits = self._limits.in_calibrated_frame(self.offsets)
            safe = safe_command(command.targets, self._reading, limits, max(dt, 1e-9))
            if safe.rejected:
                log.warning("rejected command %d: %s", command.seq, "; ".join(safe.rejected))
                return
            try:
                self._device.send(safe.sent)
            except (DeviceError, ValueError) as err:
                log.error("command %d not sent: %s", command.seq, err)
                return
            self._targets.update(safe.sent)
            self._last_sent_s = now
            self._holding = False

    def _on_offsets(self, sample: zenoh.Sample) -> None:
        try:
            message = OffsetsMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            log.warning("ignored offsets: %s", err)
            return
        self._keep_offsets(message)

    def _fetch_offsets(self) -> None:
        """Ask a newly seen estimator for the offsets it published before this process listened."""
        try:
            replies = list(self._session.get(protocol.calibrate_key(self.robot.name), timeout=5.0))
        except zenoh.ZError as err:  # the session closed meanwhile
            log.debug("no offsets fetched: %s", err)
            return
        for reply in replies:
            if reply.ok is not None:  # an error reply: no frame with readings yet; publications follow
                try:
                    self._keep_offsets(OffsetsMessage.from_json(reply.ok.payload.to_bytes()))
                except ProtocolError as err:
                    log.warning("ignored the estimator's offsets: %s", err)

    def _keep_offsets(self, message: OffsetsMessage) -> None:
        if message.robot != self.robot.name:
            return
        check = check_offsets(message.offsets, self._limits)
        for reason in check.rejected:
            log.warning("ignored offset %d: %s", message.seq, reason)
        self.offsets = {**self.offsets, **check.accepted}

    def _on_estimator(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self._estimator_alive = alive
            if alive:
                self._watchdog.estimate_received(self._clock())
        log.info("estimator %s", "up" if alive else "gone")
        if alive:  # a blocking get has no place in Zenoh's callback thread
            threading.Thread(target=self._fetch_offsets, name="fetch offsets", daemon=True).start()

    # -------------------------------------------------------------- lifetime

    def close(self) -> None:
        """Hold position, then undeclare everything; the caller disconnects the device."""
        try:
            with self._lock:
                self._reading = self._device.read()
                self._hold(f"actuator for {self.robot.name} stopping after {self._seq} readings: "
                           "holding position", logging.INFO)
        except DeviceError as err:
            log.warning("actuator for %s stopping; could not hold position: %s", self.robot.name, err)
        finally:
            self._declared.close()

    def __enter__(self) -> "ActuatorService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
