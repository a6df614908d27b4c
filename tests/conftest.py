"""Test-wide settings. Hypothesis profiles: "ci" (default) and "long" for soak runs:
HYPOTHESIS_PROFILE=long python3 -m pytest tests/reach -k sound"""

import os

import pytest
from hypothesis import HealthCheck, settings

settings.register_profile(
    "ci", deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large], print_blob=True
)
settings.register_profile(
    "long", deadline=None, suppress_health_check=list(HealthCheck), max_examples=20_000, print_blob=True
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))



@pytest.fixture(autouse=True)
def _restore_domain_registry():
    """Tests may register domains (planted unsound ones too): none leaks into the next test."""
    import reach

    before = dict(reach.DOMAINS)
    yield
    reach.DOMAINS.clear()
    reach.DOMAINS.update(before)


@pytest.fixture(autouse=True)
def _seed_global_generators():
    """Tests that draw from torch's or numpy's global generator are deterministic."""
    import numpy as np
    import torch

    torch.manual_seed(0)
    np.random.seed(0)
    threads = torch.get_num_threads()
    yield
    # star's Trainer flushes subnormals (run.flush_denormal) and sets the thread count: the next
    # test starts with the process defaults again
    torch.set_flush_denormal(False)
    torch.set_num_threads(threads)
