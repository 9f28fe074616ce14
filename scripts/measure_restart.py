"""Time a restarted estimator: process start to its liveliness token and to its first state.

    python -m scripts.measure_restart [--runs N] [--resolution WxH] [--fps F]

The deployment of scripts.fault_drills (a simulated world publishing camera frames on Zenoh, the
sim actuator, all on a router of this process); the estimator (`fidex serve --camera-source
zenoh`) is started, waited for and SIGKILLed `--runs` times while the others keep running, as
after a crash. Prints a markdown table per run and the medians: seconds from the process's
start to its `alive` token and to the first state a subscriber receives. docs/reliability.md
keeps a run's table.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from scripts.fault_drills import Deployment

FIRST_STATE_TIMEOUT_S = 120.0


def measure(runs: int, resolution: str, fps: float, out: Path, say) -> list[dict]:
    rows = []
    with Deployment(out, resolution=resolution, fps=fps) as deployment:
        deployment.start("world")
        deployment.start("actuator")
        if deployment.wait_for("frame", 0.0, FIRST_STATE_TIMEOUT_S) is None:
            raise RuntimeError("the simulated world published no frame")
        for run in range(runs):
            started = deployment.start("estimator")
            first = deployment.wait_for("state", started, FIRST_STATE_TIMEOUT_S)
            if first is None:
                raise RuntimeError(f"run {run + 1}: the estimator published no state within {FIRST_STATE_TIMEOUT_S:g} s")
            alive = deployment.recorder["estimator up"].first_after(started)
            rows.append({"alive_s": None if alive is None else alive - started, "first_state_s": first - started})
            say(f"run {run + 1}/{runs}: first state {first - started:.2f} s after start")
            deployment.kill("estimator")
            deployment.wait_for("estimator gone", started, 10)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| run | alive token (s) | first state (s) |", "|---|---|---|"]
    for k, row in enumerate(rows, 1):
        alive = "-" if row["alive_s"] is None else f"{row['alive_s']:.2f}"
        lines.append(f"| {k} | {alive} | {row['first_state_s']:.2f} |")
    alive = [r["alive_s"] for r in rows if r["alive_s"] is not None]
    lines.append(f"| median | {statistics.median(alive):.2f} | {statistics.median(r['first_state_s'] for r in rows):.2f} |"
                 if alive else f"| median | - | {statistics.median(r['first_state_s'] for r in rows):.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5, help="estimator starts (default: %(default)s)")
    parser.add_argument("--resolution", default="1280x720", help="the camera's WxH (default: %(default)s)")
    parser.add_argument("--fps", type=float, default=30.0, help="the camera's frame rate (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    with tempfile.TemporaryDirectory() as out:
        rows = measure(args.runs, args.resolution, args.fps, Path(out), lambda line: print(line, file=sys.stderr))
    load = os.getloadavg()[0]
    print(f"{args.runs} estimator starts, camera {args.resolution} at {args.fps:g} fps; {platform.machine()}, "
          f"Python {platform.python_version()}, {os.cpu_count()} cores, load {load:.1f}, "
          f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
