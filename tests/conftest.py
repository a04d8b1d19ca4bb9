import random
import zlib

import pytest
import torch

# TRITON_INTERPRET is set by the root conftest.py (before anything imports triton).
from .seeding import SEED  # (fresh every run; SURGE_TEST_SEED=... replays one)


def pytest_report_header(config):
    return f"surge test seed: {SEED} (set SURGE_TEST_SEED to replay)"


@pytest.fixture(autouse=True)
def _seed(request):
    # Each test gets its own stream derived from the run seed and its name.
    torch.manual_seed(SEED ^ zlib.crc32(request.node.nodeid.encode()))
    random.seed(SEED ^ 0x5EED)
    yield


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "cuda" in item.keywords:
            item.add_marker(skip)
