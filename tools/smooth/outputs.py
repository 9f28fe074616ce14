"""What `fidex smooth` writes for an episode: states.jsonl, summary.json, joints.png, overlay.mp4 and
its Rerun view (formats: docs/smooth.md)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np

from fidex_graph.solve.estimator import estimate_frame
from fidex_graph.solve.pipeline import FrameResult
from fidex_graph.solve.report import frame_json
from fidex_graph.model.robots import Robot
from fidex_graph.solve.smoothing import SmoothedEpisode

SUMMARY_SCHEMA = "fidex.smooth_summary/1"
PLOT_VISION_POINTS = 20  # joints.png solves about this many frames alone (each costs a per-frame estimate)


def write_states(path: Path, robot: str, episode: str, stamps: list[float], results: list[FrameResult]) -> None:
    """One `fidex estimate` object a line, with the frame's number within the episode and its stamp first."""
    with path.open("w") as out:
        for k, (stamp, result) in enumerate(zip(stamps, results)):
            record = {"frame": k, "stamp": stamp, **frame_json(f"{episode}#{k}", robot, result)}
            out.write(json.dumps(record) + "\n")


def summary(robot: Robot, episode, smoothed: SmoothedEpisode, processing_s: float) -> dict:
    names = robot.model.joint_names
    frames = len(smoothed.estimates)
    out = {
        "schema": SUMMARY_SCHEMA, "robot": robot.name, "episode": episode.name, "episode_index": episode.index,
        "source": episode.source, "frames": frames,
        "seconds": float(smoothed.stamps[-1] - smoothed.stamps[0]) if frames > 1 else 0.0,
        "processing_s": round(processing_s, 3), "frames_per_s": round(frames / max(processing_s, 1e-9), 2),
        "smoothing": "causal" if smoothed.calibration is None and not smoothed.cameras else "batch",
        "status_counts": dict(Counter(e.status for e in smoothed.estimates)),
        "predicted_frames": sum(e.predicted for e in smoothed.estimates),
        "reading_units": episode.reading_units, "cameras": _cameras(smoothed),
    }
    calibration = smoothed.calibration
    if calibration is not None:
        out.update(offsets=dict(zip(names, calibration.offsets.tolist())),
                   offset_sigmas=dict(zip(names, calibration.offset_sigmas.tolist())),
                   play=dict(zip(names, calibration.play.tolist())),
                   play_sigmas=dict(zip(names, calibration.play_sigmas.tolist())))
    elif smoothed.estimates and smoothed.estimates[-1].offsets is not None:  # the causal pass's, at the end
        last = smoothed.estimates[-1]
        out.update(offsets=last.offsets, offset_sigmas=last.offset_sigmas, play=last.play, play_sigmas=last.play_sigmas)
    if smoothed.motor_map is not None:
        out["motor_map"] = {name: {"scale": m.scale, "offset_rad": m.offset_rad, "offset_sigma_rad": m.offset_sigma_rad}
                            for name, m in zip(names, smoothed.motor_map) if m is not None}
    return out


def _cameras(smoothed: SmoothedEpisode) -> list[dict]:
    """Each static camera pose with its sigmas and the frame it starts at; the causal pass's last pose otherwise."""
    out = []
    if smoothed.cameras:
        for segment, (pose, covariance) in sorted(smoothed.cameras.items()):
            sigmas = np.sqrt(np.maximum(np.diag(covariance), 0.0))
            out.append({"segment": segment, "from_frame": smoothed.segments.index(segment),
                        "base_T_camera": pose.tolist(),
                        "sigmas": {"rotation_rad": sigmas[:3].tolist(), "translation_m": sigmas[3:].tolist()}})
    else:
        last = next((e for e in reversed(smoothed.estimates) if e.base_T_camera is not None), None)
        if last is not None:
            sigmas = np.sqrt(np.maximum(np.diag(last.camera_covariance), 0.0))
            out.append({"segment": smoothed.segments[-1], "from_frame": None, "base_T_camera": last.base_T_camera.tolist(),
                        "sigmas": {"rotation_rad": sigmas[:3].tolist(), "translation_m": sigmas[3:].tolist()}})
    return out


def plot_joints(path: Path, robot: Robot, episode, smoothed: SmoothedEpisode) -> None:
    """Each joint over time: the smoothed angle with its band, frames solved alone, the mapped readings."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = robot.model.joint_names
    stamps = np.array(smoothed.stamps)
    angles = np.degrees([[e.joints.get(n, np.nan) for n in names] for e in smoothed.estimates])
    sigmas = np.degrees([[e.joint_sigmas.get(n, np.nan) for n in names] for e in smoothed.estimates])
    alone_k, alone, alone_sigma = _frames_alone(robot, smoothed)
    mapped = _mapped_readings(robot, smoothed)
    figure, axes = plt.subplots(len(names), 1, figsize=(10, 2.0 * len(names)), sharex=True)
    for j, (axis, name) in enumerate(zip(np.atleast_1d(axes), names)):
        axis.fill_between(stamps, angles[:, j] - sigmas[:, j], angles[:, j] + sigmas[:, j], color="C0", alpha=0.25,
                          linewidth=0)
        axis.plot(stamps, angles[:, j], color="C0", linewidth=1.2, label="smoothed ±σ")
        if mapped is not None:
            axis.plot(stamps, np.degrees(mapped[:, j]), color="C2", linewidth=0.8, label="readings, mapped")
        if len(alone_k):
            axis.errorbar(stamps[alone_k], alone[:, j], yerr=alone_sigma[:, j], fmt=".", color="C1", markersize=3,
                          elinewidth=0.6, label="frame alone ±σ")
        axis.set_ylabel(f"{name} (°)", fontsize=8)
        axis.tick_params(labelsize=7)
    np.atleast_1d(axes)[0].legend(fontsize=7, loc="upper right", ncol=3)
    np.atleast_1d(axes)[-1].set_xlabel("time (s)")
    figure.suptitle(f"{robot.name} · {episode.name}", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _frames_alone(robot: Robot, smoothed: SmoothedEpisode):
    """About PLOT_VISION_POINTS frames solved on their own (deg): what one image says, for comparison."""
    names = robot.model.joint_names
    ks, angles, sigmas = [], [], []
    step = max(1, len(smoothed.results) // PLOT_VISION_POINTS)
    for k in range(0, len(smoothed.results), step):
        observations = smoothed.observations[k]
        if not observations:
            continue
        camera = smoothed.camera
        estimate = estimate_frame(robot.model, observations, camera, smoothed.image_size, None)
        if estimate.joints:
            ks.append(k)
            angles.append([np.degrees(estimate.joints[n]) for n in names])
            sigmas.append([np.degrees(estimate.joint_sigmas[n]) for n in names])
    return np.array(ks, int), np.array(angles), np.array(sigmas)


def _mapped_readings(robot: Robot, smoothed: SmoothedEpisode) -> np.ndarray | None:
    """The readings as angles (rad): through the motor map, or reading + offset."""
    if smoothed.readings is None:
        return None
    names = robot.model.joint_names
    if smoothed.motor_map is not None:
        scale = np.array([m.scale if m else np.nan for m in smoothed.motor_map])
        offset = np.array([m.offset_rad if m else np.nan for m in smoothed.motor_map])
        return smoothed.readings * scale + offset
    last = smoothed.estimates[-1]
    offsets = np.array([last.offsets[n] for n in names]) if last.offsets else np.zeros(len(names))
    return smoothed.readings + offsets


def write_views(robot: Robot, episode, smoothed: SmoothedEpisode, camera, overlay: Path | None,
                rerun: str | None, objects=()) -> None:
    """The episode decoded once more, each frame at its smoothed state: drawn into `overlay` (MP4)
    and logged to `rerun` (FILE.rrd or a viewer's address) with its observations and the readings
    as angles; either may be None."""
    from contextlib import ExitStack

    from fidex_graph.vision.camera import CameraIntrinsics
    from fidex.service.rerun_view import RerunView
    from fidex.tools.smooth.overlay import OverlayWriter

    names = robot.model.joint_names
    mapped = _mapped_readings(robot, smoothed)
    with ExitStack() as closing:
        writer = view = None
        if overlay is not None:
            writer = OverlayWriter(overlay, robot, episode.size, episode.fps)
            closing.callback(writer.close)
        if rerun is not None:
            view = closing.enter_context(RerunView(robot, rerun, camera, objects=objects))
        for frame in episode.frames():
            k, estimate = frame.index, smoothed.estimates[frame.index]
            if writer is not None:
                drawn_with = camera if camera is not None else CameraIntrinsics(
                    estimate.camera_matrix, np.zeros(0), *episode.size)
                writer.write(frame.image, estimate, drawn_with, f"{episode.name}  frame {k}  "
                                                                f"{frame.stamp:.2f} s  {estimate.status}")
            if view is not None:
                readings = None if mapped is None else {n: float(v) for n, v in zip(names, mapped[k])
                                                        if np.isfinite(v)}
                view.log_frame(k, frame.image, smoothed.observations[k], estimate, readings, stamp_s=frame.stamp)
