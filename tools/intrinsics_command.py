"""`fidex intrinsics`: camera intrinsics from images or a video of the ChArUco board, written as
the OpenCV YAML every other command reads and as ROS camera_info YAML."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2

from fidex_graph.vision.camera import save_camera_yaml
from fidex_graph.vision.charuco import DEFAULT_CHARUCO, CharucoSpecError, parse_charuco_spec
from fidex_graph.vision.intrinsics import (MIN_VIEWS, CalibrationError, board_detector, calibrate, camera_info_yaml,
                                           coverage, coverage_picture, detect_view, screen_views)

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v"}

EXAMPLES = f"""
examples:
  fidex intrinsics views/*.png --out camera.yaml
  fidex intrinsics sweep.mp4 --out camera.yaml --every 10
  fidex intrinsics *.jpg --out camera.yaml --board squares=7x5,square_mm=30,marker_mm=22,dictionary=DICT_4X4_50

The board is the sheet `fidex printables` writes (charuco.pdf: {DEFAULT_CHARUCO.describe()}),
or one described by --board KEY=VALUE,... with keys squares (COLSxROWS), square_mm, marker_mm,
dictionary and legacy (1 for boards made with OpenCV before 4.6 with an even number of rows).
Take 20 or more views: near and far, tilted up to ~45 degrees every way, and with the board in
every part of the image, its corners most of all. Blurred views and repeats are set aside.

writes --out (OpenCV YAML: camera_matrix, distortion_coefficients, image_width, image_height),
--camera-info (ROS camera_info YAML, default: beside --out) and --coverage (a picture of where
the board's corners fell, default: beside --out).
"""


class IntrinsicsError(ValueError):
    """A bad input: one line for the user."""


DESCRIPTION = ("Calibrate a camera from images or a video of a ChArUco board: standard or rational "
               "distortion, whichever predicts views left out of the fit better. Reports each view's error and "
               "how well the views cover the image.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("inputs", nargs="+", type=Path, metavar="IMAGES...|VIDEO",
                        help="image files, or one video file")
    parser.add_argument("--out", type=Path, required=True, metavar="CAMERA.yaml", help="OpenCV calibration YAML")
    parser.add_argument("--camera-info", type=Path, metavar="YAML",
                        help="ROS camera_info YAML (default: <out stem>.camera_info.yaml)")
    parser.add_argument("--coverage", type=Path, metavar="PNG", help="coverage picture (default: <out stem>_coverage.png)")
    parser.add_argument("--board", default="", metavar="KEY=VALUE,...", help="the board, if not the printed one")
    parser.add_argument("--every", type=int, default=15, metavar="N", help="use every Nth video frame (default: 15)")
    parser.add_argument("--max-blur", type=float, default=1.5, metavar="PX",
                        help="set aside views whose edges are blurred more than this (default: %(default)s px)")
    parser.add_argument("--min-shift", type=float, default=20.0, metavar="PX",
                        help="set aside views whose corners moved less than this from a kept one (default: %(default)s px)")
    parser.add_argument("--model", choices=("auto", "standard", "rational"), default="auto",
                        help="distortion model (default: auto, by held-out error)")


def run(args) -> int:
    try:
        charuco = parse_charuco_spec(args.board)
        if args.every < 1 or args.max_blur <= 0 or args.min_shift < 0:
            raise IntrinsicsError("--every must be >= 1, --max-blur > 0 and --min-shift >= 0")
        frames = _frames(args.inputs, args.every)
        views, size = _detect(frames, charuco)
        screened = screen_views(views, args.max_blur, args.min_shift)
        models = ("standard", "rational") if args.model == "auto" else (args.model,)
        result = calibrate(screened.kept, size, models)
    except (IntrinsicsError, CharucoSpecError, CalibrationError) as err:
        print(f"fidex intrinsics: {err}", file=sys.stderr)
        return 2
    camera_info = args.camera_info or args.out.with_name(f"{args.out.stem}.camera_info.yaml")
    coverage_png = args.coverage or args.out.with_name(f"{args.out.stem}_coverage.png")
    cover = coverage(screened.kept, size)
    try:
        save_camera_yaml(args.out, result.camera)
        camera_info.write_text(camera_info_yaml(result.camera, result.model, args.out.stem))
        cv2.imwrite(str(coverage_png), coverage_picture(screened.kept, size, cover))
    except OSError as err:
        print(f"fidex intrinsics: cannot write {err.filename}: {err.strerror}", file=sys.stderr)
        return 1
    print(_report(result, screened, cover, charuco))
    print(f"wrote {args.out}, {camera_info} and {coverage_png}")
    if cover.poor:
        where = f" (none at the {', '.join(cover.empty_corners)})" if cover.empty_corners else ""
        print(f"coverage is poor: corners in {cover.share:.0%} of the image{where}: take more views at the corners",
              file=sys.stderr)
    return 0


def _frames(inputs: list[Path], every: int):
    """(name, grey image) pairs from image files or one video, lazily."""
    for path in inputs:
        if not path.is_file():
            raise IntrinsicsError(f"no such file: {path}")
    if len(inputs) == 1 and inputs[0].suffix.lower() in VIDEO_SUFFIXES:
        return _video_frames(inputs[0], every)
    return _image_frames(inputs)


def _image_frames(paths: list[Path]):
    for path in paths:
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if grey is None:
            raise IntrinsicsError(f"cannot read image {path}")
        yield path.name, grey


def _video_frames(path: Path, every: int):
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise IntrinsicsError(f"cannot open video {path}")
    try:
        index = 0
        while True:
            ok, frame = capture.read()
            if not ok:
                break
            if index % every == 0:
                yield f"{path.name}#{index}", cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            index += 1
    finally:
        capture.release()


def _detect(frames, charuco) -> tuple[list, tuple[int, int]]:
    detector = board_detector(charuco)
    views, size = [], None
    for name, grey in frames:
        here = (grey.shape[1], grey.shape[0])
        if size is not None and here != size:
            raise IntrinsicsError(f"{name} is {here[0]}x{here[1]}, the first image {size[0]}x{size[1]}: "
                                  f"calibrate one camera mode at a time")
        size = here
        view = detect_view(grey, name, charuco, detector)
        views.append(view if view is not None else name)
        print(f"{name}: {'board not found' if view is None else f'{len(view.ids)} corners'}", file=sys.stderr)
    if size is None:
        raise IntrinsicsError("no images")
    if sum(not isinstance(v, str) for v in views) < MIN_VIEWS:
        raise IntrinsicsError(f"the board ({charuco.describe()}) was found in {sum(not isinstance(v, str) for v in views)} "
                              f"of {len(views)} images; at least {MIN_VIEWS} are needed")
    return views, size


def _report(result, screened, cover, charuco) -> str:
    k = result.camera.camera_matrix
    lines = [f"board: {charuco.describe()}",
             f"views: {len(screened.kept)} kept, {len(screened.blurred)} blurred, {len(screened.duplicates)} repeats, "
             f"{len(screened.unusable)} without the board",
             f"model: {result.model} (held-out RMS "
             + ", ".join(f"{m} {e:.3f} px" for m, e in result.heldout_rms_px.items()) + ")",
             f"fx {k[0, 0]:.2f}  fy {k[1, 1]:.2f}  cx {k[0, 2]:.2f}  cy {k[1, 2]:.2f} px; distortion "
             + " ".join(f"{d:.5g}" for d in result.camera.distortion),
             f"reprojection RMS {result.rms_px:.3f} px over all kept views; per view:"]
    lines += [f"  {name:<28}{error:7.3f} px" for name, error in result.per_view_rms_px.items()]
    lines += [f"  set aside, blurred: {view.name} (edges {view.blur_px:.1f} px)" for view in screened.blurred]
    lines += [f"  set aside, repeat: {view.name}" for view in screened.duplicates]
    lines.append(f"coverage: corners in {cover.share:.0%} of a {cover.cells.shape[1]}x{cover.cells.shape[0]} grid "
                 "over the image")
    return "\n".join(lines)
