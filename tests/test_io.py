"""miniapp.volume: every layout reads the same vertices; every bad input is one clear error."""

import dataclasses
import re

import h5py
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from miniapp import volume as io
from miniapp.volume import hdf5
from miniapp.errors import InputError
from miniapp.inputs import write_blocks

NX, NY, NZ = 9, 7, 6


def volume(dtype=np.float32):
    rng = np.random.default_rng(7)
    v = rng.random((NZ, NY, NX)).astype(dtype)
    if v.dtype.kind == "f":
        v[1, 2, 3], v[4, 5, 6], v[0, 0, 0] = np.nan, np.inf, -np.inf
    return v


def write_dataset(path, v, name="/data", **attrs):
    with h5py.File(path, "w") as f:
        ds = f.create_dataset(name, data=v)
        for k, a in attrs.items():
            ds.attrs[k] = a
    return path


def write_vtkhdf(path, v, kind=np.bytes_("ImageData"), extent_lo=(0, 0, 0),
                 origin=(1.0, 2.0, 3.0), spacing=(0.5, 0.25, 2.0), where="PointData", **extra):
    nz, ny, nx = v.shape
    x0, y0, z0 = extent_lo
    with h5py.File(path, "w") as f:
        g = f.create_group("VTKHDF")
        g.attrs["Version"] = [2, 0]
        g.attrs["Type"] = kind
        g.attrs["WholeExtent"] = [x0, x0 + nx - 1, y0, y0 + ny - 1, z0, z0 + nz - 1]
        g.attrs["Origin"] = origin
        g.attrs["Spacing"] = spacing
        for k, a in extra.items():
            g.attrs[k] = a
        g.create_group(where).create_dataset("data", data=v)
    return path


def write_group(path, v, extents, dims=(NX, NY, NZ), **attrs):
    """Blocks in one file; extents are (x0, x1, y0, y1, z0, z1) inclusive."""
    with h5py.File(path, "w") as f:
        g = f.create_group("data")
        g.attrs["dims"] = dims
        for k, a in attrs.items():
            g.attrs[k] = a
        for i, e in enumerate(extents):
            x0, x1, y0, y1, z0, z1 = e
            ds = g.create_dataset(f"b{i}", data=v[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1])
            ds.attrs["extent"] = e
    return path


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    """The same volume in every layout: name -> (path, dataset)."""
    d = tmp_path_factory.mktemp("layouts")
    v = volume()
    plain = write_dataset(d / "plain.h5", v)
    out = {"dataset": (plain, "/data"),
           "vtkhdf": (write_vtkhdf(d / "vtk.h5", v), "data"),
           "blocks-group": write_blocks(plain, "/data", d / "blocks.h5", blocks=(2, 3, 2)),
           "blocks-files": write_blocks(plain, "/data", d / "parts" / "p_{rank:02d}.h5",
                                        blocks=(3, 2, 1), per_file=True),
           # blocks that share no vertex planes are a valid tiling too
           "blocks-disjoint": (write_group(d / "disjoint.h5", v,
                                           [(0, 3, 0, 6, 0, 5), (4, 8, 0, 2, 0, 5),
                                            (4, 8, 3, 6, 0, 5)]), "/data")}
    return v, out


BOXES = [((0, 0, 0), (NX - 1, NY - 1, NZ - 1)), ((3, 2, 1), (3, 2, 1)),
         ((1, 0, 2), (7, 6, 4)), ((4, 3, 0), (8, 6, 5)), ((0, 3, 2), (4, 3, 3))]


@pytest.mark.parametrize("layout", ["dataset", "vtkhdf", "blocks-group", "blocks-files",
                                    "blocks-disjoint"])
def test_read_extent_equals_slice(layouts, layout):
    v, out = layouts
    path, ds = out[layout]
    info = io.volume_info(path, ds)
    assert info.dims == (NX, NY, NZ)
    assert info.layout == layout.split("-")[0]
    assert info.dtype == np.float32
    for lo, hi in BOXES:
        got = io.read_extent(path, ds, lo, hi)
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, v[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1])


@settings(max_examples=25, deadline=None)
@given(data=st.data())
def test_read_extent_random_boxes_blocks(layouts, data):
    v, out = layouts
    lo = [data.draw(st.integers(0, n - 1)) for n in (NX, NY, NZ)]
    hi = [data.draw(st.integers(lo[a], n - 1)) for a, n in enumerate((NX, NY, NZ))]
    want = v[lo[2]:hi[2] + 1, lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
    for name in ("blocks-group", "blocks-files"):
        np.testing.assert_array_equal(io.read_extent(*out[name], lo, hi), want)


def test_reads_are_hyperslabs(layouts, monkeypatch):
    v, out = layouts
    seen = []
    orig, orig_direct = h5py.Dataset.__getitem__, h5py.Dataset.read_direct

    def spy(self, sel, *a, **k):
        r = orig(self, sel, *a, **k)
        seen.append((self.shape, r.shape))
        return r

    def spy_direct(self, dest, source_sel=None, dest_sel=None):      # the stored type's read
        orig_direct(self, dest, source_sel, dest_sel)
        seen.append((self.shape, tuple(s.stop - s.start for s in source_sel)))
    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy)
    monkeypatch.setattr(h5py.Dataset, "read_direct", spy_direct)
    io.read_extent(*out["dataset"], (1, 0, 2), (7, 6, 4))
    assert seen == [((NZ, NY, NX), (3, 7, 7))]
    seen.clear()
    io.read_extent(*out["blocks-group"], (0, 0, 0), (1, 1, 1))   # inside the first block
    assert seen == [((3, 3, 5), (2, 2, 2))]


def test_conversion_and_nonfinite(tmp_path):
    u = np.random.default_rng(1).integers(0, 60000, (NZ, NY, NX)).astype(np.uint16)
    p = write_dataset(tmp_path / "u16.h5", u)
    assert io.volume_info(p, "/data").dtype == np.uint16
    got = io.read_extent(p, "/data", (0, 0, 0), (NX - 1, NY - 1, NZ - 1))
    assert got.dtype == np.float32 and np.array_equal(got, u.astype(np.float32))
    np.testing.assert_array_equal(io.read_extent(p, "/data", (0, 0, 0), (1, 1, 1), dtype=None),
                                  u[:2, :2, :2])
    f = volume(np.float64)
    f[2, 2, 2] = 1e300                                      # overflows float32 to inf
    p = write_dataset(tmp_path / "f64.h5", f)
    got = io.read_extent(p, "/data", (0, 0, 0), (NX - 1, NY - 1, NZ - 1))
    assert io.count_nonfinite(got) == 4 and np.isnan(got[1, 2, 3]) and got[2, 2, 2] == np.inf
    assert io.count_nonfinite(np.arange(5)) == 0


def test_origin_spacing_resolution(tmp_path):
    v = volume()
    p = tmp_path / "g.h5"
    with h5py.File(p, "w") as f:
        f.attrs["origin"], f.attrs["spacing"] = (9.0, 9.0, 9.0), (2.0, 3.0, 4.0)
        f.create_dataset("both", data=v).attrs.update(origin=(1, 2, 3), spacing=(0.5, 0.5, 1))
        f.create_dataset("origin_only", data=v).attrs["origin"] = (1, 2, 3)
        f.create_dataset("g/plain", data=v)
    i = io.volume_info(p, "/both")
    assert (i.origin, i.spacing) == ((1, 2, 3), (0.5, 0.5, 1))
    i = io.volume_info(p, "origin_only")
    assert (i.origin, i.spacing) == ((1, 2, 3), (2, 3, 4))        # spacing from the root
    i = io.volume_info(p, "/g/plain")
    assert (i.origin, i.spacing) == ((9, 9, 9), (2, 3, 4))
    q = write_dataset(tmp_path / "bare.h5", v)
    i = io.volume_info(q, "/data")
    assert (i.origin, i.spacing, i.layout) == ((0, 0, 0), (1, 1, 1), "dataset")
    # block group: the group's attributes, else the root's
    b = write_group(tmp_path / "b.h5", v, [(0, 8, 0, 6, 0, 5)], spacing=(2, 2, 2))
    assert io.volume_info(b, "/data").spacing == (2, 2, 2)


def test_vtkhdf_geometry_and_names(tmp_path):
    v = volume()
    p = write_vtkhdf(tmp_path / "v.h5", v, extent_lo=(2, 0, 1))
    for name in ("data", "/data", "/VTKHDF/PointData/data"):
        i = io.volume_info(p, name)
        assert i.layout == "vtkhdf" and i.dims == (NX, NY, NZ)
        assert i.origin == (1.0 + 2 * 0.5, 2.0, 3.0 + 1 * 2.0) and i.spacing == (0.5, 0.25, 2.0)
    q = write_vtkhdf(tmp_path / "s.h5", v, kind="ImageData")          # variable-length str
    np.testing.assert_array_equal(io.read_extent(q, "data", (1, 1, 1), (2, 3, 4)), v[1:5, 1:4, 1:3])


def _raises(path, *match):
    """pytest.raises for an InputError whose message names `path` and each of `match`."""
    class Ctx:
        def __enter__(self):
            self.cm = pytest.raises(InputError)
            self.info = self.cm.__enter__()
            return self.info

        def __exit__(self, *exc):
            r = self.cm.__exit__(*exc)
            msg = str(self.info.value)
            assert str(path) in msg and "\n" not in msg, msg
            for m in match:
                assert re.search(m, msg), (m, msg)
            return r
    return Ctx()


def test_file_errors(tmp_path):
    with _raises(tmp_path / "none.h5", "no such file"):
        io.volume_info(tmp_path / "none.h5", "/data")
    bad = tmp_path / "text.h5"
    bad.write_text("not hdf5\n")
    with _raises(bad, "not a readable HDF5"):
        io.volume_info(bad, "/data")
    with _raises(tmp_path, "folder"):
        io.volume_info(tmp_path, "/data")
    with _raises(tmp_path / "x_*.h5", "no file matches"):
        io.volume_info(tmp_path / "x_*.h5", "/data")


def test_array_errors(tmp_path):
    p = tmp_path / "a.h5"
    with h5py.File(p, "w") as f:
        f["vol"] = volume()
        f["flat"] = np.zeros((4, 4))
        f["four"] = np.zeros((2, 2, 2, 2))
        f["bool"] = np.zeros((3, 3, 3), bool)
        f["cplx"] = np.zeros((3, 3, 3), complex)
        f["str"] = np.full((3, 3, 3), b"ab")
        f["comp"] = np.zeros((3, 3, 3), dtype=[("a", "f4"), ("b", "i4")])
        f["thin"] = np.zeros((3, 1, 3), np.float32)
    with _raises(p, "no dataset '/missing'", "/vol"):
        io.volume_info(p, "/missing")
    for name in ("flat", "four"):
        with _raises(p, "3-D"):
            io.volume_info(p, name)
    for name in ("bool", "cplx", "str", "comp"):
        with _raises(p, "real integer or floating"):
            io.volume_info(p, name)
    with _raises(p, "at least 2 vertices"):
        io.volume_info(p, "thin")
    with _raises(p, "outside the volume"):
        io.read_extent(p, "vol", (0, 0, 0), (NX, 1, 1))
    with _raises(p, "outside the volume"):
        io.read_extent(p, "vol", (2, 0, 0), (1, 1, 1))


def test_vtkhdf_errors(tmp_path):
    v = volume()
    p = write_vtkhdf(tmp_path / "ug.h5", v, kind=np.bytes_("UnstructuredGrid"))
    with _raises(p, "UnstructuredGrid", "only VTKHDF ImageData"):
        io.volume_info(p, "data")
    p = write_vtkhdf(tmp_path / "cell.h5", v, where="CellData")
    with _raises(p, "CellData"):
        io.volume_info(p, "data")
    p = write_vtkhdf(tmp_path / "v.h5", v)
    with _raises(p, "no PointData array 'other'", "data"):
        io.volume_info(p, "other")
    p = write_vtkhdf(tmp_path / "rot.h5", v, Direction=[0, 1, 0, 1, 0, 0, 0, 0, 1.0])
    with _raises(p, "Direction"):
        io.volume_info(p, "data")
    p = write_vtkhdf(tmp_path / "neg.h5", v, spacing=(1, -1, 1))
    with _raises(p, "Spacing"):
        io.volume_info(p, "data")
    p = tmp_path / "ext.h5"
    write_vtkhdf(p, v)
    with h5py.File(p, "a") as f:
        f["VTKHDF"].attrs["WholeExtent"] = [0, NX, 0, NY - 1, 0, NZ - 1]
    with _raises(p, "WholeExtent"):
        io.volume_info(p, "data")


def test_block_gap_and_overlap(tmp_path):
    v = volume()
    full = [(0, 4, 0, 6, 0, 5), (4, 8, 0, 3, 0, 5), (4, 8, 3, 6, 0, 5)]
    io.volume_info(write_group(tmp_path / "ok.h5", v, full), "/data")
    p = write_group(tmp_path / "gap.h5", v, full[:2])
    with _raises(p, "gap", r"x 5\.\.8, y 4\.\.6, z 0\.\.5", "b0", "b1", "72 vertices"):
        io.volume_info(p, "/data")
    with _raises(p, "gap"):
        io.read_extent(p, "/data", (0, 0, 0), (1, 1, 1))
    p = write_group(tmp_path / "hole.h5", v, [(0, 2, 0, 6, 0, 5), (4, 8, 0, 6, 0, 5)])
    with _raises(p, "gap", r"x 3\.\.3"):
        io.volume_info(p, "/data")
    p = write_group(tmp_path / "over.h5", v, [(0, 5, 0, 6, 0, 5), (4, 8, 0, 6, 0, 5)])
    with _raises(p, "overlap", "b0", "b1", r"x 4\.\.5"):
        io.volume_info(p, "/data")
    p = write_group(tmp_path / "dup.h5", v, full + [full[1]])
    with _raises(p, "overlap", "b1", "b3"):
        io.volume_info(p, "/data")
    # an edge or a corner shared by more than two blocks is not an overlap
    quads = [(x0, x1, y0, y1, 0, 5) for x0, x1 in ((0, 4), (4, 8)) for y0, y1 in ((0, 3), (3, 6))]
    io.volume_info(write_group(tmp_path / "quads.h5", v, quads), "/data")


def test_block_extent_errors(tmp_path):
    v = volume()
    p = write_group(tmp_path / "out.h5", v, [(0, 8, 0, 6, 0, 5)], dims=(8, 7, 6))
    with _raises(p, "outside the volume", "/data/b0"):
        io.volume_info(p, "/data")
    p = tmp_path / "shape.h5"
    write_group(p, v, [(0, 8, 0, 6, 0, 5)])
    with h5py.File(p, "a") as f:
        f["data/b0"].attrs["extent"] = [0, 7, 0, 6, 0, 5]
    with _raises(p, "shape"):
        io.volume_info(p, "/data")
    p = tmp_path / "nodims.h5"
    with h5py.File(p, "w") as f:
        f.create_group("data")
    with _raises(p, "group", "dims"):
        io.volume_info(p, "/data")
    p = tmp_path / "empty.h5"
    with h5py.File(p, "w") as f:
        f.create_group("data").attrs["dims"] = (NX, NY, NZ)
    with _raises(p, "no datasets"):
        io.volume_info(p, "/data")
    p = tmp_path / "stray.h5"                     # a dataset without an extent beside the blocks
    write_group(p, v, [(0, 7, 0, 6, 0, 5)])
    with h5py.File(p, "a") as f:
        f["data/mask"] = np.zeros((NZ, NY, NX), np.float32)
    with _raises(p, "/data/mask", "no 'extent' attribute"):
        io.volume_info(p, "/data")


def test_block_files_errors(tmp_path, layouts):
    v, _ = layouts
    plain = write_dataset(tmp_path / "plain.h5", v)
    pattern, ds = write_blocks(plain, "/data", tmp_path / "parts", blocks=(2, 1, 1), per_file=True)
    first = sorted((tmp_path / "parts").iterdir())[0]
    with _raises(first, "gap", r"x 5\.\.8"):                 # one block file alone
        io.volume_info(first, ds)
    with _raises("block_0000[0]*.h5", "gap"):
        io.read_extent(first.parent / "block_0000[0]*.h5", ds, (0, 0, 0), (1, 1, 1))
    with h5py.File(first, "a") as f:
        f["data"].attrs["dims"] = (NX, NY, NZ + 1)
    with _raises(tmp_path / "parts", "differ"):
        io.volume_info(pattern, ds)
    with h5py.File(first, "a") as f:
        del f["data"].attrs["extent"]
    with _raises(first, "extent"):
        io.volume_info(pattern, ds)
    with _raises(first, "no dataset '/other'"):
        io.volume_info(pattern, "/other")


@pytest.mark.parametrize("blocks", [(1, 1, 1), (3, 2, 4), (5, 1, 2), (2, 6, 1)])
def test_coverage_of_decompositions(blocks):
    from miniapp.decomposition import decompose
    dims = (11, 9, 7)
    dec = decompose(dims, int(np.prod(blocks)), (0, 0, 0), (1, 1, 1), blocks=blocks, ghost=0)
    pieces = [hdf5._Piece("f.h5", f"b{b.rank}", b.lo, b.hi) for b in dec.blocks]
    hdf5._check_coverage("f.h5", dims, pieces, True)
    if len(pieces) > 1:
        with pytest.raises(InputError, match="gap"):
            hdf5._check_coverage("f.h5", dims, pieces[1:], True)
        b = dec.blocks[0]
        grown = hdf5._Piece("f.h5", "b0", b.lo, tuple(min(h + 1, n - 1) for h, n in zip(b.hi, dims)))
        with pytest.raises(InputError, match="b0.*overlap|overlap.*b0"):
            hdf5._check_coverage("f.h5", dims, [grown] + pieces[1:], True)


def test_raw_file_read_in_place_matches_fromfile():
    """A .raw path in the Open SciVis naming is read through a memory map."""
    from conftest import SHARED_DATA
    raw = SHARED_DATA / "nucleon_41x41x41_uint8.raw"
    if not raw.exists():
        pytest.skip(f"shared data folder {SHARED_DATA} is absent")
    info = io.volume_info(raw, "ignored")
    assert info.dims == (41, 41, 41) and info.layout == "raw"
    full = np.fromfile(raw, dtype=np.uint8).reshape(41, 41, 41).astype(np.float32)
    part = io.read_extent(raw, "ignored", (3, 5, 7), (20, 30, 40))
    np.testing.assert_array_equal(part, full[7:41, 5:31, 3:21])


@pytest.mark.parametrize("case", ["finite", "nan", "+inf", "-inf", "all nan", "ghosts"])
def test_field_stats_count_and_finite_range(case):
    """pipeline.field_stats: the NaN/Inf count and the finite min and max of
    the owned values (the "auto" range), on one rank, against a count and a
    sort of the values in Python; a ghost layer's values are not owned."""
    from mpi4py import MPI
    from miniapp.decomposition import Block
    from miniapp.pipeline import field_stats
    v = np.random.default_rng(4).normal(size=(NZ, NY, NX)).astype(np.float32)
    if case == "nan":
        v[1, 2, 3] = np.nan
    elif case == "+inf":
        v[2, 3, 4], v[0, 0, 1] = np.inf, np.nan
    elif case == "-inf":
        v[3, 3, 3] = -np.inf
    elif case == "all nan":
        v[:] = np.nan
    block = Block.whole((NX, NY, NZ), (0.0, 0.0, 0.0), (1.0, 1.0, 1.0), v)
    own = v
    if case == "ghosts":         # held one wider than owned on every side: not counted
        v[0], v[-1], v[:, 0], v[:, -1], v[:, :, 0], v[:, :, -1] = 1e9, -1e9, np.nan, np.inf, 5e8, -5e8
        block = dataclasses.replace(block, lo=(1, 1, 1), hi=(NX - 2, NY - 2, NZ - 2))
        own = v[1:-1, 1:-1, 1:-1]
    vals = [float(x) for x in own.ravel()]
    finite = sorted(x for x in vals if np.isfinite(x))
    want = (len(vals) - len(finite), (finite[0], finite[-1]) if finite else (np.inf, -np.inf))
    assert field_stats(MPI.COMM_SELF, block) == want


def test_png_holds_the_linear_bytes_and_no_colour_space_chunk(tmp_path):
    """The PNG's bytes are MODEL.md 7's (clamped, rounded half up, x 255)
    and it carries no sRGB, gAMA, cHRM or iCCP chunk, as VTK's writer: with
    OpenImageIO's default tags a colour-managed reader decoded byte 128 as
    0.216 instead of 0.502."""
    import struct
    from miniapp.output import read_image, write_image
    img = np.zeros((3, 4, 4), np.float32)
    img[..., 0] = [[0.0, 0.5 / 255, 0.502, 1.2]] * 3
    img[..., 1] = 0.25
    img[..., 3] = 1.0
    path = write_image(tmp_path / "x.png", img)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    kinds, i = [], 8
    while i < len(data):
        n, kind = struct.unpack(">I4s", data[i:i + 8])
        kinds.append(kind.decode())
        i += 12 + n
    assert kinds[0] == "IHDR" and kinds[-1] == "IEND" and "IDAT" in kinds
    assert not {"sRGB", "gAMA", "cHRM", "iCCP"} & set(kinds), kinds
    got = np.rint(read_image(path) * 255.0).astype(int)
    assert got.shape == (3, 4, 3)
    assert got[0, :, 0].tolist() == [0, 1, 128, 255] and (got[..., 1] == 64).all()
