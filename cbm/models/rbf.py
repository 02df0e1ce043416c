"""Radial-basis interpolation of each pixel's light response (the RBF of Relight/OpenLIME, here uncompressed):

    f(l) = sum_i w_i exp(-|l - l_i|^2 / eps^2) + c0 + c1 u + c2 v

with the fit lights l_i as centres (chord distance between unit vectors) and a linear trend in (u, v) so
that lights far from every sample fall back to a plane, not to black (to the constant where the valid
lights of a masked pixel cannot pin a plane down without extrapolating: ``cbm.linear``'s guard). The
weights solve the augmented system ``[[K + lam I, P], [P^T, 0]] [w; c] = [f; 0]``, shared by all pixels
(one inverse for the image); pixels with masked samples get their own system, solved in batches, with the
masked centres pinned to w = 0 (their row and column replaced by the identity) so they drop out exactly.

The kernel width and smoothing are chosen once per image (``prepare``, before tiling) by leave-one-out
cross-validation over a grid, with Rippa's closed form ``e_i = a_i / (A^-1)_ii``, on a subsample of pixels:
no constant tuned to a scene. Stores (N + 3) C numbers per pixel: as many as the input, honestly counted.

Fit space (``space``, :mod:`cbm.fitspace`): sRGB inputs are interpolated in their stored encoded values by
default, as Relight does; ``space="linear"`` interpolates linear values. The leave-one-out choice of the
width is made in the same space.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.fitspace import fitted_values, resolve_saturated, resolve_space, to_linear
from cbm.linear import DEFAULT_MAX_VARIANCE, level_counts
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.models.basis_render import coef_t, render_basis

LEVELS = ("full", "constant_trend", "no_data")
EPS_FACTORS = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0)
LAMBDAS = (1e-6, 1e-3, 1e-2, 1e-1)
BATCH = 2048


def _trend(l: np.ndarray) -> np.ndarray:
    return np.stack([np.ones(len(l)), l[:, 0], l[:, 1]], axis=1)


def _kernel(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    d2 = np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 0.0)
    return np.exp(-d2 / (eps * eps))


def _system(l: np.ndarray, eps: float, lam: float) -> np.ndarray:
    n = len(l)
    p = _trend(l)
    a = np.zeros((n + 3, n + 3))
    a[:n, :n] = _kernel(l, l, eps) + lam * np.eye(n)
    a[:n, n:] = p
    a[n:, :n] = p.T
    return a


def nearest_spacing(l: np.ndarray) -> float:
    """Median distance from each light to its nearest neighbour (the natural kernel scale)."""
    d = np.sqrt(np.maximum(((l[:, None] - l[None]) ** 2).sum(-1), 0.0))
    np.fill_diagonal(d, np.inf)
    nn = d.min(axis=1)
    nn = nn[np.isfinite(nn)]
    return float(np.median(nn)) if nn.size and np.median(nn) > 1e-6 else 0.5


def _constant_trend(a: np.ndarray, n: int) -> None:
    """Pin the u, v trend weights of the system(s) ``a`` (..., N+3, N+3) to 0, keeping the constant."""
    a[..., n + 1:, :] = 0.0
    a[..., :, n + 1:] = 0.0
    a[..., n + 1, n + 1] = 1.0
    a[..., n + 2, n + 2] = 1.0


def _trend_ok(l: np.ndarray) -> bool:
    p = _trend(l)
    return len(l) >= 4 and np.linalg.matrix_rank(p, tol=1e-6) == 3


def prepare_rbf(inp: FitInput, *, eps: float | None = None, lam: float | None = None,
                sample_pixels: int = 1024, **opts: Any) -> dict[str, Any]:
    """Choose eps and lam by leave-one-out over a pixel subsample (unless both are given)."""
    l = np.asarray(inp.light_dirs, np.float64)
    h0 = nearest_spacing(l)
    if eps is not None and lam is not None:
        return {"eps": float(eps), "lam": float(lam), **opts}
    n = len(l)
    h, w, c = inp.shape
    step = max(1, int(np.sqrt(h * w / max(1, sample_pixels))))
    sp = resolve_space(opts.get("space"), inp.encoding)
    sub, f32 = fitted_values(inp.strided(step), sp, resolve_saturated(opts.get("saturated"), sp))
    f = f32.astype(np.float64).reshape(n, -1)
    if sub.valid is not None:  # LOO on fully valid pixels only (the closed form assumes the shared system)
        keep = sub.valid.reshape(n, -1).all(axis=0)
        keep = np.repeat(keep, c)
        f = f[:, keep] if keep.any() else f
    eps_grid = [float(eps)] if eps is not None else [k * h0 for k in EPS_FACTORS]
    lam_grid = [float(lam)] if lam is not None else list(LAMBDAS)
    trend = _trend_ok(l)
    grid = [(e, lm) for e in eps_grid for lm in lam_grid]
    systems = np.stack([_system(l, e, lm) for e, lm in grid])
    if not trend:
        _constant_trend(systems, n)
    ainv = np.linalg.inv(systems)  # (G, N+3, N+3); the kernel + lam I block is positive definite
    dg = np.einsum("gii->gi", ainv)[:, :n]
    # every grid point in one matrix product (many small ones are slow on a busy BLAS)
    coef = (np.ascontiguousarray(ainv[:, :n, :n]).reshape(-1, n) @ f).reshape(len(grid), n, -1)
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.sqrt(np.mean((coef / dg[:, :, None]) ** 2, axis=(1, 2)))
    err = np.where(np.isfinite(err), err, np.inf)
    g = int(np.argmin(err))
    best = (float(err[g]), grid[g][0], grid[g][1])
    return {"eps": best[1], "lam": best[2], "loo_rmse": best[0] if np.isfinite(best[0]) else -1.0, **opts}


@dataclass(frozen=True, eq=False)
class RbfModel:
    """centers: (N, 3); coef: (H, W, N + 3, C) = RBF weights then trend (1, u, v); level: (H, W);
    space: "linear" or "encoded" (see :mod:`cbm.fitspace`)."""

    centers: np.ndarray
    coef: np.ndarray
    level: np.ndarray
    eps: float
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    kind: str = "rbf"
    space: str = "linear"

    def weights(self, light_dirs: np.ndarray) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        return np.concatenate([_kernel(l, np.asarray(self.centers, np.float64), self.eps), _trend(l)], axis=1)

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        return apply_intensities(to_linear(self.render_values(light_dirs), self.space), intensities, combine)

    def render_values(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, 3) lights -> the interpolant's values (M, H, W, C) float32 in the fit ``space``: one matrix
        product over the coefficients laid out once (``cbm.models.basis_render``)."""
        return render_basis(self.weights(light_dirs).astype(np.float32), self._coef_t, self.coef.shape)

    @functools.cached_property
    def _coef_t(self) -> np.ndarray:  # the coefficients in render order, made on the first render
        return coef_t(self.coef)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"centers": self.centers, "coef": self.coef, "level": self.level}

    def meta(self) -> dict[str, Any]:
        return {
            "kind": "rbf",
            "params": {"eps": self.eps, "kernel": "gaussian", "trend": ["1", "u", "v"],
                       "levels": list(LEVELS), **self.params, "space": self.space},
            "diagnostics": dict(self.diagnostics),
            "components": ["image"],
            "n_coefficients": int(self.coef.shape[2] * self.coef.shape[3]),
            "shared_arrays": ["centers"],
        }


def fit_rbf(inp: FitInput, *, eps: float | None = None, lam: float | None = None, loo_rmse: float = -1.0,
            sample_pixels: int = 1024, max_variance: float | None = DEFAULT_MAX_VARIANCE,
            space: str | None = None, saturated: str | None = None) -> RbfModel:
    """RBF interpolation of ``inp.total()``; eps/lam chosen by leave-one-out when not given.

    space : "encoded", "linear" or None (default: "encoded" for sRGB inputs; see :mod:`cbm.fitspace`).
    saturated : "fit", "mask" or None (default: fit them in the encoded space, mask them in linear).
    """
    sp = resolve_space(space, inp.encoding)
    sat = resolve_saturated(saturated, sp)
    if eps is None or lam is None:
        chosen = prepare_rbf(inp, eps=eps, lam=lam, sample_pixels=sample_pixels, space=sp, saturated=sat)
        eps, lam, loo_rmse = chosen["eps"], chosen["lam"], chosen["loo_rmse"]
    assert eps is not None and lam is not None
    inp, img = fitted_values(inp, sp, sat)
    l = np.asarray(inp.light_dirs, np.float64)
    n, h, w, c = img.shape
    k = n + 3
    vals = img.reshape(n, h * w, c).astype(np.float64)
    if not np.isfinite(vals).all():
        vals = np.where(np.isfinite(vals), vals, 0.0)
    coef = np.zeros((h * w, k, c), np.float32)
    level = np.full(h * w, len(LEVELS) - 1, np.uint8)
    base = _system(l, eps, lam)
    valid = inp.valid_or_none()
    trend = _trend_ok(l)
    shared = np.ones(h * w, bool) if valid is None else valid.reshape(n, h * w).all(axis=0)
    if shared.any():  # pixels that see every light share one inverse
        a = base.copy()
        if not trend:
            _constant_trend(a, n)
        m = np.linalg.inv(a)[:, :n]  # (K, N); float64: a small smoothing makes the system ill-conditioned
        sel = np.flatnonzero(shared)
        vs = vals if sel.size == h * w else vals[:, sel]
        coef[sel] = (m @ vs.reshape(n, -1)).reshape(k, sel.size, c).transpose(1, 0, 2)
        level[sel] = 0 if trend else 1
    if valid is not None and not shared.all():
        vm = valid.reshape(n, h * w)
        todo = np.flatnonzero(~shared)
        pts = _trend(l)
        for s0 in range(0, todo.size, BATCH):
            sl = todo[s0:s0 + BATCH]
            v = vm[:, sl].T  # (P, N)
            cnt = v.sum(axis=1)
            gram = np.einsum("pn,nk,nl->pkl", v.astype(np.float64), pts, pts)
            ev = np.linalg.eigvalsh(gram)
            has_trend = trend & (cnt >= 4) & (ev[:, 0] > 1e-8 * np.maximum(ev[:, -1], 1e-300))
            if max_variance is not None and has_trend.any():
                # the plane must not extrapolate to the masked lights (see cbm.linear: prediction variance)
                gi = np.linalg.inv(gram[has_trend])
                var = np.einsum("nk,pkl,nl->pn", pts, gi, pts).max(axis=1)
                ht = np.flatnonzero(has_trend)
                has_trend[ht[var > max_variance]] = False
            vv = np.concatenate([v, np.ones((len(v), 3), bool)], axis=1)
            keep = vv[:, :, None] & vv[:, None, :]
            a = np.where(keep, base[None], 0.0)
            diag = np.einsum("pkk->pk", a)
            diag[:, :n][~v] = 1.0  # masked centres: identity row/column, w = 0
            off = ~has_trend
            sub = a[off]
            _constant_trend(sub, n)
            a[off] = sub
            a[cnt == 0] = np.eye(k)  # nothing observed: solved to zeros
            rhs = np.zeros((len(v), k, c))
            rhs[:, :n] = np.where(v[:, :, None], np.moveaxis(vals[:, sl], 0, 1), 0.0)
            sol = np.linalg.solve(a, rhs)
            lev = np.where(has_trend, 0, 1).astype(np.uint8)
            lev[cnt == 0] = 2
            sol[cnt == 0] = 0.0
            coef[sl] = sol.astype(np.float32)
            level[sl] = lev
    return RbfModel(l.astype(np.float32), coef.reshape(h, w, k, c), level.reshape(h, w), float(eps),
                    {"lam": float(lam), "loo_rmse": float(loo_rmse), "saturated": sat},
                    {"fallback_pixels": level_counts(level, LEVELS)}, space=sp)


def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> RbfModel:
    p = dict(meta.get("params", {}))
    eps = float(p.pop("eps"))
    for key in ("kernel", "trend", "levels"):
        p.pop(key, None)
    space = str(p.pop("space", "linear"))  # files before the option: linear
    return RbfModel(arrays["centers"], arrays["coef"], arrays["level"], eps, p, meta.get("diagnostics", {}),
                    space=space)


def _prepare(inp: FitInput, *, tile_pixels: int = 0, progress: Any = None, **opts: Any) -> dict[str, Any]:
    return prepare_rbf(inp, **opts)  # one width for the image, whatever the tiles


register("rbf", fit_rbf, _load, description="Gaussian radial-basis interpolation of the light response "
         "(+ linear trend), width by leave-one-out", prepare=_prepare)
