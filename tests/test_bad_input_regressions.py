"""The bad inputs issue 10 found by hand, kept as regression tests: each must end in one clear
line (a CLI) or a dropped sample (a daemon), never a traceback."""

import struct
import subprocess
import sys
import time
import zlib

import cv2
import numpy as np
import pytest

from fidex_graph.vision.camera import CameraError, load_camera_yaml
from fidex.service import protocol
from fidex.service.protocol import EncoderMessage, ProtocolError
from zenoh_helpers import REPO


def png_declaring(width: int, height: int) -> bytes:
    """A PNG whose header declares width x height px, with almost no pixel data."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b"")


def fidex(*argv, cwd):
    return subprocess.run([sys.executable, "-m", "fidex.tools.cli", *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def one_line(stderr: str) -> bool:
    return "Traceback" not in stderr and len(stderr.strip().splitlines()) == 1


def test_a_camera_yaml_with_an_unclosed_list_is_a_camera_error(tmp_path):
    path = tmp_path / "camera.yaml"
    path.write_text("%YAML:1.0\n---\ncamera_matrix: [1,2\n")
    with pytest.raises(CameraError, match="camera.yaml"):
        load_camera_yaml(path)


def test_fidex_estimate_with_that_camera_yaml_says_one_line(tmp_path):
    (tmp_path / "camera.yaml").write_text("%YAML:1.0\n---\ncamera_matrix: [1,2\n")
    (tmp_path / "a.png").write_bytes(png_declaring(4, 4))
    result = fidex("estimate", "a.png", "--camera", "camera.yaml", cwd=tmp_path)
    assert result.returncode == 2 and one_line(result.stderr), result.stderr
    assert result.stderr.startswith("fidex estimate: ") and "camera.yaml" in result.stderr


def test_an_image_declaring_99999_squared_pixels_is_skipped_and_the_others_still_run(tmp_path):
    (tmp_path / "huge.png").write_bytes(png_declaring(99999, 99999))
    cv2.imwrite(str(tmp_path / "blank.png"), np.full((48, 64, 3), 255, np.uint8))
    result = fidex("estimate", "huge.png", "blank.png", cwd=tmp_path)
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert [line for line in result.stderr.splitlines() if "huge.png" in line] == \
           [line for line in result.stderr.splitlines() if line.startswith("fidex estimate: huge.png")]
    assert '"blank.png"' in result.stdout  # the next image was still estimated (no boards: failed, reported)


def test_a_10000_deep_json_array_is_a_protocol_error():
    deep = "[" * 10_000 + "]" * 10_000
    with pytest.raises(ProtocolError):
        EncoderMessage.from_json(deep)
    with pytest.raises(ProtocolError):
        protocol.decode(deep)


def test_the_estimator_drops_a_10000_deep_encoder_message_with_one_line_and_keeps_running(tmp_path):
    """`fidex serve` on the in-process sim, a 10 000-deep array put on its encoders key."""
    from zenoh_helpers import config, free_endpoint
    import zenoh

    endpoint = free_endpoint()
    serve = subprocess.Popen([sys.executable, "-m", "fidex.tools.cli", "-v", "serve", "--camera-source", "sim",
                              "--sim-resolution", "320x180", "--log-every", "5", "-l", endpoint], cwd=REPO,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        states = []
        with zenoh.open(config("-l", free_endpoint(), "-e", endpoint)) as session, \
                session.declare_subscriber(protocol.state_key("so100"), states.append):
            deadline = time.monotonic() + 90
            while not states:
                assert serve.poll() is None and time.monotonic() < deadline, "no state before the attack"
                time.sleep(0.1)
            for _ in range(5):
                session.put(protocol.encoders_key("so100"), "[" * 10_000 + "]" * 10_000)
            seen = len(states)
            deadline = time.monotonic() + 60
            while len(states) < seen + 5:
                assert serve.poll() is None and time.monotonic() < deadline, "states stopped after the attack"
                time.sleep(0.1)
    finally:
        serve.terminate()
        _, stderr = serve.communicate(timeout=60)
    assert "Traceback" not in stderr and "RecursionError" not in stderr, stderr
    assert len([line for line in stderr.splitlines() if "malformed encoder message" in line]) == 1, stderr


def test_a_matrix_without_cols_is_refused_not_handed_to_opencv(tmp_path):
    """Found by atheris: OpenCV 5.1's FileNode.mat() corrupts the heap (abort) on this node."""
    path = tmp_path / "camera.yaml"
    path.write_text("%YAML:1.0\n---\nimage_width: 640\nimage_height: 360\ncamera_matrix: !!opencv-matrix\n"
                    "   rows: 3\n   c$ols: 3\n   dt: d\n   data: [ 450., 0., 319.5, 0., 0.1, -0.05, 0., 0., 0. ]\n")
    with pytest.raises(CameraError, match="camera_matrix needs whole rows and cols"):
        load_camera_yaml(path)
