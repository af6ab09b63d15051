"""mpiexec -n 2 python insitu_sim_job.py SCENE OUT.json: InSitu inside a
simulation that has its own messages in flight, NaN on the plane the two
blocks share, a slow rank, and close() (test_insitu)."""

import json
import sys
import time

import numpy as np
from mpi4py import MPI

import miniapp
from miniapp.errors import MiniappError
from miniapp.scene import read_table

comm = MPI.COMM_WORLD
me = comm.rank
table = read_table(sys.argv[1])
table.pop("volume")
V = np.random.default_rng(1).random((9, 9, 9))
V[4, 5, 4] = np.nan          # on x = 4, the plane both blocks hold
V[1, 2, 0] = np.inf          # rank 0's alone
ext = [(0, 4, 0, 8, 0, 8), (4, 8, 0, 8, 0, 8)][me]
vals = V[:, :, ext[0]:ext[1] + 1]
out = {}
viz = miniapp.InSitu(comm, table)
first = viz.render(vals, ext)
out["nonfinite"] = viz.nonfinite
# the simulation's own message (rank 0 to 1, tag 0) in flight while it renders
again = miniapp.InSitu(comm, table)
sent = np.full(81, 7.0, np.float32)
req = comm.Isend(sent, dest=1, tag=0) if me == 0 else None
img = again.render(vals, ext)
if me == 1:
    got = np.empty(81, np.float32)
    comm.Recv(got, source=0, tag=0)
    out["message intact"] = bool((got == 7.0).all())
else:
    req.Wait()
    out["image"] = bool(np.array_equal(img, first))
# a slow rank before a camera-only call: the other's wait is wait, not work
comm.Barrier()
if me == 1:
    time.sleep(0.5)
viz.render(camera={"position": [30.0, 21.0, 40.0]})
out["total"] = [[r["rank"], r["seconds"], r["wait_seconds"]] for r in viz.timings
                if r["phase"] == "total"]
with viz:
    pass                      # close() on leaving
try:
    viz.render()
    out["closed"] = "ok"
except MiniappError as e:
    out["closed"] = str(e)
again.close()
res = comm.gather(out, root=0)
if me == 0:
    with open(sys.argv[2], "w") as f:
        json.dump(res, f)
