"""miniapp.InSitu (issue 10, parts 2-4): a simulation's own blocks, in memory.

- the in situ image on 4 ranks equals miniapp-render's of the same data
  (an HDF5 file) and the same blocks (--blocks 2 2 1), bit for bit, for
  every shading mode, the exchanges and traversals, a camera, light and
  transfer-function change, new values and extents that do not start at 0;
  ranks holding the blocks in another order to float rounding (1e-6);
- reuse and rebuild in viz.timings and viz.built: a camera move computes no
  shadow volume, a light change no upload, a transfer function change no
  upload of the values;
- the ghost layer each rank receives equals the whole volume's slice;
- the bad extents (gap, overlap, not a grid), values on some ranks only,
  values of the wrong shape, a camera change on one rank only: one line, the
  same on every rank, and the next render works;
- decomposition.from_extents against decompose; scenes without [volume];
  `import miniapp` imports neither pyopencl nor mpi4py;
- the example simulation (examples/heat_shadows.py) on 4 ranks.

One launch of the in situ job, one of tests/mpi_job.py for the references,
one of miniapp-render itself, one of the example.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from miniapp import timing
from miniapp.decomposition import decompose, from_extents
from miniapp.errors import DecompositionError, SceneError
from miniapp.scene import load_scene, scene_from_table

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from test_mpi import CUBE, ORIGIN, SPACING, blobs, mpirun, toml_vec, write_scene  # noqa: E402

ROOT = HERE.parent
BIN = Path(sys.executable).parent
BLOCKS = (2, 2, 1)
CAM1 = dict(position=(40.0, 30.0, 45.0), look_at=(9.0, 14.75, 12.4))
CAM2 = (-25.0, 20.0, 35.0)
LIGHT2 = (30.0, -8.0, 4.0)
TF2 = [[0.0, 0.0, 0.0, 0.0, 0.0], [0.3, 0.2, 0.8, 0.4, 0.0], [0.6, 0.9, 0.4, 0.2, 0.4],
       [1.0, 1.0, 1.0, 0.8, 0.95]]
SHIFT = (5, 4, 0)

# The in situ job's renders, in order; every change stays for the next ones.
# REFERENCE[name]: the same render as --set overrides of miniapp-render.
STEPS = [
    ("shadow", {"values": "cube.h5"}),
    ("again", {}),
    ("camera", {"camera": {"position": list(CAM2)}}),
    ("light", {"light": {"position": list(LIGHT2)}}),
    ("tf", {"transfer_function": {"points": TF2}}),
    ("phong", {"change": {"render": {"shading": "phong"}}}),
    ("exact", {"change": {"render": {"shading": "exact"}}}),
    ("none", {"change": {"render": {"shading": "none"}}}),
    ("shadow-back", {"change": {"render": {"shading": "shadow"}}}),
    ("exit-faces", {"change": {"shadow": {"exchange": "exit-faces"}}}),
    ("allgather", {"change": {"shadow": {"exchange": "allgather", "traversal": "all-domains"}}}),
    ("values2", {"values": "cube2.h5"}),
    ("shifted", {"values": "cube.h5", "shift": list(SHIFT)}),
    ("reversed", {"values": "cube.h5", "reverse": True}),
]
_CAM = [f"camera.position={toml_vec(CAM2)}"]
_LIGHT = _CAM + [f"light.position={toml_vec(LIGHT2)}"]
_TF = _LIGHT + [f"transfer_function.points={json.dumps(TF2)}"]
_AG = _TF + ['shadow.exchange="allgather"', 'shadow.traversal="all-domains"']
REFERENCE = {
    "shadow": [], "camera": _CAM, "light": _LIGHT, "tf": _TF,
    "phong": _TF + ['render.shading="phong"'], "exact": _TF + ['render.shading="exact"'],
    "none": _TF + ['render.shading="none"'],
    "exit-faces": _TF + ['shadow.exchange="exit-faces"'],
    "allgather": _AG, "values2": _AG + ['volume.file="cube2.h5"'],
}
# Steps whose image is another step's (the data and scene are the same).
SAME_AS = {"again": "shadow", "shadow-back": "tf", "shifted": "allgather"}

BAD = [
    {"name": "gap", "extents": [[0, 12, 0, 11, 0, 26], [13, 24, 0, 11, 0, 26],
                                [0, 12, 11, 22, 0, 26], [12, 24, 11, 22, 0, 26]]},
    {"name": "gap-with-camera", "camera": {"position": [1.0, 2.0, 3.0]},
     "extents": [[0, 12, 0, 11, 0, 26], [13, 24, 0, 11, 0, 26],
                 [0, 12, 11, 22, 0, 26], [12, 24, 11, 22, 0, 26]]},
    {"name": "overlap", "extents": [[0, 12, 0, 11, 0, 26], [10, 24, 0, 11, 0, 26],
                                    [0, 12, 11, 22, 0, 26], [12, 24, 11, 22, 0, 26]]},
    {"name": "not-a-grid", "extents": [[0, 12, 0, 11, 0, 26], [12, 24, 0, 14, 0, 26],
                                       [0, 12, 11, 22, 0, 26], [12, 24, 14, 22, 0, 26]]},
    {"name": "values-on-some-ranks", "values": "none-on-rank-1"},
    {"name": "wrong-shape", "values": "wrong-shape"},
    {"name": "camera-on-rank-0", "values": "camera-on-rank-0"},
]
BAD_WORDS = {"gap": ["gap", "x 12..13"], "gap-with-camera": ["gap"], "overlap": ["overlap", "rank 0", "rank 1", "x 10..12"],
             "not-a-grid": ["grid of boxes", "rank 1", "y = 11"],
             "values-on-some-ranks": ["rank(s) 1"], "wrong-shape": ["rank 2", "shape"],
             "camera-on-rank-0": ["differs between ranks"]}


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """The in situ job, the references (mpi_job.py) and miniapp-render, 4 ranks each."""
    root = tmp_path_factory.mktemp("insitu")
    with h5py.File(root / "cube.h5", "w") as f:
        f["/data"] = blobs(CUBE, 21, dense_at=(12, 11, 13))
    with h5py.File(root / "cube2.h5", "w") as f:
        f["/data"] = blobs(CUBE, 22)
    scene = write_scene(root / "cube.toml", "cube.h5", light=(-20.0, 40.0, 30.0),
                        shading="shadow", **CAM1)
    plan = {"blocks": BLOCKS, "origin": ORIGIN, "spacing": SPACING,
            "steps": [{"name": n, "call": c} for n, c in STEPS], "bad": BAD,
            "ghost_blocks": [[2, 2, 1], [1, 1, 4], [4, 1, 1], [1, 2, 2]]}
    (root / "plan.json").write_text(json.dumps(plan))
    p = mpirun(4, [sys.executable, HERE / "insitu_job.py", scene, root / "plan.json",
                   "--out", root / "insitu.npz"])
    assert p.returncode == 0, p.stderr + p.stdout
    configs = [{"name": n, "set": s} for n, s in REFERENCE.items()]
    p = mpirun(4, [sys.executable, HERE / "mpi_job.py", scene, "--out", root / "ref.npz",
                   "--blocks", *BLOCKS, "--configs", json.dumps(configs)])
    assert p.returncode == 0, p.stderr + p.stdout
    p = mpirun(4, [BIN / "miniapp-render", scene, "--blocks", *BLOCKS,
                   "--output", root / "cli.npy"])
    assert p.returncode == 0, p.stderr + p.stdout
    d = np.load(root / "insitu.npz")
    return {"insitu": d, "ref": np.load(root / "ref.npz"), "cli": np.load(root / "cli.npy"),
            "steps": json.loads(str(d["__steps__"])), "bad": json.loads(str(d["__bad__"])),
            "ghosts": json.loads(str(d["__ghosts__"]))}


def _bits_equal(a, b) -> bool:
    return a.shape == b.shape and np.array_equal(a.view(np.uint32), b.view(np.uint32))


@pytest.mark.mpi
def test_insitu_equals_miniapp_render_bit_for_bit(job):
    """Every step against the same render by miniapp-render's pipeline, on
    the same blocks; the first also against the miniapp-render command."""
    ins, ref = job["insitu"], job["ref"]
    assert _bits_equal(ins["shadow/image"], job["cli"])
    for name in REFERENCE:
        a, b = ins[f"{name}/image"], ref[f"{name}/image"]
        assert a.shape == (48, 48, 4) and a.dtype == np.float32, name
        assert b[..., 3].max() > 0.2, f"{name}: the reference shows nothing"
        assert _bits_equal(a, b), (f"{name}: {np.count_nonzero(a != b)} values differ, "
                                   f"largest {np.abs(a - b).max():.3g}")
        assert ref[f"{name}/blocks"].tolist() == list(BLOCKS)
    for name, same in SAME_AS.items():
        assert _bits_equal(ins[f"{name}/image"], ins[f"{same}/image"]), name
    # Rank r holding block P-1-r: the same picture; not to the bit, because
    # the all-domains traversal multiplies the domains' factors in rank order
    # (cl/shadow_global.cl), so the float rounding of T differs.
    diff = np.abs(ins["reversed/image"] - ins["allgather/image"]).max()
    assert diff <= 1e-6, diff
    # The changes change the picture (so equality above is not of blank images).
    for a, b in (("shadow", "camera"), ("camera", "light"), ("light", "tf"), ("tf", "phong"),
                 ("phong", "exact"), ("exact", "none"), ("allgather", "values2")):
        assert np.abs(ins[f"{a}/image"] - ins[f"{b}/image"]).max() > 1e-3, (a, b)


def _phases(step: dict, rank: int = None) -> set[str]:
    return {ph for r, ph in step["phases"] if rank is None or r == rank}


@pytest.mark.mpi
def test_reuse_and_rebuild_in_timings(job):
    steps = job["steps"]
    shadow = {"shadow.local", "shadow.exchange", "shadow.global"}
    frame = {"render", "composite", "write", "total"}
    expect = {
        # step: (phases on every rank beyond the frame's, built)
        "shadow": ({"load", "build"} | shadow, ["block", "shadow", "renderer"]),
        "again": (set(), []),
        "camera": (set(), []),
        "light": ({"build"} | shadow, ["shadow", "renderer"]),
        "tf": ({"build"} | shadow, ["occupancy", "shadow", "renderer"]),
        "phong": ({"build"}, ["renderer"]),
        "exact": ({"load", "build"}, ["renderer"]),        # load: the whole volume, gathered
        "none": ({"build"}, ["renderer"]),
        "shadow-back": ({"build"}, ["renderer"]),          # the shadow volume kept
        "exit-faces": ({"build"} | shadow, ["shadow", "renderer"]),
        "values2": ({"load", "build"} | shadow, ["block", "shadow", "renderer"]),
    }
    for name, (extra, built) in expect.items():
        st = steps[name]
        for rank in range(4):
            assert _phases(st, rank) == frame | extra, (name, rank, sorted(_phases(st, rank)))
        assert st["built"] == built, name
        assert st["keys"] == sorted(timing.COLUMNS), name      # rows as in the CSV
        assert st["rows_here"] == 4 * len(frame | extra), name  # every rank's, on every rank


@pytest.mark.mpi
def test_ghost_layers_equal_the_whole_volume(job):
    assert job["ghosts"] == {k: [True] * 4 for k in ("2x2x1", "1x1x4", "4x1x1", "1x2x2")}


@pytest.mark.mpi
def test_bad_extents_one_line_on_every_rank(job):
    for case in BAD:
        msgs = job["bad"][case["name"]]
        assert len(msgs) == 4 and msgs[0] is not None, case["name"]
        assert all(m == msgs[0] for m in msgs), msgs
        assert "\n" not in msgs[0]
        for w in BAD_WORDS[case["name"]]:
            assert w in msgs[0], (case["name"], msgs[0])
    # The state survives (the data, and the scene: a refused call's camera
    # change is not kept): render() after them is the last good image.
    assert _bits_equal(job["insitu"]["__after_bad__"], job["insitu"]["reversed/image"])


# ---------------------------------------------------------------------------
# In process: from_extents, scenes without [volume], the lazy import

def _extents(d):
    return [(b.lo[0], b.hi[0], b.lo[1], b.hi[1], b.lo[2], b.hi[2]) for b in d.blocks]


@pytest.mark.parametrize("blocks", [(1, 1, 1), (2, 2, 1), (3, 1, 2), (1, 4, 1), (2, 3, 2)])
def test_from_extents_equals_decompose(blocks):
    d = decompose(CUBE, int(np.prod(blocks)), ORIGIN, SPACING, blocks)
    assert from_extents(_extents(d), ORIGIN, SPACING) == d
    # Ranks in another order: the same blocks, each with its rank.
    perm = _extents(d)[::-1]
    e = from_extents(perm, ORIGIN, SPACING)
    assert e.blocks_per_axis == d.blocks_per_axis and e.dims == d.dims
    for r, b in enumerate(e.blocks):
        ref = d.blocks[len(perm) - 1 - r]
        assert (b.rank, b.index, b.lo, b.hi, b.ghost_lo, b.ghost_hi) == (
            r, ref.index, ref.lo, ref.hi, ref.ghost_lo, ref.ghost_hi)


def test_from_extents_moves_a_whole_extent_to_vertex_zero():
    d = decompose(CUBE, 4, ORIGIN, SPACING, BLOCKS)
    moved = [tuple(v + SHIFT[i // 2] for i, v in enumerate(e)) for e in _extents(d)]
    origin = tuple(o - s * k for o, s, k in zip(ORIGIN, SPACING, SHIFT))
    assert from_extents(moved, origin, SPACING) == d
    # VTK's extents may start below 0 (a wavelet source's -10..10)
    below = [tuple(v - 7 for v in e) for e in _extents(d)]
    assert from_extents(below, tuple(o + 7 * s for o, s in zip(ORIGIN, SPACING)), SPACING) == d


@pytest.mark.parametrize("extents,words", [
    ([(0, 10, 0, 10, 0, 10), (11, 20, 0, 10, 0, 10)], ["gap", "1900 of the 2000", "x 10..11"]),
    ([(0, 10, 0, 10, 0, 10), (10, 20, 0, 10, 0, 10), (0, 10, 10, 20, 0, 10)],
     ["gap", "x 10..20, y 10..20"]),
    ([(0, 10, 0, 10, 0, 10), (9, 20, 0, 10, 0, 10)], ["overlap", "x 9..10, y 0..10"]),
    ([(0, 10, 0, 10, 0, 10), (0, 10, 0, 10, 0, 10)], ["overlap", "rank 0", "rank 1"]),
    ([(0, 10, 0, 10, 0, 10), (10, 20, 0, 5, 0, 10), (10, 20, 5, 10, 0, 10)],
     ["grid of boxes", "rank 0", "y = 5"]),
    ([(0, 10, 0, 0, 0, 10)], ["rank 0", "y 0..0", "at least one cell"]),
    ([(0, 10, 0, 10)], ["rank 0", "six integers"]),
    ([(0, 10, 0, 10, 0, 2.5)], ["rank 0", "six integers"]),
])
def test_from_extents_refuses(extents, words):
    with pytest.raises(DecompositionError) as e:
        from_extents(extents, (0, 0, 0), (1, 1, 1))
    for w in words:
        assert w in str(e.value), str(e.value)


def _table():
    import tomllib
    with open(ROOT / "inputs" / "default.toml", "rb") as f:
        return tomllib.load(f)


def test_scene_without_volume():
    t = _table()
    full = scene_from_table(t, "s.toml")
    del t["volume"]
    s = scene_from_table(t, "s.toml", volume=False)
    assert s.volume is None and s.camera == full.camera and s.lights == full.lights
    assert len(s.content_hash()) == 16 and s.content_hash() != full.content_hash()
    with pytest.raises(SceneError, match=r"^s\.toml: volume: missing section$"):
        scene_from_table(t, "s.toml")                      # the file's message, as before
    with pytest.raises(SceneError, match=r"^s\.toml: volume: an in situ scene has no \[volume\]"):
        scene_from_table(_table(), "s.toml", volume=False)
    with pytest.raises(SceneError, match=r"volume: an in situ scene"):
        load_scene(ROOT / "inputs" / "default.toml", volume=False)


def test_import_miniapp_is_light():
    code = ("import sys, miniapp; assert 'pyopencl' not in sys.modules and "
            "'mpi4py' not in sys.modules; c = miniapp.InSitu; "
            "assert c.__module__ == 'miniapp.insitu' and 'pyopencl' in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


# ---------------------------------------------------------------------------
# The example simulation on 4 ranks

@pytest.mark.mpi
def test_example_heat_shadows(tmp_path):
    """A few steps on 4 ranks: the frames are written, a second view reuses
    the shadow volume, and the last frame equals miniapp-render's image of
    the field the example saved, on the same blocks (8-bit PNGs, equal)."""
    from miniapp.output import read_image
    frames = tmp_path / "frames"
    p = mpirun(4, [sys.executable, ROOT / "examples" / "heat_shadows.py", "--size", 24,
                   "--steps", 6, "--every", 3, "--views", 2, "--out", frames,
                   "--save", tmp_path / "field.h5"])
    assert p.returncode == 0, p.stderr + p.stdout
    names = sorted(f.name for f in frames.iterdir())
    assert names == ["frame-0003-0.png", "frame-0003-1.png", "frame-0006-0.png",
                     "frame-0006-1.png"]
    lines = p.stdout.splitlines()
    assert len(lines) == 4 and all("shadow 0.000 s" in ln for ln in lines[1::2]), p.stdout
    assert all("shadow 0.000 s" not in ln for ln in lines[0::2]), p.stdout
    img = {n: read_image(frames / n) for n in names}
    for n, a in img.items():
        assert a.shape == (256, 256, 3) and a.max() > 0.2, n
    assert np.abs(img["frame-0003-0.png"] - img["frame-0006-0.png"]).max() > 0.02
    assert np.abs(img["frame-0006-0.png"] - img["frame-0006-1.png"]).max() > 0.02
    # The same data through miniapp-render.
    with h5py.File(tmp_path / "field.h5", "r") as f:
        blocks = [int(b) for b in f["/data"].attrs["blocks"]]
        assert f["/data"].shape == (24, 24, 24)
        # its geometry, as rendered in situ (the README's recipe needs no more)
        assert list(f["/data"].attrs["spacing"]) == [1.0 / 23] * 3
        assert list(f["/data"].attrs["origin"]) == [0.0] * 3
    scene = tmp_path / "heat.toml"
    scene.write_text('[volume]\nfile = "field.h5"\ndataset = "/data"\n\n'
                     + (ROOT / "examples" / "heat_shadows.toml").read_text())
    p = mpirun(4, [BIN / "miniapp-render", scene, "--blocks", *blocks,
                   "--output", tmp_path / "ref.png"])
    assert p.returncode == 0, p.stderr + p.stdout
    assert np.array_equal(read_image(tmp_path / "ref.png"), img["frame-0006-0.png"])


# ---------------------------------------------------------------------------
# In process, one rank: the whole grid, scene changes, [[light]]

def _small_table():
    t = _table()
    del t["volume"]
    t["camera"].update(width=40, height=40)
    t["shadow"]["resolution"] = [12, 12, 12]
    return t


@pytest.fixture(scope="module")
def one_rank():
    from mpi4py import MPI
    import miniapp
    return MPI.COMM_WORLD, miniapp.InSitu(MPI.COMM_WORLD, _small_table())


def test_one_rank_whole_grid_equals_miniapp_render(one_rank):
    """extent=None: the whole array, on one rank; against pipeline.run of
    the file it came from (miniapp-render's code) with the same scene."""
    from miniapp.pipeline import run
    comm, viz = one_rank
    with h5py.File(ROOT / "inputs" / "perlin-64.h5", "r") as f:
        values = f["/data"][...]
    img = viz.render(values)
    assert viz.built == ("block", "shadow", "renderer")
    assert viz.decomposition.dims == (64, 64, 64) and viz.decomposition.nblocks == 1
    ref = run(load_scene(ROOT / "inputs" / "default.toml",
                         ["camera.width=40", "camera.height=40", "shadow.resolution=[12,12,12]"]),
              comm).image
    assert ref[..., 3].max() > 0.2 and _bits_equal(img, ref)
    assert viz.nonfinite == 0 and viz.run["dataset"] == "in situ"


def test_changes_merge_persist_and_are_checked(one_rank):
    comm, viz = one_rank
    before = viz.scene
    viz.change(camera={"fov": 40.0})
    assert viz.scene.camera.fov == 40.0
    assert viz.scene.camera.position == before.camera.position        # the others kept
    # a [[light]] list; the step left out defaults to render.step, as in a file
    viz.change(light=[{"position": [1.0, 2.0, 3.0]}])
    assert viz.scene.lights[0].position == (1.0, 2.0, 3.0)
    assert viz.scene.lights[0].step == viz.scene.render.step
    viz.change(light={"intensity": 0.5})                   # a dict: the one light's fields
    assert viz.scene.lights[0].intensity == 0.5 and viz.scene.lights[0].position == (1, 2, 3)
    viz.change(light=[{"position": [0, 0, 0]}, {"direction": [0, -1, 0], "intensity": 0.5}])
    assert len(viz.scene.lights) == 2 and viz.scene.lights[1].directional
    good = viz.scene
    bad = [({"light": {"intensity": 0.2}}, "light: the scene has 2 lights"),
           ({"light": [{"position": [0, 0, 0], "direction": [1, 0, 0]}]},
            "light[0]: give exactly one of position"),
           ({"camera": {"fov": 200.0}}, "camera.fov: must be in (0, 180)"),
           ({"camera": 3}, "camera: a change must be a table"),
           ({"volume": {"file": "x.h5"}}, "volume: not a section InSitu can change"),
           ({"device": {"select": "0"}}, "device: not a section InSitu can change")]
    from miniapp.errors import MiniappError
    for kw, words in bad:
        with pytest.raises(MiniappError) as e:
            viz.change(**kw)
        assert str(e.value).startswith("in situ scene: ") and words in str(e.value), str(e.value)
        assert viz.scene == good                                        # unchanged


def test_scene_file_with_a_light_list(tmp_path):
    from mpi4py import MPI
    import miniapp
    from miniapp.errors import MiniappError
    text = (ROOT / "inputs" / "default.toml").read_text()
    text = text[text.index("[transfer_function]"):].replace("[light]", "[[light]]")
    (tmp_path / "one.toml").write_text(text)
    viz = miniapp.InSitu(MPI.COMM_WORLD, tmp_path / "one.toml")
    assert viz.scene.lights == load_scene(ROOT / "inputs" / "default.toml").lights
    with pytest.raises(MiniappError, match="the first call needs values"):
        viz.render()
    (tmp_path / "two.toml").write_text(text + '\n[[light]]\nposition = [0.0, 0.0, 0.0]\n')
    assert len(miniapp.InSitu(MPI.COMM_WORLD, tmp_path / "two.toml").scene.lights) == 2


def _two_rank_job(tmp_path, job: str, shading: str):
    """tests/JOB on 2 ranks with a small scene (origin 0, spacing 1, 24^2,
    `shading`; the job drops its [volume]): the JSON it writes."""
    scene = write_scene(tmp_path / "s.toml", "none.h5", position=(30.0, 20.0, 40.0),
                        look_at=(4.0, 4.0, 4.0), light=(-10.0, 30.0, 5.0), width=24,
                        height=24, shading=shading)
    text = scene.read_text()
    scene.write_text(text.replace(f"origin = {toml_vec(ORIGIN)}", "origin = [0.0, 0.0, 0.0]")
                     .replace(f"spacing = {toml_vec(SPACING)}", "spacing = [1.0, 1.0, 1.0]"))
    out = tmp_path / "out.json"
    p = mpirun(2, [sys.executable, HERE / job, scene, out], timeout=180)
    assert p.returncode == 0, p.stderr + p.stdout
    return json.loads(out.read_text())


def test_a_failed_or_refused_call_is_every_ranks_and_keeps_the_state(tmp_path):
    """On 2 ranks (tests/insitu_faults_job.py):
    - values numpy cannot shape on rank 1 only, and a device error in rank
      1's render, or in its read of the shadow grids for the face exchange:
      one MiniappError on every rank (rank 0 used to wait in an allgather,
      in the composite, or in the exchange, forever); the shadow volume
      after the failed light change is the one before it;
    - a change the build refuses (a table too large for __constant memory),
      and new values it refuses (a constant field with range "auto"): the
      call fails, and the data and scene stay as they were (README): the
      next call renders the first image to the bit, the table back at 0
      (the refused change used to stay, and every later call failed);
      values refused before any device work keep the shadow volume (the
      next camera-only call recomputed it);
    - extent=None on two ranks, and scenes that differ between the ranks
      from the start: one clear line on every rank (they were said to
      overlap, and every later call failed as "a change on one rank");
    - a slow rank's load is its own seconds; the other rank waits for it in
      wait_seconds (its load used to book the wait as work)."""
    r = _two_rank_job(tmp_path, "insitu_faults_job.py", "none")
    for case in ("ragged", "device", "exchange", "table", "constant"):
        assert r[case] == ["AgreedError", "AgreedError"], (case, r[case])
        assert r[f"after {case}"], case
    assert r["table after"] == 0
    assert r["short"] == ["AgreedError", "AgreedError"]
    assert r["short built"] == [] and "shadow.local" not in r["short phases"], r["short phases"]
    assert r["no extent"] == ["AgreedError", "AgreedError"]
    assert all("extent=None is the whole grid, for one rank" in m for m in r["no extent says"])
    assert all("the scene differs between ranks" in m for m in r["scenes differ"]), r
    (r0, s0, w0), (r1, s1, w1) = sorted(r["load"])
    assert s1 >= 0.45 and w0 >= 0.4 and s0 < 0.3, r["load"]


def test_in_a_simulation_its_messages_nan_count_waits_and_close(tmp_path):
    """On 2 ranks (tests/insitu_sim_job.py):
    - InSitu talks on a communicator of its own: a message the simulation
      has in flight (rank 0 to 1, tag 0) during a render arrives intact,
      and the image is the same (the ghost exchange took it, and the image
      was off by 0.04);
    - a NaN on the plane two blocks share counts once (it counted twice);
    - a camera-only call after a slow rank: the other rank's total is its
      wait, not its work (it booked 0.5 s of waiting as work);
    - after close() (here by `with`) a call says so."""
    r0, r1 = _two_rank_job(tmp_path, "insitu_sim_job.py", "phong")
    assert r0["nonfinite"] == r1["nonfinite"] == 2
    assert r1["message intact"] and r0["image"]
    (_, s0, w0), (_, s1, w1) = sorted(r0["total"])
    assert w0 >= 0.4 and s0 < 0.3, r0["total"]
    assert "closed" in r0["closed"] and "closed" in r1["closed"], (r0["closed"], r1["closed"])


def test_a_change_may_hand_back_the_scenes_own_sections():
    """viz.change(light=viz.scene.lights[0]) and the like: a section of the
    scene (a dataclass) is the whole section, its unset fields (None) left
    out (they were handed on as None and refused), a list of lights too."""
    from mpi4py import MPI
    import miniapp
    viz = miniapp.InSitu(MPI.COMM_WORLD, _small_table())
    with h5py.File(ROOT / "inputs" / "perlin-64.h5", "r") as f:
        values = f["/data"][...]
    first = viz.render(values)
    before = viz.scene
    viz.change(camera=before.camera, light=before.lights[0],
               transfer_function=before.transfer_function, render=before.render,
               shadow=before.shadow, phong=before.phong)
    assert viz.scene.content_hash() == before.content_hash()
    viz.change(light=list(before.lights))
    viz.change(light=[dataclasses.replace(before.lights[0], position=None,
                                          direction=(0.0, -1.0, 0.0))])
    assert viz.scene.lights[0].directional and viz.scene.lights[0].position is None
    viz.change(light=before.lights[0])
    assert viz.scene.content_hash() == before.content_hash()
    assert np.array_equal(viz.render(), first)
    viz.close()


def test_a_call_whose_frame_fails_keeps_the_scene(monkeypatch):
    """A camera change whose render fails on the device (a stand-in that
    raises pyopencl's MemoryError above 32 pixels wide): the call is one
    MiniappError and the scene keeps its camera, so the next call renders
    the first image to the bit (the change used to stay, and every later
    call failed with it)."""
    import pyopencl as cl
    from mpi4py import MPI
    import miniapp
    from miniapp.errors import MiniappError
    from miniapp.render import Renderer
    viz = miniapp.InSitu(MPI.COMM_WORLD, _small_table())
    with h5py.File(ROOT / "inputs" / "perlin-64.h5", "r") as f:
        values = f["/data"][...]
    first = viz.render(values)
    real = Renderer.render

    def small_only(self, cam=None):
        if cam is not None and cam.width > 40:
            raise cl.MemoryError("clEnqueueNDRangeKernel failed: MEM_OBJECT_ALLOCATION_FAILURE")
        return real(self, cam)

    monkeypatch.setattr(Renderer, "render", small_only)
    with pytest.raises(MiniappError, match="MemoryError"):
        viz.render(camera={"width": 64})
    assert viz.scene.camera.width == 40
    assert _bits_equal(viz.render(), first)
