"""Heat maps: a per-pixel quantity as a false-colour image, its colour scale in the file.

``rtecl render --heatmap`` writes one of the functional kernels' per-pixel work counts with
``write_heatmap``. A PNG holds the false-colour picture with a colour bar; an EXR holds the raw
values. Both carry the scale and what the values are as ``rtecl:*`` string attributes (a PNG's
text chunks keep strings only), so that a tool reads the numbers behind a colour back with
``read_heatmap_scale`` instead of from the bar's tick labels.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import OpenImageIO as oiio

from rtecl.errors import InputError, InternalError
from rtecl.imagefile import check_image_path, encode
from rtecl.outputs import check_output

#: Perceptually uniform and monotone in lightness: a brighter pixel always holds more, in grey too.
COLORMAP = "inferno"

#: The image types whose metadata keeps the scale: .png (false colour), .exr (raw values). The
#: other types rtecl writes drop custom attributes (OpenImageIO 3.2: TIFF and JPEG keep only the
#: description; BMP, PPM, HDR and PFM nothing).
HEATMAP_TYPES = (".png", ".exr")

#: The ``rtecl:*`` attributes of a heat map, all strings.
KEYS = ("quantity", "unit", "scale_min", "scale_max", "colormap")

#: A frame whose longer side is shorter than this is enlarged by a whole factor, so that each of
#: its pixels stays one square block and the colour bar beside it stays legible.
MIN_LONG_SIDE = 512

#: Layout of the false-colour picture, in screen pixels at ``DPI``: margins, the gap before the
#: colour bar, its width, the room right of it for tick labels and its label, the title's room,
#: and the least height of the bar (a wide, flat frame still gets one its label fits beside).
DPI = 100
MARGIN, GAP, BAR, LABELS, TITLE, MIN_BAR = 12, 14, 18, 84, 30, 256


def check_heatmap_path(path: str | Path, option: str = "heat map") -> str:
    """The lower-case suffix of ``path`` if a heat map can be written there, else an InputError
    naming ``option``, the path and what was expected: a type that keeps the scale in its
    metadata (``HEATMAP_TYPES``), in an existing, writable folder. Commands call it before any
    work."""
    ext = check_image_path(path, option)
    if ext not in HEATMAP_TYPES:
        raise InputError(f"{option} {path}: a {ext} file cannot hold the heat map's scale in its metadata; "
                         f"expected .png (false colour) or .exr (raw values)")
    check_output(path, option)
    return ext


def write_heatmap(path: str | Path, values: np.ndarray, quantity: str, unit: str,
                  scale: tuple[float, float] | None = None, title: str | None = None) -> tuple[float, float]:
    """Write the (H, W) per-pixel sums ``values`` (``unit`` each, e.g. node visits) as a heat map
    of ``quantity``; return its colour scale (lo, hi).

    The scale is ``scale`` where given (maps to be compared share one; values outside it take
    the end colours, and the bar shows an arrow), else [0, the largest value], or [0, 1] where no
    value exceeds 0, so that an all-zero map is drawn black rather than refused. A .png is the
    false-colour picture (``COLORMAP``, no interpolation) with a colour bar labelled with the
    quantity and unit, and ``title`` above; an .exr holds the values themselves as float32. Both
    carry the scale in their metadata (``read_heatmap_scale``).
    """
    ext = check_heatmap_path(path)
    values = np.asarray(values, np.float64)
    if values.ndim != 2 or values.size == 0 or not np.isfinite(values).all():
        raise InputError(f"heat map {path}: expected a non-empty (H, W) array of finite values, "
                         f"got shape {values.shape}")
    lo, hi = _scale(values, scale, path)
    h, w = values.shape
    # repr: the shortest string that reads back as the same float.
    meta = {"quantity": quantity, "unit": unit, "scale_min": repr(lo), "scale_max": repr(hi), "colormap": COLORMAP}
    if ext == ".exr":
        pixels, fmt, how = values.astype(np.float32).reshape(h, w, 1), "float", "raw values"
    else:
        label = f"{quantity} ({unit} per pixel)"
        pixels, fmt, how = _false_colour(values, lo, hi, label, title), "uint8", f"{COLORMAP} false colour"
    summary = f"rtecl heat map of {quantity} ({unit} per pixel) over a {w}x{h} frame, {how}, scale {lo:g} to {hi:g}"
    _write(path, ext, pixels, fmt, {**meta, "description": f"{title}: {summary}" if title else summary})
    return lo, hi


def read_heatmap_scale(path: str | Path) -> dict:
    """What ``write_heatmap`` put in the metadata of ``path``: quantity, unit, colormap and
    description (str), scale_min and scale_max (float); an InputError if it holds no heat map."""
    found = _metadata(path)
    return {**found, "scale_min": float(found["scale_min"]), "scale_max": float(found["scale_max"])}


def _metadata(path) -> dict:
    """The heat map attributes of ``path`` as the file holds them (strings)."""
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise InputError(f"{path}: cannot read image: {oiio.geterror()}")
    try:
        spec = inp.spec()
        found = {k: spec.getattribute(f"rtecl:{k}") for k in KEYS}
        found["description"] = spec.getattribute("ImageDescription")
    finally:
        inp.close()
    if any(not isinstance(v, str) for v in found.values()):
        raise InputError(f"{path}: holds no rtecl heat map (expected its rtecl:* scale attributes)")
    return found


def _scale(values: np.ndarray, scale, path) -> tuple[float, float]:
    if scale is None:
        top = float(values.max())
        return 0.0, top if top > 0 else 1.0
    lo, hi = (float(s) for s in scale)
    if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
        raise InputError(f"heat map {path}: scale {scale!r}: expected finite (lo, hi) with lo < hi")
    return lo, hi


def _false_colour(values: np.ndarray, lo: float, hi: float, label: str, title: str | None) -> np.ndarray:
    """The picture as (rows, columns, 3) uint8 RGB."""
    # A Figure of its own on the Agg canvas, not pyplot: a library call switches no global
    # backend and leaves no figure registered.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    h, w = values.shape
    zoom = max(1, -(-MIN_LONG_SIDE // max(h, w)))
    iw, ih = w * zoom, h * zoom
    bar_h = max(ih, MIN_BAR)
    top = MARGIN + (TITLE if title else 0)
    fw, fh = MARGIN + iw + GAP + BAR + LABELS, top + bar_h + MARGIN
    fig = Figure(figsize=(fw / DPI, fh / DPI), dpi=DPI)
    canvas = FigureCanvasAgg(fig)

    def axes(x, y_top, width, height):  # screen pixels, from the figure's top left
        return fig.add_axes((x / fw, 1 - (y_top + height) / fh, width / fw, height / fh))

    ax = axes(MARGIN, top, iw, ih)
    # aspect "auto": the axes are already the frame's shape, whole pixels to each of its pixels.
    im = ax.imshow(values, cmap=COLORMAP, vmin=lo, vmax=hi, interpolation="nearest", aspect="auto")
    ax.set_axis_off()
    under, over = bool((values < lo).any()), bool((values > hi).any())
    extend = {(False, False): "neither", (True, False): "min", (False, True): "max", (True, True): "both"}
    bar = fig.colorbar(im, cax=axes(MARGIN + iw + GAP, top, BAR, bar_h), extend=extend[under, over])
    bar.set_label(label, fontsize=9)
    bar.ax.tick_params(labelsize=8)
    if title:
        fig.text(MARGIN / fw, 1 - (MARGIN + TITLE / 2) / fh, title, fontsize=10, va="center", ha="left")
    canvas.draw()
    return np.ascontiguousarray(np.asarray(canvas.buffer_rgba())[..., :3])


def _write(path, ext: str, pixels: np.ndarray, fmt: str, metadata: dict) -> None:
    """Encode ``pixels`` with ``metadata`` (``_metadata``'s keys) through rtecl.imagefile.encode,
    checking that the metadata reads back too."""
    def kept(tmp):
        if _metadata(tmp) != metadata:
            raise InternalError(f"{path}: the {ext} writer did not keep the heat map's metadata")

    encode(path, ext, pixels, fmt, {("ImageDescription" if k == "description" else f"rtecl:{k}"): v
                                    for k, v in metadata.items()}, check=kept)