"""The VERIFY line's known answers (inputs/known_answers.toml) held to the
float64 model (tests/reference.py, written from MODEL.md): each answer was
recorded from the kernels' own image, so here each is worked out again,
independently, for its scene file and rank count.  A P-rank `shadow` answer
is the model's P-rank ideal (each rank's grid over its own block with the
exact T at its vertices, MODEL.md 7), which the kernels' P-rank image meets
to the accuracy bars; the answers' tolerance, 1e-4 per channel of the mean,
is what is asserted."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import h5py
import numpy as np
import pytest

from miniapp.decomposition import decompose
from miniapp.scene import load_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))
import reference as R  # noqa: E402

INPUTS = Path(__file__).resolve().parents[1] / "inputs"
ANSWERS = tomllib.loads((INPUTS / "known_answers.toml").read_text())
CASES = [(name, int(n)) for name, table in ANSWERS.items() for n in table]


def test_every_shipped_answer_is_here():
    assert ("default", 1) in CASES and ("default", 8) in CASES and ("lights", 1) in CASES
    assert all((INPUTS / f"{name}.toml").is_file() for name, _ in CASES)


@pytest.mark.parametrize("name,ranks", CASES, ids=[f"{n}-P{r}" for n, r in CASES])
def test_known_answer_is_the_models(name, ranks):
    sc = load_scene(INPUTS / f"{name}.toml")
    with h5py.File(sc.volume.file) as f:
        d = f[sc.volume.dataset]
        vol = d[...].astype(np.float32)
        origin = tuple(sc.volume.origin or d.attrs.get("origin", (0.0, 0.0, 0.0)))
        spacing = tuple(sc.volume.spacing or d.attrs.get("spacing", (1.0, 1.0, 1.0)))
    dims = vol.shape[::-1]
    boxes = None
    if sc.render.shading == "shadow" and ranks > 1:
        dec = decompose(dims, ranks, origin, spacing)
        boxes = [dec.bounds(r) for r in range(ranks)]
    img = R.render(sc, vol, origin, spacing, shadow_boxes=boxes)
    got = img.reshape(-1, 4).mean(axis=0)
    entry = ANSWERS[name][str(ranks)]
    want, tol = np.asarray(entry["mean_rgba"]), float(entry.get("tolerance", 1e-4))
    assert np.all(np.abs(got - want) <= tol), f"model {got}, known answer {want}"
    assert got[3] > 0.1                          # the scene shows something
