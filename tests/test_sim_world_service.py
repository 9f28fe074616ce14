"""The simulated world as a process (`fidex sim`), its clients in other sessions: the Zenoh camera
source, the actuator's sim-world backend and the truth queryable, over real loopback sessions."""

import json
import os
import subprocess
import sys
import threading
import time

import jsonschema
import numpy as np
import pytest

from fidex_graph.synthetic.scenes import scene_camera
from fidex.service import protocol
from fidex.service.actuator import DeviceError, open_device
from fidex.service.frame_sources import SourceError, ZenohSource
from fidex.service.protocol import CameraInfoMessage, EncoderMessage, ImageHeader, SimTruthMessage
from zenoh_helpers import REPO, Inbox, free_endpoint, validate

pytestmark = pytest.mark.integration

SEED = 16
SIZE = (320, 180)  # small frames: rendering is the slow part
PHYSICS_HZ = 100.0  # one servo reading per physics tick


class WorldThread:
    """A SimWorldService run in a thread of its own: the world's OpenGL context lives where it renders."""

    def __init__(self, robot, session, cameras: int = 1):
        self.stop = threading.Event()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, args=(robot, session, cameras), daemon=True)
        self._thread.start()
        assert self.ready.wait(60), "the world did not start"
        if self.error:
            raise self.error

    def _run(self, robot, session, cameras):
        from fidex.service.sim import camera_ring, sample_world_at_scale
        from fidex.service.sim_world_service import SimWorldService

        try:
            with sample_world_at_scale(robot, np.random.default_rng(SEED), scene_camera(*SIZE)) as world:
                self.cameras = None if cameras == 1 else camera_ring(world, np.random.default_rng(SEED), cameras)
                service = SimWorldService(session, world, fps=20.0, physics_hz=PHYSICS_HZ, cameras=self.cameras)
                self.world = world
                self.ready.set()
                with service:
                    service.run(self.stop)
        except BaseException as err:  # reported to the test through `ready`
            self.error = err
            self.ready.set()

    def close(self):
        self.stop.set()
        self._thread.join(20)


@pytest.fixture
def world(so100, peers):
    service_side, _ = peers
    running = WorldThread(so100, service_side)
    yield running
    running.close()


def test_frames_arrive_with_the_cameras_intrinsics_and_the_source_waits_out_a_camera_restart(so100, peers, world,
                                                                                               caplog):
    service_side, client = peers
    stop = threading.Event()
    source = ZenohSource(client, "so100", None, stop)
    try:
        expected = scene_camera(*SIZE)
        assert (source.camera.width, source.camera.height) == SIZE
        np.testing.assert_allclose(source.camera.camera_matrix, expected.camera_matrix)
        first, second = source.read(), source.read()
        assert first.image.shape == second.image.shape == (SIZE[1], SIZE[0], 3) and first.image.dtype == np.uint8
        assert 20 < first.image.mean() < 235  # a rendered scene, neither black nor blank
        assert first.stamp < second.stamp <= time.time()  # the camera's capture stamps
        world.close()
        deadline = time.monotonic() + 10
        while "has gone" not in caplog.text:  # the frames already on their way, then the camera is said gone
            assert time.monotonic() < deadline, "the source did not notice the camera had gone"
            timer = threading.Timer(0.5, stop.set)  # a read waits for a frame until stopped
            timer.start()
            source.read()
            timer.cancel()  # a read that returned a frame in flight leaves no stop pending for the next
            stop.clear()
        again = WorldThread(so100, service_side)  # a camera back on the same key: the same source reads on
        try:
            assert source.read().image.shape == first.image.shape
        finally:
            again.close()
        threading.Timer(0.5, stop.set).start()
        assert source.read() is None or source.read() is None  # a frame in flight at most, then the stop
    finally:
        source.close()


def test_image_and_info_payloads_match_their_schemas(so100, peers, world):
    _, client = peers
    frames = Inbox()
    with client.declare_subscriber(protocol.camera_image_key("so100"), frames):
        sample = frames.wait_for(1)[0]
    assert str(sample.encoding) == "application/octet-stream;fidex.image/1"
    header = json.loads(sample.attachment.to_bytes())
    jsonschema.Draft202012Validator(protocol.json_schema(ImageHeader)).validate(header)
    assert len(sample.payload.to_bytes()) == header["width"] * header["height"] * 3
    reply = list(client.get(protocol.camera_info_key("so100"), timeout=5))[0].ok
    assert validate(reply, CameraInfoMessage).width == SIZE[0]
    reply = list(client.get(protocol.sim_truth_key("so100"), timeout=5))[0].ok
    assert set(validate(reply, SimTruthMessage).joints) == set(so100.model.joint_names)


def test_the_sim_world_backend_reads_and_drives_the_shared_arm(so100, peers, world):
    _, client = peers
    servos = Inbox()
    with client.declare_subscriber(protocol.sim_servos_key("so100"), servos):
        readings = servos.wait_for(20, timeout=10)
    messages = [validate(s, EncoderMessage) for s in readings]
    assert all(set(m.positions) == set(so100.model.joint_names) for m in messages)
    # One reading per physics tick, in order (a slow subscriber may lose some: DROP), each tick waiting
    # out the physics period after the one before.
    seqs, stamps = np.array([m.seq for m in messages]), np.array([m.stamp for m in messages])
    assert np.all(np.diff(seqs) >= 1) and np.all(np.diff(stamps) > 0)
    assert np.all(np.diff(stamps) >= 0.9 * np.diff(seqs) / PHYSICS_HZ), np.diff(stamps)
    with open_device("sim-world", so100, session=client) as arm:
        start = arm.read()
        goal = {**start, "elbow_flex": start["elbow_flex"] - 0.1}
        arm.send(goal)
        deadline = time.monotonic() + 5
        while abs(arm.read()["elbow_flex"] - goal["elbow_flex"]) > np.radians(3):
            assert time.monotonic() < deadline, "the shared arm did not follow the goal"
            time.sleep(0.05)
        time.sleep(1.0)
        truth = SimTruthMessage.from_json(list(client.get(protocol.sim_truth_key("so100"), timeout=5))[0].ok
                                          .payload.to_bytes())
        reading = arm.read()
    # The truth is the reading plus the true offset, up to the play (<= 1 deg), a tick and the servo's compliance.
    for name in so100.model.joint_names:
        assert abs(truth.joints[name] - (reading[name] + truth.offsets[name])) < np.radians(1.5), name


def test_the_sim_world_backend_says_when_no_world_runs(so100, peers):
    _, client = peers
    with pytest.raises(DeviceError, match="is `fidex sim` running"):
        open_device("sim-world", so100, session=client, connect_timeout_s=0.5).connect()


def test_the_zenoh_source_says_when_no_camera_answers(peers):
    _, client = peers
    with pytest.raises(SourceError, match="no camera answered on fidex/so100/camera/info"):
        ZenohSource(client, "so100", None, threading.Event(), timeout_s=0.5)


@pytest.mark.parametrize("argv", [["sim", "-l"], ["estimate", "--demo"], ["serve", "--camera-source", "sim", "-l"],
                                  ["actuate", "--backend", "sim", "--no-estimator", "-e"]])
def test_a_machine_where_mujoco_cannot_load_gets_one_line(argv):
    endpoint = [free_endpoint()] if argv[-1] in ("-l", "-e") else []
    result = subprocess.run([sys.executable, "-m", "fidex.tools.cli", *argv, *endpoint], cwd=REPO, capture_output=True,
                            text=True, timeout=60, env={**os.environ, "MUJOCO_GL": "no-such-backend"})
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot load MuJoCo" in lines[0] and "libegl1" in lines[0], result.stderr
