"""The demo's child processes: `fidex sim`, `fidex actuate`, `fidex serve`, each a real CLI run.

Each child runs in a session of its own (a Ctrl-C at the terminal reaches only the demo, which
then stops the children in order), logs to a file in the output folder, and is stopped with
SIGINT, then SIGTERM, then SIGKILL, each after a grace period. Should the demo itself die
without stopping them (SIGKILL), each child gets SIGTERM from the kernel
(fidex.tools.parent_watch) rather than running on as an orphan.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from fidex.tools.parent_watch import EXIT_WITH_PARENT

GRACE_S = 5.0  # per signal, before the next harder one


class ChildFailed(RuntimeError):
    """A child exited while the demo still needed it."""


@dataclass
class Child:
    name: str  # what it is to the demo: world, actuator, estimator
    command: str  # the fidex subcommand it runs
    argv: list[str]
    log_path: Path
    process: subprocess.Popen | None = None

    def tail(self, lines: int = 5) -> str:
        try:
            text = self.log_path.read_text(errors="replace").strip().splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


class Children:
    """Start children in order, check they still run, stop them in reverse order."""

    def __init__(self, log_dir: Path):
        self._log_dir = log_dir
        self.children: list[Child] = []

    def start(self, name: str, fidex_args: list[str]) -> Child:
        self._log_dir.mkdir(parents=True, exist_ok=True)
        child = Child(name, fidex_args[0], [sys.executable, "-m", "fidex.tools.cli", "-v", *fidex_args],
                      self._log_dir / f"{name}.log")
        env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "PYTHONUNBUFFERED": "1",
               EXIT_WITH_PARENT: str(os.getpid())}
        with open(child.log_path, "w") as log:
            child.process = subprocess.Popen(child.argv, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                             env=env, start_new_session=True)
        self.children.append(child)
        return child

    def check(self) -> None:
        """ChildFailed naming the first child that has exited, with the end of its log."""
        for child in self.children:
            code = child.process.poll()
            if code is not None:
                raise ChildFailed(f"`fidex {child.command}` ({child.name}) exited with code {code}; "
                                  f"its log {child.log_path} ends:\n{child.tail()}")

    def kill(self, name: str) -> int:
        """SIGKILL one child (a fault, as a crash or a power cut would be) and forget it; its exit code."""
        child = next(c for c in self.children if c.name == name)
        child.process.kill()
        self.children.remove(child)
        return child.process.wait()

    def stop(self) -> dict[str, int]:
        """Stop every child, newest first; exit codes by name (negative: killed by that signal)."""
        codes = {}
        for child in reversed(self.children):
            codes[child.name] = _stop(child.process)
        self.children.clear()
        return codes


def _stop(process: subprocess.Popen) -> int:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if process.poll() is not None:
            break
        process.send_signal(sig)
        try:
            process.wait(GRACE_S)
        except subprocess.TimeoutExpired:
            continue
    return process.wait()
