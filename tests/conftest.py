"""Fixtures shared across the test packages. Nothing heavy is imported at collection time: the bpy-only
environments (e.g. bpy 4.2 without torch) collect the rig tests through this file too."""

import pytest


@pytest.fixture(scope="module")
def one_thread():
    """Tiny models on a shared 2-core machine run far faster on one thread; restored afterwards."""
    torch = pytest.importorskip("torch", reason="one_thread sets torch's thread count")
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
