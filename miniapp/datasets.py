"""Sweep data sets, generated block by block in parallel (issue 9).

Four kinds, each a function of the *global* vertex index only, so any block
split, any rank count and any slab size give the same bits:

- ``perlin``: the paper's synthetic data, fractal Perlin noise exactly as
  ``miniapp.inputs.perlin`` makes it (Perlin's improved noise, 4 octaves);
- ``rayleigh-taylor``: a STAND-IN for the paper's Rayleigh-Taylor density
  field (Cook, Cabot & Miller 2004), which cannot be fetched here: a heavy
  fluid over a light one, the interface displaced by multi-mode noise into a
  mixing layer a third of the height thick;
- ``richtmyer-meshkov``: a STAND-IN for the Richtmyer-Meshkov entropy field
  (Cohen et al. 2002): a thin, shocked, two-scale perturbed layer of high
  entropy in a near-uniform background; its transfer function is far more
  transparent (no early termination);
- ``turbulence``: a STAND-IN for the rotating stratified turbulence
  temperature field (JHTDB): a stable vertical gradient plus fluctuations
  summed over octaves whose amplitudes fall as k^(-1/3) per octave, i.e. a
  Kolmogorov-like E(k) ~ k^(-5/3) spectrum over the octaves resolved.

The stand-ins have the character of the originals (opacity structure, how much
early termination helps), not their values; the raw importer
(``miniapp-inputs raw``) reads the real volumes where one has them.

Layout written (one of the two block layouts ``miniapp.volume`` reads): a folder
``DIR/NAME/`` with one HDF5 file per block, ``NAME-b00000.h5`` ..., each
holding ``/data`` (float32, shape (nz, ny, nx) of the block) with ``extent``
[x0, x1, y0, y1, z0, z1] (inclusive vertices; neighbours share a plane),
``dims``, ``origin`` and ``spacing``; a block file is written by the rank that
owns it under a temporary name and renamed, in z-slabs of bounded memory, so a
2048^3 set never sits in one process. ``manifest.json`` (written last, by
rank 0) marks the set complete; ``scene.toml`` beside it renders it. A set
regenerated for another description loses its old block files first (the
reader's glob would take them).

No printing here.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .decomposition import split_axis
from .errors import MiniappError
from .inputs import improved_noise, permutation

KINDS = ("perlin", "rayleigh-taylor", "richtmyer-meshkov", "turbulence")
# The knobs each kind reads (field_values), beside kind, dims, blocks and seed.
KNOBS = {"perlin": ("octaves", "frequency"),
         "rayleigh-taylor": ("frequency", "amplitude", "width", "octaves"),
         "richtmyer-meshkov": ("frequency", "amplitude", "thickness"),
         "turbulence": ("frequency", "octaves", "stratification")}
_FIELDS = ("kind", "dims", "blocks", "seed")
_SLAB_VOXELS = 1 << 21           # voxels per generated slab (~300 MiB peak working memory)
FORMAT_VERSION = 1


class DatasetError(MiniappError):
    """A data set description is wrong or a generated set is incomplete."""


@dataclass(frozen=True)
class DatasetSpec:
    name: str
    kind: str
    dims: tuple[int, int, int]
    seed: int = 1
    blocks: tuple[int, int, int] = (2, 2, 2)      # block files per axis
    params: dict = field(default_factory=dict)     # kind-specific knobs (see _field)

    @staticmethod
    def from_table(name: str, t: dict) -> "DatasetSpec":
        kind = t.get("kind", name)
        if kind not in KINDS:
            raise DatasetError(f"dataset {name}: kind must be one of {', '.join(KINDS)}, got {kind!r}")
        try:
            dims = tuple(int(x) for x in t["dims"])
            blocks = tuple(int(x) for x in t.get("blocks", (2, 2, 2)))
            seed = int(t.get("seed", 1))
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"dataset {name}: needs dims = [nx, ny, nz] (and integer "
                               f"seed, blocks): {e}") from None
        if len(dims) != 3 or min(dims) < 2 or len(blocks) != 3 or min(blocks) < 1:
            raise DatasetError(f"dataset {name}: dims must be 3 integers >= 2 and blocks 3 "
                               f"integers >= 1, got {list(dims)} and {list(blocks)}")
        for a in range(3):
            if blocks[a] > dims[a] - 1:
                raise DatasetError(f"dataset {name}: {blocks[a]} blocks along an axis of "
                                   f"{dims[a]} vertices")
        params = {k: v for k, v in t.items() if k not in _FIELDS}
        # A typo (block, octave) would otherwise be a knob nothing reads.
        bad = sorted(set(params) - set(KNOBS[kind]))
        if bad:
            raise DatasetError(f"dataset {name}: unknown field(s) {', '.join(bad)} (known for "
                               f"{kind}: {', '.join(_FIELDS + KNOBS[kind])})")
        return DatasetSpec(name, kind, dims, seed, blocks, params)

    @property
    def nblocks(self) -> int:
        return int(np.prod(self.blocks))

    def digest(self) -> str:
        d = asdict(self)
        d["format"] = FORMAT_VERSION
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- fields

def _fbm(p, x, y, z, octaves, gain, lacunarity=2.0):
    """Sum of improved-noise octaves (amplitude gain**k, frequency lacunarity**k)."""
    out = 0.0
    for k in range(octaves):
        f = lacunarity ** k
        out = out + gain ** k * improved_noise(p, x * f, y * f, z * f)
    return out


def field_values(spec: DatasetSpec, lo, hi) -> np.ndarray:
    """The data set's values at global vertices lo..hi (x, y, z inclusive):
    float64 of shape (hi_z-lo_z+1, hi_y-lo_y+1, hi_x-lo_x+1), in [0, 1]."""
    nx, ny, nz = spec.dims
    ix, iy, iz = (np.arange(lo[a], hi[a] + 1, dtype=np.float64) for a in range(3))
    span = max(nx, ny, nz) - 1
    prm = spec.params
    p = permutation(spec.seed)
    if spec.kind == "perlin":
        # Exactly miniapp.inputs.perlin (same octave sum, map and clip), per block.
        octaves = int(prm.get("octaves", 4))
        frequency = float(prm.get("frequency", 4.0))
        total = 0.0
        for k in range(octaves):
            f = frequency * 2.0 ** k / span
            total = total + 0.5 ** k * improved_noise(p, ix * f, iy * f, iz * f)
        return np.clip(0.5 * (total + 1.0), 0.0, 1.0) * np.ones((len(iz), len(iy), len(ix)))
    # Normalised coordinates in [0, 1] on the longest axis (isotropic lattice).
    X, Y = ix / span, iy / span
    Z = iz / span
    zc = 0.5 * (nz - 1) / span                     # the mid height
    Zg = Z.reshape(-1, 1, 1)
    if spec.kind == "rayleigh-taylor":
        # Heavy (1) over light (0); the interface height displaced by multi-mode noise.
        f0 = float(prm.get("frequency", 3.0))
        amp = float(prm.get("amplitude", 0.16)) * (nz - 1) / span
        width = float(prm.get("width", 0.02)) * (nz - 1) / span
        n = _fbm(p, X * f0, Y * f0, Z * f0, octaves=int(prm.get("octaves", 5)), gain=0.55)
        s = (Zg - zc - amp * n) / width
        return np.clip(0.5 + 0.5 * np.tanh(s), 0.0, 1.0)
    if spec.kind == "richtmyer-meshkov":
        # A thin high-entropy layer: a large-scale and a small-scale perturbation.
        f0 = float(prm.get("frequency", 2.0))
        amp = float(prm.get("amplitude", 0.10)) * (nz - 1) / span
        thick = float(prm.get("thickness", 0.06)) * (nz - 1) / span
        big = improved_noise(p, X * f0, Y * f0, np.zeros(1)).reshape(1, len(iy), len(ix))
        small = _fbm(p, X * 6 * f0, Y * 6 * f0, Z * 6 * f0, octaves=3, gain=0.5)
        d = (Zg - zc - amp * big - 0.3 * amp * small) / thick
        layer = np.exp(-d * d)
        return np.clip(0.15 + 0.85 * layer * (0.75 + 0.25 * small), 0.0, 1.0)
    if spec.kind == "turbulence":
        # Stable stratification (a vertical gradient) plus Kolmogorov-like fluctuations.
        f0 = float(prm.get("frequency", 2.0))
        octaves = int(prm.get("octaves", 6))
        gain = 2.0 ** (-1.0 / 3.0)                # amplitude per octave: E(k) ~ k^-5/3
        n = _fbm(p, X * f0, Y * f0, Z * f0, octaves=octaves, gain=gain)
        norm = sum(gain ** k for k in range(octaves))
        strat = float(prm.get("stratification", 0.35))
        return np.clip(0.5 + strat * (Zg / max(2 * zc, 1e-9) - 0.5) + 0.45 * n / norm * 1.6,
                       0.0, 1.0)
    raise DatasetError(f"dataset {spec.name}: unknown kind {spec.kind!r}")


# ----------------------------------------------------------------------------- scenes
# A transfer function per kind, in the spirit of the paper's renderings: Perlin
# opaque enough for early termination to matter, RM transparent.
TRANSFER_FUNCTIONS = {
    "perlin": [[0.00, 0.0, 0.0, 0.0, 0.0], [0.50, 0.10, 0.30, 0.80, 0.0],
               [0.58, 0.20, 0.60, 0.90, 0.35], [0.66, 0.95, 0.80, 0.30, 0.85],
               [1.00, 1.00, 0.30, 0.10, 1.0]],
    "rayleigh-taylor": [[0.00, 0.0, 0.0, 0.0, 0.0], [0.30, 0.20, 0.40, 0.90, 0.0],
                        [0.50, 0.90, 0.90, 0.80, 0.40], [0.70, 0.95, 0.50, 0.20, 0.60],
                        [1.00, 0.80, 0.20, 0.10, 0.70]],
    "richtmyer-meshkov": [[0.00, 0.0, 0.0, 0.0, 0.0], [0.25, 0.20, 0.30, 0.80, 0.0],
                          [0.50, 0.30, 0.70, 0.90, 0.02], [0.80, 0.95, 0.85, 0.40, 0.05],
                          [1.00, 1.00, 0.40, 0.20, 0.08]],
    "turbulence": [[0.00, 0.0, 0.0, 0.0, 0.0], [0.35, 0.10, 0.20, 0.70, 0.0],
                   [0.50, 0.30, 0.70, 0.80, 0.10], [0.65, 0.95, 0.70, 0.20, 0.35],
                   [1.00, 0.90, 0.20, 0.10, 0.6]],
}


def scene_table(spec: DatasetSpec, volume_file: str, width: int = 256, height: int = 256) -> dict:
    """A scene (MODEL.md 0) for the data set: camera and light scaled to its box."""
    nx, ny, nz = spec.dims
    c = [(nx - 1) / 2, (ny - 1) / 2, (nz - 1) / 2]
    r = max(nx, ny, nz) - 1
    return {
        "volume": {"file": volume_file, "dataset": "/data"},
        "transfer_function": {"range": [0.0, 1.0], "points": TRANSFER_FUNCTIONS[spec.kind]},
        "camera": {"position": [c[0] + 1.85 * r, c[1] + 1.25 * r, c[2] + 2.15 * r],
                   "look_at": c, "up": [0.0, 1.0, 0.0], "fov": 35.0,
                   "width": int(width), "height": int(height)},
        "render": {"shading": "shadow", "step": 0.5, "ambient": 0.2},
        "light": {"position": [c[0] - 1.45 * r, c[1] + 1.7 * r, c[2] - 0.35 * r]},
        "shadow": {"resolution": [32, 32, 32]},
    }


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)                       # a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):           # an inline table: [[light]] arrays come as lists of these
        return "{" + ", ".join(f"{toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {v!r} as TOML")


def toml_key(k: str) -> str:
    """A key as TOML writes it: bare when it may be, else quoted (a dot in a
    bare key would split it into two)."""
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def to_toml(table: dict) -> str:
    """A two-level table (sections of scalars and arrays) as TOML text."""
    lines = []
    for sec, fields in table.items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in fields.items()]
        lines.append("")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- layout

def block_extents(spec: DatasetSpec) -> list[tuple[tuple[int, int, int], tuple[int, int, int]]]:
    """(lo, hi) vertex extents of the block files, x fastest; neighbours share a plane."""
    runs = [split_axis(spec.dims[a], spec.blocks[a]) for a in range(3)]
    out = []
    for (z0, z1) in runs[2]:
        for (y0, y1) in runs[1]:
            for (x0, x1) in runs[0]:
                out.append(((x0, y0, z0), (x1, y1, z1)))
    return out


def folder(root, spec: DatasetSpec) -> Path:
    return Path(root) / spec.name


def pattern(root, spec: DatasetSpec) -> str:
    """The glob the reader takes (``volume.file``)."""
    return str(folder(root, spec) / f"{spec.name}-b*.h5")


def block_file(root, spec: DatasetSpec, i: int) -> Path:
    return folder(root, spec) / f"{spec.name}-b{i:05d}.h5"


def is_complete(root, spec: DatasetSpec) -> bool:
    """The manifest matches this description and every block file is there."""
    m = folder(root, spec) / "manifest.json"
    try:
        meta = json.loads(m.read_text())
    except (OSError, ValueError):
        return False
    if meta.get("digest") != spec.digest():
        return False
    return all(block_file(root, spec, i).is_file() for i in range(spec.nblocks))


def write_block(root, spec: DatasetSpec, i: int, slab_voxels: int = _SLAB_VOXELS) -> Path:
    """Generate and write block i in z-slabs (temporary name, then rename)."""
    import h5py
    lo, hi = block_extents(spec)[i]
    shape = tuple(hi[a] - lo[a] + 1 for a in (2, 1, 0))
    path = block_file(root, spec, i)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    step = max(1, slab_voxels // (shape[1] * shape[2]))
    try:
        with h5py.File(tmp, "w") as f:
            ds = f.create_dataset("data", shape=shape, dtype="float32")
            ds.attrs["extent"] = np.array([v for a in range(3) for v in (lo[a], hi[a])], dtype=np.int64)
            ds.attrs["dims"] = np.array(spec.dims, dtype=np.int64)
            ds.attrs["origin"] = np.zeros(3)
            ds.attrs["spacing"] = np.ones(3)
            ds.attrs["kind"] = spec.kind
            ds.attrs["stand_in"] = spec.kind != "perlin"
            ds.attrs["rank_block"] = i
            for z0 in range(lo[2], hi[2] + 1, step):
                z1 = min(z0 + step - 1, hi[2])
                ds[z0 - lo[2]:z1 - lo[2] + 1] = field_values(
                    spec, (lo[0], lo[1], z0), (hi[0], hi[1], z1)).astype(np.float32)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def generate(root, spec: DatasetSpec, comm=None, width: int = 256, height: int = 256) -> dict:
    """Generate the data set under ``root`` on every rank of ``comm`` (block i is
    written by rank i mod size; None: one process writes all). Skips a complete
    set. Returns {"written": blocks this rank wrote, "skipped": bool}."""
    rank, size = (comm.rank, comm.size) if comm is not None else (0, 1)
    done = is_complete(root, spec)
    if done:
        return {"written": 0, "skipped": True}
    d = folder(root, spec)
    if rank == 0:
        d.mkdir(parents=True, exist_ok=True)
        (d / "manifest.json").unlink(missing_ok=True)
        # The old set's block files go too: the reader globs NAME-b*.h5, so one
        # left from a set of more blocks would overlap the new ones.
        for old in d.glob(f"{spec.name}-b*.h5"):
            if re.fullmatch(rf"{re.escape(spec.name)}-b\d+\.h5", old.name):
                old.unlink()
    if comm is not None:
        comm.Barrier()
    written, error = 0, None
    try:
        for i in range(rank, spec.nblocks, size):
            write_block(root, spec, i)
            written += 1
    except (OSError, ValueError) as e:          # every rank learns of one rank's failure
        error = f"rank {rank}: {e}"
    errors = comm.allgather(error) if comm is not None else [error]
    errors = [e for e in errors if e]
    if errors:
        raise DatasetError(f"{d}: generation failed: {errors[0]}")
    if rank == 0:
        scene = scene_table(spec, f"{spec.name}-b*.h5", width, height)
        (d / "scene.toml").write_text(
            f"# Scene for the sweep data set {spec.name} ({spec.kind}"
            f"{', a STAND-IN for the paper' + chr(39) + 's field' if spec.kind != 'perlin' else ''}),"
            f" written by miniapp.datasets.\n" + to_toml(scene))
        meta = {"digest": spec.digest(), **asdict(spec), "stand_in": spec.kind != "perlin",
                "pattern": f"{spec.name}-b*.h5", "dataset": "/data"}
        tmp = d / "manifest.json.tmp"
        tmp.write_text(json.dumps(meta, indent=1))
        os.replace(tmp, d / "manifest.json")
    if comm is not None:
        comm.Barrier()
    return {"written": written, "skipped": False}


def nbytes(spec: DatasetSpec) -> int:
    return 4 * int(np.prod(spec.dims))


def describe(spec: DatasetSpec) -> str:
    tag = "" if spec.kind == "perlin" else " (stand-in)"
    return (f"{spec.name}: {spec.kind}{tag} {'x'.join(map(str, spec.dims))}, "
            f"{spec.nblocks} block files, {nbytes(spec) / 2**30:.2f} GiB float32")


def fmt_bytes(n: float) -> str:
    for unit, s in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= s:
            return f"{n / s:.1f} {unit}"
    return f"{int(n)} B"


__all__ = ["KINDS", "DatasetSpec", "DatasetError", "field_values", "generate", "is_complete",
           "pattern", "folder", "scene_table", "to_toml", "block_extents", "describe",
          ]
