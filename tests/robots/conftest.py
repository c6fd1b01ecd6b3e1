"""Fixtures of the robot tests. Every robot test runs single-threaded: on the 2-core CI machine
torch's intra-op threads spin against each other for these tiny batches."""

from __future__ import annotations

import pytest
import torch
from robot_helpers import ROBOT_NAMES, make_robot


@pytest.fixture(params=ROBOT_NAMES, ids=ROBOT_NAMES)
def robot(request):
    return make_robot(request.param)


@pytest.fixture(autouse=True)
def _single_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
