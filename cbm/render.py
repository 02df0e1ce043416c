"""Rendering entry points: images for any light directions (one per light, or several lights summed with
intensities) in the input's units, and their conversion to what an image file stores.

File encodings (``to_file_array``): PNG/TIFF/JPEG hold the model's *input encoding* (sRGB-encoded 8-bit
for 8-bit sRGB inputs, so a JPEG RTI set renders back as it was captured; linear 16-bit otherwise); EXR
always holds linear float32, as EXR is linear by definition.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from cbm.data import all_finite
from cbm.errors import InputError
from cbm.model import DEFAULT_RENDER_PIXELS, Model, linear_to_srgb

FORMATS = ("png", "exr", "tif", "jpg")


def render(model: Model, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
           combine: bool = False, encoded: bool = True) -> np.ndarray:
    """(M, 3) lights -> (M, H, W, C) float32 (or (1, H, W, C) with ``combine``), in the input's encoding
    unless ``encoded=False`` (linear)."""
    return model.render(light_dirs, intensities, combine=combine, encoded=encoded)


def render_for_file(model: Model, light_dirs: np.ndarray, fmt: str, intensities: np.ndarray | None = None,
                    *, combine: bool = False, max_pixels: int | None = None) -> list[np.ndarray]:
    """Renders ready for ``cbm.io.images.write_image`` in format ``fmt`` (one array per image)."""
    fmt = fmt.lower().lstrip(".")
    if fmt == "tiff":
        fmt = "tif"
    if fmt == "jpeg":
        fmt = "jpg"
    if fmt not in FORMATS:
        raise InputError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    stored = _stored_values(model, fmt, intensities, combine)
    if stored is not None:  # a chunk of lights at a time, as Model.render bounds its memory
        l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
        step = max(1, int(max_pixels or DEFAULT_RENDER_PIXELS) // max(1, int(np.prod(model.shape))))
        return [_stored_codes(img, fmt) for i in range(0, len(l), step) for img in stored(l[i:i + step])]
    kw = {} if max_pixels is None else {"max_pixels": max_pixels}
    lin = model.render(light_dirs, intensities, combine=combine, encoded=False, **kw)
    return [to_file_array(img, fmt, model.encoding) for img in lin]


def _stored_values(model: Model, fmt: str, intensities: np.ndarray | None,
                   combine: bool) -> Callable[[np.ndarray], np.ndarray] | None:
    """The model's own evaluation when it gives the values an sRGB file stores as they are: a baseline
    fitted in the encoded space of sRGB inputs (``cbm.fitspace``), rendered one image per light into an
    sRGB-encoded format. Its polynomial's values, clamped to 0..1, are what the file holds (what an RTI
    viewer shows); decoding them to linear and encoding back costs two powers per value and gives the
    same codes to within one rounding. None otherwise."""
    from cbm.fitspace import values_encoding

    fitted = model.fitted
    if (fmt == "exr" or model.encoding != "srgb" or intensities is not None or combine
            or values_encoding(fitted) != "srgb" or not hasattr(fitted, "render_values")):
        return None
    return fitted.render_values  # type: ignore[no-any-return]


def stored_file_array(encoded: np.ndarray, fmt: str) -> np.ndarray:
    """One sRGB-encoded (H, W, C) render -> the array a ``fmt`` file stores (as :func:`to_file_array` makes
    of the same image in linear values, for sRGB inputs)."""
    x = np.nan_to_num(np.asarray(encoded, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    np.clip(x, 0.0, 1.0, out=x)
    return _quantized(x, fmt, "srgb")


CODES_BAND = 1 << 17  # values per OpenCV call (larger ones go to its thread pool, which only spins here)


def _stored_codes(x: np.ndarray, fmt: str) -> np.ndarray:
    """:func:`stored_file_array` of a render the caller hands over (``x`` is overwritten), in three passes for
    8-bit files: ``max(x, 0)`` (NaN stays), one ``max`` to see that all is finite, and OpenCV's saturating
    ``convertScaleAbs(x, 255)`` (rounds half to even, as ``np.round``: the same codes). Anything else, or a
    value that is not finite, takes :func:`stored_file_array` (on ``max(x, 0)``: the same codes)."""
    from cbm.data import opencv

    cv2 = opencv()
    if (cv2 is None or x.dtype != np.float32 or not x.flags.c_contiguous or x.ndim != 3 or x.size == 0
            or not (fmt == "jpg" or fmt == "png")):
        return stored_file_array(x, fmt)
    np.maximum(x, np.float32(0.0), out=x)
    if not np.isfinite(x.max()):
        return stored_file_array(x, fmt)
    h, w, c = x.shape
    out = np.empty((h, w, c), np.uint8)
    rows = max(1, CODES_BAND // max(1, w * c))
    for r0 in range(0, h, rows):
        cv2.convertScaleAbs(x[r0:r0 + rows].reshape(-1, w * c), alpha=255.0, dst=out[r0:r0 + rows].reshape(-1, w * c))
    return out


RENDER_CHUNK_VALUES = 1 << 25  # values (lights x H x W x C) rendered in one pass: 128 MB of float32


def render_many_for_file(model: Model, light_dirs: np.ndarray, fmt: str,
                         chunk_values: int = RENDER_CHUNK_VALUES) -> Iterator[np.ndarray]:
    """One file array per light of ``light_dirs`` (M, 3), as :func:`render_for_file` gives them one by one,
    rendered a chunk of lights at a time: the model evaluates each chunk in one pass (a PTM or HSH as one
    matrix product), and memory stays bounded by ``chunk_values`` whatever M is."""
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    h, w, c = model.shape
    step = max(1, int(chunk_values) // max(1, h * w * c))
    for i in range(0, len(l), step):
        yield from render_for_file(model, l[i:i + step], fmt, max_pixels=chunk_values)


def to_file_array(linear: np.ndarray, fmt: str, encoding: str) -> np.ndarray:
    """One linear (H, W, C) render -> the array a ``fmt`` file stores for inputs of ``encoding``: NaN and
    infinities 0, then the codes of the values clipped to 0..1.

    In place on one copy (a render is finite, as the model contract says: one pass checks that before the
    non-finite values are replaced): 4 passes over the image instead of 9, the same codes."""
    x = np.array(linear, np.float32)
    if not all_finite(x):
        np.nan_to_num(x, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    if fmt == "exr":
        return x
    if encoding == "srgb":
        x = linear_to_srgb(x)
    return _quantized(np.clip(x, 0.0, 1.0, out=x), fmt, encoding)


def _quantized(x: np.ndarray, fmt: str, encoding: str) -> np.ndarray:
    """Values in 0..1 (float32; overwritten) -> the integer codes of a ``fmt`` file for inputs of ``encoding``:
    ``round(x * 255)`` or ``round(x * 65535)`` in float32 (half to even), as integers."""
    scale = 255.0 if fmt == "jpg" or (fmt == "png" and encoding == "srgb") else 65535.0
    np.multiply(x, np.float32(scale), out=x)
    np.rint(x, out=x)
    return x.astype(np.uint8 if scale == 255.0 else np.uint16)
