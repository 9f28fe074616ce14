"""`fidex printables`: board sheets (PDF), mounts (STL and a 3MF plate), the ChArUco sheet, all
generated from the robot's exoskeleton.toml and its URDF meshes; with --objects, each object's
solid and board sheet from its object.toml."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from importlib import metadata
from pathlib import Path

import numpy as np

from fidex_graph.vision.charuco import DEFAULT_CHARUCO
from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.model.meshes import MeshError, load_link_meshes
from fidex_graph.model.objects import UnknownObjectError, load_objects
from fidex_graph.model.robot_model import RobotModelError
from fidex_graph.model.robots import UnknownRobotError, load_robot

EXAMPLES = """
examples:
  fidex printables --out print/                    the SO-100's sheets, mounts and pictures, on A4
  fidex printables --robot so100 --out print/ --paper letter
  fidex printables --out print/ --clearance 0.4    a looser fit on the links (mm)
  fidex printables --out print/ --objects puck,cube
                                                   the robot's files, and the puck's and the cube's
  fidex printables --out print/ --objects all --objects-only
                                                   only the shipped objects' files, in a second (the
                                                   robot's mounts take half a minute, and are printed once)
  fidex printables --out print/ --objects my_thing/object.toml --objects-only
                                                   an object of your own (docs/objects.md)

writes, into --out:
  boards.pdf            every board at 1:1, labelled, with cut marks, a 100 mm ruler and where its mount goes
  charuco.pdf           the ChArUco board `fidex intrinsics` looks for
  mount_<board>.stl     one mount per board, in its link's frame, in mm
  mounts.3mf            all mounts face down on one plate, in mm
  preview_<board>.png   the mount and its board on the link (needs MuJoCo rendering; --no-previews skips)

and with --objects (docs/objects.md), for each object:
  object_<name>.stl     its solid with a recess for each board, in its object frame, in mm
  object_<name>_boards.pdf  its boards at 1:1, labelled with the face each goes on
  objects.3mf           every object standing on its bare bottom face, on one plate, in mm
The objects' ids are checked against --robot's boards even with --objects-only.

Print the PDFs at 100 % ("actual size") and check the ruler. docs/printables.md says how the
mounts are made and checked.
"""

EXTRA_HINT = "pip install 'fidex[printables]'"
# What builds the mounts and sheets: named with their versions when one of them fails.
GEOMETRY_PACKAGES = ("manifold3d", "trimesh", "numpy", "reportlab", "mujoco")
log = logging.getLogger(__name__)
APPROACH_WORDS = {"-z": "on the link behind the board", "+y": "on the link beyond the board's top edge",
                  "-y": "on the link beyond the board's bottom edge", "+x": "on the link beyond the board's right edge",
                  "-x": "on the link beyond the board's left edge"}


class PrintablesError(ValueError):
    """A bad input or a missing package: one line for the user."""


DESCRIPTION = ("Generate everything to print for a robot's fiducial exoskeleton from its exoskeleton.toml "
               "and URDF meshes: board sheets at exact scale, one mount per board that seats on its link, "
               "a 3MF plate of all mounts, and the ChArUco calibration board. With --objects, also each "
               "object's solid (its boards' recesses cut as the mounts' are) and its board sheet.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder with a URDF and "
                        "exoskeleton.toml (default: so100)")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write into (made if needed)")
    parser.add_argument("--paper", choices=("a4", "letter"), default="a4", help="paper size (default: a4)")
    parser.add_argument("--clearance", type=float, default=0.3, metavar="MM",
                        help="least gap between a mount and its link (default: %(default)s mm)")
    parser.add_argument("--recess-clearance", type=float, default=0.3, metavar="MM",
                        help="room around the cut board in its recess, each side (default: %(default)s mm)")
    parser.add_argument("--sheet-thickness", type=float, default=0.2, metavar="MM",
                        help="printed sheet plus glue; the recess depth (default: %(default)s mm)")
    parser.add_argument("--no-previews", action="store_true", help="skip the rendered pictures")
    parser.add_argument("--objects", metavar="NAMES", help="also print these objects: names under robots/objects/ "
                        "or object.toml paths, comma-separated, or 'all' for every shipped object")
    parser.add_argument("--objects-only", action="store_true",
                        help="write only the objects' files, not the robot's mounts and sheets")


def run(args) -> int:
    start = time.perf_counter()
    try:
        modules = _load_modules()
        design = _design(args, modules.mounts.MountDesign)
        robot = load_robot(args.robot)
        objects = _objects(args, robot)
        meshes = None if args.objects_only else load_link_meshes(robot)
        _make_folder(args.out)
    except (PrintablesError, UnknownRobotError, UnknownObjectError, SpecError, RobotModelError, MeshError) as err:
        print(f"fidex printables: {err}", file=sys.stderr)
        return 2
    step = _Step("the mounts")
    try:
        written = [] if args.objects_only else [_write_robot(modules, robot, meshes, design, args, step)]
        if objects:
            written.append(_write_objects(modules, objects, design, args, step))
    except PrintablesError as err:
        print(f"fidex printables: {err}", file=sys.stderr)
        return 1
    except Exception as err:  # a dependency refusing a mesh or a file: one line, the traceback under -v
        log.info("%s failed", step.what, exc_info=True)
        print(f"fidex printables: robot {robot.name!r}: {step.what} failed: {type(err).__name__}: {err} "
              f"({package_versions(GEOMETRY_PACKAGES)}; -v shows the traceback)", file=sys.stderr)
        return 1
    print(f"wrote {'; '.join(written)} to {args.out} in {time.perf_counter() - start:.0f} s")
    return 0


class _Step:
    """What the command is making now, for the one line that says what failed."""

    def __init__(self, what: str):
        self.what = what


def _objects(args, robot):
    if args.objects is None:
        if args.objects_only:
            raise PrintablesError("--objects-only needs --objects NAMES")
        return ()
    objects = load_objects(args.objects, robot)
    if not objects:
        raise PrintablesError(f"--objects {args.objects!r} names no object")
    return objects


def _write_robot(modules, robot, meshes, design, args, step: _Step) -> str:
    """The robot's mounts, 3MF plate, sheets and previews; what was written, for the last line."""
    mounts = []
    for board in robot.spec.boards:
        step.what = f"the mount of board {board.name!r} on link {board.link!r}"
        began = time.perf_counter()
        mount = _mount(modules.mounts, robot, board, meshes, design)
        modules.mounts.export_stl_mm(mount.mesh_in_link(), args.out / modules.mounts.mount_filename(board))
        mounts.append(mount)
        loose = f", {mount.dropped_volume * 1e9:.0f} mm3 of loose pieces left out" if mount.dropped_volume > 1e-9 else ""
        print(f"mount {board.name}: reaches the link along board {mount.approach}{loose}, "
              f"{time.perf_counter() - began:.1f} s", file=sys.stderr, flush=True)
    step.what = "the 3MF plate"
    modules.mounts.build_plate_3mf(mounts, args.out / "mounts.3mf")
    notes = {mount.board.name: mount_note(mount, modules.mounts.mount_filename(mount.board)) for mount in mounts}
    step.what = "the board sheets"
    placements = modules.sheets.write_board_sheets(args.out / "boards.pdf", robot.spec,
                                                   f"fidex exoskeleton boards — robot {robot.name}", args.paper,
                                                   notes)
    step.what = "the ChArUco sheet"
    modules.sheets.write_charuco_sheet(args.out / "charuco.pdf", DEFAULT_CHARUCO, args.paper)
    step.what = "the previews"
    previews = 0 if args.no_previews else _write_previews(modules, mounts, meshes, robot, args.out)
    print(_table(mounts, modules.mounts.mount_filename))
    pages = max(p.page for p in placements) + 1
    return (f"boards.pdf ({pages} pages, {args.paper}), charuco.pdf, {len(mounts)} STL files, mounts.3mf"
            f"{f' and {previews} previews' if previews else ''}")


def _write_objects(modules, objects, design, args, step: _Step) -> str:
    """Each object's STL and board sheet, and their 3MF plate; what was written, for the last line."""
    solids = {}
    for spec in objects:
        step.what = f"the solid of object {spec.name!r}"
        solids[spec.name] = modules.objects.object_solid(spec, design)
        modules.mounts.export_stl_mm(modules.solids.to_trimesh(solids[spec.name]),
                                     args.out / modules.objects.object_filename(spec))
        step.what = f"the board sheet of object {spec.name!r}"
        modules.sheets.write_board_sheets(args.out / modules.objects.sheet_filename(spec), spec.fiducials,
                                          f"fidex object boards — object {spec.name}", args.paper,
                                          modules.objects.board_notes(spec, design), carrier="object")
    step.what = "the objects' 3MF plate"
    modules.objects.build_objects_plate(solids, args.out / "objects.3mf")
    print(_objects_table(objects, solids, modules.objects.object_filename))
    return f"{len(objects)} objects' STL files and board sheets ({args.paper}), objects.3mf"


class _Modules:
    def __init__(self):
        from fidex.printables import mounts, object_solids, sheets, solids

        self.mounts, self.objects, self.sheets, self.solids = mounts, object_solids, sheets, solids


def package_versions(names) -> str:
    """'name version, ...' of the installed packages among `names`."""
    found = []
    for name in names:
        try:
            found.append(f"{name} {metadata.version(name)}")
        except metadata.PackageNotFoundError:
            pass
    return ", ".join(found)


def _load_modules() -> _Modules:
    """The printables modules, or a one-line error naming the optional packages they need."""
    try:
        return _Modules()
    except ModuleNotFoundError as err:
        package = (err.name or "?").split(".")[0]
        raise PrintablesError(f"needs the optional package {package!r} (reportlab, manifold3d, networkx): "
                              f"{EXTRA_HINT}") from None


def _design(args, mount_design):
    for flag, value in (("--clearance", args.clearance), ("--recess-clearance", args.recess_clearance),
                        ("--sheet-thickness", args.sheet_thickness)):
        if not 0 < value < 5:
            raise PrintablesError(f"{flag} {value}: expected a length in mm between 0 and 5")
    try:
        return mount_design(link_clearance=args.clearance / 1e3, recess_clearance=args.recess_clearance / 1e3,
                            sheet_thickness=args.sheet_thickness / 1e3)
    except ValueError as err:
        raise PrintablesError(str(err)) from None


def _make_folder(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise PrintablesError(f"cannot make {folder}: {err.strerror}") from None


def _mount(mounts, robot, board, meshes, design):
    if board.link not in meshes:
        raise PrintablesError(f"board {board.name!r}: link {board.link!r} has no mesh in the URDF to fit a mount to")
    root = board.link == robot.model.root
    plane = np.eye(4)
    plane[2, 3] = robot.facts.mounting_plane_z  # the table the base stands on, in the root's frame
    return mounts.build_mount(board, meshes[board.link], design, link_T_mounting_plane=plane if root else None,
                              moving=mounts.neighbours(robot.model, board.link, meshes))


def mount_note(mount, filename: str) -> list[str]:
    """Where a board's mount goes, as printed under the board."""
    design, board = mount.design, mount.board
    return [f"mount {filename} (also in mounts.3mf; picture preview_{board.name}.png) sits "
            f"{APPROACH_WORDS[mount.approach]} {board.link!r}; it fits one way only. Lay the cut board in its "
            f"{2 * design.recess_half(board) * 1e3:.1f} mm recess ({design.sheet_thickness * 1e3:.1f} mm deep)."]


def _write_previews(modules, mounts, meshes, robot, folder: Path) -> int:
    import cv2

    from fidex.service.sim_loading import SimUnavailable

    try:
        from fidex.printables.preview import render_preview

        for mount in mounts:
            image = render_preview(meshes[mount.board.link], mount.mesh_in_link(), mount.board, robot.spec.dictionary)
            cv2.imwrite(str(folder / f"preview_{mount.board.name}.png"), image)
    except SimUnavailable as err:
        print(f"fidex printables: no previews: {err}", file=sys.stderr)
        return 0
    return len(mounts)


def _table(mounts, filename) -> str:
    board_width = max([len("board")] + [len(m.board.name) for m in mounts]) + 2
    link_width = max([len("link")] + [len(m.board.link) for m in mounts]) + 2
    lines = [f"{'board':<{board_width}}{'link':<{link_width}}{'approach':>9}{'contact mm2':>13}{'volume cm3':>12}   file"]
    for mount in mounts:
        lines.append(f"{mount.board.name:<{board_width}}{mount.board.link:<{link_width}}{mount.approach:>9}"
                     f"{mount.contact_area * 1e6:>13.0f}{mount.solid.volume() * 1e6:>12.1f}   {filename(mount.board)}")
    return "\n".join(lines)


def _objects_table(objects, solids, filename) -> str:
    width = max([len("object")] + [len(spec.name) for spec in objects]) + 2
    lines = [f"{'object':<{width}}{'shape':<10}{'boards':>7}{'volume cm3':>12}   file"]
    for spec in objects:
        lines.append(f"{spec.name:<{width}}{spec.shape.kind:<10}{len(spec.boards):>7}"
                     f"{solids[spec.name].volume() * 1e6:>12.1f}   {filename(spec)}")
    return "\n".join(lines)
