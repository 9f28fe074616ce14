"""Find a robot's description (URDF + exoskeleton spec) by name or folder."""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass
from pathlib import Path

from fidex_graph.exoskeleton import ExoskeletonSpec, load_spec
from fidex_graph.robot_model import RobotModel


class UnknownRobotError(ValueError):
    """No robot description by that name or path."""


@dataclass(frozen=True)
class Robot:
    name: str
    folder: Path  # robots/<name>/ holding <name>.urdf and exoskeleton.toml
    model: RobotModel
    spec: ExoskeletonSpec


def robots_root() -> Path:
    return Path(str(importlib.resources.files("fidex.robots")))


def available_robots() -> list[str]:
    return sorted(p.name for p in robots_root().iterdir() if (p / "exoskeleton.toml").is_file())


def load_robot(name_or_folder: str) -> Robot:
    """A robot shipped in robots/ by name (e.g. "so100"), or any folder laid out the same way."""
    folder = Path(name_or_folder)
    if not (folder / "exoskeleton.toml").is_file():
        folder = robots_root() / name_or_folder
    if not (folder / "exoskeleton.toml").is_file():
        raise UnknownRobotError(f"unknown robot {name_or_folder!r} (available: {', '.join(available_robots())})")
    urdfs = sorted(folder.glob("*.urdf"))
    if len(urdfs) != 1:
        raise UnknownRobotError(f"{folder}: expected one .urdf file, found {len(urdfs)}")
    model = RobotModel.from_urdf(urdfs[0])
    spec = load_spec(folder / "exoskeleton.toml", model.links)
    return Robot(folder.name, folder, model, spec)
