"""Fuzz every parser of outside data: each must accept its input or refuse it with its own error.

    python -m scripts.fuzz_inputs --cases 10000              every parser, a table at the end
    python -m scripts.fuzz_inputs --cases 500 --target image camera_yaml
    python -m scripts.fuzz_inputs --atheris 600 --target urdf   coverage-guided, grows the corpus

A target is one parser with the one exception type it may raise for bad input (its refusal);
any other exception is a crash and fails the run. Inputs come from hypothesis strategies
(structured documents with hostile values, and mutations of the saved corpus in
tests/fuzz_corpus/<target>/) or, with --atheris, from libFuzzer's coverage-guided mutations of
that corpus. Needs the `fuzz` extra (hypothesis; atheris for --atheris). docs/reliability.md
gives the numbers of the last long run.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import sys
import tempfile
import time
import traceback
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path

import cv2
import numpy as np

from fidex_graph.vision.camera import CameraError, load_camera_yaml
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.model.exoskeleton import SpecError, load_spec
from fidex_graph.vision.images import ImageError, read_image
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.model.robot_model import RobotModel, RobotModelError
from fidex_graph.model.robots import load_robot
from fidex.service import protocol
from fidex.service.actuator.lerobot_calibration import CalibrationError, load_calibration
from fidex.service.protocol import ProtocolError

CORPUS = Path(__file__).resolve().parents[1] / "tests" / "fuzz_corpus"
PIPELINE_MAX_PIXELS = 1 << 20  # decoded images up to this size also go through detection and the estimator


# ------------------------------------------------------------------ targets


@dataclass
class Target:
    name: str
    what: str  # the input, for the table
    refusal: type[Exception]  # what the parser raises for bad input
    parse: Callable[[bytes, Path], object]  # the input and a scratch folder; returns or raises
    counts: dict[str, int] = field(default_factory=lambda: {"accepted": 0, "refused": 0, "crashed": 0})
    crashes: list[str] = field(default_factory=list)

    def check(self, data: bytes, scratch: Path) -> str:
        """'accepted', 'refused' or 'crashed' (the traceback kept in `crashes`)."""
        try:
            self.parse(data, scratch)
            outcome = "accepted"
        except self.refusal:
            outcome = "refused"
        except Exception:  # anything else is what we are looking for
            outcome = "crashed"
            if len(self.crashes) < 5:
                self.crashes.append(f"input {data[:80]!r}...\n{traceback.format_exc()}")
        self.counts[outcome] += 1
        return outcome


@cache
def _robot():
    return load_robot("so100")


@cache
def _pipeline():
    return FramePipeline(_robot(), None, EstimatorConfig.for_robot(_robot()))


def _write(scratch: Path, name: str, data: bytes) -> Path:
    path = scratch / name
    path.write_bytes(data)
    return path


IMAGE_SUFFIXES = (".png", ".jpg", ".tif", ".bmp", ".webp", "")


def _image(data: bytes, scratch: Path) -> None:
    # The suffix follows the length, so one format's bytes often sit behind another's extension.
    image = read_image(_write(scratch, "input" + IMAGE_SUFFIXES[len(data) % len(IMAGE_SUFFIXES)], data))
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3, image.shape
    if image.shape[0] * image.shape[1] <= PIPELINE_MAX_PIXELS:
        _pipeline().process(image)


def _camera_yaml(data: bytes, scratch: Path) -> None:
    camera = load_camera_yaml(_write(scratch, "camera.yaml", data))
    assert camera.width > 0 and camera.height > 0 and np.all(np.isfinite(camera.camera_matrix))


def _exoskeleton(data: bytes, scratch: Path) -> None:
    load_spec(_write(scratch, "exoskeleton.toml", data), _robot().model.links)


def _object(data: bytes, scratch: Path) -> None:
    from fidex_graph.model.objects import load_objects
    load_objects([str(_write(scratch, "object.toml", data))], _robot())


def _urdf(data: bytes, scratch: Path) -> None:
    model = RobotModel.from_urdf(_write(scratch, "robot.urdf", data))
    assert all(np.all(np.isfinite(p)) for p in model.link_poses(np.zeros(len(model.joints))).values())


def _encoders(suffix: str, images: int):
    def parse(data: bytes, scratch: Path) -> None:
        from fidex_graph.recordings import read_encoders
        rows = read_encoders(_write(scratch, "encoders" + suffix, data), images)
        assert all(all(math.isfinite(v) for v in row.values()) for row in rows)
    return parse


def _calibration(data: bytes, scratch: Path) -> None:
    load_calibration(_write(scratch, "calibration.json", data))


def _motor_map(data: bytes, scratch: Path) -> None:
    from fidex.tools.calibrate_command import read_motor_map
    read_motor_map(_write(scratch, "signs.json", data), _robot())


def _move_target(data: bytes, scratch: Path) -> None:
    from fidex.tools.move_command import _target
    target = _target(data.decode("utf-8", errors="surrogateescape"), False, _robot().model.joint_names)
    assert all(math.isfinite(v) for v in target.values())


def _message(kind):
    def parse(data: bytes, scratch: Path) -> None:
        message = kind.from_json(data)
        again = kind.from_json(message.to_json())  # what was accepted must re-encode and read back
        assert type(again) is kind
        assert type(protocol.decode(data)) is kind
    return parse


def _frame(data: bytes, scratch: Path) -> None:
    """Two bytes of attachment length, the attachment (an ImageHeader), then the pixels."""
    size = int.from_bytes(data[:2], "little") if len(data) >= 2 else 0
    header = protocol.ImageHeader.from_json(data[2:2 + size])
    image = header.image(data[2 + size:])
    assert image.shape == (header.height, header.width, 3)


def targets() -> dict[str, Target]:
    from fidex.tools.calibrate_command import CalibrateError
    from fidex_graph.recordings import RecordingError

    found = [
        Target("image", "image files (any format, any suffix) through detection and the estimator", ImageError,
               _image),
        Target("camera_yaml", "OpenCV camera calibration YAML", CameraError, _camera_yaml),
        Target("exoskeleton_toml", "exoskeleton.toml", SpecError, _exoskeleton),
        Target("object_toml", "object.toml (robots/objects)", SpecError, _object),
        Target("urdf", "URDF", RobotModelError, _urdf),
        Target("encoders_json", "encoder readings .json", RecordingError, _encoders(".json", 1)),
        Target("encoders_jsonl", "encoder readings .jsonl", RecordingError, _encoders(".jsonl", 0)),
        Target("lerobot_calibration", "LeRobot calibration JSON", CalibrationError, _calibration),
        Target("motor_map", "motor map JSON (fidex calibrate --motor-map)", CalibrateError, _motor_map),
        Target("move_target", "fidex move's target argument", ValueError, _move_target),
        Target("camera_frame", "camera frames: ImageHeader attachment + pixels", ProtocolError, _frame),
    ]
    found += [Target(f"message_{kind.SCHEMA.split('.')[1].split('/')[0]}", f"Zenoh payload {kind.SCHEMA}",
                     ProtocolError, _message(kind)) for kind in protocol.MESSAGE_TYPES.values()]
    return {t.name: t for t in found}


# ------------------------------------------------------------------ seeds: valid inputs of each kind


def _png_declaring(width: int, height: int) -> bytes:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b""))


def _encoded(image: np.ndarray, extension: str) -> bytes:
    ok, data = cv2.imencode(extension, image)
    assert ok
    return data.tobytes()


def _example_messages() -> dict[str, bytes]:
    names = _robot().model.joint_names
    angles = {n: 0.1 * i for i, n in enumerate(names)}
    pose = np.eye(4)
    p = protocol
    messages = [
        p.StateMessage("so100", 1.7e9, 3, 12.5, "ok", [], angles, angles, pose, {"base": pose}, angles, angles,
                       4.0, 0.5, ["gripper"], ["base"]),
        p.OffsetsMessage("so100", 1.7e9, 1, angles, angles, 2, list(names)),
        p.EncoderMessage("so100", 1.7e9, 7, angles),
        p.CommandMessage("so100", 1.7e9, 8, angles),
        p.ErrorMessage("so100", "no frame estimated yet"),
        p.ImageHeader("so100", 1.7e9, 9, 4, 2),
        p.CameraInfoMessage("so100", 640, 360, np.array([[450.0, 0, 320], [0, 450, 180], [0, 0, 1]]),
                            np.zeros(5)),
        p.SimTruthMessage("so100", 1.7e9, 2.5, angles, angles, pose),
        p.ObjectMessage("so100", "puck", 1.7e9, 3, pose, [0.01] * 3, [0.002] * 3, 4, ["top"]),
    ]
    return {type(m).SCHEMA: m.to_json().encode() for m in messages}


def seeds(name: str) -> list[bytes]:
    """Valid (and a few famous invalid) inputs of one target, from which mutations start."""
    robot = _robot()
    names = robot.model.joint_names
    rng = np.random.default_rng(0)
    if name == "image":
        noise = rng.integers(0, 255, (24, 32, 3), np.uint8)
        return [_encoded(noise, ".png"), _encoded(noise, ".jpg"), _encoded(noise[:, :, 0], ".png"),
                _encoded(np.dstack([noise, noise[:, :, :1]]), ".png"), _encoded(noise.astype(np.uint16) * 257, ".png"),
                _encoded(noise[:1, :1], ".bmp"), _encoded(noise, ".tif"), _png_declaring(99999, 99999), b""]
    if name == "camera_yaml":
        return [b"%YAML:1.0\n---\nimage_width: 640\nimage_height: 360\ncamera_matrix: !!opencv-matrix\n"
                b"   rows: 3\n   cols: 3\n   dt: d\n   data: [ 450., 0., 319.5, 0., 450., 179.5, 0., 0., 1. ]\n"
                b"distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
                b"   data: [ 0.1, -0.05, 0., 0., 0. ]\n", b"%YAML:1.0\n---\ncamera_matrix: [1,2\n"]
    if name == "exoskeleton_toml":
        return [(robot.folder / "exoskeleton.toml").read_bytes()]
    if name == "object_toml":
        from fidex_graph.model.objects import objects_root
        return [(objects_root() / name / "object.toml").read_bytes() for name in ("puck", "cube")]
    if name == "urdf":
        return [next(robot.folder.glob("*.urdf")).read_bytes()]
    if name == "encoders_json":
        return [json.dumps({n: 0.1 for n in names}).encode(), b"[" * 10_000 + b"]" * 10_000]
    if name == "encoders_jsonl":
        return [b"\n".join(json.dumps({n: 0.1 * i for n in names}).encode() for i in range(3))]
    if name == "lerobot_calibration":
        return [json.dumps({n: {"id": i + 1, "drive_mode": 0, "homing_offset": -100 * i, "range_min": 758,
                                "range_max": 3292} for i, n in enumerate(names)}).encode()]
    if name == "motor_map":
        return [json.dumps({n: 1 if i % 2 else -1 for i, n in enumerate(names)}).encode()]
    if name == "move_target":
        return [b'{"shoulder_pan": 0.3, "elbow_flex": 1.2}']
    if name == "camera_frame":
        header = protocol.ImageHeader("so100", 1.7e9, 0, 4, 2).to_json().encode()
        return [len(header).to_bytes(2, "little") + header + bytes(range(24))]
    examples = _example_messages()
    schema = next(s for s in examples if s.split(".")[1].split("/")[0] == name.removeprefix("message_"))
    return [examples[schema], b"[" * 10_000 + b"]" * 10_000]


def corpus(name: str) -> list[bytes]:
    """The saved corpus of one target (tests/fuzz_corpus/<name>/), its seeds when there is none."""
    folder = CORPUS / name
    saved = [p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()] if folder.is_dir() else []
    return saved or seeds(name)


# ------------------------------------------------------------------ hypothesis strategies


def strategy(name: str):
    """Inputs of one target: structured hostile documents and mutations of its corpus."""
    from hypothesis import strategies as st

    structured = _structured(name, st)
    mutated = _mutations(st, st.sampled_from(corpus(name)))
    return st.one_of(structured, mutated) if structured is not None else mutated


def json_values(st):
    """Any JSON-ish value, hostile numbers included (NaN, inf, huge integers, -0.0, bools)."""
    leaves = st.one_of(st.none(), st.booleans(), st.integers(), st.integers(min_value=2**63, max_value=2**70),
                       st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20))
    return st.recursive(leaves, lambda inner: st.one_of(st.lists(inner, max_size=5),
                                                        st.dictionaries(st.text(max_size=12), inner, max_size=5)),
                        max_leaves=20)


def _dumps(value) -> bytes:
    return json.dumps(value, allow_nan=True).encode("utf-8", errors="surrogatepass")


def _structured(name: str, st):
    names = list(_robot().model.joint_names)
    joint_names = st.one_of(st.sampled_from(names), st.text(max_size=12))
    angle_maps = st.dictionaries(joint_names, json_values(st), max_size=8)
    if name.startswith("message_"):
        example = json.loads(seeds(name)[0])
        return st.builds(_edit, st.just(example), st.lists(st.tuples(st.sampled_from(sorted(example) + ["extra"]),
                                                                     st.one_of(json_values(st), angle_maps)),
                                                           max_size=4),
                         st.lists(st.sampled_from(sorted(example)), max_size=2)).map(_dumps)
    if name in ("encoders_json", "motor_map", "move_target"):
        return st.one_of(angle_maps, json_values(st)).map(_dumps)
    if name == "encoders_jsonl":
        return st.lists(st.one_of(angle_maps, json_values(st)), max_size=4).map(
            lambda rows: b"\n".join(_dumps(r) for r in rows))
    if name == "lerobot_calibration":
        entry = st.dictionaries(st.sampled_from(["id", "drive_mode", "homing_offset", "range_min", "range_max",
                                                 "other"]), json_values(st), max_size=6)
        return st.dictionaries(joint_names, st.one_of(entry, json_values(st)), max_size=7).map(_dumps)
    if name == "image":
        return st.builds(_random_image, st.integers(1, 64), st.integers(1, 64), st.sampled_from([1, 3, 4]),
                         st.sampled_from([np.uint8, np.uint16]), st.sampled_from([".png", ".jpg", ".tif", ".bmp"]),
                         st.integers(0, 2**32 - 1), st.one_of(st.none(), st.integers(0, 4000)),
                         st.one_of(st.none(), st.tuples(st.integers(0, 2**31 - 1), st.integers(0, 2**31 - 1))))
    if name == "camera_yaml":
        number = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                           st.text(alphabet="[]{},:-.!0123456789eE abc\"'", max_size=12))
        return st.builds(_camera_text, number, number, st.lists(number, max_size=12),
                         st.lists(number, max_size=8), st.sampled_from(["3", "2", "0", "-1", "x"])).map(str.encode)
    if name in ("exoskeleton_toml", "object_toml", "urdf"):
        original = corpus(name)[0].decode()
        token = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers().map(str),
                          st.text(max_size=8), st.just(""), st.just("1e999"))
        return st.builds(_replace_values, st.just(original), st.lists(st.tuples(st.integers(0, 10**6), token),
                                                                      min_size=1, max_size=4),
                         st.just('"' if name == "urdf" else "= ")).map(lambda t: t.encode(errors="surrogatepass"))
    if name == "camera_frame":
        header = st.builds(_edit, st.just(json.loads(protocol.ImageHeader("so100", 1.0, 0, 4, 2).to_json())),
                           st.lists(st.tuples(st.sampled_from(["width", "height", "format", "seq", "stamp"]),
                                              json_values(st)), max_size=3), st.just([])).map(_dumps)
        return st.builds(lambda h, pixels: len(h).to_bytes(2, "little") + h + pixels, header,
                         st.binary(max_size=64))
    return None


def _edit(example: dict, replacements, deletions) -> dict:
    out = dict(example)
    for key, value in replacements:
        out[key] = value
    for key in deletions:
        out.pop(key, None)
    return out


def _random_image(height, width, channels, dtype, extension, seed, truncate_at, declared) -> bytes:
    rng = np.random.default_rng(seed)
    top = 65535 if dtype == np.uint16 and extension in (".png", ".tif") else 255
    shape = (height, width) if channels == 1 else (height, width, channels)
    image = rng.integers(0, top + 1, shape).astype(dtype if top > 255 else np.uint8)
    ok, data = cv2.imencode(extension, image)
    data = data.tobytes() if ok else b""
    if declared is not None and data[:8] == b"\x89PNG\r\n\x1a\n":  # patch the IHDR size, keep its checksum wrong
        data = data[:16] + struct.pack(">II", *declared) + data[24:]
    return data[:truncate_at] if truncate_at is not None else data


def _camera_text(width, height, matrix, distortion, rows) -> str:
    return (f"%YAML:1.0\n---\nimage_width: {width}\nimage_height: {height}\ncamera_matrix: !!opencv-matrix\n"
            f"   rows: {rows}\n   cols: 3\n   dt: d\n   data: [ {', '.join(matrix)} ]\n"
            f"distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: {len(distortion)}\n   dt: d\n"
            f"   data: [ {', '.join(distortion)} ]\n")


def _replace_values(text: str, edits, opener: str) -> str:
    """The text with the values after some occurrences of `opener` (TOML's '= ', XML's '"') replaced."""
    starts = [i + len(opener) for i in range(len(text)) if text.startswith(opener, i)]
    for where, token in edits:
        if not starts:
            break
        start = starts[where % len(starts)]
        end = min((text.find(c, start) for c in ('"', "\n") if text.find(c, start) != -1), default=len(text))
        text = text[:start] + token + text[end:]
        starts = [i + len(opener) for i in range(len(text)) if text.startswith(opener, i)]
    return text


def _mutations(st, base):
    """A base input with byte-level edits: flips, inserts, deletions, truncation, repeated chunks."""
    edit = st.tuples(st.sampled_from(["flip", "insert", "delete", "truncate", "repeat"]), st.integers(0, 2**20),
                     st.binary(min_size=1, max_size=8))
    return st.builds(_mutate, base, st.lists(edit, min_size=1, max_size=6))


def _mutate(data: bytes, edits) -> bytes:
    out = bytearray(data)
    for op, where, chunk in edits:
        at = where % (len(out) + 1)
        if op == "flip" and out:
            out[at % len(out)] ^= chunk[0] or 1
        elif op == "insert":
            out[at:at] = chunk
        elif op == "delete":
            del out[at:at + len(chunk) * 4]
        elif op == "truncate":
            del out[at:]
        elif op == "repeat":
            out[at:at] = out[at:at + 32] * (chunk[0] % 8 + 1)
    return bytes(out)


# ------------------------------------------------------------------ runs


def run_hypothesis(target: Target, cases: int, scratch: Path, seed: int | None = None) -> None:
    """`cases` inputs of `target` through its parser; outcomes counted on the target."""
    from hypothesis import HealthCheck, Phase, given, settings

    for data in corpus(target.name):  # the saved corpus first, every time
        target.check(data, scratch)

    @settings(max_examples=cases, database=None, deadline=None, phases=[Phase.generate], derandomize=seed is None,
              suppress_health_check=list(HealthCheck))
    @given(strategy(target.name))
    def one(data: bytes) -> None:
        target.check(data, scratch)

    if seed is not None:
        one = __import__("hypothesis").seed(seed)(one)
    one()


def run_atheris(target: Target, seconds: int) -> None:
    """libFuzzer on one target for `seconds`, growing tests/fuzz_corpus/<name>/; exits when done.

    Call it from a process that imported this module under atheris.instrument_imports
    (scripts.fuzz_atheris), so libFuzzer sees the parsers' coverage.
    """
    import atheris

    folder = CORPUS / target.name
    folder.mkdir(parents=True, exist_ok=True)
    if not any(folder.iterdir()):
        for i, data in enumerate(seeds(target.name)):
            (folder / f"seed-{i}").write_bytes(data)
    scratch = Path(tempfile.mkdtemp(prefix="fidex-fuzz-"))

    def one(data: bytes) -> None:
        if target.check(data, scratch) == "crashed":
            raise RuntimeError(target.crashes[-1])

    atheris.Setup([sys.argv[0], str(folder), f"-max_total_time={seconds}", "-max_len=65536", "-rss_limit_mb=4096",
                   f"-artifact_prefix={tempfile.gettempdir()}/fidex-fuzz-{target.name}-"], one)
    atheris.Fuzz()


def _table(chosen: list[Target], seconds: dict[str, float]) -> str:
    lines = ["| parser | input | cases | accepted | refused | crashed | s |", "|---|---|---|---|---|---|---|"]
    for t in chosen:
        total = sum(t.counts.values())
        lines.append(f"| {t.name} | {t.what} | {total} | {t.counts['accepted']} | {t.counts['refused']} | "
                     f"{t.counts['crashed']} | {seconds[t.name]:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scripts.fuzz_inputs", description=__doc__.split("\n\n")[0],
                                     epilog="\n\n".join(__doc__.split("\n\n")[1:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cases", type=int, default=10_000, help="generated inputs per parser (default: %(default)s)")
    parser.add_argument("--target", nargs="+", metavar="NAME", help="only these parsers (default: all)")
    parser.add_argument("--seed", type=int, help="hypothesis seed (default: derandomised, the same inputs each run)")
    parser.add_argument("--atheris", type=int, metavar="S", help="coverage-guided fuzzing of one --target for S s")
    args = parser.parse_args(argv)
    known = targets()
    unknown = sorted(set(args.target or ()) - set(known))
    if unknown or args.cases < 1:
        print(f"fuzz_inputs: unknown targets {unknown} (known: {', '.join(known)})" if unknown
              else "fuzz_inputs: --cases must be >= 1", file=sys.stderr)
        return 2
    chosen = [known[n] for n in (args.target or known)]
    os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
    if args.atheris is not None:
        if len(chosen) != 1:
            print("fuzz_inputs: --atheris runs one --target at a time", file=sys.stderr)
            return 2
        # A fresh interpreter that imports the parsers instrumented for coverage.
        os.execv(sys.executable, [sys.executable, "-m", "scripts.fuzz_atheris", chosen[0].name, str(args.atheris)])
    scratch = Path(tempfile.mkdtemp(prefix="fidex-fuzz-"))
    seconds = {}
    for target in chosen:
        started = time.monotonic()
        run_hypothesis(target, args.cases, scratch, args.seed)
        seconds[target.name] = time.monotonic() - started
        print(f"{target.name}: {target.counts}", file=sys.stderr, flush=True)
    print(_table(chosen, seconds))
    for target in chosen:
        for crash in target.crashes:
            print(f"\n--- {target.name} crashed on\n{crash}", file=sys.stderr)
    return 1 if any(t.counts["crashed"] for t in chosen) else 0


if __name__ == "__main__":
    sys.exit(main())
