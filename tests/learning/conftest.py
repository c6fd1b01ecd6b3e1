"""Learning tests run single-threaded: on the 2-core CI machine (often shared with other jobs)
torch's intra-op threads spin against each other, and small batched triangular solves took
~10 ms with 2 threads versus ~15 us with 1 (measured with torch 2.13.0+cpu)."""

import pytest
import torch


@pytest.fixture(autouse=True, scope="module")  # autouse: set up before other module fixtures
def _single_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
