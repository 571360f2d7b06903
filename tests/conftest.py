import warnings

import pytest
import torch

# Shared 2-core machines: one intra-op thread is faster and reproducible (docs/solver.md).
torch.set_num_threads(1)
warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


@pytest.fixture(params=[torch.float64])
def dtype(request):
    return request.param
