"""How well one image places the objects: MuJoCo renders of the arm with objects on its table.

    python -m scripts.measure_objects [--views N] [--seed K] [--objects puck,cube]

Each view is a seeded `sample_world` (the camera 30-60 cm from the workspace, the objects where
the world places them: in view, clear of the arm) rendered at 1280x720 and estimated with the
encoder readings by `FramePipeline(objects=...)`. Prints a markdown table per object: views it
was seen in, median and p90 position and rotation error against the world's truth, and the share
of pose coordinates (3 rotation, 3 translation, in the object frame's tangent) within 3 of the
reported sigmas. docs/objects.md keeps a run's table.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import gtsam
import numpy as np

from fidex_graph.model.objects import load_objects
from fidex_graph.model.robots import load_robot
from fidex_graph.solve.pipeline import FramePipeline
from fidex.service.sim_loading import load_sim


def measure(views: int, seed: int, names: str, say) -> dict[str, list[tuple[float, float, np.ndarray]]]:
    """Per object: (position error m, rotation error rad, errors over sigmas (6,)) of each view it was seen in."""
    robot = load_robot("so100")
    objects = load_objects(names, robot)
    sim = load_sim()
    out = {spec.name: [] for spec in objects}
    for view in range(views):
        with sim.sample_world(robot, np.random.default_rng([seed, view]), objects=objects) as world:
            image, readings, truth = world.render(), world.encoder_readings(), world.base_T_objects()
            camera = world.camera
        estimate = FramePipeline(robot, camera, objects=objects).process(image, readings).estimate
        for name, located in estimate.objects.items():
            error = gtsam.Pose3.Logmap(gtsam.Pose3(truth[name]).between(gtsam.Pose3(located.base_T_object)))
            out[name].append((float(np.linalg.norm(located.base_T_object[:3, 3] - truth[name][:3, 3])),
                              float(np.linalg.norm(error[:3])), error / np.sqrt(np.diag(located.covariance))))
        say(f"view {view + 1}/{views}: {', '.join(sorted(estimate.objects)) or 'no object seen'}")
    return out


def table(results: dict[str, list[tuple[float, float, np.ndarray]]], views: int) -> str:
    lines = ["| object | seen in views | position median / p90 (mm) | rotation median / p90 (deg) | within 3σ |",
             "|---|---|---|---|---|"]
    for name, rows in sorted(results.items()):
        if not rows:
            lines.append(f"| {name} | 0 of {views} | - | - | - |")
            continue
        position = np.array([r[0] for r in rows]) * 1e3
        rotation = np.degrees([r[1] for r in rows])
        within = np.mean(np.abs(np.array([r[2] for r in rows])) <= 3)
        lines.append(f"| {name} | {len(rows)} of {views} | {np.median(position):.2f} / {np.percentile(position, 90):.2f} "
                     f"| {np.median(rotation):.2f} / {np.percentile(rotation, 90):.2f} | {within:.1%} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--views", type=int, default=20, help="rendered views (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the views (default: %(default)s)")
    parser.add_argument("--objects", default="all", help="objects on the table (default: %(default)s)")
    args = parser.parse_args(argv)
    if args.views < 1:
        parser.error("--views must be at least 1")
    started = time.time()
    results = measure(args.views, args.seed, args.objects, lambda line: print(line, file=sys.stderr))
    print(f"{args.views} views, seed {args.seed}; {platform.machine()}, Python {platform.python_version()}, "
          f"{os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}, {time.time() - started:.0f} s, "
          f"{time.strftime('%Y-%m-%d %H:%M', time.gmtime())} UTC\n")
    print(table(results, args.views))
    return 0


if __name__ == "__main__":
    sys.exit(main())
