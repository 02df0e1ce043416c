"""What every model is fitted on: light directions and the per-light images, split into components.

`FitInput` is the one input type of `cbm.fit.fit` and of every registered model. Its arrays are always
**linear** radiometric values, float32, full scale 1.0: loaders that read sRGB-encoded files (8-bit JPEG/PNG
RTI sets) decode them with `cbm.io.images.srgb_to_linear` first and record `encoding="srgb"`, so that a
model fits physics (the cosine law is linear in radiance) and `cbm.model.Model` can encode its renders back
into the encoding of the inputs.

A reader of 8-bit files may also hand over what the files stored (:class:`StoredValues`: the codes and the
table that decoded them), so that a fit in the files' own encoded space (``cbm.fitspace``) takes the stored
values as they are instead of re-encoding the linear stack.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from cbm.errors import InputError

ENCODINGS = ("linear", "srgb")


@dataclass(frozen=True, eq=False)
class StoredValues:
    """The 8-bit codes that one ``direct`` stack was decoded from: ``direct == table[codes]``.

    Attributes
    ----------
    codes : (N, H, W, C) uint8
        The values the image files stored.
    table : (256,) float32
        Code -> the linear value in ``direct`` (the reader's decoding table).
    of : (N, H, W, C) float32
        The very array these codes decode to. A `FitInput` uses them only while its ``direct`` *is* this
        array (:meth:`FitInput.stored_codes`), so a copy of the input with other images (``replace``,
        :meth:`FitInput.with_components`) never pairs them with codes they did not come from.
    """

    codes: np.ndarray
    table: np.ndarray
    of: np.ndarray

    def __post_init__(self) -> None:
        if self.codes.dtype != np.uint8 or self.codes.shape != self.of.shape:
            raise InputError(f"stored codes: expected uint8 {self.of.shape}, "
                             f"got {self.codes.dtype} {self.codes.shape}")
        if self.table.shape != (256,) or self.table.dtype != np.float32:
            raise InputError(f"stored table: expected float32 (256,), got {self.table.dtype} {self.table.shape}")


@dataclass(frozen=True)
class FitInput:
    """Light directions and the images under each, as components.

    Attributes
    ----------
    light_dirs : (N, 3) float
        Unit vectors from the surface to the light (x right, y up, z to the camera).
    direct : (N, H, W, C) float32
        Direct component; for plain RTI input (no separation) the whole images.
    global_ : (N, H, W, C) float32 or None
        Global component, or None when the input was not separated.
    valid : (N, H, W) bool or None
        False marks a sample to treat as missing (saturated, masked); None = all valid.
    encoding : str
        Encoding of the *source files* ("linear" or "srgb"); the arrays here are linear either way.
    names : tuple of str
        Per-light source names (empty or N entries).
    reasons : (N, H, W) uint8 or None
        The separation's reason bits per sample (``cbm.separation.REASON_*``, 0 = separated reliably), when
        the input was separated. ``valid`` says whether the *split* is usable; ``reasons`` lets a model see
        why not: a low-contrast sample (a cast shadow: direct within noise of 0) or an ill-conditioned split
        still has a trustworthy sum direct + global, which is what single-stack baselines fit
        (:meth:`total_valid`).
    row0 : int
        Row of the whole image at which these rows start (0 unless this is a row band of a tiled fit, see
        :meth:`rows`): lets a model look up image-wide state fitted before tiling.
    core : (start, stop) or None
        In a tile with context rows, the rows (of this band) that the tile's result is kept for; models count
        per-pixel diagnostics there only. None: all rows.
    stored : StoredValues or None
        What the files stored, when a reader of 8-bit files kept it (see :meth:`stored_codes`).
    """

    light_dirs: np.ndarray
    direct: np.ndarray
    global_: np.ndarray | None = None
    valid: np.ndarray | None = None
    encoding: str = "linear"
    names: tuple[str, ...] = ()
    reasons: np.ndarray | None = None
    row0: int = 0
    core: tuple[int, int] | None = None
    stored: StoredValues | None = None

    def __post_init__(self) -> None:
        l = np.asarray(self.light_dirs)
        d = self.direct
        if l.ndim != 2 or l.shape[1] != 3:
            raise InputError(f"light_dirs: expected shape (N, 3), got {l.shape}")
        if d.ndim != 4:
            raise InputError(f"direct: expected shape (N, H, W, C), got {d.shape}")
        if d.shape[0] != l.shape[0]:
            raise InputError(f"direct has {d.shape[0]} images but light_dirs has {l.shape[0]} rows")
        if not np.all(np.isfinite(l)):
            raise InputError("light_dirs: non-finite values")
        norms = np.linalg.norm(l, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise InputError(f"light_dirs: not unit vectors (norms {norms.min():.4f}..{norms.max():.4f})")
        if self.global_ is not None and self.global_.shape != d.shape:
            raise InputError(f"global_: expected shape {d.shape} like direct, got {self.global_.shape}")
        if self.valid is not None:
            if self.valid.shape != d.shape[:3] or self.valid.dtype != np.bool_:
                raise InputError(f"valid: expected bool {d.shape[:3]}, "
                                 f"got {self.valid.dtype} {self.valid.shape}")
        if self.encoding not in ENCODINGS:
            raise InputError(f"encoding: expected one of {ENCODINGS}, got {self.encoding!r}")
        if self.reasons is not None and self.reasons.shape != d.shape[:3]:
            raise InputError(f"reasons: expected {d.shape[:3]}, got {self.reasons.shape}")
        if self.names and len(self.names) != l.shape[0]:
            raise InputError(f"names: expected {l.shape[0]} entries, got {len(self.names)}")

    # --- shape --------------------------------------------------------------------------------------
    @property
    def n_lights(self) -> int:
        return int(self.direct.shape[0])

    @property
    def shape(self) -> tuple[int, int, int]:
        """(H, W, C) of one image."""
        n, h, w, c = self.direct.shape
        return int(h), int(w), int(c)

    @property
    def separated(self) -> bool:
        return self.global_ is not None

    def total(self) -> np.ndarray:
        """(N, H, W, C) full images: direct + global (the direct itself for plain RTI input)."""
        if self.global_ is None:
            return np.asarray(self.direct, np.float32)
        return (np.asarray(self.direct, np.float32) + np.asarray(self.global_, np.float32)).astype(np.float32)

    def valid_or_none(self) -> np.ndarray | None:
        """The mask, or None when every sample is valid (lets models use one shared pseudo-inverse)."""
        if self.valid is None or bool(self.valid.all()):
            return None
        return self.valid

    def total_valid(self) -> np.ndarray | None:
        """Mask of samples whose sum direct + global is usable (None = all): ``valid``, plus the samples
        invalid only for reasons that concern the split, not the sum (low contrast, ill-conditioned)."""
        if self.valid is None or self.reasons is None:
            return self.valid_or_none()
        from cbm.separation import REASON_ILL_CONDITIONED, REASON_LOW_CONTRAST

        split_only = np.uint8(REASON_LOW_CONTRAST | REASON_ILL_CONDITIONED)
        v = self.valid | ((self.reasons & ~split_only) == 0)
        return None if bool(v.all()) else v

    def stored_codes(self) -> StoredValues | None:
        """What the files of this plain-RTI input stored (``direct == table[codes]``), or None: none kept,
        the input is separated, or ``direct`` is not the array they were decoded to."""
        st = self.stored
        if st is None or self.global_ is not None or st.of is not self.direct:
            return None
        return st

    def with_stored(self, codes: np.ndarray, table: np.ndarray) -> FitInput:
        """This input with the 8-bit ``codes`` (N, H, W, C) that ``direct`` was decoded from through
        ``table`` (256,) kept beside it (the caller vouches that ``direct == table[codes]``)."""
        return replace(self, stored=StoredValues(codes, np.asarray(table, np.float32), self.direct))

    # --- slicing ------------------------------------------------------------------------------------
    def _cut(self, index: Any, **changes: Any) -> FitInput:
        """The same input with every per-sample array (N, H, W, ...) indexed by ``index`` (views where numpy
        gives them), and the fields in ``changes`` replaced."""

        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[index]

        direct = self.direct[index]
        st = self.stored_codes()
        stored = None if st is None else StoredValues(st.codes[index], st.table, direct)
        return replace(self, direct=direct, global_=cut(self.global_), valid=cut(self.valid),
                       reasons=cut(self.reasons), stored=stored, **changes)

    def rows(self, start: int, stop: int) -> FitInput:
        """The band of image rows [start, stop) (views, no copy)."""
        return self._cut((slice(None), slice(start, stop)), row0=self.row0 + int(start), core=None)

    def strided(self, step: int) -> FitInput:
        """Every ``step``-th row and column (views, no copy): a sparse sample of the image for image-wide
        statistics (``row0`` 0: its rows are not a band of the image)."""
        k = max(1, int(step))
        return self._cut((slice(None), slice(None, None, k), slice(None, None, k)), row0=0, core=None)

    def lights(self, index: np.ndarray | slice | list[int]) -> FitInput:
        """A subset of the lights (e.g. to hold some out for evaluation)."""
        idx = np.arange(self.n_lights)[index]
        return self._cut(idx, light_dirs=np.asarray(self.light_dirs)[idx],
                         names=tuple(self.names[i] for i in idx) if self.names else ())

    def with_components(self, direct: np.ndarray, global_: np.ndarray | None) -> FitInput:
        """Same lights, mask, reasons and encoding; other images (e.g. one component as plain input)."""
        return replace(self, direct=direct, global_=global_, stored=None)

    def as_image(self) -> FitInput:
        """Plain-RTI view: the sum direct + global as the only stack, masked by :meth:`total_valid`."""
        if self.global_ is None:
            return self
        return replace(self, direct=self.total(), global_=None, valid=self.total_valid(), reasons=None,
                       stored=None)


def opencv() -> Any:
    """The OpenCV module, or None where it cannot be imported: the fast kernels that use it (table look-ups,
    channel range tests) have numpy fallbacks that give the same values. Imported on first use only (``import
    cbm`` loads no OpenCV)."""
    try:
        import cv2
    except ImportError:  # pragma: no cover - a core dependency; the fallbacks are tested on their own
        return None
    return cv2


def all_below(codes: np.ndarray, limit: int, out: np.ndarray | None = None) -> np.ndarray:
    """Integer images (..., H, W, C) -> bool (..., H, W): True where every channel is below ``limit`` (a
    sample with no channel at full scale). Written into ``out`` when given.

    One OpenCV ``inRange`` pass per image where it can (C <= 4, uint8/uint16: several times the speed of
    the per-channel numpy passes, which are the fallback and give the same mask)."""
    a = np.asarray(codes)
    res = np.empty(a.shape[:-1], bool) if out is None else out
    c = a.shape[-1]
    if limit <= 0 or limit > np.iinfo(a.dtype).max:
        res[...] = limit > 0
        return res
    cv2 = opencv()
    if cv2 is not None and a.ndim >= 3 and c <= 4 and a.dtype in (np.uint8, np.uint16) and res.flags.c_contiguous:
        flat, dst = a.reshape(-1, *a.shape[-3:]), res.reshape(-1, *a.shape[-3:-1]).view(np.uint8)
        lo, hi = (0,) * c, (int(limit) - 1,) * c
        for img, d in zip(flat, dst, strict=True):
            cv2.inRange(img, lo, hi, dst=d)  # 255 where inside: a true bool is 1
        np.bitwise_and(dst, 1, out=dst)
        return res
    np.less(a[..., 0], limit, out=res)
    for k in range(1, c):
        res &= a[..., k] < limit
    return res


def all_finite(a: np.ndarray) -> bool:
    """True when no value of the float array ``a`` is NaN or infinite, in one fast reduction: its sum is
    finite if every value is (NaN and infinities propagate). A sum that overflows says False for finite
    values: callers then take their slow path (a mask, a replacement), which is right either way."""
    if a.size == 0:
        return True
    with np.errstate(over="ignore", invalid="ignore"):  # inf - inf, an overflow: not finite, no warning
        return bool(np.isfinite(np.add.reduce(a, axis=None)))


def nonfinite_pixels(a: np.ndarray) -> np.ndarray:
    """(..., C) -> (...) True where some channel is NaN/inf. One fast reduction first (:func:`all_finite`):
    the per-pixel mask, a slow reduce over the short last axis, is only built when something is not finite."""
    if all_finite(a):
        return np.zeros(a.shape[:-1], bool)
    return np.asarray(~np.isfinite(a).all(axis=-1))


def make_fit_input(light_dirs: np.ndarray, direct: np.ndarray, global_: np.ndarray | None = None,
                   valid: np.ndarray | None = None, encoding: str = "linear",
                   names: tuple[str, ...] | list[str] = (), reasons: np.ndarray | None = None, *,
                   finite: bool = False) -> FitInput:
    """Build a FitInput from loose arrays: normalizes light vectors, casts to float32, replaces non-finite
    pixels by 0 and marks them invalid (so no model ever sees NaN/inf).

    ``finite=True``: the caller vouches that every value is finite (images decoded from integer codes), and
    the scan for non-finite values (two passes over every array) is skipped."""
    l = np.asarray(light_dirs, np.float64)
    if l.ndim != 2 or l.shape[1] != 3:
        raise InputError(f"light_dirs: expected shape (N, 3), got {l.shape}")
    n = np.linalg.norm(l, axis=1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-9):
        raise InputError("light_dirs: zero-length or non-finite vector")
    l = l / n
    d = np.asarray(direct, np.float32)
    if d.ndim == 3:
        d = d[..., None]
    g = None if global_ is None else np.asarray(global_, np.float32)
    if g is not None and g.ndim == 3:
        g = g[..., None]
    v = None if valid is None else np.asarray(valid, bool)
    r = None if reasons is None else np.asarray(reasons, np.uint8)
    if not finite:
        bad = nonfinite_pixels(d)
        if g is not None and g.shape == d.shape:
            bad |= nonfinite_pixels(g)
        if bad.any():
            d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
            if g is not None:
                g = np.where(np.isfinite(g), g, 0.0).astype(np.float32)
            v = ~bad if v is None else (v & ~bad)
            if r is not None:
                from cbm.separation import REASON_NONFINITE

                r = np.where(bad, r | np.uint8(REASON_NONFINITE), r).astype(np.uint8)
    return FitInput(l, d, g, v, encoding, tuple(names), r)
