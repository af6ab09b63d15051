"""In situ rendering: a simulation hands its own blocks over in memory, on
every rank, with no file (issue 10, part 2).

    import miniapp
    viz = miniapp.InSitu(comm, "scene.toml")       # or a dict of the tables; no [volume]
    img = viz.render(values, extent, origin=(0, 0, 0), spacing=(1, 1, 1))
    img = viz.render(camera={"position": [...]})   # same data, new camera
    viz.timings                                    # the last call's rows, as in the CSV

`values` is this rank's block of vertices, numpy (nz, ny, nx); `extent` is
(x0, x1, y0, y1, z0, z1), global vertex indices, inclusive (VTK's
convention), neighbouring blocks sharing their boundary plane.  The
decomposition is the one the extents form (decomposition.from_extents), the
ghost layer comes from the neighbours (volume/ghosts.py), and the render is
miniapp-render's own (pipeline.RenderState): every shading mode and option
of the scene, the shadow volume computed once per data and reused while
only the camera moves (the paper's amortisation).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from .decomposition import Decomposition, from_extents
from .errors import MiniappError, SceneError
from .pipeline import RenderState, agree, rank_device, run_columns
from .scene import Scene, TransferFunction, read_table, scene_from_table
from .timing import PhaseTimer, waited, waiting
from .volume.ghosts import check_owned, exchange_ghosts

__all__ = ["InSitu"]

DICT_SCENE = Path("in situ scene")      # the name errors give a scene handed over as a dict
# The sections a render may change ([volume] is the values; [device] is chosen once).
CHANGEABLE = ("transfer_function", "camera", "render", "light", "shadow", "phong")


class InSitu:
    """The in situ entry point: one per simulation, made on every rank of `comm`.

    `scene` is a scene file's path or a dict of its tables, without [volume]
    (MODEL.md 0).  `device` selects the OpenCL device as --device does;
    `name` is the run's `dataset` column in `timings`.  Every method is
    collective: call it on every rank.  Errors are one MiniappError, the
    same on every rank."""

    def __init__(self, comm, scene, *, device: str | None = None, name: str = "in situ"):
        # A communicator of its own: the ghost planes' and the composite's
        # messages never match the simulation's own (same ranks, same tags).
        self.comm, self.name = comm.Dup(), name
        comm = self.comm
        if isinstance(scene, dict):
            self._path, table = DICT_SCENE, copy.deepcopy(scene)
        else:
            self._path = Path(scene)
            table = agree(comm, read_table, self._path)
        self._table = table
        scene = agree(comm, scene_from_table, self._table, self._path, volume=False)
        if len(set(comm.allgather(scene.content_hash()))) > 1:
            raise MiniappError("InSitu: the scene differs between ranks; hand every rank "
                               "the same scene")
        cl_device = rank_device(comm, device or scene.device)
        self._state = RenderState(comm, scene, cl_device)
        self._state.guard = True           # a device error on one rank: every rank's
        self.timings: list[dict] = []      # the last render's rows (every rank's), as in the CSV
        self.run: dict = {}                # the last render's run columns
        self.nonfinite = 0                 # NaN/Inf among the last values handed over

    def close(self) -> None:
        """Free the communicator InSitu made for itself (collective, as
        MPI_Comm_free); the object renders no more."""
        if self.comm is not None:
            self.comm.Free()
            self.comm = None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def scene(self) -> Scene:
        """The scene the next render uses (the file's, with every change made so far)."""
        return self._state.scene

    @property
    def decomposition(self) -> Decomposition | None:
        return self._state.decomp

    @property
    def built(self) -> tuple[str, ...]:
        """What the last render (re)built: "block" (values uploaded),
        "occupancy" (a new transfer function for the same values), "shadow"
        (the shadow volume recomputed), "renderer"; empty when it reused all."""
        return self._state.built

    def render(self, values=None, extent=None, origin=(0.0, 0.0, 0.0), spacing=(1.0, 1.0, 1.0),
               camera=None, light=None, transfer_function=None):
        """One frame; the float32 (H, W, 4) image on rank 0, None elsewhere.

        With `values` (on every rank): this rank's block at `extent` (None:
        the whole grid, one rank), with `origin` and `spacing` (the same on
        every rank), replacing the data held.  Without: the data of the last
        call.  `camera`, `light`, `transfer_function`: tables of the scene's
        sections; a dict changes the fields it names, and the change stays
        for later calls.  `light` may also be a list of light tables (the
        scene's [[light]] list: several lights).  Only what a change
        invalidates is rebuilt (pipeline.RenderState)."""
        comm, state = self._open_comm(), self._state
        timer = PhaseTimer(comm.rank)
        t0, w0 = time.perf_counter(), waited()
        allocated0 = state.dev.allocated_bytes if state.dev else 0
        table, scene = self._agreed(camera=camera, light=light,
                                    transfer_function=transfer_function)
        # The extent in agree: values numpy cannot shape (ragged lists) on
        # one rank left the others in the allgather.
        mine = agree(comm, lambda: None if values is None else
                     (_extent_of(values, extent, comm.size), origin, spacing))
        with waiting():
            handed = comm.allgather(mine)
        if all(h is None for h in handed) and state.block is None:
            raise MiniappError("InSitu.render: the first call needs values and extent")
        if any(h is None for h in handed) and any(h is not None for h in handed):
            none = [r for r, h in enumerate(handed) if h is None]
            raise MiniappError(f"InSitu.render: values on some ranks but not on rank(s) "
                               f"{_ranks(none)}: hand every rank's block, or none")
        # A refused call keeps the data and scene it had (README): the
        # state as it was, put back if the load, the change, the build or
        # the frame fails (a refused transfer function or a constant first field
        # stayed, and every later call failed with it).
        kept = (copy.copy(state), self._table, self.nonfinite)
        # Waits so far in no phase (the scene's and the extents' agreement):
        # a call with values books them in `load`, which starts at t0.
        unphased = 0.0 if values is not None else waited() - w0
        state.unphased_waits = 0.0
        try:
            if values is not None:
                self._load(timer, handed, values, t0, w0)
            self._commit(table, scene)
            state.prepare(timer)
            scene = state.scene
            image, _ = state.frames(timer, [scene.camera], (), time.perf_counter() - t0,
                                    unphased + state.unphased_waits)
        except MiniappError:
            begun = state.shadow_computes != kept[0].shadow_computes
            saved, self._table, self.nonfinite = kept
            state.__dict__.update(saved.__dict__)
            if begun:                      # a grid a failed compute may have half written
                state.shadow_stale = True
            raise
        timer.memory(state.dev.allocated_bytes - allocated0)
        self.run = run_columns(scene, comm.size, state.decomp, state.cl_device, self.name)
        self.timings = [{**self.run, **r} for rows in comm.allgather(timer.rows()) for r in rows]
        return image if comm.rank == 0 else None

    def _open_comm(self):
        if self.comm is None:
            raise MiniappError("InSitu: closed (close() freed its communicator)")
        return self.comm

    def change(self, **sections) -> None:
        """Change sections of the scene for this and later renders, e.g.
        ``viz.change(render={"shading": "phong"}, shadow={"exchange": "exit-faces"})``:
        each a table (dict) of the fields it changes (`light` also a list of
        light tables); checked as a scene file is.  Sections: CHANGEABLE."""
        self._commit(*self._agreed(**sections))

    def _agreed(self, **sections) -> tuple[dict, Scene]:
        """The changed table and its scene, checked and the same on every rank."""
        changed = {k: v for k, v in sections.items() if v is not None}
        comm = self._open_comm()
        table, scene = agree(comm, self._changed_scene, changed)
        if len(set(comm.allgather(scene.content_hash()))) > 1:
            raise MiniappError("InSitu: the scene differs between ranks; make the same "
                               "change (camera, light, ...) on every rank")
        return table, scene

    def _commit(self, table: dict, scene: Scene) -> None:
        if table is not self._table:
            self._state.update(scene)
            self._table = table

    def _changed_scene(self, changes: dict) -> tuple[dict, Scene]:
        if not changes:
            return self._table, self._state.scene
        table = self._changed(changes)
        return table, scene_from_table(table, self._path, volume=False)

    def _load(self, timer: PhaseTimer, handed: list, values, t0: float, w0: float) -> None:
        """The decomposition the extents form, this rank's block with its
        ghost layer, handed to the render state (the `load` record: from the
        call's start, t0, its waits since w0 apart, as miniapp-render's load
        holds its plan: the collectives' waits were booked as work)."""
        comm = self.comm
        decomp = agree(comm, _decompose, handed)
        owned = agree(comm, check_owned, decomp.blocks[comm.rank], values)
        block, sent, recv = exchange_ghosts(comm, decomp, owned)
        self.nonfinite = self._state.load(decomp, block)
        waits = waited() - w0
        timer.add("load", time.perf_counter() - t0 - waits, wait_seconds=waits,
                  bytes_sent=sent, bytes_recv=recv)

    def _changed(self, changes: dict) -> dict:
        """The scene table with `changes` made."""
        table = copy.deepcopy(self._table)
        for sec, change in changes.items():
            if sec not in CHANGEABLE:
                raise SceneError(f"{self._path}: {sec}: not a section InSitu can change "
                                 f"(these can: {', '.join(CHANGEABLE)})")
            if sec == "light" and _is_section(change) and isinstance(table.get(sec), list):
                if len(table[sec]) != 1:
                    raise SceneError(f"{self._path}: light: the scene has {len(table[sec])} "
                                     "lights; change them with a list of lights")
                change = [change]          # the scene's one light: its list of one
            if _is_section(change):        # the scene's own section: the whole of it
                table[sec] = _section_table(change)
            elif sec == "light" and isinstance(change, (list, tuple)):
                table[sec] = [_section_table(t) if _is_section(t) else
                              _toml_ready(t) if isinstance(t, dict) else t for t in change]
            elif sec == "light" and isinstance(change, dict) and isinstance(table.get(sec), list):
                if len(table[sec]) != 1:
                    raise SceneError(f"{self._path}: light: the scene has {len(table[sec])} "
                                     "lights; change them with a list of light tables")
                table[sec] = [{**table[sec][0], **_toml_ready(change)}]
            elif isinstance(change, dict):
                table[sec] = {**table.get(sec, {}), **_toml_ready(change)}
            else:
                raise SceneError(f"{self._path}: {sec}: a change must be a table (dict), "
                                 f"got {type(change).__name__}")
        return table


def _is_section(v) -> bool:
    return dataclasses.is_dataclass(v) and not isinstance(v, type)


def _section_table(section) -> dict:
    """A scene section (viz.scene.camera, a light of viz.scene.lights, ...)
    as the table a scene file gives it: its unset fields (None) left out,
    an "auto" range as "auto"."""
    t = {k: v for k, v in dataclasses.asdict(section).items() if v is not None}
    if isinstance(section, TransferFunction) and section.range is None:
        t["range"] = "auto"
    return _toml_ready(t)


def _toml_ready(d: dict) -> dict:
    """Tuples and numpy values as the lists and numbers a TOML table holds."""
    def conv(v):
        if isinstance(v, (tuple, list, np.ndarray)):
            return [conv(x) for x in v]
        if isinstance(v, np.generic):
            return v.item()
        return v
    return {k: conv(v) for k, v in d.items()}


def _extent_of(values, extent, nranks: int):
    """The extent a rank hands over; None: the whole grid of `values`, on one rank."""
    if extent is None and nranks > 1:
        raise MiniappError(f"InSitu.render: extent=None is the whole grid, for one rank; "
                           f"on {nranks} ranks hand each rank's extent")
    if extent is not None:
        try:                    # something every rank can receive (allgather)
            return tuple(x.item() if isinstance(x, np.generic) else x for x in extent)
        except TypeError:
            return repr(extent)
    shape = np.shape(values)
    if len(shape) != 3:
        return None
    nz, ny, nx = shape
    return (0, nx - 1, 0, ny - 1, 0, nz - 1)


def _decompose(handed: list) -> Decomposition:
    """from_extents over every rank's (extent, origin, spacing), the same on every rank."""
    geometry = []
    for r, (_, origin, spacing) in enumerate(handed):
        g = (_vec3(r, "origin", origin), _vec3(r, "spacing", spacing))
        if any(s <= 0 for s in g[1]):
            raise MiniappError(f"rank {r}: spacing must be > 0 on every axis, got {g[1]}")
        geometry.append(g)
    if any(g != geometry[0] for g in geometry):
        r = next(r for r, g in enumerate(geometry) if g != geometry[0])
        raise MiniappError(f"origin and spacing must be the same on every rank: rank 0 has "
                           f"{geometry[0][0]}, {geometry[0][1]}, rank {r} {geometry[r][0]}, "
                           f"{geometry[r][1]}")
    return from_extents([h[0] for h in handed], *geometry[0])


def _vec3(rank: int, name: str, v) -> tuple[float, float, float]:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        t = ()
    if len(t) != 3 or not all(math.isfinite(x) for x in t):
        raise MiniappError(f"rank {rank}: {name} must be three finite numbers, got {v!r}")
    return t


def _ranks(rs: list[int]) -> str:
    return ", ".join(map(str, rs[:8])) + (", ..." if len(rs) > 8 else "")
