"""`fidex design`: propose an exoskeleton.toml for an arm from its URDF and meshes (fidex_graph.design)."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

EXAMPLES = """
examples:
  fidex design --robot so101 --out so101_exoskeleton.toml
  fidex design --robot path/to/my_arm --out my_arm/exoskeleton.toml --views 500
  fidex design --robot so100 --out /tmp/so100.toml        compared with robots/so100/exoskeleton.toml

The folder needs one URDF (with visual meshes) and robot.toml (docs/robot-toml.md). When it also
holds an exoskeleton.toml, that layout is scored on the same views and printed beside the design.
The figures are Cramér–Rao bounds of the joint angles from the corners alone (no encoders), over
views drawn as the simulated scenes draw them. docs/design.md says how the boards are chosen.
"""


DESCRIPTION = ("Find flat places on each link's mesh that fit a board and clear the neighbouring links over "
               "the joints' working range, then choose one board per link that makes every joint best "
               "observed (Cramér–Rao bound) over a sphere of simulated camera views.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fidex_graph.design import DesignSettings

    defaults = DesignSettings()
    parser.add_argument("--robot", required=True,
                        help="robot name under robots/ or a folder with a URDF and robot.toml")
    parser.add_argument("--out", type=Path, required=True, metavar="FILE", help="the exoskeleton.toml to write")
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    parser.add_argument("--views", type=int, default=defaults.views, help="simulated views (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults.seed, help="seed of the views (default: %(default)s)")
    parser.add_argument("--dictionary", default=defaults.dictionary, help="ArUco dictionary (default: %(default)s)")
    parser.add_argument("--focal", type=float, default=defaults.focal_px, metavar="PX",
                        help="the camera's focal length (default: %(default)s px at 1280x720)")
    parser.add_argument("--far", type=float, default=defaults.distance_m[1], metavar="M",
                        help="the farthest working distance (default: %(default)s m)")
    parser.add_argument("--min-marker-px", type=float, default=defaults.min_marker_px, metavar="PX",
                        help="a marker spans at least this at --far (default: %(default)s px)")


def run(args) -> int:
    from dataclasses import replace

    from fidex_graph.model.exoskeleton import SpecError, spec_toml
    from fidex_graph.design import DesignError, DesignSettings, design_layout, evaluate_spec
    from fidex_graph.model.meshes import MeshError, load_link_meshes
    from fidex_graph.model.robot_facts import RobotFactsError
    from fidex_graph.model.robot_model import RobotModelError
    from fidex_graph.model.robots import UnknownRobotError, load_bare_robot, load_robot

    start = time.perf_counter()
    try:
        if args.out.exists() and not args.force:
            raise ValueError(f"{args.out} exists (--force overwrites it)")
        defaults = DesignSettings()
        settings = DesignSettings(dictionary=args.dictionary, focal_px=args.focal, views=args.views, seed=args.seed,
                                  min_marker_px=args.min_marker_px, distance_m=(defaults.distance_m[0], args.far))
        robot = load_bare_robot(args.robot, settings.dictionary)
        meshes = load_link_meshes(robot)
        published = load_robot(str(robot.folder)).spec if (robot.folder / "exoskeleton.toml").is_file() else None
    except (ValueError, UnknownRobotError, RobotFactsError, RobotModelError, MeshError, SpecError) as err:
        print(f"fidex design: {err}", file=sys.stderr)
        return 2

    def progress(stage: str, done: int, total: int) -> None:
        print(f"\r{stage}: {done}/{total}  ({time.perf_counter() - start:.0f} s)", end="\n" if done == total else "",
              file=sys.stderr, flush=True)

    try:
        design = design_layout(robot, meshes, settings, progress)
    except DesignError as err:
        print(f"fidex design: {err}", file=sys.stderr)
        return 1
    compared = evaluate_spec(replace(robot, spec=published), published, meshes, settings) if published else None
    # The same figures on views the choice never saw: what the design is worth beyond its own views.
    held_out = replace(settings, seed=settings.seed + 1)
    checked = evaluate_spec(replace(robot, spec=design.spec), design.spec, meshes, held_out)
    compared_checked = (evaluate_spec(replace(robot, spec=published), published, meshes, held_out)
                        if published else None)
    marker, separation, _ = settings.board_shape(settings.link_grid)
    header = (f"Proposed by `fidex design --robot {args.robot}` ({settings.views} views, seed {settings.seed}, "
              f"{settings.dictionary},\nmarkers {marker * 1e3:.1f} mm: {settings.min_marker_px:g} px at "
              f"{settings.distance_m[1]:g} m, f = {settings.focal_px:g} px). Format: docs/exoskeleton.md.\n"
              f"Views with every joint observable (bound < {settings.observable_deg:g} deg, corners alone): "
              f"{design.figures.all_observable:.1%}.")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(spec_toml(design.spec, header))
    print(report(robot, design, compared, settings))
    print("")
    columns = [("designed", checked)] + ([("exoskeleton.toml", compared_checked)] if published else [])
    print(figure_table(robot, columns, f"The same on {settings.views} held-out views (seed {held_out.seed}), "
                                       "which the choice never saw"))
    print(f"wrote {args.out} in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return 0


def report(robot, design, compared, settings) -> str:
    """The boards chosen and the figures optimised, beside the folder's own layout when there is one."""
    lines = [f"{robot.name}: one board per link, chosen from "
             + ", ".join(f"{n} on {link}" for link, n in design.considered.items()) + " candidates", ""]
    name_width = max(len("board"), *(len(b.name) for b in design.spec.boards))
    link_width = max(len("link"), *(len(b.link) for b in design.spec.boards))
    lines.append(f"{'board':<{name_width}} {'link':<{link_width}} {'centre in link (mm)':>26} "
                 f"{'faces (link frame)':>20}")
    for board, candidate in zip(design.spec.boards, design.chosen.values()):
        centre = ", ".join(f"{v * 1e3:.1f}" for v in board.link_T_board[:3, 3])
        faces = ", ".join(f"{v:+.2f}" for v in board.link_T_board[:3, 2])
        lines.append(f"{board.name:<{name_width}} {board.link:<{link_width}} {centre:>26} {faces:>20}"
                     f"  ({candidate.origin})")
    columns = [("designed", design.figures)] + ([("exoskeleton.toml", compared)] if compared else [])
    title = (f"Cramér–Rao bound of each joint over {settings.views} views (seed {settings.seed}), corners alone "
             f"(σ {settings.corner_sigma_px} px); observable: bound < {settings.observable_deg:g}°")
    return "\n".join(lines + ["", figure_table(robot, columns, title)])


def figure_table(robot, columns, title: str) -> str:
    """Per joint, median bound and share of views observable, for each (name, Figures) column."""
    lines = [title, ""]
    head = "{:<22}".format("") + "".join(f" {name:>34}" for name, _ in columns)
    sub = "{:<22}".format("joint") + "".join(f" {'median bound (°)':>18} {'observable':>15}" for _ in columns)
    lines += [head, sub]
    for j, name in enumerate(robot.model.joint_names):
        lines.append(f"{name:<22}" + "".join(
            f" {f.per_joint_median_deg()[j]:>18.3f} {f.per_joint_observable()[j]:>15.1%}" for _, f in columns))
    lines.append(f"{'every joint':<22}" + "".join(f" {'':>18} {f.all_observable:>15.1%}" for _, f in columns))
    lines.append(f"{'median, all joints':<22}" + "".join(f" {f.median_bound_deg:>18.3f} {'':>15}" for _, f in columns))
    lines.append(f"{'geometric mean':<22}" + "".join(f" {f.geometric_mean_bound_deg:>18.3f} {'':>15}"
                                                     for _, f in columns))
    return "\n".join(lines)

