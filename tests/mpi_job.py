"""Run several configurations of one scene under mpiexec, save them at the root.

    mpiexec -n 8 python tests/mpi_job.py SCENE.toml --out out.npz \\
        [--set KEY=VALUE ...] [--blocks BX BY BZ] --configs configs.json

configs.json is a list of {"name": str, "set": [KEY=VALUE, ...]} (optional
"blocks": [BX, BY, BZ], and "ranks": P to run on the launch's first P ranks
only, a communicator split off for it); each one is the scene with the base
--set overrides and then its own, run by miniapp.pipeline.run with
keep_shadow=True.  The root saves with numpy.savez, for every configuration
NAME:

    NAME/image          the composited image (H, W, 4)
    NAME/grid<r>        rank r's shadow grid (H, W, L) of the first light, where
                        shading = "shadow"; NAME/grid<r>.<l> light l's (l >= 1)
    NAME/bounds<r>      rank r's domain, lo.xyz and hi.xyz
    NAME/blocks         the block grid (BX, BY, BZ)
    NAME/composite      per rank and frame of `composite`: rank, frame,
                        bytes_sent, bytes_recv, messages

and "__configs__" (the names, in order).  One launch runs them all, so that
the tests pay for MPI start-up and device set-up once.  Any failure prints one
line on the root and exits 1 on every rank.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def _one(cfg, name, comm, args, out, opened_box) -> None:
    from miniapp.pipeline import RunOptions, run
    from miniapp.scene import load_scene
    from mpi4py import MPI
    root = comm.rank == 0
    # Reuse the open device only where every rank of this run has one (a
    # rank left out of an earlier, smaller run has not): else plan() would
    # pick a device on some ranks only, a collective that the others skip.
    if not comm.allreduce(int(opened_box[0] is not None), op=MPI.MIN):
        opened_box[0] = None
    scene = load_scene(args.scene, list(args.overrides) + list(cfg.get("set", [])))
    blocks = cfg.get("blocks", args.blocks)
    opts = RunOptions(blocks=tuple(blocks) if blocks else None, keep_shadow=True,
                      opened=opened_box[0])
    res = run(scene, comm, opts)
    opened_box[0] = res.opened
    if root:
        out[f"{name}/image"] = res.image
        out[f"{name}/blocks"] = np.array([int(v) for v in res.run["blocks"].split("x")])
        out[f"{name}/composite"] = np.array(
            [(r["rank"], r["frame"], r["bytes_sent"], r["bytes_recv"], r["messages"])
             for r in res.records if r["phase"] == "composite"], dtype=np.int64)
        if res.shadow_grids is not None:
            for r, g in enumerate(res.shadow_grids):
                out[f"{name}/grid{r}"] = g[0]          # the first light's
                for li in range(1, len(g)):
                    out[f"{name}/grid{r}.{li}"] = g[li]
    # Every rank's domain, for the caller's checks.
    from miniapp import volume as io
    from miniapp.decomposition import decompose
    info = io.volume_info(scene.volume.file, scene.volume.dataset)
    d = decompose(info.dims, comm.size, scene.volume.origin or info.origin,
                  scene.volume.spacing or info.spacing, tuple(blocks) if blocks else None)
    if root:
        for r in range(comm.size):
            out[f"{name}/bounds{r}"] = np.concatenate(d.bounds(r))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("scene")
    ap.add_argument("--out", required=True)
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--blocks", nargs=3, type=int)
    ap.add_argument("--configs", required=True, help="a JSON file, or JSON text")
    args = ap.parse_args(argv)

    from mpi4py import MPI
    from miniapp.errors import MiniappError

    comm = MPI.COMM_WORLD
    root = comm.rank == 0
    if comm.size > 1:
        # An unexpected exception on one rank aborts the job rather than
        # leaving the others in a collective until the test's timeout.
        from miniapp.drivers.render import _install_abort_hook
        _install_abort_hook(comm)
    text = args.configs
    if not text.lstrip().startswith("["):
        with open(text) as f:
            text = f.read()
    configs = json.loads(text)
    out: dict[str, np.ndarray] = {}
    opened = None                    # the device, reused from run to run
    for cfg in configs:
        name = cfg["name"]
        n = int(cfg.get("ranks", comm.size))
        sub = comm if n == comm.size else comm.Split(0 if comm.rank < n else MPI.UNDEFINED,
                                                     comm.rank)
        err = None
        try:
            if sub != MPI.COMM_NULL:
                box = [opened]             # the device, reused from run to run
                _one(cfg, name, sub, args, out, box)
                opened = box[0]
        except MiniappError as e:
            err = str(e)
        if sub not in (comm, MPI.COMM_NULL):
            sub.Free()
        errs = [e for e in comm.allgather(err) if e]     # every rank stops together
        if errs:
            if root:
                print(f"mpi_job: error: {errs[0]}", file=sys.stderr)
            return 1
    if root:
        out["__configs__"] = np.array([c["name"] for c in configs])
        np.savez(args.out, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
