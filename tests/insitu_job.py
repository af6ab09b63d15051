"""miniapp.InSitu under mpiexec: a sequence of renders in one launch, saved at the root.

    mpiexec -n 4 python tests/insitu_job.py SCENE.toml PLAN.json --out out.npz

SCENE.toml is a scene with [volume] (what miniapp-render reads); the job
drops [volume] and hands InSitu the same vertices, each rank the block of
`plan["blocks"]` that miniapp-render's --blocks gives it (h5py reads them
here, not miniapp's readers).  PLAN.json holds "blocks", "origin",
"spacing", "steps" (each {"name", "call": {...}} with the keyword arguments
of one render; "values": "FILE.h5" hands that file's block over, "shift":
[dx, dy, dz] moves the extents and the origin with them, "reverse": true
gives rank r the block of rank P-1-r, "change": {...} calls viz.change
first) and "bad" (each {"name", "extents": [one per rank] or "values":
"none-on-rank-1" | "wrong-shape"}).  The root saves, per step NAME:

    NAME/image          the image
    __steps__           JSON: per step the phases of every rank's timings
                        rows, viz.built, and the set of row keys
    __bad__             JSON: per bad case every rank's error message
    __ghosts__          JSON: per block grid, whether every rank's ghost
                        layer equals the whole volume's slice there
    __after_bad__       the image of a render() after the bad cases
"""

from __future__ import annotations

import argparse
import json
import sys
import tomllib

import h5py
import numpy as np


def owned(path: str, b) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return f["/data"][b.lo[2]:b.hi[2] + 1, b.lo[1]:b.hi[1] + 1, b.lo[0]:b.hi[0] + 1]


def extent(b, shift=(0, 0, 0)) -> tuple[int, ...]:
    return tuple(int(v) for a in range(3) for v in (b.lo[a] + shift[a], b.hi[a] + shift[a]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("plan")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)

    from mpi4py import MPI
    import miniapp
    from miniapp.decomposition import decompose
    from miniapp.errors import MiniappError
    from miniapp.volume.ghosts import check_owned, exchange_ghosts

    comm = MPI.COMM_WORLD
    me, P = comm.rank, comm.size
    from miniapp.drivers.render import _install_abort_hook
    _install_abort_hook(comm)
    with open(args.plan) as f:
        plan = json.load(f)
    with open(args.scene, "rb") as f:
        table = tomllib.load(f)
    folder = __import__("pathlib").Path(args.scene).parent
    data = str(folder / table.pop("volume")["file"])
    origin, spacing = np.array(plan["origin"]), np.array(plan["spacing"])
    with h5py.File(data, "r") as f:
        dims = f["/data"].shape[::-1]
    decomp = decompose(dims, P, origin, spacing, plan["blocks"])

    viz = miniapp.InSitu(comm, table, name="insitu-test")
    out, steps = {}, {}
    for step in plan["steps"]:
        call = dict(step["call"])
        if "change" in call:
            viz.change(**call.pop("change"))
        if "values" in call:
            shift = call.pop("shift", [0, 0, 0])
            r = P - 1 - me if call.pop("reverse", False) else me
            b = decomp.blocks[r]
            call["values"] = owned(str(folder / call["values"]), b)
            call["extent"] = extent(b, shift)
            call["origin"] = tuple(origin - np.array(shift) * spacing)
            call["spacing"] = tuple(spacing)
        img = viz.render(**call)
        rows = viz.timings
        steps[step["name"]] = {
            "phases": sorted({(r["rank"], r["phase"]) for r in rows}),
            "built": list(viz.built),
            "keys": sorted({k for r in rows for k in r}),
            "rows_here": len(rows)}
        if me == 0:
            out[f"{step['name']}/image"] = img
        else:
            assert img is None

    bad = {}
    for case in plan["bad"]:
        b = decomp.blocks[me]
        kw = {"values": owned(data, b), "extent": extent(b),
              "origin": tuple(origin), "spacing": tuple(spacing)}
        if "extents" in case:
            kw["extent"] = tuple(case["extents"][me])
            kw["values"] = np.zeros([e1 - e0 + 1 for e0, e1 in
                                     zip(kw["extent"][4::-2], kw["extent"][5::-2])], np.float32)
        elif case["values"] == "none-on-rank-1" and me == 1:
            kw = {}
        elif case["values"] == "wrong-shape" and me == 2:
            kw["values"] = kw["values"][:, :, :-1]
        elif case["values"] == "camera-on-rank-0":
            kw = {"camera": {"position": [1.0, 2.0, 3.0]}} if me == 0 else {}
        if "camera" in case:
            kw["camera"] = case["camera"]
        try:
            viz.render(**kw)
            msg = None
        except MiniappError as e:
            msg = str(e)
        bad[case["name"]] = comm.allgather(msg)
    after = viz.render()

    ghosts = {}
    with h5py.File(data, "r") as f:
        whole = f["/data"][...]
    for blocks in plan["ghost_blocks"]:
        d = decompose(dims, P, origin, spacing, blocks)
        b = d.blocks[me]
        held, _, _ = exchange_ghosts(comm, d, check_owned(b, owned(data, b)))
        g0, g1 = b.ghost_lo, b.ghost_hi
        ref = whole[g0[2]:g1[2] + 1, g0[1]:g1[1] + 1, g0[0]:g1[0] + 1]
        ghosts["x".join(map(str, blocks))] = comm.allgather(
            bool(np.array_equal(held.values, ref)))

    if me == 0:
        out["__steps__"] = np.array(json.dumps(steps))
        out["__bad__"] = np.array(json.dumps(bad))
        out["__ghosts__"] = np.array(json.dumps(ghosts))
        out["__after_bad__"] = after
        np.savez(args.out, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
