"""Image I/O (OpenImageIO) and the sRGB transfer functions.

``sdfcsg.render`` re-exports these names (``sdfcsg.render.save_image`` etc. keep working).
"""

from __future__ import annotations

import os

import numpy as np

from .fileio import write_atomic

#: File suffixes written as linear float; every other format is 8-bit sRGB.
LINEAR_FORMATS = {".exr", ".hdr", ".pfm", ".tif", ".tiff"}


def srgb_encode(x: np.ndarray) -> np.ndarray:
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def srgb_decode(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4)).astype(np.float32)


def as_image(img) -> np.ndarray:
    a = np.asarray(img, dtype=np.float32)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] not in (1, 2, 3, 4) or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(f"img: expected an (H, W), (H, W, 1|3|4) array, got shape {a.shape}")
    return a


def aov_for_display(img: np.ndarray, aov: str | None) -> tuple[np.ndarray, bool]:
    """(image, srgb) to write an output as an 8-bit picture: depth normalized, normals mapped to [0, 1]."""
    if aov == "depth":
        m = img.max()
        return (img / m if m > 0 else img), False
    if aov == "normal":
        return 0.5 * (img + 1.0), False
    return img, aov in (None, "albedo")


def save_image(path, img, srgb: bool | None = None) -> None:
    """Write a linear float image. PNG/JPEG: 8-bit, sRGB-encoded (``srgb=False``: values as they
    are, e.g. for masks); EXR/HDR/TIFF: linear float32. Written atomically (see
    :mod:`sdfcsg.fileio`): a failed write leaves an existing file as it was."""
    import OpenImageIO as oiio

    path = os.fspath(path)
    a = as_image(img)
    ext = os.path.splitext(path)[1].lower()
    if not ext:
        raise ValueError(f"path: {path!r} has no file extension to choose the format")
    linear = ext in LINEAR_FORMATS
    if linear:
        data, fmt = np.ascontiguousarray(a), oiio.FLOAT
    else:
        enc = srgb_encode(a) if (srgb is None or srgb) else np.clip(a, 0, 1)
        data, fmt = np.ascontiguousarray(np.round(enc * 255.0).astype(np.uint8)), oiio.UINT8
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    out = oiio.ImageOutput.create(path)
    if out is None:
        raise ValueError(f"path: no image writer for {path!r} ({oiio.geterror()})")
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], a.shape[2], fmt)

    def write(tmp):  # the temporary name ends with path's extension: the same writer
        try:
            if not out.open(tmp, spec) or not out.write_image(data):
                raise OSError(f"{path}: {out.geterror()}")
        finally:
            out.close()

    write_atomic(path, write)


def load_image(path, srgb: bool | None = None) -> np.ndarray:
    """Read an image as linear float32 (H, W, C); 8/16-bit files are sRGB-decoded unless ``srgb=False``."""
    import OpenImageIO as oiio

    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path}: no such image file")
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise ValueError(f"{path}: cannot read image ({oiio.geterror()})")
    try:
        spec = inp.spec()
        integer = spec.format.basetype in (oiio.UINT8, oiio.UINT16, oiio.INT8, oiio.INT16)
        data = np.asarray(inp.read_image(oiio.FLOAT), dtype=np.float32)
    finally:
        inp.close()
    if data.ndim == 2:
        data = data[..., None]
    if integer and (srgb is None or srgb):
        data = srgb_decode(data)
    return data
