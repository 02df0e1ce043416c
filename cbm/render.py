"""Rendering entry points: images for any light directions (one per light, or several lights summed with
intensities) in the input's units, and their conversion to what an image file stores.

File encodings (``to_file_array``): PNG/TIFF/JPEG hold the model's *input encoding* (sRGB-encoded 8-bit
for 8-bit sRGB inputs, so a JPEG RTI set renders back as it was captured; linear 16-bit otherwise); EXR
always holds linear float32, as EXR is linear by definition.
"""

from __future__ import annotations

import numpy as np

from cbm.errors import InputError
from cbm.model import Model, linear_to_srgb

FORMATS = ("png", "exr", "tif", "jpg")


def render(model: Model, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
           combine: bool = False, encoded: bool = True) -> np.ndarray:
    """(M, 3) lights -> (M, H, W, C) float32 (or (1, H, W, C) with ``combine``), in the input's encoding
    unless ``encoded=False`` (linear)."""
    return model.render(light_dirs, intensities, combine=combine, encoded=encoded)


def render_for_file(model: Model, light_dirs: np.ndarray, fmt: str, intensities: np.ndarray | None = None,
                    *, combine: bool = False) -> list[np.ndarray]:
    """Renders ready for ``cbm.io.images.write_image`` in format ``fmt`` (one array per image)."""
    fmt = fmt.lower().lstrip(".")
    if fmt == "tiff":
        fmt = "tif"
    if fmt == "jpeg":
        fmt = "jpg"
    if fmt not in FORMATS:
        raise InputError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
    lin = model.render(light_dirs, intensities, combine=combine, encoded=False)
    return [to_file_array(img, fmt, model.encoding) for img in lin]


def to_file_array(linear: np.ndarray, fmt: str, encoding: str) -> np.ndarray:
    """One linear (H, W, C) render -> the array a ``fmt`` file stores for inputs of ``encoding``."""
    x = np.nan_to_num(np.asarray(linear, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    if fmt == "exr":
        return x.astype(np.float32)
    if encoding == "srgb":
        x = linear_to_srgb(x)
    x = np.clip(x, 0.0, 1.0)
    if fmt == "jpg" or (fmt == "png" and encoding == "srgb"):
        return np.round(x * 255.0).astype(np.uint8)
    return np.round(x * 65535.0).astype(np.uint16)
