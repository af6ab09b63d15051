"""mpiexec -n 2 python insitu_faults_job.py SCENE OUT.json: InSitu calls that
fail on one rank, or are refused, then the calls after them (test_insitu)."""

import copy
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
from miniapp.shadow import ShadowVolume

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
    """Each rank's outcome of one call: "ok" or the error's class (and its
    message, in out[name + " says"])."""
    try:
        viz.render(*args, **kw)
        got, says = "ok", ""
    except MiniappError as e:
        got, says = type(e).__name__, str(e)
    out[name] = comm.allgather(got)
    out[name + " says"] = comm.allgather(says)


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
# a device error in rank 1's read of its grids for the face exchange, in
# a light change with shadows (rank 0 used to wait in the exchange forever)
viz.change(render={"shading": "shadow"})
shadowed = viz.render()
real_read = ShadowVolume.read
if me == 1:
    def boom_read(*a, **k):
        raise cl.RuntimeError("clEnqueueReadBuffer failed: OUT_OF_RESOURCES (injected)")
    ShadowVolume.read = boom_read
attempt("exchange", light={"position": [-12.0, 30.0, 5.0]})
ShadowVolume.read = real_read
again = viz.render()
out["after exchange"] = bool(me != 0 or np.array_equal(again, shadowed))
# values refused before any device work (a block one vertex short) keep the
# shadow volume: the next camera-only call computes none (it recomputed it)
attempt("short", vals[:, :, :-1], ext)
cam0 = list(viz.scene.camera.position)
viz.render(camera={"position": [31.0, 20.0, 40.0]})
out["short built"] = list(viz.built)
out["short phases"] = sorted({r["phase"] for r in viz.timings})
viz.change(camera={"position": cam0}, render={"shading": "none"})
# extent=None (the whole grid) on two ranks
attempt("no extent", vals)
# a change the build refuses: kept out of the scene
# (4 x the entries of float4 the device's __constant buffer holds: its size
# is the device's, 512 KiB to 1 MiB on PoCL by its memory)
attempt("table", transfer_function={"table": viz._state.dev.max_constant_bytes // 4})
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
# scenes that differ between ranks from the start (the camera's fov)
differ = copy.deepcopy(table)
differ["camera"]["fov"] = 40.0 + me
try:
    miniapp.InSitu(comm, differ)
    out["scenes differ"] = comm.allgather("ok")
except MiniappError as e:
    out["scenes differ"] = comm.allgather(str(e))
flags = comm.gather({k: v for k, v in out.items() if k.startswith("after")}, root=0)
if me == 0:
    out.update({k: all(f[k] for f in flags) for k in flags[0]})
    with open(sys.argv[2], "w") as f:
        json.dump(out, f)
