"""Device.kernel's build: a failing build is tried again (ranks racing on
PoCL's shared kernel cache, pocl/pocl#1480), and a real compile error is
raised, with the compiler's words, after the last try."""

from __future__ import annotations

import time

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
