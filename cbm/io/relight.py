"""Relight / OpenLIME web format: a folder with ``info.json`` and coefficient planes ``plane_K.jpg``.

What Relight (cnr-isti-vclab/relight, ``src/rti.cpp``) reads and OpenLIME renders:

- ``info.json``: ``width``, ``height``, ``type`` ("ptm" or "hsh"), ``colorspace`` ("rgb" or "lrgb"),
  ``nplanes``, ``quality``, ``colorprofile`` ("sRGB" or "RGB": relight-cli's name for the values' space) and
  ``materials: [{"scale": [...], "bias": [...], "range": [...]}]``, one entry per plane. A plane byte ``c``
  means ``(c / 255 - bias) * scale`` in full-scale-1 units (checked against relight-cli's own folders and
  OpenLIME's shader: tests/test_relight_cli.py, tests/test_openlime.py).
- Planes are grouped three to a JPEG (its R, G, B), rows top to bottom (ordinary images).
- ``rgb``: plane ``p`` is basis term ``p // 3`` of colour channel ``p % 3``. ``lrgb``: planes 0-2 are the
  per-pixel colour (bytes used as they are, times luminance), planes 3.. the luminance terms.
- Basis term order: PTM ``1, u, v, u^2, uv, v^2`` (Relight's monomials by degree -- *not* the .ptm file
  order); HSH the usual 9 (``cbm.models.hsh.hsh_basis``).

JPEG is lossy (quality 95, no chroma subsampling here), so a round trip is exact only to the JPEG error.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cbm.errors import InputError
from cbm.io.jsondoc import read_json_object

if TYPE_CHECKING:
    from cbm.models import FittedModel

# .ptm order (u^2, v^2, uv, u, v, 1) -> Relight order (1, u, v, u^2, uv, v^2)
PTM_TO_RELIGHT = (5, 3, 4, 0, 2, 1)


def relight_planes(model: FittedModel, *, basis: str = "ptm", colorspace: str = "rgb",
                   encoding: str = "srgb", light_dirs: np.ndarray | None = None
                   ) -> tuple[np.ndarray, dict[str, Any]]:
    """Coefficient planes (H, W, P) float in full-scale-1 units in Relight's plane order, and the info fields.

    PTM and HSH models whose values are in ``encoding`` (linear-space ones for "linear", encoded-space ones,
    `cbm.fitspace`, for "srgb") are taken as they are; otherwise the model is projected onto the basis from
    its renders (sRGB-encoded first when asked; see `cbm.transcode`).
    """
    from cbm.io.ptm import ptm_channel_coefficients, rgb_to_lrgb

    if basis == "ptm":
        c = ptm_channel_coefficients(model, encoding=encoding, light_dirs=light_dirs)  # (H, W, 3, 6)
        order = list(PTM_TO_RELIGHT)
        if colorspace == "rgb":
            planes = c[..., order].transpose(0, 1, 3, 2).reshape(c.shape[0], c.shape[1], 18)
        elif colorspace == "lrgb":
            lum, rgb = rgb_to_lrgb(c * 255.0)
            planes = np.concatenate([rgb / 255.0, lum[..., order] / 255.0], axis=2)
        else:
            raise InputError(f"colorspace must be 'rgb' or 'lrgb', got {colorspace!r}")
        return planes, {"type": "ptm", "colorspace": colorspace}
    if basis == "hsh":
        if colorspace != "rgb":
            raise InputError("HSH planes are written in the 'rgb' colorspace only")
        from cbm.io.rti import hsh_channel_coefficients

        c = hsh_channel_coefficients(model, order=3, encoding=encoding, light_dirs=light_dirs)  # (H, W, 3, 9)
        planes = c.transpose(0, 1, 3, 2).reshape(c.shape[0], c.shape[1], 27)
        return planes, {"type": "hsh", "colorspace": "rgb"}
    raise InputError(f"Relight basis must be 'ptm' or 'hsh', got {basis!r}")


def quantize_planes(planes: np.ndarray, lrgb: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-plane min/max quantization: bytes (H, W, P) uint8, scale (P,), bias (P,) with
    ``value = (byte / 255 - bias) * scale``. In LRGB the colour planes (0-2) are raw bytes (scale 1,
    bias 0)."""
    p = np.asarray(planes, np.float64)
    n = p.shape[2]
    mn = p.reshape(-1, n).min(axis=0)
    mx = p.reshape(-1, n).max(axis=0)
    scale = np.where(mx - mn > 0, mx - mn, 1e-6)
    bias = -mn / scale
    if lrgb:
        scale[:3], bias[:3] = 1.0, 0.0
    q = np.clip(np.rint((p / scale + bias) * 255.0), 0, 255).astype(np.uint8)
    return q, scale, bias


def dequantize_planes(q: np.ndarray, scale: np.ndarray, bias: np.ndarray) -> np.ndarray:
    return (q.astype(np.float64) / 255.0 - np.asarray(bias)) * np.asarray(scale)


def write_relight(folder: str | os.PathLike[str], model: FittedModel, *, basis: str = "ptm",
                  colorspace: str = "rgb", encoding: str = "srgb", quality: int = 95,
                  light_dirs: np.ndarray | None = None, fit_lights: np.ndarray | None = None) -> Path:
    """Write `info.json` and `plane_K.jpg` into `folder` (created). Returns the info.json path."""
    from cbm.io.atomic import atomic_write_bytes

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    planes, info = relight_planes(model, basis=basis, colorspace=colorspace, encoding=encoding,
                                  light_dirs=light_dirs)
    q, scale, bias = quantize_planes(planes, lrgb=info["colorspace"] == "lrgb")
    h, w, n = q.shape
    njpegs = (n + 2) // 3
    for k in range(njpegs):
        tile = np.zeros((h, w, 3), np.uint8)
        sl = q[:, :, 3 * k: 3 * k + 3]
        tile[:, :, : sl.shape[2]] = sl
        write_jpeg(out / f"plane_{k}.jpg", tile, quality)
    info.update({
        "width": int(w), "height": int(h), "nplanes": int(n), "quality": int(quality), "format": "jpg",
        "materials": [{"scale": [float(s) for s in scale], "bias": [float(b) for b in bias],
                       "range": [float(s) for s in scale]}],
        "encoding": encoding,  # ours: the planes hold values in this encoding
        "colorprofile": "sRGB" if encoding == "srgb" else "RGB",  # as relight-cli names its working space
    })
    if fit_lights is not None:
        info["lights"] = [float(v) for v in np.asarray(fit_lights, np.float64).reshape(-1)]
    path = out / "info.json"
    atomic_write_bytes(path, (json.dumps(info, indent=1) + "\n").encode("ascii"))
    return path


def write_jpeg(path: Path, img: np.ndarray, quality: int = 95) -> None:
    """8-bit RGB JPEG without chroma subsampling (planes are data: subsampling would mix them)."""
    import OpenImageIO as oiio

    out = oiio.ImageOutput.create(str(path))
    if out is None:
        raise InputError(f"{path}: no JPEG writer ({oiio.geterror()})")
    spec = oiio.ImageSpec(img.shape[1], img.shape[0], 3, oiio.UINT8)
    spec.attribute("Compression", f"jpeg:{int(quality)}")
    spec.attribute("jpeg:subsampling", "4:4:4")
    if not out.open(str(path), spec) or not out.write_image(np.ascontiguousarray(img)):
        msg = out.geterror()
        out.close()
        raise InputError(f"{path}: cannot write JPEG ({msg})")
    out.close()


def read_relight_planes(folder: str | os.PathLike[str]) -> tuple[dict[str, Any], np.ndarray]:
    """(info, dequantized planes (H, W, P) float64) of a Relight folder written as above (for tests and
    evaluation; colour planes of LRGB come back as byte / 255)."""
    from cbm.io.images import read_image

    d = Path(folder)
    ip = d / "info.json"
    if not ip.is_file():
        raise InputError(f"{d}: not a Relight folder (no info.json)")
    info = read_json_object(ip)
    try:
        w, h, n = int(info["width"]), int(info["height"]), int(info["nplanes"])
        scale = np.asarray(info["materials"][0]["scale"], np.float64)
        bias = np.asarray(info["materials"][0]["bias"], np.float64)
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise InputError(f"{ip}: not a valid Relight info.json ({type(exc).__name__}: {exc})") from None
    sizes_ok = 0 < w <= 1 << 16 and 0 < h <= 1 << 16 and 0 < n <= 64
    if not sizes_ok or scale.shape != (n,) or bias.shape != (n,):
        raise InputError(f"{ip}: inconsistent width/height/nplanes/scale/bias")
    q = np.zeros((h, w, n), np.uint8)
    for k in range((n + 2) // 3):
        img = read_image(d / f"plane_{k}.jpg")
        if img.shape[:2] != (h, w) or img.dtype != np.uint8:
            raise InputError(f"{d / f'plane_{k}.jpg'}: expected {w}x{h} 8-bit, got {img.shape} {img.dtype}")
        m = min(3, n - 3 * k)
        q[:, :, 3 * k: 3 * k + m] = img[:, :, :m]
    return info, dequantize_planes(q, scale, bias)
