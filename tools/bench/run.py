"""One benchmark run: state estimation, robustness and extrinsics on simulated frames."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fidex_graph.vision.board_observation import board_pose_hypotheses, group_by_board, refined_pose
from fidex_graph.vision.corner_noise import debiased_corner_errors, pooled_noise
from fidex_graph.graph.crlb import corner_crlb, efficiency
from fidex_graph.vision.detection import detect_markers, make_detector
from fidex_graph.model.exoskeleton import BoardSpec
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import sample_scene
from fidex_graph.model.transforms import invert, make_transform, rotation_angle
from fidex.service.excitation import SweepShape
from fidex.service.sim.world import SimWorld
from fidex.tools.bench.frames import SimFrame, simulated_frames
from fidex.tools.bench.methods import Methods
from fidex.tools.bench.metrics import FrameScore, failed, score

OBSERVABLE_BOUND_DEG = 1.0  # a joint is observable when its Cramér-Rao bound is under this
BASE_MARKERS = 4  # state-estimation views show at least this many base-board markers
ROBUSTNESS_METHODS = ("ours_enc", "ours_noenc", "just_enc")
OCCLUSIONS = (1, 3, 4)
HAND_EYE_POSES = 10
HAND_EYE_METHODS = {"handeye_tsai": cv2.CALIB_HAND_EYE_TSAI, "handeye_park": cv2.CALIB_HAND_EYE_PARK,
                    "handeye_daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS}


@dataclass(frozen=True)
class BenchSize:
    worlds: int
    poses_per_world: int
    robustness_frames: int
    hand_eye_worlds: int
    control_worlds: int = 2  # the control table: worlds, each calibrated once ...
    control_targets_per_world: int = 4  # ... and sent to this many targets
    # ... after its calibration sweep: `fidex calibrate --sweep`'s default in a full run, one narrow
    # cycle (docs/calibration.md's quick look) with a frame a rest in a quick one
    control_sweep: SweepShape = SweepShape()
    latency_frames: int = 30  # estimator frames timed in the latency table
    grasp_placements: int = 2  # the grasp table's puck placements, each grasped by every calibration

    @classmethod
    def quick(cls) -> "BenchSize":
        return cls(worlds=4, poses_per_world=10, robustness_frames=12, hand_eye_worlds=2, control_worlds=2,
                   control_targets_per_world=4, control_sweep=SweepShape(cycles=1, levels=2, share=0.3, frames_per_stop=1),
                   latency_frames=30, grasp_placements=2)

    @classmethod
    def full(cls) -> "BenchSize":
        return cls(worlds=10, poses_per_world=20, robustness_frames=40, hand_eye_worlds=5, control_worlds=5,
                   control_targets_per_world=8, latency_frames=100, grasp_placements=20)


@dataclass
class FrameRecord:
    """What the tables and plots need of one frame, once its world is gone."""

    distance_m: float
    boards_seen: int
    scores: dict[str, FrameScore]
    bound_sigmas: np.ndarray | None = None  # (n,) rad, corners alone; filled in once the run's noise is known
    bound_camera: np.ndarray | None = None  # 6x6, base_T_camera tangent


@dataclass
class StateResults:
    records: list[FrameRecord] = field(default_factory=list)
    corner_noise_px: float = 0.0
    recovered_noise_px: float = 0.0


def state_estimation(robot: Robot, methods: Methods, seed: int, size: BenchSize, progress) -> StateResults:
    rng = np.random.default_rng([seed, 1])
    results = StateResults()
    errors, recovered, kept = [], [], []
    total = size.worlds * size.poses_per_world
    for frame in simulated_frames(robot, rng, size.worlds, size.poses_per_world, base_markers=BASE_MARKERS):
        results.records.append(FrameRecord(frame.distance_m, frame.boards_seen, _score_all(robot, methods, frame,
                                                                                            methods.names)))
        camera_T_base = invert(frame.base_T_camera)
        truth = {link: camera_T_base @ pose for link, pose in frame.world.base_T_links().items()}
        e, r = debiased_corner_errors(frame.observations, frame.world.camera.camera_matrix, truth)
        errors.append(e)
        recovered.append(r)
        kept.append((frame.observations, frame.world.camera.camera_matrix, frame.angles, frame.base_T_camera))
        progress("state estimation", len(results.records), total)
    results.corner_noise_px, results.recovered_noise_px = pooled_noise(errors, recovered)
    for record, (observations, camera_matrix, angles, base_T_camera) in zip(results.records, kept):
        if observations:
            bound = corner_crlb(robot.model, observations, camera_matrix, angles, base_T_camera,
                                results.corner_noise_px, results.recovered_noise_px)
            record.bound_sigmas, record.bound_camera = bound.joint_sigmas, bound.camera_covariance
    return results


def _score_all(robot: Robot, methods: Methods, frame: SimFrame, names) -> dict[str, FrameScore]:
    out = {}
    for name in names:
        result = methods.run(name, frame)
        mask = None if result.angles is None else frame.world.render_robot_mask_at(result.angles, result.base_T_camera)
        out[name] = score(robot, frame.angles, frame.base_T_camera, frame.true_mask, result.angles,
                          result.base_T_camera, mask, result.ms)
    return out


def observable(record: FrameRecord) -> np.ndarray:
    if record.bound_sigmas is None:
        return np.zeros(0, bool)
    return record.bound_sigmas < np.radians(OBSERVABLE_BOUND_DEG)


def state_rows(results: StateResults, names) -> list[dict]:
    rows = []
    for name in names:
        scores = [r.scores[name] for r in results.records]
        answered = [s for s in scores if s.answered]
        fails = [failed(r.scores[name], observable(r)) if r.bound_sigmas is not None else not r.scores[name].answered
                 for r in results.records]
        row = {"method": name, **_medians(answered, ("mask_iou", "ee_trans_mm", "ee_rot_deg", "joint_l2_rad",
                                                     "cam_trans_mm", "cam_rot_deg")),
               "ms_per_frame": _median([s.ms for s in scores]), "fail_rate": float(np.mean(fails)),
               "frames": len(scores), "answered": len(answered) / max(len(scores), 1)}
        if name.startswith("ours"):
            row["efficiency"] = _efficiency(results, name)
        rows.append(row)
    rows.append(_bound_row(results))
    return rows


def _medians(scores: list[FrameScore], keys) -> dict:
    return {key: _median([getattr(s, key) for s in scores]) for key in keys}


def _median(values) -> float | None:
    values = [v for v in values if v is not None and np.isfinite(v)]
    return float(np.median(values)) if values else None


def _efficiency(results: StateResults, name: str) -> float | None:
    """1 / (robust spread of observable-joint error over its bound)^2; 1.0 is the bound itself."""
    z = []
    for record in results.records:
        frame_score = record.scores[name]
        if frame_score.answered and record.bound_sigmas is not None:
            seen = observable(record)
            z += (frame_score.joint_errors_rad[seen] / record.bound_sigmas[seen]).tolist()
    return efficiency(z)


def _bound_row(results: StateResults) -> dict:
    """The Cramér-Rao bound of the corners alone, at the noise measured in this run, as a row: the
    camera over every frame that sees the base board, the joint L2 (√Σσ²) over the frames in which
    every joint is observable (`frames` counts those)."""
    joint, trans, rot = [], [], []
    for record in results.records:
        if record.bound_sigmas is None:
            continue
        if np.all(np.isfinite(record.bound_sigmas)):
            joint.append(float(np.sqrt(np.sum(record.bound_sigmas**2))))
        if np.all(np.isfinite(record.bound_camera)):
            trans.append(float(np.sqrt(np.trace(record.bound_camera[3:, 3:])) * 1e3))
            rot.append(float(np.degrees(np.sqrt(np.trace(record.bound_camera[:3, :3])))))
    return {"method": "crlb", "mask_iou": None, "ee_trans_mm": None, "ee_rot_deg": None,
            "joint_l2_rad": _median(joint), "cam_trans_mm": _median(trans), "cam_rot_deg": _median(rot),
            "ms_per_frame": None, "fail_rate": None, "frames": len(joint)}


def robustness(robot: Robot, methods: Methods, seed: int, size: BenchSize, progress) -> list[dict]:
    """Link boards occluded (their detections removed, as a sticker over them would), and the arm upside down."""
    rows = []
    conditions = [(f"{k}_boards_occluded", k, False) for k in OCCLUSIONS] + [("upside_down", 0, True),
                                                                            ("base_board_hidden", 0, False)]
    for c, (condition, hidden, upside_down) in enumerate(conditions):
        rng = np.random.default_rng([seed, 2, c])
        worlds = max(1, size.robustness_frames // size.poses_per_world)
        per_world = int(np.ceil(size.robustness_frames / worlds))
        scores = {name: [] for name in ROBUSTNESS_METHODS}
        for frame in simulated_frames(robot, rng, worlds, per_world, upside_down=upside_down,
                                      base_markers=BASE_MARKERS):
            if condition == "base_board_hidden":
                frame.observations = [o for o in frame.observations if o.board.link != robot.model.root]
            if hidden:
                links = [o.board.name for o in frame.observations if o.board.link != robot.model.root]
                drop = set(rng.choice(links, size=min(hidden, len(links)), replace=False)) if links else set()
                frame.observations = [o for o in frame.observations if o.board.name not in drop]
            for name, frame_score in _score_all(robot, methods, frame, ROBUSTNESS_METHODS).items():
                scores[name].append(frame_score)
            progress(f"robustness {condition}", len(scores[ROBUSTNESS_METHODS[0]]), worlds * per_world)
        for name in ROBUSTNESS_METHODS:
            answered = [s for s in scores[name] if s.answered]
            rows.append({"method": name, "condition": condition, **_medians(answered, ("mask_iou", "joint_l2_rad")),
                         "answered": len(answered) / max(len(scores[name]), 1), "frames": len(scores[name])})
    return rows


def extrinsics(robot: Robot, methods: Methods, seed: int, size: BenchSize, progress) -> list[dict]:
    """OpenCV hand-eye calibration from HAND_EYE_POSES arm poses (gripper board seen, encoder
    readings as the robot poses) against our single-image camera, in the same worlds."""
    detector = make_detector(robot.spec)
    errors = {name: [] for name in [*HAND_EYE_METHODS, "ours_single_image"]}
    gripper = hand_eye_board(robot)
    for w in range(size.hand_eye_worlds):
        rng = np.random.default_rng([seed, 3, w])
        first = sample_scene(robot, rng)
        with SimWorld(robot, rng, first.camera, first.base_T_camera, initial_angles=first.angles) as world:
            poses = _hand_eye_poses(robot, world, rng, detector, gripper)
            if len(poses) < 3:
                continue
            truth = world.base_T_camera
            for name, flag in HAND_EYE_METHODS.items():
                errors[name].append(_pose_error(truth, _hand_eye(robot, poses, flag)))
            for frame in poses:
                result = methods.run("ours_enc", frame)
                if result.base_T_camera is not None:
                    errors["ours_single_image"].append(_pose_error(truth, result.base_T_camera))
        progress("extrinsics", w + 1, size.hand_eye_worlds)
    return [{"method": name, "cam_trans_mm": _median([e[0] for e in values]),
             "cam_rot_deg": _median([e[1] for e in values]), "trials": len(values)}
            for name, values in errors.items()]


def _hand_eye_poses(robot, world: SimWorld, rng, detector, gripper) -> list[SimFrame]:
    frames = []
    for _ in range(8 * HAND_EYE_POSES):
        if len(frames) == HAND_EYE_POSES:
            break
        angles = sample_scene(robot, rng).angles  # only the arm moves; the camera stays
        world.command(dict(zip(robot.model.joint_names, (angles - world.faults.offsets_rad).tolist())))
        world.settle()
        observations = group_by_board(robot.spec, detect_markers(detector, world.render()), world.camera)
        seen = [o for o in observations if o.board.name == gripper.name]
        if seen and len(seen[0].marker_ids) >= 4:
            frames.append(SimFrame(world, len(frames), world.link_angles(), world.base_T_camera,
                                   world.encoder_readings(), world.faults.offsets_rad.copy(), None, observations, 0.0))
    return frames


def hand_eye_board(robot: Robot) -> BoardSpec:
    """The board that rides the end effector's link (robot.toml's end_effector), as a hand-eye target."""
    hand = robot.model.body_of(robot.facts.end_effector_link)
    boards = [board for board in robot.spec.boards if board.link == hand]
    if not boards:
        raise ValueError(f"{robot.name}: no board on {hand}, the end effector's link: no hand-eye target")
    return max(boards, key=lambda board: len(board.ids))


def _hand_eye(robot: Robot, frames: list[SimFrame], flag: int) -> np.ndarray:
    """base_T_camera from eye-to-hand calibration: the board rides the gripper, the camera stands still."""
    rotations_b2g, translations_b2g, rotations_t2c, translations_t2c = [], [], [], []
    camera_matrix = frames[0].world.camera.camera_matrix
    target = hand_eye_board(robot)
    for frame in frames:
        readings = np.array([frame.encoders[n] for n in robot.model.joint_names])
        gripper_T_base = invert(robot.model.link_poses(readings)[target.link])
        board = next(o for o in frame.observations if o.board.name == target.name)
        camera_T_board, _ = refined_pose(board, board_pose_hypotheses(board, camera_matrix)[0].camera_T_board,
                                         camera_matrix, 0.5)
        rotations_b2g.append(gripper_T_base[:3, :3])
        translations_b2g.append(gripper_T_base[:3, 3])
        rotations_t2c.append(camera_T_board[:3, :3])
        translations_t2c.append(camera_T_board[:3, 3])
    rotation, translation = cv2.calibrateHandEye(rotations_b2g, translations_b2g, rotations_t2c, translations_t2c,
                                                 method=flag)
    return make_transform(rotation, translation.ravel())


def _pose_error(truth: np.ndarray, estimate: np.ndarray) -> tuple[float, float]:
    difference = invert(truth) @ estimate
    return float(np.linalg.norm(difference[:3, 3]) * 1e3), float(np.degrees(rotation_angle(difference[:3, :3])))
