"""Fixtures shared across the test packages. Nothing heavy is imported at collection time: the bpy-only
environments (e.g. bpy 4.2 without torch) collect the rig tests through this file too.

Property tests draw their examples from the test's source (hypothesis `derandomize`), so a run
passes or fails the same way on every machine; HYPOTHESIS_PROFILE=explore draws fresh random
examples to hunt for new failures (how the opposite-vectors case of `qbetween` was found)."""

import os

import pytest

try:
    from hypothesis import settings as _hypothesis_settings
except ImportError:  # an environment without hypothesis runs no property tests
    _hypothesis_settings = None
else:
    _hypothesis_settings.register_profile("reproducible", derandomize=True)
    _hypothesis_settings.register_profile("explore", derandomize=False)
    _hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models on a shared 2-core machine run far faster on one thread; restored afterwards."""
    torch = pytest.importorskip("torch", reason="one_thread sets torch's thread count")
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
