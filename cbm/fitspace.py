"""The value space a single-stack baseline (PTM, HSH, RBF) is fitted in: ``"encoded"`` or ``"linear"``.

RTIBuilder, PTMfitter and Relight fit their polynomials to the values the image files *store*: for 8-bit
sRGB JPEGs, the sRGB-encoded values, not linear radiance. Their viewers evaluate the polynomial and show the
result as it is (clamped to 0..255). The error people see is measured there too, so a baseline fitted in
linear light and encoded afterwards is a weaker baseline than the one RTI users know (least squares in the
wrong space: dark regions get too little weight, highlights too much).

``FitInput`` arrays are always linear (``cbm.data``). A baseline in the ``"encoded"`` space therefore
encodes the input's linear values back to what the files held (:func:`encode`), fits those, and its
``render`` decodes the polynomial's value (clamped below at 0, as the viewers clamp) back to linear, so the
model still satisfies the registry's contract (renders are linear) and ``Model.render(encoded=True)`` gives
exactly ``clip(polynomial, 0, 1)``: what RTIViewer shows. Its coefficients are then the ones a ``.ptm`` or
``.rti`` stores, unchanged (``cbm.io.ptm``, ``cbm.io.rti``).

Default (:func:`resolve_space`): ``"encoded"`` for sRGB inputs, ``"linear"`` for linear inputs (for which the
two are the same thing). ``space="linear"`` keeps the old behaviour, and the old numbers, on sRGB inputs.

Saturated samples (:func:`fit_input`): readers mark samples at full scale invalid, because a clipped value is
not the radiance a physical model needs. In the encoded space a clipped value is a stored value like any
other, and the RTI tools fit it (a highlight that saturates at the fit lights saturates at nearby held-out
lights too, so dropping it makes the baseline worse where it is compared). So by default
(``saturated=None``) an encoded-space fit uses the saturated samples and a linear-space fit masks them;
``saturated="mask"`` or ``"fit"`` chooses.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from cbm.data import all_below, opencv
from cbm.errors import InputError

if TYPE_CHECKING:
    from cbm.data import FitInput

SPACES = ("encoded", "linear")
SATURATED = ("fit", "mask")
FULL_SCALE = 0.998  # a stored value at or above this (any channel) is saturated (cbm.io.inputs.SATURATION)


def resolve_space(space: str | None, encoding: str) -> str:
    """The space a baseline is fitted in, for inputs stored in ``encoding`` ("linear" or "srgb").

    ``None`` (or ``"auto"``) means the default: ``"encoded"`` for sRGB inputs, ``"linear"`` otherwise.
    ``"encoded"`` on linear inputs is ``"linear"`` (the stored values are linear), so the recorded space says
    what the coefficients hold: ``"encoded"`` = sRGB-encoded values, ``"linear"`` = linear values.
    """
    if space is None or space == "auto":
        return "encoded" if encoding == "srgb" else "linear"
    if space not in SPACES:
        raise InputError(f"space: expected one of {', '.join(SPACES)} (or 'auto'), got {space!r}")
    return space if encoding == "srgb" else "linear"


def encode(linear: np.ndarray) -> np.ndarray:
    """sRGB encoding (IEC 61966-2-1) of linear values, float32, not clipped above 1 (values above full
    scale, e.g. after dividing by light intensities, keep growing along the same curve); negative -> 0."""
    x = np.maximum(np.asarray(linear, np.float32), np.float32(0.0))
    # the curve's operations in place, one pass each (np.where over both branches cost 4x the power alone);
    # the same float32 operations in the same order, so the values are bitwise those of the formula
    out = np.power(x, 1 / 2.4)
    out *= 1.055
    out -= 0.055
    low = x <= 0.0031308
    np.copyto(out, x * np.float32(12.92), where=low)
    return out


def decode(encoded: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode`: encoded values (clamped below at 0, as RTI viewers clamp) to linear,
    float32, never NaN (non-finite values become 0)."""
    x = np.nan_to_num(np.asarray(encoded, np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    x = np.maximum(x, np.float32(0.0), out=x if x is not encoded else None)
    out = x + 0.055  # in place from here on, bitwise the formula's float32 operations (see encode)
    out /= 1.055
    np.power(out, 2.4, out=out)
    low = x <= 0.04045
    np.copyto(out, x / np.float32(12.92), where=low)
    return out


def values_encoding(model: object) -> str:
    """The encoding of the values a baseline's coefficients produce ("srgb" for an encoded-space model,
    "linear" otherwise, and for any model without a ``space``): what a .ptm/.rti can store unchanged."""
    return "srgb" if getattr(model, "space", "linear") == "encoded" else "linear"


def resolve_saturated(saturated: str | None, space: str) -> str:
    """What a fit in ``space`` does with saturated samples: "fit" them (encoded default) or "mask" them."""
    if saturated is None:
        return "fit" if space == "encoded" else "mask"
    if saturated not in SATURATED:
        raise InputError(f"saturated: expected one of {', '.join(SATURATED)}, got {saturated!r}")
    return saturated


def fit_input(inp: FitInput, space: str, saturated: str, stored: np.ndarray | None = None) -> FitInput:
    """``inp`` with the samples the fit uses marked valid: with ``saturated="fit"``, invalid samples whose
    stored value is at full scale in some channel count again (non-finite samples, stored as 0, stay out).
    ``stored``: the values the files held, when the caller has them (else taken from the codes the reader
    kept, ``inp.stored_codes()``, or computed from ``inp``)."""
    if saturated == "mask" or inp.valid is None or bool(inp.valid.all()):
        return inp
    st = inp.stored_codes()
    if stored is None and st is not None:
        full = _stored_table(st.table, inp.encoding) >= FULL_SCALE
        first = int(np.argmax(full)) if full.any() else 256
        if full[first:].all():  # the codes at full scale are the top ones (the table rises)
            return replace(inp, valid=inp.valid | ~all_below(st.codes, first))
    if stored is None:
        stored = encode(inp.total()) if inp.encoding == "srgb" else inp.total()
    clipped = np.asarray((stored >= FULL_SCALE).any(axis=-1))
    return replace(inp, valid=inp.valid | clipped)


def fit_values(images: np.ndarray, space: str) -> np.ndarray:
    """The values a baseline fits: the linear ``images`` (N, H, W, C) themselves, or encoded."""
    return encode(images) if space == "encoded" else np.asarray(images, np.float32)


def fitted_values(inp: FitInput, space: str, saturated: str) -> tuple[FitInput, np.ndarray]:
    """``(fit_input(inp, space, saturated), fit_values(inp.total(), space))`` with the sRGB encoding of
    the images computed once (the saturation test of an encoded-space fit reads the values it fits).

    When the reader kept the files' codes (``inp.stored_codes()``), an encoded-space fit takes its values
    from them through a 256-entry table, ``encode(table)[codes]``: bitwise ``encode(inp.total())`` (encode
    is elementwise, and the stack is ``table[codes]``), without a ``**(1/2.4)`` per value."""
    st = inp.stored_codes()
    if st is not None and space == "encoded" and inp.encoding == "srgb":
        return fit_input(inp, space, saturated), lookup(st.codes, _stored_table(st.table, inp.encoding))
    total = inp.total()
    values = fit_values(total, space)
    if saturated == "mask" or inp.valid is None or bool(inp.valid.all()):
        return inp, values
    stored = values if (space == "encoded" and inp.encoding == "srgb") else None
    return fit_input(inp, space, saturated, stored=stored), values


def _stored_table(table: np.ndarray, encoding: str) -> np.ndarray:
    """The values a file stored, per code: the reader's linear ``table`` encoded back (sRGB files)."""
    return encode(table) if encoding == "srgb" else np.asarray(table, np.float32)


LOOKUP_PIXELS = 1 << 17  # per OpenCV LUT call: under its threading threshold (2^18), see `lookup`


def lookup(codes: np.ndarray, table: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``table[codes]`` for uint8 ``codes`` (..., C) and a float32 (256,) ``table``, as float32 (into
    ``out`` when given).

    OpenCV's ``LUT`` where it can (C <= 4; ~6x ``np.take``, which is the fallback and gives the same
    values), called on bands of at most ``LOOKUP_PIXELS`` pixels: a larger call hands the work to OpenCV's
    own thread pool, whose spinning workers cost more CPU than they save when the caller's threads already
    keep every CPU busy (a read decodes on one thread per CPU, tiles are fitted in parallel)."""
    t = np.asarray(table, np.float32)
    res = np.empty(codes.shape, np.float32) if out is None else out
    cv2 = opencv()
    if cv2 is None or codes.ndim < 3 or codes.shape[-1] > 4 or not res.flags.c_contiguous:
        np.take(t, codes, out=res)
        return res
    lut = t.reshape(1, 256)
    h, w = codes.shape[-3:-1]
    step = max(1, LOOKUP_PIXELS // max(1, w))
    for img, dst in zip(codes.reshape(-1, *codes.shape[-3:]), res.reshape(-1, *codes.shape[-3:]), strict=True):
        for y in range(0, h, step):
            cv2.LUT(img[y:y + step], lut, dst=dst[y:y + step])
    return res


def to_linear(values: np.ndarray, space: str) -> np.ndarray:
    """A baseline's raw evaluation (in its space) -> linear values (what ``render`` returns). Encoded values
    are decoded in place (``values`` is the caller's fresh render) by :func:`decode_fast`."""
    return decode_fast(values) if space == "encoded" else values


def decode_fast(encoded: np.ndarray) -> np.ndarray:
    """:func:`decode` to within 1e-5 relative or 1e-8 absolute, overwriting ``encoded`` when it is a
    C-contiguous float32 array (else, and without OpenCV: :func:`decode` itself). Clamped below at 0 and
    never NaN, as :func:`decode`.

    No per-value branch: with ``t = 0.04045`` (where the curve's two pieces meet, ``p(t) = t / 12.92`` for the
    power piece ``p``), ``decode(x) = p(max(x, t)) + (min(x, t) - t) / 12.92`` on both sides; the power is
    OpenCV's vectorized ``pow`` (``np.power`` on float32 is a scalar loop, ~3x slower), and the masked copies
    of the two-branch formula (~3.5 ns a value each) are gone."""
    cv2 = opencv()
    x = encoded
    if cv2 is None or not isinstance(x, np.ndarray) or x.dtype != np.float32 or not x.flags.c_contiguous \
            or x.size == 0:
        return decode(x)
    flat = x.reshape(-1, x.shape[-1] if x.ndim > 1 else 1)
    t = np.float32(0.04045)
    np.maximum(flat, np.float32(0.0), out=flat)  # NaN stays NaN: cleaned at the end
    low = np.minimum(flat, t)
    np.maximum(flat, t, out=flat)
    _power_piece(cv2, flat)
    # minus p(t) as this very kernel computes it: black decodes to 0 exactly, x <= t to x / 12.92
    cv2.addWeighted(flat, 1.0, low, 1 / 12.92, -float(_power_piece(cv2, np.full((1, 1), t))[0, 0]), dst=flat)
    if not np.isfinite(flat.sum()):  # NaN/inf propagate into the sum; a rare case pays the mask
        np.nan_to_num(flat, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    np.maximum(flat, np.float32(0.0), out=flat)
    return x


def _power_piece(cv2: Any, x: np.ndarray) -> np.ndarray:
    """((x + 0.055) / 1.055) ** 2.4 in place (float32, 2-D)."""
    cv2.addWeighted(x, 1 / 1.055, x, 0.0, 0.055 / 1.055, dst=x)
    cv2.pow(x, 2.4, dst=x)
    return x
