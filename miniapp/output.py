"""Images out (MODEL.md 7): .exr float RGBA, .png 8-bit premultiplied RGB over
black (clamped), .npy float32 (height, width, 4).  Every file is written to a
temporary name beside it and renamed, so a failed run leaves no half file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path

FORMATS = (".exr", ".png", ".npy")


def check_output_path(path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ValueError(f"{path}: output must end in {', '.join(FORMATS)}")
    if not path.parent.exists():
        raise ValueError(f"{path}: folder {path.parent} does not exist")
    return path


def to_png8(image: np.ndarray) -> np.ndarray:
    return (np.clip(image[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def write_image(path: str | Path, image: np.ndarray) -> Path:
    path = check_output_path(path)
    suffix = path.suffix.lower()
    with atomic_path(path, suffix) as tmp:
        if suffix == ".npy":
            np.save(tmp, np.ascontiguousarray(image, dtype=np.float32))
        else:
            import OpenImageIO as oiio
            data = to_png8(image) if suffix == ".png" else np.ascontiguousarray(image, dtype=np.float32)
            fmt = oiio.UINT8 if suffix == ".png" else oiio.FLOAT
            spec = oiio.ImageSpec(data.shape[1], data.shape[0], data.shape[2], fmt)
            if suffix == ".exr":
                spec.channelnames = ("R", "G", "B", "A")
                spec.alpha_channel = 3
            out = oiio.ImageOutput.create(tmp)
            if out is None or not out.open(tmp, spec):
                raise OSError(f"{path}: cannot write: {oiio.geterror()}")
            ok = out.write_image(data)
            out.close()
            if not ok:
                raise OSError(f"{path}: cannot write: {oiio.geterror()}")
    return path


def read_image(path: str | Path) -> np.ndarray:
    """float32 (h, w, c) of a file this module wrote (tests and reports)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return np.load(path)
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"{path}: cannot read: {oiio.geterror()}")
    data = inp.read_image(oiio.FLOAT)
    inp.close()
    return np.asarray(data, dtype=np.float32)
