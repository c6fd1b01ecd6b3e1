"""Fixtures of the robot tests (single-threaded like every test, see tests/conftest.py)."""

from __future__ import annotations

import pytest
from robot_helpers import ROBOT_NAMES, make_robot


@pytest.fixture(params=ROBOT_NAMES, ids=ROBOT_NAMES)
def robot(request):
    return make_robot(request.param)
