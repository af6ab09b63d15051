"""Shared fixtures: one OpenCL device for the session, the shared data folder."""

from __future__ import annotations

import atexit
import os
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"
sys.path.insert(0, str(Path(__file__).resolve().parent))   # tests/reference.py

# The suite runs on the defaults (miniapp/tuning.py DEFAULTS and auto's own
# kernel choice), not on what miniapp-bench --tune remembered on this
# machine: a tuning file that does not exist, for this process and the
# ranks it starts.  Tests that need one set their own.
_TMP = Path(tempfile.mkdtemp(prefix="miniapp-tests-"))
os.environ["MINIAPP_TUNING"] = str(_TMP / "none.json")
# No programs from binaries (miniapp/device.py binary_cache, opt-in) unless
# a test asks: the suite never reads a folder a user named.
os.environ["MINIAPP_CL_CACHE"] = "off"
atexit.register(shutil.rmtree, _TMP, ignore_errors=True)


def pytest_sessionstart(session):
    """No device that compiles (the PoCL wheel on a CPU its LLVM does not
    know, README "Two commands"): one message, not a thousand failures."""
    from miniapp.device import INSTALL_REMEDY, UNKNOWN, compile_error, pick_device
    from miniapp.errors import DeviceError
    try:
        dev = pick_device(os.environ.get("MINIAPP_TEST_DEVICE"))
    except DeviceError as e:
        pytest.exit(f"no OpenCL device for the tests: {e}", returncode=3)
    err = compile_error(dev)
    if err is not None:
        remedy = INSTALL_REMEDY if UNKNOWN in err else ""
        pytest.exit(f"the tests' OpenCL device {dev.name.strip()} compiles nothing: {err}"
                    f"{remedy}", returncode=3)


@pytest.fixture(scope="session")
def device():
    from miniapp.device import open_device
    return open_device(os.environ.get("MINIAPP_TEST_DEVICE"))
