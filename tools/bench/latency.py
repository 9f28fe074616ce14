"""Latency of the running services on loopback: one simulated arm, the actuator and the estimator.

The actuator (sim backend, 100 Hz) and the estimator (sim source, 1280x720) share one
in-process world, each on its own Zenoh session, so the encoder readings the estimator fuses
belong to the arm it sees; a third session subscribes like any outside program would.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import numpy as np
import zenoh

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.model.robots import Robot
from fidex.service import protocol
from fidex.service.actuator import SafetyLimits
from fidex.service.actuator.sim_backend import SimArm
from fidex.service.actuator_service import ActuatorService, ActuatorSettings
from fidex.service.estimator_service import EstimatorService
from fidex.service.frame_sources import SimSource
from fidex.service.protocol import StateMessage

ENCODER_RATE_HZ = 100.0


def _session(listen: list[str], connect: list[str]) -> zenoh.Session:
    config = zenoh.Config()
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    return zenoh.open(config)


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def latency(robot: Robot, seed: int, frames: int, progress) -> dict:
    """Medians (and p90) over `frames` estimator frames, in ms; the encoder rate seen outside, in Hz."""
    # Peers do not route for each other: the outside session connects to both services.
    estimator_endpoint, actuator_endpoint = _free_endpoint(), _free_endpoint()
    states: list[tuple[float, StateMessage]] = []
    encoder_arrivals: list[float] = []
    stop = threading.Event()
    with _session([estimator_endpoint], []) as estimator_session, \
            _session([actuator_endpoint], [estimator_endpoint]) as actuator_session, \
            _session([], [estimator_endpoint, actuator_endpoint]) as outside, \
            SimSource(robot, np.random.default_rng([seed, 5])) as source:
        arm = SimArm(source.world)
        arm.connect()
        # Kept in names: a subscriber that is garbage-collected stops receiving.
        state_subscriber = outside.declare_subscriber(protocol.state_key(robot.name), lambda sample: states.append(
            (time.time(), StateMessage.from_json(sample.payload.to_bytes()))))
        encoder_subscriber = outside.declare_subscriber(protocol.encoders_key(robot.name),
                                                        lambda sample: encoder_arrivals.append(time.perf_counter()))
        with ActuatorService(actuator_session, robot, arm, SafetyLimits.from_robot(robot),
                             ActuatorSettings(rate_hz=ENCODER_RATE_HZ, watch_estimator=False)) as actuator, \
                EstimatorService(estimator_session, robot, source, config=EstimatorConfig.for_robot(robot)) as estimator:
            worker = threading.Thread(target=actuator.run, args=(stop,), daemon=True)
            worker.start()
            time.sleep(0.5)  # let the readings start flowing
            for index in range(frames):
                estimator.step()
                progress("latency", index + 1, frames)
            time.sleep(0.2)  # the last states still in flight
            stop.set()
            worker.join(timeout=5)
        state_subscriber.undeclare()
        encoder_subscriber.undeclare()
    published = [message.frame_latency_ms for _, message in states]
    delivered = [(arrival - (message.stamp + message.frame_latency_ms / 1e3)) * 1e3 for arrival, message in states]
    encoder = [message.encoder_latency_ms for _, message in states if message.encoder_latency_ms is not None]
    span = encoder_arrivals[-1] - encoder_arrivals[0] if len(encoder_arrivals) > 1 else float("nan")
    return {"image_to_state_published_ms": _median(published), "image_to_state_published_p90_ms": _p90(published),
            "state_delivery_ms": _median(delivered), "encoder_to_estimator_ms": _median(encoder),
            "encoder_to_estimator_p90_ms": _p90(encoder),
            "encoder_rate_hz": (len(encoder_arrivals) - 1) / span if span > 0 else None,
            "frames": len(states), "frames_with_encoders": len(encoder)}


def _median(values) -> float | None:
    return float(np.median(values)) if values else None


def _p90(values) -> float | None:
    return float(np.percentile(values, 90)) if values else None
