"""Specular highlights of the direct component (paper Sec. 2.1.3, eq. 7).

``S(l) = eta exp(-((lu - mu_x)^2 + (lv - mu_y)^2) / delta)`` per pixel, optionally times a tint (RGB).

The lobe is fitted to the *residual* of the direct luminance after the shadowed smooth base, on lit samples:

1. **Detection**, only where the data show a highlight: the largest residual must exceed ``k`` robust noise
   levels (1.4826 x the median absolute residual of that pixel, floored by the image's median noise) -- a
   smooth misfit of the base spreads over many samples and raises the MAD, a highlight is concentrated in a
   few.
2. **Peak direction** ``mu``: candidates are the residual-weighted centroid of the significant samples, the
   peak of eq. 7 fitted in the log domain (where at least 4 samples show the highlight and it curves down),
   and (when a surface normal is known from a lambertian base) the mirror direction ``2 (n . v) n - v``
   with ``v = (0, 0, 1)``; the best-fitting one per pixel is kept.
3. **Fall-off** ``delta``: a highlight is usually seen in only 1-3 of ~30 images, which pins ``eta`` but not
   ``delta`` (any narrow lobe fits one sample). Roughness is a material property and spatially coherent, so
   ``delta`` is chosen from a log grid by the fitting error *summed over a spatial neighbourhood* of
   detected pixels; the samples without highlight bound it from above.
4. **Magnitude** ``eta``: closed-form least squares given ``mu`` and ``delta``, over all lit samples, at most
   ``peak_cap`` x the pixel's own largest highlight or the largest one detected in the same neighbourhood,
   whichever is higher: a lobe centred between lights must not extrapolate without bound, and a neighbour
   whose mirror direction met a light shows how high the material's highlights go.

4 coefficients per pixel (``mu_x, mu_y, eta, delta``), +3 with tint.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from cbm.direct_base import finite, masked_median_mad, parallel_map, percentile_high, weighted_lstsq

__all__ = ["SpecularLobe", "fit_specular", "mirror_direction"]

_DELTAS = np.geomspace(2e-3, 0.5, 12).astype(np.float32)


@dataclass(frozen=True)
class SpecularLobe:
    """``mu`` (H, W, 2), ``eta`` (H, W) (0 where absent), ``delta`` (H, W), ``tint`` (H, W, C) or None."""

    mu: np.ndarray
    eta: np.ndarray
    delta: np.ndarray
    tint: np.ndarray | None
    present: np.ndarray
    shape: str = "gaussian"
    space: str = "light"

    def luminance(self, light_dirs: np.ndarray) -> np.ndarray:
        """Highlight luminance (M, H, W)."""
        l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
        q = _coords(l[:, :2], self.space)
        m = _coords(self.mu.reshape(-1, 2), self.space).reshape(self.mu.shape)
        du = q[:, 0][:, None, None] - m[None, ..., 0]
        dv = q[:, 1][:, None, None] - m[None, ..., 1]
        s = self.eta[None] * _falloff(du * du + dv * dv, np.maximum(self.delta[None], 1e-6), self.shape)
        front = l[:, 2] > 0
        return (s if front.all() else np.where(front[:, None, None], s, 0.0)).astype(np.float32, copy=False)

    def render(self, light_dirs: np.ndarray, channels: int) -> np.ndarray:
        """Highlight (M, H, W, C): white (the light's colour) unless a tint was fitted."""
        s = self.luminance(light_dirs)[..., None]
        if self.tint is None:
            return np.repeat(s, channels, axis=-1)
        return (s * self.tint[None]).astype(np.float32)

    @property
    def n_coefficients(self) -> int:
        return 4 + (0 if self.tint is None else self.tint.shape[-1])


def mirror_direction(normals: np.ndarray) -> np.ndarray:
    """Light direction ``(..., 3)`` whose mirror reflection reaches the camera ``v = (0, 0, 1)``."""
    n = np.asarray(normals, dtype=np.float32)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    r = 2 * n[..., 2:3] * n
    r[..., 2] -= 1.0
    return r


SHAPES = ("gaussian", "cauchy")
SPACES = ("light", "half")


def _coords(uv: np.ndarray, space: str) -> np.ndarray:
    """Lobe coordinates of light directions given by (lu, lv) (..., 2): the paper's ``(lu, lv)`` (``light``)
    or the half vector's ``(hu, hv)`` with ``h = normalize(l + v)``, ``v = (0, 0, 1)`` (``half``): microfacet
    lobes are functions of the half vector, so in these coordinates a lobe keeps its shape wherever the
    mirror direction lies (in light coordinates it is squashed toward the horizon)."""
    uv = np.asarray(uv, dtype=np.float32)
    if space == "light":
        return uv
    if space != "half":
        raise ValueError(f"unknown lobe space {space!r}; expected one of {SPACES}")
    lz = np.sqrt(np.clip(1.0 - (uv**2).sum(-1, keepdims=True), 0.0, 1.0))
    h = np.concatenate([uv, lz + 1.0], axis=-1)
    h = h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)
    return h[..., :2]


def _falloff(d2: np.ndarray, delta: np.ndarray | float, shape: str) -> np.ndarray:
    """Lobe of squared distance ``d2``: eq. 7's Gaussian, or ``1 / (1 + d2 / delta)^2``, the long-tailed
    fall-off of a GGX / Trowbridge-Reitz microfacet distribution (its NDF in the slope domain)."""
    if shape == "gaussian":
        return np.exp(-d2 / delta)
    if shape == "cauchy":
        return 1.0 / np.square(1.0 + d2 / delta)
    raise ValueError(f"unknown lobe shape {shape!r}; expected one of {SHAPES}")


def _lobe(l_uv: np.ndarray, mu: np.ndarray, delta: np.ndarray | float, shape: str = "gaussian") -> np.ndarray:
    """l_uv (N, 2), mu (P, 2), delta (P,) or scalar -> (P, N)."""
    d2 = ((l_uv[None] - mu[:, None]) ** 2).sum(-1)
    return _falloff(d2, np.maximum(np.asarray(delta, dtype=np.float32)[..., None], 1e-6), shape)


def _sum_lights(a: np.ndarray) -> np.ndarray:
    """Sum over axis 0 of ``a`` (N, P) in numpy's pairwise order for a contiguous row (blocks of 8
    accumulators, halves above 128), so the result equals ``a.T.sum(1)`` bit for bit, which a plain
    ``a.sum(0)`` (one row after the other) does not; each step is one operation over all P columns."""
    n = a.shape[0]
    if n < 8:
        res = np.zeros(a.shape[1:], a.dtype)
        for i in range(n):
            res += a[i]
        return res
    if n > 128:
        half = n // 2 - (n // 2) % 8
        return _sum_lights(a[:half]) + _sum_lights(a[half:])
    m = n - n % 8
    r = a[0:8].copy()
    for i in range(8, m, 8):
        r += a[i : i + 8]
    q = r[0::2] + r[1::2]
    res = q[0::2] + q[1::2]
    res = res[0] + res[1]
    for i in range(m, n):
        res += a[i]
    return res


def fit_specular(
    residual: np.ndarray,
    lit_weight: np.ndarray,
    light_dirs: np.ndarray,
    normals: np.ndarray | None = None,
    residual_rgb: np.ndarray | None = None,
    k_sigma: float = 6.0,
    window: int = 7,
    shape: str = "gaussian",
    peak_cap: float = 2.0,
    space: str = "light",
    deltas: np.ndarray | None = None,
    fill_unobserved: bool = False,
    fill_window: int = 15,
    image_noise: tuple[float, float] | None = None,
    record: dict[str, float] | None = None,
) -> SpecularLobe:
    """Fit the eq. 7 lobe to the direct-luminance residual (N, H, W) with lit weights (N, H, W) in [0, 1].

    ``normals`` (H, W, 3) from a lambertian base give the mirror-direction candidate for ``mu``;
    ``residual_rgb`` (N, H, W, C) enables a per-pixel tint. ``deltas``: the fall-off grid (default 12 values,
    log-spaced 0.002-0.5). ``image_noise``: the image-wide (median noise, 99th-percentile residual) to use
    instead of this input's own (a tile of a tiled fit gets the whole image's); ``record``, if given,
    receives the values used (keys ``noise``, ``scale``).
    """
    grid = _DELTAS if deltas is None else np.asarray(deltas, dtype=np.float32)
    R = finite(np.asarray(residual, dtype=np.float32))
    N, H, W = R.shape
    P = H * W
    l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
    luv = l[:, :2]
    r = R.reshape(N, P).T  # (P, N)
    w = np.clip(finite(lit_weight.reshape(N, P).T), 0.0, 1.0)
    lit = w > 0.5
    med, mad = masked_median_mad(r, lit, axis=1)
    sigma_pix = 1.4826 * mad
    # a percentile does not depend on the order of the values: gather them in memory order (lights first)
    if image_noise is None:
        lit_abs = np.abs(R.reshape(N, P)[lit.T])
        scale = percentile_high(lit_abs, 99) if lit_abs.size else 0.0
        sigma_img = float(np.median(sigma_pix[np.isfinite(sigma_pix)])) if P else 0.0
    else:
        sigma_img, scale = (float(v) for v in image_noise)
    if record is not None:
        record.update(noise=sigma_img, scale=scale)
    sigma = np.maximum(np.maximum(sigma_pix, sigma_img), 1e-4 * max(scale, 1e-6))
    rc = np.where(lit, r - med[:, None], 0.0)
    peak = rc.max(axis=1, initial=0.0)
    present = peak > k_sigma * sigma
    sig = lit & (rc > 2.0 * sigma[:, None]) & present[:, None]
    # candidate 1: residual-weighted centroid of the significant samples
    ws = np.where(sig, rc, 0.0) ** 2
    tot = ws.sum(1)
    cen = np.where(tot[:, None] > 0, ws @ luv / np.maximum(tot, 1e-12)[:, None], 0.0)
    cands = [cen]
    # candidate 2: eq. 7 in the log domain, ln r = c0 + c1 lu + c2 lv + c3 (lu^2 + lv^2), weighted by r^2
    # (log-domain errors mapped back to linear); the peak is -(c1, c2) / (2 c3) where c3 < 0, else the
    # centroid. Exact on eq. 7 data and unbiased by where the lights happen to sit.
    Xq = np.stack([np.ones(N, np.float32), luv[:, 0], luv[:, 1], (luv**2).sum(1)], axis=1)
    muq = cen.copy()
    pix = np.flatnonzero(present)
    if pix.size:
        lr = np.log(np.where(sig[pix], np.maximum(rc[pix], 1e-12), 1.0))
        cq, nq = weighted_lstsq(Xq, lr, ws[pix], ridge=1e-6)
        curv = cq[:, 3]
        okq = (nq >= 4) & (curv < -1e-3)
        mq = np.where(okq[:, None], -cq[:, 1:3] / (2 * np.where(okq, curv, -1.0))[:, None], cen[pix])
        far = np.linalg.norm(mq - cen[pix], axis=1) > 0.5  # extrapolated far from every highlight sample
        muq[pix] = np.where(far[:, None], cen[pix], mq)
    cands.append(muq.astype(np.float32))
    if normals is not None:
        cands.append(mirror_direction(np.asarray(normals).reshape(P, 3))[:, :2])
    # error per (candidate, delta) of the least-squares eta, over lit samples; only detected pixels are
    # searched (the others keep eta = 0 and do not enter the pooling)
    idx = np.flatnonzero(present)
    errs_x = np.zeros((len(cands), len(grid), idx.size), dtype=np.float32)  # of the detected pixels idx
    etas_x = np.zeros_like(errs_x)
    y = np.where(lit, rc, 0.0)[idx]
    yy = (y * y).sum(1)
    # lights first, pixels contiguous: each operation below runs over a block of pixels at once
    yT, unlitT = np.ascontiguousarray(y.T), ~np.ascontiguousarray(lit[idx].T)
    # a lobe centred away from every sample would need an unbounded eta to explain the residual: eta is
    # capped at twice the pixel's own largest highlight, or at the largest one detected in its neighbourhood
    # (the fall-off's pooling window) where that is higher. Specular reflectance is spatially coherent:
    # where a neighbour's mirror direction met a light, its peak shows how high this material's lobes go,
    # including this pixel's, whose lights only sampled its flank
    nb_peak = ndimage.maximum_filter(np.where(present, peak, 0.0).reshape(H, W), size=window, mode="nearest")
    cap = np.maximum(nb_peak.ravel()[idx], peak_cap * peak[idx]).astype(np.float32)
    qv = _coords(luv, space)
    mus = [_coords(mu[idx], space) for mu in cands]

    def search(b: slice) -> None:  # fills errs_x, etas_x of the pixel block b
        t = np.empty((N, b.stop - b.start), dtype=np.float32)
        S = np.empty_like(t)
        for ci, mub in enumerate(mus):
            d2 = (qv[:, 0, None] - mub[None, b, 0]) ** 2 + (qv[:, 1, None] - mub[None, b, 1]) ** 2  # (N, block)
            d2[unlitT[:, b]] = np.inf  # the lobe of an unlit sample is exactly 0
            nd2 = np.negative(d2)
            for di, dlt in enumerate(grid):
                if shape == "gaussian":  # _falloff, into a buffer
                    np.exp(np.divide(nd2, float(dlt), out=S), out=S)
                else:
                    S = _falloff(d2, float(dlt), shape)
                sy = _sum_lights(np.multiply(S, yT[:, b], out=t))
                ss = np.maximum(_sum_lights(np.multiply(S, S, out=t)), 1e-12)
                eta = np.clip(sy / ss, 0.0, cap[b])
                etas_x[ci, di, b] = eta
                errs_x[ci, di, b] = yy[b] - 2 * eta * sy + eta * eta * ss

    block = 16384
    parallel_map(search, [slice(b0, min(idx.size, b0 + block)) for b0 in range(0, idx.size, block)])
    # per pixel candidate (undetected pixels: all errors 0, candidate 0) and its errors / etas per delta
    best_cx = np.argmin(errs_x.min(axis=1), axis=0)
    best_c = np.zeros(P, dtype=best_cx.dtype)
    best_c[idx] = best_cx
    err_c = np.zeros((len(grid), P), dtype=np.float32)
    err_c[:, idx] = np.take_along_axis(errs_x, best_cx[None, None], axis=0)[0]
    eta_c = np.zeros((len(grid), P), dtype=np.float32)
    eta_c[:, idx] = np.take_along_axis(etas_x, best_cx[None, None], axis=0)[0]
    # roughness is spatially coherent: pool the error over detected neighbours before choosing delta
    pres_img = present.reshape(H, W).astype(np.float32)
    pooled = np.stack(
        [
            ndimage.uniform_filter((e.reshape(H, W) * pres_img), size=window, mode="nearest").ravel()
            for e in err_c
        ]
    )
    pooled = pooled + 1e-3 * err_c  # tie-break by the pixel itself
    best_d = np.argmin(pooled, axis=0)
    mu = np.take_along_axis(np.stack(cands), best_c[None, :, None], axis=0)[0]
    eta = np.take_along_axis(eta_c, best_d[None], 0)[0]
    delta = grid[best_d]
    present = present & (eta > 0)
    eta = np.where(present, eta, 0.0)
    if fill_unobserved and normals is not None and present.any():
        # a highlight is only seen if some light fell inside the lobe; where none did (the mirror direction lies
        # in a gap of the light set) the data are silent, not negative. Specular reflectance is a material
        # property, spatially coherent: such pixels take the lobe (eta, delta) of the detected neighbours
        # around their own mirror direction. Pixels whose lobe *was* sampled and showed nothing stay matte.
        pres_f = present.reshape(H, W).astype(np.float32)
        frac = ndimage.uniform_filter(pres_f, size=fill_window, mode="nearest")
        with np.errstate(invalid="ignore", divide="ignore"):
            eta_n = ndimage.uniform_filter(eta.reshape(H, W) * pres_f, size=fill_window, mode="nearest") / frac
            ldel = np.log(np.maximum(delta, 1e-6)).reshape(H, W) * pres_f
            del_n = np.exp(ndimage.uniform_filter(ldel, size=fill_window, mode="nearest") / frac)
        mir = mirror_direction(np.asarray(normals).reshape(P, 3))
        dmin = ((luv[None] - mir[:, None, :2]) ** 2).sum(-1)
        dmin = np.where(mir[:, 2:3] > 0.05, dmin, 0.0).min(axis=1)  # mirror below the horizon: observed as 0
        del_n, eta_n, frac = del_n.ravel(), eta_n.ravel(), frac.ravel()
        # "sampled": some light where the neighbours' lobe is above a quarter of its peak
        unseen = (dmin > np.log(4.0) * np.nan_to_num(del_n)) & ~present & (frac >= 0.25)
        unseen &= np.isfinite(eta_n) & np.isfinite(del_n)
        mu = np.where(unseen[:, None], mir[:, :2], mu)
        eta = np.where(unseen, eta_n, eta)
        delta = np.where(unseen, del_n, delta).astype(np.float32)
        present = present | unseen
    tint = None
    if residual_rgb is not None:
        rr = np.moveaxis(np.nan_to_num(residual_rgb).reshape(N, P, -1), 0, 1)  # (P, N, C)
        wt = np.where(sig, rc, 0.0)
        num = np.einsum("pn,pnc->pc", wt, rr)
        den = (wt * np.where(sig, rc, 0.0)).sum(1)
        C = rr.shape[-1]
        tint = np.where(den[:, None] > 1e-12, num / np.maximum(den, 1e-12)[:, None], np.ones(C))
        tint = np.clip(tint, 0.0, 10.0).astype(np.float32).reshape(H, W, C)
    return SpecularLobe(
        mu=mu.astype(np.float32).reshape(H, W, 2),
        eta=eta.astype(np.float32).reshape(H, W),
        delta=delta.astype(np.float32).reshape(H, W),
        tint=tint,
        present=present.reshape(H, W),
        shape=shape,
        space=space,
    )
