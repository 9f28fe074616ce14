"""Measure ArUco detector configurations on rendered exoskeleton scenes against exact corners.

    python -m tools.measure_detector [--scenes N] [--seed S] [--only TEXT ...]

Scene i is sampled from numpy.random.default_rng([seed, i]) by fidex_graph.synthetic and
rendered at 1280x720 twice: with the default settings (blur 0.6 px, noise 2) and harder (blur
1.0 px, noise 4). Every configuration is a fidex_graph.detection.make_detector call: first
one factor at a time around OpenCV's defaults with CONTOUR refinement and no board recovery,
then the winners added one by one; the last row is the library's own default.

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

from fidex_graph import synthetic
from fidex_graph.detection import detect_markers, make_detector
from fidex_graph.robots import Robot, load_robot
from fidex_graph.transforms import transform_points

WRONG_PLACE_PX = 3.0  # a detection this far off (mean over its corners) found something else
SETTINGS = {"default render (blur 0.6 px, noise 2)": {},
            "hard render (blur 1.0 px, noise 4)": {"blur_sigma_px": 1.0, "noise_std": 4.0}}
CLUTTER_CELL_PX = 40  # one random square per cell of this size
CLUTTER_SIDE_PX = (12.0, 28.0)  # side of a random square's black border, uniform
CLUTTER_STREAM = 1_000_000  # clutter images draw from default_rng([seed, this]), apart from any scene's


@dataclass(frozen=True)
class Config:
    name: str
    parameters: dict | None = field(default_factory=dict)  # DetectorParameters overrides; None: the tuned ones
    refinement: str = "contour"
    upscale: float | None = 1.0  # None: the library's default
    recover: bool | None = False  # board recovery; None: the library's default
    slow: bool = False  # measured on --slow-scenes scenes only


def one_factor(name: str, values) -> list[Config]:
    return [Config(f"{name} {value}", {name: value}) for value in values]


def windows(low: int, high: int, step: int) -> dict:
    return {"adaptiveThreshWinSizeMin": low, "adaptiveThreshWinSizeMax": high, "adaptiveThreshWinSizeStep": step}


CONFIGS = [
    Config("OpenCV defaults, CONTOUR"),
    Config("refinement NONE", refinement="none"),
    Config("refinement SUBPIX", refinement="subpix"),
    Config("refinement APRILTAG", refinement="apriltag", slow=True),
    *[Config(f"threshold windows {low}..{high} step {step}", windows(low, high, step))
      for low, high, step in [(3, 13, 10), (3, 33, 10), (3, 23, 5), (3, 11, 2), (5, 15, 5), (7, 23, 8)]],
    *one_factor("adaptiveThreshConstant", [3, 5, 10]),
    *one_factor("minMarkerPerimeterRate", [0.02, 0.01]),
    *one_factor("polygonalApproxAccuracyRate", [0.05, 0.08]),
    *one_factor("minCornerDistanceRate", [0.02]),
    *one_factor("minMarkerDistanceRate", [0.05, 0.02]),
    *one_factor("minDistanceToBorder", [1]),
    *one_factor("perspectiveRemovePixelPerCell", [2, 3, 5, 6, 8]),
    *one_factor("perspectiveRemoveIgnoredMarginPerCell", [0.05, 0.2, 0.3]),
    Config("perspectiveRemovePixelPerCell 3, IgnoredMargin 0.34",
           {"perspectiveRemovePixelPerCell": 3, "perspectiveRemoveIgnoredMarginPerCell": 0.34}),
    *one_factor("maxErroneousBitsInBorderRate", [0.2, 0.5]),
    *one_factor("errorCorrectionRate", [0.3, 0.8, 1.0]),
    Config("useAruco3Detection", {"useAruco3Detection": True}),
    Config("upscale 1.5", upscale=1.5),
    Config("upscale 2", upscale=2.0),
    Config("upscale 2, threshold windows 5..45 step 20", windows(5, 45, 20), upscale=2.0),
    Config("board recovery", recover=True),
    Config("tuned (library default)", parameters=None, upscale=None, recover=None),
]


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
        if not self.errors:
            return f"| {name} | {scenes} | 0 % | 0 % | {self.false} | – | – | – | {np.median(self.ms):.1f} | {clutter} |"
        return (f"| {name} | {scenes} | {100 * self.found / self.projected:.1f} % "
                f"| {100 * self.visible_found / self.visible:.1f} % | {self.false} "
                f"| {np.median(self.errors):.2f} | {np.mean(self.shifts):+.2f} | {np.median(self.debiased):.2f} "
                f"| {np.median(self.ms):.1f} | {clutter} |")


def unoccluded(robot: Robot, scene: synthetic.Scene, truth: dict[int, np.ndarray]) -> set[int]:
    """Ids in `truth` whose marker no nearer drawn board overlaps (render_scene draws far to near)."""
    poses = synthetic.camera_T_boards(robot, scene)
    outlines = {}
    for board in robot.spec.boards:
        camera_p = transform_points(poses[board.name], board.outline_corners())
        if board.name not in scene.hidden_boards and synthetic.faces_camera(poses[board.name]) \
                and np.all(camera_p[:, 2] >= synthetic.NEAR_PLANE_M):
            pixels = synthetic.project(scene.camera.camera_matrix, camera_p).astype(np.float32)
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


def build(config: Config, spec):
    options = {name: getattr(config, name) for name in ("upscale", "recover") if getattr(config, name) is not None}
    return make_detector(spec, config.refinement, parameters=config.parameters, **options)


def measure(detector, images: list, repeats: int) -> Tally:
    tally = Tally()
    for image, truth, visible in images:
        fastest = np.inf
        for _ in range(repeats):
            start = time.perf_counter()
            detections = detect_markers(detector, image)
            fastest = min(fastest, time.perf_counter() - start)
        tally.ms.append(fastest * 1e3)
        tally.add(detections, truth, visible)
    return tally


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
    clutter_rng = np.random.default_rng([args.seed, CLUTTER_STREAM])
    clutter = [clutter_image(clutter_rng) for _ in range(args.clutter)]
    clutter_rates: dict[str, float] = {}
    print(f"{args.scenes} scenes per setting, seed {args.seed}; {platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}, OpenCV {cv2.__version__}\n")
    for setting_name, setting in SETTINGS.items():
        images = render_images(robot, args.scenes, args.seed, setting, progress)
        print(f"### {setting_name}\n")
        print("| configuration | scenes | found | visible | false | error px | inward px | debiased px | ms | clutter |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        for k, config in enumerate(configs):
            progress(f"{setting_name}: {k + 1}/{len(configs)} {config.name}")
            detector = build(config, robot.spec)
            subset = images[:args.slow_scenes] if config.slow else images
            tally = measure(detector, subset, 1 if config.slow else args.repeats)
            if config.name not in clutter_rates and clutter and not config.slow:
                clutter_rates[config.name] = clutter_rate(detector, clutter)
            print(tally.row(config.name, len(subset), clutter_rates.get(config.name)), flush=True)
        print()
    progress("done\n")


if __name__ == "__main__":
    main()
