"""RTIBuilder `.rti` files holding hemispherical harmonics (HSH) coefficients.

Layout, as written by RTIBuilder's HSH fitter and read by RTIViewer and Relight: text lines (CR LF in
RTIBuilder's files; LF accepted) -- comment lines starting with ``#`` (the first is ``#HSH1.2``), the type
(``3`` = HSH), ``width height bands`` (bands = 3), ``terms basis_type element_size`` (terms 4, 9 or 16;
basis_type 2 = RGB channels apart; element_size 1 = bytes, 4 = float32) -- then ``terms`` float32 scales and
``terms`` float32 biases (little endian), then per pixel, rows **top to bottom**, per colour channel, the
``terms`` coefficients. A byte ``c`` of term ``k`` means ``c / 255 * scale[k] + bias[k]`` (RTIBuilder writes
scale = max - min and bias = min over the image). Coefficients multiply the HSH basis of
`cbm.models.hsh.hsh_basis` (RTIViewer's normalization and term order) and give values with full scale 1.0.

The reader bounds every size before allocating and raises `InputError` naming the file on any problem.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cbm.errors import InputError

if TYPE_CHECKING:
    from cbm.models import FittedModel
    from cbm.models.hsh import HshModel

MAX_SIDE = 1 << 16
MAX_PIXELS = 1 << 28
_HEADER_MAX = 4096
TERMS = (1, 4, 9, 16)
MAX_VALUE = 1e15  # |scale|, |bias|, |float coefficient|: products stay far inside float32


@dataclass(frozen=True)
class RtiData:
    """HSH coefficients as stored.

    coeff : (H, W, 3, T) uint8 (element_size 1) or float32 (element_size 4), image order (top row first).
    scale, bias : (T,) float32; value = c / 255 * scale + bias for bytes, c * scale + bias for floats.
    """

    coeff: np.ndarray
    scale: np.ndarray
    bias: np.ndarray

    @property
    def terms(self) -> int:
        return int(self.coeff.shape[3])

    @property
    def order(self) -> int:
        return int(round(np.sqrt(self.terms)))

    def coefficients(self) -> np.ndarray:
        """(H, W, 3, T) float32 decoded coefficients."""
        c = self.coeff.astype(np.float32)
        if self.coeff.dtype == np.uint8:
            c = c / np.float32(255.0)
        return c * self.scale.astype(np.float32) + self.bias.astype(np.float32)


def encode_hsh(coeffs: np.ndarray) -> RtiData:
    """Quantize (H, W, 3, T) coefficients to bytes with RTIBuilder's per-term min/max scale and bias
    (rounded to nearest, so the error is at most scale / 510)."""
    c = np.asarray(coeffs, np.float64)
    if c.ndim != 4 or c.shape[2] != 3 or c.shape[3] not in TERMS:
        raise ValueError(f"HSH coefficients must be (H, W, 3, T) with T in {TERMS}, got {c.shape}")
    if not np.all(np.isfinite(c)):
        raise ValueError("HSH coefficients must be finite")
    flat = c.reshape(-1, c.shape[3])
    mn, mx = flat.min(axis=0), flat.max(axis=0)
    scale = (mx - mn).astype(np.float32)
    scale = np.where(scale > 0, scale, np.float32(1e-6)).astype(np.float32)  # Relight divides by it
    bias = mn.astype(np.float32)
    q = np.rint((c - bias.astype(np.float64)) / scale.astype(np.float64) * 255.0)
    return RtiData(np.clip(q, 0, 255).astype(np.uint8), scale, bias)


def write_rti(path: str | os.PathLike[str], data: RtiData) -> None:
    """Write an HSH `.rti` (bytes, RTIBuilder's header with CR LF line ends), atomically."""
    from cbm.io.atomic import atomic_write_bytes

    h, w, bands, t = data.coeff.shape
    if bands != 3 or t not in TERMS or data.coeff.dtype != np.uint8:
        raise ValueError(f"write_rti needs (H, W, 3, T) uint8 with T in {TERMS}, got {data.coeff.dtype} "
                         f"{data.coeff.shape}")
    header = f"#HSH1.2\r\n3\r\n{w} {h} 3\r\n{t} 2 1\r\n".encode("ascii")
    blob = (header + np.asarray(data.scale, "<f4").tobytes() + np.asarray(data.bias, "<f4").tobytes()
            + np.ascontiguousarray(data.coeff).tobytes())
    atomic_write_bytes(Path(path), blob)


def _line(head: bytes, pos: int, p: Path) -> tuple[str, int]:
    nl = head.find(b"\n", pos)
    if nl < 0:
        raise InputError(f"{p}: truncated .rti header")
    try:
        text = head[pos:nl].decode("ascii").strip()
    except UnicodeDecodeError:
        raise InputError(f"{p}: .rti header is not ASCII text") from None
    return text, nl + 1


def _ints(text: str, n: int, what: str, p: Path) -> list[int]:
    if not re.fullmatch(r"[+-]?\d+(\s+[+-]?\d+)*", text) or len(text.split()) != n:
        raise InputError(f"{p}: .rti {what} line must hold {n} integers, got {text[:40]!r}")
    return [int(x) for x in text.split()]


def read_rti(path: str | os.PathLike[str]) -> RtiData:
    """Read an HSH `.rti` (element_size 1 or 4) into image order."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    size = p.stat().st_size
    with open(p, "rb") as f:
        head = f.read(_HEADER_MAX)
        if not head.startswith(b"#HSH"):
            raise InputError(f"{p}: not an HSH .rti file (expected '#HSH1.2' first, got {head[:12]!r})")
        pos = 0
        text = "#"
        while text.startswith("#") or not text:
            text, pos = _line(head, pos, p)
        (rti_type,) = _ints(text, 1, "type", p)
        if rti_type != 3:
            raise InputError(f"{p}: .rti type {rti_type} is not supported (only 3 = HSH)")
        text, pos = _line(head, pos, p)
        w, h, bands = _ints(text, 3, "'width height bands'", p)
        if not (0 < w <= MAX_SIDE and 0 < h <= MAX_SIDE) or w * h > MAX_PIXELS:
            raise InputError(f"{p}: .rti size {w}x{h} is outside 1..{MAX_SIDE} per side")
        if bands != 3:
            raise InputError(f"{p}: .rti with {bands} bands is not supported (only 3)")
        text, pos = _line(head, pos, p)
        terms, _basis_type, elem = _ints(text, 3, "'terms basis_type element_size'", p)
        if terms not in TERMS:
            raise InputError(f"{p}: {terms} HSH terms; expected one of {TERMS}")
        if elem not in (1, 4):
            raise InputError(f"{p}: element size {elem}; expected 1 (bytes) or 4 (float32)")
        need = 8 * terms + w * h * 3 * terms * elem
        if size - pos < need:
            raise InputError(f"{p}: truncated .rti payload: {size - pos} bytes for {w}x{h}x3x{terms} "
                             f"(need {need})")
        f.seek(pos)
        sb = np.frombuffer(f.read(8 * terms), "<f4")
        body = f.read(need - 8 * terms)
    if len(body) != need - 8 * terms:
        raise InputError(f"{p}: truncated .rti payload (file changed while reading)")
    scale, bias = sb[:terms].astype(np.float32), sb[terms:].astype(np.float32)
    if not (np.all(np.isfinite(scale)) and np.all(np.isfinite(bias))):
        raise InputError(f"{p}: non-finite HSH scale or bias")
    if np.any(np.abs(scale) > MAX_VALUE) or np.any(np.abs(bias) > MAX_VALUE):
        raise InputError(f"{p}: absurd HSH scale/bias (|value| > {MAX_VALUE:g})")
    if elem == 1:
        coeff = np.frombuffer(body, np.uint8).reshape(h, w, 3, terms).copy()
    else:
        coeff = np.frombuffer(body, "<f4").reshape(h, w, 3, terms).astype(np.float32)
        if not np.all(np.isfinite(coeff)) or np.any(np.abs(coeff) > MAX_VALUE):
            raise InputError(f"{p}: non-finite or absurd HSH coefficients")
    return RtiData(coeff, scale, bias)


# --- conversion to and from the model objects ------------------------------------------------------------
def hsh_channel_coefficients(model: FittedModel, *, order: int = 3, encoding: str = "linear",
                             light_dirs: np.ndarray | None = None) -> np.ndarray:
    """HSH coefficients (H, W, 3, order^2), full scale 1.0: an `HshModel` of that order whose values are in
    ``encoding`` exactly (a linear-space HSH for ``"linear"``, an encoded-space one, `cbm.fitspace`, for
    ``"srgb"``); anything else projected onto the HSH basis from renders at `light_dirs` (default 200 lights
    over the hemisphere above 10 degrees), sRGB-encoded first for ``"srgb"``."""
    from cbm.fitspace import values_encoding
    from cbm.models.hsh import THETA_MARGIN, HshModel, hsh_basis

    if encoding not in ("linear", "srgb"):
        raise InputError(f"encoding must be 'linear' or 'srgb', got {encoding!r}")
    if order not in (2, 3):
        raise InputError(f"HSH order must be 2 or 3, got {order}")
    if isinstance(model, HshModel) and model.order == order and encoding == values_encoding(model):
        coef = np.asarray(model.coef, np.float64)  # (H, W, T, C)
    else:
        from cbm.transcode import hemisphere_lights, project

        encode = None
        if encoding == "srgb":
            from cbm.io.images import linear_to_srgb

            encode = linear_to_srgb
        lights = hemisphere_lights() if light_dirs is None else np.asarray(light_dirs, np.float64)
        coef = project(model, lambda l: hsh_basis(l, order, THETA_MARGIN), lights, encode).astype(np.float64)
    if coef.shape[3] == 1:
        coef = np.repeat(coef, 3, axis=3)
    if coef.shape[3] != 3:
        raise InputError(f"an .rti holds 3 colour channels, the model has {coef.shape[3]}")
    return coef.transpose(0, 1, 3, 2)


def rti_from_model(model: FittedModel, *, order: int = 3, encoding: str = "linear",
                   light_dirs: np.ndarray | None = None) -> RtiData:
    """An HSH `.rti`'s content for any fitted model (see `hsh_channel_coefficients` for what is exact)."""
    return encode_hsh(hsh_channel_coefficients(model, order=order, encoding=encoding, light_dirs=light_dirs))


def model_from_rti(data: RtiData, source: str = "") -> HshModel:
    """The `cbm.models.hsh.HshModel` that renders what the file holds (full scale 1.0, file's encoding)."""
    from cbm.models.hsh import HshModel

    if data.order not in (1, 2, 3):
        raise InputError(f"{source or 'rti'}: HSH order {data.order} is not supported here (orders 1-3)")
    coef = np.ascontiguousarray(data.coefficients().transpose(0, 1, 3, 2))  # (H, W, T, 3)
    h, w = coef.shape[:2]
    return HshModel(coef, np.zeros((h, w), np.uint8), data.order, {"source": source}, {})
