"""The estimation tests solve many small problems (tensors of a few hundred rows): intra-op
threads only add synchronization there, and on a loaded 2-core machine they made the whole
directory ~3× slower (bmm on transposed small batches in particular). Run it single-threaded,
restoring the setting afterwards."""

import pytest
import torch


@pytest.fixture(scope="package", autouse=True)
def _single_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
