"""Write the golden images that tests/test_golden.py holds the code to.

    python tests/golden/make_golden.py            # one rank and four, all modes

They were made at the commit before the redesign (issue 7), so that a
change meant to keep behaviour shows as a bit difference, and again in
issue 8 for the lerp trilinear and the exp2/log2 specular power (images
moved by <= 6.6e-7), and for the inlined built-in functions (cl/common.h:
mad contracted to fma, LERP for sampled values; <= 2.7e-7), and for
common.h's own exp, expm1 and log1p on a CPU (<= 1.2e-7), and for phong's
vector arithmetic over scalars with the specular power as common.h's own
exp(s log x) on a CPU (render_spans; phong images only, <= 5.4e-7;
tests/test_golden.py), and for the shadow lookup's grid index as a multiply
by (res - 1) / (hi - lo) (shadow images only, <= 4.8e-7), and for the
specular power by repeated squaring for an integer shininess (phong images
only, <= 6.0e-8).  Rerun this only for a change
that is meant to change images, and say so in the commit.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
SCENE = ROOT / "inputs" / "default.toml"
# Small, but every phase of every mode: 64^2 image, 16^3 shadow grid.
BASE = ["camera.width=64", "camera.height=64", "shadow.resolution=[16,16,16]"]
MODES = ("none", "shadow", "exact", "phong")
RANKS = (1, 4)


def configs(ranks: int) -> list[dict]:
    out = [{"name": m, "set": [f"render.shading={m}"]} for m in MODES]
    if ranks > 1:
        out += [{"name": f"shadow-{ex}-{tr}",
                 "set": ["render.shading=shadow", f"shadow.exchange={ex}",
                         f"shadow.traversal={tr}"]}
                for ex, tr in (("allgather", "all-domains"), ("exit-faces", "block-walk"))]
    return out


def run_job(ranks: int, out: Path) -> None:
    bin_ = Path(sys.executable).parent
    cmd = [str(bin_ / "mpiexec"), "-n", str(ranks), sys.executable,
           str(ROOT / "tests" / "mpi_job.py"), str(SCENE), "--out", str(out),
           "--configs", json.dumps(configs(ranks))]
    for s in BASE:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, timeout=600)


def keep(raw: Path, out: Path) -> None:
    """Only the images and the shadow grids, with the device that made them."""
    import numpy as np
    from miniapp.device import describe, pick_device
    with np.load(raw) as d:
        kept = {k: d[k] for k in d.files if k.endswith("/image") or "/grid" in k}
    kept["__device__"] = np.array(describe(pick_device()))
    np.savez_compressed(out, **kept)
    raw.unlink()


def main() -> int:
    for p in RANKS:
        raw = HERE / f"raw-P{p}.npz"
        run_job(p, raw)
        keep(raw, HERE / f"golden-P{p}.npz")
    return 0


if __name__ == "__main__":
    sys.exit(main())
