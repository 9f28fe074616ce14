"""The control loop over real Zenoh sessions, against a stand-in actuator and estimator on loopback."""

import threading
import time

import numpy as np
import zenoh

from service import protocol
from service.control import move
from service.move_client import StateWatch, ZenohArm, estimator_offsets
from service.protocol import CommandMessage, EncoderMessage, OffsetsMessage, StateMessage

JOINTS = ("shoulder_pan", "elbow_flex")
TRUE_OFFSETS = {"shoulder_pan": 0.05, "elbow_flex": -0.04}
SAG = 0.03  # the arm stops this fraction of its command short (gravity): what refinement removes


class FakeServices:
    """An actuator (commands in, readings out at 50 Hz) and an estimator (true angles out at 20 Hz)."""

    def __init__(self, session: zenoh.Session):
        self.command = {name: 0.0 for name in JOINTS}
        self.true = {name: TRUE_OFFSETS[name] for name in JOINTS}
        self.stop = threading.Event()
        self._session = session
        self._commands = session.declare_subscriber(protocol.command_key("so100"), self._on_command)
        self._offsets = session.declare_queryable(protocol.calibrate_key("so100"), self._on_calibrate)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_command(self, sample):
        self.command.update(CommandMessage.from_json(sample.payload.to_bytes()).targets)

    def _on_calibrate(self, query):
        # The estimator's offsets are a little off, as one image's are.
        offsets = {name: value + 0.01 for name, value in TRUE_OFFSETS.items()}
        message = OffsetsMessage("so100", time.time(), 0, offsets, {name: 0.01 for name in JOINTS}, 1)
        query.reply(protocol.calibrate_key("so100"), message.to_json())

    def _run(self):
        seq = 0
        while not self.stop.wait(0.02):
            for name in JOINTS:  # a first-order approach to where the sagging arm comes to rest
                rest = self.command[name] * (1 - SAG) + TRUE_OFFSETS[name]
                self.true[name] += 0.5 * (rest - self.true[name])
            readings = {name: self.true[name] - TRUE_OFFSETS[name] for name in JOINTS}
            self._session.put(protocol.encoders_key("so100"), EncoderMessage("so100", time.time(), seq,
                                                                              readings).to_json())
            if seq % 2 == 0:
                state = StateMessage("so100", time.time(), seq, 1.0, "ok", [], dict(self.true),
                                     {name: 0.001 for name in JOINTS}, np.eye(4), {})
                self._session.put(protocol.state_key("so100"), state.to_json())
            seq += 1

    def close(self):
        self.stop.set()
        self._thread.join(timeout=2)
        self._commands.undeclare()
        self._offsets.undeclare()


def test_the_loop_reaches_the_target_through_the_services(peers):
    services_side, client_side = peers
    fake = FakeServices(services_side)
    arm, watch = ZenohArm(client_side, "so100", timeout_s=5.0), StateWatch(client_side, "so100")
    try:
        target = {"shoulder_pan": 0.4, "elbow_flex": 1.2}
        result = move(arm, watch.capture, watch.estimate, target, estimator_offsets(client_side, "so100"),
                      tolerance_rad=np.radians(0.2), max_corrections=4)
    finally:
        arm.close()
        watch.close()
        fake.close()
    errors = result.max_errors_rad
    assert errors[0] > np.radians(0.2)  # the offsets' error and the sag leave the first move off
    assert result.converged and errors[-1] < np.radians(0.2)
    assert len(result.steps) >= 2


def test_fidex_move_reports_bad_targets_and_absent_services_in_one_line(capsys):
    from tools.cli import main
    for argv, message in ((["{not json"], "not JSON"), (['{"tail": 1}'], "unknown joints"),
                          (['{"elbow_flex": 1}', "-e", "tcp/127.0.0.1:1", "--timeout", "0.5"], "no ")):
        code = main(["move", *argv])
        err = capsys.readouterr().err
        assert code in (1, 2) and message in err and err.count("\n") == 1 and "Traceback" not in err
