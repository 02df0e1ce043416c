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
    design, fallbacks, build = _basis(kind, l)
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


def _basis(kind: str, l: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], Any]:
    """The design (N, K), fallbacks and model builder of a baseline with its default options."""
    from cbm.linear import DEFAULT_MAX_VARIANCE, DEFAULT_RCOND

    opts: dict[str, Any] = {"rcond": DEFAULT_RCOND, "ridge": 0.0, "max_variance": DEFAULT_MAX_VARIANCE,
                            "saturated": "fit", "space": "encoded"}
    if kind == "ptm":
        from cbm.models.ptm import ptm_basis, ptm_fallbacks, rgb_ptm

        return ptm_basis(l), ptm_fallbacks(), lambda coef, level: rgb_ptm(coef, level, **opts)
    from cbm.models.hsh import THETA_MARGIN, hsh_basis, hsh_fallbacks, hsh_model

    order = int(kind[-1])
    return (hsh_basis(l, order, THETA_MARGIN), hsh_fallbacks(order)[0],
            lambda coef, level: hsh_model(coef, level, order, theta_margin=THETA_MARGIN, **opts))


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
                    _add_batch(acc, m[:, i0:i + 1], codes[:i + 1 - i0], table, c, first=i0 == 0,
                               out=coef.reshape(h * w, k, c) if i == n - 1 else None)
        finally:
            for f in pending:
                f.cancel()
    for msg in warned:
        logging.getLogger("cbm").warning("warning: %s", msg)
    return coef


def _add_batch(acc: np.ndarray | None, mb: np.ndarray, codes: np.ndarray, table: np.ndarray, c: int, first: bool,
               out: np.ndarray | None) -> None:
    """``acc (K, V) (+)= mb (K, B) @ table[codes (B, V)]``, a band of :data:`BAND_PIXELS` pixels (of ``c``
    values) at a time; with ``out`` (P, K, C) (the last batch) the sums go there, pixel-major, instead."""
    from cbm.data import opencv
    from cbm.linear import pixel_major

    cv2 = opencv()
    b, v = codes.shape
    k = len(mb)
    lut = np.ascontiguousarray(table, np.float32).reshape(1, 256)
    band = BAND_PIXELS * c
    scratch = np.empty(b * min(v, band), np.float32)
    part = np.empty(k * min(v, band), np.float32)
    for s0 in range(0, v, band):
        s1 = min(v, s0 + band)
        vals = scratch[:b * (s1 - s0)].reshape(b, s1 - s0)
        if cv2 is not None:
            cv2.LUT(codes[:, s0:s1], lut, dst=vals)
        else:
            np.take(lut[0], codes[:, s0:s1], out=vals)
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
