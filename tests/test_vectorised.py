"""Issue 8: the CPU kernels' loops written to run in vectors do run in
vectors.  A loop over the lanes that LLVM's vectoriser leaves scalar keeps
every bit of the result, so no other test sees it; the fourteenth session
found the sweep's set-up loop scalar that way (a load under a condition),
1.5x of the sweep (docs/performance.md 2).  What is observed is not a time
but LLVM's own remarks: PoCL prints them with POCL_VECTORIZER_REMARKS=1 as
it compiles each kernel, so a job (tests/vectorised_job.py) builds the
kernels a CPU device runs, one configuration after another on an empty
kernel cache, and the "vectorized loop" remarks of each compilation are
counted against what this code gives on the wheel's PoCL 3.0 (LLVM 14):
render_lanes and render_spans in every mode, the march and the sweep.
Fewer means a loop fell back to scalar code: find it with perf annotate
or objdump of the kernel in POCL_CACHE_DIR (packed instructions missing).
render_lanes' table builds are written in vector types (floatL) and have
no such loop; its phong loops are vectorised before this compilation (by
the program's build) and are not counted there: every loop marked
`#pragma clang loop vectorize(enable)`, those among them, is held instead
to clang's build log, where it warns "loop not vectorized" for each such
loop that it could not vectorise (as it does for all of them in a
LIBRARY_MATH=1 build, whose library calls stop the vectoriser)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# configuration -> the loops LLVM vectorises at its kernel's compilation
# (render_lanes: span_tf_lookup's loop and the composite's; render_spans,
# which --tune may choose: the span's loops; shadow_local:
# ray_depth's span loops; sweep_lanes: the set-up's, the segments' and
# their sums' loops, and the inlined helpers'), with the wheel's PoCL 3.0
# (LLVM 14) on the CPU these were counted on (AMD Zen 3, PoCL's target
# znver3).  Another LLVM or target has its own cost model: there each of
# these configurations must still vectorise some loop.
RECORDED_ON = ("LLVM 14.", "znver3")
EXPECTED = {
    "lanes-none-exact": 2, "lanes-phong-exact": 2, "lanes-shadow-exact": 2,
    "spans-none-exact": 8, "spans-phong-exact": 11, "spans-shadow-exact": 10,
    "spans-none-table": 3, "spans-phong-table": 6, "spans-shadow-table": 5,
    "march-exact": 4, "march-table": 3,
    "sweep-exact": 9, "sweep-table": 7,
}
MARKER = re.compile(r"'_pocl_kernel_(\w+)' inlined into '_pocl_kernel_\w+_workgroup'")


def vectorised_per_compile(remarks: str) -> list[tuple[str, int]]:
    """(kernel, vectorised loops) per kernel compilation, in order: a
    compilation's remarks end with its kernel inlined into PoCL's
    work-group function."""
    out, count = [], 0
    for r in remarks.split("<unknown>:0:0: "):
        m = MARKER.match(r)
        if m:
            out.append((m.group(1), count))
            count = 0
        elif r.startswith("vectorized loop"):
            count += 1
    return out


@pytest.fixture(scope="module")
def job(tmp_path_factory, device):
    """vectorised_job.py's JSON and PoCL's remarks (its stdout), one run for
    the module's tests."""
    if "portable computing language" not in device.device.platform.name.lower():
        pytest.skip("the remarks are PoCL's (POCL_VECTORIZER_REMARKS); this device is "
                    f"{device.device.platform.name}")
    tmp = tmp_path_factory.mktemp("vectorised")
    cache = tmp / "pocl-cache"
    cache.mkdir()
    out = tmp / "built.json"
    # No program from a binary (device.binary_cache): LLVM's remarks come
    # from compiling the source.
    env = {**os.environ, "POCL_CACHE_DIR": str(cache), "POCL_VECTORIZER_REMARKS": "1",
           "MINIAPP_CL_CACHE": "off"}
    run = subprocess.run([sys.executable, str(ROOT / "tests" / "vectorised_job.py"),
                          str(ROOT / "inputs" / "default.toml"), str(out)],
                         check=True, timeout=600, env=env, capture_output=True, text=True)
    return json.loads(out.read_text()), run.stdout


def test_cpu_kernels_loops_vectorise(job):
    job, remarks = job
    built = job["built"]
    names = {name for _, name in built}
    compiles = [c for c in vectorised_per_compile(remarks) if c[0] in names]
    assert compiles, "PoCL printed no remarks with POCL_VECTORIZER_REMARKS=1"
    assert [k for k, _ in compiles] == [name for _, name in built], (compiles, built)
    counts = {label: n for (label, _), (_, n) in zip(built, compiles)}
    recorded = RECORDED_ON[0] in job["platform"] and RECORDED_ON[1] in job["device"]
    floor = {label: want if recorded else 1 for label, want in EXPECTED.items()}
    low = {label: (counts[label], want) for label, want in floor.items() if counts[label] < want}
    assert not low, (f"loops fell back to scalar code, (vectorised, expected) per "
                     f"configuration: {low}; all: {counts}")


def test_loops_marked_vectorize_enable_vectorise_at_the_build(job):
    """No program that a CPU device builds (every configuration of the job:
    render_lanes' phong loops among them) has a loop marked vectorize(enable)
    left scalar: clang's build log has no "loop not vectorized" warning."""
    job, _ = job
    logs = job["logs"]
    sources = {source for source, _, _ in logs}
    assert {"render.cl", "shadow_local.cl", "shadow_sweep.cl"} <= sources, sources
    scalar = [(source, " ".join(f"{k}={v}" for k, v in opts),
               sorted(set(re.findall(r"warning: [^:\s]+:(\d+):\d+: loop not vectorized", log))))
              for source, opts, log in logs if "loop not vectorized" in log]
    assert not scalar, (f"loops left scalar (program, defines, lines of the program's text, "
                        f"common.h inlined): {scalar}")
