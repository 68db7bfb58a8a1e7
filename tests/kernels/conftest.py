"""Fixtures of the kernel tests: every kernel is launched through its launcher on every device."""

from __future__ import annotations

import pytest

from focusgs_warp.runtime import init, warp_device


@pytest.fixture
def wdev(device) -> str:
    """Warp device string of the torch ``device`` fixture."""
    init()
    return warp_device(device)
