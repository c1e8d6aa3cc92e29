"""ptv3 tests run single-threaded: on a shared, oversubscribed 2-core machine OpenMP barriers with
2 threads make small ops ~50x slower; results do not depend on the thread count."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True)
def _single_thread():
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
