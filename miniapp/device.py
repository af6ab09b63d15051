"""OpenCL devices, contexts and programs (built once per context, kernels kept).

Device choice, first match wins: an explicit selection (``--device`` or the
scene's ``[device] select``), then ``PYOPENCL_CTX``, then a GPU, then the
embedded default, a PoCL CPU device (of several, the first that compiles:
compile_error), then any CPU, then the first device.  A
selection is ``P:D`` (platform and device indices, as PYOPENCL_CTX), ``P``,
or a case-insensitive substring of the platform or device name.
"""

from __future__ import annotations

import hashlib
import os
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np
import pyopencl as cl

from .errors import DeviceError

CL_DIR = resources.files("miniapp") / "cl"


def list_devices() -> list[tuple[str, cl.Device]]:
    """All OpenCL devices as ("P:D", device)."""
    out = []
    try:
        platforms = cl.get_platforms()
    except cl.Error:
        return out
    for p_i, p in enumerate(platforms):
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        for d_i, d in enumerate(devs):
            out.append((f"{p_i}:{d_i}", d))
    return out


def describe(dev: cl.Device) -> str:
    return f"{dev.name.strip()} ({dev.platform.name.strip()}, {dev.version.strip()})"


def pick_device(select: str | None = None, node_rank: int = 0) -> cl.Device:
    devs = list_devices()
    if not devs:
        raise DeviceError("no OpenCL device found (install the PoCL wheel: pip install 'pyopencl[pocl]')")
    if select is None:
        select = os.environ.get("PYOPENCL_CTX") or None
    if select is not None:
        hits = _matches(devs, select)
        if all(d.type & cl.device_type.GPU for d in hits):
            # Several GPUs on a node: each rank takes one by its rank within the node.
            return hits[node_rank % len(hits)]
        # CPU devices (two PoCLs on one CPU, say): the same on every rank.
        return first_that_compiles(hits)
    gpus = [d for _, d in devs if d.type & cl.device_type.GPU]
    if gpus:
        return gpus[node_rank % len(gpus)]
    pocl = [d for _, d in devs if "portable computing language" in d.platform.name.lower()
            and d.type & cl.device_type.CPU]
    cpus = pocl + [d for _, d in devs if d.type & cl.device_type.CPU and d not in pocl]
    return first_that_compiles(cpus or [devs[0][1]])


def _matches(devs: list, select: str) -> list:
    """The devices a selection names: ``P:D``, ``P``, or a substring of the
    device's or platform's name."""
    s = select.strip()
    if ":" in s and all(x.strip().isdigit() for x in s.split(":", 1)):
        hits = [d for key, d in devs if key == f"{int(s.split(':')[0])}:{int(s.split(':')[1])}"]
    elif s.isdigit():
        hits = [d for key, d in devs if key.split(":")[0] == s]
    else:
        low = s.lower()
        hits = [d for _, d in devs if low in d.name.lower() or low in d.platform.name.lower()]
    if not hits:
        known = "; ".join(f"{k} {describe(d)}" for k, d in devs)
        raise DeviceError(f"no OpenCL device matches {select!r} (devices: {known})")
    return hits


def first_that_compiles(candidates: list) -> cl.Device:
    """Of several devices (the PoCL wheel's and a distribution's PoCL, say)
    the first that compiles: the wheel's LLVM 14 builds nothing on CPUs
    newer than it knows (compile_error).  One alone is taken unprobed;
    where none compiles, the first, whose build error says why."""
    if len(candidates) > 1:
        for d in candidates:
            if compile_error(d) is None:
                return d
    return candidates[0]


PROBE_SOURCE = "__kernel void probe(__global float *a) { a[get_global_id(0)] = 1.0f; }"
_compile_errors: dict = {}
_probe_seconds = [0.0]


def compile_error(dev: cl.Device) -> str | None:
    """None where `dev` builds a kernel, else the error (once per device
    and process).  A PoCL whose LLVM does not know the host CPU builds
    nothing: the PoCL wheel's LLVM 14 on an AMD Zen 5 says "unknown
    target CPU 'generic'" (README, "Two commands")."""
    key = (dev.platform.name, dev.platform.version, dev.name, dev.driver_version)
    if key not in _compile_errors:
        t0 = time.perf_counter()
        try:
            cl.Program(cl.Context([dev]), PROBE_SOURCE).build()
            _compile_errors[key] = None
        except cl.Error as e:
            _compile_errors[key] = str(e) + UNKNOWN_CPU if UNKNOWN in str(e) else str(e)
        _probe_seconds[0] += time.perf_counter() - t0
    return _compile_errors[key]


def probe_seconds() -> float:
    """This process's seconds in compile_error's probe builds so far: a
    compilation, which the timings book in `build` (issue 8 item 0)."""
    return _probe_seconds[0]


UNKNOWN = "unknown target CPU"
UNKNOWN_CPU = (" (this PoCL's LLVM does not know the host CPU: the PoCL wheel's LLVM 14 "
               "predates AMD Zen 5 and other newer CPUs)")
INSTALL_REMEDY = ("; install a PoCL built with a newer LLVM, such as Debian's: apt-get install "
                  "pocl-opencl-icd, and the miniapp picks the PoCL that compiles (README, "
                  "\"Two commands\")")


def with_remedy(message: str, device: cl.Device | None = None) -> str:
    """A build error's message on `device`, with what to do where it is
    PoCL's unknown target CPU: select a device that compiles, where there
    is one, else install one."""
    if UNKNOWN not in message:
        return message
    others = [(k, d) for k, d in list_devices() if d != device and compile_error(d) is None]
    if others:
        k, d = others[0]
        return (message + UNKNOWN_CPU + f"; {k} {describe(d)} compiles here: select it, or "
                "leave --device, the scene's [device] select and PYOPENCL_CTX unset")
    return message + UNKNOWN_CPU + INSTALL_REMEDY


@dataclass
class Device:
    """A context, an in-order queue, the programs built on them (once per
    source and defines) and the bytes allocated on the device so far."""
    device: cl.Device
    context: cl.Context
    queue: cl.CommandQueue
    allocated_bytes: int = 0
    _programs: dict = field(default_factory=dict)
    _kernels: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.device.name.strip()

    @property
    def description(self) -> str:
        """describe(): the device, its platform and version."""
        return describe(self.device)

    @property
    def build_options(self) -> list[str]:
        """The options every program of this device is built with: on a CPU,
        TF_U_DIVIDE (its float division is correctly rounded and cheaper
        than the fma correction that stands in for it elsewhere,
        cl/common.h TF_U)."""
        return ["-DTF_U_DIVIDE=1"] if self.device.type & cl.device_type.CPU else []

    def kernel(self, source: str, name: str, defines: dict | None = None) -> cl.Kernel:
        """Kernel `name` of cl/`source`, built once per (source, defines)."""
        opts = tuple(sorted((defines or {}).items()))
        key = (source, opts, tuple(self.build_options))
        prg = self._programs.get(key)
        if prg is None:
            text = (CL_DIR / source).read_text()
            header = (CL_DIR / "common.h").read_text()
            # The header is inlined rather than found through -I, so that a
            # path with spaces or an installed zip never breaks the build.
            text = text.replace('#include "common.h"', header)
            options = [f"-D{k}={v}" for k, v in opts] + self.build_options
            prg = self._programs[key] = _build(self.context, text, options, source, self.name)
        kkey = (key, name)
        k = self._kernels.get(kkey)
        if k is None:
            k = self._kernels[kkey] = getattr(prg, name)
        return k

    def local_size(self, kernel: cl.Kernel, name: str, ndim: int) -> tuple[int, ...]:
        """The work-group shape for kernel `name` (tuning.py: remembered by
        measurement on this device, else the default), cut to what this
        kernel may launch on this device."""
        from .tuning import local_size
        shape = list(local_size(self, name, ndim))
        limit = min(int(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                                   self.device)),
                    int(self.device.max_work_group_size))
        item = list(self.device.max_work_item_sizes)
        shape = [min(s, item[a]) for a, s in enumerate(shape)]
        a = 0
        while int(np.prod(shape)) > limit:      # halve the largest axis until it fits
            a = int(np.argmax(shape))
            shape[a] = max(1, shape[a] // 2)
        return tuple(shape)

    def launch(self, kernel: cl.Kernel, shape, local, *args) -> None:
        """Enqueue `kernel` over at least `shape` work items in groups of
        `local` (the global size rounded up: every kernel checks its bounds).
        A fixed group shape means one PoCL compilation per kernel, done by
        `warm` in the build step, whatever the image or grid size."""
        gs = tuple(-(-int(g) // int(l)) * int(l) for g, l in zip(shape, local))
        kernel(self.queue, gs, tuple(int(l) for l in local), *args)

    def warm(self, kernel: cl.Kernel, local, *args) -> None:
        """Launch once, one work group, so that a device compiling per group
        shape at the first launch (PoCL) does it now; the arguments must make
        every work item return at its bounds check."""
        kernel(self.queue, tuple(int(l) for l in local), tuple(int(l) for l in local), *args)
        self.queue.finish()

    def buffer(self, array: np.ndarray, alias: bool = False) -> cl.Buffer:
        """A read-only buffer holding `array`.  alias=True on a CPU device:
        the buffer is the array's own memory (USE_HOST_PTR; the buffer keeps
        the array alive), no copy: 64 MiB in 3 ms instead of 32-37 ms here.
        The caller promises never to change the array afterwards (the
        blocks' values: load_block and exchange_ghosts make arrays of their
        own).  A GPU gets a copy."""
        mf = cl.mem_flags
        a = np.ascontiguousarray(array)
        if a.nbytes == 0:
            a = np.zeros(1, dtype=a.dtype)
        self.allocated_bytes += a.nbytes
        if alias and self.device.type & cl.device_type.CPU:
            return cl.Buffer(self.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=a)
        return cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=a)

    def constant(self, array: np.ndarray, what: str) -> cl.Buffer:
        """buffer(array) for a kernel's __constant argument (the transfer
        function's points or tables, the lights).  OpenCL caps each such
        argument at CL_DEVICE_MAX_CONSTANT_BUFFER_SIZE, 64 KiB on many GPUs
        (4096 table entries), 512 KiB to 1 MiB on PoCL (by the machine's
        memory); a larger one fails at the launch (or, on PoCL, passes
        unchecked), so it is refused here, with `what` it holds."""
        nbytes = np.asarray(array).nbytes
        if nbytes > self.max_constant_bytes:
            raise DeviceError(
                f"{what}: {nbytes} bytes of __constant memory, more than {self.name} "
                f"allows in one buffer ({self.max_constant_bytes} bytes)")
        return self.buffer(array)

    @property
    def max_constant_bytes(self) -> int:
        return int(self.device.max_constant_buffer_size)

    def empty(self, nbytes: int) -> cl.Buffer:
        if nbytes > self.device.max_mem_alloc_size:
            raise DeviceError(
                f"{nbytes / 2**20:.1f} MiB is more than {self.name} can allocate at once "
                f"({self.device.max_mem_alloc_size / 2**20:.0f} MiB)")
        self.allocated_bytes += max(int(nbytes), 4)
        return cl.Buffer(self.context, cl.mem_flags.READ_WRITE, size=max(int(nbytes), 4))


BUILD_TRIES = 3      # a build that fails is tried again, twice (see _build)


def binary_cache() -> Path | None:
    """The folder of built programs' binaries (_build), ``$MINIAPP_CL_CACHE``;
    none when it is unset, empty, "off" or "0".  Opt-in: a binary costs
    its first build 0.5-2.6 s more a program (PoCL compiles every kernel of
    the program to give it), which a fresh machine's first run pays (the
    default scene 3.8-4.5 -> 5.9-6.3 s), and saves 60-80 ms a program in every later
    process (docs/performance.md 6): for studies of many runs and ranks."""
    env = (os.environ.get("MINIAPP_CL_CACHE") or "").strip()
    if env.lower() in ("", "off", "0", "no", "false"):
        return None
    return Path(env)


def _binary_key(device: cl.Device, text: str, options: list) -> str:
    """What a program's binary depends on: the device, its driver and
    platform, pyopencl, the options and the whole source (the header
    inlined, so an edited .cl file is a new key)."""
    parts = [device.platform.name, device.platform.version, device.name, device.version,
             device.driver_version, cl.VERSION_TEXT, " ".join(options), text]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()


def _build(context, text: str, options: list, source: str, name: str) -> cl.Program:
    """Build a program, from the binary a build of the same key left in
    binary_cache() where there is one.  PoCL's own cache of source builds
    preprocesses the source (with its OpenCL headers) to find its entry, 70-90
    ms a program; from the binary a build takes 3-20 ms (docs/performance.md
    6), the same program, so the same bits (test_device).  A binary that
    does not build (another driver wrote it) is built from source and
    replaced; a folder that cannot be written leaves the source build."""
    folder = binary_cache()
    device = context.devices[0]
    path = folder / f"{_binary_key(device, text, options)}.bin" if folder else None
    if path is not None:
        try:
            binary = path.read_bytes()
        except OSError:
            binary = b""
        if binary:
            try:
                return cl.Program(context, [device], [binary]).build(options=options)
            except cl.Error:
                pass
    prg = _build_source(context, text, options, source, name)
    if path is not None:
        try:
            binary = prg.get_info(cl.program_info.BINARIES)[0]
            if binary:
                folder.mkdir(parents=True, exist_ok=True)
                # Written aside, then renamed: ranks that build the same
                # program at once each leave a whole file.
                tmp = path.with_suffix(f".{os.getpid()}.tmp")
                tmp.write_bytes(binary)
                os.replace(tmp, path)
        except (OSError, cl.Error):
            pass
    return prg


def _build_source(context, text: str, options: list, source: str, name: str) -> cl.Program:
    """Build a program from its source; a failure is retried.  Several processes on one node
    (MPI ranks) that build the same program at once race on PoCL's shared
    kernel cache, and one of them can get BUILD_PROGRAM_FAILURE with an empty
    log (pocl/pocl#1480; seen here once in a CI-like run of 8 ranks): a
    second try reads the entry the other wrote.  A real compile error fails
    every try and is raised with the compiler's message."""
    for attempt in range(BUILD_TRIES):
        try:
            return cl.Program(context, text).build(options=options)
        except cl.RuntimeError as e:
            if attempt == BUILD_TRIES - 1 or UNKNOWN in str(e):    # the latter: every try's
                raise DeviceError(f"building cl/{source} failed on {name}: "
                                  f"{with_remedy(str(e), context.devices[0])}") from None
            time.sleep(0.2 * (attempt + 1))
    raise AssertionError("unreachable")


def open_device(select: str | None = None, node_rank: int = 0,
                device: cl.Device | None = None) -> Device:
    """A context and queue on `device`, or on the device pick_device chooses."""
    dev = device if device is not None else pick_device(select, node_rank)
    try:
        ctx = cl.Context([dev])
        q = cl.CommandQueue(ctx)
    except cl.Error as e:
        raise DeviceError(f"cannot open {describe(dev)}: {e}") from None
    return Device(dev, ctx, q)
