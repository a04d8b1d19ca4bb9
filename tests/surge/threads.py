"""``one_thread``: import it into a test module (``from tests.surge.threads import one_thread``) and
every test there runs torch on one CPU thread. Tiny models' ops are far too small to share between
threads; on a busy machine two threads are many times slower than one."""

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
