"""The smooth (unshadowed, non-specular) part of the direct component as a function of light direction.

Two bases, both fitted per pixel on *lit* samples only (weights from a shadow/visibility estimate), so that
cast shadows do not drag the base down:

- ``bilinear``: the paper's eq. 6, ``L = alpha lu + beta lv + gamma`` (3 coefficients). It has no ``lz`` term,
  so it cannot follow the cosine law across elevations (it over-predicts at grazing light and under-predicts
  near the zenith).
- ``lambert``: ``L = max(0, k . l)`` with ``k = albedo * normal`` (3 coefficients, the same count). This is the
  cosine law itself; the clamp at 0 gives attached shadows for free. ``lambert4`` adds ``lz^2`` to bend the
  elevation profile for rough / non-lambertian surfaces (4 coefficients).

Colour: the direct component has (nearly) constant chromaticity over light direction (paper Sec. 2.1.2), so
the base is a luminance model times a per-pixel RGB chroma (``rgb = chroma * lum``, 3 values per pixel).

Shapes: light directions ``(N, 3)``; per-pixel data flattened to ``(P, N)``; coefficients ``(P, F)``.
"""

from __future__ import annotations

import functools
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from threadpoolctl import ThreadpoolController

from cbm.colour import REC709, luminance
from cbm.data import all_finite

__all__ = [
    "LUMA",
    "BASES",
    "base_features",
    "luminance",
    "masked_median",
    "masked_median_mad",
    "finite",
    "percentile_high",
    "parallel_map",
    "fit_chroma",
    "weighted_lstsq",
    "joint_lstsq",
    "fit_base",
    "eval_base",
    "DirectBase",
]

LUMA = REC709  # Rec. 709 luma weights (cbm.colour): luminance of linear RGB

BASES = {"bilinear": 3, "lambert": 3, "lambert4": 4}

T = TypeVar("T")
R = TypeVar("R")


_pool_worker = threading.local()


def parallel_map(fn: Callable[[T], R], items: Sequence[T],
                 progress: Callable[[int, int], None] | None = None) -> list[R]:
    """``[fn(x) for x in items]``, on up to one thread per available CPU (numpy releases the GIL in its
    loops, so independent array work per item runs in parallel); in order, the same results.

    Called from inside another ``parallel_map`` item (tiles fitted in parallel, each with its own parallel
    steps) it runs serially: the CPUs are already busy, and nested pools would oversubscribe them.
    ``progress(done, total)`` is called as results arrive, in order.
    """
    workers = min(len(items), available_cpus())
    out: list[R] = []
    if workers <= 1 or getattr(_pool_worker, "active", False):
        for x in items:
            out.append(fn(x))
            if progress is not None:
                progress(len(out), len(items))
        return out

    def run(x: T) -> R:
        _pool_worker.active = True
        try:
            return fn(x)
        finally:
            _pool_worker.active = False

    # one BLAS thread per worker: each worker's matrix products would otherwise start a BLAS thread per
    # CPU of their own, and the oversubscribed CPUs cost more than the products gain (a CBM fit at 384 px
    # on 2 CPUs: 1.45 s -> 1.2 s)
    with _blas_controller().limit(limits=1, user_api="blas"), ThreadPoolExecutor(workers) as ex:
        for r in ex.map(run, items):
            out.append(r)
            if progress is not None:
                progress(len(out), len(items))
    return out


@functools.cache
def _blas_controller() -> ThreadpoolController:
    """The process's native thread pools (inspected once: the libraries loaded do not change)."""
    return ThreadpoolController()


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def percentile_high(x: np.ndarray, q: float) -> float:
    """``float(np.percentile(x, q))`` of finite values, faster for a high ``q`` on a large array: the
    values below a threshold sampled under the q-th percentile are replaced by -inf in a copy of the same
    length, which leaves the order statistics the percentile interpolates (and so the result) unchanged
    and is partitioned much faster. Falls back to the plain percentile when the threshold was too high."""
    flat = np.asarray(x).reshape(-1)
    n = flat.size
    if n < 100_000 or q < 50:
        return float(np.percentile(flat, q))
    sub = np.sort(flat[:: n // 10_000])
    tau = sub[int((q - 1.0) / 100.0 * (sub.size - 1))]
    top = flat[flat >= tau]
    if n - top.size > int(np.floor(q / 100.0 * (n - 1))) - 1:  # the order statistics may lie below tau
        return float(np.percentile(flat, q))
    z = np.full(n, -np.inf, dtype=flat.dtype)
    z[n - top.size :] = top
    return float(np.percentile(z, q, overwrite_input=True))


def finite(x: np.ndarray, nan: float = 0.0) -> np.ndarray:
    """``np.nan_to_num(x, nan=nan)``, but ``x`` itself (no copy) when it is all finite already, which one
    sum tells (:func:`cbm.data.all_finite`: an overflowing sum only costs the copy)."""
    x = np.asarray(x)
    if x.dtype.kind not in "fc" or all_finite(x):
        return x
    return np.nan_to_num(x, nan=nan)


def _sorted_median(xs: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Median of the first ``n`` entries of each row of ``xs`` (rows sorted ascending), 0 where n = 0."""
    lo = np.take_along_axis(xs, np.maximum((n - 1) // 2, 0)[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(xs, np.maximum(n // 2, 0)[..., None], axis=-1)[..., 0]
    med = 0.5 * (lo + hi)
    return np.where(n > 0, med, 0.0).astype(np.float32)


def _masked_sorted(x: np.ndarray, mask: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """``x`` with ``axis`` moved last (contiguous), masked-out entries +inf, each row sorted; and the counts."""
    xs = np.ascontiguousarray(np.where(np.moveaxis(mask, axis, -1), np.moveaxis(x, axis, -1), np.inf))
    xs.sort(axis=-1)
    return xs, mask.sum(axis=axis)


def masked_median(x: np.ndarray, mask: np.ndarray, axis: int = 0) -> np.ndarray:
    """Median of ``x`` over ``axis`` using only ``mask``-ed entries (0 where none); a sort, not nanmedian
    (which is an order of magnitude slower on short axes). The sort runs along a contiguous last axis."""
    return _sorted_median(*_masked_sorted(x, mask, axis))


def masked_median_mad(x: np.ndarray, mask: np.ndarray, axis: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``med = masked_median(x, mask, axis)`` and the median absolute deviation
    ``masked_median(|x - med|, mask, axis)`` (both float32, 0 where no entry), from one masked copy: the
    deviations of the sorted entries are sorted again (masked entries stay +inf, at the end)."""
    xs, n = _masked_sorted(x, mask, axis)
    med = _sorted_median(xs, n)
    xs -= med[..., None]
    np.abs(xs, out=xs)
    xs.sort(axis=-1)
    return med, _sorted_median(xs, n)


def base_features(kind: str, light_dirs: np.ndarray) -> np.ndarray:
    """Design matrix ``(N, F)`` of base ``kind`` for light directions ``(N, 3)``."""
    l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
    lu, lv, lz = l[:, 0], l[:, 1], l[:, 2]
    if kind == "bilinear":
        cols = [lu, lv, np.ones_like(lu)]
    elif kind == "lambert":
        cols = [lu, lv, lz]
    elif kind == "lambert4":
        cols = [lu, lv, lz, lz * lz]
    else:
        raise ValueError(f"unknown direct base {kind!r}; expected one of {sorted(BASES)}")
    return np.stack(cols, axis=1).astype(np.float32)


def weighted_lstsq(
    X: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: float = 1e-4
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel weighted least squares with a shared design matrix.

    ``X`` (N, F), ``y`` and ``w`` (P, N) -> coefficients (P, F) and the number of effective samples (P,).
    Batched normal equations (einsum + solve) because weights differ per pixel. A small ridge, relative to the
    trace of each pixel's normal matrix, keeps rank-deficient pixels (a single ring of lights, too few lit
    samples) finite: the minimum-norm-like answer instead of NaN.
    """
    F = X.shape[1]
    if w.dtype == np.bool_:
        # a mask (finite, 0 or 1): the sums of the normal equations in float32 (at most N terms of unit
        # size: 1e-7 relative), the solve in float64 -- half the memory traffic of the general path
        count = w.sum(axis=1)
        X32 = np.asarray(X, np.float32)
        wf = w.astype(np.float32)
        A = (wf @ np.einsum("nf,ng->nfg", X32, X32).reshape(len(X32), F * F)).astype(np.float64).reshape(-1, F, F)
        b = (np.multiply(wf, finite(np.asarray(y, np.float32)), out=wf) @ X32).astype(np.float64)
    else:
        X = X.astype(np.float64)
        w = finite(w.astype(np.float64))
        np.clip(w, 0.0, None, out=w)
        count = (w > 0).sum(axis=1)
        y = finite(y.astype(np.float64))
        # per-pixel normal matrices as one BLAS product: weights (P, N) @ outer products (N, F*F)
        A = (w @ np.einsum("nf,ng->nfg", X, X).reshape(len(X), F * F)).reshape(-1, F, F)
        b = np.multiply(w, y, out=y) @ X
    tr = np.trace(A, axis1=1, axis2=2) / F
    A += (ridge * tr + 1e-12)[:, None, None] * np.eye(F)
    if F == 3:  # the common case (lambertian base): the symmetric 3x3 systems in closed form
        coef = _solve_sym3(A, b)
    else:  # independent small systems: solved in blocks on parallel threads
        blocks = [slice(p0, p0 + 32768) for p0 in range(0, len(A), 32768)]
        coef = np.concatenate(parallel_map(lambda s: np.linalg.solve(A[s], b[s, :, None])[..., 0], blocks)
                              or [np.zeros((0, F))])
    return coef.astype(np.float32), count


def _solve_sym3(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve symmetric positive-definite (P, 3, 3) systems ``A x = b`` (P, 3) by the adjugate (Cramer's rule):
    exact algebra, ~6x faster than a batched LAPACK call on systems this small; the ridge keeps them well
    away from singular."""
    a00, a01, a02 = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    a11, a12, a22 = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    c00 = a11 * a22 - a12 * a12
    c01 = a02 * a12 - a01 * a22
    c02 = a01 * a12 - a02 * a11
    c11 = a00 * a22 - a02 * a02
    c12 = a01 * a02 - a00 * a12
    c22 = a00 * a11 - a01 * a01
    det = a00 * c00 + a01 * c01 + a02 * c02
    inv = 1.0 / np.where(det > 0, det, 1.0)
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    x = np.stack([c00 * b0 + c01 * b1 + c02 * b2, c01 * b0 + c11 * b1 + c12 * b2, c02 * b0 + c12 * b1 + c22 * b2], 1)
    x *= np.where(det > 0, inv, 0.0)[:, None]
    return x


JOINT_BLOCK = 8192  # pixels per block of joint_lstsq: its float64 copies are (N, 8192, F), not (N, P, F)


def joint_lstsq(X: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: np.ndarray) -> np.ndarray:
    """Per-pixel weighted least squares with a *per-pixel* design: ``X`` (N, P, F), ``y`` and ``w`` (N, P)
    -> (P, F). ``ridge`` (F,) is relative to the trace of each pixel's normal matrix / F, so a term the data
    cannot tell apart from another is resolved toward the one with the smaller ridge (batched normal
    equations, einsum + solve). Solved in blocks of ``JOINT_BLOCK`` pixels: the float64 copies of a block's
    design, not of the whole band's, are held (every step is per pixel, so the result is the same)."""
    N, P, F = X.shape
    out = np.empty((P, F), np.float32)
    for p0 in range(0, P, JOINT_BLOCK):
        s = slice(p0, min(P, p0 + JOINT_BLOCK))
        Xs, ws, ys = (finite(np.array(a[:, s], np.float64)) for a in (X, w, y))
        np.clip(ws, 0.0, None, out=ws)
        # the normal equations as batched products per pixel, (F, N) x (N, F): 2x the three-operand einsums
        xt = np.ascontiguousarray(Xs.transpose(1, 0, 2))  # (P, N, F)
        wxt = (xt * ws.T[:, :, None]).transpose(0, 2, 1)
        A = np.matmul(wxt, xt)
        b = np.matmul(wxt, ys.T[:, :, None])[..., 0]
        tr = np.trace(A, axis1=1, axis2=2) / F
        A += (tr[:, None, None] + 1e-12) * np.diag(np.asarray(ridge, dtype=np.float64))[None] + 1e-12 * np.eye(F)
        out[s] = np.linalg.solve(A, b[..., None])[..., 0]
    return out


def fit_chroma(rgb: np.ndarray, lum: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per-pixel chroma ``(P, C)`` with ``rgb ~ chroma * lum`` over weighted samples.

    ``rgb`` (P, N, C), ``lum`` and ``w`` (P, N). Pixels without weight get neutral chroma (luminance of 1).
    """
    num = np.einsum("pn,pn,pnc->pc", w, lum, rgb)
    den = np.einsum("pn,pn,pn->p", w, lum, lum)
    C = rgb.shape[-1]
    neutral = np.ones(C, dtype=np.float32)
    ok = den > 1e-12
    out = np.where(ok[:, None], num / np.where(ok, den, 1.0)[:, None], neutral)
    return np.clip(out, 0.0, 50.0).astype(np.float32)


def eval_base(kind: str, coef: np.ndarray, light_dirs: np.ndarray) -> np.ndarray:
    """Base luminance ``(P, M)`` for coefficients ``(P, F)`` at lights ``(M, 3)``; clamped at 0."""
    X = base_features(kind, light_dirs)
    out = coef @ X.T
    front = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)[:, 2] > 0
    if kind.startswith("lambert") and not front.all():
        # beyond the terminator the light is behind the facet: attached shadow
        out = np.where(front[None, :], out, 0.0)
    return np.clip(out, 0.0, None, out=out).astype(np.float32, copy=False)


def fit_base(kind: str, lum: np.ndarray, light_dirs: np.ndarray, lit_weight: np.ndarray) -> np.ndarray:
    """Fit base ``kind`` to luminance ``(P, N)`` using lit weights ``(P, N)`` in [0, 1] (or a bool mask);
    returns (P, F)."""
    X = base_features(kind, light_dirs)
    w = lit_weight
    if kind.startswith("lambert"):
        # a lit sample whose light is behind the facet carries no information on k
        w = (w & (lum > 0)) if w.dtype == np.bool_ else w * (lum > 0)
    coef, _ = weighted_lstsq(X, lum, w)
    return coef


@dataclass(frozen=True)
class DirectBase:
    """Fitted smooth direct base: luminance coefficients ``(H, W, F)`` and chroma ``(H, W, C)``."""

    kind: str
    coef: np.ndarray
    chroma: np.ndarray

    def luminance(self, light_dirs: np.ndarray) -> np.ndarray:
        """Base luminance ``(M, H, W)``."""
        H, W, F = self.coef.shape
        out = eval_base(self.kind, self.coef.reshape(-1, F), light_dirs)
        return np.moveaxis(out.reshape(H, W, -1), -1, 0)

    @property
    def n_coefficients(self) -> int:
        return BASES[self.kind] + self.chroma.shape[-1]
