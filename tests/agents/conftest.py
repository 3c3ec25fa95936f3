import pytest


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Small batches: a second OpenMP thread mostly spins on a busy 2-core machine (agents/coach/train.py
    TorchThreads measured it), so the agent tests run torch on one thread."""
    try:
        import torch
    except ImportError:  # the autopilot tests need only the env's core set
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
