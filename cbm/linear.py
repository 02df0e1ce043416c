"""Per-pixel linear least squares in a basis of light-direction functions, with fallbacks.

Every linear per-pixel model (PTM, HSH, the paper's bilinear direct term, its biquadratic and
paraboloid global models, the biquadratic shadow classifier) solves, for each pixel p,
``values[:, p] ~ design @ coef[p]``. When every pixel sees every light, all pixels share the design
matrix, so one pseudo-inverse fits the whole image in a single matrix product. When samples are masked
per pixel, weighted normal equations are built and solved in a batch (``einsum`` + ``np.linalg.solve``),
never in a Python loop over pixels.

Degenerate designs (all lights at one elevation, fewer lights than terms, a pixel with few valid samples) are
detected by the condition number of the column-scaled design, and masked pixels whose valid lights would
leave other capture lights to wild extrapolation by the prediction variance there; both are handled by
falling back, level by level, to
a smaller basis given as a matrix ``T`` (K, K_j): the reduced design is ``design @ T`` and its coefficients
map back to the full layout as ``T @ c``, so rendering never changes. A pixel without any valid sample gets
zeros and the level ``len(fallbacks) + 1``. The level is returned per pixel: a mask plus a reason code.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

DEFAULT_RCOND = 1e-3  # reciprocal condition (column-scaled) below which a basis is not identifiable
DEFAULT_MAX_VARIANCE = 1.0  # prediction variance at any capture light, in units of one sample's noise


def _scaled_rcond(b: np.ndarray) -> float:
    """Reciprocal condition number of the design after scaling its columns to unit norm."""
    norms = np.linalg.norm(b, axis=0)
    if b.shape[0] < b.shape[1] or np.any(norms < 1e-12):
        return 0.0
    s = np.linalg.svd(b / norms, compute_uv=False)
    return float(s[-1] / s[0])


def solve_basis(design: np.ndarray, values: np.ndarray, valid: np.ndarray | None = None,
                fallbacks: Sequence[np.ndarray] = (), rcond: float = DEFAULT_RCOND,
                ridge: float = 0.0, max_variance: float | None = DEFAULT_MAX_VARIANCE
                ) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares coefficients of every pixel, falling back to smaller bases where unidentifiable.

    Parameters
    ----------
    design : (N, K)
        Basis functions evaluated at the N fit lights.
    values : (N, P, C)
        Observations (P pixels, C channels).
    valid : (N, P) bool or None
        False = sample missing; None = all valid.
    fallbacks : sequence of (K, K_j) arrays
        Reduced bases tried in order when the full one is not identifiable.
    rcond : float
        Minimum reciprocal condition number of the column-scaled design.
    ridge : float
        Optional Tikhonov weight, relative to the mean diagonal of the normal matrix.
    max_variance : float or None
        For pixels with masked samples: the largest prediction variance allowed at any of the N lights, in
        units of one sample's noise variance (``b_i^T (B^T W B)^-1 b_i``). A pixel whose valid lights
        leave part of the light set to extrapolation (e.g. only high lights valid) falls back to a basis
        that predicts the whole set no worse than one raw sample would. None disables the check.

    Returns
    -------
    coef : (P, K, C) float32
    level : (P,) uint8, 0 = full basis, j = ``fallbacks[j-1]``, len(fallbacks)+1 = no valid sample (zeros).
    """
    y = np.asarray(design, np.float64)
    n, k = y.shape
    vals = np.asarray(values, np.float32)
    if vals.ndim != 3 or vals.shape[0] != n:
        raise ValueError(f"values: expected ({n}, P, C), got {vals.shape}")
    _, p, c = vals.shape
    levels = [np.eye(k)] + [np.asarray(t, np.float64) for t in fallbacks]
    coef = np.zeros((p, k, c), np.float32)
    level = np.full(p, len(levels), np.uint8)
    if p == 0:
        return coef, level
    if not np.isfinite(vals).all():
        vals = np.where(np.isfinite(vals), vals, 0.0).astype(np.float32)

    if valid is None:
        todo = np.zeros(p, bool)
        shared = np.ones(p, bool)
    else:
        vmask = np.asarray(valid, bool)
        shared = np.asarray(vmask.all(axis=0))
        todo = ~shared
    if shared.any():
        got = shared_solver(y, levels[1:], rcond, ridge)
        if got is not None:
            m, j = got
            sel = np.flatnonzero(shared)
            if sel.size == p:
                _apply(m, vals, out=coef)
            else:
                coef[sel] = _apply(m, vals[:, sel])
            level[sel] = j
        else:  # no level identifiable with all samples: per-pixel path (it ends at the zero level)
            todo |= shared
    if todo.any():
        w_all = np.ones((n, p), bool) if valid is None else np.asarray(valid, bool)
        _solve_weighted(y, vals, w_all, levels, rcond, ridge, max_variance, np.flatnonzero(todo), coef, level)
    return coef, level


def shared_solver(design: np.ndarray, fallbacks: Sequence[np.ndarray] = (), rcond: float = DEFAULT_RCOND,
                  ridge: float = 0.0) -> tuple[np.ndarray, int] | None:
    """What :func:`solve_basis` applies to every pixel whose samples are all valid: ``(m, j)`` with ``m`` (K, N)
    float32 such that the coefficients are ``m @ values`` (N, ...), at the first level ``j`` (0: the full
    basis, j: ``fallbacks[j - 1]``) identifiable from the N lights; None when none is."""
    y = np.asarray(design, np.float64)
    for j, t in enumerate([np.eye(y.shape[1])] + [np.asarray(f, np.float64) for f in fallbacks]):
        b = y @ t
        if _scaled_rcond(b) < rcond:
            continue
        if ridge > 0:
            a = b.T @ b
            a += ridge * np.trace(a) / a.shape[0] * np.eye(a.shape[0])
            pinv = np.linalg.solve(a, b.T)
        else:
            pinv = np.linalg.pinv(b)
        return (t @ pinv).astype(np.float32), j  # (K, N): full-layout coefficients from the data at once
    return None


def _apply(m: np.ndarray, vals: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(K, N) @ (N, P, C) -> (P, K, C) as one BLAS matrix product (einsum's path is several times slower),
    written into ``out`` when given. The (K, P, C) -> (P, K, C) transposition is copied a pixel's C values
    at a time (one item of C floats): ~2x numpy's value-by-value transposed copy, the same values."""
    n, p, c = vals.shape
    k = m.shape[0]
    prod = (m @ vals.reshape(n, p * c)).reshape(k, p, c)
    return pixel_major(prod, out)


def pixel_major(prod: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """(K, P, C) -> (P, K, C), into ``out`` when given, copied a pixel's C values at a time (one item of C
    floats): ~2x numpy's value-by-value transposed copy, the same values."""
    k, p, c = prod.shape
    res = np.empty((p, k, c), prod.dtype) if out is None else out
    if res.dtype != prod.dtype or not (res.flags.c_contiguous and prod.flags.c_contiguous):
        res[...] = prod.transpose(1, 0, 2)
        return res
    item = np.dtype((np.void, c * prod.itemsize))
    np.copyto(res.view(item).reshape(p, k).T, prod.view(item).reshape(k, p))
    return res


def _solve_weighted(y: np.ndarray, vals: np.ndarray, w_all: np.ndarray, levels: list[np.ndarray],
                    rcond: float, ridge: float, max_variance: float | None, idx: np.ndarray, coef: np.ndarray,
                    level: np.ndarray) -> None:
    """Batched normal equations for the pixels ``idx``, trying each level on the pixels still unsolved."""
    for j, t in enumerate(levels):
        if idx.size == 0:
            return
        b = y @ t  # (N, Kj)
        kj = b.shape[1]
        w = w_all[:, idx].astype(np.float64)  # (N, P')
        a = np.einsum("nk,np,nl->pkl", b, w, b, optimize=True)
        d = np.einsum("pkk->pk", a)
        ok = (w.sum(axis=0) >= kj) & np.all(d > 1e-12, axis=1)
        if ok.any():
            ds = np.sqrt(np.where(d > 1e-12, d, 1.0))
            a_s = a / (ds[:, :, None] * ds[:, None, :])
            ev = np.linalg.eigvalsh(a_s[ok])
            # eigenvalues of the normal matrix are squared singular values of the design
            good = ev[:, 0] > (rcond**2) * np.maximum(ev[:, -1], 1e-300)
            ok_idx = np.flatnonzero(ok)
            ok[ok_idx[~good]] = False
        if not ok.any():
            continue
        a_ok = a[ok]
        if ridge > 0:
            a_ok = a_ok + ridge * (np.trace(a_ok, axis1=1, axis2=2) / kj)[:, None, None] * np.eye(kj)
        a_inv = np.linalg.inv(a_ok)
        if max_variance is not None:
            # prediction variance at every light of the capture, in units of one sample's noise variance:
            # <= 1 at observed lights by construction; far above 1 where masked lights are extrapolated to
            var = np.einsum("nk,pkl,nl->pn", b, a_inv, b, optimize=True).max(axis=1)
            fine = var <= max_variance
            ok_idx = np.flatnonzero(ok)
            ok[ok_idx[~fine]] = False
            a_inv = a_inv[fine]
            if not ok.any():
                continue
        sel = idx[ok]
        rhs = np.einsum("nk,np,npc->pkc", b, w[:, ok], vals[:, sel].astype(np.float64), optimize=True)
        cj = np.einsum("pkl,plc->pkc", a_inv, rhs)  # (P'', Kj, C)
        coef[sel] = np.einsum("kj,pjc->pkc", t, cj).astype(np.float32)
        level[sel] = j
        idx = idx[~ok]


def level_counts(level: np.ndarray, labels: Sequence[str]) -> dict[str, int]:
    """{label: pixel count} for a level map; labels[j] names level j, the last one is 'no_data'."""
    counts = np.bincount(np.asarray(level).ravel(), minlength=len(labels))
    return {lab: int(counts[i]) for i, lab in enumerate(labels) if counts[i]}
