"""Suite-wide settings: one torch thread (deterministic, and no OpenMP oversubscription when
the machine's two cores are shared with the DDS test processes)."""

import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Back to one thread after every test: in-process CLI runs set ``cfg.threads``, and a
    leaked count changes later tests' floating-point results (the tracking tests' tiny map)."""
    yield
    torch.set_num_threads(1)
