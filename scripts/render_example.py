"""Render one synthetic scene of a robot's fiducial boards to a PNG, for a human to look at.

Run from the repository root: python -m scripts.render_example --seed 3 --out /tmp/scene.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from fidex_graph.model.robots import load_robot
from fidex_graph.synthetic.scenes import project_corners, render_scene, sample_scene


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene's random generator")
    parser.add_argument("--out", type=Path, default=Path("scene.png"), help="PNG file to write")
    parser.add_argument("--robot", default="so100", help="robot name in robots/ or a robot folder")
    parser.add_argument("--hide", nargs="*", default=(), help="names of boards to occlude")
    parser.add_argument("--upside-down", action="store_true", help="mount the robot on a ceiling")
    parser.add_argument("--overlay", action="store_true", help="draw the true marker corners in green")
    args = parser.parse_args(argv)

    robot = load_robot(args.robot)
    rng = np.random.default_rng(args.seed)
    scene = sample_scene(robot, rng, hidden_boards=tuple(args.hide), upside_down=args.upside_down)
    image = render_scene(robot, scene, rng)
    if args.overlay:
        for corners in project_corners(robot, scene).values():
            cv2.polylines(image, [np.round(corners * 16).astype(np.int32)], True, (0, 255, 0), 1,
                          cv2.LINE_AA, shift=4)
    if not cv2.imwrite(str(args.out), image):
        raise SystemExit(f"could not write {args.out}")
    print(args.out)


if __name__ == "__main__":
    main()
