"""Images out (MODEL.md 7): .exr float RGBA, .png 8-bit premultiplied RGB over
black (clamped), .npy float32 (height, width, 4).  Every file is written to a
temporary name beside it and renamed, so a failed run leaves no half file."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_path, check_writable
from .errors import OutputError

FORMATS = (".exr", ".png", ".npy")


def check_output_path(path: str | Path) -> Path:
    """An output's name, checked before the run: its format, its folder (there
    and writable), and (a name with "{frame") the pattern, as _write_frame
    formats it."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise OutputError(f"{path}: output must end in {', '.join(FORMATS)}")
    name = str(path)
    if "{frame" in name:
        try:
            name = name.format(frame=0)
        except (KeyError, IndexError, ValueError, AttributeError) as e:
            raise OutputError(f"{path}: not a name pattern with {{frame}} (such as "
                              f"out-{{frame:03d}}.png): {type(e).__name__} {e}") from None
    if not path.parent.exists():
        raise OutputError(f"{path}: folder {path.parent} does not exist")
    if Path(name).is_dir():
        raise OutputError(f"{name}: is a folder")
    check_writable(name)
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
            else:
                # The bytes are MODEL.md 7's numbers (linear, clamped, x 255),
                # with no colour-space chunk, as VTK's vtkPNGWriter writes
                # them: OpenImageIO tags a PNG sRGB (sRGB, gAMA 1/2.2, cHRM)
                # by default, which a colour-managed reader then decodes.
                spec.attribute("oiio:ColorSpace", "Raw")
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
