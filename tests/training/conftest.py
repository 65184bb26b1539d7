"""One torch thread: the test machine's few cores are shared, and oversubscribed
intra-op threads make small models orders of magnitude slower."""

from __future__ import annotations

import pytest
import torch


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread() -> None:
    torch.set_num_threads(1)
