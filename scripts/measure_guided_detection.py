"""Measure guided detection on MuJoCo renders: recall of visible markers, false ids, corners, time.

    python -m scripts.measure_guided_detection [--scenes N] [--hanging N] [--seed S] [--repeats R]
                                                   [--no-ablation]

Scene i is fidex.service.sim.sample_world(robot, default_rng([seed, i])) at 1280x720, f = 900 px
(the last --hanging of them on a ceiling), at rest. Truth comes from the world: link poses
(base_T_links), camera pose, and MuJoCo's per-pixel geom ids for occlusion. The first pass is
fidex_graph.vision.detection's default detector (board recovery on); guided detection
(fidex_graph.vision.guided_detection) then searches from a predicted state: the true one, and the
true one perturbed as a tracker's prediction would be (SETTINGS: joints normal with the given
sigma, the camera moved by the given distance and turned by the given angle, random directions,
default_rng([seed, i, setting])).

A marker is *visible* when its board faces the camera (board_visibility.MAX_FACING_ANGLE_DEG,
80 deg), all four corners are inside the image, and at least VISIBLE_SEEN_FRACTION of the
pixels inside its outline show its own board: nothing covers it, neither a link nor another
board. Columns:
  recall    first pass / with guided detection: found visible markers / visible markers
  false     detections whose id is not in front of the camera inside the image, or whose
            corners lie more than WRONG_PLACE_PX (mean) from that marker's
  within 65 deg  recall of the visible markers on boards seen less than 65 deg off face-on
  covered   guided detections of partly covered markers at the right place (not in recall)
  corner    RMS per coordinate (px) after removing the image's one inward shift (estimated from
            all of the image's correct detections, as the estimator does), for first-pass
            markers, guided ones, and the recovered (unrefined) ones of each
  bias      mean remaining inward shift (px) of guided corners against that image shift
  ms        per frame, fastest of --repeats, wall clock and CPU time of the process: the first
            pass; guided detection (expected_markers + guided_detect), median and p90
The ablation table changes one choice at a time (GuidedSettings, or how far off face-on boards
are searched) and runs with the typical and the hard prediction.
Progress goes to stderr, markdown to stdout; docs/detector.md keeps a run's tables.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from fidex_graph.vision.board_observation import group_by_board
from fidex_graph.vision.board_visibility import MAX_FACING_ANGLE_DEG, board_marker_pixels, cos_view_angle, faces_camera
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.corner_noise import debiased_corner_errors
from fidex_graph.vision.detection import MarkerDetection, detect_markers, make_detector
from fidex_graph.vision.guided_detection import (GUIDED_MAX_VIEW_ANGLE_DEG, GUIDED_PARAMETERS, GuidedSettings,
                                                 expected_markers, guided_detect)
from fidex_graph.model.robots import Robot, load_robot
from fidex_graph.model.transforms import axis_angle_to_matrix, invert

WRONG_PLACE_PX = 3.0  # as scripts/measure_detector.py
VISIBLE_SEEN_FRACTION = 0.99  # of a marker's pixels showing its own board; the rest allows for pixel rounding


@dataclass(frozen=True)
class Perturbation:
    joint_sigma_deg: float  # each joint's prediction error, normal
    camera_mm: float  # the camera's position error (exact length, random direction)
    camera_deg: float  # the camera's rotation error (exact angle, random axis)


SETTINGS = {"true state": Perturbation(0.0, 0.0, 0.0),
            "typical (0.5 deg, 2 mm, 0.1 deg)": Perturbation(0.5, 2.0, 0.1),
            "hard (2 deg, 5 mm, 0.5 deg)": Perturbation(2.0, 5.0, 0.5)}
TYPICAL, HARD = list(SETTINGS)[1:]


@dataclass(frozen=True)
class Variant:
    name: str
    settings: GuidedSettings = GuidedSettings()
    max_view_angle_deg: float = GUIDED_MAX_VIEW_ANGLE_DEG


def _windows(low: int, high: int, step: int) -> dict:
    return {**GUIDED_PARAMETERS, "adaptiveThreshWinSizeMin": low, "adaptiveThreshWinSizeMax": high,
            "adaptiveThreshWinSizeStep": step}


DEFAULT = Variant("guided detection (library default)")
ABLATIONS = [
    DEFAULT,
    Variant("no sharpening", replace(DEFAULT.settings, sharpen_amount=0.0)),
    Variant("sharpening amount 1", replace(DEFAULT.settings, sharpen_amount=1.0)),
    Variant("upscale 2, windows 5, 9, 13", replace(DEFAULT.settings, upscale=2, parameters=_windows(5, 13, 4))),
    Variant("upscale 1, windows 3, 5, 7", replace(DEFAULT.settings, upscale=1, parameters=_windows(3, 7, 2))),
    Variant("windows 9, 15, 21", replace(DEFAULT.settings, parameters=_windows(9, 21, 6))),
    Variant("windows 7, 19", replace(DEFAULT.settings, parameters=_windows(7, 19, 12))),
    Variant("windows 5, 9, .., 21", replace(DEFAULT.settings, parameters=_windows(5, 21, 4))),
    Variant("upscale 2, windows 5, 13", replace(DEFAULT.settings, upscale=2, parameters=_windows(5, 13, 8))),
    Variant("errorCorrectionRate 0.6 (OpenCV's)",
            replace(DEFAULT.settings, parameters={**GUIDED_PARAMETERS, "errorCorrectionRate": 0.6})),
    Variant("no board recovery in the crop", replace(DEFAULT.settings, recover=False)),
    Variant("predictions not following first-pass markers", replace(DEFAULT.settings, follow_found=False)),
    Variant("no inward-shift matching", replace(DEFAULT.settings, match_inward_shift=False)),
    Variant("boards up to 65 deg off face-on", max_view_angle_deg=65.0),
    Variant("boards up to 80 deg off face-on", max_view_angle_deg=MAX_FACING_ANGLE_DEG),
]
NEAR_FACE_ON_DEG = 65.0  # recall is also given for the visible markers seen closer than this to face-on
SIDE_BINS_PX = (0, 12, 14, 16, 18, 21, 25, np.inf)
ANGLE_BINS_DEG = (0, 30, 45, 55, 65, 70, MAX_FACING_ANGLE_DEG)


@dataclass
class Frame:
    image: np.ndarray
    truth: dict[int, np.ndarray]  # every marker in front of the camera and inside the image: (4, 2) px
    visible: set[int]
    side_px: dict[int, float]  # visible markers' mean side
    view_deg: dict[int, float]  # visible markers' board view angle
    camera_T_links: dict[str, np.ndarray]  # true, for the corner errors
    angles: np.ndarray  # true link angles (rad)
    base_T_camera: np.ndarray
    camera: CameraIntrinsics


def sim_frames(robot: Robot, scenes: int, hanging: int, seed: int, progress) -> list[Frame]:
    from fidex.service.sim import sample_world  # MuJoCo only when measuring

    frames = []
    for index in range(scenes):
        with sample_world(robot, np.random.default_rng([seed, index]), upside_down=index >= scenes - hanging) as world:
            frames.append(_frame(robot, world))
        progress(f"rendered {index + 1}/{scenes}")
    return frames


def _frame(robot: Robot, world) -> Frame:
    camera_T_base = invert(world.base_T_camera)
    camera_T_links = {link: camera_T_base @ pose for link, pose in world.base_T_links().items()}
    seen = world.render_boards_seen()
    truth, visible, side, view = {}, set(), {}, {}
    for index, board in enumerate(robot.spec.boards):
        camera_T_board = camera_T_links[board.link] @ board.link_T_board
        pixels = board_marker_pixels(board, camera_T_board, world.camera)
        truth.update(pixels)
        if not faces_camera(camera_T_board):
            continue
        for marker_id, corners in pixels.items():
            if _seen_fraction(seen, corners, index) >= VISIBLE_SEEN_FRACTION:
                visible.add(marker_id)
                side[marker_id] = float(np.mean(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1)))
                view[marker_id] = float(np.degrees(np.arccos(np.clip(cos_view_angle(camera_T_board), -1, 1))))
    return Frame(world.render(), truth, visible, side, view, camera_T_links, world.link_angles(),
                 world.base_T_camera, world.camera)


def _seen_fraction(seen: np.ndarray, corners: np.ndarray, board_index: int) -> float:
    """Fraction of the pixel centres inside the quad `corners` that show board `board_index`."""
    mask = np.zeros(seen.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(corners * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    inside = mask.astype(bool)
    return float(np.mean(seen[inside] == board_index)) if inside.any() else 0.0


def predicted_state(frame: Frame, perturbation: Perturbation, rng: np.random.Generator):
    """(angles, base_T_camera) off the truth by `perturbation`."""
    angles = frame.angles + np.radians(rng.normal(0.0, perturbation.joint_sigma_deg, len(frame.angles)))
    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    camera_T_predicted = np.eye(4)
    camera_T_predicted[:3, :3] = axis_angle_to_matrix(axis, np.radians(perturbation.camera_deg))
    camera_T_predicted[:3, 3] = direction * perturbation.camera_mm * 1e-3
    return angles, frame.base_T_camera @ camera_T_predicted


def fastest_ms(call, repeats: int):
    """(wall ms, CPU ms of the whole process, result): each the fastest of `repeats` calls."""
    wall, cpu, result = np.inf, np.inf, None
    for _ in range(repeats):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = call()
        wall, cpu = min(wall, time.perf_counter() - start), min(cpu, time.process_time() - start_cpu)
    return wall * 1e3, cpu * 1e3, result


@dataclass
class Tally:
    visible: int = 0
    first: int = 0
    guided: int = 0
    false_first: int = 0
    false_guided: int = 0
    covered: int = 0
    errors: dict = field(default_factory=lambda: {k: [] for k in ("first", "first recovered", "guided",
                                                                   "guided recovered")})
    bias: list = field(default_factory=list)  # guided corners' remaining inward shift (px)
    ms: list = field(default_factory=list)  # wall clock
    cpu_ms: list = field(default_factory=list)
    hits: list = field(default_factory=list)  # (side px, view deg, found first, found with guided)
    prediction_px: list = field(default_factory=list)  # predicted corner error of visible markers

    def add(self, robot: Robot, frame: Frame, first: list[MarkerDetection], guided: list[MarkerDetection],
            expected: dict[int, np.ndarray]) -> None:
        right_first = [d for d in first if _at_right_place(d, frame)]
        right_guided = [d for d in guided if _at_right_place(d, frame)]
        self.false_first += len(first) - len(right_first)
        self.false_guided += len(guided) - len(right_guided)
        first_ids, guided_ids = {d.marker_id for d in right_first}, {d.marker_id for d in right_guided}
        self.visible += len(frame.visible)
        self.first += len(first_ids & frame.visible)
        self.guided += len((first_ids | guided_ids) & frame.visible)
        self.covered += len(guided_ids - frame.visible)
        for marker_id in frame.visible:
            self.hits.append((frame.side_px[marker_id], frame.view_deg[marker_id], marker_id in first_ids,
                              marker_id in first_ids | guided_ids))
            if marker_id in expected:
                self.prediction_px.extend(np.linalg.norm(expected[marker_id] - frame.truth[marker_id], axis=1))
        self._add_corner_errors(robot, frame, right_first, right_guided)

    def _add_corner_errors(self, robot, frame, first, guided) -> None:
        observations = group_by_board(robot.spec, first + guided, frame.camera)
        if not observations:
            return
        errors, _ = debiased_corner_errors(observations, frame.camera.camera_matrix, frame.camera_T_links)
        kind = {d.marker_id: "first" for d in first} | {d.marker_id: "guided" for d in guided}
        recovered = {d.marker_id: d.recovered for d in first + guided}
        ids = [marker_id for o in observations for marker_id in o.marker_ids]
        for marker_id, corner_errors in zip(ids, errors.reshape(-1, 4, 2)):
            name = kind[marker_id] + (" recovered" if recovered[marker_id] else "")
            self.errors[name].append(corner_errors)
            if kind[marker_id] == "guided":
                truth = frame.truth[marker_id]
                inward = truth.mean(axis=0) - truth
                inward /= np.linalg.norm(inward, axis=1, keepdims=True)
                self.bias.append(float(np.mean(np.sum(corner_errors * inward, axis=1))))


def _at_right_place(detection: MarkerDetection, frame: Frame) -> bool:
    truth = frame.truth.get(detection.marker_id)
    return truth is not None and np.linalg.norm(detection.corners - truth, axis=1).mean() <= WRONG_PLACE_PX


def _rms(errors: list) -> str:
    """RMS per coordinate (px) of per-marker corner errors, and how many markers."""
    return f"{_rms_px(errors):.2f} ({len(errors)})" if errors else "–"


def _percent(part: int, whole: int) -> str:
    return f"{100 * part / max(whole, 1):.1f} %"


def _rms_px(errors: list) -> float:
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan")


def print_main_table(tallies: dict[str, Tally], first_ms: list[float], first_cpu_ms: list[float]) -> None:
    print("| prediction | visible | recall first pass | recall guided | within 65 deg: first / guided "
          "| false (first / guided) | covered "
          "| corner px: first (n) | first recovered | guided | guided recovered | bias px "
          "| ms wall: first | guided median / p90 | ms CPU: first | guided median / p90 "
          "| prediction error px median / p90 |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, t in tallies.items():
        near = np.array([h for h in t.hits if h[1] < NEAR_FACE_ON_DEG]).reshape(-1, 4)
        print(f"| {name} | {t.visible} | {_percent(t.first, t.visible)} | {_percent(t.guided, t.visible)} "
              f"| {_percent(near[:, 2].sum(), len(near))} / {_percent(near[:, 3].sum(), len(near))} "
              f"| {t.false_first} / {t.false_guided} | {t.covered} | {_rms(t.errors['first'])} "
              f"| {_rms(t.errors['first recovered'])} | {_rms(t.errors['guided'])} "
              f"| {_rms(t.errors['guided recovered'])} | {np.mean(t.bias):+.2f} "
              f"| {np.median(first_ms):.1f} | {np.median(t.ms):.1f} / {np.percentile(t.ms, 90):.1f} "
              f"| {np.median(first_cpu_ms):.1f} | {np.median(t.cpu_ms):.1f} / {np.percentile(t.cpu_ms, 90):.1f} "
              f"| {np.median(t.prediction_px):.1f} / {np.percentile(t.prediction_px, 90):.1f} |")
    print()


def print_breakdown(tallies: dict[str, Tally]) -> None:
    for label, column, bins, unit in (("marker side", 0, SIDE_BINS_PX, "px"),
                                      ("view angle", 1, ANGLE_BINS_DEG, "deg")):
        print(f"| {label} ({unit}) | visible | first pass | " + " | ".join(tallies) + " |")
        print("|---|---|---|" + "---|" * len(tallies))
        for low, high in zip(bins[:-1], bins[1:]):
            rows = [np.array([h for h in t.hits if low <= h[column] < high]).reshape(-1, 4) for t in tallies.values()]
            if not len(rows[0]):
                continue
            span = f"≥ {low:g}" if np.isinf(high) else f"{low:g}–{high:g}"
            print(f"| {span} | {len(rows[0])} | {100 * rows[0][:, 2].mean():.0f} % | "
                  + " | ".join(f"{100 * r[:, 3].mean():.0f} %" for r in rows) + " |")
        print()


def print_ablation(tallies: dict[tuple[str, str], Tally]) -> None:
    print("| variant | recall, typical | recall, hard | false | guided corner px | bias px "
          "| ms CPU median / p90 (typical) |")
    print("|---|---|---|---|---|---|---|")
    for variant in ABLATIONS:
        typical, hard = tallies[variant.name, TYPICAL], tallies[variant.name, HARD]
        print(f"| {variant.name} | {_percent(typical.guided, typical.visible)} | {_percent(hard.guided, hard.visible)} "
              f"| {typical.false_guided + hard.false_guided} | {_rms_px(typical.errors['guided']):.2f} "
              f"| {np.mean(typical.bias):+.2f} "
              f"| {np.median(typical.cpu_ms):.1f} / {np.percentile(typical.cpu_ms, 90):.1f} |")
    print()


def run_guided(robot: Robot, detector, frame: Frame, first: list[MarkerDetection], variant: Variant,
               prediction: tuple[np.ndarray, np.ndarray], repeats: int, tally: Tally) -> None:
    angles, base_T_camera = prediction

    def guided_pass():
        expected = expected_markers(robot.spec, robot.model, frame.camera, base_T_camera, angles,
                                    max_view_angle_deg=variant.max_view_angle_deg)
        return expected, guided_detect(detector, frame.image, expected, first, settings=variant.settings)

    wall, cpu, (expected, guided) = fastest_ms(guided_pass, repeats)
    tally.ms.append(wall)
    tally.cpu_ms.append(cpu)
    tally.add(robot, frame, first, guided, expected)


def main(argv: list[str] | None = None) -> None:
    lines = __doc__.splitlines()
    parser = argparse.ArgumentParser(description=lines[0], epilog="\n".join(lines[3:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=40, help="simulated scenes (default 40)")
    parser.add_argument("--hanging", type=int, default=10, help="how many of them hang from a ceiling (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the worlds and perturbations (default 0)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per frame, fastest kept (default 3)")
    parser.add_argument("--no-ablation", dest="ablation", action="store_false",
                        help="skip the table that changes one choice at a time (the longest part)")
    args = parser.parse_args(argv)
    if not 0 <= args.hanging <= args.scenes or args.repeats < 1:
        parser.error("need 0 <= --hanging <= --scenes and --repeats >= 1")

    def progress(message: str) -> None:
        print(f"\r\033[K{message}", end="", file=sys.stderr, flush=True)

    robot = load_robot("so100")
    detector = make_detector(robot.spec)
    load_before = os.getloadavg()[0]
    frames = sim_frames(robot, args.scenes, args.hanging, args.seed, progress)
    main_tallies = {name: Tally() for name in SETTINGS}
    ablation = {(v.name, s): Tally() for v in ABLATIONS for s in (TYPICAL, HARD)} if args.ablation else {}
    first_ms, first_cpu_ms = [], []
    for index, frame in enumerate(frames):
        progress(f"detecting {index + 1}/{len(frames)}")
        wall, cpu, first = fastest_ms(lambda: detect_markers(detector, frame.image), args.repeats)
        first_ms.append(wall)
        first_cpu_ms.append(cpu)
        for setting, (name, perturbation) in enumerate(SETTINGS.items()):
            prediction = predicted_state(frame, perturbation, np.random.default_rng([args.seed, index, setting]))
            run_guided(robot, detector, frame, first, DEFAULT, prediction, args.repeats, main_tallies[name])
            for variant in ABLATIONS if name in (TYPICAL, HARD) and args.ablation else ():
                run_guided(robot, detector, frame, first, variant, prediction, args.repeats,
                           ablation[variant.name, name])
    progress("done\n")
    print(f"{args.scenes} MuJoCo scenes ({args.hanging} hanging), seed {args.seed}, 1280x720; {platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, OpenCV {cv2.__version__} "
          f"({cv2.getNumThreads()} threads); load average {load_before:.1f} before, {os.getloadavg()[0]:.1f} after\n")
    print_main_table(main_tallies, first_ms, first_cpu_ms)
    print_breakdown(main_tallies)
    if ablation:
        print_ablation(ablation)

if __name__ == "__main__":
    main()
