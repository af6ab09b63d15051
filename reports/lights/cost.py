"""Cost per extra light: the default scene with 1, 2, 3 and 4 lights, every
phase's time (median over runs of the slowest rank), side by side in one
process, the lights interleaved run by run so that machine noise falls on
all of them alike.

    python reports/lights/cost.py [--runs 5] [--shading shadow] > out.txt
    mpiexec -n 8 python reports/lights/cost.py --runs 5

Lights: the scene's point light, then a directional light, then two more
point lights (each of intensity 1/n, so the image's brightness stays put).
"""

from __future__ import annotations

import argparse
import statistics
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
EXTRA = [{"direction": [0.4, -1.0, -0.3]}, {"position": [120.0, 20.0, -40.0]},
         {"position": [31.5, 150.0, 31.5]}]


def scenes(shading: str, max_lights: int):
    from miniapp.scene import scene_from_table
    path = ROOT / "inputs" / "default.toml"
    table = tomllib.loads(path.read_text())
    table["render"]["shading"] = shading
    first = table.pop("light")
    out = {}
    for n in range(1, max_lights + 1):
        lights = [first, *EXTRA[:n - 1]]
        table["light"] = [{**l, "intensity": 1.0 / n} for l in lights]
        out[n] = scene_from_table(table, path)
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--shading", default="shadow")
    ap.add_argument("--lights", type=int, default=4)
    args = ap.parse_args()
    from mpi4py import MPI
    import pyopencl
    from miniapp.pipeline import RunOptions, run
    comm = MPI.COMM_WORLD
    sc = scenes(args.shading, args.lights)
    opened = run(sc[1], comm).opened                   # build once, warm every kernel
    for n in sc:
        run(sc[n], comm, RunOptions(opened=opened))
    times: dict = {n: {} for n in sc}
    for _ in range(args.runs):
        for n, s in sc.items():
            res = run(s, comm, RunOptions(opened=opened))
            if comm.rank == 0:
                slowest: dict = {}
                for r in res.records:
                    slowest[r["phase"]] = max(slowest.get(r["phase"], 0.0), r["seconds"])
                for ph, v in slowest.items():
                    times[n].setdefault(ph, []).append(v)
    if comm.rank != 0:
        return
    phases = ["shadow.local", "shadow.exchange", "shadow.global", "render", "total"]
    if args.shading != "shadow":
        phases = ["render", "total"]
    print(f"device: {res.device}; ranks {comm.size}; pyopencl {pyopencl.VERSION_TEXT}; "
          f"{args.shading}, {s.camera.width}x{s.camera.height}, shadow grid "
          f"{'x'.join(map(str, s.shadow.resolution))} per rank; median of {args.runs} runs, "
          "slowest rank, ms")
    print("| lights | " + " | ".join(phases) + " |")
    print("|---|" + "---|" * len(phases))
    med = {n: {ph: 1e3 * statistics.median(times[n].get(ph, [0.0])) for ph in phases} for n in sc}
    for n in sc:
        print(f"| {n} | " + " | ".join(f"{med[n][ph]:.1f}" for ph in phases) + " |")
    print("| each extra light | " + " | ".join(
        f"{(med[max(sc)][ph] - med[1][ph]) / (max(sc) - 1):.1f}" for ph in phases) + " |")


if __name__ == "__main__":
    main()
