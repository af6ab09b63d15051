"""Every compositor on synthetic partial images, many cases in one launch.

    mpiexec -n 8 python tests/composite_job.py --out out.npz

For each case of tests/composite_job.cases() (P ranks of the launch's, a
seed, an image size, which ranks are empty or outside, the method and
radix) the first P ranks split off a communicator, make their partial
images with partials() and composite them; the root saves, per case NAME,
NAME/image and NAME/stats (per rank: bytes sent, received, messages).  The
test regenerates the same inputs from the seeds and checks the images.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

METHODS = [("direct-send", 8), ("binary-swap", 8), ("radix-k", 8), ("radix-k", 3),
           ("radix-k", 2)]


def cases(max_ranks: int = 8) -> list[dict]:
    out = []
    for P in (1, 2, 3, 5, 6, 7, 8):
        if P > max_ranks:
            continue
        for kind in ("random", "empty", "full", "outside"):
            for method, k in METHODS:
                out.append({"name": f"P{P}/{kind}/{method}-{k}", "P": P, "kind": kind,
                            "method": method, "radix": k, "seed": 100 * P + len(kind)})
    return out


def partials(case: dict, width: int = 37, height: int = 29):
    """Every rank's (rect, partial) and the visibility order, from the seed."""
    rng = np.random.default_rng(case["seed"])
    P = case["P"]
    order = [int(r) for r in rng.permutation(P)]
    out = []
    for r in range(P):
        x0, x1 = sorted(rng.integers(0, width + 1, 2))
        y0, y1 = sorted(rng.integers(0, height + 1, 2))
        if case["kind"] == "full" and r % 2 == 0:
            x0, y0, x1, y1 = 0, 0, width, height
        rect = (int(x0), int(y0), int(x1 - x0), int(y1 - y0))
        if case["kind"] == "outside" and r % 3 == 1:
            rect = (0, 0, 0, 0)
        h, w = rect[3], rect[2]
        a = rng.uniform(0.0, 1.0, (h, w, 1)).astype(np.float32)
        rgb = (rng.uniform(0.0, 1.0, (h, w, 3)) * a).astype(np.float32)
        img = np.concatenate([rgb, a], axis=-1)
        img[rng.uniform(size=(h, w)) < 0.3] = 0.0           # transparent runs
        if case["kind"] == "empty" and r % 2 == 1:
            img[:] = 0.0                                    # renders nothing
        out.append((rect, img))
    return out, order, width, height


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    from mpi4py import MPI
    from miniapp.composite import COMPOSITORS, radix_k
    world = MPI.COMM_WORLD
    out = {}
    for case in cases(world.size):
        P = case["P"]
        sub = world.Split(0 if world.rank < P else MPI.UNDEFINED, world.rank)
        if sub == MPI.COMM_NULL:
            continue
        parts, order, W, H = partials(case)
        rect, img = parts[sub.rank]
        if case["method"] == "radix-k":
            res = radix_k(sub, rect, img, order, W, H, radix=case["radix"])
        else:
            res = COMPOSITORS[case["method"]](sub, rect, img, order, W, H)
        stats = sub.gather((res.bytes_sent, res.bytes_recv, res.messages), root=0)
        if sub.rank == 0:
            out[case["name"] + "/image"] = res.image
            out[case["name"] + "/stats"] = np.array(stats)
        sub.Free()
    if world.rank == 0:
        np.savez(args.out, **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
