"""The estimator daemon on loopback Zenoh: a service session and a separate client session, peers
on tcp/127.0.0.1 with a free port each test and multicast scouting off.

The simulated world is small (640x360, f = 450 px, camera brought closer to match) and built
once; a seed whose camera sees five boards keeps each frame's estimate meaningful."""

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import cv2
import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig
from fidex.service import protocol
from fidex.service.estimator_service import EstimatorService, ServiceSettings
from fidex.service.frame_sources import Frame, FrameSource, SimSource, SourceError, VideoSource
from fidex.service.protocol import EncoderMessage, ErrorMessage, ObjectMessage, OffsetsMessage, StateMessage
from fidex.service.ros2 import POSE_DDS_TYPE, POSE_TYPE_HASH, topic_key
from zenoh_helpers import REPO, TIMEOUT_S, Inbox, config, free_endpoint, validate

pytestmark = pytest.mark.integration

SIM_CAMERA = CameraIntrinsics.pinhole(450.0, 640, 360)
SIM_SEED = 3
@pytest.fixture(scope="module")
def sim(so100):
    with SimSource(so100, np.random.default_rng(SIM_SEED), SIM_CAMERA) as source:
        yield source


@contextlib.contextmanager
def actuator(session, readings, period_s=0.02):
    """A test actuator publishing `readings` (rad) on the encoders key every `period_s` (50 Hz)."""
    stop = threading.Event()

    def publish():
        with session.declare_publisher(protocol.encoders_key("so100"),
                                       encoding=protocol.encoding(EncoderMessage)) as publisher:
            seq = 0
            while not stop.wait(period_s):
                publisher.put(EncoderMessage("so100", time.time(), seq, readings).to_json())
                seq += 1

    thread = threading.Thread(target=publish)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(TIMEOUT_S)


def step_until(service, done, max_steps=30):
    """Step the service until `done(state it published)` holds; subscriptions reach the service a
    moment after they are declared, so the first frames may go unheard."""
    return any(done(service.step()) for _ in range(max_steps))


def query(session, key, tries=20):
    """The one reply to a query; a queryable declared a moment ago may not have reached this
    session yet (as subscriptions, see step_until), so an unanswered query is asked again."""
    for _ in range(tries):
        replies = list(session.get(key, timeout=TIMEOUT_S))
        if replies:
            assert len(replies) == 1
            return replies[0]
        time.sleep(0.1)
    raise AssertionError(f"nothing answered {key} in {tries} tries")


def test_a_subscriber_receives_valid_states(so100, sim, peers):
    service_side, client_side = peers
    inbox, ros = Inbox(), Inbox()
    settings = ServiceSettings(ros2_topic="/joint_states")
    started = time.time()  # every image the service takes arrives after this
    with client_side.declare_subscriber(protocol.state_key("so100"), inbox), \
            client_side.declare_subscriber(topic_key("/joint_states"), ros), \
            EstimatorService(service_side, so100, sim, settings=settings) as service:
        assert step_until(service, lambda _: len(inbox.samples) >= 2 and ros.samples)
    finished = time.time()  # ...and every state is published before this
    states = [validate(s, StateMessage) for s in inbox.wait_for(2)]
    assert [s.seq for s in states] == sorted(s.seq for s in states)
    state = states[-1]
    assert state.status in ("ok", "degraded") and len(state.boards) >= 3
    assert set(state.joints) == set(so100.model.joint_names) == set(state.joint_sigmas)
    assert set(state.base_T_link) == set(so100.model.links)
    np.testing.assert_allclose(state.base_T_link[so100.model.root], np.eye(4))
    assert np.linalg.norm(state.base_T_camera[:3, 3] - sim.world.base_T_camera[:3, 3]) < 0.02
    # The stamp is the image's arrival (UNIX s), the latency from there to the state's publication (ms).
    assert started <= state.stamp <= finished
    assert 0 < state.frame_latency_ms <= (finished - state.stamp) * 1e3
    assert state.encoder_age_ms is None and state.offsets is None  # nobody published encoders
    joint_state = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(ros.samples[-1].payload.to_bytes(),
                                                                   "sensor_msgs/msg/JointState")
    assert joint_state.name == list(so100.model.joint_names)


def test_encoders_at_50_hz_are_used_and_offsets_estimated(so100, sim, peers):
    service_side, client_side = peers
    states, offsets = Inbox(), Inbox()
    started = time.time()  # every reading the test actuator publishes is stamped after this
    with client_side.declare_subscriber(protocol.state_key("so100"), states), \
            client_side.declare_subscriber(protocol.offsets_key("so100"), offsets), \
            EstimatorService(service_side, so100, sim) as service, \
            actuator(client_side, sim.world.encoder_readings()):
        assert step_until(service, lambda _: len([s for s in states.samples
                                                   if StateMessage.from_json(s.payload.to_bytes()).offsets]) >= 3)
    finished = time.time()  # ...and every one the service used arrived before this
    state = [m for m in (validate(s, StateMessage) for s in states.samples) if m.offsets is not None][-1]
    assert 0 <= state.encoder_age_ms <= ServiceSettings.max_encoder_age_s * 1e3
    # The latency is the used reading's stamp to its arrival, both by this host's clock, in ms.
    assert 0 <= state.encoder_latency_ms <= (finished - started) * 1e3
    published = [validate(s, OffsetsMessage) for s in offsets.wait_for(1)]
    assert published and published[-1].frames >= 1
    prior = dict(zip(so100.model.joint_names, EstimatorConfig().offset_prior_sigma_rad))
    # Observed: the joints whose sigma some image brought below the prior's.
    assert set(published[-1].observed_joints) == {name for name, sigma in published[-1].offset_sigmas.items()
                                                  if sigma < 0.99 * prior[name]} != set()
    true_offsets = sim.world.true_offsets
    for name, sigma in published[-1].offset_sigmas.items():
        if sigma < 0.05:  # a joint the camera sees: its offset is pinned near the truth
            assert abs(published[-1].offsets[name] - true_offsets[name]) < 5 * sigma, name


def test_queryables_answer_latest_state_and_calibration(so100, sim, peers):
    service_side, client_side = peers
    with EstimatorService(service_side, so100, sim) as service:
        for key in (protocol.latest_state_key("so100"), protocol.calibrate_key("so100")):
            reply = query(client_side, key)
            assert reply.err is not None, f"{key} answered before anything was estimated"
            assert validate(reply.err, ErrorMessage).error
        first = service.step()
        state = validate(query(client_side, protocol.latest_state_key("so100")).ok, StateMessage)
        assert state.seq == first.seq
        with actuator(client_side, sim.world.encoder_readings()):
            assert step_until(service, lambda state: state.offsets is not None)
        calibration = validate(query(client_side, protocol.calibrate_key("so100")).ok, OffsetsMessage)
        assert set(calibration.offsets) == set(so100.model.joint_names)


def test_the_liveliness_token_comes_and_goes_with_the_service(so100, sim, peers):
    service_side, client_side = peers
    events = Inbox()
    with client_side.liveliness().declare_subscriber(protocol.alive_pattern("so100"), events):
        with EstimatorService(service_side, so100, sim):
            seen = events.wait_for(1)
            alive = [str(r.ok.key_expr) for r in client_side.liveliness().get(protocol.alive_pattern("so100"),
                                                                                timeout=TIMEOUT_S) if r.ok]
            assert alive == [protocol.estimator_alive_key("so100")]
        seen = events.wait_for(2)
    assert [(str(s.key_expr), s.kind) for s in seen] == [
        (protocol.estimator_alive_key("so100"), zenoh.SampleKind.PUT),
        (protocol.estimator_alive_key("so100"), zenoh.SampleKind.DELETE)]


class Frames(FrameSource):
    """A fixed list of images, captured 1/30 s apart, then the end of the stream."""

    def __init__(self, images, camera):
        self._frames = [Frame(image, 1e9 + k / 30) for k, image in enumerate(images)]
        self.camera = camera

    def read(self):
        return self._frames.pop(0) if self._frames else None


def test_run_processes_until_the_source_ends_or_stop_is_set(so100, sim, peers):
    service_side, _ = peers
    image = sim.read().image
    with EstimatorService(service_side, so100, Frames([image] * 3, sim.camera),
                          settings=ServiceSettings(rate_hz=100.0)) as service:
        assert service.run(threading.Event()) == 3
    stop = threading.Event()
    stop.set()
    with EstimatorService(service_side, so100, Frames([image], sim.camera)) as service:
        assert service.run(stop) == 0


@pytest.mark.parametrize("smooth", ["fixed-lag", "off"])
def test_objects_seen_are_published_on_their_keys(so100, peers, smooth):
    from fidex_graph.model.objects import load_objects, standing_pose
    from fidex_graph.synthetic.scenes import render_scene, sample_scene

    service_side, client_side = peers
    rng = np.random.default_rng(13)
    scene = sample_scene(so100, rng)
    puck, cube = load_objects("puck,cube", so100)
    truth = standing_pose(puck, so100.facts.base_p_workspace[:2] + [0.04, -0.05], 0.4, so100.facts.mounting_plane_z)
    image = render_scene(so100, scene, rng, objects=[(puck, truth)])  # the cube is asked for but not in view
    objects, states, ros = Inbox(), Inbox(), Inbox()
    subscribers = [client_side.declare_subscriber(protocol.objects_pattern("so100"), objects),
                   client_side.declare_subscriber(protocol.state_key("so100"), states),
                   client_side.declare_subscriber(topic_key("/fidex/objects/puck", 0, POSE_TYPE_HASH, POSE_DDS_TYPE),
                                                  ros)]
    time.sleep(0.3)  # the subscriptions reach the service's session
    settings = ServiceSettings(smoothing=smooth, ros2_topic="/joint_states")
    with EstimatorService(service_side, so100, Frames([image] * 3, scene.camera), settings=settings,
                          objects=(puck, cube)) as service:
        assert service.run(threading.Event()) == 3
        samples, state_samples, ros_samples = objects.wait_for(3), states.wait_for(3), ros.wait_for(3)
    for subscriber in subscribers:
        subscriber.undeclare()
    assert len(samples) == 3 and {str(s.key_expr) for s in samples} == {"fidex/so100/objects/puck"}
    message = validate(samples[-1], ObjectMessage)
    state = StateMessage.from_json(state_samples[-1].payload.to_bytes())
    assert (message.object, message.seq, message.stamp, message.smoothed) == ("puck", state.seq, state.stamp,
                                                                             smooth == "fixed-lag")
    error = np.linalg.norm(message.base_T_object[:3, 3] - truth[:3, 3])
    assert error < max(0.005, 4 * np.linalg.norm(message.translation_sigmas)), (error, message.translation_sigmas)
    # The same pose for ROS 2, as rmw_zenoh carries a PoseWithCovarianceStamped, in the base link's frame.
    pose = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(ros_samples[-1].payload.to_bytes(),
                                                            "geometry_msgs/msg/PoseWithCovarianceStamped")
    position = pose.pose.pose.position
    assert pose.header.frame_id == so100.model.root
    np.testing.assert_allclose([position.x, position.y, position.z], message.base_T_object[:3, 3], atol=1e-9)


def test_the_frames_read_are_published_as_a_zenoh_camera(so100, sim, peers):
    """--publish-frames: what `fidex calibrate --sweep` looks through, the frames and the camera's info."""
    from fidex.service.protocol import CameraInfoMessage

    service_side, client_side = peers
    image = sim.read().image
    frames = Inbox()
    with client_side.declare_subscriber(protocol.camera_image_key("so100"), frames), \
            EstimatorService(service_side, so100, Frames([image] * 30, sim.camera),
                             settings=ServiceSettings(publish_frames=True)) as service:
        assert step_until(service, lambda _: frames.samples)
        info = CameraInfoMessage.from_json(query(client_side, protocol.camera_info_key("so100")).ok.payload.to_bytes())
    header, received = protocol.received_frame(frames.samples[0])
    np.testing.assert_array_equal(received, image)
    assert 1e9 <= header.stamp < 1e9 + 1  # a capture stamp of the source's frames, not the arrival
    np.testing.assert_allclose(info.camera_matrix, sim.camera.camera_matrix)


def test_a_video_file_is_a_camera_source(tmp_path, so100, sim, peers):
    service_side, _ = peers
    path = tmp_path / "arm.avi"
    image = sim.read().image
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (sim.camera.width, sim.camera.height))
    for _ in range(3):
        writer.write(image)
    writer.release()
    with VideoSource(str(path), sim.camera) as source, EstimatorService(service_side, so100, source) as service:
        assert service.run(threading.Event()) == 3
    with pytest.raises(SourceError, match="calibrated at 1280x720"):
        VideoSource(str(path), CameraIntrinsics.pinhole(900.0, 1280, 720))


def test_a_video_files_frames_are_stamped_by_its_own_clock(tmp_path):
    """Read as fast as it decodes, a 10 fps file's frames are still 0.1 s apart (the tracker's motion
    model takes its dt from the stamps), the first at the time it was opened."""
    path = tmp_path / "ten_fps.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for k in range(5):
        writer.write(np.full((48, 64, 3), 40 * k, np.uint8))
    writer.release()
    opened = time.time()
    with VideoSource(str(path), None) as source:
        stamps = [frame.stamp for frame in iter(source.read, None)]
    assert len(stamps) == 5 and opened <= stamps[0] <= time.time()
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=1e-6)


def run_fidex(*argv, timeout=60):
    return subprocess.run([sys.executable, "-m", "fidex.tools.cli", *argv], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, "MUJOCO_GL": "egl"})


@pytest.mark.parametrize("argv, message", [
    (["--camera-source", "/no/such/video.mp4", "--uncalibrated"], "no such file"),
    (["--camera-source", "0"], "--camera CAMERA.yaml is required"),
    (["--camera-source", "sim", "--uncalibrated"], "own intrinsics"),
    (["--camera-source", "zenoh", "--uncalibrated"], "tells its intrinsics"),
    (["--camera-source", "sim", "--sim-resolution", "wide"], "expected WIDTHxHEIGHT"),
    (["--camera-source", "sim", "--cfg", "mode:client"], "not JSON5"),
    (["--camera-source", "zenoh", "--publish-frames"], "publish the camera's own frames back"),
])
def test_bad_sources_and_options_fail_in_one_line(argv, message):
    result = run_fidex("serve", *argv, "-l", free_endpoint())
    assert result.returncode != 0
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fidex serve: ") and message in lines[0], result.stderr


def test_fidex_serve_publishes_and_stops_cleanly_on_sigterm():
    endpoint = free_endpoint()
    process = subprocess.Popen([sys.executable, "-m", "fidex.tools.cli", "serve", "--camera-source", "sim",
                                "--sim-resolution", "320x180", "-l", endpoint], cwd=REPO,
                               env={**os.environ, "MUJOCO_GL": "egl"}, stderr=subprocess.PIPE, text=True)
    try:
        states, alive = Inbox(), Inbox()
        with zenoh.open(config("-l", free_endpoint(), "-e", endpoint)) as session, \
                session.declare_subscriber(protocol.state_key("so100"), states), \
                session.liveliness().declare_subscriber(protocol.alive_pattern("so100"), alive):
            assert states.wait_for(1, timeout=60), "fidex serve published no state"
            validate(states.samples[0], StateMessage)
            process.send_signal(signal.SIGTERM)
            assert process.wait(timeout=20) == 0, process.stderr.read()
            assert [s.kind for s in alive.wait_for(2)][-1] == zenoh.SampleKind.DELETE
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
