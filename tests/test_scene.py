"""Scene-file parser (MODEL.md section 0): values, defaults, errors, --set overrides.

Every invalid scene must be one SceneError whose message is
``<file>: <dotted field>: <problem>``; no other exception may escape the parser,
whatever the file or table holds (checked with hypothesis).
"""

from __future__ import annotations

import copy
import dataclasses
import datetime as dt
import math
import re
import sys
import textwrap
import tomllib
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

try:
    import miniapp  # noqa: F401
except ImportError:  # plain `pytest` from elsewhere: the repository root is ours
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from miniapp import scene as S
from miniapp.errors import SceneError
from miniapp.registry import EXCHANGE_MODES, SHADING_MODES, TRAVERSALS
from miniapp.scene import (
    Camera, Light, PhongSpec, RenderSpec, Scene, ShadowSpec, TransferFunction,
    VolumeSpec, apply_overrides, load_scene, parse_override, scene_from_table,
)

# The example of MODEL.md section 0, verbatim.
EXAMPLE = textwrap.dedent('''\
    [volume]
    file = "inputs/perlin-128.h5"   # HDF5; a path relative to the scene file
    dataset = "/data"               # a plain dataset of shape (nz, ny, nx), or a
                                    # VTKHDF ImageData file (then dataset names the
                                    # PointData array)
    origin = [0.0, 0.0, 0.0]        # optional: else the dataset's attributes
    spacing = [1.0, 1.0, 1.0]       # (x, y, z), else the root's, else 0 and 1;
                                    # VTKHDF: /VTKHDF Origin and Spacing

    [transfer_function]
    range = [0.0, 1.0]
    unit_distance = 1.0             # optional: default min(spacing)
    # u, r, g, b, a   (u in [0, 1], sorted)
    points = [[0.0, 0.0, 0.0, 0.0, 0.0],
              [0.4, 0.9, 0.5, 0.1, 0.05],
              [1.0, 1.0, 1.0, 1.0, 0.6]]

    [camera]
    position = [300.0, 200.0, 260.0]
    look_at = [63.5, 63.5, 63.5]
    up = [0.0, 1.0, 0.0]
    fov = 30.0
    width = 512
    height = 512

    [render]
    shading = "shadow"              # none | shadow | exact | phong
    step = 0.5                      # world units
    ambient = 0.2

    [light]
    position = [-100.0, 250.0, 60.0]
    step = 0.5                      # optional: default render.step

    [shadow]
    resolution = [64, 64, 64]       # L, W, H vertices per rank

    [phong]                         # optional
    diffuse = 0.7
    specular = 0.3
    shininess = 20.0
    ''')

# The example with every optional field and section left out.
MINIMAL = textwrap.dedent('''\
    [volume]
    file = "inputs/perlin-128.h5"
    dataset = "/data"

    [transfer_function]
    range = [0, 1]
    points = [[0.0, 0.0, 0.0, 0.0, 0.0], [1, 1, 1, 1, 0.6]]

    [camera]
    position = [300.0, 200.0, 260.0]
    look_at = [63.5, 63.5, 63.5]
    up = [0.0, 1.0, 0.0]
    fov = 30
    width = 320
    height = 200

    [render]
    shading = "exact"
    step = 0.25

    [light]
    position = [-100.0, 250.0, 60.0]

    [shadow]
    resolution = [32, 48, 64]
    ''')

DELETE = object()


def example_table() -> dict:
    return tomllib.loads(EXAMPLE)


# ---------------------------------------------------------------------------
# A small TOML writer, so that tables (valid or not) can go through a file.

_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+\Z")


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        o = ord(ch)
        if ch == "\\":
            out.append("\\\\")
        elif ch == '"':
            out.append('\\"')
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04X}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_str(k)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (dt.datetime, dt.date, dt.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def toml_dumps(table: dict) -> str:
    lines = [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in table.items()
             if not isinstance(v, dict)]
    for k, v in table.items():
        if isinstance(v, dict):
            lines.append(f"[{_toml_key(k)}]")
            lines += [f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items()]
    return "\n".join(lines) + "\n"


def test_toml_writer_round_trips():
    t = example_table()
    t["device"] = {"select": 'a "quoted"\\ \x01\x7f é'}
    t["camera"]["extra key"] = {"x": [1, -2.5e-7, True], "": dt.date(2001, 2, 3)}
    assert tomllib.loads(toml_dumps(t)) == t


# ---------------------------------------------------------------------------
# Valid scenes

def _write(dirpath: Path, text: str, name: str = "scene.toml") -> Path:
    p = dirpath / name
    p.write_text(text)
    return p


def test_example_scene_values(tmp_path):
    path = _write(tmp_path, EXAMPLE)
    s = load_scene(path)
    assert isinstance(s, Scene)
    assert s.path == path
    assert s.volume == VolumeSpec(tmp_path / "inputs" / "perlin-128.h5", "/data",
                                  (0.0, 0.0, 0.0), (1.0, 1.0, 1.0))
    assert s.transfer_function == TransferFunction(
        (0.0, 1.0), 1.0,
        ((0.0, 0.0, 0.0, 0.0, 0.0), (0.4, 0.9, 0.5, 0.1, 0.05), (1.0, 1.0, 1.0, 1.0, 0.6)))
    assert s.camera == Camera((300.0, 200.0, 260.0), (63.5, 63.5, 63.5), (0.0, 1.0, 0.0),
                              30.0, 512, 512)
    assert s.render == RenderSpec("shadow", 0.5, 0.2)
    assert s.lights == (Light((-100.0, 250.0, 60.0), 0.5),)
    assert s.shadow == ShadowSpec((64, 64, 64), "allreduce", "block-walk")
    assert s.phong == PhongSpec(0.7, 0.3, 20.0)
    assert s.device is None
    assert type(s.camera.width) is int and type(s.camera.fov) is float
    assert all(type(x) is int for x in s.shadow.resolution)


def test_defaults(tmp_path):
    s = load_scene(_write(tmp_path, MINIMAL))
    assert s.volume.origin is None and s.volume.spacing is None
    assert s.transfer_function.range == (0.0, 1.0)
    assert s.transfer_function.unit_distance is None
    assert s.transfer_function.points == ((0.0,) * 5, (1.0, 1.0, 1.0, 1.0, 0.6))
    assert all(type(x) is float for p in s.transfer_function.points for x in p)
    assert s.camera.fov == 30.0 and type(s.camera.fov) is float
    assert (s.camera.width, s.camera.height) == (320, 200)
    assert s.render == RenderSpec("exact", 0.25, 0.2)
    assert s.lights[0].step == 0.25                      # = render.step
    assert s.shadow == ShadowSpec((32, 48, 64), "allreduce", "block-walk")
    assert s.phong == PhongSpec(0.7, 0.3, 20.0)
    assert s.device is None


def test_partial_phong_and_extensions(tmp_path):
    text = MINIMAL.replace('shading = "exact"', 'shading = "phong"\nambient = 0.1')
    text = text.replace("range = [0, 1]", 'range = "auto"')
    text += ('exchange = "exit-faces"\ntraversal = "all-domains"\n'
             '[phong]\nspecular = 0.5\n[device]\nselect = "0:1"\n')
    s = load_scene(_write(tmp_path, text))
    assert s.transfer_function.range is None
    assert s.render.ambient == 0.1
    assert s.shadow.exchange == "exit-faces" and s.shadow.traversal == "all-domains"
    assert s.phong == PhongSpec(0.7, 0.5, 20.0)
    assert s.device == "0:1"


@pytest.mark.parametrize("mode", EXCHANGE_MODES)
def test_exchange_modes(tmp_path, mode):
    p = _write(tmp_path, MINIMAL)
    assert load_scene(p, [f"shadow.exchange={mode}"]).shadow.exchange == mode


@pytest.mark.parametrize("mode", SHADING_MODES)
def test_shading_modes(tmp_path, mode):
    p = _write(tmp_path, MINIMAL)
    assert load_scene(p, [f"render.shading={mode}"]).render.shading == mode


@pytest.mark.parametrize("mode", TRAVERSALS)
def test_traversals(tmp_path, mode):
    p = _write(tmp_path, MINIMAL)
    assert load_scene(p, [f"shadow.traversal={mode}"]).shadow.traversal == mode


@pytest.mark.parametrize("field, names", [("render.shading", SHADING_MODES),
                                          ("shadow.exchange", EXCHANGE_MODES),
                                          ("shadow.traversal", TRAVERSALS)])
def test_choices_come_from_the_registry(tmp_path, field, names):
    p = _write(tmp_path, MINIMAL)
    with pytest.raises(SceneError) as ei:
        load_scene(p, [f"{field}=no-such-name"])
    assert str(ei.value) == f"{p}: {field}: must be one of {', '.join(names)}, got 'no-such-name'"


def test_volume_file_relative_to_scene_folder(tmp_path, monkeypatch):
    sub = tmp_path / "scenes" / "deep"
    sub.mkdir(parents=True)
    p = _write(sub, EXAMPLE)
    assert load_scene(p).volume.file == sub / "inputs" / "perlin-128.h5"
    # a relative scene path: the volume is relative to the scene, not the cwd
    monkeypatch.chdir(tmp_path)
    rel = load_scene(Path("scenes/deep/scene.toml")).volume.file
    assert rel.resolve() == (sub / "inputs" / "perlin-128.h5").resolve()
    # an absolute volume path is kept as it is
    absolute = tmp_path / "elsewhere" / "v.h5"
    t = example_table()
    t["volume"]["file"] = str(absolute)
    assert scene_from_table(t, p).volume.file == absolute


def test_edge_values_accepted(tmp_path):
    p = _write(tmp_path, EXAMPLE)
    s = load_scene(p, [
        "transfer_function.points=[[0, 0, 0, 0, 0], [0.5, 0, 0, 0, 0], [0.5, 1, 1, 1, 1], [1, 1, 1, 1, 1]]",
        "camera.fov=179.9", "camera.width=1", "camera.height=1",
        "render.ambient=0", "shadow.resolution=[2, 2, 2]", "volume.origin=[-5, 0, 1e3]",
        "camera.up=[0, -3, 0.1]"])
    assert s.transfer_function.points[1][0] == s.transfer_function.points[2][0] == 0.5
    assert s.camera.fov == 179.9 and s.render.ambient == 0.0
    assert s.volume.origin == (-5.0, 0.0, 1000.0)


@pytest.mark.parametrize("camera", [
    {"position": [1e38, 0, 0], "look_at": [0, 0, 0]},      # far, but in float32
    {"position": [1e-200, 0, 0], "look_at": [0, 0, 0]},    # near, but distinct
    {"up": [0, 1e200, 0]},
    {"up": [0, 1e-300, 0]},
    {"up": [0, 5e-324, 0]},
], ids=["far", "near", "long-up", "short-up", "subnormal-up"])
def test_camera_extreme_magnitudes_are_not_misreported(camera):
    """The parallel / zero checks are on directions, not on magnitudes."""
    t = example_table()
    t["camera"].update(camera)
    scene_from_table(t, "x.toml")


# ---------------------------------------------------------------------------
# Invalid scenes: (id, [(dotted path, new value or DELETE)], field named in the message)

_VIEW = [63.5 - 300.0, 63.5 - 200.0, 63.5 - 260.0]   # look_at - position

BAD = [
    ("unknown-field", [("camera.zoom", 2.0)], "camera.zoom"),
    ("unknown-field-nested-table", [("render.extra", {"a": 1})], "render.extra"),
    ("unknown-section", [("lights", {"position": [0, 0, 0]})], "lights"),
    ("unknown-top-level-key", [("fov", 30.0)], "fov"),
    ("section-not-table", [("camera", 5)], "camera"),
    ("missing-section-light", [("light", DELETE)], "light"),
    ("missing-section-volume", [("volume", DELETE)], "volume"),
    ("missing-section-shadow", [("shadow", DELETE)], "shadow"),
    ("missing-volume.file", [("volume.file", DELETE)], "volume.file"),
    ("missing-camera.fov", [("camera.fov", DELETE)], "camera.fov"),
    ("missing-tf.points", [("transfer_function.points", DELETE)], "transfer_function.points"),
    ("missing-tf.range", [("transfer_function.range", DELETE)], "transfer_function.range"),
    ("missing-shadow.resolution", [("shadow.resolution", DELETE)], "shadow.resolution"),
    ("missing-render.step", [("render.step", DELETE)], "render.step"),
    ("missing-light.position", [("light.position", DELETE)], "light"),
    ("light-both", [("light.direction", [0.0, -1.0, 0.0])], "light"),
    ("light-direction-zero", [("light.position", DELETE), ("light.direction", [0, 0, 0])],
     "light.direction"),
    ("light-intensity-negative", [("light.intensity", -0.5)], "light.intensity"),
    ("light-color", [("light.color", [1, 1, 1])], "light.color"),
    # wrong types
    ("fov-string", [("camera.fov", "wide")], "camera.fov"),
    ("width-float", [("camera.width", 512.0)], "camera.width"),
    ("resolution-float", [("shadow.resolution", [64, 64.0, 64])], "shadow.resolution[1]"),
    ("file-number", [("volume.file", 3)], "volume.file"),
    ("file-empty", [("volume.file", "")], "volume.file"),
    ("dataset-list", [("volume.dataset", ["/data"])], "volume.dataset"),
    ("shading-number", [("render.shading", 1)], "render.shading"),
    ("device-select-number", [("device", {"select": 0})], "device.select"),
    ("date-for-number", [("render.step", dt.date(2020, 1, 1))], "render.step"),
    # a bool where a number is expected
    ("fov-bool", [("camera.fov", True)], "camera.fov"),
    ("step-bool", [("render.step", False)], "render.step"),
    ("width-bool", [("camera.width", True)], "camera.width"),
    ("position-bool", [("camera.position", [1.0, True, 2.0])], "camera.position[1]"),
    ("resolution-bool", [("shadow.resolution", [True, 2, 2])], "shadow.resolution[0]"),
    # a string where a list is expected
    ("position-string", [("camera.position", "300, 200, 260")], "camera.position"),
    ("resolution-string", [("shadow.resolution", "64")], "shadow.resolution"),
    ("points-string", [("transfer_function.points", "linear")], "transfer_function.points"),
    ("range-string", [("transfer_function.range", "automatic")], "transfer_function.range"),
    ("spacing-string", [("volume.spacing", "1")], "volume.spacing"),
    ("range-table", [("transfer_function.range", {"min": 0, "max": 1})], "transfer_function.range"),
    # nan / inf
    ("fov-nan", [("camera.fov", math.nan)], "camera.fov"),
    ("step-inf", [("render.step", math.inf)], "render.step"),
    ("light-step-nan", [("light.step", math.nan)], "light.step"),
    ("position-nan", [("camera.position", [300.0, math.nan, 260.0])], "camera.position[1]"),
    ("light-position-inf", [("light.position", [-math.inf, 0.0, 0.0])], "light.position[0]"),
    ("range-inf", [("transfer_function.range", [0.0, math.inf])], "transfer_function.range[1]"),
    ("points-nan", [("transfer_function.points", [[0, 0, 0, 0, math.nan]])],
     "transfer_function.points[0][4]"),
    ("origin-nan", [("volume.origin", [math.nan, 0.0, 0.0])], "volume.origin[0]"),
    ("ambient-inf", [("render.ambient", -math.inf)], "render.ambient"),
    ("unit-distance-nan", [("transfer_function.unit_distance", math.nan)],
     "transfer_function.unit_distance"),
    ("phong-inf", [("phong.shininess", math.inf)], "phong.shininess"),
    ("light-position-beyond-float32", [("light.position", [1e39, 0.0, 0.0])], "light.position[0]"),
    ("ambient-beyond-float32", [("render.ambient", -3.5e38)], "render.ambient"),
    # out of range
    ("step-negative", [("render.step", -0.5)], "render.step"),
    ("step-zero", [("render.step", 0)], "render.step"),
    ("light-step-negative", [("light.step", -1.0)], "light.step"),
    ("fov-zero", [("camera.fov", 0.0)], "camera.fov"),
    ("fov-180", [("camera.fov", 180)], "camera.fov"),
    ("fov-negative", [("camera.fov", -30.0)], "camera.fov"),
    ("fov-huge", [("camera.fov", 270.0)], "camera.fov"),
    ("up-parallel", [("camera.up", _VIEW)], "camera.up"),
    ("up-antiparallel", [("camera.up", [-2 * x for x in _VIEW])], "camera.up"),
    ("up-zero", [("camera.up", [0, 0, 0])], "camera.up"),
    ("look-at-equals-position", [("camera.look_at", [300.0, 200.0, 260.0])], "camera.look_at"),
    ("position-beyond-float32", [("camera.position", [1e308, 0.0, 0.0]),
                                 ("camera.look_at", [-1e308, 0.0, 0.0])], "camera.position[0]"),
    ("width-zero", [("camera.width", 0)], "camera.width"),
    ("height-negative", [("camera.height", -512)], "camera.height"),
    ("resolution-zero", [("shadow.resolution", [0, 64, 64])], "shadow.resolution[0]"),
    ("resolution-negative", [("shadow.resolution", [64, 64, -8])], "shadow.resolution[2]"),
    ("resolution-length", [("shadow.resolution", [64, 64])], "shadow.resolution"),
    ("spacing-zero", [("volume.spacing", [1.0, 0.0, 1.0])], "volume.spacing[1]"),
    ("spacing-negative", [("volume.spacing", [-1.0, 1.0, 1.0])], "volume.spacing[0]"),
    ("spacing-length", [("volume.spacing", [1.0, 1.0])], "volume.spacing"),
    ("unit-distance-zero", [("transfer_function.unit_distance", 0.0)],
     "transfer_function.unit_distance"),
    ("ambient-above-1", [("render.ambient", 1.5)], "render.ambient"),
    ("phong-negative", [("phong.diffuse", -0.1)], "phong.diffuse"),
    ("shading-unknown", [("render.shading", "phongg")], "render.shading"),
    ("shading-case", [("render.shading", "Shadow")], "render.shading"),
    ("exchange-unknown", [("shadow.exchange", "broadcast")], "shadow.exchange"),
    ("traversal-unknown", [("shadow.traversal", "random")], "shadow.traversal"),
    # the transfer function
    ("range-max-equals-min", [("transfer_function.range", [0.5, 0.5])], "transfer_function.range"),
    ("range-max-below-min", [("transfer_function.range", [1.0, 0.0])], "transfer_function.range"),
    ("range-length", [("transfer_function.range", [0.0, 0.5, 1.0])], "transfer_function.range"),
    ("points-empty", [("transfer_function.points", [])], "transfer_function.points"),
    ("points-unsorted", [("transfer_function.points",
                          [[0.0, 0, 0, 0, 0], [0.6, 1, 1, 1, 1], [0.4, 1, 1, 1, 1]])],
     "transfer_function.points[2]"),
    ("points-short", [("transfer_function.points", [[0.0, 0, 0, 0], [1.0, 1, 1, 1]])],
     "transfer_function.points[0]"),
    ("points-long", [("transfer_function.points", [[0.0, 0, 0, 0, 0, 0]])],
     "transfer_function.points[0]"),
    ("points-not-nested", [("transfer_function.points", [0.0, 0, 0, 0, 0])],
     "transfer_function.points[0]"),
    ("points-u-above-1", [("transfer_function.points", [[0, 0, 0, 0, 0], [1.5, 1, 1, 1, 1]])],
     "transfer_function.points[1][0]"),
    ("points-u-negative", [("transfer_function.points", [[-0.1, 0, 0, 0, 0], [1, 1, 1, 1, 1]])],
     "transfer_function.points[0][0]"),
    ("points-colour-negative", [("transfer_function.points", [[0, 0, -0.2, 0, 0]])],
     "transfer_function.points[0][2]"),
    ("points-alpha-above-1", [("transfer_function.points", [[0, 0, 0, 0, 1.01]])],
     "transfer_function.points[0][4]"),
    # a number too large for a float
    ("position-huge-int", [("camera.position", [10 ** 400, 0, 0])], "camera.position[0]"),
    ("termination-one", [("render.termination", 1.0)], "render.termination"),
    ("termination-negative", [("render.termination", -1e-3)], "render.termination"),
    ("skip-empty-string", [("render.skip_empty", "yes")], "render.skip_empty"),
    ("shadow-method-unknown", [("shadow.method", "raytrace")], "shadow.method"),
    ("sweep-span-zero", [("shadow.sweep_span", 0)], "shadow.sweep_span"),
    ("sweep-step-zero", [("shadow.sweep_step", 0)], "shadow.sweep_step"),
    ("tf-table-one", [("transfer_function.table", 1)], "transfer_function.table"),
    ("render-kernel-unknown", [("render.kernel", "simd")], "render.kernel"),
    ("render-kernel-lanes-exact", [("render.kernel", "lanes"), ("render.shading", "exact")],
     "render.kernel"),
    ("render-kernel-spans-exact", [("render.kernel", "spans"), ("render.shading", "exact")],
     "render.kernel"),
]


# The whole message after the path, for every BAD case: the text of the
# pre-schema parser (d86dd80), kept word for word.
BAD_MESSAGES = {
    'unknown-field':
        'camera.zoom: unknown field (known: position, look_at, up, fov, width, height)',
    'unknown-field-nested-table': 'render.extra: unknown field (known: shading, step, ambient, skip_empty, termination, kernel)',
    'unknown-section':
        'lights: unknown section (known: volume, transfer_function, camera, render, light, shadow, phong, device, composite)',
    'unknown-top-level-key':
        'fov: unknown section (known: volume, transfer_function, camera, render, light, shadow, phong, device, composite)',
    'section-not-table': 'camera: must be a table',
    'missing-section-light': 'light: missing section',
    'missing-section-volume': 'volume: missing section',
    'missing-section-shadow': 'shadow: missing section',
    'missing-volume.file': 'volume.file: missing required field',
    'missing-camera.fov': 'camera.fov: missing required field',
    'missing-tf.points': 'transfer_function.points: missing required field',
    'missing-tf.range': 'transfer_function.range: missing required field',
    'missing-shadow.resolution': 'shadow.resolution: missing required field',
    'missing-render.step': 'render.step: missing required field',
    'missing-light.position': 'light: give exactly one of position (a point light) and '
                              'direction (a directional light), got neither',
    'light-both': 'light: give exactly one of position (a point light) and direction '
                  '(a directional light), got both',
    'light-direction-zero': 'light.direction: must not be zero',
    'light-intensity-negative': 'light.intensity: must be >= 0, got -0.5',
    'light-color': 'light.color: unknown field (known: position, step, direction, intensity)',
    'fov-string': "camera.fov: must be a number, got 'wide'",
    'width-float': 'camera.width: must be an integer, got 512.0',
    'resolution-float': 'shadow.resolution[1]: must be an integer, got 64.0',
    'file-number': 'volume.file: must be a non-empty string, got 3',
    'file-empty': "volume.file: must be a non-empty string, got ''",
    'dataset-list': "volume.dataset: must be a non-empty string, got ['/data']",
    'shading-number': 'render.shading: must be one of none, shadow, exact, phong, got 1',
    'device-select-number': 'device.select: must be a non-empty string, got 0',
    'date-for-number': 'render.step: must be a number, got datetime.date(2020, 1, 1)',
    'fov-bool': 'camera.fov: must be a number, got True',
    'step-bool': 'render.step: must be a number, got False',
    'width-bool': 'camera.width: must be an integer, got True',
    'position-bool': 'camera.position[1]: must be a number, got True',
    'resolution-bool': 'shadow.resolution[0]: must be an integer, got True',
    'position-string': "camera.position: must be a list of 3 numbers, got '300, 200, 260'",
    'resolution-string': "shadow.resolution: must be a list of 3 numbers, got '64'",
    'points-string':
        "transfer_function.points: must be a non-empty list of [u, r, g, b, a], got 'linear'",
    'range-string': 'transfer_function.range: must be [min, max] or "auto", got \'automatic\'',
    'spacing-string': "volume.spacing: must be a list of 3 numbers, got '1'",
    'range-table':
        'transfer_function.range: must be [min, max] or "auto", got {\'min\': 0, \'max\': 1}',
    'fov-nan': 'camera.fov: must be finite, got nan',
    'step-inf': 'render.step: must be finite, got inf',
    'light-step-nan': 'light.step: must be finite, got nan',
    'position-nan': 'camera.position[1]: must be finite, got nan',
    'light-position-inf': 'light.position[0]: must be finite, got -inf',
    'range-inf': 'transfer_function.range[1]: must be finite, got inf',
    'points-nan': 'transfer_function.points[0][4]: must be finite, got nan',
    'origin-nan': 'volume.origin[0]: must be finite, got nan',
    'ambient-inf': 'render.ambient: must be finite, got -inf',
    'unit-distance-nan': 'transfer_function.unit_distance: must be finite, got nan',
    'phong-inf': 'phong.shininess: must be finite, got inf',
    'light-position-beyond-float32':
        "light.position[0]: is out of float32's range (the kernels'), got 1e+39",
    'ambient-beyond-float32': "render.ambient: is out of float32's range (the kernels'), got -3.5e+38",
    'step-negative': 'render.step: must be > 0, got -0.5',
    'step-zero': 'render.step: must be > 0, got 0.0',
    'light-step-negative': 'light.step: must be > 0, got -1.0',
    'fov-zero': 'camera.fov: must be in (0, 180), got 0.0',
    'fov-180': 'camera.fov: must be in (0, 180), got 180.0',
    'fov-negative': 'camera.fov: must be in (0, 180), got -30.0',
    'fov-huge': 'camera.fov: must be in (0, 180), got 270.0',
    'up-parallel': 'camera.up: is parallel to the view direction (look_at - position)',
    'up-antiparallel': 'camera.up: is parallel to the view direction (look_at - position)',
    'up-zero': 'camera.up: must not be zero',
    'look-at-equals-position': 'camera.look_at: must differ from camera.position',
    'position-beyond-float32': "camera.position[0]: is out of float32's range (the kernels'), got 1e+308",
    'width-zero': 'camera.width: must be >= 1, got 0',
    'height-negative': 'camera.height: must be >= 1, got -512',
    'resolution-zero': 'shadow.resolution[0]: must be >= 2 vertices, got 0',
    'resolution-negative': 'shadow.resolution[2]: must be >= 2 vertices, got -8',
    'resolution-length': 'shadow.resolution: must be a list of 3 numbers, got [64, 64]',
    'spacing-zero': 'volume.spacing[1]: must be > 0, got 0.0',
    'spacing-negative': 'volume.spacing[0]: must be > 0, got -1.0',
    'spacing-length': 'volume.spacing: must be a list of 3 numbers, got [1.0, 1.0]',
    'unit-distance-zero': 'transfer_function.unit_distance: must be > 0, got 0.0',
    'ambient-above-1': 'render.ambient: must be in [0, 1], got 1.5',
    'phong-negative': 'phong.diffuse: must be >= 0, got -0.1',
    'shading-unknown': "render.shading: must be one of none, shadow, exact, phong, got 'phongg'",
    'shading-case': "render.shading: must be one of none, shadow, exact, phong, got 'Shadow'",
    'exchange-unknown':
        "shadow.exchange: must be one of allreduce, allgather, exit-faces, got 'broadcast'",
    'traversal-unknown': "shadow.traversal: must be one of all-domains, block-walk, got 'random'",
    'range-max-equals-min': 'transfer_function.range: max must be > min, got [0.5, 0.5]',
    'range-max-below-min': 'transfer_function.range: max must be > min, got [1.0, 0.0]',
    'range-length': 'transfer_function.range: must be a list of 2 numbers, got [0.0, 0.5, 1.0]',
    'points-empty': 'transfer_function.points: must be a non-empty list of [u, r, g, b, a], got []',
    'points-unsorted':
        'transfer_function.points[2]: u must be sorted (non-decreasing), got 0.4 after 0.6',
    'points-short': 'transfer_function.points[0]: must be [u, r, g, b, a], got [0.0, 0, 0, 0]',
    'points-long': 'transfer_function.points[0]: must be [u, r, g, b, a], got [0.0, 0, 0, 0, 0, 0]',
    'points-not-nested': 'transfer_function.points[0]: must be [u, r, g, b, a], got 0.0',
    'points-u-above-1': 'transfer_function.points[1][0]: must be in [0, 1], got 1.5',
    'points-u-negative': 'transfer_function.points[0][0]: must be in [0, 1], got -0.1',
    'points-colour-negative': 'transfer_function.points[0][2]: must be in [0, 1], got -0.2',
    'points-alpha-above-1': 'transfer_function.points[0][4]: must be in [0, 1], got 1.01',
    'position-huge-int':
        'camera.position[0]: is out of range, got 100000000000000000000000000000000000000000000000000000000...',
    'termination-one': 'render.termination: must be in [0, 1), got 1.0',
    'termination-negative': 'render.termination: must be in [0, 1), got -0.001',
    'skip-empty-string': "render.skip_empty: must be true or false, got 'yes'",
    'shadow-method-unknown': "shadow.method: must be one of march, sweep, got 'raytrace'",
    'sweep-span-zero': 'shadow.sweep_span: must be >= 1, got 0',
    'sweep-step-zero': 'shadow.sweep_step: must be > 0, got 0.0',
    'tf-table-one': 'transfer_function.table: must be 0 or >= 2, got 1',
    'render-kernel-unknown': "render.kernel: must be one of auto, ray, lanes, spans, got 'simd'",
    'render-kernel-lanes-exact': 'render.kernel: lanes is built for render.shading none, '
                                 'shadow or phong (have exact); use ray or auto',
    'render-kernel-spans-exact': 'render.kernel: spans is built for render.shading none, '
                                 'shadow or phong (have exact); use ray or auto',
}


def _set(table: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    node = table
    for p in parents:
        node = node.setdefault(p, {})
    if value is DELETE:
        del node[last]
    else:
        node[last] = value


def _check_error(err: SceneError, path: Path, field: str) -> None:
    msg = str(err)
    assert path.name in msg and field in msg, msg
    assert msg.startswith(f"{path}: {field}: "), msg
    assert "\n" not in msg, msg


@pytest.mark.parametrize("edits, field", [pytest.param(e, f, id=i) for i, e, f in BAD])
def test_bad_scene_file(tmp_path, edits, field):
    table = example_table()
    for dotted, value in edits:
        _set(table, dotted, value)
    path = _write(tmp_path, toml_dumps(table), "bad-scene.toml")
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    _check_error(ei.value, path, field)


def test_every_bad_case_has_its_message():
    assert list(BAD_MESSAGES) == [i for i, _, _ in BAD]


@pytest.mark.parametrize("case, edits, field", [pytest.param(i, e, f, id=i) for i, e, f in BAD])
def test_bad_scene_table(case, edits, field):
    """Each bad table: the error names the field, in the exact words pinned."""
    table = example_table()
    for dotted, value in edits:
        _set(table, dotted, value)
    path = Path("some/dir/bad-table.toml")
    with pytest.raises(SceneError) as ei:
        scene_from_table(table, path)
    _check_error(ei.value, path, field)
    assert str(ei.value) == f"{path}: {BAD_MESSAGES[case]}"


@pytest.mark.parametrize("text", [
    "[camera\nfov = 30\n",
    "[camera]\nfov = \n",
    "[camera]\nfov = 30\nfov = 40\n",
    "[render]\nshading = exact\n",
    "\x00",
], ids=["unclosed-header", "no-value", "duplicate-key", "bare-string", "nul"])
def test_invalid_toml(tmp_path, text):
    path = _write(tmp_path, text, "broken.toml")
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    assert str(ei.value).startswith(f"{path}: "), str(ei.value)


def test_missing_scene_file(tmp_path):
    path = tmp_path / "no-such-scene.toml"
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    assert str(ei.value).startswith(f"{path}: ")


def test_scene_path_is_a_directory(tmp_path):
    path = tmp_path / "adir.toml"
    path.mkdir()
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    assert str(ei.value).startswith(f"{path}: ")


def test_scene_file_not_utf8(tmp_path):
    path = tmp_path / "latin1.toml"
    path.write_bytes(EXAMPLE.replace("/data", "/d\xe9ta").encode("latin-1"))
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    assert str(ei.value).startswith(f"{path}: ")


def test_scene_file_too_deeply_nested(tmp_path):
    path = _write(tmp_path, "a = " + "[" * 5000 + "]" * 5000 + "\n", "deep.toml")
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    assert str(ei.value).startswith(f"{path}: ")


# ---------------------------------------------------------------------------
# The schema (scene._SECTIONS) is what the parser runs on

# kind -> (a value of the wrong type, the problem the message must give)
WRONG_TYPE = {
    "str": (3, "must be a non-empty string, got 3"),
    "choice": (3, "must be one of {choices}, got 3"),
    "bool": (1, "must be true or false, got 1"),
    "float": ("x", "must be a number, got 'x'"),
    "int": (1.5, "must be an integer, got 1.5"),
    "vec3": ("x", "must be a list of 3 numbers, got 'x'"),
    "dir3": ("x", "must be a list of 3 numbers, got 'x'"),
    "ivec3": ("x", "must be a list of 3 numbers, got 'x'"),
    "range": (5, 'must be [min, max] or "auto", got 5'),
    "points": ("x", "must be a non-empty list of [u, r, g, b, a], got 'x'"),
}
SCHEMA_FIELDS = [(sec, k, f) for sec, spec in S._SECTIONS.items() for k, f in spec.fields.items()]


def test_every_kind_has_a_wrong_type_case():
    assert set(WRONG_TYPE) == set(S._KINDS)
    assert {f.kind for _, _, f in SCHEMA_FIELDS} == set(S._KINDS)      # no kind unused


@pytest.mark.parametrize("sec, key, field", SCHEMA_FIELDS,
                         ids=[f"{s}.{k}" for s, k, _ in SCHEMA_FIELDS])
def test_every_field_rejects_a_wrong_type(sec, key, field):
    table = example_table()
    value, problem = WRONG_TYPE[field.kind]
    table.setdefault(sec, {})[key] = value
    path = Path("d/wrong.toml")
    with pytest.raises(SceneError) as ei:
        scene_from_table(table, path)
    problem = problem.format(choices=", ".join(field.choices))
    assert str(ei.value) == f"{path}: {sec}.{key}: {problem}"


@pytest.mark.parametrize("kind, value, index, problem", [
    ("vec3", [1.0, "a", 2.0], 1, "must be a number, got 'a'"),
    ("vec3", [1.0, 2.0, True], 2, "must be a number, got True"),
    ("ivec3", [2, 2.5, 2], 1, "must be an integer, got 2.5"),
    ("ivec3", ["2", 2, 2], 0, "must be an integer, got '2'"),
    ("range", [0.0, "1"], 1, "must be a number, got '1'"),
    ("points", [[0, 0, 0, 0, "a"]], 0, "must be a number, got 'a'"),
])
def test_kinds_check_every_element(kind, value, index, problem):
    c = S._Checker(Path("k.toml"))
    with pytest.raises(SceneError) as ei:
        S._KINDS[kind](c, "sec.f", value, S.Field(kind))
    where = f"sec.f[{index}][4]" if kind == "points" else f"sec.f[{index}]"
    assert str(ei.value) == f"k.toml: {where}: {problem}"


@pytest.mark.parametrize("kind, raw, typed", [
    ("str", "a", "a"), ("bool", False, False), ("float", 2, 2.0), ("int", 3, 3), ("vec3", [1, 2, 3.5], (1.0, 2.0, 3.5)),
    ("ivec3", [2, 3, 4], (2, 3, 4)), ("range", "auto", None), ("range", [0, 2], (0.0, 2.0)),
    ("points", [[0, 0, 0, 0, 0], [1, 1, 1, 1, 1]], ((0.0,) * 5, (1.0,) * 5)),
])
def test_kinds_return_typed_values(kind, raw, typed):
    v = S._KINDS[kind](S._Checker(Path("k.toml")), "sec.f", raw, S.Field(kind))
    assert v == typed
    assert [type(x) for x in (v if isinstance(v, tuple) else [v])] == \
        [type(x) for x in (typed if isinstance(typed, tuple) else [typed])]


def test_schema_matches_the_dataclasses():
    scene_fields = [f.name for f in dataclasses.fields(Scene)]
    # a Scene field per section: its name, or the tuple's name for one that repeats
    assert scene_fields == ["path", *(spec.many or sec for sec, spec in S._SECTIONS.items())]
    assert "table" not in scene_fields
    for sec, spec in S._SECTIONS.items():
        if spec.cls is not None:
            assert list(spec.fields) == [f.name for f in dataclasses.fields(spec.cls)], sec


def test_the_schema_kind_is_what_is_checked(monkeypatch):
    """Change a field's kind in the schema and the parser follows it."""
    table = example_table()                                 # camera.fov = 30.0
    assert scene_from_table(table, "x.toml").camera.fov == 30.0
    monkeypatch.setitem(S._SECTIONS["camera"].fields, "fov", S.Field("int"))
    with pytest.raises(SceneError) as ei:
        scene_from_table(table, "x.toml")
    assert str(ei.value) == "x.toml: camera.fov: must be an integer, got 30.0"
    # and its check
    monkeypatch.setitem(S._SECTIONS["render"].fields, "step",
                        S.Field("float", check=S._limit(lambda v: v > 1, "> 1")))
    table["camera"]["fov"] = 30
    with pytest.raises(SceneError) as ei:
        scene_from_table(table, "x.toml")
    assert str(ei.value) == "x.toml: render.step: must be > 1, got 0.5"


def test_optional_fields_take_the_dataclass_defaults(monkeypatch):
    """A default lives in one place: the dataclass field."""
    monkeypatch.setattr(S.ShadowSpec.__dataclass_fields__["traversal"], "default", "all-domains")
    assert scene_from_table(example_table(), "x.toml").shadow.traversal == "all-domains"


# ---------------------------------------------------------------------------
# --set overrides

@pytest.mark.parametrize("text, keys, value", [
    ("camera.fov=45", ["camera", "fov"], 45),
    ("camera.fov = 45.5", ["camera", "fov"], 45.5),
    ("camera.position=[1, 2.5, -3]", ["camera", "position"], [1, 2.5, -3]),
    ("render.shading=exact", ["render", "shading"], "exact"),
    ('render.shading="exact"', ["render", "shading"], "exact"),
    ("shadow.exchange=exit-faces", ["shadow", "exchange"], "exit-faces"),
    ("volume.file=inputs/other file.h5", ["volume", "file"], "inputs/other file.h5"),
    ("device.select=0:1", ["device", "select"], "0:1"),
    ("transfer_function.range=auto", ["transfer_function", "range"], "auto"),
    ("phong={diffuse = 0.5}", ["phong"], {"diffuse": 0.5}),
    ("x.y=true", ["x", "y"], True),
    ("a=b=c", ["a"], "b=c"),
])
def test_parse_override(text, keys, value):
    assert parse_override(text) == (keys, value)


def test_parse_override_nan_inf():
    assert math.isnan(parse_override("camera.fov=nan")[1])
    assert parse_override("render.step=-inf")[1] == -math.inf


@pytest.mark.parametrize("text", ["camera.fov", "=3", "camera..fov=3", ".fov=3", "camera.=3"])
def test_parse_override_bad(text):
    with pytest.raises(SceneError) as ei:
        parse_override(text)
    assert text in str(ei.value)


def test_overrides_applied(tmp_path):
    path = _write(tmp_path, EXAMPLE)
    s = load_scene(path, [
        "camera.fov=45", "camera.width=640", "camera.position=[10, 20.5, 30]",
        "render.shading=exact", "render.step=0.125", "shadow.exchange=exit-faces",
        "shadow.traversal=all-domains", "transfer_function.range=auto",
        "phong.diffuse=0.4", "device.select=0:1", "volume.file=other/v.h5",
    ])
    assert s.camera.fov == 45.0 and s.camera.width == 640 and s.camera.height == 512
    assert s.camera.position == (10.0, 20.5, 30.0)
    assert s.render.shading == "exact" and s.render.step == 0.125
    assert s.lights[0].step == 0.5                    # set in the file: not re-defaulted
    assert s.shadow.exchange == "exit-faces" and s.shadow.traversal == "all-domains"
    assert s.transfer_function.range is None
    assert s.phong == PhongSpec(0.4, 0.3, 20.0)
    assert s.device == "0:1"
    assert s.volume.file == tmp_path / "other" / "v.h5"


def test_override_new_optional_fields(tmp_path):
    path = _write(tmp_path, MINIMAL)
    s = load_scene(path, ["light.step=0.1", "phong.shininess=5", "volume.spacing=[1, 2, 3]",
                          "transfer_function.unit_distance=2"])
    assert s.lights[0].step == 0.1
    assert s.phong == PhongSpec(0.7, 0.3, 5.0)
    assert s.volume.spacing == (1.0, 2.0, 3.0)
    assert s.transfer_function.unit_distance == 2.0
    # without the override, light.step follows render.step
    assert load_scene(path, ["render.step=2"]).lights[0].step == 2.0


def test_composite_section(tmp_path):
    """[composite] is optional: direct-send, k = 8 by default; --set picks a
    method and k; an unknown method or k < 2 is refused, naming the field."""
    from miniapp.registry import COMPOSITORS
    from miniapp.scene import CompositeSpec
    path = _write(tmp_path, MINIMAL)
    assert load_scene(path).composite == CompositeSpec("direct-send", 8)
    for m in COMPOSITORS:
        assert load_scene(path, [f"composite.method={m}"]).composite.method == m
    s = load_scene(path, ["composite.method=radix-k", "composite.radix=4"])
    assert s.composite == CompositeSpec("radix-k", 4)
    with pytest.raises(SceneError, match=r"composite\.method"):
        load_scene(path, ["composite.method=tree"])
    with pytest.raises(SceneError, match=r"composite\.radix: must be >= 2, got 1"):
        load_scene(path, ["composite.radix=1"])
    with pytest.raises(SceneError, match=r"composite\.radix"):
        load_scene(path, ["composite.radix=2.5"])


def test_later_override_wins(tmp_path):
    path = _write(tmp_path, EXAMPLE)
    assert load_scene(path, ["camera.fov=40", "camera.fov=50"]).camera.fov == 50.0


@pytest.mark.parametrize("override, field", [
    ("camera.zoom=2", "camera.zoom"),
    ("render.extra.deep=1", "render.extra"),
    ("lights.position=[0, 0, 0]", "lights"),
    ("fov=30", "fov"),
    ("camera=5", "camera"),
    ("camera.fov=200", "camera.fov"),
    ("camera.fov=0", "camera.fov"),
    ("camera.fov=nan", "camera.fov"),
    ("camera.fov=true", "camera.fov"),
    ("camera.fov=wide", "camera.fov"),
    ("render.step=-1", "render.step"),
    ("light.step=0", "light.step"),
    ("camera.width=0", "camera.width"),
    ("camera.width=512.0", "camera.width"),
    ("camera.up=[-236.5, -136.5, -196.5]", "camera.up"),
    ("camera.look_at=[300, 200, 260]", "camera.look_at"),
    ("camera.position=1,2,3", "camera.position"),
    ("camera.position=[1, 2", "camera.position"),
    ("shadow.resolution=[64, 0, 64]", "shadow.resolution[1]"),
    ("shadow.exchange=bcast", "shadow.exchange"),
    ("render.shading=gouraud", "render.shading"),
    ("transfer_function.range=[1, 0]", "transfer_function.range"),
    ("transfer_function.points=[[0.5, 0, 0, 0, 0], [0.2, 1, 1, 1, 1]]",
     "transfer_function.points[1]"),
    ("volume.spacing=[1, 1, 0]", "volume.spacing[2]"),
])
def test_override_invalid(tmp_path, override, field):
    path = _write(tmp_path, EXAMPLE)
    with pytest.raises(SceneError) as ei:
        load_scene(path, [override])
    _check_error(ei.value, path, field)


@pytest.mark.parametrize("override", ["camera.fov.x=1", "transfer_function.points.0=1",
                                      "volume.file.name=x"])
def test_override_through_a_value(tmp_path, override):
    path = _write(tmp_path, EXAMPLE)
    with pytest.raises(SceneError) as ei:
        load_scene(path, [override])
    assert override in str(ei.value)


def test_override_does_not_mutate_input():
    table = example_table()
    before = copy.deepcopy(table)
    out = apply_overrides(table, ["camera.fov=45", "camera.position=[1, 2, 3]",
                                  "phong.diffuse=0.1", "newsec.x=1",
                                  "transfer_function.points=[[0, 0, 0, 0, 0]]"])
    assert table == before
    assert out["camera"]["fov"] == 45 and out["newsec"] == {"x": 1}
    # nothing is shared with the input either
    out["camera"]["up"].append(9.0)
    out["transfer_function"]["range"][0] = -1.0
    out["volume"]["dataset"] = "changed"
    assert table == before
    assert apply_overrides(table, []) == before


def test_override_keeps_datetimes():
    table = example_table()
    table["volume"]["file"] = dt.datetime(2020, 1, 2, 3, 4, 5)
    out = apply_overrides(table, ["camera.fov=45"])
    assert out["volume"]["file"] == dt.datetime(2020, 1, 2, 3, 4, 5)


# ---------------------------------------------------------------------------
# content_hash

def test_content_hash_equal_for_equal_values(tmp_path):
    a = scene_from_table(example_table(), tmp_path / "a.toml")
    b = scene_from_table(example_table(), tmp_path / "b.toml")
    assert a.content_hash() == b.content_hash()
    # the order of sections and keys does not matter
    t = example_table()
    shuffled = {sec: dict(reversed(list(t[sec].items()))) for sec in reversed(list(t))}
    assert scene_from_table(shuffled, tmp_path / "c.toml").content_hash() == a.content_hash()
    # the same file read twice
    p = _write(tmp_path, EXAMPLE)
    assert load_scene(p).content_hash() == load_scene(p).content_hash() == a.content_hash()
    assert re.fullmatch(r"[0-9a-f]{16}", a.content_hash())
    # spelled differently, parsed the same: 30 and 30.0, defaults written out or not
    t = example_table()
    t["camera"]["fov"] = 30
    t["shadow"]["exchange"] = "allreduce"
    del t["phong"]
    assert scene_from_table(t, tmp_path / "d.toml").content_hash() == a.content_hash()


def test_content_hash_follows_the_volume_file_not_the_scene_file(tmp_path):
    a = scene_from_table(example_table(), tmp_path / "a.toml")
    # another folder, the same relative volume path: another volume file
    b = scene_from_table(example_table(), tmp_path / "other" / "b.toml")
    assert b.volume.file != a.volume.file and b.content_hash() != a.content_hash()
    # another folder, the same volume file named absolutely: the same scene
    t = example_table()
    t["volume"]["file"] = str(a.volume.file)
    c = scene_from_table(t, tmp_path / "other" / "c.toml")
    assert c.volume == a.volume and c.content_hash() == a.content_hash()


def test_content_hash_of_a_replaced_scene(tmp_path):
    p = _write(tmp_path, EXAMPLE)
    base = load_scene(p)
    parsed = load_scene(p, ["camera.fov=45", "shadow.resolution=[8, 9, 10]", "light.step=0.25"])
    made = dataclasses.replace(
        base, camera=dataclasses.replace(base.camera, fov=45.0),
        shadow=dataclasses.replace(base.shadow, resolution=(8, 9, 10)),
        lights=(dataclasses.replace(base.lights[0], step=0.25),))
    assert made == parsed and made.content_hash() == parsed.content_hash()
    assert made.content_hash() != base.content_hash()
    # equal values of another Python type hash the same: 45 == 45.0
    as_int = dataclasses.replace(made, camera=dataclasses.replace(made.camera, fov=45))
    assert as_int == parsed and as_int.content_hash() == made.content_hash()
    # and back again
    undone = dataclasses.replace(made, camera=base.camera, shadow=base.shadow, lights=base.lights)
    assert undone.content_hash() == base.content_hash()


def _other(v):
    """A value of the same type as v that is not equal to it."""
    if v is None:
        return (1.0, 2.0, 3.0)           # origin/spacing (a vector), range (any pair)
    if isinstance(v, str):
        return v + "x"
    if isinstance(v, Path):
        return v.with_name("other.h5")
    if isinstance(v, (int, float)):
        return v + 1 if v < 1 else v / 2
    if isinstance(v, tuple):
        return (_other(v[0]), *v[1:])
    raise TypeError(v)


def _all_fields():
    s = scene_from_table(example_table(), "x.toml")
    for f in dataclasses.fields(s):
        part = getattr(s, f.name)
        if f.name == "path":
            continue
        if isinstance(part, tuple) and part and dataclasses.is_dataclass(part[0]):
            part = part[0]                       # lights: the first one's fields
        if dataclasses.is_dataclass(part):
            for g in dataclasses.fields(part):
                yield f.name, g.name
        else:
            yield f.name, None


@pytest.mark.parametrize("section, name", list(_all_fields()),
                         ids=[f"{a}.{b}" if b else a for a, b in _all_fields()])
def test_content_hash_changes_with_any_replaced_field(section, name):
    s = scene_from_table(example_table(), "x.toml")
    part = getattr(s, section)
    many = isinstance(part, tuple)
    if many:
        part = part[0]
    if name is None:
        changed = dataclasses.replace(s, **{section: _other(part)})
    else:
        value = _other(getattr(part, name))
        new = dataclasses.replace(part, **{name: value})
        changed = dataclasses.replace(s, **{section: (new,) if many else new})
    assert changed != s
    assert changed.content_hash() != s.content_hash()
    # the file's own name plays no part
    assert dataclasses.replace(s, path=Path("elsewhere/y.toml")).content_hash() == s.content_hash()


def test_every_scene_field_is_covered_by_the_hash_test():
    covered = {(a, b) for a, b in _all_fields()}
    assert ("camera", "fov") in covered and ("device", None) in covered
    expected = sum(len(dataclasses.fields(spec.cls)) if spec.cls else 1
                   for spec in S._SECTIONS.values())
    assert len(covered) == expected == 37      # 25 + light direction, intensity + composite method, radix
    #   + render skip_empty, termination, kernel + shadow method, sweep_span, sweep_step,
    #   skip_hidden + transfer_function table


@pytest.mark.parametrize("override", [
    "camera.fov=31", "camera.width=513", "camera.position=[300, 200, 261]",
    "render.shading=exact", "render.step=0.25", "render.ambient=0.3",
    "light.position=[-100, 250, 61]", "light.step=0.25", "shadow.resolution=[64, 64, 65]",
    "shadow.exchange=allgather", "shadow.traversal=all-domains",
    "render.skip_empty=false", "render.termination=0.001", "render.termination=0",
    "shadow.method=sweep", "shadow.sweep_span=4", "shadow.sweep_step=2",
    "shadow.skip_hidden=true",
    "transfer_function.table=1024",
    "transfer_function.range=auto", "transfer_function.unit_distance=2",
    "transfer_function.points=[[0, 0, 0, 0, 0], [1, 1, 1, 1, 0.7]]",
    "volume.file=inputs/other.h5", "volume.dataset=/other", "volume.spacing=[1, 1, 2]",
    "phong.shininess=21",
])
def test_content_hash_changes_with_a_field(tmp_path, override):
    p = _write(tmp_path, EXAMPLE)
    assert load_scene(p, [override]).content_hash() != load_scene(p).content_hash()


# ---------------------------------------------------------------------------
# Property tests: the parser returns a Scene or raises SceneError, nothing else.

KNOWN_NAMES = sorted({"volume", "transfer_function", "camera", "render", "light", "shadow",
                      "phong", "device", "file", "dataset", "origin", "spacing", "range",
                      "unit_distance", "points", "position", "look_at", "up", "fov", "width",
                      "height", "shading", "step", "ambient", "resolution", "exchange",
                      "traversal", "method", "sweep_span", "sweep_step", "skip_hidden", "table", "skip_empty", "termination", "diffuse", "specular", "shininess", "select"})
KNOWN_WORDS = [*SHADING_MODES, "auto", *EXCHANGE_MODES, *TRAVERSALS, "0:0", "", "/data", "x.h5"]

_text = st.text(st.characters(exclude_categories=("Cs",)), max_size=12)
keys = st.sampled_from(KNOWN_NAMES) | _text
scalars = (
    st.integers(-(2 ** 63), 2 ** 63 - 1)
    | st.integers(-3, 600)
    | st.integers()                              # beyond 64 bits: tomllib reads those too
    | st.floats()                                # includes nan and +-inf
    | st.sampled_from([0.0, -0.0, 0.5, 1.0, 180.0, math.nan, math.inf, -math.inf, 1e308])
    | st.booleans()
    | st.sampled_from(KNOWN_WORDS) | _text
    | st.dates() | st.times() | st.datetimes()
)
numbers = st.integers(-3, 600) | st.floats(-2.0, 600.0) | st.sampled_from([math.nan, 1e308])
toml_values = st.recursive(
    scalars
    | st.lists(numbers, min_size=2, max_size=3)             # near-valid vectors
    | st.lists(st.lists(numbers, min_size=5, max_size=5), max_size=4),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(keys, inner, max_size=3),
    max_leaves=10,
)


def _locations(node, prefix=()):
    yield prefix, node
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _locations(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _locations(v, prefix + (i,))


def _at(table, loc):
    node = table
    for k in loc:
        node = node[k]
    return node


@st.composite
def mutated_tables(draw):
    table = example_table()
    if draw(st.booleans()):
        table = tomllib.loads(MINIMAL)
    for _ in range(draw(st.integers(1, 6))):
        locs = list(_locations(table))
        op = draw(st.sampled_from(["delete", "insert", "replace", "replace", "tweak", "tweak"]))
        if op == "insert":
            containers = [loc for loc, v in locs if isinstance(v, (dict, list))]
            loc = draw(st.sampled_from(containers))
            node = _at(table, loc)
            value = draw(toml_values)
            if isinstance(node, dict):
                node[draw(keys)] = value
            else:
                node.insert(draw(st.integers(0, len(node))), value)
            continue
        # whole sections last: sampled_from leans towards the first entries
        inner = [loc for loc, _ in locs if len(loc) > 1] + [loc for loc, _ in locs if len(loc) == 1]
        if not inner:
            continue
        loc = draw(st.sampled_from(inner))
        parent = _at(table, loc[:-1])
        if op == "tweak":
            # a value of the same kind: mostly still valid, or just out of range
            leaves = [l for l, v in locs if l and not isinstance(v, (dict, list))]
            if not leaves:
                continue
            loc = draw(st.sampled_from(leaves))
            old = _at(table, loc)
            if isinstance(old, str):
                new = draw(st.sampled_from(KNOWN_WORDS))
            elif isinstance(old, (int, float)) and not isinstance(old, bool):
                new = draw(st.integers(-2, 600) | st.floats(-1.0, 600.0)
                           | st.floats(0.0, 1.0) | st.sampled_from([0, 1, 2, 179.9, 180]))
            else:
                new = draw(toml_values)
            _at(table, loc[:-1])[loc[-1]] = new
        elif op == "delete":
            del parent[loc[-1]]
        elif len(loc) == 1:
            # a whole section: a random table (mostly) or a random value
            parent[loc[-1]] = draw(st.dictionaries(keys, toml_values, max_size=4) | toml_values)
        else:
            parent[loc[-1]] = draw(toml_values)
    return table


def _check_scene(s: Scene) -> None:
    """A Scene that came back is within the ranges of MODEL.md section 0."""
    def finite(*xs):
        return all(isinstance(x, float) and math.isfinite(x) for x in xs)

    assert isinstance(s, Scene)
    assert isinstance(s.volume.file, Path) and s.volume.dataset
    assert s.volume.origin is None or finite(*s.volume.origin)
    assert s.volume.spacing is None or (finite(*s.volume.spacing) and min(s.volume.spacing) > 0)
    tf = s.transfer_function
    assert tf.range is None or (finite(*tf.range) and tf.range[1] > tf.range[0])
    assert tf.unit_distance is None or (finite(tf.unit_distance) and tf.unit_distance > 0)
    assert tf.points and all(len(p) == 5 and finite(*p) and all(0 <= x <= 1 for x in p)
                             for p in tf.points)
    assert all(a[0] <= b[0] for a, b in zip(tf.points, tf.points[1:]))
    cam = s.camera
    assert finite(*cam.position, *cam.look_at, *cam.up) and 0 < cam.fov < 180
    assert type(cam.width) is int and type(cam.height) is int and cam.width >= 1 <= cam.height
    view = [b - a for a, b in zip(cam.position, cam.look_at)]
    assert finite(*view) and any(view)
    assert s.render.shading in SHADING_MODES
    assert finite(s.render.step, s.render.ambient, s.lights[0].step, *s.lights[0].position)
    assert s.render.step > 0 and s.lights[0].step > 0 and 0 <= s.render.ambient <= 1
    assert all(type(r) is int and r >= 2 for r in s.shadow.resolution)
    assert s.shadow.exchange in EXCHANGE_MODES
    assert s.shadow.traversal in TRAVERSALS
    assert finite(s.phong.diffuse, s.phong.specular, s.phong.shininess)
    assert min(s.phong.diffuse, s.phong.specular, s.phong.shininess) >= 0
    assert s.device is None or (isinstance(s.device, str) and s.device)
    assert isinstance(s.content_hash(), str)


def _scene_or_scene_error(call, path):
    try:
        s = call()
    except SceneError as e:
        assert str(e).startswith(f"{path}: ") or str(e).startswith("--set "), str(e)
        return None
    _check_scene(s)
    return s


@settings(max_examples=300, deadline=None)
@given(mutated_tables())
def test_property_random_tables(table):
    before = copy.deepcopy(table)
    path = Path("dir/prop.toml")
    _scene_or_scene_error(lambda: scene_from_table(table, path), path)
    _scene_or_scene_error(lambda: scene_from_table(apply_overrides(table, []), path), path)
    assert _toml_value(table) == _toml_value(before)          # not mutated (nan-safe)


@pytest.fixture(scope="module")
def prop_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("prop")


@st.composite
def scene_texts(draw):
    kind = draw(st.sampled_from(["table", "table", "corrupted", "text", "bytes"]))
    if kind == "bytes":
        return draw(st.binary(max_size=200))
    if kind == "text":
        return draw(st.text(max_size=200)).encode("utf-8", "surrogatepass")
    text = toml_dumps(draw(mutated_tables()))
    if kind == "corrupted":
        lines = text.splitlines(keepends=True)
        for _ in range(draw(st.integers(1, 3))):
            i = draw(st.integers(0, len(lines)))
            if lines and draw(st.booleans()):
                del lines[min(i, len(lines) - 1)]
            else:
                lines.insert(i, draw(st.text(max_size=20)) + "\n")
        text = "".join(lines)
    return text.encode("utf-8", "surrogatepass")


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=scene_texts(),
       overrides=st.lists(st.sampled_from(["camera.fov=45", "render.shading=exact",
                                           "camera.zoom=1", "camera.fov.x=1"])
                          | st.text(max_size=30), max_size=2))
def test_property_random_files(prop_dir, data, overrides):
    path = prop_dir / "random-scene.toml"
    path.write_bytes(data)
    _scene_or_scene_error(lambda: load_scene(path), path)
    _scene_or_scene_error(lambda: load_scene(path, overrides), path)


# ---------------------------------------------------------------------------
# Several lights, directional lights (MODEL.md 0 and 4)

LIGHTS_TOML = '''
[[light]]
position = [-100.0, 250.0, 60.0]
intensity = 0.6

[[light]]
direction = [0.0, -2.0, 0.0]
step = 0.25
'''


def test_several_lights_parse(tmp_path):
    text = EXAMPLE[:EXAMPLE.index("[light]")] + LIGHTS_TOML + EXAMPLE[EXAMPLE.index("[shadow]"):]
    s = load_scene(_write(tmp_path, text))
    point, sun = s.lights
    assert point == Light((-100.0, 250.0, 60.0), 0.5, None, 0.6)     # step = render.step
    assert sun.position is None and sun.direction == (0.0, -1.0, 0.0)  # normalised
    assert sun.step == 0.25 and sun.intensity == 1.0 and sun.directional
    assert not point.directional
    # --set reaches one table of a [[light]] list
    s2 = load_scene(_write(tmp_path, text), ["light[1].intensity=0.5", "light[0].step=2"])
    assert s2.lights[1].intensity == 0.5 and s2.lights[0].step == 2.0
    assert s2.content_hash() != s.content_hash()


@pytest.mark.parametrize("edit, message", [
    ('[[light]]\nposition = [1, 2, 3]\n[[light]]\nposition = [1, 2]\n',
     "light[1].position: must be a list of 3 numbers, got [1, 2]"),
    ('[[light]]\nposition = [1, 2, 3]\n[[light]]\nposition = [1, 2, 3]\ndirection = [1, 0, 0]\n',
     "light[1]: give exactly one of position (a point light) and direction (a directional "
     "light), got both"),
    ('[[light]]\ndirection = [0.0, 0.0, 0.0]\n', "light[0].direction: must not be zero"),
    ('[[light]]\ndirection = [1, 0, 0]\nintensity = -1\n',
     "light[0].intensity: must be >= 0, got -1.0"),
    ('[[light]]\ndirection = [1, 0, 0]\nsize = 3\n',
     "light[0].size: unknown field (known: position, step, direction, intensity)"),
    ('light = []\n', "light: must be a table, or a non-empty list of tables ([[light]])"),
])
def test_bad_light_tables_are_one_clear_error(tmp_path, edit, message):
    head = EXAMPLE[:EXAMPLE.index("[light]")]
    if edit.startswith("light = "):      # a bare key must come before the first table
        head = edit + head
        edit = ""
    text = head + edit + EXAMPLE[EXAMPLE.index("[shadow]"):]
    path = _write(tmp_path, text)
    with pytest.raises(SceneError) as ei:
        load_scene(path)
    assert str(ei.value) == f"{path}: {message}"


def test_set_on_a_missing_light_index_is_one_clear_error(tmp_path):
    path = _write(tmp_path, EXAMPLE)
    with pytest.raises(SceneError) as ei:
        load_scene(path, ["light[2].intensity=1"])
    assert "the scene has one [light] table, no [2]" in str(ei.value)
    # the one [light] is light[0]
    assert load_scene(path, ["light[0].intensity=0.25"]).lights[0].intensity == 0.25
    lights = EXAMPLE[:EXAMPLE.index("[light]")] + "[[light]]\nposition = [1.0, 2.0, 3.0]\n\n" \
        + EXAMPLE[EXAMPLE.index("[shadow]"):]
    with pytest.raises(SceneError) as ei:
        load_scene(_write(tmp_path, lights), ["light[1].intensity=1"])
    assert "light has 1 [[light]] table(s), no [1]" in str(ei.value)
