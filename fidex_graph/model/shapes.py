"""An object's solid shape, a cylinder or a box, and its flat faces (where boards can lie).

Object frame: origin at the shape's centre; a box's edges along x, y and z; a cylinder's axis
along z. These are MuJoCo's geom frames for `cylinder` and `box`, so a simulator places the
shape at the object's pose as it is. Lengths in metres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

SHAPE_KINDS = ("cylinder", "box")
AXIS_NAMES = "xyz"


@dataclass(frozen=True)
class Face:
    """A flat face of a shape: a rectangle, or a disc (a cylinder's end)."""

    name: str  # its outward normal in the object frame: "+z", "-x", ...
    object_T_face: np.ndarray = field(repr=False)  # 4x4: origin at the face's centre, z its outward normal (m)
    half_size: tuple[float, float]  # half its extent along face x and y (m); a disc's radius twice
    disc: bool

    def overhang(self, face_p: np.ndarray) -> float:
        """How far (m) the farthest of the points (N, 2), face x and y, lies outside the face;
        zero or less when they all lie on it."""
        face_p = np.asarray(face_p, float)
        if self.disc:
            return float(np.max(np.hypot(face_p[:, 0], face_p[:, 1])) - self.half_size[0])
        return float(np.max(np.abs(face_p) - np.asarray(self.half_size)))


@dataclass(frozen=True)
class ShapeSpec:
    kind: str  # one of SHAPE_KINDS
    extents: np.ndarray = field(repr=False)  # (3,) its size along object x, y, z (m); a cylinder's (2r, 2r, h)

    def __post_init__(self):
        if self.kind not in SHAPE_KINDS:
            raise ValueError(f"shape kind {self.kind!r} is not one of {', '.join(SHAPE_KINDS)}")
        if self.kind == "cylinder" and self.extents[0] != self.extents[1]:
            raise ValueError("a cylinder's extents along x and y are both its diameter")

    @classmethod
    def cylinder(cls, radius: float, height: float) -> ShapeSpec:
        return cls("cylinder", np.array([2 * radius, 2 * radius, height], float))

    @classmethod
    def box(cls, size) -> ShapeSpec:
        return cls("box", np.array(size, float))

    @property
    def radius(self) -> float:
        """A cylinder's radius (m)."""
        return float(self.extents[0] / 2)

    @property
    def height(self) -> float:
        """Its extent along object z (m)."""
        return float(self.extents[2])

    def faces(self) -> tuple[Face, ...]:
        """The flat faces: a box's six, a cylinder's two ends (its side is curved)."""
        out = []
        for axis in range(3):
            if self.kind == "cylinder" and axis != 2:
                continue
            u, v = (axis + 1) % 3, (axis + 2) % 3
            for sign in (1, -1):
                object_T_face = np.eye(4)
                normal = np.zeros(3)
                normal[axis] = sign
                object_T_face[:3, 0] = np.eye(3)[u]
                object_T_face[:3, 1] = np.cross(normal, np.eye(3)[u])  # sign * e_v: right-handed
                object_T_face[:3, 2] = normal
                object_T_face[:3, 3] = normal * self.extents[axis] / 2
                out.append(Face(f"{'+' if sign > 0 else '-'}{AXIS_NAMES[axis]}", object_T_face,
                                (self.extents[u] / 2, self.extents[v] / 2), self.kind == "cylinder"))
        return tuple(out)

    def contains(self, object_p: np.ndarray, tolerance: float = 0.0) -> bool:
        """Whether the point (3,) in the object frame (m) lies in the solid, within `tolerance` (m)."""
        x, y, z = np.asarray(object_p, float)
        if abs(z) > self.height / 2 + tolerance:
            return False
        if self.kind == "cylinder":
            return bool(np.hypot(x, y) <= self.radius + tolerance)
        return bool(abs(x) <= self.extents[0] / 2 + tolerance and abs(y) <= self.extents[1] / 2 + tolerance)
