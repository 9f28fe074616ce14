"""`fidex serve` with the fixed-lag smoother against `fidex sim` and `fidex actuate` on loopback."""

import json
import time

import numpy as np
import pytest
import zenoh

from fidex.service import protocol
from fidex.service.protocol import OffsetsMessage, SimTruthMessage, StateMessage
from fidex.tools.demo.processes import Children
from rerun_reader import read_recording
from zenoh_helpers import Inbox, free_endpoint, validate

pytestmark = pytest.mark.integration


def truth_of(session) -> SimTruthMessage:
    return SimTruthMessage.from_json(list(session.get(protocol.sim_truth_key("so100"), timeout=5))[0].ok
                                     .payload.to_bytes())


@pytest.mark.parametrize("smooth", ["fixed-lag", "off"])
def test_the_daemon_smooths_against_the_simulated_world(tmp_path, smooth):
    endpoint = free_endpoint()
    router = zenoh.Config()
    router.insert_json5("mode", '"router"')
    router.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router.insert_json5("scouting/multicast/enabled", "false")
    client = ["-m", "client", "-e", endpoint]
    children = Children(tmp_path)
    states, offsets = Inbox(), Inbox()
    with zenoh.open(router) as session, session.declare_subscriber(protocol.state_key("so100"), states), \
            session.declare_subscriber(protocol.offsets_key("so100"), offsets):
        try:
            children.start("world", ["sim", *client])
            children.start("actuator", ["actuate", "--backend", "sim-world", *client])
            children.start("estimator", ["serve", "--camera-source", "zenoh", "--smooth", smooth,
                                         "--rerun", str(tmp_path / "serve.rrd"), *client])
            deadline = time.monotonic() + 90
            while len([s for s in list(states.samples) if StateMessage.from_json(s.payload.to_bytes()).offsets]) < 40:
                children.check()
                assert time.monotonic() < deadline, "the estimator never published 40 states with readings"
                time.sleep(0.2)
            truth = truth_of(session)  # the arm holds still: the truth of every recent frame
            last = validate(states.samples[-1], StateMessage)
            published = validate(offsets.wait_for(1)[-1], OffsetsMessage)
        finally:
            codes = children.stop()
    assert codes == {"estimator": 0, "actuator": 0, "world": 0}
    assert last.smoothed == (smooth == "fixed-lag") and (last.lag_s is not None) == (smooth == "fixed-lag")
    assert published.play is not None and set(published.play) == set(published.offsets)  # both model the play
    seqs = [StateMessage.from_json(s.payload.to_bytes()).seq for s in states.samples]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    observed = [n for n in truth.joints if n not in last.unobserved_joints]
    assert observed, last.reasons
    for name in observed:  # within 3 sigma, or a tenth of a degree where the sigma is tighter than the sim's truth
        assert abs(last.joints[name] - truth.joints[name]) < max(3 * last.joint_sigmas[name], np.radians(0.1)), name
    camera_error = np.linalg.norm(last.base_T_camera[:3, 3] - truth.base_T_camera[:3, 3])
    assert camera_error < 5e-3
    view = read_recording(tmp_path / "serve.rrd")  # --rerun: every published state, logged at its seq
    for name in observed:
        assert view[f"/joints/{name}/estimate"]["Scalars:scalars"][last.seq][0] == pytest.approx(
            np.degrees(last.joints[name]))
    assert set(seqs) <= set(view["/world/camera/image"]["EncodedImage:blob"])
