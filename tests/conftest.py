import pytest
import torch


@pytest.fixture(scope="module")
def one_thread():
    """Batched tiny matmuls are ~50x slower with several threads on a loaded 2-core box;
    modules that use this run on one thread, and the setting is restored afterwards."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
