"""Estimator settings: every noise sigma with its unit, in one place."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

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
    # Encoder reading noise: backlash (~1 deg free play) plus quantisation (rad).
    encoder_sigma_rad: float = 0.01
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
        positive = ("marker_corner_sigma_px", "recovered_corner_sigma_scale", "corner_shift_prior_sigma_px", "encoder_sigma_rad",
                    "weak_joint_prior_sigma_rad", "joint_limit_sigma_rad", "huber_k", "outlier_threshold")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be positive")
        if any(s <= 0 for s in self.offset_prior_sigma_rad):
            raise ValueError("offset_prior_sigma_rad must be positive")
