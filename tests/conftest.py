import os
import warnings

# One thread per test process, set before numpy and torch start their thread pools: the
# tests run one per core (pytest-xdist, -n auto), and on a shared 2-core machine one
# intra-op thread is faster and reproducible (docs/solver.md). The command-line tests'
# subprocesses inherit it.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)
warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


@pytest.fixture(params=[torch.float64])
def dtype(request):
    return request.param
