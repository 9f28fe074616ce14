"""Faults injected into a running fidex deployment, and what the network shows of them.

A Deployment is `fidex demo`'s topology run by hand: a Zenoh router (this process), `fidex sim`,
`fidex actuate --backend sim-world` and `fidex serve --camera-source zenoh` as child processes,
and a commander: `fidex move` runs, one after another, to random targets near the arm's pose.
Any of the four can be SIGKILLed and started again while the arm moves. A Recorder on the router
keeps the arrival time of every state, reading, command, goal and frame, and of every
liveliness change, so tests can check behaviour and scripts/soak.py can measure recoveries.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from fidex_graph.model.robots import Robot, load_robot
from fidex.service import protocol
from fidex.service.actuator.safety import SafetyLimits
from fidex.service.protocol import CommandMessage, ImageHeader, ProtocolError, SimTruthMessage, StateMessage
from fidex.service.zenoh_args import add_zenoh_arguments, zenoh_config
from fidex.tools.demo.processes import Children

ROLES = ("world", "actuator", "estimator", "commander")


@dataclass
class Arrivals:
    """Arrival times (time.monotonic) of one stream's samples, and what they said."""

    times: list[float] = field(default_factory=list)
    values: list = field(default_factory=list)

    def after(self, t: float) -> list[float]:
        return [a for a in self.times if a > t]

    def first_after(self, t: float) -> float | None:
        return next((a for a in self.times if a > t), None)

    def last_before(self, t: float) -> float | None:
        return next((a for a in reversed(self.times) if a <= t), None)


class Recorder:
    """Every sample of the robot's keys the router sees, with its arrival time."""

    def __init__(self, session: zenoh.Session, robot: str):
        self._lock = threading.Lock()
        self.streams: dict[str, Arrivals] = defaultdict(Arrivals)
        keys = {"state": protocol.state_key(robot), "encoders": protocol.encoders_key(robot),
                "command": protocol.command_key(robot), "goal": protocol.sim_goal_key(robot),
                "frame": protocol.camera_image_key(robot)}
        self._entities = [session.declare_subscriber(key, self._recorder(name)) for name, key in keys.items()]
        self._entities.append(session.liveliness().declare_subscriber(protocol.alive_pattern(robot), self._on_alive,
                                                                      history=True))

    def _recorder(self, name: str):
        def record(sample: zenoh.Sample) -> None:
            now = time.monotonic()
            try:
                value = _decode(name, sample)
            except ProtocolError:  # an injected bad sample: kept as such
                value = None
            with self._lock:
                self.streams[name].times.append(now)
                self.streams[name].values.append(value)
        return record

    def _on_alive(self, sample: zenoh.Sample) -> None:
        who = str(sample.key_expr).rsplit("/", 1)[-1]
        kind = "up" if sample.kind == zenoh.SampleKind.PUT else "gone"
        with self._lock:
            self.streams[f"{who} {kind}"].times.append(time.monotonic())

    def __getitem__(self, name: str) -> Arrivals:
        with self._lock:
            stream = self.streams[name]
            return Arrivals(list(stream.times), list(stream.values))

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


def _decode(name: str, sample: zenoh.Sample):
    if name == "state":
        state = StateMessage.from_json(sample.payload.to_bytes())
        return state.seq, state.stamp, time.time()
    if name in ("command", "goal"):
        return CommandMessage.from_json(sample.payload.to_bytes()).targets
    if name == "frame":
        header = ImageHeader.from_json(sample.attachment.to_bytes() if sample.attachment else b"")
        return header.seq, header.stamp
    return None


class Deployment:
    """The four processes on a router of this process; use as a context manager."""

    def __init__(self, out: Path, *, resolution: str = "640x360", fps: float = 5.0, seed: int = 16,
                 robot: str = "so100", secure: Path | None = None):
        self.out = Path(out)
        self.robot: Robot = load_robot(robot)
        self.endpoint = _free_endpoint().replace("tcp/", "tls/" if secure else "tcp/")
        secured = ["--secure", str(Path(secure).resolve())] if secure else []
        parser = argparse.ArgumentParser()
        add_zenoh_arguments(parser, identity="commander")  # the hub, as fidex demo's router is
        self.session = zenoh.open(zenoh_config(parser.parse_args(["-m", "router", "-l", self.endpoint, *secured])))
        self.recorder = Recorder(self.session, self.robot.name)
        self.children = Children(self.out / "logs")
        self._client = ["-m", "client", "-e", self.endpoint, *secured]
        self._args = {"world": ["sim", "--seed", str(seed), "--resolution", resolution, "--fps", str(fps)],
                      "actuator": ["actuate", "--backend", "sim-world"],
                      "estimator": ["serve", "--camera-source", "zenoh"]}
        self.runs: dict[str, int] = defaultdict(int)  # starts per role
        self.current: dict[str, str] = {}  # role -> the child name of its current run
        self.commander = Commander(self)
        self.limits = SafetyLimits.from_robot(self.robot)

    @property
    def client_flags(self) -> list[str]:
        """The Zenoh flags a process connecting to the hub takes."""
        return list(self._client)

    def start(self, role: str) -> float:
        """Start (or start again) one role; the time.monotonic at which it was started."""
        self.runs[role] += 1
        name = role if self.runs[role] == 1 else f"{role}#{self.runs[role]}"
        started = time.monotonic()
        if role == "commander":
            self.commander.start(name)
        else:
            self.children.start(name, [*self._args[role], *self._client])
        self.current[role] = name
        return started

    def kill(self, role: str) -> float:
        """SIGKILL one role's process; the time.monotonic just before the signal."""
        killed = time.monotonic()
        if role == "commander":
            self.commander.kill()
        else:
            self.children.kill(self.current[role])
        return killed

    def check(self) -> None:
        """ChildFailed if a service exited by itself."""
        self.children.check()

    def truth(self) -> SimTruthMessage:
        replies = [r.ok for r in self.session.get(protocol.sim_truth_key(self.robot.name), timeout=5.0)
                   if r.ok is not None]
        if not replies:
            raise RuntimeError("the simulated world did not answer its truth")
        return SimTruthMessage.from_json(replies[0].payload.to_bytes())

    def wait_for(self, stream: str, after: float, timeout_s: float) -> float | None:
        """The first arrival on `stream` after `after` (monotonic s), waiting up to `timeout_s`; None if none."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            first = self.recorder[stream].first_after(after)
            if first is not None:
                return first
            self.check()
            time.sleep(0.02)
        return None

    def tracebacks(self) -> dict[str, int]:
        """Tracebacks per log file (every run of every service, and the commander's moves)."""
        found = {}
        for path in sorted((self.out / "logs").glob("*.log")):
            count = path.read_text(errors="replace").count("Traceback")
            if count:
                found[path.name] = count
        return found

    def rss_mb(self) -> dict[str, float]:
        """Resident memory of each running service (MB)."""
        sizes = {}
        for child in self.children.children:
            try:
                status = Path(f"/proc/{child.process.pid}/status").read_text()
            except OSError:
                continue
            match = re.search(r"VmRSS:\s+(\d+) kB", status)
            if match:
                sizes[child.name.split("#")[0]] = int(match.group(1)) / 1024
        return sizes

    def goals_beyond_limits(self) -> int:
        """Goals on the servo bus outside the joint limits widened by the largest offset accepted (samples
        that are no command at all, such as injected garbage, are not goals)."""
        lower, upper, slack = self.limits.lower, self.limits.upper, self.limits.max_offset_rad
        beyond = 0
        for goal in self.recorder["goal"].values:
            if goal is not None and any(not lower[n] - slack[n] - 1e-9 <= v <= upper[n] + slack[n] + 1e-9
                                   for n, v in goal.items()):
                beyond += 1
        return beyond

    def close(self) -> dict[str, int]:
        self.commander.stop()
        codes = self.children.stop()
        self.recorder.close()
        self.session.close()
        return codes

    def __enter__(self) -> "Deployment":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Commander:
    """`fidex move` to one random target after another, each a small move from the arm's true pose."""

    def __init__(self, deployment: Deployment):
        self._deployment = deployment
        self._rng = np.random.default_rng(7)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._process: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self.moves: list[int] = []  # exit codes of the finished moves

    def start(self, name: str) -> None:
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, args=(name,), name="commander", daemon=True)
        self._thread.start()

    def _run(self, name: str) -> None:
        log_path = self._deployment.out / "logs" / f"{name}.log"
        robot = self._deployment.robot
        while not self._stop.is_set():
            try:
                truth = self._deployment.truth()
            except (RuntimeError, zenoh.ZError, ProtocolError):
                self._stop.wait(0.5)
                continue
            target = {}
            for joint in ("elbow_flex", "wrist_flex"):
                index = robot.model.joint_index(joint)
                lo, hi = robot.model.lower[index] + 0.2, robot.model.upper[index] - 0.2
                target[joint] = float(np.clip(truth.joints[joint] + self._rng.uniform(-0.1, 0.1), lo, hi))
            with self._lock:
                if self._stop.is_set():
                    break
                with open(log_path, "a") as log:
                    self._process = subprocess.Popen(
                        [sys.executable, "-m", "fidex.tools.cli", "move", json.dumps(target), "--tolerance-deg",
                         "0.5", "--max-corrections", "2", *self._deployment.client_flags],
                        stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                        env={**os.environ, "PYTHONUNBUFFERED": "1"})
            code = self._process.wait()
            if code >= 0:
                self.moves.append(code)
            self._stop.wait(0.3)

    def kill(self) -> None:
        """SIGKILL the move under way, and make no more until started again."""
        with self._lock:
            self._stop.set()
            if self._process is not None and self._process.poll() is None:
                self._process.kill()
        if self._thread is not None:
            self._thread.join()

    def stop(self) -> None:
        self.kill()


def _free_endpoint() -> str:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
