"""The secured deployment on loopback: `fidex certs`, then a hub (a router session configured by the
same flag helper every command uses) with `fidex sim` and `fidex actuate` connected to it over
mutual TLS. Strangers cannot connect; members who are not the commander cannot move the arm."""

import argparse
import json
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from cryptography import x509

from fidex.service import protocol
from fidex.service.protocol import CommandMessage, EncoderMessage
from fidex.service.secure import IDENTITIES, access_control
from fidex.service.zenoh_args import ZenohConfigError, add_zenoh_arguments, zenoh_config
from fidex.tools.demo.processes import Children
from zenoh_helpers import REPO, free_endpoint

pytestmark = pytest.mark.integration

ROBOT = "so100"


def fidex(*argv, cwd=REPO):
    return subprocess.run([sys.executable, "-m", "fidex.tools.cli", *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=60)


def secure_config(folder, identity, *argv, mode="client"):
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, listen=(), identity=identity)
    config = zenoh_config(parser.parse_args(["-m", mode, "--secure", str(folder), *argv]))
    config.insert_json5("connect/timeout_ms", "3000")  # fail, not retry forever, when refused
    config.insert_json5("connect/exit_on_failure", "true")
    return config


def tls_port(endpoint):
    return endpoint.replace("tcp/", "tls/")


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    folder = tmp_path_factory.mktemp("certs")
    result = fidex("certs", str(folder))
    assert result.returncode == 0, result.stderr
    return folder


def test_certs_make_one_identity_each_with_private_keys(certs, tmp_path):
    for name in IDENTITIES:
        cert = x509.load_pem_x509_certificate((certs / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == name
        names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in names.get_values_for_type(x509.DNSName)
        assert (certs / f"{name}.key").stat().st_mode & 0o077 == 0
    assert (certs / "ca.key").stat().st_mode & 0o077 == 0
    before = (certs / "commander.pem").read_bytes()
    again = fidex("certs", str(certs))
    assert again.returncode == 0 and (certs / "commander.pem").read_bytes() == before  # kept, not replaced
    assert fidex("certs", str(tmp_path / "x"), "--names", "a/b").returncode == 2


def test_secure_flags_refuse_plain_endpoints_and_missing_certificates(certs, tmp_path):
    with pytest.raises(ZenohConfigError, match="must be tls/"):
        secure_config(certs, "observer", "-e", "tcp/127.0.0.1:7447")
    with pytest.raises(ZenohConfigError, match="fidex certs"):
        secure_config(tmp_path, "observer", "-e", "tls/127.0.0.1:7447")
    result = fidex("move", '{"elbow_flex": 1.0}', "--secure", str(tmp_path))
    assert result.returncode == 2 and "fidex certs" in result.stderr and "Traceback" not in result.stderr


def test_only_the_commander_and_the_actuator_may_put_on_their_keys(certs):
    acl = access_control(certs)
    assert acl["default_permission"] == "deny"
    by_id = {s["id"]: set(s["cert_common_names"]) for s in acl["subjects"]}
    assert by_id["members"] == set(IDENTITIES)
    assert by_id["not commander"] == set(IDENTITIES) - {"commander"}
    assert by_id["not actuator"] == set(IDENTITIES) - {"actuator"}


class Goals:
    """Goals seen on the simulated servo bus, from the hub's side."""

    def __init__(self):
        self.seqs = []
        self.lock = threading.Lock()

    def __call__(self, sample):
        with self.lock:
            self.seqs.append(CommandMessage.from_json(sample.payload.to_bytes()).seq)


def stream_commands(session, targets, seconds, first_seq):
    """Commands at 20 Hz for `seconds` from `session`, as `fidex move` streams them."""
    with session.declare_publisher(protocol.command_key(ROBOT)) as publisher:
        end, seq = time.monotonic() + seconds, first_seq
        while time.monotonic() < end:
            publisher.put(CommandMessage(ROBOT, time.time(), seq, targets).to_json())
            seq += 1
            time.sleep(0.05)


def test_a_secured_network_refuses_strangers_and_non_commanders(certs, tmp_path):
    hub_endpoint = tls_port(free_endpoint())
    children = Children(tmp_path)
    client = ["-m", "client", "-e", hub_endpoint, "--secure", str(certs)]
    goals, readings, observed_goals = Goals(), [], []
    with zenoh.open(secure_config(certs, "commander", "-l", hub_endpoint, mode="router")) as hub, \
            hub.declare_subscriber(protocol.sim_goal_key(ROBOT), goals):
        try:
            children.start("world", ["sim", "--resolution", "320x180", "--fps", "2", *client])
            children.start("actuator", ["actuate", "--backend", "sim-world", "--no-estimator", *client])
            with zenoh.open(secure_config(certs, "observer", "-e", hub_endpoint)) as observer, \
                    observer.declare_subscriber(protocol.encoders_key(ROBOT), readings.append), \
                    observer.declare_subscriber(protocol.sim_goal_key(ROBOT),
                                                lambda s: observed_goals.append(s.payload.to_bytes())):
                deadline = time.monotonic() + 90
                while not readings:  # an authenticated reader gets the actuator's readings through the hub
                    children.check()
                    assert time.monotonic() < deadline, "no encoder readings reached the observer"
                    time.sleep(0.2)
                here = EncoderMessage.from_json(readings[-1].payload.to_bytes()).positions

                for identity in ("estimator", "observer", "world"):  # members, but not the commander
                    with zenoh.open(secure_config(certs, identity, "-e", hub_endpoint)) as member:
                        stream_commands(member, here, 1.5, first_seq=1000)
                        member.put(protocol.sim_goal_key(ROBOT), CommandMessage(ROBOT, time.time(), 666, here)
                                   .to_json())
                time.sleep(0.5)
                assert goals.seqs == [] and observed_goals == []

                with zenoh.open(secure_config(certs, "commander", "-e", hub_endpoint)) as commander:
                    stream_commands(commander, here, 1.5, first_seq=0)
                deadline = time.monotonic() + 10
                while not goals.seqs:  # the positive control: the commander's commands do reach the arm
                    assert time.monotonic() < deadline, "the commander's commands never became goals"
                    time.sleep(0.1)
                assert observed_goals  # the actuator's own goals do reach readers

            strangers = {"plain TCP": _plain_client(hub_endpoint), "TLS without a certificate": _certless(certs,
                                                                                                          hub_endpoint)}
            for what, config in strangers.items():
                with pytest.raises(zenoh.ZError):
                    zenoh.open(config).close()
            children.check()  # neither service minded
        finally:
            codes = children.stop()
    assert codes == {"actuator": 0, "world": 0}


def _plain_client(endpoint):
    config = zenoh.Config()
    for key, value in (("mode", '"client"'), ("connect/endpoints", json.dumps([endpoint.replace("tls/", "tcp/")])),
                       ("scouting/multicast/enabled", "false"), ("connect/timeout_ms", "3000"),
                       ("connect/exit_on_failure", "true")):
        config.insert_json5(key, value)
    return config


def _certless(certs, endpoint):
    """TLS that trusts the CA but presents no certificate of its own."""
    config = _plain_client(endpoint)
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    config.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    return config
