"""Device.kernel's build: a failing build is tried again (ranks racing on
PoCL's shared kernel cache, pocl/pocl#1480), and a real compile error is
raised, with the compiler's words, after the last try; programs come from
the binary cache (MINIAPP_CL_CACHE) with the same bits as from source."""

from __future__ import annotations

import time
from pathlib import Path

import pyopencl as cl
import pytest

from miniapp import device as D
from miniapp.errors import DeviceError


def test_a_build_that_fails_once_is_tried_again(device, monkeypatch):
    real = cl.Program.build
    calls = []

    def flaky(self, *a, **kw):
        calls.append(1)
        if len(calls) == 1:
            raise cl.RuntimeError("clBuildProgram failed: BUILD_PROGRAM_FAILURE")
        return real(self, *a, **kw)

    monkeypatch.setattr(cl.Program, "build", flaky)
    monkeypatch.setattr(time, "sleep", lambda s: None)
    prg = D._build(device.context, "__kernel void f(__global int *x) { x[0] = 1; }", [],
                   "t.cl", device.name)
    assert len(calls) == 2 and prg.f is not None


def test_a_real_compile_error_is_raised_after_the_last_try(device, monkeypatch):
    monkeypatch.setattr(time, "sleep", lambda s: None)
    with pytest.raises(DeviceError, match=r"building cl/bad\.cl failed on .*"):
        D._build(device.context, "__kernel void f(__global int *x) { x[0] = undefined_name; }",
                 [], "bad.cl", device.name)


UNKNOWN_CPU = ("clBuildProgram failed: BUILD_PROGRAM_FAILURE\n\nBuild on <device>:\n\n"
               "error: unknown target CPU 'generic'")


def _fake_cpu(platform: str, name: str):
    from types import SimpleNamespace
    return SimpleNamespace(type=cl.device_type.CPU, name=name,
                           platform=SimpleNamespace(name=platform))


def test_of_two_pocls_the_default_is_the_first_that_compiles(monkeypatch):
    """The PoCL wheel's LLVM 14 compiles nothing on a CPU newer than it
    knows (an AMD Zen 5 here); with a distribution's PoCL beside it, the
    default is the one that compiles.  One PoCL alone is taken unprobed;
    another CPU runtime that compiles comes before a PoCL that does not."""
    wheel = _fake_cpu("Portable Computing Language", "pthread-AMD EPYC")
    debian = _fake_cpu("Portable Computing Language", "pthread-skylake-avx512-AMD EPYC")
    intel = _fake_cpu("Intel(R) OpenCL", "AMD EPYC")
    probed = []

    def compile_error(d):
        probed.append(d.name)
        return UNKNOWN_CPU if d is wheel else None

    monkeypatch.setattr(D, "compile_error", compile_error)
    monkeypatch.delenv("PYOPENCL_CTX", raising=False)
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", wheel), ("1:0", debian)])
    assert D.pick_device() is debian and probed == [wheel.name, debian.name]
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", debian), ("1:0", wheel)])
    probed.clear()
    assert D.pick_device() is debian and probed == [debian.name]
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", wheel)])
    probed.clear()
    assert D.pick_device() is wheel and probed == []
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", intel), ("1:0", wheel)])
    assert D.pick_device() is intel
    # none compiles: the first, whose build then says why
    monkeypatch.setattr(D, "compile_error", lambda d: UNKNOWN_CPU)
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", wheel), ("1:0", debian)])
    assert D.pick_device() is wheel


def test_a_selection_naming_two_cpu_devices_is_the_first_that_compiles_on_every_rank(
        monkeypatch):
    """--device portable (or PYOPENCL_CTX, [device] select) names both PoCLs:
    every rank takes the one that compiles (rank 1 used to take the second
    match, the wheel's, and fail); a selection of GPUs still spreads the
    ranks of a node over them."""
    wheel = _fake_cpu("Portable Computing Language", "pthread-AMD EPYC")
    debian = _fake_cpu("Portable Computing Language", "pthread-skylake-avx512-AMD EPYC")
    monkeypatch.setattr(D, "compile_error", lambda d: UNKNOWN_CPU if d is wheel else None)
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", wheel), ("1:0", debian)])
    for rank in range(4):
        assert D.pick_device("portable", node_rank=rank) is debian
        assert D.pick_device("EPYC", node_rank=rank) is debian
    assert D.pick_device("0:0", node_rank=1) is wheel         # named alone: as named
    from types import SimpleNamespace
    gpus = [SimpleNamespace(type=cl.device_type.GPU, name=f"gpu{i}",
                            platform=SimpleNamespace(name="NVIDIA CUDA")) for i in range(2)]
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", gpus[0]), ("0:1", gpus[1])])
    assert [D.pick_device("nvidia", node_rank=r).name for r in range(3)] == ["gpu0", "gpu1",
                                                                           "gpu0"]


def test_compile_error_is_none_where_the_device_compiles_and_says_why_elsewhere(device,
                                                                               monkeypatch):
    monkeypatch.setattr(D, "_compile_errors", {})
    assert D.compile_error(device.device) is None
    monkeypatch.setattr(D, "_compile_errors", {})

    def unknown_cpu(self, *a, **kw):
        raise cl.RuntimeError(UNKNOWN_CPU)

    monkeypatch.setattr(cl.Program, "build", unknown_cpu)
    t0 = D.probe_seconds()
    err = D.compile_error(device.device)
    assert "unknown target CPU 'generic'" in err and "does not know the host CPU" in err
    assert D.probe_seconds() > t0


def test_a_build_on_a_cpu_pocls_llvm_does_not_know_says_what_to_do(device, monkeypatch):
    """Tried once (it fails every time), and the message says what to do:
    select the device that compiles where there is one (an install would
    not help), else install a PoCL with a newer LLVM."""
    tries = []

    def unknown_cpu(self, *a, **kw):
        tries.append(1)
        raise cl.RuntimeError(UNKNOWN_CPU)

    monkeypatch.setattr(cl.Program, "build", unknown_cpu)
    monkeypatch.setattr(time, "sleep", lambda s: None)
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", device.device)])
    with pytest.raises(DeviceError) as e:
        D._build(device.context, TINY, [], "t.cl", device.name)
    msg = str(e.value)
    assert msg.startswith("building cl/t.cl failed on ") and "unknown target CPU" in msg
    assert "newer LLVM" in msg and "apt-get install pocl-opencl-icd" in msg and tries == [1]
    other = _fake_cpu("Portable Computing Language", "pthread-skylake-avx512-AMD EPYC")
    other.version = "OpenCL 3.0 PoCL"
    monkeypatch.setattr(D, "list_devices", lambda: [("0:0", device.device), ("1:0", other)])
    monkeypatch.setattr(D, "compile_error", lambda d: None)
    with pytest.raises(DeviceError) as e:
        D._build(device.context, TINY, [], "t.cl", device.name)
    msg = str(e.value)
    assert "1:0 pthread-skylake-avx512-AMD EPYC" in msg and "compiles here: select it" in msg
    assert "apt-get" not in msg


def test_the_device_choices_probe_is_booked_in_build_not_load(monkeypatch):
    """The probe builds of pick_device are compilation: `build`'s (issue 8
    item 0), not `load`'s (they were in load, 0.1-3.4 s on two PoCLs)."""
    from miniapp import pipeline
    from miniapp.scene import load_scene
    real = pipeline.pick_device

    def slow_probe(*a, **kw):
        time.sleep(0.3)
        D._probe_seconds[0] += 0.3
        return real(*a, **kw)

    monkeypatch.setattr(pipeline, "pick_device", slow_probe)
    scene = load_scene(INPUTS / "default.toml", ["camera.width=16", "camera.height=16",
                                                 "render.shading=none"])
    rows = {r["phase"]: r for r in pipeline.run(scene).records}
    assert rows["build"]["seconds"] >= 0.3 and rows["load"]["seconds"] < 0.25, rows


INPUTS = Path(__file__).resolve().parents[1] / "inputs"

TINY = "__kernel void f(__global int *x) { x[0] = 7; }"


def _run_tiny(device, prg) -> int:
    import numpy as np
    out = np.zeros(1, np.int32)
    buf = cl.Buffer(device.context, cl.mem_flags.WRITE_ONLY, 4)
    prg.f(device.queue, (1,), None, buf)
    cl.enqueue_copy(device.queue, out, buf)
    return int(out[0])


def _counting_source_builds(monkeypatch) -> list:
    calls = []
    real = D._build_source

    def counted(*a, **kw):
        calls.append(a[3])
        return real(*a, **kw)

    monkeypatch.setattr(D, "_build_source", counted)
    return calls


@pytest.mark.parametrize("shading", ["shadow", "phong"])
def test_programs_from_the_binary_cache_render_the_same_bits(tmp_path, monkeypatch, shading):
    """A first run builds every program from source and leaves its binary;
    a second run, on a new context, builds none from source and renders the
    same image to the bit; so does a run with the cache off."""
    import numpy as np
    from miniapp import pipeline
    from miniapp.scene import load_scene
    scene = load_scene(INPUTS / "default.toml", [f'render.shading="{shading}"', "camera.width=40",
                                                 "camera.height=32", "shadow.resolution=[9,9,9]"])
    monkeypatch.setenv("MINIAPP_CL_CACHE", str(tmp_path / "bin"))
    built = _counting_source_builds(monkeypatch)
    first = pipeline.run(scene).image
    files = sorted((tmp_path / "bin").glob("*.bin"))
    assert len(files) == len(built) >= 2, (built, files)   # render, macrocells (, shadow_local)
    del built[:]
    second = pipeline.run(scene).image
    assert built == [], f"built from source again: {built}"
    monkeypatch.setenv("MINIAPP_CL_CACHE", "off")
    third = pipeline.run(scene).image
    assert len(built) == len(files)
    assert np.asarray(first).tobytes() == np.asarray(second).tobytes() == np.asarray(third).tobytes()
    assert float(np.asarray(first)[..., 3].max()) > 0.1      # the image shows the volume


def test_a_binary_that_does_not_build_is_built_from_source_and_replaced(device, tmp_path,
                                                                         monkeypatch):
    monkeypatch.setenv("MINIAPP_CL_CACHE", str(tmp_path))
    built = _counting_source_builds(monkeypatch)
    path = tmp_path / f"{D._binary_key(device.device, TINY, ['-DX=1'])}.bin"
    path.write_bytes(b"not a program binary")
    prg = D._build(device.context, TINY, ["-DX=1"], "t.cl", device.name)
    assert _run_tiny(device, prg) == 7 and built == ["t.cl"]
    assert path.read_bytes() != b"not a program binary"
    prg = D._build(device.context, TINY, ["-DX=1"], "t.cl", device.name)   # now from it
    assert _run_tiny(device, prg) == 7 and built == ["t.cl"]
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]   # no .tmp left


def test_the_binary_cache_off_or_unwritable_leaves_the_source_build(device, tmp_path,
                                                                    monkeypatch):
    """Opt-in: unset, empty, "off" or "0" is no cache, and a folder that
    cannot be made leaves the source build, every time."""
    built = _counting_source_builds(monkeypatch)
    monkeypatch.delenv("MINIAPP_CL_CACHE")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    for off in (None, "", "off", "0"):
        if off is not None:
            monkeypatch.setenv("MINIAPP_CL_CACHE", off)
        assert D.binary_cache() is None
        assert _run_tiny(device, D._build(device.context, TINY, [], "t.cl", device.name)) == 7
    (tmp_path / "a-file").write_text("")
    monkeypatch.setenv("MINIAPP_CL_CACHE", str(tmp_path / "a-file" / "below"))
    for _ in range(2):
        assert _run_tiny(device, D._build(device.context, TINY, [], "t.cl", device.name)) == 7
    assert built == ["t.cl"] * 6
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]   # nothing written



def test_a_constant_argument_over_the_device_limit_is_refused(monkeypatch, capsys, tmp_path):
    """Device.constant: a __constant argument (a transfer-function table,
    the lights) larger than CL_DEVICE_MAX_CONSTANT_BUFFER_SIZE is refused
    with one line naming what holds it, as a GPU's 64 KiB would refuse it
    at the launch; at the limit it renders.  The limit is set to 64 KiB
    (4096 table entries of 16 bytes) here, as on many GPUs."""
    from miniapp.drivers import render
    monkeypatch.setattr(D.Device, "max_constant_bytes", property(lambda self: 65536))
    out = str(tmp_path / "a.npy")
    assert render.main([str(INPUTS / "default.toml"), "--set", "transfer_function.table=4097",
                        "-o", out]) == 1
    err = capsys.readouterr().err
    assert ("transfer_function.table = 4097 (the depth table): 65552 bytes of __constant "
            "memory, more than") in err and "(65536 bytes)" in err, err
    assert render.main([str(INPUTS / "default.toml"), "--set", "transfer_function.table=4096",
                        "-o", out]) == 0
    monkeypatch.setattr(D.Device, "max_constant_bytes", property(lambda self: 100))
    assert render.main([str(INPUTS / "lights.toml"), "-o", out]) == 1     # three of 48 bytes
    assert "3 lights: 144 bytes of __constant memory" in capsys.readouterr().err
