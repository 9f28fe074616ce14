"""The wire protocol: key expressions, every message kind against its JSON Schema, and decoding."""

import json
import re
from pathlib import Path

import jsonschema
import numpy as np
import pytest

from fidex.service import protocol
from fidex.service.protocol import (CameraInfoMessage, CommandMessage, EncoderMessage, ErrorMessage, ImageHeader,
                                    ObjectMessage, OffsetsMessage, ProtocolError, SimTruthMessage, StateMessage)

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


def angles(scale=0.1):
    return {name: scale * (i + 1) for i, name in enumerate(JOINTS)}


def pose(x):
    out = np.eye(4)
    out[:3, 3] = (x, -x, 2 * x)
    return out


def state(**changes):
    fields = dict(robot="so100", stamp=1.7e9 + 0.125, seq=7, frame_latency_ms=31.5, status="degraded",
                  reasons=["unobserved joints gripper (constrained by encoder + offset prior)"],
                  joints=angles(), joint_sigmas=angles(0.001), base_T_camera=pose(0.5),
                  base_T_link={"base": np.eye(4), "shoulder": pose(0.1)}, offsets=angles(0.01),
                  offset_sigmas=angles(0.002), encoder_age_ms=4.2, encoder_latency_ms=0.3,
                  unobserved_joints=["gripper"], boards=["base", "shoulder"])
    return StateMessage(**{**fields, **changes})


MESSAGES = {
    "state": state(),
    "state, failed without encoders": state(status="failed", reasons=["no boards detected"], joints={},
                                            joint_sigmas={}, base_T_camera=None, base_T_link={}, offsets=None,
                                            offset_sigmas=None, encoder_age_ms=None, encoder_latency_ms=None,
                                            unobserved_joints=[], boards=[]),
    "offsets": OffsetsMessage("so100", 1.7e9, 3, angles(0.01), angles(0.01), 12),
    "encoders": EncoderMessage("so100", 1.7e9 + 0.02, 1234, angles()),
    "command": CommandMessage("so100", 1.7e9, 5, {"elbow_flex": 1.2, "gripper": 0.4}),
    "error": ErrorMessage("so100", "no frame estimated yet"),
    "image": ImageHeader("so100", 1.7e9 + 0.2, 9, 4, 2),
    "camera info": CameraInfoMessage("so100", 1280, 720, np.array([[900, 0, 639.5], [0, 900, 359.5], [0, 0, 1.0]]),
                                     np.array([0.1, -0.05, 0.0, 0.0])),
    "camera info, no distortion": CameraInfoMessage("so100", 640, 360, np.eye(3), np.zeros(0)),
    "sim truth": SimTruthMessage("so100", 1.7e9, 12.5, angles(), angles(0.01), pose(0.4)),
    "object": ObjectMessage("so100", "puck", 1.7e9, 7, pose(0.2), [0.01, 0.02, 0.005], [0.002, 0.001, 0.004], 4,
                            ["top"], ["ambiguous tilt"], True, 1.7e9 - 0.03),
    "sim truth with objects": SimTruthMessage("so100", 1.7e9, 12.5, angles(), angles(0.01), pose(0.4),
                                              {"puck": pose(0.2), "cube": pose(0.3)}),
}


def test_keys_are_the_documented_ones():
    assert protocol.state_key("so100") == "fidex/so100/state"
    assert protocol.offsets_key("so100") == "fidex/so100/offsets"
    assert protocol.encoders_key("so100") == "fidex/so100/encoders"
    assert protocol.command_key("so100") == "fidex/so100/command"
    assert protocol.estimator_alive_key("so100") == "fidex/so100/alive/estimator"
    assert protocol.actuator_alive_key("so100") == "fidex/so100/alive/actuator"
    assert protocol.alive_pattern("so100") == "fidex/so100/alive/*"
    assert protocol.camera_image_key("so100") == "fidex/so100/camera/image"
    assert protocol.camera_info_key("so100") == "fidex/so100/camera/info"
    assert protocol.camera_alive_key("so100") == "fidex/so100/alive/camera"
    assert protocol.sim_servos_key("so100") == "fidex/so100/sim/servos"
    assert protocol.sim_goal_key("so100") == "fidex/so100/sim/goal"
    assert protocol.sim_truth_key("so100") == "fidex/so100/sim/truth"
    assert protocol.latest_state_key("so100") == "fidex/so100/state/latest"
    assert protocol.calibrate_key("so100") == "fidex/so100/calibrate"
    assert protocol.object_key("so100", "puck") == "fidex/so100/objects/puck"
    assert protocol.objects_pattern("so100") == "fidex/so100/objects/*"
    with pytest.raises(ValueError, match="object name 'a/b'"):
        protocol.object_key("so100", "a/b")


@pytest.mark.parametrize("name", ["", "a/b", "arm*", "x$y", "so 100", "**"])
def test_robot_names_that_are_not_one_key_chunk_are_refused(name):
    with pytest.raises(ValueError, match="key chunk"):
        protocol.state_key(name)


def test_every_schema_file_is_a_valid_draft_2020_12_schema():
    for kind in protocol.MESSAGE_TYPES.values():
        schema = protocol.json_schema(kind)
        assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
        assert schema["properties"]["schema"] == {"const": kind.SCHEMA}
        jsonschema.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("label", MESSAGES)
def test_messages_match_their_schema_and_decode_back(label):
    message = MESSAGES[label]
    text = message.to_json()
    obj = json.loads(text)
    assert obj["schema"] == message.SCHEMA
    jsonschema.Draft202012Validator(protocol.json_schema(type(message))).validate(obj)
    decoded = type(message).from_json(text.encode("utf-8"))
    assert decoded.to_json() == text
    assert protocol.decode(text).to_json() == text


def test_state_decodes_to_arrays_and_joins_reasons():
    decoded = StateMessage.from_json(state(reasons=["a", "b"]).to_json())
    np.testing.assert_array_equal(decoded.base_T_camera, pose(0.5))
    assert decoded.base_T_link["shoulder"].shape == (4, 4)
    assert decoded.reason == "a; b"
    assert json.loads(decoded.to_json())["reason"] == "a; b"


def test_encoding_names_json_and_the_schema():
    assert str(protocol.encoding(StateMessage)) == "application/json;fidex.state/1"
    assert str(protocol.encoding(EncoderMessage)) == "application/json;fidex.encoders/1"


def test_images_travel_as_raw_bgr_bytes_checked_against_their_header():
    assert str(protocol.image_encoding()) == "application/octet-stream;fidex.image/1"
    header = ImageHeader("so100", 1.0, 0, 4, 2)
    pixels = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    np.testing.assert_array_equal(header.image(pixels.tobytes()), pixels)
    with pytest.raises(ProtocolError, match="23 bytes of pixels for a 4x2 bgr8 image"):
        header.image(pixels.tobytes()[:-1])
    obj = json.loads(header.to_json())
    for broken, match in (({**obj, "format": "rgb8"}, "format"), ({**obj, "width": 0}, "positive")):
        with pytest.raises(ProtocolError, match=match):
            ImageHeader.from_json(json.dumps(broken))


def test_schemas_reject_what_the_decoder_rejects():
    obj = json.loads(MESSAGES["encoders"].to_json())
    validator = jsonschema.Draft202012Validator(protocol.json_schema(EncoderMessage))
    for broken in ({k: v for k, v in obj.items() if k != "positions"}, {**obj, "seq": 1.5},
                   {**obj, "positions": {"gripper": "open"}}, {**obj, "schema": "fidex.encoders/2"}):
        assert not validator.is_valid(broken)
        with pytest.raises(ProtocolError):
            EncoderMessage.from_json(json.dumps(broken))


@pytest.mark.parametrize("payload, match", [
    (b"\xff\xfe", "UTF-8 JSON"),
    ("[1, 2]", "not a JSON object"),
    ('{"schema": "fidex.state/1"}', "missing"),
    ('{"schema": "fidex.encoders/1", "robot": "so100", "stamp": true, "seq": 0, "positions": {}}', "wrong type"),
])
def test_malformed_payloads_raise_protocol_errors(payload, match):
    with pytest.raises(ProtocolError, match=match):
        (StateMessage if "state" in str(payload) else EncoderMessage).from_json(payload)


def test_a_pose_that_is_not_4x4_is_refused():
    obj = json.loads(state().to_json())
    obj["base_T_camera"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    assert not jsonschema.Draft202012Validator(protocol.json_schema(StateMessage)).is_valid(obj)
    with pytest.raises(ProtocolError, match="4x4"):
        StateMessage.from_json(json.dumps(obj))


def test_commands_must_be_in_the_calibrated_frame():
    obj = json.loads(MESSAGES["command"].to_json())
    assert obj["frame"] == "calibrated"
    with pytest.raises(ProtocolError, match="frame"):
        CommandMessage.from_json(json.dumps({**obj, "frame": "true"}))


def test_nan_is_refused_rather_than_sent_as_invalid_json():
    with pytest.raises(ProtocolError, match="NaN"):
        EncoderMessage("so100", 0.0, 0, {"gripper": float("nan")}).to_json()


def test_unknown_schemas_are_refused():
    with pytest.raises(ProtocolError, match="unknown schema"):
        protocol.decode('{"schema": "fidex.teleport/1"}')


def test_the_documented_examples_are_valid_messages():
    text = (Path(__file__).resolve().parents[1] / "docs" / "protocol.md").read_text()
    examples = re.findall(r"```json\n(.*?)```", text, re.S)
    assert {json.loads(e)["schema"] for e in examples} == set(protocol.MESSAGE_TYPES)
    for example in examples:
        kind = protocol.MESSAGE_TYPES[json.loads(example)["schema"]]
        jsonschema.Draft202012Validator(protocol.json_schema(kind)).validate(json.loads(example))
        kind.from_json(example)


def test_nan_and_infinity_are_refused_on_decoding():
    for constant in ("NaN", "Infinity", "-Infinity"):
        payload = ('{"schema": "fidex.command/1", "robot": "so100", "stamp": 1.0, "seq": 0, "frame": "calibrated", '
                   f'"targets": {{"shoulder_pan": {constant}}}}}')
        with pytest.raises(ProtocolError, match="not JSON"):
            CommandMessage.from_json(payload)
