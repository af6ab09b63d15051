"""Accuracy of the shadow volume against `exact` (MODEL.md sections 5 and 7).

One study is one scene: the `exact` image once (cached on disk, keyed by the
scene's content), then `shadow` for every (shadow resolution, light step)
pair, each timed and held against `exact`; `phong` and `none` are measured
too, for context.

    rows = sweep(scene, [8, 16, 32, 64], [0.5, 1.0, 2.0], comm, repeat=3)
    write_csv(rows, "accuracy.csv"); plot(rows, "accuracy.png")
    best = cheapest(rows, max_rmse=0.01)

Error (MODEL.md 7), all from scikit-image: RMSE (``mean_squared_error``) and
PSNR (``peak_signal_noise_ratio``, data range 1) on the premultiplied RGB;
SSIM (``structural_similarity``, data range 1) on the luminance
``Y = 0.2125 R + 0.7154 G + 0.0721 B``; the largest |alpha difference| apart.

Times come from the pipeline's phase records: ``shadow_seconds`` is
shadow.local + shadow.exchange + shadow.global, ``render_seconds`` is
render + composite; each is summed per rank, the slowest rank counts (the
critical path), and the median over ``repeat`` runs is reported.  Waiting in
collectives is not included (the records keep it apart).

The reference is `exact` with the scene's own ``light.step`` (default
``render.step``); the sweep's light steps apply to `shadow` only, so every
row is held against the same picture.  Set ``light.step`` in the scene (or
``--set light.step=...``) for a finer reference.

The library never prints; bad arguments raise AccuracyError.  Under MPI every
rank calls the same functions; images exist on the root, and ``sweep``
returns the same rows on every rank.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import statistics
import time
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from . import pipeline
from .atomic import atomic_write
from .device import describe, pick_device
from .errors import MiniappError, report_extra
from .registry import FRAME_PHASES, SHADOW_PHASES
from .scene import Scene, ShadowSpec
from .scene import parse_resolution as scene_parse_resolution
from .volume.hdf5 import volume_files

COLUMNS = ("scene", "dims", "ranks", "device", "shading", "shadow_resolution", "light_step",
           "shadow_seconds", "render_seconds", "total_seconds",
           "rmse", "psnr", "ssim", "max_alpha_diff", "tf_table",
           "shadow_method", "sweep_span", "sweep_step")
# tf_table: the row's transfer_function.table (0: the exact function);
# shadow_method, sweep_span, sweep_step: a shadow row's shadow.method and,
# for the sweep, its span and step (empty elsewhere).  Files written before
# a column was one read it as its default (LATER_COLUMNS).
LATER_COLUMNS = {"tf_table": "0", "shadow_method": "", "sweep_span": "", "sweep_step": ""}
RENDER_PHASES = FRAME_PHASES[:2]          # render, composite
LUMA = (0.2125, 0.7154, 0.0721)
CACHE_FORMAT = 1


class AccuracyError(MiniappError):
    """An accuracy study was asked for with arguments that cannot work."""


# --------------------------------------------------------------------------- metrics

def luminance(image: np.ndarray) -> np.ndarray:
    """Y = 0.2125 R + 0.7154 G + 0.0721 B of an (h, w, >=3) image, float64."""
    rgb = np.asarray(image, dtype=np.float64)[..., :3]
    return rgb @ np.asarray(LUMA)


def image_error(image: np.ndarray, reference: np.ndarray) -> dict:
    """MODEL.md 7: rmse, psnr (dB), ssim and max_alpha_diff of a premultiplied
    RGBA image against the reference (both (h, w, 4))."""
    report_extra("skimage")
    from skimage.metrics import (mean_squared_error, peak_signal_noise_ratio,
                                 structural_similarity)
    img = np.asarray(image, dtype=np.float64)
    ref = np.asarray(reference, dtype=np.float64)
    if img.shape != ref.shape or img.ndim != 3 or img.shape[2] != 4:
        raise AccuracyError(f"images must both be (h, w, 4) RGBA, got {img.shape} and {ref.shape}")
    if min(img.shape[:2]) < 7:
        raise AccuracyError(f"SSIM needs an image of at least 7x7 pixels, got "
                            f"{img.shape[1]}x{img.shape[0]}")
    mse = float(mean_squared_error(ref[..., :3], img[..., :3]))
    with np.errstate(divide="ignore"):
        psnr = float(peak_signal_noise_ratio(ref[..., :3], img[..., :3], data_range=1.0))
    ssim = float(structural_similarity(luminance(ref), luminance(img), data_range=1.0))
    return {"rmse": math.sqrt(mse), "psnr": psnr, "ssim": ssim,
            "max_alpha_diff": float(np.max(np.abs(img[..., 3] - ref[..., 3])))}


# --------------------------------------------------------------------------- scene variants

def parse_resolution(value) -> tuple[int, int, int]:
    """32 -> (32, 32, 32); "32x32x16" or (32, 32, 16) as given.  Each >= 2."""
    try:
        return scene_parse_resolution(value)
    except ValueError as e:
        raise AccuracyError(str(e)) from None


def res_label(res) -> str:
    return "x".join(str(int(r)) for r in res)


def variant(scene: Scene, shading: str, resolution=None, light_step: float | None = None) -> Scene:
    """The scene with another shading (and shadow resolution, light step);
    content_hash() is over the typed values, so it follows."""
    render = replace(scene.render, shading=shading)
    lights, shadow = scene.lights, scene.shadow
    if light_step is not None:          # every light's step
        lights = tuple(replace(light, step=float(light_step)) for light in lights)
    if resolution is not None:
        shadow = replace(shadow, resolution=tuple(int(r) for r in resolution))
    return replace(scene, render=render, lights=lights, shadow=shadow)


def reference(scene: Scene) -> Scene:
    """The `exact` reference of a scene: shading exact with the exact
    transfer function (transfer_function.table = 0), so that a table's
    error is measured against the function it stands for."""
    ex = variant(scene, "exact")
    return replace(ex, transfer_function=replace(ex.transfer_function, table=0))


# --------------------------------------------------------------------------- the exact cache

def default_cache_dir() -> Path:
    """$MINIAPP_CACHE/exact, else ~/.cache/miniapp/exact."""
    root = os.environ.get("MINIAPP_CACHE")
    return (Path(root) if root else Path.home() / ".cache" / "miniapp") / "exact"


def package_sources() -> list[Path]:
    """The package's own sources, its Python (the compositor, the uploads,
    the rays' set-up on the host) and its OpenCL (cl/*.cl, *.h: render.cl,
    common.h, the macrocells' kernel that skipping reads): what renders the
    exact image besides the scene and the device."""
    root = Path(__file__).resolve().parent
    return sorted([*root.rglob("*.py"), *(root / "cl").glob("*.cl"), *(root / "cl").glob("*.h")])


def _kernel_hash() -> str:
    h = hashlib.sha256()
    root = Path(__file__).resolve().parent
    for f in package_sources():
        name = f.relative_to(root) if f.is_relative_to(root) else f.name
        h.update(str(name).encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:16]


def exact_cache_key(scene: Scene, ranks: int, device: str = "") -> str:
    """What determines the `exact` image: the scene's content (normalised to
    shading exact; light.step is already the effective one; the shadow grid,
    exchange and traversal play no part), the rank count, the volume file's
    path, size and mtime (every file's, for a pattern of one file per
    block), the package's sources, Python and OpenCL (package_sources), and
    the device that renders it (`device`: its description and driver
    version; another device rounds otherwise).  A 24-hex-digit key."""
    ex = replace(reference(scene), shadow=ShadowSpec((2, 2, 2)))
    stamp = []
    for vol in volume_files(scene.volume.file) or [Path(scene.volume.file)]:
        try:                     # every file of a pattern (one file per block)
            st = vol.stat()
            stamp.append((str(vol.resolve()), st.st_size, st.st_mtime_ns))
        except OSError:
            stamp.append((str(vol), -1, -1))
    blob = json.dumps([CACHE_FORMAT, ex.content_hash(), int(ranks), stamp,
                       _kernel_hash(), str(device)], default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:24]


@dataclass
class ExactImage:
    image: np.ndarray | None      # on the root
    seconds: float                # render + composite of the run that made it
    device: str
    dims: str
    cached: bool                  # read from the cache, not rendered now
    path: Path | None             # the cache file


def _load_cached(npy: Path, meta: Path, shape) -> tuple[np.ndarray, dict] | None:
    try:
        info = json.loads(meta.read_text())
        img = np.load(npy, allow_pickle=False)
    except (OSError, ValueError):
        return None
    if img.shape != shape or img.dtype != np.float32 or not isinstance(info, dict):
        return None
    return img, info


def _save_atomic(path: Path, writer) -> None:
    atomic_write(path, writer)


def exact_image(scene: Scene, comm=None, cache_dir=None, device: str | None = None,
                warmup: bool = True) -> ExactImage:
    """The scene's `exact` image, from the cache if it holds it, else rendered
    on every rank of comm and stored by the root.  cache_dir None: the default;
    False: no cache."""
    comm = _comm(comm)
    me = comm.rank
    ex = reference(scene)
    use_cache = cache_dir is not False
    cdir = Path(cache_dir) if (use_cache and cache_dir is not None) else default_cache_dir()
    # The device the root renders on (--device, else pick_device's choice):
    # an image made on another device is not this one's exact image.  In
    # agree: a selector that matches nothing is one error, every rank's.
    picked = pipeline.agree(comm, pick_device, device or scene.device)   # as plan picks it
    key = exact_cache_key(scene, comm.size, f"{describe(picked)} driver {picked.driver_version}")
    npy, meta = cdir / f"{key}.npy", cdir / f"{key}.json"
    shape = (scene.camera.height, scene.camera.width, 4)

    hit = None
    if use_cache and me == 0:
        hit = _load_cached(npy, meta, shape)
    if comm.bcast(hit is not None if me == 0 else None, root=0):
        img, info = hit if me == 0 else (None, None)
        info = comm.bcast(info, root=0)
        return ExactImage(img, float(info["seconds"]), info["device"], info["dims"], True, npy)

    if warmup:
        warm_up(ex, comm, device)
    result = pipeline.run(ex, comm, pipeline.RunOptions(device=device))
    seconds = phase_seconds(result.records, RENDER_PHASES) if me == 0 else 0.0
    seconds = comm.bcast(seconds, root=0)
    dims = result.run["dims"]

    def store():
        if me != 0 or not use_cache:
            return
        img = np.ascontiguousarray(result.image, dtype=np.float32)
        _save_atomic(npy, lambda f: np.save(f, img))
        info = {"format": CACHE_FORMAT, "scene": str(scene.path), "ranks": comm.size,
                "seconds": seconds, "device": result.device, "dims": dims,
                "light_step": scene.lights[0].step, "written": time.strftime("%Y-%m-%dT%H:%M:%S")}
        _save_atomic(meta, lambda f: f.write(json.dumps(info, indent=1).encode()))

    pipeline.agree(comm, store)
    return ExactImage(result.image if me == 0 else None, seconds, result.device, dims,
                      False, npy if use_cache else None)


# --------------------------------------------------------------------------- the sweep

def phase_seconds(records: Iterable[dict], phases: Sequence[str]) -> float:
    """Sum of the phases' seconds per rank; the slowest rank's sum."""
    per_rank: dict[int, float] = {}
    for r in records:
        if r["phase"] in phases:
            per_rank[r["rank"]] = per_rank.get(r["rank"], 0.0) + float(r["seconds"])
    return max(per_rank.values()) if per_rank else 0.0


def _comm(comm):
    if comm is None:
        from mpi4py import MPI
        comm = MPI.COMM_WORLD
    return comm


def warm_up(scene: Scene, comm=None, device: str | None = None) -> None:
    """One untimed run of the scene's kernels at the same sizes (image, shadow
    grid) but with steps so long that almost no sample is taken: the first
    launch in a process, and a kernel the OpenCL compiler has not seen
    before, cost more than later ones and would bias the first timing."""
    far = 1e6
    sc = replace(scene, render=replace(scene.render, step=far),
                 lights=tuple(replace(light, step=far) for light in scene.lights))
    pipeline.run(sc, _comm(comm), pipeline.RunOptions(device=device))


def _timed(scene: Scene, comm, repeat: int, device, warmup: bool = True):
    """Run `repeat` times; the last image (root) and the median phase times."""
    shadow_s, render_s, image, result = [], [], None, None
    if warmup:
        warm_up(scene, comm, device)
    for _ in range(repeat):
        result = pipeline.run(scene, comm, pipeline.RunOptions(device=device))
        shadow_s.append(phase_seconds(result.records, SHADOW_PHASES))
        render_s.append(phase_seconds(result.records, RENDER_PHASES))
        image = result.image
    # The records are the root's: its medians are every rank's (sweep's rows,
    # and cheapest on them, the same on every rank; rank 1 had zeros).
    s_med, r_med = comm.bcast((statistics.median(shadow_s), statistics.median(render_s))
                              if comm.rank == 0 else None, root=0)
    return image, s_med, r_med, result


def check_sweep_args(resolutions, light_steps, repeat) -> tuple[list, list]:
    res = [parse_resolution(r) for r in resolutions]
    if not res:
        raise AccuracyError("at least one shadow resolution is needed")
    steps = []
    for s in light_steps:
        try:
            v = float(s)
        except (TypeError, ValueError):
            raise AccuracyError(f"light step {s!r}: must be a number") from None
        if not (math.isfinite(v) and v > 0):
            raise AccuracyError(f"light step {s!r}: must be a finite number > 0")
        steps.append(v)
    if not steps:
        raise AccuracyError("at least one light step is needed")
    if isinstance(repeat, bool) or not isinstance(repeat, (int, np.integer)) or repeat < 1:
        raise AccuracyError(f"repeat must be an integer >= 1, got {repeat!r}")
    return res, steps


def sweep(scene: Scene, resolutions, light_steps, comm=None, repeat: int = 3,
          cache_dir=None, device: str | None = None, context: bool = True,
          progress=None, warmup: bool = True) -> list[dict]:
    """One row (COLUMNS) per configuration: `exact` (the reference, its own
    time; also "cached" and "cache_file", which are not CSV columns), then, with context, `none` and `phong`, then `shadow` for every
    (resolution, light step).  Same rows on every rank.  progress, if given,
    is called on the root as progress(row) after each row (drivers print).
    warmup: one untimed, nearly empty run before each configuration's timed
    runs (see warm_up)."""
    comm = _comm(comm)
    me = comm.rank
    res_list, steps = check_sweep_args(resolutions, light_steps, repeat)
    ex = exact_image(scene, comm, cache_dir, device, warmup)
    name = Path(scene.path).stem
    rows: list[dict] = []

    def emit(row):
        rows.append(row)
        if progress is not None and me == 0:
            progress(row)

    base = {"scene": name, "dims": ex.dims, "ranks": comm.size}
    table = scene.transfer_function.table
    emit({**base, "device": ex.device, "shading": "exact", "shadow_resolution": "", "tf_table": 0,
          "light_step": scene.lights[0].step, "shadow_seconds": 0.0,
          "render_seconds": ex.seconds, "total_seconds": ex.seconds,
          "rmse": 0.0, "psnr": math.inf, "ssim": 1.0, "max_alpha_diff": 0.0,
          # not CSV columns: where the reference came from
          "cached": ex.cached, "cache_file": str(ex.path) if ex.path else ""})

    def measure(sc: Scene, res, step):
        img, s_sec, r_sec, result = _timed(sc, comm, repeat, device, warmup)
        err = pipeline.agree(comm, lambda: image_error(img, ex.image) if me == 0 else None)
        err = comm.bcast(err, root=0)
        sh = sc.shadow
        method = sh.method if sc.render.shading == "shadow" else ""
        emit({**base, "device": result.device, "shading": sc.render.shading,
              "shadow_resolution": res_label(res) if res else "",
              "light_step": step if step is not None else "",
              "shadow_seconds": s_sec, "render_seconds": r_sec,
              "total_seconds": s_sec + r_sec, "tf_table": table, **err,
              "shadow_method": method,
              "sweep_span": sh.sweep_span if method == "sweep" else "",
              "sweep_step": sh.sweep_step if method == "sweep" else ""})

    if context:
        if table:           # the table's own error: exact through it against exact
            measure(variant(scene, "exact"), None, None)
        for shading in ("none", "phong"):
            measure(variant(scene, shading), None, None)
    for step in steps:
        for res in res_list:
            measure(variant(scene, "shadow", resolution=res, light_step=step), res, step)
    return rows


def cheapest(rows: Sequence[dict], max_rmse: float, shading: str = "shadow") -> dict | None:
    """The row of that shading with the lowest total_seconds whose rmse <= max_rmse
    (ties: the lower rmse); None when no row meets it."""
    try:
        limit = float(max_rmse)
    except (TypeError, ValueError):
        raise AccuracyError(f"max RMSE {max_rmse!r}: must be a number") from None
    if not limit >= 0:
        raise AccuracyError(f"max RMSE {max_rmse!r}: must be >= 0")
    ok = [r for r in rows if r["shading"] == shading and float(r["rmse"]) <= limit]
    if not ok:
        return None
    return min(ok, key=lambda r: (float(r["total_seconds"]), float(r["rmse"])))


# --------------------------------------------------------------------------- output

def _fmt(v) -> str:
    if isinstance(v, float):
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    return str(v)


def write_csv(rows: Sequence[dict], path) -> Path:
    """accuracy.csv: COLUMNS, one row per configuration; atomically."""
    path = Path(path)

    def writer(f):
        import io
        text = io.StringIO(newline="")
        w = csv.DictWriter(text, fieldnames=list(COLUMNS), lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k, "")) for k in COLUMNS})
        f.write(text.getvalue().encode())

    _save_atomic(path, writer)
    return path


_NUMERIC = ("ranks", "light_step", "shadow_seconds", "render_seconds", "total_seconds",
            "rmse", "psnr", "ssim", "max_alpha_diff", "tf_table", "sweep_span", "sweep_step")


def read_csv(path) -> list[dict]:
    """Rows of an accuracy.csv, numbers as numbers (an empty cell stays "")."""
    path = Path(path)
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            names = list(reader.fieldnames or [])
            first = [c for c in COLUMNS if c not in LATER_COLUMNS]
            if names[:len(first)] != first or not set(names[len(first):]) <= set(LATER_COLUMNS):
                raise AccuracyError(f"{path}: not an accuracy CSV (columns {reader.fieldnames})")
            rows = []
            for r in reader:
                for c, default in LATER_COLUMNS.items():     # written before the column
                    r.setdefault(c, default)
                for k in _NUMERIC:
                    if r[k] != "":
                        r[k] = int(r[k]) if k in ("ranks", "tf_table", "sweep_span") else float(r[k])
                rows.append(r)
    except OSError as e:
        raise AccuracyError(f"{path}: cannot read: {e.strerror or e}") from None
    except ValueError as e:
        raise AccuracyError(f"{path}: bad value: {e}") from None
    return rows


_TINY_RMSE = 1e-6          # an exact match, drawn on a log axis


def _res_n(r) -> int:
    return int(np.prod([int(v) for v in str(r["shadow_resolution"]).split("x")]))


def _plot_shadow_sweep(ax, ax2, shadow) -> None:
    """One line per light step: time against RMSE (left), RMSE against resolution (right)."""
    import matplotlib.pyplot as plt
    steps = sorted({float(r["light_step"]) for r in shadow})
    cmap = plt.get_cmap("viridis")
    for i, step in enumerate(steps):
        pts = sorted((r for r in shadow if float(r["light_step"]) == step), key=_res_n)
        col = cmap(i / max(1, len(steps) - 1) * 0.85)
        x = [max(float(r["rmse"]), _TINY_RMSE) for r in pts]
        y = [float(r["total_seconds"]) for r in pts]
        ax.plot(x, y, "o-", color=col, label=f"shadow, light step {step:g}")
        for xi, yi, r in zip(x, y, pts):
            lab = str(r["shadow_resolution"])
            parts = lab.split("x")
            lab = parts[0] if len(set(parts)) == 1 else lab
            ax.annotate(lab, (xi, yi), textcoords="offset points", xytext=(4, 4),
                        fontsize=8, color=col)
        ax2.plot([round(_res_n(r) ** (1 / 3)) for r in pts], x, "o-", color=col,
                 label=f"light step {step:g}")


def _plot_references(ax, ax2, rows) -> None:
    """`exact`'s time as a line; `none` and `phong` as points and RMSE lines."""
    for r in rows:
        if r["shading"] == "exact" and int(r.get("tf_table") or 0):
            ax.plot([max(float(r["rmse"]), _TINY_RMSE)], [float(r["total_seconds"])], "D",
                    color="k", label=f"exact, table {int(r['tf_table'])}")
        elif r["shading"] == "exact":
            ax.axhline(float(r["total_seconds"]), color="k", ls="--", lw=1,
                       label=f"exact ({float(r['total_seconds']):.2f} s)")
        elif r["shading"] in ("none", "phong"):
            colour = "tab:red" if r["shading"] == "none" else "tab:orange"
            ax.plot([max(float(r["rmse"]), _TINY_RMSE)], [float(r["total_seconds"])],
                    "s" if r["shading"] == "none" else "^", color=colour,
                    label=f"{r['shading']} (no shadows)")
            ax2.axhline(max(float(r["rmse"]), _TINY_RMSE), ls=":", lw=1, color=colour,
                        label=r["shading"])


def _style_axes(ax, ax2, shadow) -> None:
    from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("RMSE against exact (premultiplied RGB)")
    ax.set_ylabel("time per image, s (shadow volume + render)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    ax2.set_xscale("log", base=2)
    ticks = sorted({round(_res_n(r) ** (1 / 3)) for r in shadow})
    if ticks:
        ax2.set_xticks(ticks)
        ax2.set_xticklabels([str(t) for t in ticks])
        ax2.xaxis.set_minor_locator(NullLocator())
    ax2.set_yscale("log")
    ax2.set_xlabel("shadow resolution (vertices per axis, per rank)")
    ax2.set_ylabel("RMSE against exact")
    ax2.grid(True, which="both", alpha=0.3)
    ax2.legend(fontsize=8)
    for axis in (ax.xaxis, ax.yaxis, ax2.yaxis):
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(plain)
        axis.set_minor_formatter(FuncFormatter(lambda v, _: ""))


def plot(rows: Sequence[dict], path, title: str | None = None) -> Path:
    """accuracy.png: (left) total time against RMSE, one line per light step,
    points labelled by shadow resolution, `exact`'s time as a line and
    `none` / `phong` as single points; (right) RMSE against resolution."""
    report_extra("matplotlib")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    shadow = [r for r in rows if r["shading"] == "shadow"]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11.5, 4.8), constrained_layout=True)
    _plot_shadow_sweep(ax, ax2, shadow)
    _plot_references(ax, ax2, rows)
    _style_axes(ax, ax2, shadow)
    if title is None and rows:
        r0 = rows[0]
        title = f"{r0['scene']}: {r0['dims']} volume, {r0['ranks']} rank(s)"
    if title:
        fig.suptitle(title, fontsize=10)
    try:
        _save_atomic(path, lambda f: fig.savefig(f, format="png", dpi=110))
    finally:
        plt.close(fig)
    return path
