"""Polynomial Texture Map files (HP PTM_1.2, uncompressed `PTM_FORMAT_RGB` and `PTM_FORMAT_LRGB`).

Layout (HP "PTM File Format" 1.2, as read by RTIViewer and Relight): ASCII lines ``PTM_1.2``, the format name,
width, height, a line of 6 float scales, a line of 6 integer biases, then bytes. A stored byte ``c`` of
coefficient ``k`` means ``(c - bias[k]) * scale[k]``; the coefficients multiply ``(u^2, v^2, uv, u, v, 1)``
with ``(u, v) = (lx, ly)``; the polynomial is in 8-bit units (0..255). Rows run **bottom to top**.

- RGB: three planes one after another (red, green, blue), each holding the 6 coefficient bytes of every pixel.
- LRGB: the 6 luminance coefficient bytes of every pixel, then the 3 RGB bytes of every pixel;
  the image is ``L / 255 * rgb``. (``PTM_1.1`` LRGB files interleave the 9 bytes per pixel; read too.)

Arrays here are in image order (row 0 = top), float32; `PtmData.render` gives images with full scale 1.0
in the file's own encoding (8-bit PTMs from RTIBuilder/PTMfitter hold sRGB-encoded values).

The reader never trusts the header: sizes are bounded and checked against the file size before anything
is allocated, and every problem is an `InputError` naming the file.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cbm.errors import InputError
from cbm.io.atomic import atomic_write_bytes

if TYPE_CHECKING:
    from cbm.models import FittedModel
    from cbm.models.ptm import PtmModel

FORMATS = ("PTM_FORMAT_RGB", "PTM_FORMAT_LRGB")
COMPRESSED = ("PTM_FORMAT_JPEG_RGB", "PTM_FORMAT_JPEG_LRGB", "PTM_FORMAT_JPEGLS_RGB",
              "PTM_FORMAT_JPEGLS_LRGB")
MAX_SIDE = 1 << 16
MAX_PIXELS = 1 << 28  # 256 MP: more than any RTI capture; the byte count is checked against the file anyway
_HEADER_MAX = 4096


@dataclass(frozen=True)
class PtmData:
    """The content of a PTM file, quantized exactly as stored.

    Attributes
    ----------
    format : "PTM_FORMAT_RGB" or "PTM_FORMAT_LRGB"
    coeff_bytes : uint8 array, (H, W, 3, 6) for RGB (per channel) or (H, W, 6) for LRGB; image order (top row
        first).
    scale : (6,) float64, bias : (6,) float64
        Per-coefficient dequantization ``value = (byte - bias) * scale`` (8-bit units).
    rgb_bytes : (H, W, 3) uint8 for LRGB, else None.
    """

    format: str
    coeff_bytes: np.ndarray
    scale: np.ndarray
    bias: np.ndarray
    rgb_bytes: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.coeff_bytes.shape[0])

    @property
    def width(self) -> int:
        return int(self.coeff_bytes.shape[1])

    def coefficients(self) -> np.ndarray:
        """Dequantized coefficients, float32 in 8-bit units: (H, W, 3, 6) for RGB, (H, W, 6) for LRGB."""
        return ((self.coeff_bytes.astype(np.float32) - self.bias.astype(np.float32))
                * self.scale.astype(np.float32))

    def render(self, light_dirs: np.ndarray) -> np.ndarray:
        """Images under (M, 3) light directions: (M, H, W, 3) float32, full scale 1.0, as a PTM viewer
        computes them (before its clamp to 0..255; no clipping here)."""
        l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
        b = ptm_basis(l).astype(np.float32)  # (M, 6)
        c = self.coefficients()
        if self.format == "PTM_FORMAT_RGB":
            return np.einsum("mk,hwck->mhwc", b, c, optimize=True) / np.float32(255.0)
        assert self.rgb_bytes is not None
        lum = np.einsum("mk,hwk->mhw", b, c, optimize=True) / np.float32(255.0)
        return lum[..., None] * (self.rgb_bytes.astype(np.float32) / np.float32(255.0))[None]


def ptm_basis(light_dirs: np.ndarray) -> np.ndarray:
    """(M, 3) light directions -> (M, 6) PTM terms (u^2, v^2, uv, u, v, 1), u = lx, v = ly."""
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    u, v = l[:, 0], l[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


# --- quantization --------------------------------------------------------------------------------------
def choose_scale_bias(coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-coefficient scale and integer bias so that every value of `coeffs` (..., 6) fits in 0..255.

    The bias is an integer (RTIViewer reads it as one), so it is chosen first from where zero falls in the
    range, and the scale then covers both sides: the quantization step is ``scale``, the error <= scale / 2.
    """
    c = np.asarray(coeffs, np.float64).reshape(-1, 6)
    if not np.all(np.isfinite(c)):
        raise ValueError("PTM coefficients must be finite")
    mn = c.min(axis=0) if c.size else np.zeros(6)
    mx = c.max(axis=0) if c.size else np.zeros(6)
    scale = np.ones(6)
    bias = np.zeros(6)
    for k in range(6):
        lo, hi = min(mn[k], 0.0), max(mx[k], 0.0)
        if hi - lo <= 0:
            continue
        if lo == 0:
            bias[k], scale[k] = 0, hi / 255.0
        elif hi == 0:
            bias[k], scale[k] = 255, -lo / 255.0
        else:
            b = int(np.clip(np.rint(255.0 * -lo / (hi - lo)), 1, 254))
            bias[k], scale[k] = b, max(hi / (255 - b), -lo / b)
    return scale, bias


def _quantize(coeffs: np.ndarray, scale: np.ndarray, bias: np.ndarray) -> np.ndarray:
    q = np.rint(np.asarray(coeffs, np.float64) / scale + bias)
    return np.clip(q, 0, 255).astype(np.uint8)


def encode_rgb(coeffs: np.ndarray) -> PtmData:
    """Quantize per-channel PTM coefficients (H, W, 3, 6) in 8-bit units into an RGB PTM."""
    c = np.asarray(coeffs, np.float64)
    if c.ndim != 4 or c.shape[2:] != (3, 6):
        raise ValueError(f"RGB PTM coefficients must be (H, W, 3, 6), got {c.shape}")
    scale, bias = choose_scale_bias(c)
    return PtmData("PTM_FORMAT_RGB", _quantize(c, scale, bias), scale, bias)


def encode_lrgb(lum_coeffs: np.ndarray, rgb: np.ndarray) -> PtmData:
    """Quantize luminance coefficients (H, W, 6) (8-bit units) and per-pixel colour (H, W, 3) in 0..255."""
    c = np.asarray(lum_coeffs, np.float64)
    col = np.asarray(rgb, np.float64)
    if c.ndim != 3 or c.shape[2] != 6 or col.shape != c.shape[:2] + (3,):
        raise ValueError(f"LRGB PTM needs (H, W, 6) and (H, W, 3), got {c.shape} and {col.shape}")
    if not np.all(np.isfinite(col)):
        raise ValueError("LRGB colour must be finite")
    scale, bias = choose_scale_bias(c)
    rgb_b = np.clip(np.rint(col), 0, 255).astype(np.uint8)
    return PtmData("PTM_FORMAT_LRGB", _quantize(c, scale, bias), scale, bias, rgb_b)


def rgb_to_lrgb(coeffs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Factor per-channel coefficients (H, W, 3, 6) into LRGB (luminance (H, W, 6), colour (H, W, 3) 0..255).

    Luminance is the channel mean (exact: the polynomials are linear in their coefficients); the colour is
    each channel's share of it at the mean over lights of the hemisphere (u^2, v^2 -> 1/3 each; odd terms
    -> 0), scaled so that the largest share is 255 and luminance absorbs the factor. Exact when the pixel's
    chromaticity does not change with the light, an approximation otherwise (as in every LRGB fitter).
    """
    c = np.asarray(coeffs, np.float64)
    if c.ndim != 4 or c.shape[2:] != (3, 6):
        raise ValueError(f"RGB PTM coefficients must be (H, W, 3, 6), got {c.shape}")
    lum = c.mean(axis=2)
    mean_term = np.array([1 / 3, 1 / 3, 0.0, 0.0, 0.0, 1.0])
    chan = np.maximum(c @ mean_term, 0.0)  # (H, W, 3) hemisphere-mean value per channel
    peak = chan.max(axis=2, keepdims=True)
    share = np.where(peak > 1e-12, chan / np.maximum(peak, 1e-12), 1.0)  # largest channel = 1
    # L * share_c must reproduce channel c: L' = lum * (mean share ratio); with share normalized to its
    # maximum, L' = lum * 3 / sum(share).
    ssum = share.sum(axis=2)
    factor = np.where(ssum > 1e-12, 3.0 / np.maximum(ssum, 1e-12), 1.0)
    return lum * factor[..., None], share * 255.0


# --- file I/O ------------------------------------------------------------------------------------------
def _fmt(x: float) -> str:
    s = f"{float(x):.9g}"
    return s


def write_ptm(path: str | os.PathLike[str], data: PtmData) -> None:
    """Write an uncompressed PTM_1.2 file (atomically)."""
    p = Path(path)
    if data.format not in FORMATS:
        raise ValueError(f"cannot write {data.format!r}; writable: {FORMATS}")
    h, w = data.height, data.width
    if not (0 < h <= MAX_SIDE and 0 < w <= MAX_SIDE):
        raise ValueError(f"PTM size {w}x{h} is out of range")
    if np.any(np.asarray(data.scale) <= 0) or not np.all(np.isfinite(data.scale)):
        raise ValueError("PTM scales must be finite and positive")
    header = (f"PTM_1.2\n{data.format}\n{w}\n{h}\n"
              + " ".join(_fmt(s) for s in data.scale) + "\n"
              + " ".join(str(int(round(float(b)))) for b in data.bias) + "\n").encode("ascii")
    flip = data.coeff_bytes[::-1]  # file rows run bottom to top
    if data.format == "PTM_FORMAT_RGB":
        payload = np.ascontiguousarray(flip.transpose(2, 0, 1, 3)).tobytes()  # channel planes of (H, W, 6)
    else:
        assert data.rgb_bytes is not None
        payload = (np.ascontiguousarray(flip).tobytes()
                   + np.ascontiguousarray(data.rgb_bytes[::-1]).tobytes())
    atomic_write_bytes(p, header + payload)




_TOKEN = re.compile(rb"[^\s]+")


def _parse_header(p: Path, head: bytes) -> tuple[str, str, int, int, np.ndarray, np.ndarray, int]:
    """(version, format, width, height, scale, bias, payload offset) from the first bytes of a PTM."""
    first = _TOKEN.search(head[:64])
    version = first.group().decode("ascii", "replace") if first else ""
    if version not in ("PTM_1.2", "PTM_1.1"):
        shown = first.group()[:20] if first else b""
        raise InputError(f"{p}: not a PTM file (first line {shown!r}, expected 'PTM_1.2')")
    tokens: list[tuple[bytes, int]] = []  # (token, end offset)
    pos = 0
    while len(tokens) < 16:
        m = _TOKEN.search(head, pos)
        if m is None:
            raise InputError(f"{p}: truncated PTM header ({len(tokens)} of 16 header fields)")
        tokens.append((m.group(), m.end()))
        pos = m.end()
    fmt = tokens[1][0].decode("ascii", "replace")
    if fmt in COMPRESSED:
        raise InputError(f"{p}: {fmt} is JPEG-compressed; only uncompressed PTM_FORMAT_RGB/LRGB are read")
    if fmt not in FORMATS:
        raise InputError(f"{p}: unsupported PTM format {fmt[:40]!r}; expected one of {', '.join(FORMATS)}")
    try:
        width, height = int(tokens[2][0]), int(tokens[3][0])
    except ValueError:
        raise InputError(f"{p}: PTM width/height must be integers, got {tokens[2][0][:20]!r} "
                         f"{tokens[3][0][:20]!r}") from None
    if not (0 < width <= MAX_SIDE and 0 < height <= MAX_SIDE) or width * height > MAX_PIXELS:
        raise InputError(f"{p}: PTM size {width}x{height} is outside 1..{MAX_SIDE} per side")
    try:
        scale = np.array([float(t) for t, _ in tokens[4:10]], np.float64)
        bias = np.array([float(t) for t, _ in tokens[10:16]], np.float64)
    except ValueError:
        raise InputError(f"{p}: PTM scale/bias lines must hold 6 numbers each") from None
    if not (np.all(np.isfinite(scale)) and np.all(np.isfinite(bias))):
        raise InputError(f"{p}: non-finite PTM scale or bias")
    if np.any(np.abs(bias) > 1e6) or np.any(np.abs(scale) > 1e30):
        raise InputError(f"{p}: absurd PTM scale/bias values")
    # The payload starts right after the line ending of the bias line (a single LF, or CR LF).
    end = tokens[15][1]
    while head[end:end + 1] in (b" ", b"\t"):
        end += 1
    if head[end:end + 2] == b"\r\n":
        end += 2
    elif head[end:end + 1] == b"\n":
        end += 1
    else:
        raise InputError(f"{p}: PTM bias line is not terminated by a newline")
    return version, fmt, width, height, scale, bias, end


def read_ptm(path: str | os.PathLike[str]) -> PtmData:
    """Read an uncompressed PTM (RGB or LRGB, PTM_1.2; PTM_1.1 LRGB interleaved) into image order."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(_HEADER_MAX)
        version, fmt, w, h, scale, bias, off = _parse_header(p, head)
        n = w * h
        need = n * (18 if fmt == "PTM_FORMAT_RGB" else 9)
        have = size - off
        if have < need:
            raise InputError(f"{p}: truncated PTM payload: {have} bytes for {w}x{h} {fmt} (need {need})")
        f.seek(off)
        raw = np.frombuffer(f.read(need), np.uint8)
    if raw.size != need:
        raise InputError(f"{p}: truncated PTM payload (file changed while reading)")
    if fmt == "PTM_FORMAT_RGB":
        coeff = raw.reshape(3, h, w, 6).transpose(1, 2, 0, 3)[::-1]
        return PtmData(fmt, np.ascontiguousarray(coeff), scale, bias)
    if version == "PTM_1.1":
        inter = raw.reshape(h, w, 9)[::-1]
        return PtmData(fmt, np.ascontiguousarray(inter[..., :6]), scale, bias,
                       np.ascontiguousarray(inter[..., 6:]))
    lum = raw[: n * 6].reshape(h, w, 6)[::-1]
    rgb = raw[n * 6:].reshape(h, w, 3)[::-1]
    return PtmData(fmt, np.ascontiguousarray(lum), scale, bias, np.ascontiguousarray(rgb))


# --- conversion to and from the model objects ------------------------------------------------------------
def _as_rgb(c: np.ndarray) -> np.ndarray:
    """(..., C) with C in (1, 3) -> (..., 3)."""
    if c.shape[-1] == 3:
        return c
    if c.shape[-1] == 1:
        return np.repeat(c, 3, axis=-1)
    raise InputError(f"a PTM holds 1 or 3 colour channels, the model has {c.shape[-1]}")


def _check_encoding(encoding: str) -> None:
    if encoding not in ("linear", "srgb"):
        raise InputError(f"encoding must be 'linear' or 'srgb', got {encoding!r}")


def ptm_channel_coefficients(model: FittedModel, *, encoding: str = "linear",
                             light_dirs: np.ndarray | None = None) -> np.ndarray:
    """Per-channel PTM coefficients (H, W, 3, 6), full scale 1.0, in .ptm term order (u^2, v^2, uv, u, v, 1).

    A `cbm.models.ptm.PtmModel` whose values are in ``encoding`` is taken exactly (LRGB as luminance x
    colour): a linear-space PTM for ``"linear"``, an encoded-space PTM (`cbm.fitspace`, the default on sRGB
    inputs) for ``"srgb"`` (values as RTIViewer and Relight display them). Any other model, or a PTM in the
    other space, is projected by least squares onto the PTM basis from renders at `light_dirs` (default: 200
    lights over the hemisphere above 10 degrees elevation), sRGB-encoded first when asked.
    """
    from cbm.fitspace import values_encoding
    from cbm.models.ptm import PtmModel

    _check_encoding(encoding)
    if isinstance(model, PtmModel) and encoding == values_encoding(model):
        if model.rgb is None:
            return _as_rgb(np.asarray(model.coef, np.float64)).transpose(0, 1, 3, 2)
        lum = np.asarray(model.coef, np.float64)[..., 0]
        return lum[:, :, None, :] * _as_rgb(np.asarray(model.rgb, np.float64))[..., None]
    from cbm.transcode import hemisphere_lights, project

    encode = None
    if encoding == "srgb":
        from cbm.io.images import linear_to_srgb

        encode = linear_to_srgb
    lights = hemisphere_lights() if light_dirs is None else np.asarray(light_dirs, np.float64)
    coef = project(model, ptm_basis, lights, encode)  # (H, W, 6, C)
    return _as_rgb(coef.astype(np.float64)).transpose(0, 1, 3, 2)


def ptm_from_model(model: FittedModel, *, fmt: str = "rgb", encoding: str = "linear",
                   light_dirs: np.ndarray | None = None) -> PtmData:
    """A PTM file's content for any fitted model (see `ptm_channel_coefficients` for what is exact).

    fmt : "rgb" (PTM_FORMAT_RGB) or "lrgb" (PTM_FORMAT_LRGB). An LRGB PtmModel written as LRGB in the
    encoding of its own values keeps its luminance/colour split; otherwise LRGB is factored by `rgb_to_lrgb`.
    """
    from cbm.fitspace import values_encoding
    from cbm.models.ptm import PtmModel

    if fmt not in ("rgb", "lrgb"):
        raise InputError(f"PTM format must be 'rgb' or 'lrgb', got {fmt!r}")
    _check_encoding(encoding)
    if (fmt == "lrgb" and isinstance(model, PtmModel) and model.rgb is not None
            and encoding == values_encoding(model)):
        lum = np.asarray(model.coef, np.float64)[..., 0] * 255.0  # (H, W, 6)
        rgb = _as_rgb(np.asarray(model.rgb, np.float64))
        # the file's colour multiplier is at most 1 (byte / 255): move the per-pixel peak into luminance
        peak = np.max(np.abs(rgb), axis=2)
        peak = np.where(peak > 1e-12, peak, 1.0)
        return encode_lrgb(lum * peak[..., None], np.clip(rgb / peak[..., None], 0.0, 1.0) * 255.0)
    c8 = ptm_channel_coefficients(model, encoding=encoding, light_dirs=light_dirs) * 255.0
    return encode_rgb(c8) if fmt == "rgb" else encode_lrgb(*rgb_to_lrgb(c8))


def model_from_ptm(data: PtmData, source: str = "") -> PtmModel:
    """The `cbm.models.ptm.PtmModel` ("ptm" or "ptm-lrgb") that renders what the file holds, full scale 1.0
    in the file's own encoding."""
    from cbm.models.ptm import PtmModel

    h, w = data.height, data.width
    level = np.zeros((h, w), np.uint8)
    params = {"source": source, "ptm_format": data.format}
    c = data.coefficients() / np.float32(255.0)
    if data.format == "PTM_FORMAT_RGB":
        return PtmModel(np.ascontiguousarray(c.transpose(0, 1, 3, 2)), level, None, params, {})
    assert data.rgb_bytes is not None
    rgb = data.rgb_bytes.astype(np.float32) / np.float32(255.0)
    return PtmModel(np.ascontiguousarray(c[..., None]), level, rgb, params, {})
