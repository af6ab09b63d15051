"""Scene files (MODEL.md section 0): parse with tomllib, validate, freeze.

Every check runs before any work starts; a failure is one SceneError whose
message names the file and the field (``scene.toml: camera.fov: ...``).
``--set key=value`` overrides are applied to the parsed TOML table before
validation, so an override is checked exactly like a field in the file.
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import numbers
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

from .errors import SceneError

SHADING_MODES = ("none", "shadow", "exact", "phong")
EXCHANGE_MODES = ("allreduce", "allgather", "exit-faces")
TRAVERSALS = ("all-domains", "block-walk")


@dataclass(frozen=True)
class VolumeSpec:
    file: Path                 # resolved against the scene file's folder
    dataset: str
    origin: tuple[float, float, float] | None   # None: from the file
    spacing: tuple[float, float, float] | None  # None: from the file


@dataclass(frozen=True)
class TransferFunction:
    range: tuple[float, float] | None     # None: "auto", the data's min and max
    unit_distance: float | None           # None: min(spacing)
    points: tuple[tuple[float, float, float, float, float], ...]


@dataclass(frozen=True)
class Camera:
    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float
    width: int
    height: int


@dataclass(frozen=True)
class RenderSpec:
    shading: str
    step: float
    ambient: float = 0.2


@dataclass(frozen=True)
class Light:
    position: tuple[float, float, float]
    step: float                # already defaulted to render.step


@dataclass(frozen=True)
class ShadowSpec:
    resolution: tuple[int, int, int]      # L, W, H vertices per rank
    exchange: str = "allreduce"
    traversal: str = "block-walk"


@dataclass(frozen=True)
class PhongSpec:
    diffuse: float = 0.7
    specular: float = 0.3
    shininess: float = 20.0


@dataclass(frozen=True)
class Scene:
    path: Path
    volume: VolumeSpec
    transfer_function: TransferFunction
    camera: Camera
    render: RenderSpec
    light: Light
    shadow: ShadowSpec
    phong: PhongSpec
    device: str | None = None             # [device] select = "0:0" (PYOPENCL_CTX syntax)
    table: dict = field(default_factory=dict, compare=False, repr=False)

    def content_hash(self) -> str:
        """Hash of everything that determines the image (not the file's name)."""
        blob = json.dumps(self.table, sort_keys=True, default=str).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


# ---------------------------------------------------------------------------
# Field schema: section -> field -> (kind, required).  Kinds are checked by
# the _check_* helpers below; ranges are checked after types.
_SCHEMA: dict[str, dict[str, tuple[str, bool]]] = {
    "volume": {"file": ("str", True), "dataset": ("str", True),
               "origin": ("vec3", False), "spacing": ("vec3", False)},
    "transfer_function": {"range": ("range", True), "unit_distance": ("float", False),
                          "points": ("points", True)},
    "camera": {"position": ("vec3", True), "look_at": ("vec3", True), "up": ("vec3", True),
               "fov": ("float", True), "width": ("int", True), "height": ("int", True)},
    "render": {"shading": ("str", True), "step": ("float", True), "ambient": ("float", False)},
    "light": {"position": ("vec3", True), "step": ("float", False)},
    "shadow": {"resolution": ("ivec3", True), "exchange": ("str", False),
               "traversal": ("str", False)},
    "phong": {"diffuse": ("float", False), "specular": ("float", False),
              "shininess": ("float", False)},
    "device": {"select": ("str", False)},
}
_OPTIONAL_SECTIONS = ("phong", "device")


class _Checker:
    def __init__(self, where: str):
        self.where = where

    def fail(self, name: str, problem: str) -> SceneError:
        return SceneError(f"{self.where}: {name}: {problem}")

    def number(self, name: str, v: Any) -> float:
        # bool is an int subclass in Python; TOML true is not a number.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(name, f"must be a number, got {_show(v)}")
        try:
            f = float(v)
        except OverflowError:          # a TOML integer beyond any float
            raise self.fail(name, f"is out of range, got {_show(v)}") from None
        if not math.isfinite(f):
            raise self.fail(name, f"must be finite, got {v}")
        return f

    def integer(self, name: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(name, f"must be an integer, got {_show(v)}")
        return int(v)

    def vec(self, name: str, v: Any, n: int, conv) -> tuple:
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(name, f"must be a list of {n} numbers, got {_show(v)}")
        return tuple(conv(f"{name}[{i}]", x) for i, x in enumerate(v))


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


def parse_resolution(value) -> tuple[int, int, int]:
    """A shadow resolution as a user or a CSV gives it: 32, "32", "32x32x16"
    or (32, 32, 16) -> (L, W, H), each >= 2 vertices; ValueError otherwise."""
    if isinstance(value, str):
        parts = value.lower().split("x")
    elif isinstance(value, bool):
        parts = None
    elif isinstance(value, numbers.Integral):
        parts = [value]
    else:
        try:
            parts = list(value)
        except TypeError:
            parts = None
    try:
        nums = [int(p) for p in parts] if parts is not None else []
    except (TypeError, ValueError):
        nums = []
    if not nums:
        raise ValueError(f"shadow resolution {value!r}: expected N or LxWxH")
    if len(nums) == 1:
        nums = nums * 3
    if len(nums) != 3 or any(n < 2 for n in nums):
        raise ValueError(f"shadow resolution {value!r}: need 1 or 3 integers, each >= 2")
    return tuple(nums)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``key.sub=value`` -> (["key", "sub"], value); the value is TOML, or a bare string."""
    if "=" not in text:
        raise SceneError(f"--set {text}: expected key=value")
    key, _, raw = text.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise SceneError(f"--set {text}: bad key {key!r}")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw          # shading=exact, exchange=exit-faces: bare words
    return parts, value


def apply_overrides(table: dict, overrides: Sequence[str]) -> dict:
    table = copy.deepcopy(table)  # TOML data may hold dates and times: not JSON
    for text in overrides:
        parts, value = parse_override(text)
        node = table
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise SceneError(f"--set {text}: {p} is not a table")
            node = nxt
        node[parts[-1]] = value
    return table


def load_scene(path: str | Path, overrides: Sequence[str] = ()) -> Scene:
    """Read, override and validate a scene file."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise SceneError(f"{path}: not valid TOML: nested too deeply") from None
    table = apply_overrides(table, overrides)
    return scene_from_table(table, path)


def scene_from_table(table: dict, path: str | Path) -> Scene:
    """Validate a TOML table (MODEL.md section 0) into a Scene."""
    path = Path(path)
    c = _Checker(str(path))
    for sec in table:
        if sec not in _SCHEMA:
            raise c.fail(sec, f"unknown section (known: {', '.join(_SCHEMA)})")
        if not isinstance(table[sec], dict):
            raise c.fail(sec, "must be a table")
    for sec, fields in _SCHEMA.items():
        t = table.get(sec)
        if t is None:
            if sec in _OPTIONAL_SECTIONS:
                continue
            raise c.fail(sec, "missing section")
        for k in t:
            if k not in fields:
                raise c.fail(f"{sec}.{k}", f"unknown field (known: {', '.join(fields)})")
        for k, (_, required) in fields.items():
            if required and k not in t:
                raise c.fail(f"{sec}.{k}", "missing required field")

    def get(sec, k, default=None):
        return table.get(sec, {}).get(k, default)

    def vec3(sec, k):
        v = get(sec, k)
        return None if v is None else c.vec(f"{sec}.{k}", v, 3, c.number)

    def positive(name, v):
        if v <= 0:
            raise c.fail(name, f"must be > 0, got {v}")
        return v

    # [volume]
    vfile = get("volume", "file")
    dataset = get("volume", "dataset")
    for name, v in (("volume.file", vfile), ("volume.dataset", dataset)):
        if not isinstance(v, str) or not v:
            raise c.fail(name, f"must be a non-empty string, got {_show(v)}")
    origin = vec3("volume", "origin")
    spacing = vec3("volume", "spacing")
    if spacing is not None:
        for i, s in enumerate(spacing):
            positive(f"volume.spacing[{i}]", s)
    vpath = Path(vfile)
    if not vpath.is_absolute():
        vpath = (path.parent / vpath)
    volume = VolumeSpec(vpath, dataset, origin, spacing)

    # [transfer_function]
    rng = get("transfer_function", "range")
    if rng == "auto":
        trange = None
    else:
        if not isinstance(rng, list):
            raise c.fail("transfer_function.range", f'must be [min, max] or "auto", got {_show(rng)}')
        trange = c.vec("transfer_function.range", rng, 2, c.number)
        if not trange[1] > trange[0]:
            raise c.fail("transfer_function.range", f"max must be > min, got {list(trange)}")
    ud = get("transfer_function", "unit_distance")
    if ud is not None:
        ud = positive("transfer_function.unit_distance", c.number("transfer_function.unit_distance", ud))
    pts = get("transfer_function", "points")
    if not isinstance(pts, list) or not pts:
        raise c.fail("transfer_function.points", f"must be a non-empty list of [u, r, g, b, a], got {_show(pts)}")
    points = []
    for i, p in enumerate(pts):
        name = f"transfer_function.points[{i}]"
        if not isinstance(p, list) or len(p) != 5:
            raise c.fail(name, f"must be [u, r, g, b, a], got {_show(p)}")
        q = tuple(c.number(f"{name}[{j}]", x) for j, x in enumerate(p))
        for j, x in enumerate(q):
            if not 0.0 <= x <= 1.0:
                raise c.fail(f"{name}[{j}]", f"must be in [0, 1], got {x}")
        if points and q[0] < points[-1][0]:
            raise c.fail(name, f"u must be sorted (non-decreasing), got {q[0]} after {points[-1][0]}")
        points.append(q)
    tf = TransferFunction(trange, ud, tuple(points))

    # [camera]
    pos = vec3("camera", "position")
    look = vec3("camera", "look_at")
    up = vec3("camera", "up")
    fov = c.number("camera.fov", get("camera", "fov"))
    if not 0.0 < fov < 180.0:
        raise c.fail("camera.fov", f"must be in (0, 180), got {fov}")
    width = c.integer("camera.width", get("camera", "width"))
    height = c.integer("camera.height", get("camera", "height"))
    for name, v in (("camera.width", width), ("camera.height", height)):
        if v < 1:
            raise c.fail(name, f"must be >= 1, got {v}")
    # hypot and unit vectors: no overflow or underflow on very large or small values
    fwd = [b - a for a, b in zip(pos, look)]
    fn = math.hypot(*fwd)
    if fn == 0.0:
        raise c.fail("camera.look_at", "must differ from camera.position")
    if not math.isfinite(fn):
        raise c.fail("camera.look_at", "is too far from camera.position")
    un = math.hypot(*up)
    if un == 0.0:
        raise c.fail("camera.up", "must not be zero")
    if not math.isfinite(un):
        raise c.fail("camera.up", "is too large")
    f = [x / fn for x in fwd]
    u = [x / un for x in up]
    cross = (f[1] * u[2] - f[2] * u[1], f[2] * u[0] - f[0] * u[2], f[0] * u[1] - f[1] * u[0])
    if math.hypot(*cross) <= 1e-9:
        raise c.fail("camera.up", "is parallel to the view direction (look_at - position)")
    camera = Camera(pos, look, up, fov, width, height)

    # [render]
    shading = get("render", "shading")
    if shading not in SHADING_MODES:
        raise c.fail("render.shading", f"must be one of {', '.join(SHADING_MODES)}, got {_show(shading)}")
    step = positive("render.step", c.number("render.step", get("render", "step")))
    ambient = c.number("render.ambient", get("render", "ambient", 0.2))
    if not 0.0 <= ambient <= 1.0:
        raise c.fail("render.ambient", f"must be in [0, 1], got {ambient}")
    render = RenderSpec(shading, step, ambient)

    # [light]
    lpos = vec3("light", "position")
    lstep = get("light", "step")
    lstep = step if lstep is None else positive("light.step", c.number("light.step", lstep))
    light = Light(lpos, lstep)

    # [shadow]
    res = c.vec("shadow.resolution", get("shadow", "resolution"), 3, c.integer)
    for i, r in enumerate(res):
        if r < 2:
            raise c.fail(f"shadow.resolution[{i}]", f"must be >= 2 vertices, got {r}")
    exchange = get("shadow", "exchange", "allreduce")
    if exchange not in EXCHANGE_MODES:
        raise c.fail("shadow.exchange", f"must be one of {', '.join(EXCHANGE_MODES)}, got {_show(exchange)}")
    traversal = get("shadow", "traversal", "block-walk")
    if traversal not in TRAVERSALS:
        raise c.fail("shadow.traversal", f"must be one of {', '.join(TRAVERSALS)}, got {_show(traversal)}")
    shadow = ShadowSpec(res, exchange, traversal)

    # [phong]
    ph = {}
    for k in ("diffuse", "specular", "shininess"):
        v = get("phong", k)
        if v is not None:
            v = c.number(f"phong.{k}", v)
            if v < 0:
                raise c.fail(f"phong.{k}", f"must be >= 0, got {v}")
            ph[k] = v
    phong = PhongSpec(**ph)

    # [device]
    select = get("device", "select")
    if select is not None and (not isinstance(select, str) or not select):
        raise c.fail("device.select", f"must be a non-empty string, got {_show(select)}")

    return Scene(path, volume, tf, camera, render, light, shadow, phong, select, table)
