"""A tiny mpi4py ping-pong: latency alpha and bandwidth beta for the cost
model of reports/composite/README.md.

    mpiexec -n 2 python reports/composite/pingpong.py

Rank 0 sends n bytes to rank 1, which sends them back, `reps` times per
size; one-way time = round trip / 2, the median of 5 batches.  alpha is the
one-way time of 8 bytes; beta is bytes / (time - alpha) of the largest
size.  Prints one line per size and the fit.
"""

import statistics
import sys
import time

import numpy as np
from mpi4py import MPI


def main() -> int:
    comm = MPI.COMM_WORLD
    if comm.size != 2:
        print("pingpong: run on 2 ranks", file=sys.stderr)
        return 1
    me, other = comm.rank, 1 - comm.rank
    sizes = [8, 1024, 16384, 262144, 1 << 20, 4 << 20]
    out = {}
    for n in sizes:
        buf = np.zeros(n, dtype=np.uint8)
        reps = max(4, min(2000, (64 << 20) // max(n, 1) // 8))
        batches = []
        for _ in range(5):
            comm.Barrier()
            t0 = time.perf_counter()
            for _ in range(reps):
                if me == 0:
                    comm.Send(buf, dest=other)
                    comm.Recv(buf, source=other)
                else:
                    comm.Recv(buf, source=other)
                    comm.Send(buf, dest=other)
            batches.append((time.perf_counter() - t0) / reps / 2)
        out[n] = statistics.median(batches)
    if me == 0:
        for n, t in out.items():
            print(f"{n:>9} B  {t * 1e6:10.2f} us one way  {n / t / 1e9:8.3f} GB/s")
        alpha = out[sizes[0]]
        beta = sizes[-1] / (out[sizes[-1]] - alpha)
        print(f"alpha = {alpha * 1e6:.2f} us, beta = {beta / 1e9:.3f} GB/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
