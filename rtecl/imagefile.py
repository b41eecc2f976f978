"""Writing images with OpenImageIO."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from rtecl.errors import InputError


FLOAT_TYPES = (".exr", ".hdr", ".tif", ".tiff", ".pfm")
SRGB_TYPES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm")


def check_image_path(path: str | Path, option: str | None = None) -> str:
    """The lower-case suffix of ``path`` if rtecl can write that image type, else an InputError.

    Commands call it before any work, so a typo in ``--out`` costs nothing.
    """
    ext = Path(path).suffix.lower()
    if ext not in FLOAT_TYPES + SRGB_TYPES:
        raise InputError(f"{option + ' ' if option else ''}{path}: unsupported image type {ext!r}; expected one of "
                         f"{', '.join(SRGB_TYPES + FLOAT_TYPES)}")
    return ext


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write a (H, W) float image in [0, 1]: 8-bit sRGB-encoded for PNG/JPEG, float for EXR/HDR/TIFF.

    OpenImageIO encodes into a scratch file, which is read back whole; the bytes then go to
    ``path`` through Python, flushed and fsynced, because OpenImageIO does not report every
    failed write (a full disk passes silently) and an OSError here names the file.
    """
    ext = check_image_path(path)
    if ext in FLOAT_TYPES:
        pixels, fmt = np.ascontiguousarray(image, np.float32), "float"
    else:
        enc = np.where(image <= 0.0031308, 12.92 * image, 1.055 * np.power(np.clip(image, 0, 1), 1 / 2.4) - 0.055)
        pixels, fmt = np.ascontiguousarray(np.round(np.clip(enc, 0, 1) * 255), np.uint8), "uint8"
    h, w = image.shape
    # (H, W, 1): OpenImageIO 3 misreads a 2-D array's strides and writes garbage.
    encode(path, ext, pixels.reshape(h, w, 1), fmt)


def encode(path: str | Path, ext: str, pixels: np.ndarray, fmt: str, attributes: dict | None = None,
           check=None) -> None:
    """Encode (H, W, C) ``pixels`` of OpenImageIO type ``fmt`` as an ``ext`` image with string
    ``attributes`` into a scratch file, check that it reads back at its size (and passes
    ``check(scratch path)``, if given), then copy the bytes to ``path`` flushed and fsynced:
    OpenImageIO does not report every failed write (a full disk passes silently), and an OSError
    here names the file."""
    h, w, channels = pixels.shape
    spec = oiio.ImageSpec(w, h, channels, fmt)
    for key, value in (attributes or {}).items():
        spec.attribute(key, value)
    with tempfile.TemporaryDirectory(prefix="rtecl-image-") as scratch:
        tmp = str(Path(scratch) / f"image{ext}")
        out = oiio.ImageOutput.create(tmp)
        if out is None:
            raise InputError(f"{path}: cannot create image writer: {oiio.geterror()}")
        try:
            if not out.open(tmp, spec) or not out.write_image(pixels):
                raise InputError(f"{path}: cannot write image: {out.geterror()}")
        finally:
            out.close()
        if read_image(tmp).shape != (h, w):
            raise InputError(f"{path}: the encoded image did not read back as {w}x{h}")
        if check is not None:
            check(tmp)
        data = Path(tmp).read_bytes()
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def read_image(path: str | Path) -> np.ndarray:
    """Read an image back as float32 (H, W) (first channel); for tests and tools."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: cannot read image: {oiio.geterror()}")
    try:
        data = inp.read_image("float")
    finally:
        inp.close()
    return np.asarray(data)[..., 0]
