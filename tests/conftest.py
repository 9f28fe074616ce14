"""Shared fixtures: the shipped SO-100 description, loaded once."""

import os

import pytest
import zenoh

# MuJoCo picks its graphics backend at first import; headless CPU rendering needs EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from fidex_graph.model.robots import load_robot
from zenoh_helpers import config, free_endpoint


@pytest.fixture(scope="session")
def so100():
    return load_robot("so100")


@pytest.fixture
def peers():
    """(service session, client session), connected on a fresh loopback port."""
    endpoint = free_endpoint()
    with zenoh.open(config("-l", endpoint)) as service_side, \
            zenoh.open(config("-l", free_endpoint(), "-e", endpoint)) as client_side:
        yield service_side, client_side
