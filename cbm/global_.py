"""Models of the global component (interreflection, subsurface, volumetric) over light direction.

Paper Sec. 2.2, per pixel, in ``y = [lu^2, lv^2, lu lv, lu, lv, 1]``:

- ``gaussian`` (eq. 8): ``L = K exp(-(a lu^2 + b lv^2 + c lu lv + d lu + e lv + f))``. ``K`` and ``f`` are one
  degree of freedom, so 6 coefficients: we store ``c = [-a, -b, -c, -d, -e, ln K - f]`` and ``L = exp(y . c)``.
  Fitted in the log domain by weighted least squares with weights ``L^2`` (the log fit's error, mapped back to
  the linear domain) on samples above a floor, so zeros and negative values from separation noise carry no
  weight instead of producing ``log(0)``; two reweighting passes use the model's own predictions (Guo 2011).
  Renders are capped at twice the largest observed value, because an upward-curving fit extrapolates
  without bound at unseen light directions.
- ``biquadratic`` (eq. 9, 6 coefficients) and ``paraboloid`` (eq. 10, 5, no ``lu lv``): one shared
  pseudo-inverse for all pixels; renders clamped at 0.

Colour (``color``): ``rgb`` fits each channel separately (3 x F coefficients), so the chromaticity can change
with light direction, as the paper observes for interreflections; ``lrgb`` fits luminance and one constant
chroma per pixel (F + 3).

Per-pixel, per-channel fallbacks (``reason`` codes): 0 ok; 1 Gaussian with fewer than 6 samples above the floor ->
biquadratic; 2 no positive sample -> zero. Fewer lights than coefficients, or a single ring of lights, makes the
design rank-deficient: the minimum-norm (pseudo-inverse / ridge) fit is used and ``rank_deficient`` is set.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cbm.direct_base import finite, fit_chroma, luminance, weighted_lstsq
from cbm.shadows import biquadratic_features

__all__ = ["GLOBAL_MODELS", "global_features", "GlobalModel", "fit_global"]

GLOBAL_MODELS = {"gaussian": 6, "biquadratic": 6, "paraboloid": 5, "linear": 3, "cosine": 6}


def global_features(kind: str, light_dirs: np.ndarray) -> np.ndarray:
    """Design ``(N, F)`` of global model ``kind``.

    ``linear`` = ``[lu, lv, lz]`` and ``cosine`` = ``[lu, lv, lz, lu^2 - lv^2, lu lv, lz^2]`` are ours: global
    light is a linear functional of the irradiance that entered the surface, ``sum_q K(p, q) E0 rho_q
    (n_q . l)``, which is *linear in l* wherever the neighbourhood is lit; the paper's three models live in
    ``(lu, lv)`` only and cannot follow that cosine fall-off over elevation. The quadratic terms of
    ``cosine`` absorb the attenuation by cast shadows at low elevation.
    """
    Y = biquadratic_features(light_dirs)
    if kind in ("gaussian", "biquadratic"):
        return Y
    if kind == "paraboloid":
        return Y[:, [0, 1, 3, 4, 5]]
    l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
    lu, lv, lz = l[:, 0], l[:, 1], l[:, 2]
    if kind == "linear":
        return np.stack([lu, lv, lz], axis=1)
    if kind == "cosine":
        return np.stack([lu, lv, lz, lu * lu - lv * lv, lu * lv, lz * lz], axis=1)
    raise ValueError(f"unknown global model {kind!r}; expected one of {sorted(GLOBAL_MODELS)}")


@dataclass(frozen=True)
class GlobalModel:
    """``coef`` (H, W, K, F) for K fitted channels (3 for rgb, 1 for lrgb); ``chroma`` (H, W, C) or None;
    ``reason`` (H, W, K) uint8 per fitted channel."""

    kind: str
    coef: np.ndarray
    chroma: np.ndarray | None
    cap: float
    reason: np.ndarray
    rank_deficient: bool = False

    def render(self, light_dirs: np.ndarray) -> np.ndarray:
        """Global component (M, H, W, C) at lights (M, 3)."""
        X = global_features(self.kind, light_dirs)
        H, W, K, F = self.coef.shape  # one BLAS product, (M, F) x (F, H W K): einsum's loop was ~8x slower
        z = (X @ np.asarray(self.coef).reshape(H * W * K, F).T).reshape(len(X), H, W, K)
        # (H, W) reason codes (one for all channels, older files) broadcast like (H, W, 1)
        reason = self.reason if self.reason.ndim == 3 else self.reason[..., None]
        if self.kind == "gaussian":
            out = np.exp(np.minimum(z, np.log(max(self.cap, 1e-12))))
            # fallback pixels (biquadratic coefficients) are stored with reason 1 and evaluated linearly
            lin = (reason == 1)[None]
            out = np.where(lin, np.clip(z, 0.0, self.cap), out)
        else:
            out = np.clip(z, 0.0, self.cap)
        out = np.where((reason == 2)[None], 0.0, out)
        if self.chroma is not None:
            out = out * self.chroma[None]
        return out.astype(np.float32)

    @property
    def n_coefficients(self) -> int:
        k, f = self.coef.shape[2:]
        return k * f + (0 if self.chroma is None else self.chroma.shape[-1])


def _fit_gaussian_channel(vals: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """vals (P, N) -> log-domain coefficients (P, F) and reason (P,)."""
    P, N = vals.shape
    F = X.shape[1]
    vmax = vals.max(axis=1, initial=0.0)
    floor = np.maximum(1e-3 * vmax, 1e-7)[:, None]
    pos = vals > floor
    npos = pos.sum(axis=1)
    logv = np.log(np.where(pos, vals, 1.0))
    w = np.where(pos, vals * vals, 0.0)
    coef, _ = weighted_lstsq(X, logv, w, ridge=1e-6)
    for _ in range(2):  # reweight with the model's prediction: robust to single noisy samples
        pred = np.exp(np.clip(coef @ X.T, -50.0, np.log(np.maximum(4 * vmax, 1e-12))[:, None]))
        w = np.where(pos, pred * pred, 0.0)
        coef, _ = weighted_lstsq(X, logv, w, ridge=1e-6)
    reason = np.zeros(P, dtype=np.uint8)
    bad = (npos < F) | ~np.isfinite(coef).all(axis=1)
    if bad.any():
        lin = vals[bad] @ np.linalg.pinv(X.astype(np.float64), rcond=1e-6).T
        coef[bad] = lin.astype(np.float32)
        reason[bad] = 1
    reason[npos == 0] = 2
    coef[npos == 0] = 0.0
    return coef, reason


def fit_global(
    kind: str,
    global_: np.ndarray,
    light_dirs: np.ndarray,
    valid: np.ndarray | None = None,
    color: str = "rgb",
    tile: int = 65536,
    cap: float | None = None,
) -> GlobalModel:
    """Fit global model ``kind`` to ``global_`` (N, H, W, C) at ``light_dirs`` (N, 3).

    ``valid`` bool (N, H, W) marks usable samples (unsaturated, unmasked); invalid samples get zero weight
    (per-pixel weighted least squares; the shared pseudo-inverse is used only when every sample is valid).
    ``cap`` bounds renders (default twice the largest fitted value; a tile of a tiled fit gets the image's).
    """
    g = finite(np.asarray(global_, dtype=np.float32))
    N, H, W, C = g.shape
    if color not in ("rgb", "lrgb"):
        raise ValueError(f"color must be 'rgb' or 'lrgb', got {color!r}")
    X = global_features(kind, light_dirs)
    F = X.shape[1]
    # fewer lights than coefficients (or a rank-deficient light set, e.g. one ring): pinv/ridge give the
    # minimum-norm fit, finite; recorded in the model
    rank_deficient = bool(np.linalg.matrix_rank(X.astype(np.float64), tol=1e-6) < F)
    chan = g if color == "rgb" else luminance(g)[..., None]
    K = chan.shape[-1]
    reason = np.zeros((H * W, K), dtype=np.uint8)
    vals = np.moveaxis(chan.reshape(N, H * W, K), 0, 1)  # (P, N, K)
    v = None if valid is None else np.asarray(valid, dtype=bool).reshape(N, -1).T
    coef = np.zeros((H * W, K, F), dtype=np.float32)
    pinv = np.linalg.pinv(X.astype(np.float64), rcond=1e-6)
    for s0 in range(0, H * W, tile):
        sl = slice(s0, min(H * W, s0 + tile))
        for k in range(K):
            y = vals[sl, :, k]
            if v is not None:
                y = np.where(v[sl], y, 0.0)
            if kind == "gaussian":
                c, r = _fit_gaussian_channel(y, X)
                reason[sl, k] = r
            elif v is None:
                c = (y @ pinv.T).astype(np.float32)  # every pixel sees every light: one pseudo-inverse
            else:
                # masked samples (saturated, unseparable) differ per pixel: batched normal equations; an
                # imputed value would bend the fit exactly where it must extrapolate
                c, _ = weighted_lstsq(X, y, v[sl].astype(np.float32), ridge=1e-6)
            if kind != "gaussian":
                # no positive sample: zero global (e.g. a surface without interreflection), recorded
                none = (y <= 0).all(axis=1) if v is None else ((y <= 0) | ~v[sl]).all(axis=1)
                reason[sl, k] = np.where(none, 2, 0)
                c[none] = 0.0
            coef[sl, k] = c
    chroma = None
    if color == "lrgb":
        lum = luminance(g)
        rgb = np.moveaxis(g.reshape(N, -1, C), 0, 1)
        w = np.ones((H * W, N), dtype=np.float32) if v is None else v.astype(np.float32)
        chroma = fit_chroma(rgb, lum.reshape(N, -1).T, w).reshape(H, W, C)
    if cap is None:
        cap = float(2.0 * max(float(chan.max(initial=0.0)), 1e-6))
    return GlobalModel(
        kind=kind,
        coef=coef.reshape(H, W, K, F),
        chroma=chroma,
        cap=cap,
        reason=reason.reshape(H, W, K),
        rank_deficient=rank_deficient,
    )
