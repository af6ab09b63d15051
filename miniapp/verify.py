"""The run's own proof of its answer (XSBench's habit): the mean RGBA of the
final image, held against a known answer where one is recorded.

Known answers live beside the scene files, in ``known_answers.toml``: one
table per scene file (its name without ``.toml``), one entry per rank count,
for the scene exactly as shipped (no ``--set``, no ``--blocks``, one frame).
They were recorded on PoCL's CPU device; ``tolerance`` (absolute, per
channel of the mean) allows for another OpenCL device's float rounding
(OpenCL lets exp and log differ by a few ulps; over an image's mean that is
far below 1e-4, while a wrong sample, step or shading term moves it by more).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np

KNOWN_ANSWERS = "known_answers.toml"
DEFAULT_TOLERANCE = 1e-4


def mean_rgba(image: np.ndarray) -> np.ndarray:
    return image.reshape(-1, 4).astype(np.float64).mean(axis=0)


def known_answer(scene_path, ranks: int) -> tuple[list[float], float] | None:
    """(mean_rgba, tolerance) recorded for this scene file on `ranks` ranks."""
    path = Path(scene_path)
    table = path.parent / KNOWN_ANSWERS
    if not table.is_file():
        return None
    with open(table, "rb") as f:
        entry = tomllib.load(f).get(path.stem, {}).get(str(ranks))
    if entry is None:
        return None
    return [float(v) for v in entry["mean_rgba"]], float(entry.get("tolerance", DEFAULT_TOLERANCE))


def verify_line(image: np.ndarray, scene_path, ranks: int, as_shipped: bool) -> str:
    """``VERIFY mean_rgba=r g b a (valid)``, ``(INVALID: expected ...)``, or the
    reason no known answer applies."""
    got = mean_rgba(image)
    text = "VERIFY mean_rgba=" + " ".join(f"{v:.6f}" for v in got)
    if not as_shipped:
        return text + " (no known answer: the scene was changed by --set, --blocks or --frames)"
    known = known_answer(scene_path, ranks)
    if known is None:
        return text + f" (no known answer for {Path(scene_path).name} on {ranks} rank(s))"
    want, tol = known
    if np.all(np.abs(got - np.asarray(want)) <= tol):
        return text + " (valid)"
    return text + (f" (INVALID: expected {' '.join(f'{v:.6f}' for v in want)} "
                   f"within {tol:g})")
