"""Scene files (MODEL.md section 0): parse with tomllib, validate, freeze.

Every check runs before any work starts; a failure is one SceneError whose
message names the file and the field (``scene.toml: camera.fov: ...``).
``--set key=value`` overrides are applied to the parsed TOML table before
validation, so an override is checked exactly like a field in the file.

One source of truth, ``_SECTIONS``: each section names the dataclass it
builds and its fields, in order; each ``Field`` has a kind (a key of
``_KINDS``: a function that checks the type and returns the typed value),
whether it is required, and an optional check of the value's limits.
Parsing (``scene_from_table``) is: the layout (known sections, known fields,
required fields present), then section by section, field by field, the
kind and then the check, then the section's builder: ``cls(**values)``
unless it needs more (a path to resolve, a cross-field check, a default
taken from another section).  An optional field left out takes its
dataclass field's default, else None.  The Scene's fields are the section
names, and ``Scene.content_hash`` is over the parsed values, so a
``dataclasses.replace`` variant hashes like the scene it equals.

To add
- a field: one ``Field`` line in its section, and a dataclass field of the
  same name (with its default, if optional);
- a kind: one function ``(checker, name, value, field) -> typed value`` in
  ``_KINDS``; a limit: one ``_limit(...)`` line;
- a section: its dataclass, one ``Section`` entry and a ``Scene`` field of
  the section's name (a builder function only if ``cls(**values)`` is not
  enough).
The names a user may type (shading modes, exchanges, traversals) come from
``registry``.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import numbers
import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from .errors import SceneError
from .registry import (COMPOSITORS, EXCHANGE_MODES, LANES_SHADING, RENDER_KERNELS, SHADING_MODES,
                       SHADOW_METHODS, SPANS_SHADING, TRAVERSALS)

FLOAT32_MAX = 3.4028234663852886e38      # numpy.finfo(numpy.float32).max: the kernels' largest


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
    table: int = 0                        # 0: the exact function per sample; N: a table
                                          # of N entries (docs/performance.md 2)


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
    skip_empty: bool = True        # macrocells and clear spans skipped (device_block.py,
                                   # render_spans, ray_depth), same image
    termination: float = 1e-6      # a ray stops once its transmittance is below this
                                   # (0: never; docs/numerics.md 2 gives the error bound)
    kernel: str = "auto"           # ray | lanes (eight rays per work item, float8) | spans
                                   # (samples vectorised along the ray) | auto: on a CPU the
                                   # lanes, else the spans, where built; else ray
                                   # (render/__init__.py render_kernel)


@dataclass(frozen=True)
class Light:
    """A point light (`position`) or a directional light (`direction`, the way
    its light travels, normalised), MODEL.md 4; exactly one of the two."""
    position: tuple[float, float, float] | None
    step: float                # already defaulted to render.step
    direction: tuple[float, float, float] | None = None
    intensity: float = 1.0

    @property
    def directional(self) -> bool:
        return self.direction is not None


@dataclass(frozen=True)
class ShadowSpec:
    resolution: tuple[int, int, int]      # L, W, H vertices per rank
    exchange: str = "allreduce"
    traversal: str = "block-walk"
    method: str = "march"                 # local phase: march (the paper's) or sweep
    sweep_span: int = 3                   # sweep: grid planes per step back (cl/shadow_sweep.cl)
    sweep_step: float = 3.0               # sweep: segment samples at most this x light.step apart
    skip_hidden: bool = False             # march: no light ray for a vertex no visible sample
                                          # reads (NaN there; docs/performance.md 1)


@dataclass(frozen=True)
class PhongSpec:
    diffuse: float = 0.7
    specular: float = 0.3
    shininess: float = 20.0


@dataclass(frozen=True)
class CompositeSpec:
    method: str = "direct-send"           # registry.COMPOSITORS
    radix: int = 8                        # k of radix-k (IceT's default)


@dataclass(frozen=True)
class Scene:
    path: Path
    volume: VolumeSpec | None             # None: an in situ scene (the caller hands the values)
    transfer_function: TransferFunction
    camera: Camera
    render: RenderSpec
    lights: tuple[Light, ...]             # [light] or one [[light]] table per light
    shadow: ShadowSpec
    phong: PhongSpec
    device: str | None = None             # [device] select = "0:0" (PYOPENCL_CTX syntax)
    composite: CompositeSpec = CompositeSpec()

    def content_hash(self) -> str:
        """16 hex digits over every parsed value but ``path`` (the file's name
        plays no part; the volume file counts as its absolute path)."""
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        del values["path"]
        if self.volume is not None:
            values["volume"] = dataclasses.replace(
                self.volume, file=os.path.abspath(self.volume.file))
        blob = json.dumps(_canonical(values), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _canonical(v: Any) -> Any:
    """JSON-ready, with values that compare equal made the same: 2 and 2.0,
    a tuple and a list, a dataclass and the dict of its fields."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return {f.name: _canonical(getattr(v, f.name)) for f in dataclasses.fields(v)}
    if isinstance(v, dict):
        return {str(k): _canonical(x) for k, x in v.items()}
    if isinstance(v, (tuple, list)):
        return [_canonical(x) for x in v]
    if v is None or isinstance(v, (bool, str)):
        return v
    if isinstance(v, numbers.Integral):
        return int(v)
    if isinstance(v, numbers.Real):
        f = float(v)
        return int(f) if f.is_integer() else f
    if isinstance(v, Path):
        return str(v)
    raise TypeError(f"content_hash: cannot hash {type(v).__name__} {v!r}")


# ---------------------------------------------------------------------------
# Checks shared by the kinds

class _Checker:
    """Raises SceneErrors naming the file; holds the sections built so far."""

    def __init__(self, path: Path):
        self.path = path
        self.where = str(path)
        self.parts: dict[str, Any] = {}

    def fail(self, name: str, problem: str) -> SceneError:
        return SceneError(f"{self.where}: {name}: {problem}")

    def number(self, name: str, v: Any, float32: bool = True) -> float:
        """A finite number; with float32, also one the kernels' float32 holds
        (a direction, normalised here first, need not be)."""
        # bool is an int subclass in Python; TOML true is not a number.
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(name, f"must be a number, got {_show(v)}")
        try:
            f = float(v)
        except OverflowError:          # a TOML integer beyond any float
            raise self.fail(name, f"is out of range, got {_show(v)}") from None
        if not math.isfinite(f):
            raise self.fail(name, f"must be finite, got {v}")
        if float32 and abs(f) > FLOAT32_MAX:       # the kernels' arithmetic: +-inf there
            raise self.fail(name, f"is out of float32's range (the kernels'), got {v}")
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


# ---------------------------------------------------------------------------
# Kinds: (checker, "section.field", raw TOML value, Field) -> typed value

def _string(c: _Checker, name: str, v: Any, f: Field) -> str:
    if not isinstance(v, str) or not v:
        raise c.fail(name, f"must be a non-empty string, got {_show(v)}")
    return v


def _boolean(c: _Checker, name: str, v: Any, f: Field) -> bool:
    if not isinstance(v, bool):
        raise c.fail(name, f"must be true or false, got {_show(v)}")
    return v


def _choice(c: _Checker, name: str, v: Any, f: Field) -> str:
    if v not in f.choices:
        raise c.fail(name, f"must be one of {', '.join(f.choices)}, got {_show(v)}")
    return v


def _range(c: _Checker, name: str, v: Any, f: Field) -> tuple[float, float] | None:
    if v == "auto":
        return None
    if not isinstance(v, list):
        raise c.fail(name, f'must be [min, max] or "auto", got {_show(v)}')
    return c.vec(name, v, 2, c.number)


def _points(c: _Checker, name: str, v: Any, f: Field) -> tuple[tuple[float, ...], ...]:
    if not isinstance(v, list) or not v:
        raise c.fail(name, f"must be a non-empty list of [u, r, g, b, a], got {_show(v)}")
    points: list[tuple[float, ...]] = []
    for i, p in enumerate(v):
        pname = f"{name}[{i}]"
        if not isinstance(p, list) or len(p) != 5:
            raise c.fail(pname, f"must be [u, r, g, b, a], got {_show(p)}")
        q = tuple(c.number(f"{pname}[{j}]", x) for j, x in enumerate(p))
        _each(_unit)(c, pname, q)
        if points and q[0] < points[-1][0]:
            raise c.fail(pname, f"u must be sorted (non-decreasing), got {q[0]} after {points[-1][0]}")
        points.append(q)
    return tuple(points)


_KINDS: dict[str, Callable[[_Checker, str, Any, "Field"], Any]] = {
    "str": _string,                                          # non-empty
    "choice": _choice,                                       # one of Field.choices
    "bool": _boolean,                                        # true | false
    "float": lambda c, name, v, f: c.number(name, v),        # finite
    "int": lambda c, name, v, f: c.integer(name, v),
    "vec3": lambda c, name, v, f: c.vec(name, v, 3, c.number),
    # a direction: normalised in float64 before the kernels see it
    "dir3": lambda c, name, v, f: c.vec(name, v, 3, lambda n, x: c.number(n, x, float32=False)),
    "ivec3": lambda c, name, v, f: c.vec(name, v, 3, c.integer),
    "range": _range,                                         # [min, max] or "auto" (None)
    "points": _points,                                       # [[u, r, g, b, a], ...]
}


# ---------------------------------------------------------------------------
# Limits: (checker, name, typed value) -> None, or raise

def _limit(ok: Callable[[Any], bool], wanted: str):
    def check(c: _Checker, name: str, v: Any) -> None:
        if not ok(v):
            raise c.fail(name, f"must be {wanted}, got {v}")
    return check


def _each(check):
    """A vector's check: `check` on every element, named name[i]."""
    def check_each(c: _Checker, name: str, v: Sequence) -> None:
        for i, x in enumerate(v):
            check(c, f"{name}[{i}]", x)
    return check_each


def _increasing(c: _Checker, name: str, v: tuple[float, float]) -> None:
    if not v[1] > v[0]:
        raise c.fail(name, f"max must be > min, got {list(v)}")


_positive = _limit(lambda v: v > 0, "> 0")
_non_negative = _limit(lambda v: v >= 0, ">= 0")
_unit = _limit(lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
_below_one = _limit(lambda v: 0.0 <= v < 1.0, "in [0, 1)")
_fov = _limit(lambda v: 0.0 < v < 180.0, "in (0, 180)")
_pixels = _limit(lambda v: v >= 1, ">= 1")
_vertices = _limit(lambda v: v >= 2, ">= 2 vertices")
_radix = _limit(lambda v: v >= 2, ">= 2")


# ---------------------------------------------------------------------------
# Section builders beyond cls(**values)

def _volume(c: _Checker, v: dict) -> VolumeSpec:
    file = Path(v["file"])
    if not file.is_absolute():
        file = c.path.parent / file
    return VolumeSpec(**{**v, "file": file})


def _camera(c: _Checker, v: dict) -> Camera:
    pos, look, up = v["position"], v["look_at"], v["up"]
    # hypot and unit vectors: no overflow or underflow on very large or small values
    fwd = [b - a for a, b in zip(pos, look)]
    fn = math.hypot(*fwd)
    if fn == 0.0:
        raise c.fail("camera.look_at", "must differ from camera.position")
    # fn is finite: both points are within float32's range (_Checker.number)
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
    # Stored normalised (as a light's direction): the camera frame's cross
    # products of 1e-200 or 1e160 underflowed to NaN or overflowed.
    return Camera(**{**v, "up": tuple(u)})


def _render(c: _Checker, v: dict) -> RenderSpec:
    """render.kernel = "lanes" or "spans" only where cl/render.cl builds
    render_lanes or render_spans."""
    r = RenderSpec(**v)
    for kernel, built in (("lanes", LANES_SHADING), ("spans", SPANS_SHADING)):
        if r.kernel == kernel and r.shading not in built:
            raise c.fail("render.kernel", f"{kernel} is built for render.shading "
                         f"{', '.join(built[:-1])} or {built[-1]} (have {r.shading}); "
                         "use ray or auto")
    return r


def _light(c: _Checker, v: dict, name: str = "light") -> Light:
    """MODEL.md 4: exactly one of position and direction; a direction is a
    non-zero vector, stored normalised; step defaults to render.step."""
    step = c.parts["render"].step if v["step"] is None else v["step"]
    pos, d = v["position"], v["direction"]
    if (pos is None) == (d is None):
        raise c.fail(name, "give exactly one of position (a point light) and direction "
                     f"(a directional light), got {'both' if pos is not None else 'neither'}")
    if d is not None:
        n = math.hypot(*d)
        if n == 0.0:
            raise c.fail(f"{name}.direction", "must not be zero")
        if not math.isfinite(n):
            raise c.fail(f"{name}.direction", "is too large")
        d = tuple(x / n for x in d)
    return Light(pos, step, d, 1.0 if v["intensity"] is None else v["intensity"])


# ---------------------------------------------------------------------------
# The schema

@dataclass(frozen=True)
class Field:
    kind: str                                    # a key of _KINDS
    required: bool = True
    check: Callable[[_Checker, str, Any], None] | None = None   # limits, after the kind
    choices: tuple[str, ...] = ()                # kind "choice"


def _opt(kind: str, check=None, choices: tuple[str, ...] = ()) -> Field:
    return Field(kind, False, check, choices)


@dataclass(frozen=True)
class Section:
    cls: type | None                             # the dataclass built; None: one plain value
    fields: dict[str, Field]
    build: Callable[[_Checker, dict], Any] | None = None    # None: cls(**values)
    optional: bool = False
    many: str | None = None      # also a list of tables ([[sec]]): the Scene field, a tuple


_SECTIONS: dict[str, Section] = {
    "volume": Section(VolumeSpec, {
        "file": Field("str"), "dataset": Field("str"),
        "origin": _opt("vec3"), "spacing": _opt("vec3", _each(_positive))}, _volume),
    "transfer_function": Section(TransferFunction, {
        "range": Field("range", check=_increasing),
        "unit_distance": _opt("float", _positive), "points": Field("points"),
        "table": _opt("int", _limit(lambda v: v == 0 or v >= 2, "0 or >= 2"))}),
    "camera": Section(Camera, {
        "position": Field("vec3"), "look_at": Field("vec3"), "up": Field("dir3"),
        "fov": Field("float", check=_fov),
        "width": Field("int", check=_pixels), "height": Field("int", check=_pixels)}, _camera),
    "render": Section(RenderSpec, {
        "shading": Field("choice", choices=SHADING_MODES),
        "step": Field("float", check=_positive), "ambient": _opt("float", _unit),
        "skip_empty": _opt("bool"), "termination": _opt("float", _below_one),
        "kernel": _opt("choice", choices=RENDER_KERNELS)}, _render),
    "light": Section(Light, {
        "position": _opt("vec3"), "step": _opt("float", _positive),   # step: default render.step
        "direction": _opt("dir3"), "intensity": _opt("float", _non_negative)},
        _light, many="lights"),
    "shadow": Section(ShadowSpec, {
        "resolution": Field("ivec3", check=_each(_vertices)),
        "exchange": _opt("choice", choices=EXCHANGE_MODES),
        "traversal": _opt("choice", choices=TRAVERSALS),
        "method": _opt("choice", choices=SHADOW_METHODS),
        "sweep_span": _opt("int", _pixels), "sweep_step": _opt("float", _positive),
        "skip_hidden": _opt("bool")}),
    "phong": Section(PhongSpec, {
        "diffuse": _opt("float", _non_negative), "specular": _opt("float", _non_negative),
        "shininess": _opt("float", _non_negative)}, optional=True),
    "device": Section(None, {"select": _opt("str")}, lambda c, v: v["select"], optional=True),
    "composite": Section(CompositeSpec, {
        "method": _opt("choice", choices=COMPOSITORS),
        "radix": _opt("int", _radix)}, optional=True),
}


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
            nxt = _override_node(text, node, p)
            if not isinstance(nxt, dict):
                raise SceneError(f"--set {text}: {p} is not a table")
            node = nxt
        node[parts[-1]] = value
    return table


def _override_node(text: str, node: dict, part: str):
    """The table `part` names in `node`: ``light`` (made if absent), or
    ``light[1]``, one table of a [[light]] list."""
    name, sep, index = part.partition("[")
    if not sep:
        return node.setdefault(part, {})
    if not index.endswith("]") or not index[:-1].isdigit():
        raise SceneError(f"--set {text}: bad key part {part!r}")
    items, i = node.get(name), int(index[:-1])
    if isinstance(items, dict):                  # one [light]: it is light[0]
        if i == 0:
            return items
        raise SceneError(f"--set {text}: the scene has one [{name}] table, no [{i}] "
                         f"(set {name}.<field>, or write [[{name}]] tables for several)")
    if not isinstance(items, list) or i >= len(items):
        have = len(items) if isinstance(items, list) else 0
        raise SceneError(f"--set {text}: {name} has {have} [[{name}]] table(s), no [{i}]")
    return items[i]


def load_scene(path: str | Path, overrides: Sequence[str] = (), *, volume: bool = True) -> Scene:
    """Read, override and validate a scene file (volume=False: an in situ
    scene, without [volume]; see scene_from_table)."""
    path = Path(path)
    table = read_table(path)
    table = apply_overrides(table, overrides)
    return scene_from_table(table, path, volume=volume)


def read_table(path: str | Path) -> dict:
    """A scene file's TOML table, unvalidated (the errors load_scene gives
    for a file that cannot be read or is not TOML)."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: not UTF-8 ({e.reason} at byte {e.start})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise SceneError(f"{path}: not valid TOML: nested too deeply") from None


IN_SITU_NO_VOLUME = ("an in situ scene has no [volume] section: the simulation hands "
                     "its values to InSitu.render")


def scene_from_table(table: dict, path: str | Path, *, volume: bool = True) -> Scene:
    """Validate a TOML table (MODEL.md section 0) into a Scene.

    volume=False parses an in situ scene: every section but [volume], which
    it must not have; the Scene's ``volume`` is then None."""
    c = _Checker(Path(path))
    if not volume and "volume" in table:
        raise c.fail("volume", IN_SITU_NO_VOLUME)
    _check_layout(c, table, skip=() if volume else ("volume",))
    for sec, spec in _SECTIONS.items():
        if not volume and sec == "volume":
            c.parts[sec] = None
            continue
        if spec.many:
            c.parts[spec.many] = tuple(
                spec.build(c, _read_fields(c, name, spec, t), name)
                for name, t in _items(sec, table.get(sec)))
            continue
        values = _read_fields(c, sec, spec, table.get(sec, {}))
        c.parts[sec] = spec.build(c, values) if spec.build else spec.cls(**values)
    return Scene(c.path, **c.parts)


def _items(sec: str, t) -> list[tuple[str, dict]]:
    """A section that may repeat: [sec] is one table named sec; [[sec]] a
    list of them, named sec[0], sec[1], ..."""
    if isinstance(t, dict):
        return [(sec, t)]
    return [(f"{sec}[{i}]", x) for i, x in enumerate(t)]


def _check_layout(c: _Checker, table: dict, skip: tuple[str, ...] = ()) -> None:
    """Known sections that are tables, known fields, required ones present
    (the sections in `skip` are not asked for)."""
    for sec in table:
        if sec not in _SECTIONS:
            raise c.fail(sec, f"unknown section (known: {', '.join(_SECTIONS)})")
        t, many = table[sec], _SECTIONS[sec].many
        if many and isinstance(t, list):
            if not t or not all(isinstance(x, dict) for x in t):
                raise c.fail(sec, f"must be a table, or a non-empty list of tables ([[{sec}]])")
        elif not isinstance(t, dict):
            raise c.fail(sec, "must be a table")
    for sec, spec in _SECTIONS.items():
        t = table.get(sec)
        if t is None:
            if spec.optional or sec in skip:
                continue
            raise c.fail(sec, "missing section")
        for name, item in (_items(sec, t) if spec.many else [(sec, t)]):
            for k in item:
                if k not in spec.fields:
                    raise c.fail(f"{name}.{k}", f"unknown field (known: {', '.join(spec.fields)})")
            for k, f in spec.fields.items():
                if f.required and k not in item:
                    raise c.fail(f"{name}.{k}", "missing required field")


def _read_fields(c: _Checker, sec: str, spec: Section, t: dict) -> dict:
    """The section's typed values, field by field: the kind, then the check;
    a field left out takes its dataclass default, else None."""
    defaults = {f.name: f.default for f in dataclasses.fields(spec.cls)
                if f.default is not dataclasses.MISSING} if spec.cls else {}
    values = {}
    for k, f in spec.fields.items():
        if k not in t:
            values[k] = defaults.get(k)
            continue
        name = f"{sec}.{k}"
        v = _KINDS[f.kind](c, name, t[k], f)
        if v is not None and f.check is not None:
            f.check(c, name, v)
        values[k] = v
    return values
