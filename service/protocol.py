"""The fidex wire protocol on Zenoh: key expressions and the JSON messages on them (docs/protocol.md).

Every payload is a UTF-8 JSON object whose `schema` names its kind and version
(`fidex.<kind>/1`); it travels with the Zenoh encoding `application/json;fidex.<kind>/1`, and
service/schemas/<kind>.json is its JSON Schema (draft 2020-12). Keys, field names and meanings
are a contract: only add optional fields; a breaking change gets a new schema version.

Units: seconds (stamps are UNIX time, float), radians, metres, milliseconds where a name ends
in `_ms`. Poses are 4x4 row-major `parent_T_child` matrices in the robot base frame; the camera
frame is OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

import importlib.resources
import json
import math
import re
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
import zenoh

PREFIX = "fidex"
# One key chunk: no separators or wildcards, nothing Zenoh would read as a pattern.
_ROBOT_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


class ProtocolError(ValueError):
    """A payload is not a well-formed message of the expected kind."""


# ------------------------------------------------------------------ key expressions


def _robot(robot: str) -> str:
    if not _ROBOT_NAME.match(robot):
        raise ValueError(f"robot name {robot!r} cannot be a key chunk: use letters, digits, '_', '-' or '.'")
    return f"{PREFIX}/{robot}"


def state_key(robot: str) -> str:
    """Published by the estimator once per frame: StateMessage."""
    return f"{_robot(robot)}/state"


def offsets_key(robot: str) -> str:
    """Published by the estimator when its calibration offsets change: OffsetsMessage."""
    return f"{_robot(robot)}/offsets"


def encoders_key(robot: str) -> str:
    """Published by the actuator at its read rate (>= 50 Hz): EncoderMessage."""
    return f"{_robot(robot)}/encoders"


def command_key(robot: str) -> str:
    """Joint targets for the actuator: CommandMessage."""
    return f"{_robot(robot)}/command"


def estimator_alive_key(robot: str) -> str:
    """Liveliness token held while the estimator runs."""
    return f"{_robot(robot)}/alive/estimator"


def actuator_alive_key(robot: str) -> str:
    """Liveliness token held while the actuator runs."""
    return f"{_robot(robot)}/alive/actuator"


def alive_pattern(robot: str) -> str:
    """Every liveliness token of one robot (for liveliness subscribers and gets)."""
    return f"{_robot(robot)}/alive/*"


def latest_state_key(robot: str) -> str:
    """Queryable: replies with the latest StateMessage (ErrorMessage before the first frame)."""
    return f"{_robot(robot)}/state/latest"


def calibrate_key(robot: str) -> str:
    """Queryable: replies with the current OffsetsMessage (ErrorMessage before any encoder frame)."""
    return f"{_robot(robot)}/calibrate"


def _camera(robot: str, camera: str | None) -> str:
    """The key prefix of `robot`'s camera: the one camera's (None), or camera `camera`'s among several."""
    if camera is None:
        return f"{_robot(robot)}/camera"
    if not _ROBOT_NAME.match(camera):
        raise ValueError(f"camera name {camera!r} cannot be a key chunk: use letters, digits, '_', '-' or '.'")
    return f"{_robot(robot)}/camera/{camera}"


def camera_image_key(robot: str, camera: str | None = None) -> str:
    """Camera frames over Zenoh: raw BGR8 pixels as the payload, an ImageHeader as the attachment.
    One camera: `fidex/<robot>/camera/image`; several, each named: `fidex/<robot>/camera/<name>/image`."""
    return f"{_camera(robot, camera)}/image"


def camera_info_key(robot: str, camera: str | None = None) -> str:
    """Queryable of a camera publishing on camera_image_key: replies with its CameraInfoMessage."""
    return f"{_camera(robot, camera)}/info"


def camera_alive_key(robot: str, camera: str | None = None) -> str:
    """Liveliness token held while a camera publishes on camera_image_key (`alive/camera`, or
    `alive/camera-<name>` for a named one: one chunk, so alive_pattern still matches it)."""
    _camera(robot, camera)  # the name's check
    return f"{_robot(robot)}/alive/camera" + ("" if camera is None else f"-{camera}")


def object_key(robot: str, name: str) -> str:
    """Published by the estimator for each object it sees in a frame: ObjectMessage."""
    if not _ROBOT_NAME.match(name):
        raise ValueError(f"object name {name!r} cannot be a key chunk: use letters, digits, '_', '-' or '.'")
    return f"{_robot(robot)}/objects/{name}"


def objects_pattern(robot: str) -> str:
    """Every object's key, for a subscriber that wants them all."""
    return f"{_robot(robot)}/objects/*"


# The simulated world's own keys (`fidex sim`): its servo bus and its ground truth. A real arm has neither.


def sim_servos_key(robot: str) -> str:
    """Published by the simulated world at its physics rate: EncoderMessage of its servos."""
    return f"{_robot(robot)}/sim/servos"


def sim_goal_key(robot: str) -> str:
    """The simulated servos' goal positions, as the actuator's sim-world backend sends them: CommandMessage."""
    return f"{_robot(robot)}/sim/goal"


def sim_truth_key(robot: str) -> str:
    """Queryable of the simulated world: replies with a SimTruthMessage."""
    return f"{_robot(robot)}/sim/truth"


# ------------------------------------------------------------------ decoding helpers


# No fidex message comes near this (a state is ~3 KB); a bigger payload is refused unread.
MAX_JSON_BYTES = 1 << 20
# Integers beyond int64 are not portable JSON (and Python's would overflow float conversion).
_INT_LIMIT = 1 << 63


def _refuse_constant(name: str):
    raise ProtocolError(f"{name} is not JSON (the protocol sends finite numbers only)")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e400 parses as inf
        raise ProtocolError(f"{text[:20]} is beyond a double (the protocol sends finite numbers only)")
    return value


def _bounded_int(text: str) -> int:
    if len(text) > 20 or abs(value := int(text)) >= _INT_LIMIT:
        raise ProtocolError(f"integer {text[:20]}... is beyond int64")
    return value


def _parse(payload: bytes | str):
    """Any JSON value, refusing NaN, infinities, integers beyond int64, oversized and over-deep payloads."""
    if len(payload) > MAX_JSON_BYTES:
        raise ProtocolError(f"{len(payload)} bytes: larger than any fidex message ({MAX_JSON_BYTES} bytes at most)")
    try:
        # Python's parser would take NaN and Infinity; other languages' would not, nor should we.
        return json.loads(payload, parse_constant=_refuse_constant, parse_float=_finite_float,
                          parse_int=_bounded_int)
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ProtocolError(f"not UTF-8 JSON: {err}") from None
    except RecursionError:
        raise ProtocolError("nested deeper than Python's stack: not a fidex message") from None


def _load(payload: bytes | str, schema: str) -> dict:
    obj = _parse(payload)
    if not isinstance(obj, dict):
        raise ProtocolError("payload is not a JSON object")
    if obj.get("schema") != schema:
        raise ProtocolError(f"expected schema {schema!r}, got {_short(obj.get('schema'))}")
    return obj


def _short(value) -> str:
    """A value for an error message, cut to one short line."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _field(obj: dict, name: str, kinds: type | tuple[type, ...]):
    try:
        value = obj[name]
    except KeyError:
        raise ProtocolError(f"{obj['schema']}: missing {name!r}") from None
    if isinstance(value, bool) or not isinstance(value, kinds):  # JSON true is not a number here
        raise ProtocolError(f"{obj['schema']}: {name!r} has the wrong type ({type(value).__name__})")
    return value


def _angles(obj: dict, name: str) -> dict[str, float]:
    value = _field(obj, name, dict)
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value.values()):
        raise ProtocolError(f"{obj['schema']}: {name!r} must map names to numbers")
    return {k: float(v) for k, v in value.items()}


def _names(obj: dict, name: str, default: list[str] | None = None) -> list[str]:
    value = obj.get(name, default) if default is not None else _field(obj, name, list)
    if not isinstance(value, list) or not all(isinstance(n, str) for n in value):
        raise ProtocolError(f"{obj['schema']}: {name!r} must be a list of strings")
    return list(value)


def _optional_angles(obj: dict, name: str) -> dict[str, float] | None:
    return None if obj.get(name) is None else _angles(obj, name)


def _optional_number(obj: dict, name: str) -> float | None:
    return None if obj.get(name) is None else float(_field(obj, name, (int, float)))


def _flag(obj: dict, name: str) -> bool:
    """An optional boolean, false when absent (from senders that predate it)."""
    value = obj.get(name, False)
    if not isinstance(value, bool):
        raise ProtocolError(f"{obj['schema']}: {name!r} must be true or false")
    return value


def _pose(value, what: str) -> np.ndarray:
    try:
        pose = np.array(value, float)
    except (TypeError, ValueError):
        raise ProtocolError(f"{what} is not a 4x4 matrix") from None
    if pose.shape != (4, 4):
        raise ProtocolError(f"{what} is not a 4x4 matrix")
    return pose


def _dumps(obj: dict) -> str:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except ValueError:
        raise ProtocolError(f"{obj['schema']}: a number is NaN or infinite") from None


def _floats(angles: dict[str, float] | None) -> dict[str, float] | None:
    return None if angles is None else {k: float(v) for k, v in angles.items()}


# ------------------------------------------------------------------ messages


@dataclass(frozen=True)
class EncoderMessage:
    """What the actuator read from the servos. Kept small: it is encoded at >= 50 Hz."""

    SCHEMA: ClassVar[str] = "fidex.encoders/1"
    robot: str
    stamp: float  # s, UNIX time at which the servos were read
    seq: int  # counts up from 0 per actuator run
    positions: dict[str, float]  # rad, the actuator's calibrated frame: true angle = position + offset

    def to_json(self) -> str:
        return _dumps({"schema": self.SCHEMA, "robot": self.robot, "stamp": float(self.stamp), "seq": int(self.seq),
                       "positions": _floats(self.positions)})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "EncoderMessage":
        obj = _load(payload, cls.SCHEMA)
        return cls(_field(obj, "robot", str), float(_field(obj, "stamp", (int, float))), _field(obj, "seq", int),
                   _angles(obj, "positions"))


@dataclass(frozen=True)
class CommandMessage:
    """Joint targets for the actuator, in the servos' calibrated frame (what they are sent as-is)."""

    SCHEMA: ClassVar[str] = "fidex.command/1"
    FRAME: ClassVar[str] = "calibrated"
    robot: str
    stamp: float  # s, UNIX time the command was issued
    seq: int
    targets: dict[str, float]  # rad, calibrated frame; joints not named keep their targets

    def to_json(self) -> str:
        return _dumps({"schema": self.SCHEMA, "robot": self.robot, "stamp": float(self.stamp), "seq": int(self.seq),
                       "frame": self.FRAME, "targets": _floats(self.targets)})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "CommandMessage":
        obj = _load(payload, cls.SCHEMA)
        if obj.get("frame") != cls.FRAME:
            raise ProtocolError(f"{cls.SCHEMA}: frame must be {cls.FRAME!r}, got {_short(obj.get('frame'))}")
        return cls(_field(obj, "robot", str), float(_field(obj, "stamp", (int, float))), _field(obj, "seq", int),
                   _angles(obj, "targets"))


@dataclass(frozen=True)
class OffsetsMessage:
    """The estimator's current encoder calibration: true angle = encoder reading + offset."""

    SCHEMA: ClassVar[str] = "fidex.offsets/1"
    robot: str
    stamp: float  # s, UNIX arrival time of the last image that changed the estimate
    seq: int  # counts the estimate's changes
    offsets: dict[str, float]  # rad
    offset_sigmas: dict[str, float]  # rad, 1 sigma
    frames: int  # images with encoder readings fused into this estimate
    observed_joints: list[str] | None = None  # joints some image informed; None: the sender does not say
    # rad, the gears' play, signed (positive: the reading leads the link): true angle = reading + offset - play * side, `side` +1 while the
    # motor drives the link towards positive angles; None from an estimator that does not model it
    play: dict[str, float] | None = None
    play_sigmas: dict[str, float] | None = None

    def to_json(self) -> str:
        return _dumps({"schema": self.SCHEMA, "robot": self.robot, "stamp": float(self.stamp), "seq": int(self.seq),
                       "offsets": _floats(self.offsets), "offset_sigmas": _floats(self.offset_sigmas),
                       "frames": int(self.frames),
                       "observed_joints": None if self.observed_joints is None else list(self.observed_joints),
                       "play": _floats(self.play), "play_sigmas": _floats(self.play_sigmas)})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "OffsetsMessage":
        obj = _load(payload, cls.SCHEMA)
        observed = obj.get("observed_joints")
        if observed is not None and not (isinstance(observed, list) and all(isinstance(n, str) for n in observed)):
            raise ProtocolError(f"{cls.SCHEMA}: 'observed_joints' must be a list of joint names")
        return cls(_field(obj, "robot", str), float(_field(obj, "stamp", (int, float))), _field(obj, "seq", int),
                   _angles(obj, "offsets"), _angles(obj, "offset_sigmas"), _field(obj, "frames", int), observed,
                   _optional_angles(obj, "play"), _optional_angles(obj, "play_sigmas"))


@dataclass(frozen=True, eq=False)
class StateMessage:
    """One image's robot state. `joints`, `base_T_camera` and `base_T_link` are empty or None when
    `status` is "failed"."""

    SCHEMA: ClassVar[str] = "fidex.state/1"
    robot: str
    stamp: float  # s, UNIX time the image arrived at the estimator
    seq: int  # frame counter of this estimator run, from 0
    frame_latency_ms: float  # image arrival to this message handed to Zenoh
    status: str  # ok, degraded or failed (docs/estimate-json.md)
    reasons: list[str]  # why not ok, most important first
    joints: dict[str, float]  # rad, true angles (URDF convention)
    joint_sigmas: dict[str, float]  # rad, 1 sigma marginals
    base_T_camera: np.ndarray | None  # 4x4, m
    base_T_link: dict[str, np.ndarray]  # 4x4 per link, m, forward kinematics of `joints`
    offsets: dict[str, float] | None = None  # rad, the calibration in use after this frame; None before any
    offset_sigmas: dict[str, float] | None = None  # rad
    encoder_age_ms: float | None = None  # age of the encoder reading used at image arrival; None: none used
    encoder_latency_ms: float | None = None  # that reading's stamp to its arrival here (clocks of two hosts)
    unobserved_joints: list[str] = field(default_factory=list)
    boards: list[str] = field(default_factory=list)  # boards that contributed markers
    smoothed: bool = False  # the state rests on earlier frames too (fixed-lag smoothing), still causal
    predicted: bool = False  # no board was seen: the motion model and the encoders carried this frame
    lag_s: float | None = None  # the smoother's history (s); None without smoothing
    play: dict[str, float] | None = None  # rad, the gears' play in use, as in OffsetsMessage
    capture_stamp: float | None = None  # s, UNIX time the camera captured the image; None: not known

    @property
    def reason(self) -> str:
        return "; ".join(self.reasons)

    def to_json(self) -> str:
        return _dumps({
            "schema": self.SCHEMA, "robot": self.robot, "stamp": float(self.stamp), "seq": int(self.seq),
            "frame_latency_ms": float(self.frame_latency_ms), "status": self.status,
            "reason": self.reason, "reasons": list(self.reasons),
            "joints": _floats(self.joints), "joint_sigmas": _floats(self.joint_sigmas),
            "base_T_camera": None if self.base_T_camera is None else np.asarray(self.base_T_camera, float).tolist(),
            "base_T_link": {link: np.asarray(pose, float).tolist() for link, pose in self.base_T_link.items()},
            "offsets": _floats(self.offsets), "offset_sigmas": _floats(self.offset_sigmas),
            "encoder_age_ms": None if self.encoder_age_ms is None else float(self.encoder_age_ms),
            "encoder_latency_ms": None if self.encoder_latency_ms is None else float(self.encoder_latency_ms),
            "unobserved_joints": list(self.unobserved_joints), "boards": list(self.boards),
            "smoothed": bool(self.smoothed), "predicted": bool(self.predicted),
            "lag_s": None if self.lag_s is None else float(self.lag_s), "play": _floats(self.play),
            "capture_stamp": None if self.capture_stamp is None else float(self.capture_stamp),
        })

    @classmethod
    def from_json(cls, payload: bytes | str) -> "StateMessage":
        obj = _load(payload, cls.SCHEMA)
        camera = obj.get("base_T_camera")
        links = _field(obj, "base_T_link", dict)
        return cls(
            _field(obj, "robot", str), float(_field(obj, "stamp", (int, float))), _field(obj, "seq", int),
            float(_field(obj, "frame_latency_ms", (int, float))), _field(obj, "status", str),
            _names(obj, "reasons"), _angles(obj, "joints"), _angles(obj, "joint_sigmas"),
            None if camera is None else _pose(camera, "base_T_camera"),
            {link: _pose(pose, f"base_T_link[{link!r}]") for link, pose in links.items()},
            _optional_angles(obj, "offsets"), _optional_angles(obj, "offset_sigmas"),
            _optional_number(obj, "encoder_age_ms"), _optional_number(obj, "encoder_latency_ms"),
            _names(obj, "unobserved_joints", []), _names(obj, "boards", []), _flag(obj, "smoothed"),
            _flag(obj, "predicted"), _optional_number(obj, "lag_s"), _optional_angles(obj, "play"),
            _optional_number(obj, "capture_stamp"))


@dataclass(frozen=True, eq=False)
class ObjectMessage:
    """One object seen in one image: its pose in the robot's base frame (robots/objects, docs/objects.md)."""

    SCHEMA: ClassVar[str] = "fidex.object/1"
    robot: str
    object: str  # the object's name (its object.toml)
    stamp: float  # s, UNIX time the image arrived at the estimator: the state message's
    seq: int  # the state message's seq of the same image
    base_T_object: np.ndarray  # 4x4, m: the object frame in the base frame
    rotation_sigmas: list[float]  # rad, 1 sigma, base_T_object . Exp(xi) in the object frame
    translation_sigmas: list[float]  # m, 1 sigma, likewise
    markers: int  # markers its pose rests on in this image
    boards: list[str] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)  # e.g. an ambiguous tilt
    smoothed: bool = False  # one pose per static stretch, pooled over the frames that saw it (the tracker)
    capture_stamp: float | None = None  # s, UNIX time the camera captured the image; None: not known

    def to_json(self) -> str:
        return _dumps({
            "schema": self.SCHEMA, "robot": self.robot, "object": self.object, "stamp": float(self.stamp),
            "seq": int(self.seq), "base_T_object": np.asarray(self.base_T_object, float).tolist(),
            "sigmas": {"rotation_rad": [float(v) for v in self.rotation_sigmas],
                       "translation_m": [float(v) for v in self.translation_sigmas]},
            "markers": int(self.markers), "boards": list(self.boards), "reasons": list(self.reasons),
            "smoothed": bool(self.smoothed),
            "capture_stamp": None if self.capture_stamp is None else float(self.capture_stamp)})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "ObjectMessage":
        obj = _load(payload, cls.SCHEMA)
        sigmas = _field(obj, "sigmas", dict)
        triples = []
        for name in ("rotation_rad", "translation_m"):
            values = sigmas.get(name)
            if not (isinstance(values, list) and len(values) == 3 and
                    all(isinstance(v, (int, float)) and not isinstance(v, bool) and v >= 0 for v in values)):
                raise ProtocolError(f"{cls.SCHEMA}: sigmas.{name} must be three non-negative numbers")
            triples.append([float(v) for v in values])
        return cls(_field(obj, "robot", str), _field(obj, "object", str), float(_field(obj, "stamp", (int, float))),
                   _field(obj, "seq", int), _pose(_field(obj, "base_T_object", list), "base_T_object"), *triples,
                   _field(obj, "markers", int), _names(obj, "boards", []), _names(obj, "reasons", []),
                   _flag(obj, "smoothed"), _optional_number(obj, "capture_stamp"))


@dataclass(frozen=True)
class ErrorMessage:
    """The payload of a query's error reply: why the queryable could not answer."""

    SCHEMA: ClassVar[str] = "fidex.error/1"
    robot: str
    error: str

    def to_json(self) -> str:
        return _dumps({"schema": self.SCHEMA, "robot": self.robot, "error": self.error})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "ErrorMessage":
        obj = _load(payload, cls.SCHEMA)
        return cls(_field(obj, "robot", str), _field(obj, "error", str))


@dataclass(frozen=True)
class ImageHeader:
    """The attachment of a frame on camera_image_key; the payload is height x width x 3 bytes, BGR,
    row-major, no padding."""

    SCHEMA: ClassVar[str] = "fidex.image/1"
    FORMAT: ClassVar[str] = "bgr8"
    robot: str
    stamp: float  # s, UNIX time the frame was captured
    seq: int  # counts up from 0 per camera run
    width: int  # px
    height: int  # px

    def to_json(self) -> str:
        return _dumps({"schema": self.SCHEMA, "robot": self.robot, "stamp": float(self.stamp), "seq": int(self.seq),
                       "width": int(self.width), "height": int(self.height), "format": self.FORMAT})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "ImageHeader":
        obj = _load(payload, cls.SCHEMA)
        if obj.get("format") != cls.FORMAT:
            raise ProtocolError(f"{cls.SCHEMA}: format must be {cls.FORMAT!r}, got {_short(obj.get('format'))}")
        header = cls(_field(obj, "robot", str), float(_field(obj, "stamp", (int, float))), _field(obj, "seq", int),
                     _field(obj, "width", int), _field(obj, "height", int))
        if header.width <= 0 or header.height <= 0:
            raise ProtocolError(f"{cls.SCHEMA}: width and height must be positive")
        return header

    def image(self, payload: bytes) -> np.ndarray:
        """The frame's pixels (height, width, 3) uint8, checked against the header's size."""
        if len(payload) != self.width * self.height * 3:
            raise ProtocolError(f"{self.SCHEMA}: {len(payload)} bytes of pixels for a {self.width}x{self.height} "
                                f"{self.FORMAT} image")
        return np.frombuffer(payload, np.uint8).reshape(self.height, self.width, 3)


@dataclass(frozen=True, eq=False)
class CameraInfoMessage:
    """A Zenoh camera's intrinsics, as in an OpenCV calibration YAML."""

    SCHEMA: ClassVar[str] = "fidex.camera_info/1"
    robot: str
    width: int  # px
    height: int  # px
    camera_matrix: np.ndarray  # 3x3 K, px
    distortion: np.ndarray  # OpenCV distortion coefficients, possibly empty

    def to_json(self) -> str:
        return _dumps({"schema": self.SCHEMA, "robot": self.robot, "width": int(self.width),
                       "height": int(self.height), "camera_matrix": np.asarray(self.camera_matrix, float).tolist(),
                       "distortion": np.asarray(self.distortion, float).ravel().tolist()})

    @classmethod
    def from_json(cls, payload: bytes | str) -> "CameraInfoMessage":
        obj = _load(payload, cls.SCHEMA)
        try:
            k = np.array(_field(obj, "camera_matrix", list), float)
            distortion = np.array(_field(obj, "distortion", list), float)
        except (TypeError, ValueError):
            raise ProtocolError(f"{cls.SCHEMA}: camera_matrix and distortion must hold numbers") from None
        if k.shape != (3, 3) or distortion.ndim != 1:
            raise ProtocolError(f"{cls.SCHEMA}: camera_matrix must be 3x3 and distortion a list")
        return cls(_field(obj, "robot", str), _field(obj, "width", int), _field(obj, "height", int), k, distortion)


@dataclass(frozen=True, eq=False)
class SimTruthMessage:
    """What the simulated world knows and an estimator must not: for demos and tests only."""

    SCHEMA: ClassVar[str] = "fidex.sim_truth/1"
    robot: str
    stamp: float  # s, UNIX time of the answer
    sim_time: float  # s, simulated time since the world started
    joints: dict[str, float]  # rad, true link-side angles (URDF convention)
    offsets: dict[str, float]  # rad, the servos' true calibration: true angle = reading + offset
    base_T_camera: np.ndarray  # 4x4, m
    base_T_object: dict[str, np.ndarray] | None = None  # 4x4 per object name, m; None (left out): a world without
    # 4x4 per camera name, m, when the world has several named cameras (base_T_camera is then the first's);
    # None (left out): one camera
    base_T_cameras: dict[str, np.ndarray] | None = None

    def to_json(self) -> str:
        fields = {"schema": self.SCHEMA, "robot": self.robot, "stamp": float(self.stamp),
                  "sim_time": float(self.sim_time), "joints": _floats(self.joints), "offsets": _floats(self.offsets),
                  "base_T_camera": np.asarray(self.base_T_camera, float).tolist()}
        for key, poses in (("base_T_object", self.base_T_object), ("base_T_cameras", self.base_T_cameras)):
            if poses is not None:
                fields[key] = {name: np.asarray(pose, float).tolist() for name, pose in poses.items()}
        return _dumps(fields)

    @classmethod
    def from_json(cls, payload: bytes | str) -> "SimTruthMessage":
        obj = _load(payload, cls.SCHEMA)

        def named_poses(key: str) -> dict[str, np.ndarray] | None:
            poses = obj.get(key)
            if poses is not None and not isinstance(poses, dict):
                raise ProtocolError(f"{cls.SCHEMA}: {key!r} must map names to 4x4 poses")
            return None if poses is None else {name: _pose(pose, f"{key}[{name!r}]") for name, pose in poses.items()}

        return cls(_field(obj, "robot", str), float(_field(obj, "stamp", (int, float))),
                   float(_field(obj, "sim_time", (int, float))), _angles(obj, "joints"), _angles(obj, "offsets"),
                   _pose(_field(obj, "base_T_camera", list), "base_T_camera"), named_poses("base_T_object"),
                   named_poses("base_T_cameras"))


MESSAGE_TYPES = {cls.SCHEMA: cls for cls in (StateMessage, OffsetsMessage, EncoderMessage, CommandMessage,
                                              ErrorMessage, ImageHeader, CameraInfoMessage, SimTruthMessage,
                                              ObjectMessage)}
Message = (StateMessage | OffsetsMessage | EncoderMessage | CommandMessage | ErrorMessage | ImageHeader
           | CameraInfoMessage | SimTruthMessage | ObjectMessage)


def encoding(message_type: type) -> zenoh.Encoding:
    """The Zenoh encoding a message kind travels with: application/json plus its schema id."""
    return zenoh.Encoding.APPLICATION_JSON.with_schema(message_type.SCHEMA)


def received_frame(sample: zenoh.Sample) -> tuple[ImageHeader, np.ndarray]:
    """A sample of camera_image_key as its header (the attachment) and its pixels; ProtocolError if either is off."""
    header = ImageHeader.from_json(sample.attachment.to_bytes() if sample.attachment else b"")
    return header, header.image(sample.payload.to_bytes())


def image_encoding() -> zenoh.Encoding:
    """The encoding of frames on camera_image_key: raw bytes, described by their ImageHeader attachment."""
    return zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(ImageHeader.SCHEMA)


def decode(payload: bytes | str) -> Message:
    """Any fidex message, by the `schema` it names."""
    obj = _parse(payload)
    schema = obj.get("schema") if isinstance(obj, dict) else None
    if not isinstance(schema, str) or schema not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown schema {_short(schema)}")
    return MESSAGE_TYPES[schema].from_json(payload)


def json_schema(message_type: type) -> dict:
    """The JSON Schema of one message kind, read from service/schemas/."""
    kind = message_type.SCHEMA.split(".", 1)[1].split("/", 1)[0]
    return json.loads(importlib.resources.files("fidex.service").joinpath("schemas", f"{kind}.json").read_text())
