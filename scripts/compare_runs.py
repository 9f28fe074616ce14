"""Two runs of the estimator benchmark side by side, scene by scene.

    python -m scripts.compare_runs A.jsonl B.jsonl

A and B are `python -m scripts.bench_estimator --frames` files of the same scenes (same
--scenes and --seed) run in two environments, e.g. OpenCV 4.x and 5.x. Prints, as markdown, how
the detections differ (markers found by one run only, the largest corner difference between
markers both found) and, per method, how the estimates differ (answers with another status,
the largest joint difference in rad, the largest camera difference in mm and deg). Exit 2 when
the files do not hold the same scenes.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fidex_graph.model.transforms import invert, rotation_angle


@dataclass
class MethodDifference:
    compared: int = 0  # scenes both runs answered
    status_changed: int = 0
    joint_rad: float = 0.0  # largest |joint_A - joint_B| over scenes and joints
    camera_mm: float = 0.0
    camera_deg: float = 0.0


@dataclass
class Comparison:
    scenes: int
    markers_a: int
    markers_b: int
    only_a: int  # marker detections (scene, id) in A alone
    only_b: int
    corner_px: float  # largest corner difference between detections in both (px)
    methods: dict[str, MethodDifference]


class RunMismatch(ValueError):
    """The two files do not describe the same scenes."""


def read_frames(path: Path) -> list[dict]:
    with Path(path).open() as lines:
        return [json.loads(line) for line in lines if line.strip()]


def compare(a: list[dict], b: list[dict]) -> Comparison:
    if [f["scene"] for f in a] != [f["scene"] for f in b]:
        raise RunMismatch(f"the runs hold different scenes ({len(a)} and {len(b)} records)")
    methods = {name: MethodDifference() for name in a[0]["methods"]} if a else {}
    markers_a = markers_b = only_a = only_b = 0
    corner_px = 0.0
    for fa, fb in zip(a, b):
        ca, cb = fa["corners_px"], fb["corners_px"]
        markers_a, markers_b = markers_a + len(ca), markers_b + len(cb)
        only_a, only_b = only_a + len(ca.keys() - cb.keys()), only_b + len(cb.keys() - ca.keys())
        for marker in ca.keys() & cb.keys():
            corner_px = max(corner_px, float(np.abs(np.subtract(ca[marker], cb[marker])).max()))
        for name, difference in methods.items():
            ea, eb = fa["methods"][name], fb["methods"][name]
            difference.status_changed += ea["status"] != eb["status"]
            if ea["joints_rad"] is None or eb["joints_rad"] is None:
                continue
            difference.compared += 1
            difference.joint_rad = max(difference.joint_rad,
                                       float(np.abs(np.subtract(ea["joints_rad"], eb["joints_rad"])).max()))
            base_T_camera_a, base_T_camera_b = np.array(ea["base_T_camera"]), np.array(eb["base_T_camera"])
            between = invert(base_T_camera_a) @ base_T_camera_b
            # The camera's displacement from the translations themselves: inverting and multiplying
            # leaves ~1e-13 m for two equal poses, as numpy 2.4's matmul rounds.
            displacement = base_T_camera_b[:3, 3] - base_T_camera_a[:3, 3]
            difference.camera_mm = max(difference.camera_mm, float(np.linalg.norm(displacement) * 1e3))
            difference.camera_deg = max(difference.camera_deg, float(np.degrees(rotation_angle(between[:3, :3]))))
    return Comparison(len(a), markers_a, markers_b, only_a, only_b, corner_px, methods)


def markdown(comparison: Comparison, name_a: str, name_b: str) -> str:
    c = comparison
    lines = [f"{c.scenes} scenes; markers found: {c.markers_a} ({name_a}), {c.markers_b} ({name_b}); "
             f"found by one only: {c.only_a} ({name_a}), {c.only_b} ({name_b}); largest corner difference "
             f"{c.corner_px:.2e} px", "",
             "| method | scenes compared | status differs | max joint difference rad | max camera difference mm | "
             "max camera difference deg |", "|---|---|---|---|---|---|"]
    for name, d in c.methods.items():
        lines.append(f"| {name} | {d.compared} | {d.status_changed} | {d.joint_rad:.2e} | {d.camera_mm:.2e} | "
                     f"{d.camera_deg:.2e} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scripts.compare_runs", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("a", type=Path, help="frames file of the first run (bench_estimator --frames)")
    parser.add_argument("b", type=Path, help="frames file of the second run")
    args = parser.parse_args(argv)
    try:
        comparison = compare(read_frames(args.a), read_frames(args.b))
    except (OSError, json.JSONDecodeError, KeyError, RunMismatch) as err:
        print(f"compare_runs: {err}", file=sys.stderr)
        return 2
    print(markdown(comparison, args.a.stem, args.b.stem))
    return 0


if __name__ == "__main__":
    sys.exit(main())
