"""Cast-shadow models of the direct component: which pixels are lit for a light direction, and how much.

Three models, arrays in and arrays out (images ``(H, W)``, stacks ``(N, H, W)``, lights ``(N, 3)``):

- **Classification** (paper Sec. 2.1.2, Algorithm 1): per pixel a biquadratic boundary ``y(l) . a`` in
  ``y = [lu^2, lv^2, lu lv, lu, lv, 1]``, fitted by *one shared pseudo-inverse* on +-1 labels of the binarized
  direct images; lit where ``y . a > 0``, and a soft value in [0, 1) on the shadow side that falls with the
  distance to the boundary (:class:`ClassifierShadow`). 6 coefficients (+1 distance scale).
- **Interpolation** (paper Sec. 2.1.1, eqs. 1-3): render a new light from the two nearest captured direct
  images; pixels that keep their state are interpolated linearly (eq. 1), pixels that change state follow a
  sigmoid (eq. 2) centred at the transition point ``p_x`` (eq. 3) from neighbourhood shadow fractions taken
  over growing windows (:func:`interpolate_direct`). Stores the whole stack.
- **Horizon-logistic** (ours, :class:`LogisticShadow`): a calibrated probability of being lit,
  ``v(l) = sigmoid(w . f(l))``, with ``f = [el, 1, lu, lv, lu^2 - lv^2, 2 lu lv]``: the boundary
  ``el = h(az)`` is a horizon elevation that varies with azimuth as a 2nd-order Fourier series (the harmonics
  are multiplied by ``cos el`` powers so the feature map is continuous at the zenith), the weight on ``el``
  is the softness. It is fitted by batched Newton (IRLS) logistic regression on *soft* visibility targets
  (observed direct over the smooth base's prediction, so penumbrae and noise give fractional targets) with
  weights proportional to how much a visibility error costs (the base's brightness), an L2 prior that keeps
  the softness finite where the captured lights do not pin the boundary down, and optionally a spatial
  prior towards the neighbours' coefficients (shadow edges are spatially coherent). 6 coefficients.

The paper's feature set spans ``{lu^2+lv^2, lu^2-lv^2, lu lv, lu, lv, 1}``; ours replaces ``cos^2 el`` by
``el``. The main gain is not the features but the fit: least squares on +-1 labels places the boundary
badly when a pixel is lit in most images, and a hard boundary is maximally wrong in the gaps between
captured lights, where a calibrated probability minimizes the expected squared error.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from cbm import _kernels
from cbm.direct_base import finite, parallel_map, percentile_high

__all__ = [
    "biquadratic_features",
    "horizon_features",
    "shadow_features",
    "threshold_labels",
    "ratio_visibility",
    "ClassifierShadow",
    "fit_classifier",
    "LogisticShadow",
    "fit_logistic",
    "interpolate_direct",
    "LightResidual",
    "residual_kernel",
    "fit_light_residual",
]


def biquadratic_features(light_dirs: np.ndarray) -> np.ndarray:
    """Rows ``y_i = [lu^2, lv^2, lu lv, lu, lv, 1]`` (paper eq. 5) as ``(N, 6)`` float32."""
    l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
    lu, lv = l[:, 0], l[:, 1]
    return np.stack([lu * lu, lv * lv, lu * lv, lu, lv, np.ones_like(lu)], axis=1)


def horizon_features(light_dirs: np.ndarray) -> np.ndarray:
    """Rows ``[el, 1, lu, lv, lu^2 - lv^2, 2 lu lv]`` (elevation in radians) as ``(N, 6)`` float32.

    ``lu = cos el cos az`` etc., so the last four are the azimuthal harmonics ``cos az, sin az, cos 2az,
    sin 2az`` scaled by ``cos el`` and ``cos^2 el``: the boundary ``w . f = 0`` is ``el = h(az)``, a horizon.
    """
    l = np.asarray(light_dirs, dtype=np.float32).reshape(-1, 3)
    lu, lv, lz = l[:, 0], l[:, 1], l[:, 2]
    el = np.arcsin(np.clip(lz, -1.0, 1.0))
    return np.stack([el, np.ones_like(lu), lu, lv, lu * lu - lv * lv, 2 * lu * lv], axis=1).astype(
        np.float32
    )


def shadow_features(kind: str, light_dirs: np.ndarray) -> np.ndarray:
    if kind == "biquadratic":
        return biquadratic_features(light_dirs)
    if kind == "horizon":
        return horizon_features(light_dirs)
    raise ValueError(f"unknown shadow feature set {kind!r}; expected 'biquadratic' or 'horizon'")


def threshold_labels(direct_lum: np.ndarray, rel: float = 0.1, valid: np.ndarray | None = None,
                     bright: np.ndarray | None = None) -> np.ndarray:
    """The paper's binarization: lit where the direct luminance exceeds ``rel`` of the image's bright level.

    ``direct_lum`` (N, H, W) -> bool (N, H, W). The bright level is each image's 99th percentile over valid
    pixels, so one global threshold per image, as in the paper (shadows are near zero in the direct part);
    ``bright`` (N,) gives the levels instead (a tile of a tiled fit uses the whole image's).
    """
    d = finite(np.asarray(direct_lum, dtype=np.float32))
    if bright is None:
        bright = bright_levels(d, valid)
    lit = d > (rel * np.asarray(bright))[:, None, None]
    return lit if valid is None else lit & np.asarray(valid, dtype=bool)


def bright_levels(direct_lum: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Each image's 99th-percentile luminance over its valid pixels (N,) (0 for an all-invalid image)."""
    d = finite(np.asarray(direct_lum, dtype=np.float32))
    N = d.shape[0]
    flat = d.reshape(N, -1)
    if valid is not None:
        flat = np.where(valid.reshape(N, -1), flat, np.nan)
    hi: np.ndarray = np.zeros(N)
    if flat.size:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-invalid image: no threshold, all dark
            if valid is None:  # no NaN without a mask
                hi = np.array([percentile_high(row, 99) for row in flat], dtype=flat.dtype)
            else:
                hi = np.nan_to_num(np.nanpercentile(flat, 99, axis=1), nan=0.0)
    return hi


def ratio_visibility(obs: np.ndarray, pred: np.ndarray, floor: float) -> tuple[np.ndarray, np.ndarray]:
    """Soft visibility targets from the ratio observed / unshadowed prediction.

    ``obs`` and ``pred`` any equal shape -> ``(target in [0, 1], informative mask)``. A sample is informative
    only where the base predicts light above ``floor`` (where it predicts ~0, the light is behind the facet
    and the visibility is irrelevant to the render).
    """
    ok = pred > floor
    r = np.ones(np.broadcast_shapes(np.shape(obs), np.shape(pred)), np.result_type(obs, pred))
    np.divide(obs, pred, out=r, where=ok)
    r = finite(r, nan=1.0)
    return np.clip(r, 0.0, 1.0, out=r).astype(np.float32, copy=False), ok


# ---------------------------------------------------------------------------------------------------------
# Classification (Algorithm 1)


@dataclass(frozen=True)
class ClassifierShadow:
    """Per-pixel biquadratic shadow classifier: ``coef`` (H, W, 6), ``dist_scale`` (H, W) > 0."""

    coef: np.ndarray
    dist_scale: np.ndarray

    def score(self, light_dirs: np.ndarray) -> np.ndarray:
        """Signed distance to the boundary in feature space, (M, H, W); > 0 is lit."""
        Y = biquadratic_features(light_dirs)
        H, W, F = self.coef.shape
        a = self.coef.reshape(-1, F)
        norm = np.linalg.norm(a[:, :5], axis=1)
        s = (a @ Y.T) / np.maximum(norm, 1e-12)[:, None]
        return np.moveaxis(s.reshape(H, W, -1), -1, 0)

    def mask(self, light_dirs: np.ndarray, soft: bool = True) -> np.ndarray:
        """Shadow mask (M, H, W) in [0, 1]: 1 lit; shadow side 1 - d / d_scale (soft) or 0 (hard)."""
        s = self.score(light_dirs)
        if not soft:
            return (s > 0).astype(np.float32)
        m = np.where(s > 0, 1.0, np.clip(1.0 + s / self.dist_scale[None], 0.0, 1.0))
        return m.astype(np.float32)

    n_coefficients = 7


def fit_classifier(lit: np.ndarray, light_dirs: np.ndarray, valid: np.ndarray | None = None) -> ClassifierShadow:
    """Algorithm 1: ``Y a = b`` per pixel with ``b = +1`` lit / ``-1`` shadow, by one shared pseudo-inverse.

    ``lit`` bool (N, H, W). Invalid samples (``valid`` False) are set to the pixel's majority label, which
    keeps the shared pseudo-inverse (a per-pixel mask would need per-pixel solves). A single ring of lights
    makes the design rank-deficient; ``pinv`` then returns the minimum-norm boundary (finite).
    The distance scale is the largest training distance on the shadow side (the deepest observed shadow
    maps to 0), with the image median as fallback where a pixel was never in shadow.
    """
    lit = np.asarray(lit, dtype=bool)
    N, H, W = lit.shape
    Y = biquadratic_features(light_dirs).astype(np.float64)
    b = np.where(lit, 1.0, -1.0).reshape(N, -1)
    if valid is not None:
        v = np.asarray(valid, dtype=bool).reshape(N, -1)
        majority = np.where(np.sum(np.where(v, b, 0.0), axis=0) >= 0, 1.0, -1.0)
        b = np.where(v, b, majority[None])
    a = np.linalg.pinv(Y, rcond=1e-6) @ b  # (6, P)
    coef = a.T.astype(np.float32).reshape(H, W, 6)
    norm = np.linalg.norm(a[:5], axis=0)
    dist = (Y @ a) / np.maximum(norm, 1e-12)[None]
    shadow_d = np.where(dist < 0, -dist, 0.0).max(axis=0)
    pos = shadow_d[shadow_d > 0]
    fallback = float(np.median(pos)) if pos.size else 1.0
    scale = np.where(shadow_d > 0, shadow_d, fallback).astype(np.float32).reshape(H, W)
    return ClassifierShadow(coef=coef, dist_scale=np.maximum(scale, 1e-6))


# ---------------------------------------------------------------------------------------------------------
# Horizon-logistic (ours)


@dataclass(frozen=True)
class LogisticShadow:
    """Calibrated lit probability ``sigmoid(w . f(l))``: ``coef`` (H, W, 6), features ``features``."""

    coef: np.ndarray
    features: str = "horizon"

    def mask(self, light_dirs: np.ndarray) -> np.ndarray:
        X = shadow_features(self.features, light_dirs)
        H, W, F = self.coef.shape
        z = self.coef.reshape(-1, F) @ X.T
        v = _sigmoid(z)
        return np.moveaxis(v.reshape(H, W, -1), -1, 0).astype(np.float32)

    n_coefficients = 6


def _sigmoid(z: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``1 / (1 + exp(-z))`` as ``0.5 (1 + tanh(z / 2))`` (no overflow: tanh saturates); into ``out`` (may be
    ``z``) if given."""
    t = np.multiply(z, 0.5, out=out)
    np.tanh(t, out=t)
    t += 1.0
    t *= 0.5
    return t


def fit_logistic(
    target: np.ndarray,
    weight: np.ndarray,
    light_dirs: np.ndarray,
    features: str = "horizon",
    prior: float = 1e-2,
    spatial: float = 0.0,
    iterations: int = 12,
    tile: int = 16384,
) -> tuple[LogisticShadow, np.ndarray]:
    """Fit :class:`LogisticShadow` by batched IRLS on soft targets.

    ``target`` in [0, 1] and ``weight`` >= 0, both (N, H, W). ``prior`` is the L2 precision on all
    coefficients but the bias (relative to the total sample weight of a pixel, so it does not depend on N or
    on the image's brightness). ``spatial`` > 0 adds a Gaussian prior of that precision (same units) towards
    the mean coefficients of the 8 neighbours, updated every iteration (a Jacobi sweep of an MRF prior).

    Returns the model and a per-pixel reason code (H, W) uint8: 0 ok, 1 no informative samples (always
    lit), 2 never lit in any informative sample.
    """
    N, H, W = target.shape
    X = shadow_features(features, light_dirs).astype(np.float64)
    F = X.shape[1]
    y = np.nan_to_num(target.reshape(N, -1).T.astype(np.float64), nan=1.0)
    m = np.clip(np.nan_to_num(weight.reshape(N, -1).T.astype(np.float64)), 0.0, None)
    P = y.shape[0]
    tot = m.sum(axis=1)
    reason = np.zeros(P, dtype=np.uint8)
    reason[tot <= 0] = 1
    mean_y = np.where(tot > 0, (m * y).sum(axis=1) / np.maximum(tot, 1e-12), 1.0)
    reason[(tot > 0) & (mean_y < 1e-3)] = 2
    scale = np.maximum(tot, 1e-6)
    reg = np.full(F, prior)
    bias = 1 if features == "horizon" else 5  # index of the constant feature
    reg[bias] = 1e-6
    XX = np.einsum("nf,ng->nfg", X, X).reshape(N, F * F)
    w = np.zeros((P, F))
    # start from the pixel's mean lit rate: sensible even where nothing else is known
    w[:, bias] = np.log(np.clip(mean_y, 1e-3, 1 - 1e-3) / (1 - np.clip(mean_y, 1e-3, 1 - 1e-3)))
    w[tot <= 0, bias] = 6.0
    for _ in range(iterations):
        if spatial > 0:
            wimg = w.reshape(H, W, F)
            k = np.ones((3, 3, 1)) / 8.0
            k[1, 1, 0] = 0.0
            wmean = ndimage.convolve(wimg, k, mode="nearest").reshape(P, F)
        for s0 in range(0, P, tile):
            sl = slice(s0, min(P, s0 + tile))
            z = w[sl] @ X.T
            p = _sigmoid(z)
            g = (m[sl] * (p - y[sl])) @ X + scale[sl, None] * reg * w[sl]
            Hs = ((m[sl] * np.maximum(p * (1 - p), 1e-6)) @ XX).reshape(-1, F, F)
            Hs += (scale[sl, None] * reg)[:, :, None] * np.eye(F)[None]
            if spatial > 0:
                g += spatial * scale[sl, None] * (w[sl] - wmean[sl])
                Hs += (spatial * scale[sl])[:, None, None] * np.eye(F)[None]
            step = np.linalg.solve(Hs, g[..., None])[..., 0]
            w[sl] -= np.clip(step, -20.0, 20.0)
    w = np.nan_to_num(w)
    # nothing observed: no evidence of a shadow, so the default of an unshadowed pixel (always lit)
    w[tot <= 0] = 0.0
    w[tot <= 0, bias] = 6.0
    if features == "horizon":
        # lit probability must not fall as the light rises (height-field shadows are monotone in elevation)
        w[:, 0] = np.maximum(w[:, 0], 0.0)
    return LogisticShadow(coef=w.astype(np.float32).reshape(H, W, F), features=features), reason.reshape(H, W)


# ---------------------------------------------------------------------------------------------------------
# Interpolation (Sec. 2.1.1)

_WINDOWS = (3, 5, 9, 17, 33)


def _pick_pair(light_dirs: np.ndarray, p0: np.ndarray) -> tuple[int, int, float]:
    """Two captured lights around ``p0``: the nearest, and the nearest on the other side of ``p0``."""
    d = np.linalg.norm(light_dirs - p0[None], axis=1)
    order = np.argsort(d)
    i1 = int(order[0])
    if d[i1] < 1e-6 or len(order) == 1:
        return i1, i1, 0.0
    v1 = light_dirs[i1] - p0
    i2 = int(order[1])
    for j in order[1:]:
        if np.dot(light_dirs[j] - p0, v1) < 0:
            i2 = int(j)
            break
    seg = light_dirs[i2] - light_dirs[i1]
    t = float(np.clip(np.dot(p0 - light_dirs[i1], seg) / max(float(np.dot(seg, seg)), 1e-12), 0.0, 1.0))
    return i1, i2, t


def _neighbour_fraction(states: np.ndarray) -> np.ndarray:
    """Fractions (len(_WINDOWS), H, W) of True in growing square windows."""
    f = states.astype(np.float32)
    return np.stack([ndimage.uniform_filter(f, size=s, mode="nearest") for s in _WINDOWS])


def interpolate_direct(
    direct: np.ndarray,
    lit: np.ndarray,
    light_dirs: np.ndarray,
    new_dirs: np.ndarray,
    steepness: float = 12.0,
) -> np.ndarray:
    """Direct images (M, H, W, C) at ``new_dirs`` from the captured stack (paper Sec. 2.1.1).

    ``direct`` (N, H, W, C), ``lit`` bool (N, H, W). For each new light ``p0`` the pair ``p1, p2`` is chosen
    and ``p0`` is projected onto the segment (parameter ``t``). Pixels lit in both or shadowed in both are
    interpolated with eq. 1 (weights ``|D(p0, p2)|`` for ``L1``, ``|D(p0, p1)|`` for ``L2``). A pixel in shadow
    at ``p_s`` and lit at ``p_ns`` has its transition at ``t_x`` from eq. 3, with ``chi_s`` the fraction of its
    neighbours in shadow at ``p_s`` and ``chi_ns`` the fraction lit at ``p_ns``, taken over the smallest
    window (3, 5, 9, ...) where both are strictly between 0 and 1; its value follows the sigmoid of eq. 2
    with slope ``steepness`` per unit of segment.
    """
    direct = np.asarray(direct, dtype=np.float32)
    L = np.asarray(light_dirs, dtype=np.float64)
    out = []
    for p0 in np.asarray(new_dirs, dtype=np.float64).reshape(-1, 3):
        i1, i2, t = _pick_pair(L, p0)
        D1, D2 = direct[i1], direct[i2]
        if i1 == i2:
            out.append(D1.copy())
            continue
        w1 = np.linalg.norm(p0 - L[i1])  # omega_1 = |D(p0, p1)|
        w2 = np.linalg.norm(p0 - L[i2])
        lin = (w2 * D1 + w1 * D2) / max(w1 + w2, 1e-12)
        s1, s2 = ~lit[i1], ~lit[i2]
        fs1, fs2 = _neighbour_fraction(s1), _neighbour_fraction(s2)  # shadow fractions
        # case A: shadow at p1, lit at p2; case B: lit at p1, shadow at p2 (roles swapped)
        chi_s_a, chi_ns_a = fs1, 1.0 - fs2
        chi_s_b, chi_ns_b = fs2, 1.0 - fs1
        tx_a = _transition(chi_s_a, chi_ns_a)
        tx_b = _transition(chi_s_b, chi_ns_b)
        # eq 2/3 along the segment, oriented from the shadowed to the lit end
        sig_a = _sigmoid(steepness * (t - tx_a))  # p1 shadowed: 0 at p1 side, 1 at p2 side
        sig_b = _sigmoid(steepness * ((1.0 - t) - tx_b))
        val_a = D1 + (D2 - D1) * sig_a[..., None]
        val_b = D2 + (D1 - D2) * sig_b[..., None]
        a = (s1 & ~s2)[..., None]
        b = (~s1 & s2)[..., None]
        out.append(np.where(a, val_a, np.where(b, val_b, lin)))
    return np.stack(out).astype(np.float32)


def _transition(chi_s: np.ndarray, chi_ns: np.ndarray) -> np.ndarray:
    """Segment parameter of eq. 3, ``t_x = chi_s / (chi_ns + chi_s)``, from the first informative window."""
    ok = (chi_s > 0) & (chi_s < 1) & (chi_ns > 0) & (chi_ns < 1)
    first = np.argmax(ok, axis=0)
    any_ok = ok.any(axis=0)
    idx = np.where(any_ok, first, len(_WINDOWS) - 1)
    cs = np.take_along_axis(chi_s, idx[None], axis=0)[0]
    cn = np.take_along_axis(chi_ns, idx[None], axis=0)[0]
    den = cs + cn
    return np.where(den > 1e-6, cs / np.where(den > 1e-6, den, 1.0), 0.5)


# ---------------------------------------------------------------------------------------------------------
# Height-field horizon (ours): shadows cast by the surface the normals describe


def integrate_normals(normals: np.ndarray, min_nz: float = 0.1) -> np.ndarray:
    """Height field (H, W), in pixel units, whose gradient best matches the normals (H, W, 3).

    Least squares (Poisson) with Neumann boundaries, solved exactly by a DCT: no periodicity assumption
    (Frankot-Chellappa's FFT wraps the borders), O(HW log HW). Normals are x right, y up: ``dh/dx = -nx/nz``,
    ``dh/drow = +ny/nz`` (rows grow downward). ``nz`` is floored at ``min_nz`` (grazing facets would give
    unbounded slopes).
    """
    from scipy import fft

    n = finite(np.asarray(normals, dtype=np.float64))
    H, W = n.shape[:2]
    nz = np.maximum(n[..., 2], min_nz)
    p = -n[..., 0] / nz  # dh / dcol
    q = n[..., 1] / nz  # dh / drow
    gx = np.zeros((H, W))
    gy = np.zeros((H, W))
    gx[:, :-1] = 0.5 * (p[:, :-1] + p[:, 1:])  # forward differences live between pixels
    gy[:-1] = 0.5 * (q[:-1] + q[1:])
    div = np.zeros((H, W))
    div[:, :-1] += gx[:, :-1]
    div[:, 1:] -= gx[:, :-1]
    div[:-1] += gy[:-1]
    div[1:] -= gy[:-1]
    D = fft.dctn(div, norm="ortho")
    yy, xx = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    den = (2 * np.cos(np.pi * xx / W) - 2) + (2 * np.cos(np.pi * yy / H) - 2)
    den[0, 0] = 1.0
    Z = D / den
    Z[0, 0] = 0.0
    return fft.idctn(Z, norm="ortho").astype(np.float32)


def tan_horizon(height: np.ndarray, azimuth: float, min_elevation_deg: float = 5.0,
                rows: slice | np.ndarray | None = None) -> np.ndarray:
    """Tangent of the horizon elevation (H, W) seen from each pixel toward ``azimuth`` (radians, CCW from +x).

    ``max_t (h(p + t d) - h(p)) / t`` marched in image space (bilinear samples, steps of 1 px up to 16 px,
    then growing as t / 16: a far occluder's elevation changes slowly with t), up to the distance at which
    the height range can no longer rise above ``min_elevation_deg``.
    The tangent scales linearly with the height, so a height scale is applied without marching again.
    Outside the image the border height continues (no occluder there).

    ``rows`` (a slice or row indices) marches only those rows of the (whole) height field -- ``(len(rows), W)``,
    the same values as those rows of the full result: a row band of a tiled fit sees occluders beyond it.
    """
    h_all = np.asarray(height, dtype=np.float32)
    H_all, W = h_all.shape
    sel = np.arange(H_all)[rows] if rows is not None else None
    h = h_all if sel is None else h_all[sel]
    H = h.shape[0]
    dx, dy = np.cos(azimuth), -np.sin(azimuth)  # columns right, rows down
    span = float(h_all.max() - h_all.min()) if h_all.size else 0.0
    t_max = int(min(max(H_all, W), np.ceil(span / np.tan(np.radians(min_elevation_deg))) + 2))
    best = np.full((H, W), -1e3, np.float32)
    if t_max < 1 or H == 0:
        return best
    # the sample offset t * d is the same for every pixel, so bilinear sampling is four shifted views of
    # the edge-padded height with constant weights (no per-pixel gather). The march reaches t_max |dy| rows
    # and t_max |dx| columns away: the field is edge-padded by that much (+ 2 for the interpolation) on each
    # axis, and a band of rows takes only the rows it reaches (a band of a wide image: not the whole field
    # padded by up to its width on all sides); the samples are the same values
    pr = math.ceil(t_max * abs(dy)) + 2
    pc = math.ceil(t_max * abs(dx)) + 2
    if sel is not None and np.array_equal(sel, np.arange(sel[0], sel[0] + H)):  # a band of consecutive rows
        near = h_all[np.clip(np.arange(int(sel[0]) - pr, int(sel[0]) + H + pr), 0, H_all - 1)]
        _march(np.pad(near, ((0, 0), (pc, pc)), mode="edge"), pc, pr - pc, h, dx, dy, t_max, best)
    else:  # _march indexes rows as pad + rows: shifted by the row pad's excess over the column pad
        hp = np.pad(h_all, ((pr, pr), (pc, pc)), mode="edge")
        _march(hp, pc, pr - pc if sel is None else sel + (pr - pc), h, dx, dy, t_max, best)
    return best


# distance (px) beyond which the march samples the nearest pixel instead of interpolating
NEAREST_BEYOND = 32.0
# a field at least this large loads the compiled march (numba's import, 0.5 s, is ~15 numpy marches of 256^2)
KERNEL_MIN_PIXELS = 1 << 16


def _march(hp: np.ndarray, pad: int, rows: int | np.ndarray, h: np.ndarray, dx: float, dy: float, t_max: int,
           best: np.ndarray) -> None:
    """:func:`tan_horizon` into ``best`` of the rows ``rows`` (the first of a consecutive band, or scattered
    row indices) with heights ``h`` (rows, W), from the whole field edge-padded by ``pad`` (``hp``): compiled
    where numba is installed (:mod:`cbm._kernels`: the same values, bitwise), else :func:`_march_numpy`."""
    k = _kernels.kernels(load=h.size >= KERNEL_MIN_PIXELS)
    if k is None or h.size == 0:
        _march_numpy(hp, pad, rows, h, dx, dy, t_max, best)
        return
    row_idx = (np.arange(h.shape[0], dtype=np.int64) + rows if isinstance(rows, int)
               else np.asarray(rows, dtype=np.int64))
    k["march"](np.ascontiguousarray(hp, dtype=np.float32), np.ascontiguousarray(h, dtype=np.float32), row_idx,
               pad, *_march_steps(dx, dy, t_max), best)


def _march_steps(dx: float, dy: float, t_max: int) -> tuple[np.ndarray, ...]:
    """The steps of :func:`_march_numpy` as arrays, for the compiled march: per step whether it interpolates
    (``near``), its column and row offsets (floored where it interpolates, rounded where it takes the nearest
    pixel), and the float32 factors ``1 - fx, fx, 1 - fy, fy, 1 / t`` as the numpy code computes them."""
    near, ixs, iys, w = [], [], [], []
    t = 1.0
    while t <= t_max:
        ox, oy = t * dx, t * dy
        if t > NEAREST_BEYOND:
            ix, iy, fx, fy = round(ox), round(oy), np.float32(0.0), np.float32(0.0)
        else:
            ix, iy = math.floor(ox), math.floor(oy)
            fx, fy = np.float32(ox - ix), np.float32(oy - iy)
        near.append(t <= NEAREST_BEYOND)
        ixs.append(ix)
        iys.append(iy)
        w.append((1 - fx, fx, 1 - fy, fy, np.float32(1.0 / t)))
        t += max(1.0, math.floor(t / 16.0))
    f = np.array(w, dtype=np.float32).reshape(-1, 5)
    return (np.array(near, dtype=np.bool_), np.array(ixs, dtype=np.int64), np.array(iys, dtype=np.int64),
            *(np.ascontiguousarray(f[:, i]) for i in range(5)))


def _march_numpy(hp: np.ndarray, pad: int, rows: int | np.ndarray, h: np.ndarray, dx: float, dy: float,
                 t_max: int, best: np.ndarray) -> None:
    """:func:`_march` in whole-array numpy passes: the fallback, and the reference the kernel is tested on."""
    H, W = h.shape
    # a band: the horizontal interpolation of rows r0 + 1.. is that of rows r0.. one row on, done once on
    # H + 1 rows; scattered rows: the two rows each sample needs are gathered (the same arithmetic)
    hx = np.empty((H + 1, W), np.float32)
    hx2 = hx[1:] if isinstance(rows, int) else np.empty((H, W), np.float32)
    tmp = np.empty((H + 1, W), np.float32)
    s = np.empty((H, W), np.float32)
    t = 1.0
    while t <= t_max:
        ox, oy = t * dx, t * dy
        if t > NEAREST_BEYOND:
            # far samples: nearest pixel (a far occluder's elevation changes slowly with its position, and
            # the steps there are already pixels apart); 3 passes instead of 9
            c0, r0 = pad + round(ox), pad + round(oy)
            src = hp[r0 + rows : r0 + rows + H] if isinstance(rows, int) else hp[r0 + rows]
            np.subtract(src[:, c0 : c0 + W], h, out=s)
        else:
            ix, iy = math.floor(ox), math.floor(oy)
            fx, fy = np.float32(ox - ix), np.float32(oy - iy)
            c0 = pad + ix
            if isinstance(rows, int):
                r0 = pad + rows + iy
                _lerp_columns(hp[r0 : r0 + H + 1], c0, W, fx, hx, tmp)
            else:
                _lerp_columns(hp[pad + iy + rows], c0, W, fx, hx[:H], tmp[:H])
                _lerp_columns(hp[pad + iy + 1 + rows], c0, W, fx, hx2, tmp[:H])
            np.multiply(hx[:H], 1 - fy, out=s)
            np.multiply(hx2, fy, out=tmp[:H])
            s += tmp[:H]  # the bilinear sample
            s -= h
        s *= np.float32(1.0 / t)
        np.maximum(best, s, out=best)
        t += max(1.0, math.floor(t / 16.0))


def _lerp_columns(src: np.ndarray, c0: int, W: int, fx: np.float32, out: np.ndarray, tmp: np.ndarray) -> None:
    """``out = (1 - fx) src[:, c0:c0+W] + fx src[:, c0+1:c0+1+W]``."""
    np.multiply(src[:, c0 : c0 + W], 1 - fx, out=out)
    np.multiply(src[:, c0 + 1 : c0 + 1 + W], fx, out=tmp)
    out += tmp


def azimuth_elevation(light_dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    l = np.asarray(light_dirs, dtype=np.float64).reshape(-1, 3)
    return np.arctan2(l[:, 1], l[:, 0]), np.arcsin(np.clip(l[:, 2], -1.0, 1.0))


@dataclass(frozen=True)
class HeightShadow:
    """Cast shadows of a height field: ``v = sigmoid((el - horizon(az) - offset) / softness)``.

    ``height`` (H, W) in pixel units (integrated from the base's normals), ``offset`` (H, W) a per-pixel
    horizon correction (radians) fitted to the captured shadows; ``scale`` (global height scale) and
    ``softness`` (radians: the light's angular size plus label noise) are fitted image-wide.
    2 coefficients per pixel. Rendering marches the height field (non-local, like a horizon map lookup).
    """

    height: np.ndarray
    offset: np.ndarray
    scale: float
    softness: float
    _cache: dict[float, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def tan_horizon(self, azimuth: float) -> np.ndarray:
        """Unscaled horizon tangent toward ``azimuth`` (cached: renders revisit the fit azimuths)."""
        return self.tan_horizons([azimuth])[0]

    def tan_horizons(self, azimuths: Sequence[float] | np.ndarray) -> list[np.ndarray]:
        """:meth:`tan_horizon` for each azimuth; those not cached are marched on parallel threads."""
        first: dict[float, float] = {}  # cache key -> the azimuth marched for it
        for a in azimuths:
            first.setdefault(round(float(a), 9), float(a))
        todo = [k for k in first if k not in self._cache]
        fresh = dict(zip(todo, parallel_map(lambda k: tan_horizon(self.height, first[k]), todo), strict=True))
        out = [fresh[k] if k in fresh else self._cache[k] for k in (round(float(a), 9) for a in azimuths)]
        for k, v in fresh.items():
            if len(self._cache) >= 64:
                self._cache.pop(next(iter(self._cache)))
            self._cache[k] = v
        return out

    def horizon(self, light_dirs: np.ndarray) -> np.ndarray:
        """Horizon elevation (M, H, W) in radians, offset included."""
        az, _ = azimuth_elevation(light_dirs)
        out = np.empty((len(az), *self.height.shape), np.float32)
        for o, t in zip(out, self.tan_horizons(az), strict=True):  # into one array: no stack copy
            np.arctan(np.multiply(t, np.float32(self.scale), out=o), out=o)
            o += self.offset
        return out

    def mask(self, light_dirs: np.ndarray) -> np.ndarray:
        _, el = azimuth_elevation(light_dirs)
        # float32 throughout: the float64 elevations made the whole (M, H, W) sigmoid float64 (tanh ~5x slower)
        z = np.subtract(el.astype(np.float32)[:, None, None], self.horizon(light_dirs))
        z *= np.float32(1.0 / max(self.softness, 1e-4))
        return _sigmoid(z, out=z)

    n_coefficients = 2


SCALES = tuple(float(x) for x in np.round(np.arange(0.5, 3.05, 0.05), 3))
SOFTNESS_DEG = (0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0)
OFFSETS_DEG = tuple(float(x) for x in np.arange(-12.0, 12.1, 1.0))


def fit_height_shadow(
    normals: np.ndarray,
    target: np.ndarray,
    weight: np.ndarray,
    light_dirs: np.ndarray,
    scales: tuple[float, ...] = SCALES,
    softness_deg: tuple[float, ...] = SOFTNESS_DEG,
    offsets_deg: tuple[float, ...] = OFFSETS_DEG,
) -> HeightShadow:
    """Fit :class:`HeightShadow` to soft visibility targets (N, H, W) with weights (N, H, W).

    The height comes from the normals alone; the captured shadows then choose, by weighted squared error over
    the fit lights, an image-wide height scale and softness (normal estimates are biased in magnitude by
    specular and rough-surface effects), and per pixel a horizon offset (with a small tie-break toward 0, so
    a pixel with no shadow evidence keeps the geometric horizon). A tiled fit runs the same three steps
    apart: :func:`integrate_normals` once, :func:`fit_height_scalars` on a pixel sample, and
    :func:`fit_height_offsets` per tile.
    """
    height = integrate_normals(normals)
    N, H, W = target.shape
    az, el = azimuth_elevation(light_dirs)
    y, w = height_fit_weights(target, weight)
    model = HeightShadow(height=height, offset=np.zeros((H, W), np.float32), scale=1.0, softness=0.02)
    th = np.stack([t.ravel() for t in model.tan_horizons(az)])  # (N, P)
    # the two image-wide scalars from a fixed pixel subsample (enough for two numbers, and fast)
    sub = slice(None, None, max(1, th.shape[1] // 8000))
    s, soft = fit_height_scalars(th[:, sub], y[:, sub], w[:, sub], el, scales, softness_deg)
    off = fit_height_offsets(th, y, w, el, s, soft, offsets_deg).reshape(H, W)
    return HeightShadow(height=height, offset=off, scale=s, softness=soft, _cache=model._cache)


def height_fit_weights(target: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Targets and squared weights (N, P) float32 of the height-shadow fits, from (N, ...) arrays."""
    N = target.shape[0]
    y = finite(target.reshape(N, -1)).astype(np.float32, copy=False)
    w = np.clip(finite(weight.reshape(N, -1)), 0, None).astype(np.float32, copy=False)
    np.square(w, out=w)
    return y, w


def fit_height_scalars(th: np.ndarray, y: np.ndarray, w: np.ndarray, el: np.ndarray,
                       scales: tuple[float, ...] = SCALES,
                       softness_deg: tuple[float, ...] = SOFTNESS_DEG) -> tuple[float, float]:
    """Image-wide (height scale, softness in radians) by weighted squared error over a grid, from unscaled
    horizon tangents ``th``, targets ``y`` and squared weights ``w`` (N, S) of a pixel sample, at light
    elevations ``el`` (N,) (offsets 0)."""
    y_s, w_s = np.ascontiguousarray(y), np.ascontiguousarray(w)

    def grid_errors(s: float) -> list[float]:  # error of each softness at height scale s
        # the sigmoid in float32, the precision of the error it feeds (float64's tanh is 5x slower: the grid's
        # 408 passes over the sample were most of a small image's CBM fit)
        v = np.empty(y_s.shape, np.float32)
        rel_s = (el[:, None] - np.arctan(s * th)).astype(np.float32)
        out = []
        for sd in softness_deg:
            _sigmoid(np.divide(rel_s, np.float32(np.radians(sd)), out=v), out=v)
            v -= y_s
            np.square(v, out=v)
            v *= w_s
            out.append(float(v.sum()))
        return out

    best = (np.inf, 1.0, 0.02)
    for s, errors in zip(scales, parallel_map(grid_errors, scales), strict=True):
        for sd, e in zip(softness_deg, errors, strict=True):
            if e < best[0]:
                best = (e, float(s), float(np.radians(sd)))
    return best[1], best[2]


def fit_height_offsets(th: np.ndarray, y: np.ndarray, w: np.ndarray, el: np.ndarray, scale: float,
                       softness: float, offsets_deg: tuple[float, ...] = OFFSETS_DEG) -> np.ndarray:
    """Per-pixel horizon offsets (P,) float32 in radians, coarse to fine over the grid ``offsets_deg`` (the
    error is close to unimodal in the offset), from unscaled tangents ``th``, targets ``y`` and squared
    weights ``w`` (N, P), at the image-wide ``scale`` and ``softness``."""
    rel = np.arctan(np.float32(scale) * th)
    np.subtract(np.asarray(el, np.float32)[:, None], rel, out=rel)
    inv_soft = np.float32(1.0 / softness)
    offs = np.radians(np.asarray(offsets_deg, dtype=np.float32))
    step = max(1, len(offs) // 6)
    centre = len(offs) // 2
    P = rel.shape[1]
    block = 4096  # pixels at a time: the (N, block) temporaries stay in cache
    blocks = [slice(c0, min(P, c0 + block)) for c0 in range(0, P, block)]

    # tie-break toward 0, in each pixel's own error units (its total weight): no image-wide mean, so a tile's
    # offsets are those of the whole image
    tie = 1e-6 * (w.sum(axis=0, dtype=np.float32) + np.float32(1e-12))

    def err(o: np.ndarray) -> np.ndarray:  # o (P,) -> (P,), with the tie-break
        e = np.empty(P, np.float32)

        def err_block(c: slice) -> None:
            t = np.subtract(rel[:, c], o[None, c])
            t *= inv_soft
            _sigmoid(t, out=t)
            t -= y[:, c]
            np.square(t, out=t)
            t *= w[:, c]
            t.sum(0, out=e[c])

        parallel_map(err_block, blocks)
        return e + tie * np.abs(o)

    coarse = np.unique(np.r_[np.arange(centre % step, len(offs), step), centre])
    ec = np.stack([err(np.full(P, offs[i], np.float32)) for i in coarse])
    best_i = coarse[np.argmin(ec, axis=0)]
    fine = np.arange(-(step - 1), step)
    cand = np.clip(best_i[None] + fine[:, None], 0, len(offs) - 1)
    # the coarse winner's own error is known already (the same per-pixel sums): not evaluated again
    ef = np.stack([ec.min(axis=0) if f == 0 else err(offs[c]) for f, c in zip(fine, cand, strict=True)])
    return offs[np.take_along_axis(cand, np.argmin(ef, axis=0)[None], 0)[0]].astype(np.float32)


def height_visibility(th: np.ndarray, offset: np.ndarray, el: np.ndarray, scale: float,
                      softness: float) -> np.ndarray:
    """:meth:`HeightShadow.mask` from unscaled tangents ``th`` (N, P) and offsets (P,): (N, P) float32."""
    hor = np.arctan(float(scale) * th)  # the same operations, in the same precision, as the mask
    hor += offset.reshape(1, -1)
    z = np.asarray(el, np.float64)[:, None] - hor
    z /= max(softness, 1e-4)
    return _sigmoid(z, out=z).astype(np.float32)


# ---------------------------------------------------------------------------------------------------------
# The captured shadows' residual, interpolated between the captured lights (ours)


@dataclass(frozen=True, eq=False)
class LightResidual:
    """What a shadow model got wrong at the captured lights, carried to new lights by a kernel in light direction.

    ``residual`` (H, W, N) float16: the soft visibility target minus the model's visibility at each captured
    light ``light_dirs`` (N, 3). A new light ``l`` gets ``sum_i k_i r_i / (sum_i k_i + floor)`` with
    ``k_i = g_i exp(-(del_el / width_el)^2 / 2 - (del_az cos el / width_az)^2 / 2)`` (elevation and azimuth
    differences to ``l_i``, the azimuth's scaled by the cosine of the mean elevation; ``g_i`` the gate of
    :meth:`apply`): near a captured light its
    residual, far from all of them (``floor`` is the kernel at one light spacing) a fading one. The kernel is
    narrower in elevation than in azimuth: a pixel's visibility is a function of the light's elevation above a
    horizon that changes slowly with azimuth. N numbers per pixel.

    Why: at pixel scale the visibility is fractional (a pixel's footprint is partly lit) and where the surface
    is not a height field (overhangs, undercuts, pores) the horizons are wrong; both errors are seen at the
    captured lights, and they change little over the few degrees between a new light and its nearest captured
    one (docs/decisions/hard-geometry.md).
    """

    residual: np.ndarray
    light_dirs: np.ndarray
    width_el: float
    width_az: float
    floor: float
    gate: float = 0.3

    def kernel(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, N) float32 kernel values ``k_i`` of the captured lights for ``light_dirs`` (M, 3) (unnormalized)."""
        az, el = azimuth_elevation(light_dirs)
        az_i, el_i = azimuth_elevation(self.light_dirs)
        d_el = el[:, None] - el_i[None]
        d_az = np.angle(np.exp(1j * (az[:, None] - az_i[None]))) * np.cos(0.5 * (el[:, None] + el_i[None]))
        q = (d_el / max(self.width_el, 1e-6)) ** 2 + (d_az / max(self.width_az, 1e-6)) ** 2
        return np.exp(-0.5 * q).astype(np.float32)

    def apply(self, vis: np.ndarray, light_dirs: np.ndarray, vis_fit: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
        """``vis`` (M, H, W), the model's visibility at ``light_dirs`` (M, 3), corrected and clipped to [0, 1].

        ``vis_fit`` (N, H, W) is the model's own visibility at the captured lights: a captured light's residual
        is carried only as far as the model's visibility stays what it was there (a Gaussian gate of width
        ``gate`` on the difference), since where the model moves a shadow edge between the two lights the
        residual belongs to the old edge, not to the new one."""
        H, W, N = self.residual.shape
        P = H * W
        k = self.kernel(light_dirs)  # (M, N)
        v = np.asarray(vis, np.float32).reshape(len(k), P)
        vf = np.asarray(vis_fit, np.float32).reshape(N, P)
        r = self.residual.reshape(P, N)
        out = v.copy()
        inv_gate = np.float32(1.0 / max(self.gate, 1e-6))
        for c0 in range(0, P, chunk):
            sl = slice(c0, min(P, c0 + chunk))
            rc = r[sl].astype(np.float32)  # (p, N)
            vfc = vf[:, sl].T  # (p, N)
            for j in range(len(k)):
                g = (v[j, sl, None] - vfc) * inv_gate
                np.square(g, out=g)
                g *= np.float32(-0.5)
                np.exp(g, out=g)
                g *= k[j][None]
                out[j, sl] += (g * rc).sum(axis=1) / (g.sum(axis=1) + np.float32(self.floor))
        res = out.reshape(-1, H, W)
        return np.clip(res, 0.0, 1.0, out=res)

    @property
    def n_coefficients(self) -> int:
        return int(self.residual.shape[-1])


# the residual kernel's widths in elevation and in azimuth, in light spacings (residual_kernel)
RESIDUAL_WIDTH_EL = 0.24
RESIDUAL_WIDTH_AZ = 0.57


def residual_kernel(light_dirs: np.ndarray) -> tuple[float, float, float]:
    """The kernel of :class:`LightResidual` for a captured light set: ``(width_el, width_az, floor)``, radians.

    The widths are :data:`RESIDUAL_WIDTH_EL` and :data:`RESIDUAL_WIDTH_AZ` of the median angle between a
    captured light and its nearest neighbour (21 deg for 30 lights over 15-80 deg: 5 and 12 deg); the floor is
    the kernel's value one spacing away (at the widths' geometric mean). One light: a spacing of 25 deg.
    """
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    l = l / np.maximum(np.linalg.norm(l, axis=1, keepdims=True), 1e-12)
    if len(l) < 2:
        spacing = float(np.radians(25.0))
    else:
        ang = np.arccos(np.clip(l @ l.T, -1.0, 1.0))
        np.fill_diagonal(ang, np.inf)
        spacing = max(float(np.median(ang.min(axis=1))), 1e-3)
    w_el, w_az = RESIDUAL_WIDTH_EL * spacing, RESIDUAL_WIDTH_AZ * spacing
    return w_el, w_az, float(np.exp(-0.5 * spacing**2 / (w_el * w_az)))


def fit_light_residual(target: np.ndarray, vis: np.ndarray, weight: np.ndarray, light_dirs: np.ndarray,
                       shape: tuple[int, int]) -> LightResidual:
    """:class:`LightResidual` of a shadow model's visibility ``vis`` against soft targets ``target``, both (N, P).

    Samples with no weight (``weight`` (N, P) <= 0: invalid, or the base predicts no light there) say nothing
    about the visibility: their residual is 0.
    """
    H, W = shape
    r = np.where(np.asarray(weight) > 0, finite(np.asarray(target, np.float32) - np.asarray(vis, np.float32)), 0.0)
    w_el, w_az, floor = residual_kernel(light_dirs)
    res = np.ascontiguousarray(r.T.reshape(H, W, -1)).astype(np.float16)
    return LightResidual(residual=res, light_dirs=np.asarray(light_dirs, np.float32).reshape(-1, 3), width_el=w_el,
                         width_az=w_az, floor=floor)
