"""Work-group shapes: one per kernel, fixed, so that a device that compiles a
kernel per group shape at its first launch (PoCL) does so once, in `build`
(Device.warm), and never inside a timed phase.

The shape is the one measured fastest on this device by ``miniapp-bench
--tune`` (drivers/bench.py), remembered in a JSON file keyed by the device's
description; without a measurement, DEFAULTS (measured on PoCL, a 2-core x86
CPU: docs/performance.md).  The file is ``$MINIAPP_TUNING`` if set, else
``~/.cache/miniapp/workgroups.json``.  The shape changes how fast a kernel
runs, never what it computes (every work item does the same arithmetic in
any group): tests/test_golden.py holds the images to the bit whatever the
shape.  --tune also measures which render kernel `render.kernel = "auto"`
takes per shading mode (of those built: ray, lanes, spans), remembered in the
same entry (AUTO_KERNELS); every kernel gives the same image to the bit
(tests/test_lanes.py), so that choice, too, changes only the time.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from .atomic import atomic_write

# kernel name -> group shape (x, y, z); launches use the first ndim axes.
DEFAULTS: dict[str, tuple[int, int, int]] = {
    "render": (8, 8, 1),
    "render_lanes": (8, 8, 1),
    "render_spans": (8, 8, 1),
    "macrocell_range": (4, 4, 4),
    "shadow_local": (8, 8, 1),
    "shadow_global": (8, 8, 1),
    "sweep_level": (64, 1, 1),
    "sweep_lanes": (2, 1, 1),
    "sweep_finish": (64, 1, 1),
    "fetch_march": (8, 8, 1),
    "fetch_lanes": (8, 8, 1),
    "fetch_spans": (8, 8, 1),
    "fetch_reads_shadow": (8, 8, 1),
    "fetch_reads_phong": (8, 8, 1),
    "fetch_light": (8, 8, 1),
    "fetch_light_spans": (8, 8, 1),
    "stream_copy": (64, 1, 1),
    "spin": (64, 1, 1),
}

# What --tune tries per kernel (2D kernels ignore z).
CANDIDATES: dict[str, list[tuple[int, int, int]]] = {
    "render": [(4, 4, 1), (8, 4, 1), (8, 8, 1), (16, 8, 1), (16, 16, 1), (32, 4, 1), (64, 1, 1)],
    "render_lanes": [(2, 16, 1), (4, 8, 1), (8, 4, 1), (8, 8, 1), (16, 4, 1), (16, 8, 1)],
    "render_spans": [(4, 4, 1), (8, 4, 1), (8, 8, 1), (16, 8, 1), (16, 16, 1), (32, 4, 1)],
    "shadow_local": [(4, 4, 4), (8, 8, 1), (16, 4, 1), (32, 2, 1), (64, 1, 1)],
    "sweep_lanes": [(1, 1, 1), (2, 1, 1), (4, 1, 1), (8, 1, 1)],
    "sweep_level": [(16, 1, 1), (32, 1, 1), (64, 1, 1), (128, 1, 1)],
}


def tuning_path() -> Path:
    env = os.environ.get("MINIAPP_TUNING")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "miniapp" / "workgroups.json"


def device_key(description: str, driver_version: str) -> str:
    """A device's key in the file: device.describe() and its driver."""
    return f"{description} | driver {driver_version.strip()}"


def _device_key(dev) -> str:
    return device_key(dev.description, dev.device.driver_version)


# The entry's key for render.kernel = auto's choice per shading mode, as
# --tune measured it ({"none": "lanes", ...}); the other keys are kernels'
# group shapes.
AUTO_KERNELS = "auto_render_kernel"
KERNEL_KINDS = ("ray", "lanes", "spans")


_LOADED: dict[str, dict] = {}


def remembered(dev) -> dict[str, tuple[int, int, int]]:
    """The shapes measured on this device, or {} (no file, unreadable, other device)."""
    entry = _entry(_device_key(dev))
    out = {}
    for name, shape in entry.items():
        if (isinstance(shape, list) and len(shape) == 3
                and all(isinstance(v, int) and v >= 1 for v in shape)):
            out[name] = tuple(shape)
    return out


def _entry(device: str) -> dict:
    """The entry of the device of key `device` in the file, or {}."""
    path = tuning_path()
    key = str(path)
    if key not in _LOADED:
        try:
            _LOADED[key] = json.loads(path.read_text())
        except (OSError, ValueError):
            _LOADED[key] = {}
    entry = _LOADED[key].get(device, {}) if isinstance(_LOADED[key], dict) else {}
    return entry if isinstance(entry, dict) else {}


def remembered_kernel(dev, shading: str) -> str | None:
    """The render kernel --tune measured fastest for `shading` on this
    Device, or None."""
    return kernel_for_key(_device_key(dev), shading)


def kernel_for_key(device: str, shading: str) -> str | None:
    """remembered_kernel for the device of key `device` (device_key)."""
    kinds = _entry(device).get(AUTO_KERNELS)
    kind = kinds.get(shading) if isinstance(kinds, dict) else None
    return kind if kind in KERNEL_KINDS else None


def local_size(dev, name: str, ndim: int) -> tuple[int, ...]:
    shape = remembered(dev).get(name) or DEFAULTS[name]
    return tuple(shape[:ndim])


def remember(dev, shapes: dict[str, tuple[int, int, int]],
             kernels: dict[str, str] | None = None) -> Path:
    """Store measured shapes, and render.kernel = auto's measured choice
    per shading mode (`kernels`), for this device (merged with the file's
    others)."""
    path = tuning_path()
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        data = {}
    entry = data.setdefault(_device_key(dev), {})
    entry.update({k: list(v) for k, v in shapes.items()})
    if kernels:
        entry.setdefault(AUTO_KERNELS, {}).update(kernels)
    text = json.dumps(data, indent=1, sort_keys=True) + "\n"
    atomic_write(path, lambda f: f.write(text), mode="w")
    _LOADED.pop(str(path), None)
    return path
