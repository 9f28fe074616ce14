"""Find a robot's description (URDF, exoskeleton.toml, robot.toml) by name or folder."""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fidex_graph.model.exoskeleton import ExoskeletonSpec, load_spec
from fidex_graph.model.robot_facts import RobotFacts, load_robot_facts
from fidex_graph.model.robot_model import RobotModel

DESCRIPTION_FILES = ("exoskeleton.toml", "robot.toml")


class UnknownRobotError(ValueError):
    """No robot description by that name or path."""


@dataclass(frozen=True)
class Robot:
    name: str
    folder: Path  # robots/<name>/ holding one .urdf, exoskeleton.toml and robot.toml
    model: RobotModel
    spec: ExoskeletonSpec  # every board on a body link (a board given on a fixed frame is moved onto its body)
    facts: RobotFacts

    def base_p_end_effector(self, angles: np.ndarray) -> np.ndarray:
        """The end-effector point (3,) in the base frame (m) at joint angles (rad)."""
        base_T_link = self.model.link_poses(np.asarray(angles, float))[self.facts.end_effector_link]
        return base_T_link[:3, :3] @ self.facts.link_p_end_effector + base_T_link[:3, 3]


def robots_root() -> Path:
    return Path(str(importlib.resources.files("fidex.robots")))


def _is_robot_folder(folder: Path) -> bool:
    return all((folder / name).is_file() for name in DESCRIPTION_FILES)


def available_robots() -> list[str]:
    return sorted(p.name for p in robots_root().iterdir() if _is_robot_folder(p))


def load_robot(name_or_folder: str) -> Robot:
    """A robot shipped in robots/ by name (e.g. "so100"), or any folder laid out the same way."""
    folder = _robot_folder(name_or_folder, DESCRIPTION_FILES)
    model = _model(folder)
    spec = _boards_on_bodies(load_spec(folder / "exoskeleton.toml", model.links), model)
    return Robot(folder.name, folder, model, spec, load_robot_facts(folder / "robot.toml", model))


def load_bare_robot(name_or_folder: str, dictionary: str = "DICT_6X6_250") -> Robot:
    """A robot before it wears boards (what `fidex design` starts from): its URDF and robot.toml,
    and an empty spec with `dictionary`; any exoskeleton.toml in the folder is not read."""
    folder = _robot_folder(name_or_folder, ("robot.toml",))
    model = _model(folder)
    return Robot(folder.name, folder, model, ExoskeletonSpec(dictionary, ()), load_robot_facts(folder / "robot.toml",
                                                                                               model))


def _robot_folder(name_or_folder: str, needs: tuple[str, ...]) -> Path:
    folder = Path(name_or_folder)
    if not all((folder / name).is_file() for name in needs):
        folder = robots_root() / name_or_folder
    if not all((folder / name).is_file() for name in needs):
        raise UnknownRobotError(f"unknown robot {name_or_folder!r}: a robot folder holds one .urdf, "
                                f"{' and '.join(needs)} (available: {', '.join(available_robots())})")
    return folder


def _model(folder: Path) -> RobotModel:
    urdfs = sorted(folder.glob("*.urdf"))
    if len(urdfs) != 1:
        raise UnknownRobotError(f"{folder}: expected one .urdf file, found {len(urdfs)}")
    return RobotModel.from_urdf(urdfs[0])


def _boards_on_bodies(spec: ExoskeletonSpec, model: RobotModel) -> ExoskeletonSpec:
    """The spec with each board on a fixed frame moved, at the same place, onto the body the frame
    hangs from: the estimator, the simulator and the mounts work with bodies."""
    boards = tuple(replace(board, link=model.body_of(board.link),
                           link_T_board=model.body_T_link(board.link) @ board.link_T_board)
                   if model.body_of(board.link) != board.link else board for board in spec.boards)
    return replace(spec, boards=boards)
