"""LeRobot's servo calibration files, their tick <-> radian conversion, and applying fidex's offsets.

A file is JSON, one entry per motor, keyed by LeRobot's motor name (the SO-100's and SO-101's are
fidex's URDF joint names; their bus ids are robot.toml's `motors`):

    {"shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1000, "range_min": 758, "range_max": 3292}, ...}

Sign conventions, in servo ticks (4096 a turn):

- The servo subtracts its Homing_Offset register H: present = actual - H, where `actual` is the
  raw encoder count. LeRobot writes the file's `homing_offset` into H.
- `range_min` / `range_max` are present positions (after H) at the ends of the motion LeRobot
  recorded; their midpoint `mid` is the zero of LeRobot's degrees mode:
  angle_deg = (present - mid) * 360 / 4095 (sic, 4095), not clamped, drive_mode ignored.
- fidex's reading is the same angle in radians: reading = (present - mid) * 2*pi / 4095.
- fidex's offset: true angle = reading + offset, the reading being LeRobot's angle through the
  robot's fixed map (robot.toml [lerobot]): reading = sign * (present - mid) * 2*pi / 4095 + zero.

Applying offsets (`apply_offsets`). LeRobot's angle must grow by e = sign * offset * 4095 / (2*pi)
ticks. Read from LeRobot's code (lerobot 0.4.4, FeetechMotorsBus and MotorsBus._normalize):
- its degrees are (present - mid) * 360 / 4095 with mid = (range_min + range_max) / 2, not
  clamped, drive_mode ignored; and it writes range_min/range_max into the servo's
  Min/Max_Position_Limit, which clamp goals in present ticks. In raw encoder ticks the zero is
  therefore H + mid, the middle of the window [range_min + H, range_max + H] the servo may move
  in, whatever H is: no homing offset alone moves LeRobot's zero against the window. Changing H
  with the range kept (an earlier version of this module) moves the window with the zero and
  cuts e ticks off one end of the joint's recorded motion.
- So the window grows: by 2|e| ticks at one end, so that its middle is the new zero (to a quarter
  tick: range_min + range_max may be odd) while it still holds the whole recorded motion. The
  price: the servo may go up to 2|e| ticks past the motion that was recorded at that end. H
  changes by the whole ticks of e (H_new = H - round(e)), which keeps mid at the same present
  ticks (where LeRobot's half-turn homing put it, away from the wrap), so the range reaches about
  |e| further at each end in present ticks. wrist_roll's 0..4095 (LeRobot's fixed full turn)
  cannot grow: there the zero moves by whole ticks of H alone (to half a tick).
- drive_mode only turns LeRobot's percent (the gripper, always) and +-100 modes around; it is set
  to 1 where the map's sign is -1, so those read, as the degrees do through the map, the way the
  URDF joint turns (percent 0 at the window's low URDF end).
- H is sign-magnitude with the sign in bit 11, so |H| <= 2047; and the grown range must stay
  within 0..4095 present ticks, where readings would wrap.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path

LEROBOT_TICKS_PER_TURN = 4095  # LeRobot's degrees mode scales by 4095 ticks per 360 deg (the encoder has 4096)
ENCODER_TICKS = 4096  # present positions lie in 0 .. ENCODER_TICKS - 1
HOMING_OFFSET_LIMIT = 2047  # sign-magnitude register, sign in bit 11
ROBOT_TYPE = "so_follower"  # LeRobot's folder for SO-100/101 follower calibrations
_FIELDS = ("id", "drive_mode", "homing_offset", "range_min", "range_max")


class CalibrationError(ValueError):
    """A calibration file or value LeRobot's servos cannot take."""


@dataclass(frozen=True)
class MotorCalibration:
    """One motor's entry, in servo ticks."""

    id: int  # bus id, 0..252
    drive_mode: int  # 0 or 1; only LeRobot's percent modes use it, the degrees mode and fidex ignore it
    homing_offset: int  # written to the servo's Homing_Offset: present = actual - homing_offset (ticks)
    range_min: int  # present position at one end of the recorded motion (ticks)
    range_max: int  # present position at the other end (ticks)

    def __post_init__(self):
        for name in _FIELDS:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise CalibrationError(f"{name} must be an integer, got {value!r}")
        if not 0 <= self.id <= 252:
            raise CalibrationError(f"id {self.id} is not a servo id (0..252)")
        if self.drive_mode not in (0, 1):
            raise CalibrationError(f"drive_mode {self.drive_mode} must be 0 or 1")
        if abs(self.homing_offset) > HOMING_OFFSET_LIMIT:
            raise CalibrationError(f"homing_offset {self.homing_offset} ticks does not fit the servo's "
                                   f"sign-magnitude register (+-{HOMING_OFFSET_LIMIT})")
        if not 0 <= self.range_min < self.range_max < ENCODER_TICKS:
            raise CalibrationError(f"range {self.range_min}..{self.range_max} ticks must satisfy "
                                   f"0 <= range_min < range_max <= {ENCODER_TICKS - 1}")

    @property
    def mid_ticks(self) -> float:
        """The present position LeRobot's degrees mode calls zero (ticks)."""
        return (self.range_min + self.range_max) / 2

    @property
    def full_turn(self) -> bool:
        """LeRobot records no range for a joint that turns all the way (wrist_roll): it writes 0..4095."""
        return self.range_min == 0 and self.range_max == ENCODER_TICKS - 1


Calibration = dict[str, MotorCalibration]  # motor (joint) name -> its entry, in file order


def ticks_to_rad(present_ticks: float, motor: MotorCalibration) -> float:
    """Reading (rad, calibrated frame) at a present position (ticks): LeRobot's degrees, in radians."""
    return (present_ticks - motor.mid_ticks) * 2 * math.pi / LEROBOT_TICKS_PER_TURN


def rad_to_present(angle_rad: float, motor: MotorCalibration) -> float:
    """The present position (ticks, fractional, not clamped) whose reading is `angle_rad` (rad)."""
    return motor.mid_ticks + angle_rad * LEROBOT_TICKS_PER_TURN / (2 * math.pi)


def rad_to_ticks(angle_rad: float, motor: MotorCalibration) -> int:
    """The whole present position (ticks, nearest, not clamped) whose reading is nearest `angle_rad` (rad)."""
    return round(rad_to_present(angle_rad, motor))


def offset_ticks(offset_rad: float) -> int:
    """An angle offset (rad) as a whole number of LeRobot ticks."""
    return round(offset_rad * LEROBOT_TICKS_PER_TURN / (2 * math.pi))


def apply_offsets(calibration: Mapping[str, MotorCalibration], offsets_rad: Mapping[str, float],
                  signs: Mapping[str, int] | None = None) -> Calibration:
    """The calibration whose readings equal the old readings + offset (to a quarter tick; half a
    tick for a full-turn joint), per joint, its range still holding the recorded motion.

    offsets_rad: joint name -> offset (rad), true angle = reading + offset, the reading turning
    with `signs`' sign against LeRobot's angle (joint -> +1 or -1, robot.toml [lerobot]; default
    +1: readings are LeRobot's own). Joints not named keep their entry. How homing_offset, the
    range and drive_mode change is in the module docstring. Refuses (CalibrationError, nothing
    changed) an unknown joint, a non-finite offset, a sign other than +-1, an H_new beyond +-2047,
    or a range that would have to pass 0 or 4095 present ticks.
    """
    signs = {} if signs is None else signs
    unknown = [name for name in offsets_rad if name not in calibration]
    if unknown:
        raise CalibrationError(f"no motors named {unknown} in the calibration ({', '.join(calibration)})")
    out = dict(calibration)
    for name, offset in offsets_rad.items():
        if not math.isfinite(offset):
            raise CalibrationError(f"{name}: offset {offset} rad is not finite")
        sign = signs.get(name, 1)
        if sign not in (1, -1):
            raise CalibrationError(f"{name}: sign {sign!r} must be +1 or -1")
        out[name] = _moved(name, calibration[name], sign * offset * LEROBOT_TICKS_PER_TURN / (2 * math.pi), sign)
    return out


def _moved(name: str, motor: MotorCalibration, move_ticks: float, sign: int) -> MotorCalibration:
    """`motor` with LeRobot's zero `move_ticks` lower in raw ticks, so its angle reads that much more."""
    whole = round(move_ticks)
    homing = motor.homing_offset - whole
    where = f"{name}: a move of {move_ticks:+.1f} ticks"
    if abs(homing) > HOMING_OFFSET_LIMIT:
        raise CalibrationError(f"{where} would make homing_offset {homing} ticks, beyond the servo's "
                               f"sign-magnitude +-{HOMING_OFFSET_LIMIT}; re-home the joint with LeRobot instead")
    drive_mode = 0 if sign > 0 else 1
    if motor.full_turn:
        return replace(motor, homing_offset=homing, drive_mode=drive_mode)
    low, high = motor.range_min + whole, motor.range_max + whole  # the recorded motion, in the new present ticks
    ends = round(motor.range_min + motor.range_max + 2 * (whole - move_ticks))  # twice the new zero
    low, high = (ends - high, high) if ends < low + high else (low, ends - low)
    if not 0 <= low < high < ENCODER_TICKS:
        raise CalibrationError(f"{where} would need the range {low}..{high} present ticks, past "
                               f"0..{ENCODER_TICKS - 1} where readings wrap; re-home the joint with LeRobot instead")
    return replace(motor, homing_offset=homing, drive_mode=drive_mode, range_min=low, range_max=high)


def check_motor_map(calibration: Mapping[str, MotorCalibration], motor_ids: Mapping[str, int],
                    source: str = "calibration") -> None:
    """CalibrationError unless the calibration has exactly the motors of `motor_ids`, at those ids."""
    if set(calibration) != set(motor_ids):
        raise CalibrationError(f"{source} has motors {sorted(calibration)}, expected {sorted(motor_ids)}")
    wrong = {name: motor.id for name, motor in calibration.items() if motor.id != motor_ids[name]}
    if wrong:
        raise CalibrationError(f"{source} gives ids {wrong}, expected {dict(motor_ids)}")


def calibration_root(environ: Mapping[str, str] = os.environ) -> Path:
    """LeRobot's calibration root: $HF_LEROBOT_CALIBRATION, else $HF_LEROBOT_HOME/calibration, else
    $HF_HOME/lerobot/calibration, else ~/.cache/huggingface/lerobot/calibration (as LeRobot resolves it)."""
    if environ.get("HF_LEROBOT_CALIBRATION"):
        return Path(environ["HF_LEROBOT_CALIBRATION"]).expanduser()
    if environ.get("HF_LEROBOT_HOME"):
        return Path(environ["HF_LEROBOT_HOME"]).expanduser() / "calibration"
    if environ.get("HF_HOME"):
        hf_home = Path(environ["HF_HOME"]).expanduser()
    elif environ.get("XDG_CACHE_HOME"):
        hf_home = Path(environ["XDG_CACHE_HOME"]).expanduser() / "huggingface"
    else:
        hf_home = Path("~/.cache/huggingface").expanduser()
    return hf_home / "lerobot" / "calibration"


def calibration_path(robot_id: str, robot_type: str = ROBOT_TYPE, environ: Mapping[str, str] = os.environ) -> Path:
    """Where LeRobot keeps robot `robot_id`'s calibration: <root>/robots/<robot_type>/<robot_id>.json."""
    if not robot_id or "/" in robot_id or robot_id in (".", ".."):
        raise CalibrationError(f"robot id {robot_id!r} cannot name a calibration file")
    return calibration_root(environ) / "robots" / robot_type / f"{robot_id}.json"


def load_calibration(path: Path) -> Calibration:
    """Read a LeRobot calibration file; CalibrationError naming the file for anything malformed."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such calibration file (calibrate the arm with LeRobot first)") from None
    except (OSError, ValueError, RecursionError) as error:  # ValueError: undecodable text, bad JSON, huge ints
        raise CalibrationError(f"{path}: cannot read calibration: {error or type(error).__name__}") from None
    if not isinstance(raw, dict) or not raw:
        raise CalibrationError(f"{path}: expected a JSON object of motors")
    out = {}
    for name, entry in raw.items():
        if not isinstance(entry, dict) or set(entry) != set(_FIELDS):
            raise CalibrationError(f"{path}: motor {name!r} must have exactly the fields {', '.join(_FIELDS)}")
        try:
            out[name] = MotorCalibration(**entry)
        except CalibrationError as error:
            raise CalibrationError(f"{path}: motor {name!r}: {error}") from None
    return out


def save_calibration(calibration: Mapping[str, MotorCalibration], path: Path) -> Path | None:
    """Write the calibration as LeRobot does (indent 4); an existing file is first copied to
    <name>.json.bak, and that backup's path is returned. The new file replaces the old atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    backup = None
    if path.exists():
        backup = path.with_name(path.name + ".bak")
        shutil.copy2(path, backup)
    staging = path.with_name(path.name + ".tmp")
    staging.write_text(json.dumps({name: asdict(motor) for name, motor in calibration.items()}, indent=4) + "\n")
    os.replace(staging, path)
    return backup
