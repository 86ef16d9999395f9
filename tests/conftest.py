"""Suite-wide settings: one torch thread (deterministic, and no OpenMP oversubscription when
the machine's two cores are shared with the DDS test processes)."""

import torch

torch.set_num_threads(1)
