"""Measure ArUco detector configurations on rendered exoskeleton scenes against exact corners.

    python -m scripts.measure_detector [--scenes N] [--seed S] [--only TEXT ...]

Scene i is sampled from numpy.random.default_rng([seed, i]) by fidex_graph.synthetic.scenes and
rendered at 1280x720 twice: with the default settings (blur 0.6 px, noise 2) and harder (blur
1.0 px, noise 4). Every configuration is a fidex_graph.vision.detection.make_detector call (run on
an enlarged image for the upscale rows): first one factor at a time around OpenCV's defaults
with CONTOUR refinement and no board recovery, then the winners added one at a time, the
library's default, and what else was tried on top of it.

Columns:
  found     detected / projected markers (project_corners), pooled over scenes
  visible   detected / projected markers that no nearer board covers (project_corners
            ignores occlusion, so `found` can never reach 100 %)
  false     detections whose id is not projected, is repeated, or whose corners lie more
            than WRONG_PLACE_PX from that marker's
  error     median corner error (px)
  inward    mean signed corner shift towards the marker centre (px)
  debiased  median corner error after removing one inward shift per image: what is left
            for the estimator, which models that shift as one unknown per image (px)
  ms        median over images of the fastest of --repeats detections of one BGR image
  clutter   false detections per 1000 random 6x6-bit squares drawn with a black border
            (--clutter images of them, worst-case impostors for error correction)
Progress goes to stderr, markdown to stdout; docs/detector.md keeps a run's tables.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from fidex_graph.synthetic import scenes as synthetic
from fidex_graph.vision.detection import TUNED_PARAMETERS, MarkerDetector, detect_markers, make_detector
from fidex_graph.vision.projection import project
from fidex_graph.model.robots import Robot, load_robot
from fidex_graph.model.transforms import transform_points

WRONG_PLACE_PX = 3.0  # a detection this far off (mean over its corners) found something else
SETTINGS = {"default render (blur 0.6 px, noise 2)": {},
            "hard render (blur 1.0 px, noise 4)": {"blur_sigma_px": 1.0, "noise_std": 4.0}}
COLUMNS = ("configuration", "scenes", "found", "visible", "false", "error px", "inward px", "debiased px", "ms",
           "clutter")
CLUTTER_CELL_PX = 40  # one random square per cell of this size
CLUTTER_SIDE_PX = (12.0, 28.0)  # side of a random square's black border, uniform
CLUTTER_STREAM = 1_000_000  # clutter images draw from default_rng([seed, this]), apart from any scene's


@dataclass(frozen=True)
class Config:
    name: str
    parameters: dict | None = field(default_factory=dict)  # DetectorParameters overrides; None: the tuned ones
    refinement: str = "contour"
    recover: bool | None = False  # board recovery; None: the library's default
    upscale: float = 1.0  # detect on the image enlarged this much
    slow: bool = False  # measured on --slow-scenes scenes, once each


def one_factor(name: str, values) -> list[Config]:
    return [Config(f"{name} {value}", {name: value}) for value in values]


def windows(low: int, high: int, step: int) -> dict:
    return {"adaptiveThreshWinSizeMin": low, "adaptiveThreshWinSizeMax": high, "adaptiveThreshWinSizeStep": step}


POINT_SAMPLED_BITS = {"perspectiveRemovePixelPerCell": 3, "perspectiveRemoveIgnoredMarginPerCell": 0.34}
CONFIGS = [
    Config("OpenCV defaults, CONTOUR"),
    Config("refinement NONE", refinement="none"),
    Config("refinement SUBPIX", refinement="subpix"),
    Config("refinement APRILTAG", refinement="apriltag", slow=True),
    *[Config(f"threshold windows {low}..{high} step {step}", windows(low, high, step))
      for low, high, step in [(3, 13, 10), (3, 33, 10), (3, 23, 5), (3, 7, 2), (3, 11, 2), (5, 15, 5), (7, 23, 8)]],
    *one_factor("adaptiveThreshConstant", [3, 5, 10]),
    *one_factor("minMarkerPerimeterRate", [0.02, 0.01]),
    *one_factor("polygonalApproxAccuracyRate", [0.05, 0.08]),
    *one_factor("minCornerDistanceRate", [0.02]),
    *one_factor("minMarkerDistanceRate", [0.05, 0.02]),
    *one_factor("minDistanceToBorder", [1]),
    *one_factor("perspectiveRemovePixelPerCell", [2, 3, 5, 8]),
    *one_factor("perspectiveRemoveIgnoredMarginPerCell", [0.05, 0.2, 0.3]),
    Config("perspectiveRemovePixelPerCell 3, IgnoredMargin 0.34", POINT_SAMPLED_BITS),
    *one_factor("maxErroneousBitsInBorderRate", [0.2, 0.5]),
    *one_factor("errorCorrectionRate", [0.3, 0.8, 1.0]),
    Config("useAruco3Detection", {"useAruco3Detection": True}),
    Config("upscale 1.5", upscale=1.5),
    Config("upscale 2", upscale=2.0),
    Config("upscale 2, threshold windows 5..45 step 20", windows(5, 45, 20), upscale=2.0),
    Config("board recovery", recover=True),
    # The winners, added one at a time.
    Config("+ point-sampled bits (PixelPerCell 3, IgnoredMargin 0.34)", POINT_SAMPLED_BITS, recover=True),
    Config("+ adaptiveThreshConstant 5", {**POINT_SAMPLED_BITS, "adaptiveThreshConstant": 5}, recover=True),
    Config("+ threshold windows 3..7 step 2 (= tuned)",
           {**POINT_SAMPLED_BITS, "adaptiveThreshConstant": 5, **windows(3, 7, 2)}, recover=True),
    Config("tuned (library default)", parameters=None, recover=None),
    # What else was tried on top.
    Config("tuned + errorCorrectionRate 0.8", {**TUNED_PARAMETERS, "errorCorrectionRate": 0.8}, recover=True),
    Config("tuned + adaptiveThreshConstant 4", {**TUNED_PARAMETERS, "adaptiveThreshConstant": 4}, recover=True),
    Config("tuned, upscale 2, threshold windows 5..13 step 4", {**TUNED_PARAMETERS, **windows(5, 13, 4)},
           recover=True, upscale=2.0),
]


class UpscaledDetector:
    """A MarkerDetector run on the image enlarged `factor` times, reporting input-image pixels."""

    def __init__(self, inner: MarkerDetector, factor: float):
        self.inner = inner
        self.factor = factor

    def detect(self, grey: np.ndarray):
        large = cv2.resize(grey, None, fx=self.factor, fy=self.factor, interpolation=cv2.INTER_LINEAR)
        corners, ids, first_pass = self.inner.detect(large)
        # cv2.resize centres enlarged pixel x at (x + 0.5) / factor - 0.5 in the input image.
        return [(c + 0.5) / self.factor - 0.5 for c in corners], ids, first_pass


def build(config: Config, spec):
    options = {} if config.recover is None else {"recover": config.recover}
    detector = make_detector(spec, config.refinement, parameters=config.parameters, **options)
    return detector if config.upscale == 1.0 else UpscaledDetector(detector, config.upscale)


@dataclass
class Tally:
    projected: int = 0
    found: int = 0
    visible: int = 0
    visible_found: int = 0
    false: int = 0
    errors: list = field(default_factory=list)  # per-corner error norms (px)
    shifts: list = field(default_factory=list)  # per-corner signed inward shifts (px)
    debiased: list = field(default_factory=list)  # per-corner error norms after the image's shift (px)
    ms: list = field(default_factory=list)

    def add(self, detections, truth: dict[int, np.ndarray], visible: set[int]) -> None:
        self.projected += len(truth)
        self.visible += len(visible)
        offsets, inward, seen = [], [], set()
        for detection in detections:
            marker_id = detection.marker_id
            if marker_id not in truth or marker_id in seen:
                self.false += 1
                continue
            offset = detection.corners - truth[marker_id]
            if np.linalg.norm(offset, axis=1).mean() > WRONG_PLACE_PX:
                self.false += 1
                continue
            seen.add(marker_id)
            towards = truth[marker_id].mean(axis=0) - truth[marker_id]
            offsets.append(offset)
            inward.append(towards / np.linalg.norm(towards, axis=1, keepdims=True))
        self.found += len(seen)
        self.visible_found += len(seen & visible)
        if not seen:
            return
        offsets, inward = np.array(offsets), np.array(inward)
        shift = (offsets * inward).sum(axis=2)
        self.errors.extend(np.linalg.norm(offsets, axis=2).ravel())
        self.shifts.extend(shift.ravel())
        self.debiased.extend(np.linalg.norm(offsets - shift.mean() * inward, axis=2).ravel())

    def row(self, name: str, scenes: int, clutter_per_1000: float | None) -> str:
        clutter = "–" if clutter_per_1000 is None else f"{clutter_per_1000:.1f}"
        corners = (f"{np.median(self.errors):.2f} | {np.mean(self.shifts):+.2f} | {np.median(self.debiased):.2f}"
                   if self.errors else "– | – | –")
        return (f"| {name} | {scenes} | {100 * self.found / max(self.projected, 1):.1f} % "
                f"| {100 * self.visible_found / max(self.visible, 1):.1f} % | {self.false} | {corners} "
                f"| {np.median(self.ms):.1f} | {clutter} |")


def unoccluded(robot: Robot, scene: synthetic.Scene, truth: dict[int, np.ndarray]) -> set[int]:
    """Ids in `truth` whose marker no nearer drawn board overlaps (render_scene draws far to near)."""
    poses = synthetic.camera_T_boards(robot, scene)
    outlines = {}
    for board in robot.spec.boards:
        camera_p = transform_points(poses[board.name], board.outline_corners())
        if board.name not in scene.hidden_boards and synthetic.faces_camera(poses[board.name]) \
                and np.all(camera_p[:, 2] >= synthetic.NEAR_PLANE_M):
            pixels = project(scene.camera.camera_matrix, camera_p).astype(np.float32)
            outlines[board.name] = (np.linalg.norm(poses[board.name][:3, 3]), pixels)
    lookup = robot.spec.marker_lookup()
    out = set()
    for marker_id, pixels in truth.items():
        own = robot.spec.boards[lookup[marker_id][0]].name
        distance = outlines[own][0]
        if not any(name != own and nearer < distance
                   and cv2.intersectConvexConvex(pixels.astype(np.float32), outline)[0] > 0
                   for name, (nearer, outline) in outlines.items()):
            out.add(marker_id)
    return out


def render_images(robot: Robot, scenes: int, seed: int, setting: dict, progress) -> list:
    """(image, projected corners, unoccluded ids) per scene."""
    out = []
    for index in range(scenes):
        rng = np.random.default_rng([seed, index])
        scene = synthetic.sample_scene(robot, rng)
        truth = synthetic.project_corners(robot, scene)
        out.append((synthetic.render_scene(robot, scene, rng, **setting), truth, unoccluded(robot, scene, truth)))
        progress(f"rendered {index + 1}/{scenes}")
    return out


def clutter_image(rng: np.random.Generator, width: int = 1280, height: int = 720,
                  supersample: int = 4) -> tuple[np.ndarray, int]:
    """A BGR image of random 6x6-bit squares with a black border on white paper, and their count.

    One square per CLUTTER_CELL_PX cell, randomly sized and turned, drawn at `supersample`
    times the resolution and averaged down, then blurred and noised like the default render.
    """
    s = supersample
    canvas = np.full((height * s, width * s), rng.uniform(60, 160), np.uint8)
    count = 0
    for top in range(0, height - CLUTTER_CELL_PX + 1, CLUTTER_CELL_PX):
        for left in range(0, width - CLUTTER_CELL_PX + 1, CLUTTER_CELL_PX):
            module = rng.uniform(*CLUTTER_SIDE_PX) / 8
            angle = rng.uniform(0, np.pi / 2)
            axes = module * np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
            centre = np.array([left, top]) + CLUTTER_CELL_PX / 2

            def quad(col0, row0, col1, row1):  # module grid (origin at the square's centre) to hi-res px
                grid = np.array([[col0, row0], [col1, row0], [col1, row1], [col0, row1]], float)
                return np.round(((grid @ axes + centre) + 0.5) * s - 0.5).astype(np.int32)

            cv2.fillConvexPoly(canvas, quad(-5, -5, 5, 5), 240)
            white = np.zeros((8, 8), bool)
            white[1:7, 1:7] = rng.integers(0, 2, (6, 6), dtype=bool)
            for row, col in zip(*np.nonzero(~white)):
                cv2.fillConvexPoly(canvas, quad(col - 4, row - 4, col - 3, row - 3), 20)
            count += 1
    image = cv2.GaussianBlur(cv2.resize(canvas, (width, height), interpolation=cv2.INTER_AREA), (0, 0), 0.6)
    noisy = image + rng.normal(0.0, 2.0, image.shape)
    return cv2.cvtColor(np.clip(noisy, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR), count


def score(detectors: list, slow: list[bool], images: list, repeats: int, slow_scenes: int, progress) -> list:
    """One Tally per detector. Images go round all detectors in turn, so load spikes from
    other processes hit every configuration alike; each time kept is the fastest of `repeats`."""
    tallies = [Tally() for _ in detectors]
    for index, (image, truth, visible) in enumerate(images):
        progress(f"image {index + 1}/{len(images)}")
        for detector, is_slow, tally in zip(detectors, slow, tallies):
            if is_slow and index >= slow_scenes:
                continue
            fastest = np.inf
            for _ in range(1 if is_slow else repeats):
                start = time.perf_counter()
                detections = detect_markers(detector, image)
                fastest = min(fastest, time.perf_counter() - start)
            tally.ms.append(fastest * 1e3)
            tally.add(detections, truth, visible)
    return tallies


def clutter_rate(detector, clutter: list) -> float:
    """False detections per 1000 random squares."""
    return 1000 * sum(len(detect_markers(detector, image)) for image, _ in clutter) / sum(n for _, n in clutter)


def main(argv: list[str] | None = None) -> None:
    lines = __doc__.splitlines()
    parser = argparse.ArgumentParser(description=lines[0], epilog="\n".join(lines[3:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=30, help="scenes per render setting (default 30)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scene generators (default 0)")
    parser.add_argument("--slow-scenes", type=int, default=5,
                        help="scenes for APRILTAG refinement, ~250 ms an image (default 5)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per image, fastest kept (default 3)")
    parser.add_argument("--clutter", type=int, default=10,
                        help="images of random squares for the clutter column, 0 to skip (default 10)")
    parser.add_argument("--only", nargs="+", default=[], metavar="TEXT",
                        help="measure only configurations whose name contains one of these")
    args = parser.parse_args(argv)

    def progress(message: str) -> None:
        print(f"\r\033[K{message}", end="", file=sys.stderr, flush=True)

    robot = load_robot("so100")
    configs = [c for c in CONFIGS if not args.only or any(text in c.name for text in args.only)]
    detectors = [build(config, robot.spec) for config in configs]
    clutter_rng = np.random.default_rng([args.seed, CLUTTER_STREAM])
    clutter = [clutter_image(clutter_rng) for _ in range(args.clutter)]
    print(f"{args.scenes} scenes per setting, seed {args.seed}; {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, OpenCV {cv2.__version__}\n")
    progress("clutter images")
    clutter_rates = [None if config.slow or not clutter else clutter_rate(detector, clutter)
                     for config, detector in zip(configs, detectors)]
    for setting_name, setting in SETTINGS.items():
        images = render_images(robot, args.scenes, args.seed, setting, progress)
        tallies = score(detectors, [c.slow for c in configs], images, args.repeats, args.slow_scenes,
                        lambda message: progress(f"{setting_name}: {message}"))
        print(f"### {setting_name}\n\n| {' | '.join(COLUMNS)} |\n|{'---|' * len(COLUMNS)}")
        for config, tally, rate in zip(configs, tallies, clutter_rates):
            print(tally.row(config.name, len(tally.ms), rate))
        print(flush=True)
    progress("done\n")


if __name__ == "__main__":
    main()
