"""Fixtures shared by test modules.

one_torch_thread: one torch thread for a whole module (CI runs pytest with 2 workers on 2 cores, and
oversubscribed OpenMP threads spin), torch's thread count and deterministic-algorithms flag restored after
it; a module opts in with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`. A test that needs
more threads sets them and restores them itself."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="module")
def one_torch_thread():
    try:
        import torch
    except ImportError:  # a test environment without torch: nothing to set
        yield
        return
    n, det = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
    torch.use_deterministic_algorithms(det)
