"""mpiexec -n 2 python insitu_faults_job.py SCENE OUT.json: InSitu calls that
fail on one rank, or are refused, then the calls after them (test_insitu)."""

import json
import sys
import time

import numpy as np
import pyopencl as cl
from mpi4py import MPI

import miniapp
import miniapp.insitu as ins
from miniapp.errors import MiniappError
from miniapp.scene import read_table

comm = MPI.COMM_WORLD
me = comm.rank
table = read_table(sys.argv[1])
table.pop("volume")
table["transfer_function"]["range"] = "auto"
V = np.random.default_rng(0).random((9, 9, 9))
ext = [(0, 4, 0, 8, 0, 8), (4, 8, 0, 8, 0, 8)][me]
vals = V[:, :, ext[0]:ext[1] + 1]
viz = miniapp.InSitu(comm, table)
first = viz.render(vals, ext)
out = {}


def attempt(name, *args, **kw):
    """Each rank's outcome of one call: "ok" or the error's class."""
    try:
        viz.render(*args, **kw)
        got = "ok"
    except MiniappError as e:
        got = type(e).__name__
    out[name] = comm.allgather(got)


def same_as_first(name):
    img = viz.render()
    out[name] = bool(me != 0 or np.array_equal(img, first))


# values numpy cannot shape, on rank 1 only
attempt("ragged", [np.zeros((5, 9)), np.zeros((4, 9))] if me == 1 else vals,
        None if me == 1 else ext)
same_as_first("after ragged")
# a device error in rank 1's render
real = viz._state.renderer.render
if me == 1:
    def boom(*a, **k):
        raise cl.RuntimeError("clEnqueueNDRangeKernel failed: OUT_OF_RESOURCES (injected)")
    viz._state.renderer.render = boom
attempt("device")
viz._state.renderer.render = real
same_as_first("after device")
# a change the build refuses: kept out of the scene
attempt("table", transfer_function={"table": 1 << 16})
out["table after"] = viz.scene.transfer_function.table
same_as_first("after table")
# new values the build refuses (a constant field with range "auto"): the old kept
attempt("constant", np.zeros_like(vals), ext)
same_as_first("after constant")
# a slow rank's load: its own seconds, the other's wait
if me == 1:
    orig = ins.check_owned

    def slow(*a):
        time.sleep(0.5)
        return orig(*a)
    ins.check_owned = slow
viz.render(vals, ext)
out["load"] = [[r["rank"], r["seconds"], r["wait_seconds"]] for r in viz.timings
               if r["phase"] == "load"]
flags = comm.gather({k: v for k, v in out.items() if k.startswith("after")}, root=0)
if me == 0:
    out.update({k: all(f[k] for f in flags) for k in flags[0]})
    with open(sys.argv[2], "w") as f:
        json.dump(out, f)
