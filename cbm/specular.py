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

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from cbm.direct_base import finite, masked_median_mad, parallel_map, percentile_high, weighted_lstsq

__all__ = ["SpecularLobe", "camera_above_centre", "choose_lobe", "fit_microfacet", "fit_specular", "mirror_direction"]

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

    camera: tuple[float, float, float] | None = None  # (column, row, height) in pixels; None: distant
    row0: int = 0  # image row of the first row (a tile's lobe)
    metal: np.ndarray | None = None  # (H, W) bool: the lobe is all of the direct light (fit_metal); None: none
    aniso: Anisotropy | None = None  # the metal pixels' anisotropy (None: isotropic)

    def luminance(self, light_dirs: np.ndarray) -> np.ndarray:
        """Highlight luminance (M, H, W)."""
        l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
        if self.space == "normal":
            H, W = self.mu.shape[:2]
            n = lobe_normals(self.mu).reshape(-1, 3)
            v = view_dirs(self.camera, np.arange(H) + self.row0, np.arange(W))
            c = half_cosines(l, n, v).reshape(len(l), H, W)
            s = self.eta[None] * microfacet_falloff(c, np.maximum(self.delta, 1e-6)[None], TAILS[self.shape])
            if self.metal is not None and self.metal.any():  # fit_metal's lobe
                px = np.flatnonzero(self.metal)
                s = s.reshape(len(l), -1)
                s[:, px] = self.eta.ravel()[px] * metal_lobe(l, n[px], None if v is None else v[px], self.aniso,
                                                             np.maximum(self.delta.ravel()[px], 1e-6)[None],
                                                             TAILS[self.shape])
                s = s.reshape(len(l), H, W)
        else:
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
        return 4 + (0 if self.tint is None else self.tint.shape[-1]) + (0 if self.metal is None else 1)


def mirror_direction(normals: np.ndarray) -> np.ndarray:
    """Light direction ``(..., 3)`` whose mirror reflection reaches the camera ``v = (0, 0, 1)``."""
    n = np.asarray(normals, dtype=np.float32)
    n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    r = 2 * n[..., 2:3] * n
    r[..., 2] -= 1.0
    return r


SHAPES = ("gaussian", "cauchy")  # eq. 7's lobe in light or half-vector coordinates
SPACES = ("light", "half", "normal")
# microfacet distributions around the normal (space "normal") and their tail exponents in
# :func:`microfacet_falloff`: Trowbridge-Reitz / GGX and Beckmann
TAILS = {"ggx": 2.0, "beckmann": float("inf")}
# the narrowest lobe its fall-off grid holds (``delta`` ~ the squared slope roughness: GGX alpha 0.022);
# the broadest is set by the light set (:func:`microfacet_deltas`)
MICROFACET_DELTA_MIN = 2.5e-4
MICROFACET_STEPS = 16


def light_spacing_deg(light_dirs: np.ndarray) -> float:
    """Median angle (degrees) from each light above the horizon to its nearest neighbour."""
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    l = l[l[:, 2] > 0]
    if len(l) < 2:
        return 90.0
    l = l / np.linalg.norm(l, axis=1, keepdims=True)
    cos = np.clip(l @ l.T, -1.0, 1.0)
    np.fill_diagonal(cos, -1.0)
    return float(np.median(np.degrees(np.arccos(cos.max(axis=1)))))


def microfacet_deltas(light_dirs: np.ndarray, steps: int = MICROFACET_STEPS) -> np.ndarray:
    """The lobe-width grid for a light set: log-spaced from :data:`MICROFACET_DELTA_MIN` to the width whose
    1/e half-width in light directions is the light spacing (a half-vector angle of half of it, ``delta =
    tan^2``). A broader lobe is sampled by several lights at once: it is smooth in the light direction, the
    base's and the global model's domain, and a lobe that broad competes with them for any smooth misfit
    (light the separation left in the direct part, interreflection) and predicts unseen lights worse."""
    top = float(np.tan(np.radians(min(light_spacing_deg(light_dirs), 120.0) / 2.0)) ** 2)
    top = max(top, 4.0 * MICROFACET_DELTA_MIN)
    return np.geomspace(MICROFACET_DELTA_MIN, top, steps).astype(np.float32)


def view_dirs(camera: tuple[float, float, float] | None, rows: np.ndarray, cols: np.ndarray) -> np.ndarray | None:
    """Unit directions (len(rows) * len(cols), 3) from the pixels at image ``rows`` x ``cols`` to a pinhole
    ``camera`` = (column, row, height above the sample) in pixels (x right, y up, z to the camera); None for
    a distant camera (``v = (0, 0, 1)`` everywhere)."""
    if camera is None or not np.isfinite(camera[2]):
        return None
    cx, cy, d = (float(x) for x in camera)
    r, c = np.meshgrid(np.asarray(rows, np.float64), np.asarray(cols, np.float64), indexing="ij")
    v = np.stack([cx - c, r - cy, np.full(r.shape, d)], axis=-1).reshape(-1, 3)
    return (v / np.linalg.norm(v, axis=-1, keepdims=True)).astype(np.float32)


def half_cosines(light_dirs: np.ndarray, normals: np.ndarray, views: np.ndarray | None) -> np.ndarray:
    """``n . normalize(l + v)`` (M, P) for lights (M, 3), unit normals (P, 3) and unit views (P, 3) (None:
    ``v = (0, 0, 1)``), from ``l . n``, ``v . n`` and ``l . v`` without forming the (M, P, 3) half vectors."""
    l = np.asarray(light_dirs, np.float32).reshape(-1, 3)
    l = l / np.maximum(np.linalg.norm(l, axis=-1, keepdims=True), 1e-12)
    n = np.asarray(normals, np.float32)
    if views is None:
        return (half_vectors(l) @ n.T).astype(np.float32, copy=False)
    ln = l @ n.T
    vn = (views * n).sum(-1)
    lv = l @ views.T
    return ((ln + vn[None]) / np.sqrt(np.maximum(2.0 + 2.0 * lv, 1e-12))).astype(np.float32, copy=False)


def half_vectors(light_dirs: np.ndarray) -> np.ndarray:
    """Unit half vectors ``normalize(l + v)`` (M, 3) of light directions (M, 3), view ``v = (0, 0, 1)``."""
    l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
    l = l / np.maximum(np.linalg.norm(l, axis=-1, keepdims=True), 1e-12)
    h = l + np.array([0.0, 0.0, 1.0], np.float32)
    return (h / np.maximum(np.linalg.norm(h, axis=-1, keepdims=True), 1e-12)).astype(np.float32)


def lobe_normals(mu: np.ndarray) -> np.ndarray:
    """Unit normals (..., 3) from the ``(nx, ny)`` a microfacet lobe stores (``nz >= 0``)."""
    mu = np.asarray(mu, dtype=np.float32)
    nz = np.sqrt(np.clip(1.0 - (mu**2).sum(-1, keepdims=True), 0.0, 1.0))
    return np.concatenate([mu, nz], axis=-1)


def _tan2_invc4(c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``tan^2`` and ``1 / c^4`` of the angle whose cosine is ``c`` (clipped to [1e-3, 1])."""
    c2 = np.square(np.clip(c, 1e-3, 1.0))
    return (1.0 - c2) / c2, 1.0 / np.square(c2)


def _falloff_t2(t2: np.ndarray, inv_c4: np.ndarray, delta: np.ndarray | float, gamma: float) -> np.ndarray:
    """:func:`microfacet_falloff` from ``tan^2`` and ``1 / c^4``; gamma 2 without a power."""
    if np.isinf(gamma):
        return np.exp(t2 * (-1.0 / np.asarray(delta))) * inv_c4
    if gamma == 2.0:
        z = 1.0 + t2 * (0.5 / np.asarray(delta))
        return inv_c4 / (z * z)
    return np.power(1.0 + t2 / (gamma * np.asarray(delta)), -gamma) * inv_c4


def microfacet_falloff(c: np.ndarray, delta: np.ndarray | float, gamma: float) -> np.ndarray:
    """A microfacet distribution of the angle between normal and half vector (``c`` its cosine), 1 at
    ``c = 1``: ``(1 + tan^2 / (gamma delta))^-gamma / c^4``, the generalized Trowbridge-Reitz family
    (Burley 2012): ``gamma = 2`` is GGX with ``alpha^2 = 2 delta`` (Walter et al. 2007), ``gamma = inf``
    Beckmann ``exp(-tan^2 / delta) / c^4`` with ``m^2 = delta``. Near the peak both fall as
    ``1 - tan^2 / delta``; they differ in the tails, which a sparse light set samples most."""
    return _falloff_t2(*_tan2_invc4(c), delta, gamma)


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
    luv = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)[:, :2]
    lit, rc, sigma, peak, present, sig = _detect(R, lit_weight, k_sigma, image_noise, record)
    cands = peak_candidates(rc, sig, present, luv, normals)
    # error per (candidate, delta) of the least-squares eta, over lit samples; only detected pixels are
    # searched (the others keep eta = 0 and do not enter the pooling)
    idx = np.flatnonzero(present)
    # a lobe centred away from every sample would need an unbounded eta to explain the residual: eta is
    # capped at twice the pixel's own largest highlight, or at the largest one detected in its neighbourhood
    # (the fall-off's pooling window) where that is higher. Specular reflectance is spatially coherent:
    # where a neighbour's mirror direction met a light, its peak shows how high this material's lobes go,
    # including this pixel's, whose lights only sampled its flank
    nb_peak = ndimage.maximum_filter(np.where(present, peak, 0.0).reshape(H, W), size=window, mode="nearest")
    cap = np.maximum(nb_peak.ravel()[idx], peak_cap * peak[idx]).astype(np.float32)
    errs_x, etas_x = search_lobes(np.where(lit, rc, 0.0)[idx], lit[idx], _coords(luv, space),
                                  [_coords(mu[idx], space) for mu in cands], grid, cap, shape)
    mu, eta, delta, present = pick_lobes(errs_x, etas_x, cands, present, grid, (H, W), window)
    if fill_unobserved and normals is not None and present.any():
        mu, eta, delta, present = fill_unseen_lobes(mu, eta, delta, present, normals, luv, (H, W), fill_window)
    return SpecularLobe(
        mu=mu.astype(np.float32).reshape(H, W, 2),
        eta=eta.astype(np.float32).reshape(H, W),
        delta=delta.astype(np.float32).reshape(H, W),
        tint=_tint(residual_rgb, sig, rc, H, W),
        present=present.reshape(H, W),
        shape=shape,
        space=space,
    )


def peak_candidates(rc: np.ndarray, sig: np.ndarray, present: np.ndarray, luv: np.ndarray,
                    normals: np.ndarray | None) -> list[np.ndarray]:
    """Candidate peak directions ``(lu, lv)`` (P, 2) of eq. 7's lobe, from the median-centred residual ``rc``
    (P, N), the significant samples ``sig`` (P, N) and the detected pixels ``present`` (P,): the residual-
    weighted centroid of the significant samples; eq. 7 fitted in the log domain (the centroid where it does
    not curve down or lies far from every highlight sample); with ``normals`` (H, W, 3), the mirror direction."""
    N = luv.shape[0]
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
        cands.append(mirror_direction(np.asarray(normals).reshape(-1, 3))[:, :2])
    return cands


def search_lobes(y: np.ndarray, lit: np.ndarray, qv: np.ndarray, mus: list[np.ndarray], grid: np.ndarray,
                 cap: np.ndarray, shape: str) -> tuple[np.ndarray, np.ndarray]:
    """The least-squares peak ``eta`` (at most ``cap`` (D,)) and its squared error, per peak candidate, width
    of the ``grid`` and pixel: (len(mus), len(grid), D) float32 each, for the lit residuals ``y`` (D, N)
    (``lit`` (D, N)) of D pixels, the lights' and the candidates' lobe coordinates ``qv`` (N, 2) and ``mus``
    (each (D, 2)); in blocks of pixels on parallel threads."""
    D, N = y.shape
    errs_x = np.zeros((len(mus), len(grid), D), dtype=np.float32)
    etas_x = np.zeros_like(errs_x)
    yy = (y * y).sum(1)
    # lights first, pixels contiguous: each operation below runs over a block of pixels at once
    yT, unlitT = np.ascontiguousarray(y.T), ~np.ascontiguousarray(lit.T)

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
    parallel_map(search, [slice(b0, min(D, b0 + block)) for b0 in range(0, D, block)])
    return errs_x, etas_x


def pick_lobes(errs_x: np.ndarray, etas_x: np.ndarray, cands: list[np.ndarray], present: np.ndarray,
               grid: np.ndarray, hw: tuple[int, int], window: int) -> tuple[np.ndarray, ...]:
    """Per pixel the candidate of least error, and the width of least error pooled over the detected
    neighbours (roughness is spatially coherent): ``mu`` (P, 2), ``eta``, ``delta`` (P,) and the pixels with
    a lobe (P,), from :func:`search_lobes`' arrays of the detected pixels (``present`` (P,))."""
    H, W = hw
    P = H * W
    idx = np.flatnonzero(present)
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
    return mu, np.where(present, eta, 0.0), delta, present


def fill_unseen_lobes(mu: np.ndarray, eta: np.ndarray, delta: np.ndarray, present: np.ndarray,
                      normals: np.ndarray, luv: np.ndarray, hw: tuple[int, int],
                      fill_window: int) -> tuple[np.ndarray, ...]:
    """A highlight is only seen if some light fell inside the lobe; where none did (the mirror direction lies
    in a gap of the light set) the data are silent, not negative. Specular reflectance is a material
    property, spatially coherent: such pixels take the lobe (eta, delta) of the detected neighbours around
    their own mirror direction (from ``normals``). Pixels whose lobe *was* sampled and showed nothing stay
    matte. Returns ``mu``, ``eta``, ``delta`` and ``present`` with those pixels filled."""
    H, W = hw
    P = H * W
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
    return mu, eta, delta, present | unseen


def _detect(R: np.ndarray, lit_weight: np.ndarray, k_sigma: float, image_noise: tuple[float, float] | None,
            record: dict[str, float] | None) -> tuple[np.ndarray, ...]:
    """Highlight detection on the residual ``R`` (N, H, W): ``lit`` (P, N) bool, the median-centred residual
    ``rc`` (P, N) (0 where unlit), the noise level ``sigma`` (P,), the ``peak`` (P,), ``present`` (P,) and
    the significant samples ``sig`` (P, N)."""
    N, H, W = R.shape
    P = H * W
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
    return lit, rc, sigma, peak, present, sig


def _tint(residual_rgb: np.ndarray | None, sig: np.ndarray, rc: np.ndarray, H: int, W: int) -> np.ndarray | None:
    """Per-pixel highlight colour (H, W, C) from the significant samples' RGB residual, or None."""
    if residual_rgb is None:
        return None
    N = sig.shape[1]
    rr = np.moveaxis(np.nan_to_num(residual_rgb).reshape(N, H * W, -1), 0, 1)  # (P, N, C)
    wt = np.where(sig, rc, 0.0)
    num = np.einsum("pn,pnc->pc", wt, rr)
    den = (wt * wt).sum(1)
    C = rr.shape[-1]
    tint = np.where(den[:, None] > 1e-12, num / np.maximum(den, 1e-12)[:, None], np.ones(C))
    return np.clip(tint, 0.0, 10.0).astype(np.float32).reshape(H, W, C)


# ---- the microfacet fit in steps (arrays in, arrays out; fit_microfacet runs them in order) --------------
@dataclass(frozen=True)
class MicrofacetSamples:
    """What every step of :func:`fit_microfacet` reads: per light and pixel the residual ``R`` (N, P), the
    clipped shadow term ``V`` (N, P) and the samples that count ``lit`` (N, P) (lit, unshadowed, light in
    front); the base's design ``X`` (N, F) and its outer products ``XX`` (N, F * F) (float32), the lights
    (N, 3), the view directions (P, 3) or None (distant camera), the distribution's tail exponent and the
    image shape (H, W)."""

    R: np.ndarray
    V: np.ndarray
    lit: np.ndarray
    X: np.ndarray
    XX: np.ndarray
    lights: np.ndarray
    views: np.ndarray | None
    tail: float
    hw: tuple[int, int]


@dataclass(frozen=True)
class PixelDesign:
    """The lobe-independent part of the per-pixel least squares of pixels ``px`` (B,): the weights ``v``
    (N, B), the targets ``y`` (N, B), the inverse normal matrix of the base correction ``Gi`` (B, F, F), its
    right-hand side ``g`` (B, F), the base-only solution ``q`` (B, F) and, for the normals given, ``tan^2``
    and ``vis / c^4`` of the angle between normal and half vector (N, B)."""

    v: np.ndarray
    y: np.ndarray
    Gi: np.ndarray
    g: np.ndarray
    q: np.ndarray
    t2: np.ndarray
    vc4: np.ndarray


def microfacet_samples(residual: np.ndarray, lit: np.ndarray, visibility: np.ndarray, light_dirs: np.ndarray,
                       features: np.ndarray, shape: str, camera: tuple[float, float, float] | None,
                       rows: np.ndarray, cols: np.ndarray) -> MicrofacetSamples:
    """The inputs of :func:`fit_microfacet` as its steps read them (non-finite values as 0)."""
    if shape not in TAILS:
        raise ValueError(f"unknown microfacet distribution {shape!r}; expected one of {sorted(TAILS)}")
    R = finite(np.asarray(residual, dtype=np.float32))
    N, H, W = R.shape
    P = H * W
    X32 = np.asarray(features, dtype=np.float64).reshape(N, -1).astype(np.float32)
    F = X32.shape[1]
    XX32 = np.einsum("nf,ng->nfg", X32, X32).reshape(N, F * F)  # outer products of the design
    Vf = np.clip(finite(np.asarray(visibility, np.float32).reshape(N, P)), 0.0, 1.0)
    front = np.asarray(light_dirs, np.float32).reshape(-1, 3)[:, 2] > 0
    Lf = np.asarray(lit, bool).reshape(N, P) & (Vf > 0) & front[:, None]
    return MicrofacetSamples(R.reshape(N, P), Vf, Lf, X32, XX32, np.asarray(light_dirs, np.float32).reshape(-1, 3),
                             view_dirs(camera, rows, cols), TAILS[shape], (H, W))


def unit_normals(k: np.ndarray) -> np.ndarray:
    """Unit normals (P, 3) along the first three base coefficients ``k`` (P, F), facing the camera."""
    k = k[:, :3].copy()
    k[:, 2] = np.maximum(np.abs(k[:, 2]), 1e-9)
    return k / np.linalg.norm(k, axis=-1, keepdims=True)


def pixel_design(s: MicrofacetSamples, px: np.ndarray, normals: np.ndarray) -> PixelDesign:
    """The least squares of pixels ``px`` (B,) with unit ``normals`` (B, 3), before a lobe width is chosen."""
    F = s.X.shape[1]
    v = s.V[:, px] * s.lit[:, px]  # (N, B) float32: the shadow term where a sample counts
    y = s.R[:, px] * s.lit[:, px]
    G = ((v * v).T @ s.XX).astype(np.float64).reshape(-1, F, F)
    G += (1e-4 * np.trace(G, axis1=1, axis2=2) / F + 1e-12)[:, None, None] * np.eye(F)
    Gi = np.linalg.inv(G)
    g = ((v * y).T @ s.X).astype(np.float64)  # (B, F)
    qb = np.einsum("bfg,bg->bf", Gi, g)
    vb = None if s.views is None else s.views[px]
    t2, ic4 = _tan2_invc4(half_cosines(s.lights, normals, vb))  # (N, B), angle between normal and half vector
    ic4 *= v
    return PixelDesign(v, y, Gi, g, qb, t2, ic4)


def base_error(d: PixelDesign) -> np.ndarray:
    """Per pixel (B,) the squared error of the base correction alone (no lobe)."""
    return np.einsum("nb,nb->b", d.y, d.y, dtype=np.float64) - (d.g * d.q).sum(1)


def lobe_stats(s: MicrofacetSamples, d: PixelDesign,
               delta: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pixel, for lobe width ``delta`` (scalar or (1, B)): ``a``, ``cc`` (B,) of the error
    ``err(eta) = e0 - 2 eta a + eta^2 cc`` and ``Gu`` (B, F) of the base correction ``dk(eta) = q - eta Gu``."""
    S = _falloff_t2(d.t2, d.vc4, np.asarray(delta, np.float32), s.tail)  # the shadowed lobe at the samples
    u = ((d.v * S).T @ s.X).astype(np.float64)  # (B, F)
    Gu = np.einsum("bfg,bg->bf", d.Gi, u)
    a = np.einsum("nb,nb->b", S, d.y, dtype=np.float64) - (u * d.q).sum(1)
    cc = np.maximum(np.einsum("nb,nb->b", S, S, dtype=np.float64) - (u * Gu).sum(1), 1e-12)
    return a, cc, Gu


def _blocks(n: int) -> list[slice]:
    return [slice(b0, min(n, b0 + BLOCK)) for b0 in range(0, n, BLOCK)]


def scan_widths(s: MicrofacetSamples, px: np.ndarray, normals: np.ndarray, grid: np.ndarray,
                active: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The base-only error ``e0`` (B,) of pixels ``px`` and ``a``, ``cc`` (len(grid), B) float32 at each
    ``active`` width of the grid (0 at the others), in blocks of :data:`BLOCK` pixels on parallel threads."""
    e0 = np.zeros(px.size)
    a = np.zeros((len(grid), px.size), np.float32)
    cc = np.zeros((len(grid), px.size), np.float32)

    def block(b: slice) -> None:
        d = pixel_design(s, px[b], normals[b])
        e0[b] = base_error(d)
        for di in active:
            a[di, b], cc[di, b], _ = lobe_stats(s, d, float(grid[di]))

    parallel_map(block, _blocks(px.size))
    return e0, a, cc


def fit_widths(s: MicrofacetSamples, px: np.ndarray, normals: np.ndarray,
               delta: np.ndarray) -> tuple[np.ndarray, ...]:
    """At each pixel's own width ``delta`` (B,): the base-only solution ``q`` (B, F) and error ``e0`` (B,),
    and ``a``, ``cc`` (B,), ``Gu`` (B, F) of :func:`lobe_stats`."""
    F = s.X.shape[1]
    q, gu = np.zeros((px.size, F)), np.zeros((px.size, F))
    e0, a, cc = np.zeros(px.size), np.zeros(px.size), np.zeros(px.size)

    def block(b: slice) -> None:
        d = pixel_design(s, px[b], normals[b])
        q[b] = d.q
        e0[b] = base_error(d)
        a[b], cc[b], gu[b] = lobe_stats(s, d, delta[b][None])

    parallel_map(block, _blocks(px.size))
    return q, e0, a, cc, gu


def window_mean(x: np.ndarray, px: np.ndarray, hw: tuple[int, int], window: int) -> np.ndarray:
    """The ``window`` x ``window`` means (H * W,) of a quantity ``x`` of pixels ``px`` (0 at the others)."""
    img = np.zeros(hw[0] * hw[1])
    img[px] = x
    return ndimage.uniform_filter(img.reshape(hw), size=window, mode="nearest").ravel()


def eta_prior(sigma2: np.ndarray, px: np.ndarray, at: np.ndarray, tau: np.ndarray, hw: tuple[int, int],
              window: int) -> np.ndarray:
    """The weight (len(at),) of the MAP peak's prior ``eta ~ N(0, tau^2)`` at pixels ``at``, pooled over the
    pixels ``px`` with noise variances ``sigma2``: pooled sums are window means, so the prior enters
    divided by the pooled pixels' count; ``tau`` (H * W,) the largest highlight detected in the window."""
    cnt = window_mean(np.ones(px.size), px, hw, window)[at] * window * window
    return window_mean(sigma2, px, hw, window)[at] / (
        np.maximum(cnt, 1.0) * np.maximum(tau[at].astype(np.float64), 1e-12) ** 2)


def pooled_eta(A: np.ndarray, C: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """The pooled MAP peak from the window means ``A``, ``C`` of ``a``, ``cc`` and the prior weight."""
    return np.clip(A / np.maximum(C + lam, 1e-12), 0.0, None)


def pick_widths(perr: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel, from the pooled error at each width of the grid (len(grid), B; inf where not scanned): the
    index of the least one and the width refined by the vertex of the parabola through its neighbours in
    ``log delta`` (at most half a grid step)."""
    nd = len(grid)
    lg = np.log(grid.astype(np.float64))
    di = np.argmin(perr, axis=0)
    lo, hi = np.clip(di - 1, 0, nd - 1), np.clip(di + 1, 0, nd - 1)
    el, em, eh = (np.take_along_axis(perr, j[None], 0)[0] for j in (lo, di, hi))
    curv = el - 2 * em + eh
    inner = (di > 0) & (di < nd - 1) & np.isfinite(el) & np.isfinite(eh) & (curv > 0)
    with np.errstate(invalid="ignore"):
        step = np.where(inner, 0.5 * (el - eh) / np.where(inner, curv, 1.0), 0.0)
    return di, np.exp(lg[di] + np.clip(step, -0.5, 0.5) * (lg[1] - lg[0] if nd > 1 else 0.0))


def refine_normals_by_highlight(s: MicrofacetSamples, px: np.ndarray, normals: np.ndarray, k: np.ndarray,
                                eta: np.ndarray, delta: np.ndarray, dk: np.ndarray) -> np.ndarray:
    """Normals (B, 3) of pixels ``px`` refined by their highlight, the material (``eta``, ``delta`` (B,)) and
    the base correction ``dk`` (B, F) fixed; ``k`` (B, 3) the corrected base's normal terms.

    A narrow lobe moves across the image with the normal, so the highlight samples pin it where the diffuse
    shading leaves it uncertain (shadowed pixels, few lit samples). MAP by :data:`GN_STEPS` Gauss-Newton
    steps on the tilt t in the tangent plane: minimize ``|y - vis (dk . X) - eta S(n + t)|^2 + |t|^2 |k|^2 /
    tr(G^-1)``, the prior being the base's normal with the covariance its lambertian fit gives it (the noise
    level cancels)."""
    out = normals.copy()
    eps = 2e-3

    def block(b: slice) -> None:
        nb = normals[b].astype(np.float64)
        d = pixel_design(s, px[b], normals[b])
        v = d.v
        r0 = d.y - v * (dk[b].astype(np.float32) @ s.X.T).T  # the residual less the base correction
        prec = (k[b] * k[b]).sum(1) / np.maximum(np.trace(d.Gi, axis1=1, axis2=2), 1e-12)  # prior precision
        e1 = np.cross(nb, np.where(np.abs(nb[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        e2 = np.cross(nb, e1)
        t = np.zeros((nb.shape[0], 2))
        vb = None if s.views is None else s.views[px[b]]
        et = eta[b][None].astype(np.float32)
        dl = delta[b][None].astype(np.float32)

        def lobe_at(m: np.ndarray) -> np.ndarray:
            m = m / np.linalg.norm(m, axis=1, keepdims=True)
            t2, ic4 = _tan2_invc4(half_cosines(s.lights, m.astype(np.float32), vb))
            return et * _falloff_t2(t2, ic4 * v, dl, s.tail)

        for _ in range(GN_STEPS):
            m0 = nb + t[:, :1] * e1 + t[:, 1:] * e2
            s0 = lobe_at(m0)
            J = np.stack([(lobe_at(m0 + eps * e) - s0) / eps for e in (e1, e2)], axis=-1)  # (N, B, 2)
            res = r0 - s0
            JtJ = np.einsum("nbi,nbj->bij", J, J, dtype=np.float64) + prec[:, None, None] * np.eye(2)
            Jtr = np.einsum("nbi,nb->bi", J, res, dtype=np.float64) - prec[:, None] * t
            t = t + np.clip(np.linalg.solve(JtJ, Jtr[..., None])[..., 0], -0.02, 0.02)
        m = nb + t[:, :1] * e1 + t[:, 1:] * e2
        out[b] = (m / np.linalg.norm(m, axis=1, keepdims=True)).astype(out.dtype)

    parallel_map(block, _blocks(px.size))
    return out


LOO_KEEP = 0.5  # a lobe must remove at least this fraction of its peak sample's squared residual, left out


def loo_supported(s: MicrofacetSamples, idx: np.ndarray, normals: np.ndarray, delta: np.ndarray, dk: np.ndarray,
                  A: np.ndarray, C: np.ndarray, lam: np.ndarray, window: int) -> np.ndarray:
    """Leave-one-out evidence for the lobes of the detected pixels ``idx`` (D,) (unit ``normals`` (D, 3),
    widths ``delta`` (D,), base corrections ``dk`` (D, F), the pooled sums ``A``, ``C`` and prior weight
    ``lam`` (D,) of :func:`fit_microfacet`): each pixel's brightest sample above the corrected base is left
    out of the pooled peak, which then predicts it from the pixel's other samples and its neighbours'
    (the material) at the pixel's own geometry. Kept (True) where that prediction removes at least
    :data:`LOO_KEEP` of the sample's squared residual. (Also asking that sample to be one of the two
    where the lobe is highest refused one pixel of the simulator's glossy scene and cost it 6% held-out
    RMSE: docs/decisions/hard-geometry-highlights.md.)

    A highlight is where the normal puts it, so the neighbours' material predicts it; light that reaches a
    pore's interior once the light is high enough (a step over the light directions, not a peak around the
    mirror direction) in a pore a few pixels wide is fitted by a lobe only through its own sample, and is
    refused."""
    ok = np.zeros(idx.size, bool)
    w2 = float(window * window)  # window_mean divides the window's sum by this

    def block(b: slice) -> None:
        d = pixel_design(s, idx[b], normals[b])
        S = _falloff_t2(d.t2, d.vc4, np.asarray(delta[b], np.float32)[None], s.tail)  # (N, B): vis D
        y = d.y - d.v * (dk[b].astype(np.float32) @ s.X.T).T
        j = np.argmax(y, axis=0)
        cols = np.arange(y.shape[1])
        yj, sj = y[j, cols].astype(np.float64), S[j, cols].astype(np.float64)
        eta = np.clip((A[b] - sj * yj / w2) / np.maximum(C[b] - sj * sj / w2 + lam[b], 1e-12), 0.0, None)
        ok[b] = np.square(yj - eta * sj) <= (1.0 - LOO_KEEP) * np.square(yj)

    parallel_map(block, _blocks(idx.size))
    return ok


def fill_undetected(s: MicrofacetSamples, idx: np.ndarray, present: np.ndarray, a: np.ndarray, cc: np.ndarray,
                    delta: np.ndarray, sigma: np.ndarray, tau: np.ndarray, normals: np.ndarray,
                    window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Pixels of the material whose highlight fell between the lights (too little to be detected): each
    takes the neighbourhood's material (pooled over the detected pixels ``idx`` with ``a``, ``cc``,
    ``delta``) around its own normal, unless its samples contradict that (the lobe would raise its error by
    more than 4 noise variances: sampled, and not there); holes in a highlight are edges the truth does not
    have. ``present`` (P,) the pixels with a lobe, ``sigma`` (P,) their noise levels, ``tau`` (P,) the
    window's largest highlight, ``normals`` (P, 3). Returns the pixels filled and their ``eta``, ``delta``
    and base correction ``dk`` (len, F)."""
    hw = s.hw
    frac = window_mean(np.ones(idx.size), idx, hw, window)
    cand = np.flatnonzero(~present & (frac >= 0.25))
    F = s.X.shape[1]
    if not cand.size:
        return cand, np.zeros(0), np.zeros(0, np.float32), np.zeros((0, F))
    lam_c = eta_prior(sigma[idx].astype(np.float64) ** 2, idx, cand, tau, hw, window)
    eta_c = pooled_eta(window_mean(a, idx, hw, window)[cand], window_mean(cc, idx, hw, window)[cand], lam_c)
    d_c = np.exp(window_mean(np.log(delta), idx, hw, window)[cand] / frac[cand])
    _, _, a_c, cc_c, gu_c = fit_widths(s, cand, normals[cand].astype(np.float64), d_c)
    ok = (eta_c > 0) & (eta_c * eta_c * cc_c - 2 * eta_c * a_c <= 4.0 * sigma[cand].astype(np.float64) ** 2)
    return cand[ok], eta_c[ok], d_c[ok], -eta_c[ok, None] * gu_c[ok]


def fit_material(s: MicrofacetSamples, coef: np.ndarray, idx: np.ndarray, sub: np.ndarray, grid: np.ndarray,
                 lam: np.ndarray, lam_sub: np.ndarray, passes: int, refine_normals: bool,
                 window: int) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...], np.ndarray]:
    """The pooled material (width and peak) of the detected pixels ``idx`` and their normals: ``passes``
    scans of the width grid (on the pixels ``idx[sub]``) then fits at the chosen widths (on all), each pass
    after the first around the normals of the corrected base; then, with ``refine_normals``, the normals
    refined by the highlights and the fit repeated. ``lam``, ``lam_sub``: the peak's prior weight
    (:func:`eta_prior`) pooled over ``idx`` and ``idx[sub]``. Returns the normals (D, 3), the widths (D,),
    :func:`fit_widths`' arrays at them and the pooled peaks (D,)."""
    H, W = s.hw
    nd = len(grid)

    def pool(x: np.ndarray, px: np.ndarray = idx) -> np.ndarray:
        return window_mean(x, px, (H, W), window)[idx]

    n = unit_normals(coef[idx])  # (detected, 3)
    F = coef.shape[1]
    q, gu_f, eta_d = np.zeros((idx.size, F)), np.zeros((idx.size, F)), np.zeros(idx.size)
    active = list(range(nd))  # the widths scanned (a later pass: those around the ones chosen before)
    di = np.zeros(idx.size, np.int64)
    for it in range(passes):
        if it:
            # the base corrected for the highlights' tails has better normals than the one the lobe was
            # centred on (a tilt of 0.7 deg broadens the chosen lobe by 20%): fitted again around them
            n = unit_normals(coef[idx] + (q - eta_d[:, None] * gu_f))
            if idx.size:
                active = list(range(max(0, int(di.min()) - 2), min(nd, int(di.max()) + 3)))
        e0s, a_x, cc_x = scan_widths(s, idx[sub], n[sub], grid, active)
        E0 = pool(e0s, idx[sub])
        perr = np.full((nd, idx.size), np.inf)
        for k in active:
            A, C = pool(a_x[k], idx[sub]), pool(cc_x[k], idx[sub])
            et = pooled_eta(A, C, lam_sub)
            perr[k] = E0 - 2 * et * A + et * et * C
        di, d_px = pick_widths(perr, grid)
        q, e0, a_f, cc_f, gu_f = fit_widths(s, idx, n, d_px)
        A, C = pool(a_f), pool(cc_f)
        eta_d = pooled_eta(A, C, lam)
    if refine_normals and idx.size:
        dk_d = q - eta_d[:, None] * gu_f
        n = refine_normals_by_highlight(s, idx, n, coef[idx, :3] + dk_d[:, :3], eta_d, d_px, dk_d)
        q, e0, a_f, cc_f, gu_f = fit_widths(s, idx, n, d_px)
        A, C = pool(a_f), pool(cc_f)
        eta_d = pooled_eta(A, C, lam)
    return n, d_px, (q, e0, a_f, cc_f, gu_f), eta_d


def fit_microfacet(
    residual: np.ndarray,
    lit: np.ndarray,
    visibility: np.ndarray,
    light_dirs: np.ndarray,
    base_coef: np.ndarray,
    features: np.ndarray,
    shape: str = "ggx",
    residual_rgb: np.ndarray | None = None,
    k_sigma: float = 6.0,
    window: int = 7,
    deltas: np.ndarray | None = None,
    image_noise: tuple[float, float] | None = None,
    record: dict[str, float] | None = None,
    passes: int = 2,
    fill: bool = True,
    refine_normals: bool = True,
    camera: tuple[float, float, float] | None = None,
    rows: np.ndarray | None = None,
    cols: np.ndarray | None = None,
    loo: bool = False,
) -> tuple[SpecularLobe, np.ndarray]:
    """A microfacet lobe around the surface normal, fitted jointly with a correction of the base.

    ``residual`` (N, H, W): the direct luminance less the shadowed base ``vis * (k . X)``; ``lit`` (N, H, W)
    bool; ``visibility`` (N, H, W) the shadow term ``vis``; ``base_coef`` (P, F) the lambertian base (its
    first three terms ``k``, along the normal) and ``features`` (N, F) its design at the lights.

    Per pixel the model is ``residual ~ vis (dk . X + eta D(n . h))`` over the lit samples, with ``D`` the
    ``shape``'s distribution (:func:`microfacet_falloff`, width ``delta``) of the angle between the normal
    ``n`` and the half vector ``h``: linear in the base correction ``dk`` and the peak ``eta``, ``dk``
    eliminated in closed form (Schur complement). A base fitted around the highlights has taken up part of
    their tails, which a lobe fitted to its residual alone would miss.

    The material -- width and peak -- is shared by the detected pixels of a ``window`` x ``window``
    neighbourhood (spatially coherent, while each pixel sees its highlight in one to three images at most):
    ``delta`` minimizes the error summed over them with the pooled ``eta``, refined between the values of the
    grid (:func:`microfacet_deltas`) by a parabola in ``log delta``. ``eta`` is the pooled MAP estimate under
    a prior of the scale of the largest highlight detected in the window, so a lobe the lights barely sample
    shrinks toward nothing instead of extrapolating without bound. Each pixel keeps its own normal and base
    correction. ``passes`` > 1: the fit is repeated around the normals of the corrected base, which the
    highlights' tails no longer bias (a tilt of 0.7 degrees broadens the chosen lobe by 20%). ``fill``:
    undetected pixels of the material (their highlight fell between the lights) take the window's material
    unless their samples contradict it. ``refine_normals``: each detected pixel's normal is refined by its
    highlight (MAP Gauss-Newton on the tilt, the lambertian fit's covariance as the prior). ``loo``: a
    detected pixel keeps its lobe only if the lobe fitted without its brightest sample predicts that
    sample (:func:`loo_supported`); off by default (``CbmConfig.spec_loo``): on the simulator's cloth, whose
    material has a lobe everywhere, it refused 128 of 16327 lobes and cost 0.4% held-out RMSE.

    Why around the normal: the peak direction of a highlight is the mirror direction of the view about the
    normal, and the normal is known from the diffuse shading under every light. Eq. 7's per-pixel peak,
    fitted from the few samples that show the highlight, is uncertain by a fraction of the light spacing,
    and the least-squares answer to an uncertain position is a blurred, lowered lobe at unseen lights.
    The view direction is ``v = (0, 0, 1)`` (a distant camera looking straight down) or, given ``camera``
    (column, row, height in pixels: :func:`view_dirs`), the direction to it from each pixel, whose image
    row and column are ``rows`` (default ``0..H-1``) and ``cols``.

    Returns the lobe (``space="normal"``, ``mu`` the normal's ``(nx, ny)``) and ``dk`` (P, F), 0 where no
    highlight is detected; ``record`` receives the noise levels and ``fit_err``, the pooled squared error
    of the final fit summed over the detected pixels (what :func:`choose_lobe` compares).
    """
    N, H, W = np.shape(residual)
    P = H * W
    rows = np.arange(H) if rows is None else np.asarray(rows)
    cols = np.arange(W) if cols is None else np.asarray(cols)
    s = microfacet_samples(residual, lit, visibility, light_dirs, features, shape, camera, rows, cols)
    grid = microfacet_deltas(light_dirs) if deltas is None else np.asarray(deltas, dtype=np.float32)
    # detection as fit_specular's on the same residual and weights (so a tiled fit can replay the noise levels
    # recorded with it on the image's sample)
    _, rc, sigma, peak, present, sig = _detect(s.R.reshape(N, H, W), (s.V * s.lit).reshape(N, H, W), k_sigma,
                                               image_noise, record)
    coef = finite(np.asarray(base_coef, np.float64).reshape(P, -1))
    idx = np.flatnonzero(present)
    nd = len(grid)
    # the width is chosen on window sums, so half the pixels (a checkerboard) give them as well as all do:
    # the scan over the width grid runs on those, the fits at the chosen width on every pixel
    pr_, pc_ = np.divmod(idx + (0 if rows.size == 0 else int(rows[0])) * W, W)
    sub = np.flatnonzero((pr_ + pc_) % 2 == 0) if idx.size > SCAN_ALL_BELOW else np.arange(idx.size)
    tau = ndimage.maximum_filter(np.where(present, peak, 0.0).reshape(H, W), size=window, mode="nearest").ravel()
    sigma2 = sigma.astype(np.float64) ** 2
    lam = eta_prior(sigma2[idx], idx, idx, tau, (H, W), window)
    lam_sub = eta_prior(sigma2[idx[sub]], idx[sub], idx, tau, (H, W), window)

    n, d_px, (q, e0, a_f, cc_f, gu_f), eta_d = fit_material(s, coef, idx, sub, grid, lam, lam_sub, passes,
                                                            refine_normals, window)
    A, C = (window_mean(x, idx, (H, W), window)[idx] for x in (a_f, cc_f))
    F = coef.shape[1]
    if record is not None:
        E0 = window_mean(e0, idx, (H, W), window)[idx]
        record["fit_err"] = float((E0 - 2 * eta_d * A + eta_d * eta_d * C).sum()) if idx.size else 0.0
    eta = np.zeros(P, np.float32)
    eta[idx] = eta_d
    dk = np.zeros((P, F), np.float32)
    dk[idx] = q - eta_d[:, None] * gu_f
    delta = np.full(P, grid[nd // 2], np.float32)
    delta[idx] = d_px
    normals = unit_normals(coef)
    normals[idx] = n
    refused = np.zeros(P, bool)
    if loo and idx.size:  # a lobe the rest of the data do not predict at its own peak is refused
        ok = loo_supported(s, idx, n, d_px, dk[idx], A, C, lam, window)
        refused[idx[~ok]] = True
        present &= ~refused
        if record is not None:
            record["loo_refused"] = float((~ok).sum())
    present = present & (eta > 0)
    dk[~present] = 0.0
    eta[~present] = 0.0
    if fill and idx.size:
        sel, eta_s, delta_s, dk_s = fill_undetected(s, idx, present, a_f, cc_f, d_px, sigma, tau, normals, window)
        keep = ~refused[sel]  # a refused lobe is not filled back in from its neighbours
        sel, eta_s, delta_s, dk_s = sel[keep], eta_s[keep], delta_s[keep], dk_s[keep]
        eta[sel], delta[sel], dk[sel], present[sel] = eta_s, delta_s, dk_s, True
    lobe = SpecularLobe(mu=normals[:, :2].astype(np.float32).reshape(H, W, 2), eta=eta.reshape(H, W),
                        delta=delta.reshape(H, W), tint=_tint(residual_rgb, sig, rc, H, W),
                        present=present.reshape(H, W), shape=shape, space="normal",
                        camera=None if s.views is None else camera, row0=int(rows[0]) if len(rows) else 0)
    return lobe, dk


BLOCK = 2048  # pixels a microfacet step works on at once (its (lights, pixels) temporaries follow it)
SCAN_ALL_BELOW = 2048  # fewer detected pixels than this: the width grid is scanned on all of them
GN_STEPS = 2  # Gauss-Newton steps of the normal refinement (1: random-light glossy RMSE +17%)

# camera heights (in image widths) a lobe's view is chosen from: distant, then nearer
CAMERA_WIDTHS = (np.inf, 16.0, 8.0, 4.0, 2.0, 1.0)


def choose_lobe(residual: np.ndarray, lit: np.ndarray, visibility: np.ndarray, light_dirs: np.ndarray,
                base_coef: np.ndarray, features: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                image_shape: tuple[int, int], shape: str = "auto", camera_widths: float | None = None,
                image_noise: tuple[float, float] | None = None) -> tuple[str, float]:
    """The distribution and the camera of a microfacet lobe, by the pooled training error of
    :func:`fit_microfacet` (one pass) on a sample of the image: ``residual`` etc. as there, at image ``rows``
    x ``cols`` of an image of ``image_shape`` (H, W). ``shape``: "auto" (each of :data:`TAILS`) or the one
    to keep; ``camera_widths``: None (the heights :data:`CAMERA_WIDTHS` above the image centre, in image
    widths, inf distant, the best refined by a parabola in log height) or the one to keep.
    Returns the distribution and the camera height in image widths (inf: distant), the camera above the
    image centre.

    One scalar for the whole image, chosen among few candidates: where the view direction varies across the
    image (a camera two widths above the sample sees it from up to 14 degrees off vertical) the mirror
    direction moves with it, and a lobe placed for a distant camera misses the highlights of the corners
    (held-out glossy RMSE 4.3 against 0.67 with the camera known); the tails of the distribution decide the
    peak extrapolated from the samples that only met the flank (a Beckmann surface fitted with GGX: 2.6
    against 1.0)."""
    shapes = tuple(TAILS) if shape == "auto" else (shape,)
    heights = list(CAMERA_WIDTHS) if camera_widths is None else [camera_widths]

    def cam(h: float) -> tuple[float, float, float] | None:
        return camera_above_centre(h, image_shape)

    coarse = microfacet_deltas(light_dirs, MICROFACET_STEPS // 2)  # every other width: a ranking only

    def err(shape: str, h: float) -> float:
        rec: dict[str, float] = {}
        fit_microfacet(residual, lit, visibility, light_dirs, base_coef, features, shape=shape, passes=1,
                       fill=False, refine_normals=False, image_noise=image_noise, record=rec, camera=cam(h),
                       rows=rows, cols=cols, deltas=coarse)
        return rec["fit_err"]

    # the distribution for the first camera, the camera for that distribution, then the distribution again
    # for that camera (misplaced highlights favour the wrong tails: a near camera fitted as distant chose
    # Beckmann on a GGX surface)
    errs = {(sh, heights[0]): err(sh, heights[0]) for sh in shapes}
    shape = min(errs, key=lambda k: errs[k])[0]
    errs.update({(shape, h): err(shape, h) for h in heights[1:]})
    shape, h = min((k for k in errs if k[0] == shape), key=lambda k: errs[k])
    i = heights.index(h)
    if 0 < i < len(heights) - 1 and np.isfinite(heights[i - 1]):
        # a parabola through the neighbours, in log height (the heights are evenly spaced in it)
        xs = np.log([heights[i - 1], h, heights[i + 1]])
        e = np.array([errs[(shape, heights[i - 1])], errs[(shape, h)], errs[(shape, heights[i + 1])]])
        curv = e[0] - 2 * e[1] + e[2]
        if curv > 0:
            step = float(np.clip(0.5 * (e[0] - e[2]) / curv, -0.5, 0.5))
            h2 = float(np.exp(xs[1] + step * (xs[2] - xs[1])))
            errs[(shape, h2)] = err(shape, h2)
            if errs[(shape, h2)] < errs[(shape, h)]:
                h = h2
    errs.update({(sh, h): err(sh, h) for sh in shapes if (sh, h) not in errs})
    shape = min((k for k in errs if k[1] == h), key=lambda k: errs[k])[0]
    return shape, float(h)


def camera_above_centre(height_widths: float, image_shape: tuple[int, int]) -> tuple[float, float, float] | None:
    """The pinhole camera (column, row, height in pixels) ``height_widths`` image widths above the centre of
    an image of ``image_shape`` (H, W); None for a distant one (inf)."""
    H, W = image_shape
    if not np.isfinite(height_widths):
        return None
    return ((W - 1) / 2.0, (H - 1) / 2.0, float(height_widths) * W)


# ---- anisotropic lobes and the metal path ----------------------------------------------------------------
@dataclass(frozen=True)
class Anisotropy:
    """The image-wide anisotropy of a microfacet lobe: the squared slope roughness is ``delta * ratio``
    along the tangent ``t`` (the image direction at ``angle_deg`` from +x, projected onto the tangent plane
    of the normal) and ``delta / ratio`` across it (``b = n x t``); ``ratio`` 1 is isotropic. GGX with
    ``alpha_t / alpha_b = 4`` (brushed aluminium, alpha 0.4 / 0.1) is ``ratio`` 4 with the tangent along
    the wide axis (``delta`` is ``alpha^2 / 2``, so the two widths differ by ``ratio^2``). One pair for the
    image: a brushed material is brushed one way."""

    angle_deg: float = 0.0
    ratio: float = 1.0

    @property
    def isotropic(self) -> bool:
        return bool(self.ratio == 1.0)


def _frame(normals: np.ndarray, aniso: Anisotropy | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit normals (P, 3) and the tangent frame of :class:`Anisotropy` about them: ``t`` (the image
    direction at its angle, projected onto the tangent plane) and ``b = n x t``."""
    n = np.asarray(normals, np.float32)
    a = np.radians(0.0 if aniso is None else aniso.angle_deg)
    d = np.array([np.cos(a), np.sin(a), 0.0], np.float32)
    t = d[None] - (n @ d)[:, None] * n
    t /= np.maximum(np.linalg.norm(t, axis=-1, keepdims=True), 1e-12)
    return n, t, np.cross(n, t)


def _slopes2(along: np.ndarray, across: np.ndarray, c: np.ndarray, ratio: float) -> np.ndarray:
    """The anisotropic squared slope ``(along / c)^2 / ratio + (across / c)^2 ratio``."""
    return (np.square(along / c) / ratio + np.square(across / c) * ratio).astype(np.float32)


def lobe_slopes(light_dirs: np.ndarray, normals: np.ndarray, views: np.ndarray | None,
                aniso: Anisotropy | None) -> tuple[np.ndarray, np.ndarray]:
    """The (anisotropic) ``tan^2`` of the half vector about unit ``normals`` (P, 3) for lights (M, 3), and
    ``1 / c^4`` (both (M, P)), ``c = n . h``: ``tan^2 = sx^2 / ratio + sy^2 ratio`` with the half vector's
    slopes ``sx = (h . t) / c``, ``sy = (h . b) / c`` in the frame of :class:`Anisotropy`; the isotropic
    ``(1 - c^2) / c^2`` for None or ``ratio`` 1 (:func:`microfacet_falloff`'s argument)."""
    if aniso is None or aniso.isotropic:
        return _tan2_invc4(half_cosines(light_dirs, normals, views))
    t2, ic4, _, _ = _metal_geometry(light_dirs, normals, views, aniso)
    return t2, ic4


def _metal_geometry(light_dirs: np.ndarray, normals: np.ndarray, views: np.ndarray | None,
                    aniso: Anisotropy | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`lobe_slopes`' ``tan^2`` and ``1 / c^4`` (M, P), and ``alpha^2 tan^2 / (2 delta)`` of the light
    (M, P) and of the view (1, P) about the normal, which the masking-shadowing term reads
    (:func:`metal_lobe`)."""
    l = np.asarray(light_dirs, np.float32).reshape(-1, 3)
    l = l / np.maximum(np.linalg.norm(l, axis=-1, keepdims=True), 1e-12)
    n, t, b = _frame(normals, aniso)
    ratio = 1.0 if aniso is None else float(aniso.ratio)
    # h . x = (l . x + v . x) / |l + v| for x = n, t, b: (M, P) matrix products, no (M, P, 3) half vectors
    if views is None:
        inv = (1.0 / np.sqrt(np.maximum(2.0 + 2.0 * l[:, 2], 1e-12)))[:, None]
        vx = [x[:, 2][None] for x in (n, t, b)]
    else:
        inv = 1.0 / np.sqrt(np.maximum(2.0 + 2.0 * (l @ views.T), 1e-12))
        vx = [(views * x).sum(-1)[None] for x in (n, t, b)]
    lx = [l @ x.T for x in (n, t, b)]
    hn, ht, hb = ((a + v) * inv for a, v in zip(lx, vx, strict=True))
    c = np.clip(hn, 1e-3, 1.0)
    c2 = c * c
    # the masking's alpha^2 tan^2 multiplies by the roughness where the distribution divides by it
    a_l = _slopes2(lx[1], lx[2], np.clip(lx[0], 1e-3, 1.0), 1.0 / ratio)
    a_v = _slopes2(vx[1], vx[2], np.clip(vx[0], 1e-3, 1.0), 1.0 / ratio)
    return _slopes2(ht, hb, c, ratio), (1.0 / (c2 * c2)).astype(np.float32), a_l, a_v


def metal_lobe(light_dirs: np.ndarray, normals: np.ndarray, views: np.ndarray | None, aniso: Anisotropy | None,
               delta: np.ndarray | float, tail: float) -> np.ndarray:
    """A metal's lobe (M, P), 1 at the mirror direction seen head-on: the distribution
    (:func:`microfacet_falloff`, anisotropic by ``aniso``) times the height-correlated Smith masking-
    shadowing term ``(1 + Lambda(v)) / (1 + Lambda(l) + Lambda(v))`` with GGX's ``Lambda = (sqrt(1 +
    alpha^2 tan^2) - 1) / 2`` and ``alpha^2 = 2 delta`` in the anisotropic metric (Heitz 2014; used for
    Beckmann too). On a metal the lobe is all of the light, and at grazing light the masking takes a
    fifth of it at alpha 0.3: a lobe without it over-predicts the low lights."""
    return _metal_lobe(_metal_geometry(light_dirs, normals, views, aniso), delta, tail)


def _metal_lobe(geometry: tuple[np.ndarray, ...], delta: np.ndarray | float, tail: float) -> np.ndarray:
    """:func:`metal_lobe` from :func:`_metal_geometry`'s arrays (computed once for several widths)."""
    t2, ic4, a_l, a_v = geometry
    d2 = 2.0 * np.asarray(delta, np.float32)
    lam_l = 0.5 * (np.sqrt(1.0 + d2 * a_l) - 1.0)
    lam_v = 0.5 * (np.sqrt(1.0 + d2 * a_v) - 1.0)
    return _falloff_t2(t2, ic4, np.asarray(delta, np.float32), tail) * (1.0 + lam_v) / (1.0 + lam_l + lam_v)


@dataclass(frozen=True)
class MetalFit:
    """A lobe-only fit of D pixels (:func:`fit_metal`): unit ``normals`` (D, 3), peak ``eta``, width ``delta``,
    colour ``tint`` (D, C) and the squared error over the weighted samples ``err`` (D,) (float64)."""

    normals: np.ndarray
    eta: np.ndarray
    delta: np.ndarray
    tint: np.ndarray
    err: np.ndarray


METAL_TILT_STEPS = (0.06, 0.02, 0.007)  # tangent-plane steps (~3.4, 1.1, 0.4 deg) of the normal search
METAL_TILTS = 2  # offsets each side of the current normal at each step (a 5 x 5 grid)


def _tangent_frame(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    e1 = np.cross(n, np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(n, e1)


def _metal_errors(y: np.ndarray, wv: np.ndarray, yy: np.ndarray, lights: np.ndarray, m: np.ndarray,
                  views: np.ndarray | None, deltas: np.ndarray, tail: float, aniso: Anisotropy | None,
                  cap: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Squared error and least-squares peak (len(deltas), B) of the lobe around normals ``m`` (B, 3) for the
    weighted targets ``y`` (N, B) float64 (``wv`` (N, B): weight times shadow term, ``yy`` (B,) the weighted
    sum of y^2), the peak at most ``cap`` (B,)."""
    err = np.empty((len(deltas), m.shape[0]))
    eta = np.empty_like(err)
    geometry = _metal_geometry(lights, m, views, aniso)
    for k, dl in enumerate(deltas):
        # the sums in float64 of float64 operands: bitwise einsum(..., dtype=float64) of the float32 ones (a
        # float32 product is exact in float64), without einsum's buffered casts: 1.7x faster
        S = (wv * _metal_lobe(geometry, np.asarray(dl, np.float32), tail)).astype(np.float64)  # w vis D G
        sy = np.einsum("nb,nb->b", S, y)
        ss = np.maximum(np.einsum("nb,nb->b", S, S), 1e-12)
        et = np.clip(sy / ss, 0.0, cap)
        eta[k] = et
        err[k] = yy - 2 * et * sy + et * et * ss
    return err, eta


def _search_normals(y: np.ndarray, wv: np.ndarray, yy: np.ndarray, lights: np.ndarray, n0: np.ndarray,
                    views: np.ndarray | None, deltas: np.ndarray, tail: float, aniso: Anisotropy | None,
                    cap: np.ndarray, steps: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coarse-to-fine grid search of the normal (a (2 METAL_TILTS + 1)^2 grid in the tangent plane at each
    step) for each width: the best normals (len(deltas), B, 3), their errors and peaks (len(deltas), B)."""
    nd, B = len(deltas), n0.shape[0]
    y = np.asarray(y, np.float64)  # once for every candidate normal (_metal_errors' sums are float64)
    best_n = np.broadcast_to(n0, (nd, B, 3)).copy()
    best_e = np.full((nd, B), np.inf)
    best_eta = np.zeros((nd, B))
    offs = np.arange(-METAL_TILTS, METAL_TILTS + 1)
    for si, step in enumerate(steps):
        if si == 0:  # every width starts at n0: one geometry per candidate normal serves all widths
            e1, e2 = _tangent_frame(n0)
            for i in offs:
                for j in offs:
                    m = n0 + step * (i * e1 + j * e2)
                    m /= np.linalg.norm(m, axis=1, keepdims=True)
                    m[:, 2] = np.maximum(m[:, 2], 1e-3)
                    e, et = _metal_errors(y, wv, yy, lights, m, views, deltas, tail, aniso, cap)
                    better = e < best_e
                    best_e = np.where(better, e, best_e)
                    best_eta = np.where(better, et, best_eta)
                    best_n = np.where(better[..., None], m[None], best_n)
            continue
        centres = best_n.copy()
        for k in range(nd):  # each width around its own best normal so far
            e1, e2 = _tangent_frame(centres[k])
            for i in offs:
                for j in offs:
                    m = centres[k] + step * (i * e1 + j * e2)
                    m /= np.linalg.norm(m, axis=1, keepdims=True)
                    m[:, 2] = np.maximum(m[:, 2], 1e-3)
                    e, et = _metal_errors(y, wv, yy, lights, m, views, deltas[k : k + 1], tail, aniso, cap)
                    better = e[0] < best_e[k]
                    best_e[k] = np.where(better, e[0], best_e[k])
                    best_eta[k] = np.where(better, et[0], best_eta[k])
                    best_n[k] = np.where(better[:, None], m, best_n[k])
    return best_n, best_e, best_eta


def fit_metal(lum: np.ndarray, rgb: np.ndarray, weight: np.ndarray, visibility: np.ndarray | None,
              light_dirs: np.ndarray,
              hw: tuple[int, int], shape: str = "ggx", camera: tuple[float, float, float] | None = None,
              rows: np.ndarray | None = None, aniso: Anisotropy | None = None, deltas: np.ndarray | None = None,
              window: int = 7, pixels: np.ndarray | None = None) -> MetalFit:
    """A metal's direct light: a microfacet lobe alone (no diffuse base), its colour the material's.

    ``lum`` (N, P) direct luminance, ``rgb`` (N, P, C), ``weight`` (N, P) the samples that count (valid,
    light in front), ``visibility`` (N, P) the shadow term the lobe is multiplied by (None: 1), for an image band of
    ``hw`` (H, W) at image ``rows``; ``shape`` one of :data:`TAILS`, ``camera`` as :func:`view_dirs`,
    ``aniso`` the lobe's :class:`Anisotropy`. Per pixel ``lum ~ eta vis D(n, h)``.

    A metal has no lambertian shading to give the normal, so the highlight gives it: started at the
    half vector weighted by the squared brightness of each sample (the peak of a lobe the lights sample on
    several sides), refined by a coarse-to-fine grid search in the tangent plane
    (:data:`METAL_TILT_STEPS`), the peak ``eta`` in closed form at each candidate. The width is the
    material's, chosen from the grid (default :func:`microfacet_deltas`, its top doubled: a metal's lobe
    is all of its light, broad ones included) by the error pooled over a ``window`` neighbourhood, as
    :func:`fit_microfacet` does; the peak is at most the largest sample of that neighbourhood (a
    neighbour whose mirror direction met a light shows how high the material's highlights go).
    ``pixels``: the flat indices fitted (default all; the widths pooled over those alone); the result's
    arrays are of them, in that order.
    """
    N, P = lum.shape
    H, W = hw
    rows = np.arange(H) if rows is None else np.asarray(rows)
    if deltas is None:
        top = microfacet_deltas(light_dirs)[-1]
        grid = np.geomspace(MICROFACET_DELTA_MIN, 4.0 * float(top), MICROFACET_STEPS + 2).astype(np.float32)
    else:
        grid = np.asarray(deltas, np.float32)
    px = np.arange(P) if pixels is None else np.asarray(pixels)
    D = px.size
    tail = TAILS[shape]
    lights = np.asarray(light_dirs, np.float32).reshape(-1, 3)
    views = view_dirs(camera, rows, np.arange(W))
    views = None if views is None else views[px]
    w = np.clip(finite(np.asarray(weight, np.float32)[:, px]), 0.0, None)
    y = finite(np.asarray(lum, np.float32)[:, px]) * (w > 0)
    wv = w if visibility is None else (w * np.clip(finite(np.asarray(visibility, np.float32)[:, px]), 0.0, 1.0))
    wv = wv.astype(np.float32)
    yy = np.einsum("np,np,np->p", w, y, y, dtype=np.float64)
    peak = np.zeros(P)
    peak[px] = np.where(w > 0, y, 0.0).max(axis=0, initial=0.0)
    cap = ndimage.maximum_filter(peak.reshape(H, W), size=window, mode="nearest").ravel()[px].astype(np.float64)
    # start: the half vectors weighted by the squared brightness
    vv = np.broadcast_to(np.array([0.0, 0.0, 1.0], np.float32), (D, 3)) if views is None else views
    q = w * np.square(np.maximum(y, 0.0))
    hsum = np.zeros((D, 3))
    for j in range(N):
        h = lights[j][None] + vv
        hsum += q[j][:, None] * h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    hsum[:, 2] = np.where(np.linalg.norm(hsum, axis=1) > 0, hsum[:, 2], 1.0)
    n0 = (hsum / np.linalg.norm(hsum, axis=1, keepdims=True)).astype(np.float32)

    nd = len(grid)
    E = np.zeros((nd, D))
    Nn = np.zeros((nd, D, 3), np.float32)
    Et = np.zeros((nd, D))

    def coarse(b: slice) -> None:
        Nn[:, b], E[:, b], Et[:, b] = _search_normals(y[:, b], wv[:, b], yy[b], lights, n0[b],
                                                      None if views is None else views[b], grid, tail, aniso, cap[b],
                                                      METAL_TILT_STEPS[:1])

    parallel_map(coarse, _blocks(D))
    # the width is the material's: the least error summed over the fitted neighbours
    pooled = np.stack([window_mean(e, px, hw, window)[px] for e in E])
    di = np.argmin(pooled + 1e-3 * E, axis=0)
    delta = grid[di]
    n1 = np.take_along_axis(Nn, di[None, :, None], axis=0)[0]
    normals, err, eta = np.zeros((D, 3), np.float32), np.zeros(D), np.zeros(D)

    def fine(b: slice) -> None:
        nb, eb, tb = _search_normals(y[:, b], wv[:, b], yy[b], lights, n1[b], None if views is None else views[b],
                                     delta[b][None], tail, aniso, cap[b], METAL_TILT_STEPS)
        normals[b], err[b], eta[b] = nb[0], eb[0], tb[0]

    parallel_map(fine, _blocks(D))
    S = wv * metal_lobe(lights, normals, views, aniso, delta[None], tail)
    den = np.einsum("np,np->p", S, y, dtype=np.float64)
    num = np.einsum("np,npc->pc", S, np.nan_to_num(np.asarray(rgb, np.float32)[:, px]) * (w > 0)[..., None],
                    dtype=np.float64)
    C = num.shape[1]
    tint = np.where(den[:, None] > 1e-12, num / np.maximum(den, 1e-12)[:, None], np.ones(C))
    return MetalFit(normals, eta.astype(np.float32), delta.astype(np.float32),
                    np.clip(tint, 0.0, 10.0).astype(np.float32), err)


METAL_CANDIDATE_FRACTION = 0.02  # the dielectric fit's error over the pixel's energy above which a metal is tried
ANISO_ANGLES = (0.0, 45.0, 90.0, 135.0)
ANISO_RATIOS = (2.0, 4.0, 8.0)


def dielectric_errors(lum: np.ndarray, weight: np.ndarray, visibility: np.ndarray, base_kind: str, coef: np.ndarray,
                      lobe_fit: np.ndarray, light_dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per pixel (P,) the squared error of the dielectric model (shadowed base ``coef`` (P, F) of
    ``base_kind`` plus the lobe at the fit lights ``lobe_fit`` (N, P), shadowed as rendered) over the
    weighted samples, and the weighted energy of the data."""
    from cbm.direct_base import eval_base

    pred = np.asarray(visibility, np.float32) * eval_base(base_kind, coef, light_dirs).T + lobe_fit
    w = np.clip(finite(np.asarray(weight, np.float32)), 0.0, None)
    y = finite(np.asarray(lum, np.float32))
    return (np.einsum("np,np->p", w, np.square(y - pred), dtype=np.float64),
            np.einsum("np,np->p", w, np.square(y), dtype=np.float64))


def choose_anisotropy(lum: np.ndarray, rgb: np.ndarray, weight: np.ndarray, visibility: np.ndarray | None,
                      light_dirs: np.ndarray, hw: tuple[int, int], shape: str,
                      camera: tuple[float, float, float] | None, rows: np.ndarray,
                      pixels: np.ndarray | None = None) -> Anisotropy:
    """The image-wide :class:`Anisotropy` of the metal lobe, by the summed training error of
    :func:`fit_metal` (arguments as there, ``pixels`` those fitted) over the isotropic lobe and the angles
    :data:`ANISO_ANGLES` x the middle of :data:`ANISO_RATIOS`, then the ratios at the best angle, then the
    angle half a step each way at the best ratio. Two
    scalars for the whole image against 4 numbers a pixel: the training error does not overfit them."""

    def err(a: Anisotropy) -> float:
        return float(fit_metal(lum, rgb, weight, visibility, light_dirs, hw, shape, camera, rows, a,
                               pixels=pixels).err.sum())

    errs: dict[Anisotropy, float] = {}

    def best_of(cands: list[Anisotropy]) -> Anisotropy:
        for a in cands:
            if a not in errs:
                errs[a] = err(a)
        return min(errs, key=lambda a: errs[a])

    best = best_of([Anisotropy(), *(Anisotropy(ang, ANISO_RATIOS[1]) for ang in ANISO_ANGLES)])
    if not best.isotropic:  # the ratio at that angle, then the angle at that ratio
        best = best_of([Anisotropy(best.angle_deg, r) for r in ANISO_RATIOS])
        half = (ANISO_ANGLES[1] - ANISO_ANGLES[0]) / 2.0
        best = best_of([Anisotropy((best.angle_deg + d) % 180.0, best.ratio) for d in (-half, half)])
    return best


METAL_SAMPLE_PIXELS = 1024  # pixels (a strided grid) the anisotropy is chosen on
METAL_MIN_PIXELS = 64  # fewer metal pixels than this in a band: an isotropic lobe (too few to tell a direction)


METAL_SCREEN_MIN = 1 << 14  # metal candidates from which the search first runs on a sample of blocks
METAL_SCREEN_BLOCK = 16  # the sample's blocks (px), one in METAL_SCREEN_STRIDE^2 of the image's
METAL_SCREEN_STRIDE = 3


def metal_screen(cand: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The screen of :func:`with_metal`: the candidates (flat indices of the (H, W) mask ``cand``) in every
    :data:`METAL_SCREEN_STRIDE`-th block of :data:`METAL_SCREEN_BLOCK` px each way, and those of them whose
    whole ``window`` lies in their block. The metal fit and decision of a pixel read only its window (the
    pooled errors and widths, the peak cap), so the second set is decided on the sample as the search of all
    the candidates decides it. None where the image holds no such block interior."""
    H, W = cand.shape
    b, k, r = METAL_SCREEN_BLOCK, METAL_SCREEN_STRIDE, window // 2

    def axis(n: int) -> tuple[np.ndarray, np.ndarray]:
        i = np.arange(n)
        inside = (i // b) % k == k // 2
        return inside, inside & (i % b >= r) & (i % b < b - r)

    (rin, rcore), (cin, ccore) = axis(H), axis(W)
    sample = np.flatnonzero(cand & rin[:, None] & cin[None, :])
    core = np.flatnonzero(cand & rcore[:, None] & ccore[None, :])
    return (sample, core) if core.size else None


def with_metal(lobe: SpecularLobe, coef: np.ndarray, lum: np.ndarray, rgb: np.ndarray, weight: np.ndarray,
               visibility: np.ndarray, light_dirs: np.ndarray, base_kind: str,
               camera: tuple[float, float, float] | None, rows: np.ndarray, aniso: Anisotropy | None = None,
               window: int = 7) -> tuple[SpecularLobe, np.ndarray, Anisotropy | None]:
    """The metal path: pixels whose direct light a lobe alone (:func:`fit_metal`) explains better than the
    dielectric model (the base ``coef`` (P, F) of ``base_kind`` plus ``lobe``, :func:`fit_microfacet`'s),
    by the squared error over the weighted samples pooled over a ``window`` neighbourhood (a material is
    spatially coherent), get the metal lobe: base 0, normal from the highlight, colour the lobe's tint,
    fitted (and rendered, ``CbmModel.render_direct``) without the shadow term: the shadow models are built
    from the lambertian base's normals and labels, which a metal does not have (brushed: held-out RMSE 31.7
    with them, 14.3 without; coin 5.1 and 4.9).

    ``lum`` (N, P), ``rgb`` (N, P, C), ``weight`` (N, P) the samples that count, ``visibility`` (N, P) the
    shadow term, ``camera``/``rows`` as :func:`fit_microfacet`'s. Only pixels where the dielectric model
    misses more than :data:`METAL_CANDIDATE_FRACTION` of the data's energy are candidates (none: nothing
    is fitted). ``aniso``: the metal lobe's anisotropy, or None to choose it (:func:`choose_anisotropy`,
    on a strided sample of ~:data:`METAL_SAMPLE_PIXELS` pixels) where metal pixels are found.
    With :data:`METAL_SCREEN_MIN` candidates or more, the search first runs on a sample of blocks
    (:func:`metal_screen`, a ninth of the image): where no block interior turns out metal, the image gets no
    metal lobe and the rest is not searched (on real captures 90-100% of the pixels can be candidates, the
    search was two thirds of a fit, and it found a pixel or none); otherwise every candidate is searched, as
    without the screen. So a metal area that holds no block interior (under ~40 px across, between blocks)
    is missed when it is the image's only one.
    Returns the lobe (``metal`` set where chosen; unchanged if none), the base coefficients (0 at metal
    pixels) and the anisotropy used (None when no pixel is metal).
    """
    N, P = lum.shape
    H, W = lobe.eta.shape
    shape = lobe.shape
    lobe_fit = lobe.luminance(light_dirs).reshape(N, P) * visibility
    err_d, energy = dielectric_errors(lum, weight, visibility, base_kind, coef, lobe_fit, light_dirs)
    cand = err_d > METAL_CANDIDATE_FRACTION * energy
    if not cand.any():
        return lobe, coef, None
    px = np.flatnonzero(cand)

    def decide(a: Anisotropy | None, px: np.ndarray = px) -> tuple[MetalFit, np.ndarray]:
        f = fit_metal(lum, rgb, weight, None, light_dirs, (H, W), shape, camera, rows, a, window=window, pixels=px)
        metal = np.zeros(P, bool)
        metal[px] = (window_mean(f.err, px, (H, W), window)[px] < window_mean(err_d[px], px, (H, W), window)[px]) & (
            window_mean(np.ones(px.size), px, (H, W), window)[px] >= 0.5)
        full = MetalFit(np.zeros((P, 3), np.float32), np.zeros(P, np.float32), np.zeros(P, np.float32),
                        np.ones((P, rgb.shape[-1]), np.float32), np.zeros(P))
        for name in ("normals", "eta", "delta", "tint", "err"):
            getattr(full, name)[px] = getattr(f, name)
        return full, metal

    screen = metal_screen(cand.reshape(H, W), window) if px.size >= METAL_SCREEN_MIN else None
    if screen is not None and not decide(aniso or Anisotropy(), screen[0])[1][screen[1]].any():
        return lobe, coef, None  # no metal where the screen's blocks decide as the whole search would
    fit, metal = decide(aniso or Anisotropy())
    if not metal.any():
        return lobe, coef, None
    if aniso is None and metal.sum() >= METAL_MIN_PIXELS:
        k = max(1, math.ceil(math.sqrt(P / METAL_SAMPLE_PIXELS)))
        g = np.zeros((H, W), bool)
        g[::k, ::k] = True
        hk, wk = len(range(0, H, k)), len(range(0, W, k))
        sel = np.flatnonzero(g.ravel())
        on = np.flatnonzero(metal[sel])  # the sample's metal pixels, indices into the strided grid
        aniso = choose_anisotropy(lum[:, sel], rgb[:, sel], weight[:, sel], None, light_dirs,
                                  (hk, wk), shape, None if camera is None else (camera[0] / k, camera[1] / k,
                                                                                camera[2] / k),
                                  np.asarray(rows)[::k] / k, on if on.size else None)
        if not aniso.isotropic:
            fit, metal = decide(aniso)
    C = rgb.shape[-1]
    tint = np.ones((P, C), np.float32) if lobe.tint is None else lobe.tint.reshape(P, C).copy()
    tint[metal] = fit.tint[metal]
    mu = lobe.mu.reshape(P, 2).copy()
    mu[metal] = fit.normals[metal, :2]
    eta, delta = lobe.eta.ravel().copy(), lobe.delta.ravel().copy()
    eta[metal], delta[metal] = fit.eta[metal], fit.delta[metal]
    coef = np.array(coef, copy=True)
    coef[metal] = 0.0
    out = dataclasses.replace(lobe, mu=mu.reshape(H, W, 2), eta=eta.reshape(H, W), delta=delta.reshape(H, W),
                              tint=tint.reshape(H, W, C), present=(lobe.present.ravel() | metal).reshape(H, W),
                              metal=metal.reshape(H, W), aniso=aniso)
    return out, coef, aniso
