"""Shared fixtures: the shipped SO-100 description, loaded once."""

import os

import pytest

# MuJoCo picks its graphics backend at first import; headless CPU rendering needs EGL.
os.environ.setdefault("MUJOCO_GL", "egl")

from fidex_graph.robots import load_robot


@pytest.fixture(scope="session")
def so100():
    return load_robot("so100")
