"""Issue 8, item 0: on a cold kernel cache (PoCL compiles a kernel for its
work-group shape at its first launch, not at clBuildProgram), every
compilation happens in the build step, none inside shadow.local,
shadow.exchange, shadow.global or render.  What is observed is not a time
but PoCL's cache: the binaries it writes per kernel and launch shape, listed
after build and after the shadow volume and two frames of different screen
rectangles, on two ranks (so the global phase runs too)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.mpi


def test_cold_cache_compiles_in_build_only(tmp_path):
    cache = tmp_path / "pocl-cache"
    cache.mkdir()
    out = tmp_path / "listing.json"
    env = {**os.environ, "POCL_CACHE_DIR": str(cache)}
    bin_ = Path(sys.executable).parent
    subprocess.run([str(bin_ / "mpiexec"), "-n", "2", sys.executable,
                    str(ROOT / "tests" / "cold_cache_job.py"), str(ROOT / "inputs" / "default.toml"),
                    str(out), "camera.width=48", "camera.height=40",
                    "shadow.resolution=[12,12,12]"],
                   check=True, timeout=600, env=env)
    listing = json.loads(out.read_text())
    assert set(listing) == {"none", "phong", "exact", "shadow", "shadow-sweep"}
    seen = set()
    for mode, lists in listing.items():
        built, after = lists["after_build"], lists["after_run"]
        new = sorted(set(built) - seen)
        # Build compiled this mode's kernels (the cache was empty before the
        # first mode; later modes add at least their own render kernel) ...
        assert new, f"{mode}: build compiled nothing into {cache} (is the device PoCL?)"
        # ... and the shadow volume and the frames compiled nothing more.
        assert after == built, f"{mode}: compiled outside build: {sorted(set(after) - set(built))}"
        seen |= set(after)
    kernels = {p.split("/")[-3] for p in seen}
    # PoCL's device is a CPU: the sweep runs as sweep_lanes there (shadow/local.py)
    assert {"render", "shadow_local", "shadow_global", "sweep_lanes"} <= kernels, kernels
