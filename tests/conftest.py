import sys
from pathlib import Path

import pytest
import torch

# Tests live in folders by package part (core, data, envs, baselines, examples); the shared helpers
# (_examples, _two_mode, _ddp_worker) sit here, at the top of tests/.
sys.path.insert(0, str(Path(__file__).resolve().parent))

# Test models are tiny: one thread avoids spin-waiting between threads on a shared 2-core machine.
torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)
    yield
