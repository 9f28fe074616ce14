"""Estimator settings: every noise sigma with its unit, in one place."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fidex_graph.model.robots import Robot

FORMULATIONS = ("corners", "pose_priors")


@dataclass(frozen=True)
class EstimatorConfig:
    # Which marker factors: per-corner reprojection, or one PnP pose prior per board.
    formulation: str = "corners"
    # Random error of one detected corner coordinate (px); measured in docs/estimator.md.
    marker_corner_sigma_px: float = 0.5
    # Markers found by board recovery keep unrefined corners: their sigma is this many times larger
    # (measured: 0.5 px against 0.23 px, docs/detector.md).
    recovered_corner_sigma_scale: float = 2.0
    # Model the detector's common inward corner shift as one unknown per image.
    model_corner_shift: bool = True
    # Prior on that shift (px): it is ~0.6-0.9 px on real detections.
    corner_shift_prior_sigma_px: float = 2.0
    # A lone image without a calibration has no play variable and does not know the side of the play: its
    # reading sigma covers the backlash (~1 deg free play) plus quantisation (rad). Given the calibration
    # and the sides (fidex_graph.graph.reading_model), it uses TrackerConfig.reading_at_stop_sigma_rad.
    reading_with_play_sigma_rad: float = 0.01
    # Prior on each encoder offset (rad), joint order; the gripper's half-turn homing can be 0.8 rad off.
    offset_prior_sigma_rad: tuple[float, ...] = (0.1, 0.1, 0.1, 0.1, 0.1, 0.8)
    # Keeps joints nothing observes defined without biasing observed ones (rad).
    weak_joint_prior_sigma_rad: float = 10.0
    # Stiffness of the soft joint-limit hinge (rad); stiffer stalls LM.
    joint_limit_sigma_rad: float = 1e-3
    # A joint within this of a limit is reported as at its limit (rad).
    at_limit_margin_rad: float = 0.5 * np.pi / 180
    # Per-marker Huber threshold on the whitened residual norm (8 dims: sqrt of chi2 99 %).
    huber_k: float = 4.5
    # A marker whose whitened residual norm exceeds this after the solve is rejected and re-solved.
    outlier_threshold: float = 10.0
    # A joint whose marginal sigma exceeds this is reported as unobserved (rad).
    unobserved_sigma_rad: float = 0.2
    max_iterations: int = 100
    # Extra starting points beyond the kinematic initialisation (encoders, IPPE alternatives).
    multi_start: bool = True
    offset_prior_mean_rad: tuple[float, ...] = field(default=(0.0,) * 6)

    def __post_init__(self):
        if self.formulation not in FORMULATIONS:
            raise ValueError(f"formulation must be one of {FORMULATIONS}, not {self.formulation!r}")
        positive = ("marker_corner_sigma_px", "recovered_corner_sigma_scale", "corner_shift_prior_sigma_px",
                    "reading_with_play_sigma_rad",
                    "weak_joint_prior_sigma_rad", "joint_limit_sigma_rad", "huber_k", "outlier_threshold")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if any(s <= 0 for s in self.offset_prior_sigma_rad):
            raise ValueError("offset_prior_sigma_rad must be positive")

    @classmethod
    def for_robot(cls, robot: Robot, **fields) -> EstimatorConfig:
        """The settings with this robot's encoder-offset priors (robot.toml); `fields` set the rest."""
        fields.setdefault("offset_prior_sigma_rad", robot.facts.offset_prior_sigma_rad)
        fields.setdefault("offset_prior_mean_rad", (0.0,) * len(robot.model.joints))
        return cls(**fields)


CAMERA_MOTIONS = ("static", "moving")
MOTION_MODELS = ("random_walk", "constant_velocity")


@dataclass(frozen=True)
class TrackerConfig:
    """The temporal model of the trackers (fidex_graph.solve.tracker, fidex_graph.solve.batch); the per-image
    factors keep EstimatorConfig's sigmas. Rates are per second, random walks per sqrt(second)."""

    # `static`: one camera pose for the session (a camera beside a robot), allowed a slow random walk;
    # `moving`: one pose per frame, tied to the previous one by the camera's speed.
    camera_motion: str = "static"
    # The fixed-lag smoother keeps this much history (s) before marginalising it.
    lag_s: float = 0.5
    # `random_walk`: each angle moves from the last frame within speed x dt; `constant_velocity`:
    # angle and velocity per joint, white-noise acceleration. Random walk is the default: constant
    # velocity took a third off the tracker's p90 error but cost a fifth more per frame, doubled the
    # batch solve and made its sigmas too small (measured: docs/tracking.md).
    motion_model: str = "random_walk"
    # Random walk: the fastest a joint turns (rad/s); the SO-100 URDF's velocity limit is 6 rad/s.
    joint_speed_rad_s: float = 6.0
    # Constant velocity: power spectral density of the joints' acceleration (rad^2/s^3).
    acceleration_psd: float = 20.0
    # Static camera drift (rad and m per sqrt(s)); a bump is detected and re-estimated instead.
    camera_walk_rad: float = 1e-4
    camera_walk_m: float = 1e-4
    # Moving camera: how fast it may turn (rad/s) and travel (m/s) between frames.
    camera_speed_rad_s: float = 1.0
    camera_speed_m_s: float = 0.5
    # Offsets and play drift (rad per sqrt(s)): they change by re-homing or wear, not frame to frame.
    calibration_walk_rad: float = 1e-4
    # Shared variables (static camera, offsets, play) start a new segment this often (s): the random walk's step.
    segment_s: float = 1.0
    # Gear play (rad), signed (fidex_graph.graph.reading_model): |play| is half the free travel, and the
    # STS3215's spec says <= 0.5 deg, ~1 deg free play measured; the sign (the reading leading or lagging
    # the link) is the arm's, so the prior is centred on none.
    play_prior_rad: float = 0.0
    play_prior_sigma_rad: float = float(np.radians(0.75))
    # A reading at a stop: half a tick of quantisation and the link's settling (rad).
    reading_at_stop_sigma_rad: float = 0.002
    # Huber threshold on a reading's whitened residual: a link held on the other side (gravity) is 2 b off.
    encoder_huber_k: float = 2.0
    # A reading that turned back more than this (rad; two STS3215 ticks, the readings' jitter) from the
    # farthest one of its motion is of a motor crossing its play: its link's side is unknown...
    moving_reading_rad: float = 2 * 2 * np.pi / 4096
    # ...until it turned back this far (rad): the free travel (2 b, ~1 deg measured) and the jitter.
    play_crossed_rad: float = float(np.radians(1.5))
    # A gap between frames longer than this (s) re-initialises the joints.
    max_gap_s: float = 1.0
    # A frame whose corners fit worse than this (RMS, sigmas) is solved alone to tell a bump or a
    # lost track from bad detections.
    refit_rms_sigmas: float = 2.0
    # The lone solve's camera this far from the tracked one (Mahalanobis, its own covariance) is a bump...
    bump_mahalanobis: float = 5.0
    # ...and so is a settled static camera moved this far (m, rad) by one frame: the joints take up
    # part of a bump, so that a 1 deg, 5 mm one can leave every corner within 2 sigma.
    camera_jump_m: float = 2e-3
    camera_jump_rad: float = float(np.radians(0.3))

    @property
    def play_spread_rad(self) -> float:
        """The spread (rad) of a link anywhere within the play of its reading, when the side is unknown:
        uniform within the most play the sides' crossing allows (half of it)."""
        return self.play_crossed_rad / 2 / np.sqrt(3)

    def __post_init__(self):
        if self.camera_motion not in CAMERA_MOTIONS:
            raise ValueError(f"camera_motion must be one of {CAMERA_MOTIONS}, not {self.camera_motion!r}")
        if self.motion_model not in MOTION_MODELS:
            raise ValueError(f"motion_model must be one of {MOTION_MODELS}, not {self.motion_model!r}")
        positive = ("lag_s", "joint_speed_rad_s", "acceleration_psd", "camera_walk_rad", "camera_walk_m",
                    "camera_speed_rad_s", "camera_speed_m_s", "calibration_walk_rad", "segment_s",
                    "play_prior_sigma_rad", "reading_at_stop_sigma_rad", "encoder_huber_k",
                    "moving_reading_rad", "play_crossed_rad",
                    "max_gap_s", "refit_rms_sigmas", "bump_mahalanobis", "camera_jump_m", "camera_jump_rad")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
