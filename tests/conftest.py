"""Shared fixtures: one OpenCL device for the session, the shared data folder."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/reference.py


@pytest.fixture(scope="session")
def device():
    from miniapp.device import open_device
    return open_device(os.environ.get("MINIAPP_TEST_DEVICE"))
