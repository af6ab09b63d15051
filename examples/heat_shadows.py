"""Heat diffusion rendered in situ with shadows (miniapp.InSitu).

    mpiexec -n 4 python examples/heat_shadows.py --steps 60 --every 10 --out frames/

Each rank owns a block of a global N^3 vertex grid over the unit cube (an
MPI Cartesian grid of blocks; neighbouring blocks share their boundary
plane, as VTK extents do) and advances the heat equation

    du/dt = kappa * laplacian(u) + heaters,   u = 0 on the cube's faces,

with two Gaussian heaters orbiting the centre, exchanging its own halo with
its neighbours each step.  Every --every steps it hands its block to
miniapp.InSitu, which renders a frame with shadows (frame-SSSS.png); with
--views V it renders V-1 more views of the same step from cameras on an
orbit, which reuse the shadow volume (the simulation's data did not change).
Rank 0 prints one line per frame: the step, the shadow volume's time and
the frame's.  --save FILE writes the last step's field to an HDF5 file
(dataset /data, attribute "blocks"), so that miniapp-render can render the
same data: mpiexec -n 4 miniapp-render scene.toml --blocks BX BY BZ.
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent


def split(ncells: int, nblocks: int, i: int) -> tuple[int, int]:
    """Block i's first and last vertex along an axis of ncells cells."""
    return ncells * i // nblocks, ncells * (i + 1) // nblocks


class Heat:
    """This rank's block of u, with one halo vertex layer on every side."""

    def __init__(self, comm, n: int, kappa: float):
        from mpi4py import MPI
        dz, dy, dx = MPI.Compute_dims(comm.size, 3)
        # Cartesian coordinates (z, y, x): x varies fastest with the rank.
        self.cart = comm.Create_cart((dz, dy, dx), periods=(False,) * 3)
        cz, cy, cx = self.cart.Get_coords(self.cart.rank)
        self.blocks = (dx, dy, dz)
        self.n, self.h = n, 1.0 / (n - 1)
        self.dt = 0.15 * self.h * self.h / kappa          # explicit: stable below 1/6
        self.kappa = kappa
        (x0, x1), (y0, y1), (z0, z1) = (split(n - 1, b, c) for b, c in
                                        zip(self.blocks, (cx, cy, cz)))
        self.extent = (x0, x1, y0, y1, z0, z1)
        self.u = np.zeros((z1 - z0 + 3, y1 - y0 + 3, x1 - x0 + 3))   # owned + halo
        z, y, x = np.meshgrid(*(np.arange(a - 1, b + 2) * self.h
                                for a, b in ((z0, z1), (y0, y1), (x0, x1))), indexing="ij")
        self.xyz = (x, y, z)
        # Vertices on the cube's faces stay 0 (Dirichlet).
        self.interior = ((x > 0) & (x < 1 - 1e-12) & (y > 0) & (y < 1 - 1e-12)
                         & (z > 0) & (z < 1 - 1e-12))

    def owned(self) -> np.ndarray:
        return self.u[1:-1, 1:-1, 1:-1]

    def heaters(self, t: float) -> np.ndarray:
        x, y, z = self.xyz
        out = np.zeros_like(x)
        for phase, height in ((0.0, 0.35), (math.pi, 0.6)):
            a = 2.0 * math.pi * t + phase
            c = (0.5 + 0.25 * math.cos(a), height, 0.5 + 0.25 * math.sin(a))
            r2 = (x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2
            out += 12.0 * np.exp(-r2 / (2 * 0.06 ** 2))
        return out

    def halo(self) -> None:
        """Each axis: send the plane beside the shared one, receive the halo."""
        u = self.u
        for axis in range(3):                       # numpy axis: 0 z, 1 y, 2 x
            lo, hi = self.cart.Shift(axis, 1)
            for src, dst, send_at, recv_at in ((lo, hi, -3, 0), (hi, lo, 2, -1)):
                send = np.ascontiguousarray(np.take(u, send_at, axis=axis))
                recv = np.empty_like(send)
                self.cart.Sendrecv(send, dest=dst, recvbuf=recv, source=src)
                if src >= 0:
                    idx = [slice(None)] * 3
                    idx[axis] = recv_at
                    u[tuple(idx)] = recv

    def step(self, t: float) -> None:
        self.halo()
        u = self.u
        lap = np.zeros_like(u)
        lap[1:-1, 1:-1, 1:-1] = (u[2:, 1:-1, 1:-1] + u[:-2, 1:-1, 1:-1] + u[1:-1, 2:, 1:-1]
                                 + u[1:-1, :-2, 1:-1] + u[1:-1, 1:-1, 2:] + u[1:-1, 1:-1, :-2]
                                 - 6.0 * u[1:-1, 1:-1, 1:-1]) / (self.h * self.h)
        u += self.dt * (self.kappa * lap + self.heaters(t))
        u[~self.interior] = 0.0

    def save(self, path: str) -> None:
        """The field gathered at rank 0, written as HDF5 /data (nz, ny, nx),
        with its geometry (origin, spacing: the unit cube, as rendered in
        situ) and the blocks it ran on, so that miniapp-render reads it as
        the same volume."""
        parts = self.cart.gather((self.extent, self.owned().astype(np.float32)), root=0)
        if self.cart.rank != 0:
            return
        import h5py
        whole = np.zeros((self.n,) * 3, dtype=np.float32)
        for (x0, x1, y0, y1, z0, z1), v in parts:
            whole[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1] = v
        with h5py.File(path, "w") as f:
            f["/data"] = whole
            f["/data"].attrs["blocks"] = np.array(self.blocks)
            f["/data"].attrs["origin"] = np.zeros(3)
            f["/data"].attrs["spacing"] = np.full(3, self.h)


def orbit(camera: dict, k: int, views: int) -> dict:
    """View k of `views` on a circle about look_at, at the camera's height."""
    p, c = np.array(camera["position"]), np.array(camera["look_at"])
    r = math.hypot(p[0] - c[0], p[2] - c[2])
    a = math.atan2(p[2] - c[2], p[0] - c[0]) + 2.0 * math.pi * k / views
    return {"position": [c[0] + r * math.cos(a), p[1], c[2] + r * math.sin(a)]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(HERE / "heat_shadows.toml"))
    ap.add_argument("--size", type=int, default=48, help="vertices per axis (N)")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--every", type=int, default=10, help="render every this many steps")
    ap.add_argument("--views", type=int, default=1, help="camera views per rendered step")
    ap.add_argument("--kappa", type=float, default=0.005)
    ap.add_argument("--out", default="frames", help="folder for frame-SSSS[-V].png")
    ap.add_argument("--save", metavar="FILE.h5", help="write the last step's field")
    args = ap.parse_args(argv)

    from mpi4py import MPI
    import miniapp
    from miniapp.output import write_image

    comm = MPI.COMM_WORLD
    sim = Heat(comm, args.size, args.kappa)
    with open(args.scene, "rb") as f:
        scene = tomllib.load(f)
    viz = miniapp.InSitu(comm, scene, name="heat")
    out = Path(args.out)
    if comm.rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    comm.Barrier()
    t = 0.0
    for step in range(1, args.steps + 1):
        sim.step(t)
        t += sim.dt
        if step % args.every and step != args.steps:
            continue
        for k in range(args.views):
            if k == 0:        # new values: the scene's camera, a new shadow volume
                img = viz.render(sim.owned(), sim.extent, spacing=(sim.h,) * 3,
                                 camera=scene["camera"])
            else:             # the same values: the shadow volume is reused
                img = viz.render(camera=orbit(scene["camera"], k, args.views))
            if k == 0:        # the field's peak, for the frame's line (the same for its views)
                umax = comm.allreduce(float(sim.owned().max()), op=MPI.MAX)
            times = {}
            for r in viz.timings:
                if r["rank"] == 0:
                    times[r["phase"]] = times.get(r["phase"], 0.0) + r["seconds"]
            if comm.rank == 0:
                name = f"frame-{step:04d}" + (f"-{k}" if args.views > 1 else "") + ".png"
                write_image(out / name, img)
                shadow = sum(v for p, v in times.items() if p.startswith("shadow."))
                print(f"step {step:5d}  view {k}  max u {umax:.3f}  "
                      f"shadow {shadow:.3f} s  frame {times['total']:.3f} s  -> {out / name}",
                      flush=True)
    if args.save:
        sim.save(args.save)
    return 0


if __name__ == "__main__":
    sys.exit(main())
