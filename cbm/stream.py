"""Streamed fits of the linear baselines (``ptm``, ``hsh2``, ``hsh3``) on 8-bit sRGB captures: the model is
accumulated as the images are decoded, with no (N, H, W, C) stack.

With every sample valid (8-bit files, nothing divided by light intensities, saturated samples fitted in the
encoded space as :mod:`cbm.fitspace` does) a baseline's coefficients are one matrix applied to the values,
``coef = m @ values`` with ``m`` (K, N) from :func:`cbm.linear.shared_solver`, the same for every pixel; so

    coef += m[:, batch] @ table[codes[batch]]

batch after batch of decoded images (the 256-entry table of the values an encoded-space fit takes), a band of
pixels at a time so that the batch's values and the band's accumulators stay in cache. Decoding runs on one
thread per CPU ahead of the accumulation (a bounded window of images in flight). The coefficients equal those
of ``cbm fit`` through the stack (:func:`cbm.fit.fit_model` on :func:`cbm.io.inputs.read_input`) to float32
rounding (the products sum in another order); levels, parameters and diagnostics are the same.

:func:`fit_streamed` returns None where that does not hold (other encodings, intensities, a light set whose
full basis and fallbacks are not identifiable from all lights, options): the caller takes the stack path.
"""

from __future__ import annotations

import logging
import os
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from cbm.data import FitInput, all_finite
from cbm.model import Model

KINDS = ("ptm", "hsh2", "hsh3")
# images accumulated per pass over the pixels: as many as BATCH_BYTES of codes hold, within BATCH (each pass
# reads and writes the (K, H W C) accumulators once: 75 MB each way for a 1024^2 PTM)
BATCH = (4, 64)
BATCH_BYTES = 64 << 20
BAND_PIXELS = 1 << 12  # pixels per band of one pass: a batch's values and the band's accumulators stay in L2


def fit_streamed(lp_path: str | os.PathLike[str], kind: str, workers: int | None = None) -> Model | None:
    """``cbm fit LP --model KIND`` (default options) without the image stack, or None where it does not apply.

    Parameters
    ----------
    lp_path : path
        An ``.lp`` of image files.
    kind : str
        One of :data:`KINDS`.
    workers : int, optional
        Decoding threads (default: one per available CPU).

    Returns
    -------
    Model or None
        The model as :func:`cbm.fit.fit_model` makes it of :func:`cbm.io.inputs.read_input` (its info
        records ``"streamed": true``); None for inputs other than 8-bit sRGB image files without
        ``light_intensities.txt``, or a light set that needs per-pixel solves.
    """
    from cbm.fitspace import FULL_SCALE, encode
    from cbm.io.images import image_encoding
    from cbm.io.inputs import _table8
    from cbm.io.lp import read_lp
    from cbm.linear import DEFAULT_RCOND, shared_solver
    from cbm.models import check_light_dirs

    if kind not in KINDS or not (Path(lp_path).is_file() and Path(lp_path).suffix.lower() == ".lp"):
        return None
    lp = read_lp(lp_path)
    paths = list(lp.paths)
    if lp.intensities is not None or not paths or not all(p.is_file() for p in paths) or \
            image_encoding(paths[0]) != "srgb":
        return None
    lut, sat = _table8("srgb")
    table = encode(lut)  # what an encoded-space fit takes of each code (cbm.fitspace._stored_table)
    full = table >= FULL_SCALE
    if not full.any() or int(np.argmax(full)) > sat or not full[int(np.argmax(full)):].all():
        return None  # a saturated sample the fit would leave out: per-pixel solves (the stack path)
    l = check_light_dirs(lp.directions)
    design, fallbacks, build = _basis(kind, l, "encoded", "fit")
    got = shared_solver(design, fallbacks, DEFAULT_RCOND, 0.0)
    if got is None:
        return None
    m, level = got
    t0 = time.perf_counter()
    coef = _accumulate(paths, m, table, workers)
    h, w, _, c = coef.shape
    fitted = build(coef, np.full((h, w), level, np.uint8))
    from cbm.fit import _version

    info = {"fit_seconds": round(time.perf_counter() - t0, 4), "fit_options": {"components": "total"},
            "cbm_version": _version(),
            "separated": False, "streamed": True}
    return Model(fitted, l, (h, w, c), "srgb", tuple(lp.names), info)


def _basis(kind: str, l: np.ndarray, space: str, saturated: str) -> tuple[np.ndarray, list[np.ndarray], Any]:
    """The design (N, K), fallbacks and model builder of a baseline with its default options."""
    from cbm.linear import DEFAULT_MAX_VARIANCE, DEFAULT_RCOND

    opts: dict[str, Any] = {"rcond": DEFAULT_RCOND, "ridge": 0.0, "max_variance": DEFAULT_MAX_VARIANCE,
                            "saturated": saturated, "space": space}
    if kind == "ptm":
        from cbm.models.ptm import ptm_basis, ptm_fallbacks, rgb_ptm

        return ptm_basis(l), ptm_fallbacks(), lambda coef, level: rgb_ptm(coef, level, **opts)
    from cbm.models.hsh import THETA_MARGIN, hsh_basis, hsh_fallbacks, hsh_model

    order = int(kind[-1])
    return (hsh_basis(l, order, THETA_MARGIN), hsh_fallbacks(order)[0],
            lambda coef, level: hsh_model(coef, level, order, theta_margin=THETA_MARGIN, **opts))


class LiveBasisFit:
    """A linear baseline (:data:`KINDS`, default options) of separated components, accumulated position by
    position while a capture runs (``rig.fitting.LiveFitter``): ``coef += m[:, i] (direct_i + global_i)`` as
    each position's separation is done, so that after the last one only the pixels with an invalid sample
    (solved apart, as :func:`cbm.linear.solve_basis` solves them) and the layout of the model are left.

    Parameters
    ----------
    kind : str
        One of :data:`KINDS`.
    light_dirs : (N, 3) array
        The fit light directions, in the order of the positions' indices given to :meth:`add`.
    """

    def __init__(self, kind: str, light_dirs: np.ndarray) -> None:
        from cbm.linear import DEFAULT_RCOND, shared_solver

        self.kind = kind
        self.light_dirs = np.asarray(light_dirs, np.float64)
        self.design, self.fallbacks, self._build = _basis(kind, self.light_dirs, "linear", "mask")
        self._solver = shared_solver(self.design, self.fallbacks, DEFAULT_RCOND, 0.0)
        self._acc: np.ndarray | None = None
        self._shape: tuple[int, ...] = ()
        self._added: set[int] = set()

    @property
    def usable(self) -> bool:
        """Whether the light set has a basis every pixel with all samples valid shares (else: the stack fit)."""
        return self._solver is not None

    def add(self, i: int, direct: np.ndarray, global_: np.ndarray) -> None:
        """Position ``i``'s components (H, W, C) float32 into the sums (once per position)."""
        if self._solver is None or i in self._added:
            return
        m = self._solver[0]
        if self._acc is None:
            self._shape = direct.shape
            self._acc = np.zeros((len(m), direct.size), np.float32)
        if direct.shape != self._shape or global_.shape != self._shape:
            self._solver = None  # another shape: the stack fit decides what that means
            return
        d, g = np.asarray(direct, np.float32).reshape(1, -1), np.asarray(global_, np.float32).reshape(1, -1)

        def total(s0: int, s1: int, dst: np.ndarray) -> np.ndarray:
            return np.add(d[:, s0:s1], g[:, s0:s1], out=dst)  # FitInput.total's float32 sum

        _add_batch(self._acc, m[:, i:i + 1], total, d.shape[1], self._shape[-1], first=False, out=None)
        self._added.add(i)

    def model(self, inp: FitInput) -> Any:
        """The fitted model of ``inp`` (the N positions' stacks, in :meth:`add`'s order) as ``cbm.fit.fit``
        gives it for this kind, or None (a position not added, a non-finite sum, no shared basis)."""
        from cbm.linear import DEFAULT_MAX_VARIANCE, DEFAULT_RCOND, pixel_major, solve_basis

        acc = self._acc
        n = len(self.light_dirs)
        if self._solver is None or acc is None or self._added != set(range(n)) or inp.global_ is None or \
                tuple(inp.shape) != tuple(self._shape) or not all_finite(acc):
            return None
        m, level0 = self._solver
        h, w, c = self._shape
        k = len(m)
        coef = pixel_major(acc.reshape(k, h * w, c))
        level = np.full(h * w, level0, np.uint8)
        valid = inp.total_valid()  # what the image models see of separated input (FitInput.as_image)
        if valid is not None:
            todo = np.flatnonzero(~valid.reshape(n, h * w).all(axis=0))
            if todo.size:
                vals = np.asarray(inp.direct, np.float32).reshape(n, h * w, c)[:, todo]
                vals += np.asarray(inp.global_, np.float32).reshape(n, h * w, c)[:, todo]
                coef[todo], level[todo] = solve_basis(self.design, vals, valid.reshape(n, h * w)[:, todo],
                                                      self.fallbacks, DEFAULT_RCOND, 0.0, DEFAULT_MAX_VARIANCE)
        return self._build(coef.reshape(h, w, k, c), level.reshape(h, w))


def _accumulate(paths: list[Path], m: np.ndarray, table: np.ndarray, workers: int | None) -> np.ndarray:
    """(H, W, K, C) float32 ``m @ table[codes]`` over the images ``paths``, decoded ahead on threads. Errors as
    :func:`cbm.io.inputs.read_stack` gives them (the first bad file in order)."""
    from cbm.direct_base import available_cpus
    from cbm.io.images import _native_stderr_held, read_image_unheld
    from cbm.io.inputs import check_frame

    n, k = len(paths), len(m)
    n_workers = max(1, min(n, available_cpus() if workers is None else workers))
    warned: list[str] = []
    first, enc0 = read_image_unheld(paths[0])
    if first.dtype != np.uint8:  # (an sRGB image is 8-bit: cbm.io.images._spec_encoding)
        raise ValueError(f"{paths[0]}: {first.dtype} decoded as sRGB")
    h, w, c = first.shape
    batch = int(np.clip(BATCH_BYTES // max(1, first.size), *BATCH))
    codes = np.empty((min(batch, n), first.size), np.uint8)
    acc = np.empty((k, first.size), np.float32) if n > batch else None  # the sums before the last batch
    coef = np.empty((h, w, k, c), np.float32)
    lut = np.ascontiguousarray(table, np.float32).reshape(1, 256)
    with _native_stderr_held(), ThreadPoolExecutor(n_workers) as ex:
        pending: deque[Future[tuple[np.ndarray, str]]] = deque()
        ahead = batch + 2 * n_workers  # images decoded ahead of the accumulation, at most

        def submit(i: int) -> None:
            if i < n:
                pending.append(ex.submit(read_image_unheld, paths[i]))

        for i in range(1, ahead + 1):
            submit(i)
        try:
            for i in range(n):
                if i:
                    raw, enc = pending.popleft().result()
                    submit(i + ahead)
                else:
                    raw, enc = first, enc0
                warned += check_frame(paths[i], raw, enc, paths[0].name, first.shape, enc0)
                codes[i % batch] = raw.reshape(-1)
                if (i + 1) % batch == 0 or i == n - 1:
                    i0 = i - i % batch
                    batch_codes = codes[:i + 1 - i0]

                    def looked_up(s0: int, s1: int, dst: np.ndarray, bc: np.ndarray = batch_codes) -> np.ndarray:
                        return _lookup(bc[:, s0:s1], lut, dst)

                    _add_batch(acc, m[:, i0:i + 1], looked_up, first.size, c, first=i0 == 0,
                               out=coef.reshape(h * w, k, c) if i == n - 1 else None)
        finally:
            for f in pending:
                f.cancel()
    for msg in warned:
        logging.getLogger("cbm").warning("warning: %s", msg)
    return coef


def _lookup(codes: np.ndarray, lut: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``lut[0][codes]`` (B, n) into ``dst`` (B, n) float32: OpenCV's LUT (one call), or ``np.take``."""
    from cbm.data import opencv

    cv2 = opencv()
    if cv2 is None:
        return np.take(lut[0], codes, out=dst)
    cv2.LUT(codes, lut, dst=dst)
    return dst


def _add_batch(acc: np.ndarray | None, mb: np.ndarray, values: Any, v: int, c: int, first: bool,
               out: np.ndarray | None) -> None:
    """``acc (K, V) (+)= mb (K, B) @ values``, a band of :data:`BAND_PIXELS` pixels (of ``c`` values) at a time:
    ``values(s0, s1, dst)`` writes the batch's values ``s0:s1`` (B, s1 - s0) into ``dst`` and returns them.
    With ``out`` (P, K, C) (the last batch) the sums go there, pixel-major, instead."""
    from cbm.linear import pixel_major

    b, k = mb.shape[1], len(mb)
    band = BAND_PIXELS * c
    scratch = np.empty(b * min(v, band), np.float32)
    part = np.empty(k * min(v, band), np.float32)
    for s0 in range(0, v, band):
        s1 = min(v, s0 + band)
        vals = values(s0, s1, scratch[:b * (s1 - s0)].reshape(b, s1 - s0))
        if out is None:
            assert acc is not None
            if first:
                np.matmul(mb, vals, out=acc[:, s0:s1])
            else:
                acc[:, s0:s1] += mb @ vals
            continue
        sums = np.matmul(mb, vals, out=part[:k * (s1 - s0)].reshape(k, s1 - s0))
        if not first:
            assert acc is not None
            sums += acc[:, s0:s1]
        pixel_major(sums.reshape(k, -1, c), out[s0 // c:s1 // c])
