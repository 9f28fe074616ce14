"""Shared fixtures: the shipped SO-100 description, loaded once."""

import pytest

from fidex_graph.robots import load_robot


@pytest.fixture(scope="session")
def so100():
    return load_robot("so100")
