"""miniapp.inputs and miniapp-inputs: Perlin noise, raw import, block splitting."""

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from miniapp import inputs
from miniapp import volume as io
from miniapp.decomposition import decompose
from miniapp.drivers.inputs import main
from miniapp.errors import InputError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- Perlin

def _ref_noise(p, x, y, z):
    """Ken Perlin's reference ImprovedNoise.noise (2002), line by line."""
    def fade(t): return t * t * t * (t * (t * 6 - 15) + 10)
    def lerp(t, a, b): return a + t * (b - a)

    def grad(h, x, y, z):
        h &= 15
        u = x if h < 8 else y
        v = y if h < 4 else (x if h in (12, 14) else z)
        return (u if h & 1 == 0 else -u) + (v if h & 2 == 0 else -v)
    X, Y, Z = int(math.floor(x)) & 255, int(math.floor(y)) & 255, int(math.floor(z)) & 255
    x, y, z = x - math.floor(x), y - math.floor(y), z - math.floor(z)
    u, v, w = fade(x), fade(y), fade(z)
    A = p[X] + Y; AA = p[A] + Z; AB = p[A + 1] + Z
    B = p[X + 1] + Y; BA = p[B] + Z; BB = p[B + 1] + Z
    return lerp(w, lerp(v, lerp(u, grad(p[AA], x, y, z), grad(p[BA], x - 1, y, z)),
                        lerp(u, grad(p[AB], x, y - 1, z), grad(p[BB], x - 1, y - 1, z))),
                lerp(v, lerp(u, grad(p[AA + 1], x, y, z - 1), grad(p[BA + 1], x - 1, y, z - 1)),
                     lerp(u, grad(p[AB + 1], x, y - 1, z - 1), grad(p[BB + 1], x - 1, y - 1, z - 1))))


def test_noise_matches_reference():
    p = inputs.permutation(3)
    assert sorted(p[:256]) == list(range(256)) and np.array_equal(p[:256], p[256:])
    rng = np.random.default_rng(0)
    x, y, z = rng.uniform(0, 300, 7), rng.uniform(0, 300, 5), rng.uniform(0, 300, 4)
    got = inputs.improved_noise(p, x, y, z)
    want = np.array([[[_ref_noise(p, a, b, c) for a in x] for b in y] for c in z])
    np.testing.assert_array_equal(got, want)
    assert np.abs(want).max() > 0.2
    # gradient noise vanishes on the integer lattice
    assert not inputs.improved_noise(p, np.arange(4.0), np.arange(3.0), np.arange(2.0)).any()


def test_perlin_fractal_sum():
    dims, seed = (6, 5, 4), 11
    p = inputs.permutation(seed)
    v = inputs.perlin(dims, seed, octaves=3, frequency=2.5)
    span = max(dims) - 1
    x, y, z = 4, 1, 3
    n = sum(0.5 ** k * _ref_noise(p, *(c * 2.5 * 2 ** k / span for c in (x, y, z)))
            for k in range(3))
    assert v[z, y, x] == pytest.approx(min(max(0.5 * (n + 1), 0), 1), abs=1e-12)


def test_perlin_slabs_bit_identical(tmp_path):
    dims = (13, 11, 17)
    ref = None
    for i, (slab, comp) in enumerate([(None, None), (1, None), (5, "gzip"), (16, "gzip")]):
        p = tmp_path / f"p{i}.h5"
        inputs.write_perlin(p, dims, seed=5, slab=slab, compression=comp)
        with h5py.File(p) as f:
            a = f["data"][()]
            assert tuple(f["data"].attrs["origin"]) == (0, 0, 0)
            assert tuple(f["data"].attrs["spacing"]) == (1, 1, 1)
        assert a.dtype == np.float32 and a.shape == (17, 11, 13)
        if ref is None:
            ref = a
        assert a.tobytes() == ref.tobytes()
    assert np.array_equal(ref, inputs.perlin(dims, 5).astype(np.float32))


def test_perlin_values_and_seeds():
    a = inputs.perlin((24, 20, 16), seed=1)
    b = inputs.perlin((24, 20, 16), seed=2)
    assert a.min() >= 0 and a.max() <= 1 and a.std() > 0.05
    assert np.unique(a).size > a.size // 2
    assert np.abs(a - b).mean() > 0.05
    assert np.array_equal(a, inputs.perlin((24, 20, 16), seed=1))


def test_perlin_dtypes_and_vtkhdf(tmp_path):
    dims = (10, 9, 8)
    f = inputs.perlin(dims, 4)
    i = inputs.write_perlin(tmp_path / "u8.h5", dims, 4, dtype="uint8")
    assert i.dtype == np.uint8
    with h5py.File(tmp_path / "u8.h5") as h:
        assert np.array_equal(h["data"][()], np.round(f * 255).astype(np.uint8))
    i = inputs.write_perlin(tmp_path / "f16.h5", dims, 4, dtype="float16")
    assert i.dtype == np.float16
    i = inputs.write_perlin(tmp_path / "v.h5", dims, 4, fmt="vtkhdf", compression="gzip")
    assert (i.layout, i.dims, i.origin, i.spacing) == ("vtkhdf", dims, (0, 0, 0), (1, 1, 1))
    with h5py.File(tmp_path / "v.h5") as h:
        g = h["VTKHDF"]
        assert g.attrs["Type"] == b"ImageData" and list(g.attrs["WholeExtent"]) == [0, 9, 0, 8, 0, 7]
    got = io.read_extent(tmp_path / "v.h5", "data", (0, 0, 0), (9, 8, 7))
    assert np.array_equal(got, f.astype(np.float32))
    with pytest.raises(InputError, match="dtype"):
        inputs.write_perlin(tmp_path / "x.h5", dims, 4, dtype="int8")
    with pytest.raises(InputError, match="dims"):
        inputs.write_perlin(tmp_path / "x.h5", (10, 1, 8), 4)


def test_default_volume():
    p = REPO / "inputs" / "perlin-64.h5"
    assert p.stat().st_size < 1_000_000
    i = io.volume_info(p, "/data")
    assert (i.dims, i.dtype, i.origin, i.spacing) == ((64, 64, 64), np.float32, (0, 0, 0), (1, 1, 1))
    got = io.read_extent(p, "/data", (0, 0, 0), (63, 63, 63))
    assert np.array_equal(got, inputs.perlin((64, 64, 64), 1).astype(np.float32))


# ----------------------------------------------------------------------------- raw

REAL = ["hydrogen_atom_128x128x128_uint8.raw", "neghip_66x66x66_uint8.raw",
        "nucleon_41x41x41_uint8.raw", "walnut_128x96x114_uint16.raw"]


@pytest.mark.skipif(not DATA.is_dir(), reason=f"real volumes not found: {DATA} is absent "
                    "(expected shared/ beside the repository)")
@pytest.mark.parametrize("name", REAL)
def test_import_real_raw(tmp_path, name):
    raw = DATA / name
    dims, dtype = inputs.parse_raw_name(raw)
    want = np.fromfile(raw, dtype=dtype).reshape(dims[::-1])
    info = inputs.import_raw(raw, tmp_path / "v.h5", slab=7)
    assert (info.dims, info.dtype, info.layout) == (dims, dtype, "dataset")
    with h5py.File(tmp_path / "v.h5") as f:
        assert np.array_equal(f["data"][()], want)
    lo, hi = (3, 5, 7), tuple(d - 2 for d in dims)
    got = io.read_extent(tmp_path / "v.h5", "/data", lo, hi)
    assert np.array_equal(got, want[7:hi[2] + 1, 5:hi[1] + 1, 3:hi[0] + 1].astype(np.float32))


def test_parse_raw_name():
    assert inputs.parse_raw_name("a/b_c_4x5x6_int16.raw") == ((4, 5, 6), np.dtype("<i2"))
    assert inputs.parse_raw_name("x_2x2x2_float64.raw")[1] == np.dtype("<f8")
    for bad in ("volume.raw", "v_4x5_uint8.raw", "v_4x5x6_uint8.bin", "v_4x5x6.raw"):
        with pytest.raises(InputError, match=bad.replace(".", r"\.")):
            inputs.parse_raw_name(bad)
    with pytest.raises(InputError, match="unknown raw data type 'int8'"):
        inputs.parse_raw_name("v_4x5x6_int8.raw")
    with pytest.raises(InputError, match="at least|>= 2"):
        inputs.parse_raw_name("v_4x1x6_uint8.raw")


def test_raw_name_in_upper_case_is_read(tmp_path):
    """A raw file copied from a case-insensitive file system keeps its
    upper-case name (NAME_NXxNYxNZ_DTYPE.RAW): its dims and type come from
    the name as in lower case, and its values are the file's."""
    assert inputs.parse_raw_name("SCAN_4X3X2_UINT16.RAW") == ((4, 3, 2), np.dtype("<u2"))
    data = np.arange(4 * 3 * 2, dtype="<u2").reshape(2, 3, 4)
    raw = tmp_path / "SCAN_4x3x2_UInt16.Raw"
    data.tofile(raw)
    info = io.volume_info(raw, "ignored")
    assert info.dims == (4, 3, 2) and info.layout == "raw"
    np.testing.assert_array_equal(io.read_extent(raw, "ignored", (0, 0, 0), (3, 2, 1)),
                                  data.astype(np.float32))


def test_import_raw_errors_and_options(tmp_path):
    data = np.arange(4 * 3 * 2, dtype="<u2").reshape(2, 3, 4)
    raw = tmp_path / "scan.raw"
    data.tofile(raw)
    with pytest.raises(InputError, match=str(raw)):
        inputs.import_raw(raw, tmp_path / "o.h5")           # badly named, nothing given
    info = inputs.import_raw(raw, tmp_path / "o.h5", dims=(4, 3, 2), dtype="uint16",
                             spacing=(0.5, 1, 2))
    assert info.spacing == (0.5, 1, 2) and info.dtype == np.uint16
    assert np.array_equal(io.read_extent(tmp_path / "o.h5", "/data", (0, 0, 0), (3, 2, 1), dtype=None), data)
    with pytest.raises(InputError, match=f"{raw}.*has 48 bytes.*needs 96"):
        inputs.import_raw(raw, tmp_path / "o.h5", dims=(4, 3, 2), dtype="float32")
    named = tmp_path / "scan_4x3x3_uint16.raw"
    data.tofile(named)
    with pytest.raises(InputError, match="scan_4x3x3_uint16.raw: has 48 bytes"):
        inputs.import_raw(named, tmp_path / "o.h5")
    with pytest.raises(InputError, match="spacing"):
        inputs.import_raw(raw, tmp_path / "o.h5", dims=(4, 3, 2), dtype="uint16", spacing=(1, 0, 1))
    with pytest.raises(InputError, match="no_such_4x3x2_uint8.raw"):
        inputs.import_raw(tmp_path / "no_such_4x3x2_uint8.raw", tmp_path / "o.h5")


# ----------------------------------------------------------------------------- blocks

def test_write_blocks_layouts(tmp_path):
    src = tmp_path / "v.h5"
    inputs.write_perlin(src, (11, 9, 7), 2, dtype="uint8")
    full = io.read_extent(src, "/data", (0, 0, 0), (10, 8, 6), dtype=None)
    dec = decompose((11, 9, 7), 12, (0, 0, 0), (1, 1, 1), blocks=(3, 2, 2), ghost=0)
    path, ds = inputs.write_blocks(src, "/data", tmp_path / "b.h5", blocks=(3, 2, 2))
    assert (path, ds) == (str(tmp_path / "b.h5"), "/data")
    with h5py.File(path) as f:
        g = f["data"]
        assert list(g.attrs["dims"]) == [11, 9, 7] and len(g) == 12
        for b in dec.blocks:
            d = g[f"block_{b.rank:05d}"]
            assert list(d.attrs["extent"]) == [b.lo[0], b.hi[0], b.lo[1], b.hi[1], b.lo[2], b.hi[2]]
            assert d.dtype == np.uint8
    for per in (tmp_path / "dir", str(tmp_path / "pat" / "r{rank}.h5")):
        path, ds = inputs.write_blocks(src, "/data", per, blocks=(3, 2, 2), per_file=True)
        assert len(list(Path(path).parent.glob("*.h5"))) == 12
        info = io.volume_info(path, ds)
        assert (info.layout, info.dims, info.dtype) == ("blocks", (11, 9, 7), np.uint8)
        assert np.array_equal(io.read_extent(path, ds, (0, 0, 0), (10, 8, 6), dtype=None), full)
    # a second split with fewer blocks into the same folder would mix with the first
    with pytest.raises(InputError, match="other file"):
        inputs.write_blocks(src, "/data", tmp_path / "dir", blocks=(1, 1, 2), per_file=True)
    with pytest.raises(InputError, match="overwrite"):
        inputs.write_blocks(src, "/data", src, blocks=(1, 1, 2))


# ----------------------------------------------------------------------------- driver

def test_driver(tmp_path, capsys):
    out = tmp_path / "p.h5"
    assert main(["perlin", "--dims", "8", "8", "6", "--seed", "3", "-o", str(out), "--gzip"]) == 0
    assert main(["split", str(out), "--blocks", "2", "1", "1", "-o", str(tmp_path / "b.h5")]) == 0
    assert main(["info", str(tmp_path / "b.h5"), "--dataset", "/data"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"wrote {out}") and "8x8x6" in lines[0]
    assert lines[1].startswith("wrote 2 blocks")
    assert "blocks" in lines[2] and "8 x 8 x 6" in lines[3]
    assert main(["info", str(tmp_path / "none.h5")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "none.h5" in err[0]
