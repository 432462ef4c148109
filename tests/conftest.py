"""Fixtures shared by test modules.

one_torch_thread: one torch thread for a whole module (CI runs pytest with 2 workers on 2 cores, and
oversubscribed OpenMP threads spin), torch's thread count and deterministic-algorithms flag restored after
it; a module opts in with `pytestmark = pytest.mark.usefixtures("one_torch_thread")`. A test that needs
more threads sets them and restores them itself.

SIGINT: Python's handler, even where the runner was started with SIGINT ignored (below).

tiny_sam: `tiny_sam(variant, external_data=False)` is the directory of a tiny random SAM / HQ-SAM (seed 0),
exported once per test run for all xdist workers together (an export takes ~15-20 s on 2 cores). Tests read
it; a test that changes a model directory copies it first."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest
from shared import built_once

# A runner started in the background of a non-interactive shell (`cmd &`, nohup) inherits SIGINT ignored, and so
# would every process the tests start: the Ctrl-C tests need Python's own handler, as in a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)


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


@pytest.fixture(scope="session")
def tiny_sam(tmp_path_factory):
    def get(variant: str, external_data: bool = False) -> Path:
        from segprep.sam.export import export_sam

        name = f"tiny-sam-{variant}" + ("-external-data" if external_data else "")
        return built_once(tmp_path_factory, name, lambda d: export_sam(d, variant, tiny=True, seed=0, overwrite=True,
                                                                       external_data=external_data))

    return get
