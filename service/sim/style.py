"""How a simulated scene looks: lights, table, background and colours, drawn from a seeded rng.

Colours are linear RGB in [0, 1]. Directions are unit vectors in the gravity-aligned world
frame (z up, origin at the robot base; see fidex_graph.synthetic.scenes.world_T_base), pointing the
way the light travels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_LIGHTS = 3
# Colours for the printed parts: orange, white, black, blue, yellow.
PART_COLOURS = ((0.95, 0.35, 0.05), (0.9, 0.9, 0.88), (0.12, 0.12, 0.13), (0.1, 0.3, 0.8), (0.85, 0.75, 0.1))


class StyleError(ValueError):
    """A scene style MuJoCo cannot render."""


@dataclass(frozen=True)
class SceneStyle:
    light_directions: np.ndarray = field(repr=False)  # (k, 3) directional lights, world frame, unit, travel direction
    light_intensities: np.ndarray = field(repr=False)  # (k,) diffuse intensity of each light (0..1)
    ambient: float  # uniform ambient light (0..1)
    shadows: bool  # whether the first light casts shadows
    table_rgb: tuple[float, float, float]  # mean colour of the mounting surface (table or ceiling)
    table_texture_seed: int  # seeds the surface's blotches and grain, generated at build time
    background_rgb: tuple[float, float, float]  # colour of everything beyond the mounting surface
    part_rgb: tuple[float, float, float]  # printed parts (the SO-100 is printed in many colours)
    servo_rgb: tuple[float, float, float]  # the servos' housings
    paper_rgb: tuple[float, float, float]  # the boards' paper
    ink_level: float  # the markers' ink as a fraction of the paper's brightness (0..1)
    blur_sigma_px: float = 0.0  # the lens and focus: Gaussian blur of the rendered image (px)
    noise_std: float = 0.0  # the sensor: Gaussian noise added to each channel (grey levels of 255)

    def __post_init__(self):
        directions = np.asarray(self.light_directions, float).reshape(-1, 3)
        intensities = np.asarray(self.light_intensities, float).reshape(-1)
        if not 1 <= len(directions) <= MAX_LIGHTS or len(intensities) != len(directions):
            raise StyleError(f"need 1..{MAX_LIGHTS} lights, each with one intensity")
        norms = np.linalg.norm(directions, axis=1)
        if np.any(norms < 1e-9):
            raise StyleError("light directions must be non-zero")
        object.__setattr__(self, "light_directions", directions / norms[:, None])
        object.__setattr__(self, "light_intensities", intensities)
        if not 0.0 <= self.ink_level < 1.0:
            raise StyleError("ink_level must be in [0, 1)")
        if self.blur_sigma_px < 0 or self.noise_std < 0:
            raise StyleError("blur_sigma_px and noise_std must not be negative")

    @classmethod
    def plain(cls) -> "SceneStyle":
        """One light from above and in front, a grey table, an orange arm, a perfect sensor: for tests
        and figures."""
        return cls(light_directions=np.array([[0.3, 0.5, -1.0]]), light_intensities=np.array([0.7]), ambient=0.35,
                   shadows=True, table_rgb=(0.45, 0.45, 0.43), table_texture_seed=0, background_rgb=(0.25, 0.27, 0.3),
                   part_rgb=PART_COLOURS[0], servo_rgb=(0.08, 0.08, 0.08), paper_rgb=(0.92, 0.92, 0.9), ink_level=0.06)

    @classmethod
    def sample(cls, rng: np.random.Generator) -> "SceneStyle":
        """Between one and three lights from above at random azimuths, random surfaces and colours."""
        count = int(rng.integers(1, MAX_LIGHTS + 1))
        azimuth = rng.uniform(0.0, 2.0 * np.pi, count)
        elevation = rng.uniform(np.radians(35.0), np.radians(85.0), count)
        directions = -np.stack([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                                np.sin(elevation)], axis=1)
        intensities = rng.uniform(0.3, 0.8, count) / np.sqrt(count)
        return cls(light_directions=directions, light_intensities=intensities,
                   ambient=float(rng.uniform(0.15, 0.45)), shadows=bool(rng.random() < 0.7),
                   table_rgb=_rgb(rng.uniform(0.15, 0.6) * rng.uniform(0.8, 1.2, 3)),
                   table_texture_seed=int(rng.integers(2**31)),
                   background_rgb=_rgb(rng.uniform(0.05, 0.7) * rng.uniform(0.7, 1.3, 3)),
                   part_rgb=PART_COLOURS[int(rng.integers(len(PART_COLOURS)))],
                   servo_rgb=_rgb(rng.uniform(0.05, 0.12) * np.ones(3)),
                   paper_rgb=_rgb(rng.uniform(0.85, 1.0) * rng.uniform(0.95, 1.0, 3)),
                   ink_level=float(rng.uniform(0.03, 0.12)),
                   blur_sigma_px=float(rng.uniform(0.3, 0.8)), noise_std=float(rng.uniform(1.0, 3.0)))


def _rgb(values) -> tuple[float, float, float]:
    r, g, b = (float(np.clip(v, 0.0, 1.0)) for v in values)
    return r, g, b
