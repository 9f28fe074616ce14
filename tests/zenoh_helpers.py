"""Zenoh on loopback for the service tests: fresh ports, zenoh's own flags, schema checks."""

import argparse
import json
import socket
import threading
from pathlib import Path

import jsonschema
import zenoh

from fidex.service import protocol
from fidex.service.zenoh_args import add_zenoh_arguments, zenoh_config

REPO = Path(__file__).resolve().parents[1]
TIMEOUT_S = 10.0


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def config(*argv: str) -> zenoh.Config:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return zenoh_config(parser.parse_args(list(argv)))


def validate(sample, kind):
    """The sample's payload checked against its kind's schema and encoding, decoded."""
    assert str(sample.encoding) == f"application/json;{kind.SCHEMA}"
    obj = json.loads(sample.payload.to_bytes())
    jsonschema.Draft202012Validator(protocol.json_schema(kind)).validate(obj)
    return kind.from_json(sample.payload.to_bytes())


class Inbox:
    """Samples of one subscription, for waiting on from the test's thread."""

    def __init__(self):
        self.samples = []
        self._arrived = threading.Condition()

    def __call__(self, sample):
        with self._arrived:
            self.samples.append(sample)
            self._arrived.notify_all()

    def wait_for(self, count, timeout=TIMEOUT_S):
        with self._arrived:
            self._arrived.wait_for(lambda: len(self.samples) >= count, timeout)
            return list(self.samples)
