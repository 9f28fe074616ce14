"""Zenoh's flags as every fidex program takes them: the defaults, and what the flags change."""

import argparse
import json

import pytest

from fidex.service.zenoh_args import DEFAULT_LISTEN, ZenohConfigError, add_zenoh_arguments, zenoh_config


def configured(*argv, **defaults):
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser, **defaults)
    config = zenoh_config(parser.parse_args(list(argv)))
    return {key: json.loads(config.get_json(key)) for key in
            ("mode", "listen/endpoints", "connect/endpoints", "scouting/multicast/enabled")}


def test_by_default_a_peer_listens_on_loopback_with_multicast_off():
    assert configured() == {"mode": "peer", "listen/endpoints": list(DEFAULT_LISTEN), "connect/endpoints": [],
                            "scouting/multicast/enabled": False}


def test_a_second_program_connects_instead_and_a_client_never_listens():
    second = configured(listen=(), connect=DEFAULT_LISTEN)
    assert second["listen/endpoints"] == [] and second["connect/endpoints"] == list(DEFAULT_LISTEN)
    client = configured("-m", "client", "-e", "tcp/10.0.0.2:7447")
    listen = client["listen/endpoints"]  # Zenoh's own per-mode default, which has nothing for clients
    assert client["mode"] == "client" and (listen == [] or (isinstance(listen, dict) and "client" not in listen))
    assert client["connect/endpoints"] == ["tcp/10.0.0.2:7447"]


def test_a_callers_default_mode_yields_to_the_flags():
    assert configured(mode="router")["mode"] == "router"  # fidex demo
    assert configured("-m", "peer", mode="router")["mode"] == "peer"
    assert configured("--cfg", 'mode:"client"', mode="router")["mode"] == "client"


def test_bad_values_are_one_line_errors():
    with pytest.raises(ZenohConfigError, match="not JSON5"):
        configured("--cfg", "mode:client")
    with pytest.raises(ZenohConfigError, match="expected KEY:VALUE"):
        configured("--cfg", "mode")
