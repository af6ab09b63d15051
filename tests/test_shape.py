"""The code's shape, held (issue 7): no import cycle under miniapp/, no
function longer than 80 lines, no kernel with more than 24 parameters, and
every kernel argument struct packed on the host the size the device sees."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import numpy as np
import pyopencl as cl
import pytest

from miniapp import kernels
from miniapp.device import CL_DIR

PKG = Path(__file__).resolve().parents[1] / "miniapp"
MAX_FUNCTION_LINES = 80
MAX_KERNEL_PARAMS = 24


def _modules() -> dict[str, Path]:
    out = {}
    for p in PKG.rglob("*.py"):
        parts = p.relative_to(PKG.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = p
    return out


def _imports(name: str, path: Path, mods) -> set[str]:
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for n in ast.walk(ast.parse(path.read_text())):
        if isinstance(n, ast.ImportFrom):
            base = pkg.split(".")
            base = base[:len(base) - (n.level - 1)] if n.level else []
            tgt = ".".join(base + ([n.module] if n.module else [])) if n.level else n.module
            out |= {c for c in [tgt, *(f"{tgt}.{a.name}" for a in n.names)] if c in mods}
        elif isinstance(n, ast.Import):
            out |= {a.name for a in n.names if a.name in mods}
    return out - {name}


def test_no_import_cycle():
    mods = _modules()
    graph = {m: _imports(m, p, mods) for m, p in mods.items()}
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in graph[m]:
            assert state.get(d) != 1, "import cycle: " + " -> ".join(stack[stack.index(d):] + [d])
            if d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert len(graph) > 20 and any(graph.values())     # the walk saw the package


def test_no_function_longer_than_80_lines():
    long = []
    for p in PKG.rglob("*.py"):
        for n in ast.walk(ast.parse(p.read_text())):
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)):
                lines = n.end_lineno - n.lineno + 1
                if lines > MAX_FUNCTION_LINES:
                    long.append(f"{p.relative_to(PKG.parent)}:{n.lineno} {n.name} ({lines} lines)")
    assert not long, long


def _kernel_params(source: str, defines: dict) -> dict[str, int]:
    """Parameters of each __kernel after the preprocessor's view of SHADING_ARGS."""
    text = re.sub(r"/\*.*?\*/", "", source, flags=re.S)
    out = {}
    for m in re.finditer(r"__kernel\s+void\s+(\w+)\s*\((.*?)\)\s*\{", text, re.S):
        body = m.group(2)
        if "SHADING_ARGS" in body:
            body = body.replace("SHADING_ARGS", defines.get("SHADING_ARGS", ""))
        # An option's one extra argument (transfer_function.table's view
        # table, shadow.skip_hidden's mask): counted, the larger build.
        for option in ("VIEW_TABLE_ARG", "HIDDEN_ARG"):
            body = body.replace(option, "__global const float *option_arg,")
        out[m.group(1)] = len([a for a in body.split(",") if a.strip()])
    return out


def _shading_args(code: int) -> str:
    src = (CL_DIR / "render.cl").read_text()
    block = re.search(r"#if SHADING == 1(.*?)#else", src, re.S).group(1)
    parts = re.split(r"#elif SHADING == \d", block)
    text = parts[code - 1] if code else ""
    m = re.search(r"#define SHADING_ARGS(.*)", text.replace("\\\n", " "))
    return m.group(1) if m else ""


@pytest.mark.parametrize("source", ["render.cl", "shadow_local.cl", "shadow_global.cl",
                                    "shadow_sweep.cl", "bench.cl"])
def test_no_kernel_takes_more_than_24_parameters(source):
    text = (CL_DIR / source).read_text()
    codes = range(4) if source == "render.cl" else [0]
    for code in codes:
        counts = _kernel_params(text, {"SHADING_ARGS": _shading_args(code)})
        assert counts, source
        for k, n in counts.items():
            assert 1 <= n <= MAX_KERNEL_PARAMS, (source, code, k, n)


STRUCTS = {"volume_t": kernels.VOLUME_T, "tf_t": kernels.TF_T, "camera_t": kernels.CAMERA_T,
           "light_t": kernels.LIGHT_T, "grid_t": kernels.GRID_T, "phong_t": kernels.PHONG_T}


def test_structs_match_the_device_layout(device):
    """sizeof and every member's offset on the device equal the host dtype's."""
    header = (CL_DIR / "common.h").read_text()
    lines = []
    for name, dt in STRUCTS.items():
        lines.append(f"out[k++] = sizeof({name});")
        lines += [f"out[k++] = offsetof({name}, {f});" for f in dt.names]
    src = header + "\n#define offsetof(t, m) ((int)(size_t)&(((t *)0)->m))\n" \
        "__kernel void layout(__global int *out) { int k = 0; " + " ".join(lines) + " }"
    prg = cl.Program(device.context, src).build()
    n = len(lines)
    buf = device.empty(4 * n)
    prg.layout(device.queue, (1,), None, buf)
    got = np.empty(n, np.int32)
    cl.enqueue_copy(device.queue, got, buf)
    want = []
    for dt in STRUCTS.values():
        want.append(dt.itemsize)
        want += [dt.fields[f][1] for f in dt.names]
    assert got.tolist() == want
