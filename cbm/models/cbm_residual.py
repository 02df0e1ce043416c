"""CBM completed by a residual component: the physical terms where they hold, the data where they do not.

    render(l) = out( phys(l) + r(l) ),   r(l) = sum_i alpha_i exp(-|l - l_i|^2 / eps^2)

per pixel and channel, with the fit lights l_i as centres (docs/decisions/cbm-residual.md):

1. **Physical part**: a CBM variant (``cbm-phys`` for separated input, ``cbm-rti`` for plain images) fitted as the
   registry fits it. ``response`` says which values it models on an sRGB input: ``"decoded"`` (linear
   radiance, the sRGB curve undone, as ``cbm-rti``) or ``"stored"`` (the stored values taken as linear, as
   ``cbm-rti@linear`` of :mod:`cbm.models.validated`; RealRTI's JPEGs hold nearly linear values).
2. **Residual** in ``space`` (``"encoded"``: the stored sRGB values, where the error is seen and the RTI
   baselines fit, the default for sRGB inputs; ``"linear"`` otherwise): ``r_i`` = the stored value at fit
   light i minus the physical part's value there, 0 at samples that are invalid (missing, not saturated:
   saturated samples are fitted in the encoded space, as ``cbm.fitspace`` does for the baselines).
3. **Kernel ridge, chosen by exact leave-one-out**: for each width ``eps`` (``EPS_FACTORS`` x the median
   nearest-light spacing) and smoothing ``lam`` (``LAMBDAS``; the kernel's diagonal is 1), ``alpha = (K + lam
   I)^-1 r``, one eigendecomposition of K per width shared by every pixel. The leave-one-out residual is
   exact in closed form, ``e = (I - H) r / (1 - diag H)`` with ``H = K (K + lam I)^-1``. Each pixel takes
   the (eps, lam), or **no residual at all**, whose squared LOO error (valid samples, all channels), box-
   filtered over ``(2 CHOICE_RADIUS + 1)^2`` pixels, is least: the residual is dropped where it does not
   predict unseen lights, so the model is no more than the data support. No trend: far from every fit light
   the residual decays to 0 and the physics alone renders, which is the point (a light between or beyond
   the samples gets the physics' shadow edge and highlight, corrected by what the neighbours saw).

``out`` is the decoding of the encoded value (clamped at 0, as :func:`cbm.fitspace.decode`) or, in the
linear space, the value clamped at 0. Renders are linear, as the registry's contract asks.

Registered as ``cbm`` (the product's CBM; physical part ``"auto"``: on separated input ``cbm-phys``, the height-
field shadows, or ``cbm-horizon``, per-pixel horizons, whichever predicts left-out lights better over the image,
:func:`resolve_physical`; ``cbm-rti`` on plain images), ``cbm-res`` (the same fit under its earlier name,
unlisted, so model files written as ``cbm-res`` load) and ``cbm-rti-res`` (physical part ``cbm-rti``).
A model file of the earlier ``cbm`` (the physical terms alone, kind ``cbm``) loads as that physical model
(:func:`_load`). Stores
the physical part's numbers plus ``N C + 1`` per pixel (alpha, the choice), like an RBF.

Model file: the physical part's arrays prefixed ``phys.`` (its meta in ``params.physical``), ``res.alpha``
(H, W, N, C) float32, ``res.choice`` (H, W) uint8 (0 = no residual, g >= 1: grid point g - 1 of
``params.grid``, the (eps, lam) pairs), ``res.centers`` (N, 3) (shared).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar, cast

import numpy as np
from scipy import ndimage

from cbm import _kernels
from cbm import models as registry
from cbm.data import FitInput, all_finite, nonfinite_pixels
from cbm.errors import InputError
from cbm.fitspace import decode, encode, fitted_values, resolve_saturated, resolve_space
from cbm.models import FittedModel, apply_intensities, check_light_dirs, register

__all__ = ["ResidualModel", "fit_residual_cbm", "add_residual", "resolve_response", "resolve_physical", "kind_response",
           "one_blas_thread", "KINDS",
           "alternatives_of", "residual_grid", "loo_kernel_ridge", "RESPONSES", "EPS_FACTORS", "LAMBDAS",
           "PHYSICAL_CANDIDATES"]

EPS_FACTORS = (0.5, 0.75, 1.0, 1.5, 2.5, 4.0)
LAMBDAS = (1e-3, 1e-2, 1e-1, 1.0)
CHOICE_RADIUS = 2
# an alternative to the physical model as fitted must predict left-out lights this much better (relative
# squared error, pooled) to replace it: with several alternatives, LOO alone picks among near-ties by noise
ALTERNATIVE_MARGIN = 0.1
RESPONSES = ("decoded", "stored", "auto")
UNAVAILABLE = 1e30  # the pooled LOO error of a choice a pixel may not take (finite: the box filter sums it)
LOO_BLOCK_PIXELS = 4096  # pixels per block of loo_kernel_ridge's products (see there)
PAIRS_KERNEL_VALUES = 1 << 23  # light pairs from which loo_kernel_ridge loads the compiled kernel
RESPONSE_SAMPLE_PIXELS = 16384  # pixels of the strided sample an "auto" response is chosen on
PREFIX = "phys."
# the options this module reads; everything else goes to the physical part's fit
OWN_OPTIONS = ("response", "space", "physical", "eps_factors", "lambdas", "choice_radius", "response_loo_rmse",
               "alternatives", "physical_loo_rmse", "whole_fit", "reference", "margin",
               "rbf_kernel")
# what ``physical="auto"`` (`cbm`) chooses between on separated input, image-wide, by the residual's LOO RMSE: the
# height-field shadows (right where the surface is a height field: cloth, gravel, the simulator) and per-pixel
# horizons fitted to the shadow observations (right where it is not: undercut pores), each with its shadow
# residual carried between the captured lights (docs/decisions/cbm-residual.md, "Mitsuba scenes")
PHYSICAL_CANDIDATES = ("cbm-phys", "cbm-horizon")
# the fit option through which prepare hands a whole-image fit it already made to the fit (small images: the
# physical part was chosen on the whole image)
WHOLE_FIT = "whole_fit"
# `cbm`'s alternatives: every one but the plane in (lx, ly), which no Mitsuba scene took (docs/decisions/
# cbm-residual.md) and which, where the lights leave a direction unobserved (one ring), extrapolates as a
# polynomial does instead of as the physics does
PHYSICAL_ONLY = "physical"


def _nearest_spacing(l: np.ndarray) -> float:
    d = np.sqrt(np.maximum(((l[:, None] - l[None]) ** 2).sum(-1), 0.0))
    np.fill_diagonal(d, np.inf)
    nn = d.min(axis=1)
    med = float(np.median(nn[np.isfinite(nn)])) if np.isfinite(nn).any() else 0.0
    return med if med > 1e-6 else 0.5


def _kernel(a: np.ndarray, b: np.ndarray, eps: float) -> np.ndarray:
    d2 = np.maximum(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1), 0.0)
    return np.exp(-d2 / (eps * eps))


def residual_grid(light_dirs: np.ndarray, eps_factors: tuple[float, ...] = EPS_FACTORS,
                  lambdas: tuple[float, ...] = LAMBDAS) -> list[tuple[float, float]]:
    """The (eps, lam) pairs the residual chooses between, for a fit light set: widths in units of the
    median nearest-light spacing (chord distance), so the grid follows the light set, not a scene."""
    h0 = _nearest_spacing(np.asarray(light_dirs, np.float64))
    return [(float(k * h0), float(lm)) for k in eps_factors for lm in lambdas]


def light_pairs(rc: np.ndarray, out: np.ndarray) -> None:
    """``out[t, b] = sum_ch rc[ch, k, b] rc[ch, l, b]`` (T, B) for the light pairs ``k <= l`` in order, from
    (C, N, B) float64 residuals: the channel passes that :func:`cbm._kernels` compiles (the same values)."""
    n_ch, n, _ = rc.shape
    t = 0
    for k in range(n):
        dst = out[t:t + n - k]
        np.multiply(rc[0, k:], rc[0, k], out=dst)
        for ch in range(1, n_ch):
            dst += rc[ch, k:] * rc[ch, k]
        t += n - k


def loo_kernel_ridge(light_dirs: np.ndarray, r: np.ndarray, grid: list[tuple[float, float]],
                     weight: np.ndarray | None = None, dtype: type = np.float32) -> tuple[np.ndarray, list[np.ndarray]]:
    """Exact leave-one-out errors of kernel ridge on the residuals ``r``, for every grid point.

    Parameters
    ----------
    light_dirs : (N, 3)
        The fit lights (the kernel's centres).
    r : (N, P, C)
        Residuals per light, pixel and channel.
    grid : list of (eps, lam)
        From :func:`residual_grid`.
    weight : (N, P), optional
        1 where a sample counts in the error (valid), 0 where not; default all.
    dtype : numpy float type
        Of the products over the pixels where some weight is not 1 (float32: half the time; the
        eigendecompositions, and the quadratic forms of the pixels whose weights are all 1, are float64).

    Returns
    -------
    sse : (1 + G, P) float64
        Sum over lights and channels of the squared LOO errors: row 0 for no residual (``r`` itself), row
        g + 1 for grid point g.
    solvers : list of (N, N) float64
        ``(K + lam I)^-1`` per grid point: ``alpha = solvers[g] @ r``.
    """
    l = np.asarray(light_dirs, np.float64)
    n, p, c = r.shape
    rr: np.ndarray = np.asarray(r, dtype).reshape(n, p * c)
    w: np.ndarray = np.ones((n, p), dtype) if weight is None else np.asarray(weight, dtype)
    # per grid point, from one eigendecomposition per width shared by all pixels: the LOO errors are
    # e = m @ (shrink * z), z = u^T r, m = u / diag(I - H) (I - H in the eigenbasis is diag(shrink)), i.e.
    # e = b r with b = diag(I - H)^-1 (I - H)
    solvers: list[np.ndarray] = []
    steps: list[tuple[int, np.ndarray, np.ndarray]] = []  # (width index, shrink[:, None], m) per grid point
    widths: list[np.ndarray] = []  # u^T per width, in ``dtype``
    forms: list[np.ndarray] = [np.eye(n)]  # b^T b per grid point (row 0: no residual, e = r)
    current: tuple[float, np.ndarray, np.ndarray] | None = None
    for eps, lam in grid:
        if current is None or current[0] != eps:
            s, u = np.linalg.eigh(_kernel(l, l, eps))
            s = np.maximum(s, 0.0)  # a Gaussian kernel is positive semi-definite; round-off below 0
            current = (eps, s, u)
            widths.append(u.T.astype(dtype))
        _, s, u = current
        shrink = lam / (s + lam)
        one_minus_h = (u * u) @ shrink  # diag(I - H) >= lam / (s_max + lam) > 0
        steps.append((len(widths) - 1, shrink.astype(dtype)[:, None], (u / one_minus_h[:, None]).astype(dtype)))
        solvers.append((u / (s + lam)) @ u.T)
        b = ((u * shrink) @ u.T) / one_minus_h[:, None]
        forms.append(b.T @ b)
    # where every light of a pixel counts (weight 1), its pooled error is the quadratic form r^T (b^T b) r:
    # one float64 product of the forms' upper triangles (1 + G, T) with the pixels' channel-summed products of
    # light pairs (T, pixels), T = n (n + 1) / 2, in place of a float32 product and a float64 square per grid
    # point. 2.5x less time, and closer to the exact errors (float32 products of float32 values are exact in
    # float64); elsewhere the weighted squares of the errors themselves
    iu = np.triu_indices(n)
    quad = np.array([f[iu] for f in forms])
    quad[:, iu[0] != iu[1]] *= 2.0
    full = np.ones(p, bool) if weight is None else (w == 1).all(axis=0)
    # pixels per product: 2048 (their pairs stay in cache: 1.25x 4096 at 30 lights), fewer where many lights
    # make the pairs large (at most 2^22 float64 values, 32 MB: 200 lights, 208 pixels)
    step = int(max(64, min(2048, (1 << 22) // len(iu[0]))))

    def pooled(e: np.ndarray, wk: np.ndarray) -> np.ndarray:
        # sum over lights and channels of w e^2 in float64, as channel passes (a float32 value's square is
        # exact in float64), ~3x faster than a three-operand einsum
        e3 = e.reshape(n, wk.shape[1], c)
        sq = np.square(e3[..., 0], dtype=np.float64)
        for k in range(1, c):
            sq += np.square(e3[..., k], dtype=np.float64)
        sq *= wk
        return sq.sum(axis=0)

    # the light pairs compiled where numba is loaded or the work repays its import (cbm._kernels: bitwise
    # the numpy passes, 2.6x: each pair written once instead of once per channel)
    fast = _kernels.kernels(load=p * len(iu[0]) >= PAIRS_KERNEL_VALUES)

    def quadratic(rk: np.ndarray) -> np.ndarray:  # (n, b, c) -> (1 + G, b)
        out = np.empty((len(quad), rk.shape[1]))
        for q0 in range(0, rk.shape[1], step):
            rc = np.asarray(rk[:, q0:q0 + step], np.float64).transpose(2, 0, 1).copy()  # (c, n, b)
            pairs = np.empty((len(iu[0]), rc.shape[2]))
            if fast is not None:
                fast["light_pairs"](rc, pairs)
            else:
                light_pairs(rc, pairs)
            np.matmul(quad, pairs, out=out[:, q0:q0 + step])
        return np.maximum(out, 0.0, out=out)  # (>= 0: round-off of a form that is positive semi-definite)

    def weighted(rk: np.ndarray, wk: np.ndarray) -> np.ndarray:  # (n, b * c), (n, b) -> (1 + G, b)
        out = np.empty((1 + len(grid), wk.shape[1]))
        out[0] = pooled(rk, wk)
        zs = [ut @ rk for ut in widths]
        for g, (wi, shrink_k, m) in enumerate(steps):
            out[g + 1] = pooled(m @ (shrink_k * zs[wi]), wk)
        return out

    # in blocks of pixels, so that each block's products and their squares stay in the CPU's cache: 2x
    # faster than whole-image passes. The blocks start at the input's first pixel, so a band fits alike
    # wherever it runs (a local tile, a Dask task); BLAS rounds a block's products like the whole's to 1e-7.
    sse = np.empty((1 + len(grid), p))
    r3 = np.asarray(r).reshape(n, p, c)
    for p0 in range(0, p, LOO_BLOCK_PIXELS):
        p1 = min(p, p0 + LOO_BLOCK_PIXELS)
        fk = full[p0:p1]
        if fk.all():
            sse[:, p0:p1] = quadratic(r3[:, p0:p1])
            continue
        if fk.any():
            sel = p0 + np.flatnonzero(fk)
            sse[:, sel] = quadratic(r3[:, sel])
            rest = p0 + np.flatnonzero(~fk)
            sse[:, rest] = weighted(np.ascontiguousarray(rr.reshape(n, p, c)[:, rest]).reshape(n, -1), w[:, rest])
        else:
            sse[:, p0:p1] = weighted(np.ascontiguousarray(rr[:, p0 * c:p1 * c]), w[:, p0:p1])
    return sse, solvers


@dataclass(frozen=True, eq=False)
class ResidualModel:
    """A physical model plus a per-pixel kernel residual (see the module docstring).

    physical : FittedModel
        The CBM part; with ``response="stored"`` it models the stored values taken as linear.
    centers : (N, 3) float32
        The fit lights.
    alpha : (H, W, N, C) float32
        Kernel weights (0 where the choice is no residual).
    choice : (H, W) uint8
        0 = no residual, g >= 1: ``grid[g - 1]``.
    grid : list of (eps, lam)
    response, space : str
    base : (H, W) uint8
        Per pixel, the index into ``alternatives`` of what the residual is added to (:func:`alternatives_of`).
    trend : (H, W, 3, C) float32
        The ``"trend"`` alternative's plane ``c0 + c1 lx + c2 ly`` per pixel (0 where another is chosen).
    """

    kind: str
    physical: FittedModel
    centers: np.ndarray
    alpha: np.ndarray
    choice: np.ndarray
    grid: list[tuple[float, float]]
    response: str = "decoded"
    space: str = "linear"
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    base: np.ndarray | None = None
    trend: np.ndarray | None = None
    alternatives: tuple[str, ...] = ("full",)
    _cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False)  # render layouts (residual)

    def physical_values(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, H, W, C) what the residual is added to, in the residual's space: per pixel, the physical part
        or the alternative of it that was chosen there."""
        l = check_light_dirs(light_dirs)
        if self.base is None:
            pre = _physical_renders(self.physical, l, ("full",), self.response, self.space)
            return pre["full"] if pre else alternative_values(self.physical, "full", l, self.response, self.space,
                                                               None)
        base = np.asarray(self.base)
        used = [(a, name, base == a) for a, name in enumerate(self.alternatives)]
        used = [u for u in used if u[2].any()]
        pre = _physical_renders(self.physical, l, [name for _, name, _ in used], self.response, self.space)
        out: np.ndarray | None = None
        for _, name, sel in used:
            v = pre[name] if name in pre else alternative_values(self.physical, name, l, self.response, self.space,
                                                                 self.trend)
            if out is None:
                out = np.array(v, np.float32, copy=None)
            else:  # in place (each v is a fresh render): no new (M, H, W, C) array per alternative
                np.copyto(out, v, where=sel[None, :, :, None])
        assert out is not None
        return out

    def residual(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, H, W, C) the residual component in its space."""
        l = check_light_dirs(light_dirs)
        h, w, n, c = self.alpha.shape
        centers = np.asarray(self.centers, np.float64)
        groups, order = self._residual_groups()
        z = np.empty((len(l), len(order) * c), np.float32)  # the pixels with a residual, group after group
        o = 0
        for eps, a_t in groups:
            k = _kernel(l, centers, eps).astype(np.float32)  # (M, N)
            z[:, o:o + a_t.shape[1]] = k @ a_t
            o += a_t.shape[1]
        out = np.zeros((len(l), h, w, c), np.float32)
        if len(order):  # back into image order: one scatter of whole pixels (one per group was slower)
            flat = out.reshape(len(l), h * w, c)
            flat[:, order] = z.reshape(len(l), len(order), c)
        return out

    def _residual_groups(self) -> tuple[list[tuple[float, np.ndarray]], np.ndarray]:
        """Per kernel width ``eps``, the weights of the pixels that chose it as (N, pixels * C) float32, the
        layout of one BLAS product per render; and those pixels' flat indices, group after group (cached:
        gathering and transposing the weights per render cost more than the product)."""
        cache = vars(self).setdefault("_cache", {})  # (an object unpickled from before the field: none)
        if "groups" not in cache:
            h, w, n, c = self.alpha.shape
            alpha = np.asarray(self.alpha).reshape(h * w, n, c)
            choice = np.asarray(self.choice).ravel()
            groups, order = [], []
            for eps in sorted({e for e, _ in self.grid}):
                codes = [g + 1 for g, (e, _) in enumerate(self.grid) if e == eps]
                idx = np.flatnonzero(np.isin(choice, codes))
                if len(idx):
                    groups.append((eps, np.ascontiguousarray(alpha[idx].transpose(1, 0, 2), np.float32).reshape(n, -1)))
                    order.append(idx)
            cache["groups"] = groups, np.concatenate(order) if order else np.zeros(0, np.intp)
        return cache["groups"]  # type: ignore[no-any-return]

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        lin = self._render_banded(l)
        if lin is None:  # a physical part that cbm_render does not render: whole images, term after term
            v = self._values_whole(l)
            lin = decode(v) if self.space == "encoded" else np.maximum(v, np.float32(0.0), out=v)
        return apply_intensities(lin, intensities, combine)

    def render_values(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, H, W, C) float32 physics + residual in the residual's space, not decoded (for ``space="encoded"``
        the stored sRGB values an 8-bit file holds, :func:`cbm.render.render_for_file`), not clamped."""
        l = check_light_dirs(light_dirs)
        v = self._render_banded(l, decoded=False)
        return self._values_whole(l) if v is None else v

    def _values_whole(self, l: np.ndarray) -> np.ndarray:
        v = np.asarray(self.physical_values(l), np.float32)
        v += self.residual(l)  # (a fresh array: in place, one pass less over the renders)
        return v

    def _render_banded(self, l: np.ndarray, decoded: bool = True) -> np.ndarray | None:
        """The render's linear values (M, H, W, C) computed in bands of whole rows that stay in cache, each band
        taken to the end (alternative per pixel, residual, decoding) before the next: :meth:`physical_values`
        (bitwise) + :meth:`residual` (to float32 rounding: BLAS products of other shapes), decoded (``decoded``
        False: not decoded nor clamped, :meth:`render_values`). None where the physical part is not a CBM
        that :mod:`cbm.models.cbm_render` renders."""
        from cbm.models import cbm_render
        from cbm.models.cbm import CbmModel

        phys = self.physical
        alts = self.alternatives if self.base is not None else ("full",)
        if not (isinstance(phys, CbmModel) and cbm_render.supported(phys)) or \
                not set(alts) <= {*cbm_render.ALTERNATIVES, "trend", "rbf"}:
            return None
        h, w, n, c = self.alpha.shape
        m = len(l)
        out = np.empty((m, h, w, c), np.float32)
        if m == 0:
            return out
        rows = max(1, cbm_render.MIN_BAND_PIXELS // max(1, w))
        bands = self._band_layout(rows)
        centers = np.asarray(self.centers, np.float64)
        kernels = [_kernel(l, centers, eps).astype(np.float32) for eps in bands.widths]
        base = None if self.base is None else np.asarray(self.base)
        index = {name: [a for a, x in enumerate(alts) if x == name] for name in ("no_lobe", "no_shadow")}
        planes = [a for a, x in enumerate(alts) if x in ("trend", "rbf")]
        feats = _trend_features(l).astype(np.float32)
        shadow = cbm_render.shadow_term(phys, l) if base is None or not np.isin(base, [
            a for a, x in enumerate(alts) if x not in ("full", "no_lobe")]).all() else None
        encode_physics = self.space == "encoded" and self.response == "decoded"
        z = np.empty(m * (rows * w + 1) * c, np.float32)  # the residual of a band, in the band's layout
        flat = out.reshape(m, h * w, c)
        for b, r0 in enumerate(range(0, h, rows)):
            r1 = min(h, r0 + rows)
            dst = out[:, r0:r1]
            bb = None if base is None else base[r0:r1]
            plane = None if bb is None or not planes else np.isin(bb, planes)
            if plane is None or not plane.all():
                masks = {k: (None if bb is None or not idx else np.isin(bb, idx)) for k, idx in index.items()}
                cbm_render.render_band(phys, l, r0, r1, shadow, dst, **masks)
                if not all_finite(dst):  # as apply_intensities cleans a part
                    np.nan_to_num(dst, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
                if encode_physics:
                    dst[...] = encode(dst)
            if plane is not None and plane.any():
                assert self.trend is not None
                pv = np.einsum("mk,hwkc->mhwc", feats, np.asarray(self.trend[r0:r1]), optimize=True)
                np.copyto(dst, pv, where=plane[None, :, :, None])
            bands.add_residual(b, kernels, flat[:, r0 * w:r1 * w], z)
            if not decoded:
                continue
            if self.space == "encoded":
                dst[...] = decode(dst)
            else:
                np.maximum(dst, np.float32(0.0), out=dst)
        return out

    def _band_layout(self, rows: int) -> _BandResidual:
        """The residual's weights laid out for bands of ``rows`` image rows (cached, one layout at a time)."""
        cache = vars(self).setdefault("_cache", {})  # (an object unpickled from before the field: none)
        got = cache.get("bands")
        if got is None or got.rows != rows:
            got = cache["bands"] = _BandResidual(self.alpha, self.choice, self.grid, rows)
        return got  # type: ignore[no-any-return]

    def arrays(self) -> dict[str, np.ndarray]:
        a = {PREFIX + k: v for k, v in self.physical.arrays().items()}
        a.update({"res.alpha": self.alpha, "res.choice": self.choice, "res.centers": self.centers})
        if self.base is not None:
            a["res.base"] = self.base
        if self.trend is not None:
            a["res.trend"] = self.trend
        return a

    def meta(self) -> dict[str, Any]:
        pm = self.physical.meta()
        n, c = self.alpha.shape[2:]
        inner_params = {k: v for k, v in pm.items() if k != "diagnostics"}
        return {
            "kind": self.kind,
            "params": {**self.params, "response": self.response, "space": self.space,
                       "grid": [list(x) for x in self.grid], "alternatives": list(self.alternatives),
                       "physical": inner_params},
            "diagnostics": {**self.diagnostics, "physical": pm.get("diagnostics", {})},
            "components": list(pm.get("components", [])) + ["residual"],
            "n_coefficients": int(pm.get("n_coefficients", 0)) + self._own_numbers(),
            "coefficient_breakdown": {**pm.get("coefficient_breakdown", {}), "residual": self._own_numbers()},
            "shared_arrays": [PREFIX + k for k in pm.get("shared_arrays", [])] + ["res.centers"],
            "optional_arrays": {PREFIX + k: v for k, v in pm.get("optional_arrays", {}).items()},
        }


    def _own_numbers(self) -> int:
        """Stored numbers per pixel of the residual part: alpha, the choice, the base and the trend."""
        n, c = self.alpha.shape[2:]
        return int(n * c + 1 + (self.base is not None) + (0 if self.trend is None else 3 * c))


LAYOUT_KERNEL_VALUES = 1 << 24  # residual weights from which _BandResidual loads the compiled gather


class _BandResidual:
    """The kernel residual's weights for a render in bands of ``rows`` image rows: per band, its pixels with a
    residual sorted by kernel width, their weights as one (N, pixels * C) float32 block (one BLAS product per
    width and band, on columns next to each other), and where each of the band's pixels finds its value in
    the products (the pixels without a residual: a row of zeros after them)."""

    def __init__(self, alpha: np.ndarray, choice: np.ndarray, grid: list[tuple[float, float]], rows: int) -> None:
        h, w, n, c = alpha.shape
        self.rows, self.c = rows, c
        self.widths = sorted({e for e, _ in grid})
        width_of = np.array([-1] + [self.widths.index(e) for e, _ in grid], np.intp)  # per choice code
        a = np.asarray(alpha).reshape(h * w, n, c)
        # the compiled gather (cbm._kernels; the same values) where the weights are float32 and many enough
        # to repay numba's import: 4-8x the numpy gather and transposing copy, 0.9 of a cold 1024^2 render's s
        fast = _kernels.kernels(load=a.size >= LAYOUT_KERNEL_VALUES) if a.dtype == np.float32 else None
        group = width_of[np.asarray(choice).ravel()]
        self.bands: list[tuple[np.ndarray, list[tuple[int, int, int]], np.ndarray | None]] = []
        for r0 in range(0, h, rows):
            p0, p1 = r0 * w, min(h, r0 + rows) * w
            g = group[p0:p1]
            order = np.argsort(np.where(g < 0, len(self.widths), g), kind="stable")
            counts = np.bincount(g[g >= 0], minlength=len(self.widths))
            k = int(counts.sum())
            if fast is not None:
                block = np.empty((n, k * c), np.float32)
                fast["gather_rows_t"](a, p0, order[:k].astype(np.int64, copy=False), block)
            else:
                block = np.ascontiguousarray(a[p0:p1][order[:k]].transpose(1, 0, 2), np.float32).reshape(n, k * c)
            ends = np.cumsum(counts)
            segs = [(i, int(e - cnt), int(e)) for i, (cnt, e) in enumerate(zip(counts, ends, strict=True)) if cnt]
            where = np.full(p1 - p0, k, np.intp)  # the zero row
            where[order[:k]] = np.arange(k)
            ident = k == p1 - p0 and bool((order == np.arange(p1 - p0)).all())
            self.bands.append((block, segs, None if ident else where))

    def add_residual(self, b: int, kernels: list[np.ndarray], dst: np.ndarray, z: np.ndarray) -> None:
        """``dst`` (M, h W, C), band ``b``'s values, += the residual at the lights whose kernels (M, N) per
        width are ``kernels``; ``z`` is scratch of at least M (pixels + 1) C float32."""
        block, segs, where = self.bands[b]
        if not segs:
            return
        m, c = len(dst), self.c
        k = block.shape[1] // c
        zz = z[:m * (k + 1) * c].reshape(m, (k + 1) * c)
        for i, s0, s1 in segs:
            np.matmul(kernels[i], block[:, s0 * c:s1 * c], out=zz[:, s0 * c:s1 * c])
        if where is None:
            dst += zz.reshape(m, k + 1, c)[:, :k]
        else:
            zz[:, k * c:] = 0.0
            dst += np.take(zz.reshape(m, k + 1, c), where, axis=1)


def _trend_features(l: np.ndarray) -> np.ndarray:
    return np.stack([np.ones(len(l)), l[:, 0], l[:, 1]], axis=1)


def alternatives_of(phys: FittedModel) -> tuple[str, ...]:
    """What a residual may be added to, per pixel, for this physical model: ``"full"`` (the model as fitted),
    ``"no_lobe"`` / ``"no_shadow"`` (a CBM without its highlight lobe / its cast-shadow term, where it has one)
    and ``"trend"`` (a plane in (lx, ly) fitted to the pixel's values: no physics, an RBF with a trend)."""
    from cbm.models.cbm import CbmModel

    out = ["full"]
    if isinstance(phys, CbmModel) and phys.stack is None and phys.base is not None:
        if phys.specular is not None:
            out.append("no_lobe")
        if phys.shadow is not None:
            out.append("no_shadow")
    return (*out, "trend")


OPT_IN = ("rbf",)  # alternatives a pixel may take only when asked for (``alternatives=...+rbf``)


def alternative_values(phys: FittedModel, name: str, l: np.ndarray, response: str, space: str,
                       trend: np.ndarray | None) -> np.ndarray:
    """(M, H, W, C) alternative ``name`` (:func:`alternatives_of`) at lights ``l``, in the residual's space."""
    if name in ("trend", "rbf"):
        assert trend is not None
        return np.einsum("mk,hwkc->mhwc", _trend_features(l).astype(np.float32), np.asarray(trend), optimize=True)
    m: Any = phys
    if name == "no_lobe":
        m = replace(phys, specular=None)  # type: ignore[type-var]
    elif name == "no_shadow":
        m = replace(phys, shadow=None, ambient=None)  # type: ignore[type-var]
    elif name != "full":
        raise ValueError(f"unknown alternative {name!r}")
    return _in_space(m.render(l), response, space)


def _in_space(v: np.ndarray, response: str, space: str) -> np.ndarray:
    """A physical render ``v`` (linear) in the residual's space."""
    return encode(v) if (space == "encoded" and response == "decoded") else v


def _physical_renders(phys: FittedModel, l: np.ndarray, names: list[str] | tuple[str, ...], response: str,
                      space: str) -> dict[str, np.ndarray]:
    """The alternatives ``names`` (but ``trend``) of a CBM in one banded pass (``cbm.models.cbm_render``: the
    terms they share evaluated once), as :func:`alternative_values` gives them; {} for other physical models."""
    from cbm.models import cbm_render
    from cbm.models.cbm import CbmModel

    want = [n for n in names if n in cbm_render.ALTERNATIVES]
    if not (want and isinstance(phys, CbmModel) and cbm_render.supported(phys)):
        return {}
    parts = cbm_render.render_parts(phys, l, want)
    return {n: _in_space(apply_intensities(v, None, False), response, space) for n, v in parts.items()}


def _physical_kind(inp: FitInput, physical: str | None) -> str:
    """The physical kind for ``physical`` given (None: the default for the input; ``"auto"``: its first
    candidate, which an sRGB input's response is chosen with)."""
    if physical == "auto" and inp.global_ is not None:
        return PHYSICAL_CANDIDATES[0]
    return physical if physical not in (None, "auto") else ("cbm-phys" if inp.global_ is not None else "cbm-rti")


def _physical_input(inp: FitInput, response: str) -> FitInput:
    if response not in RESPONSES[:2]:
        raise InputError(f"response: expected one of {', '.join(RESPONSES)}, got {response!r}")
    if response == "stored" and inp.encoding == "srgb":
        from cbm.models.validated import stored_as_linear

        return stored_as_linear(inp)
    return inp


def _choose(sse: np.ndarray, hw: tuple[int, int], radius: int) -> np.ndarray:
    """Per pixel, the row of ``sse`` (1 + G, H W) least after a box filter over the neighbourhood."""
    h, w = hw
    if radius > 0:
        sse = np.stack([_box_filter(s, (h, w), 2 * radius + 1) for s in sse])
    return np.argmin(sse, axis=0)


def _box_filter(s: np.ndarray, hw: tuple[int, int], size: int) -> np.ndarray:
    """The ``size`` x ``size`` box mean of one option's errors (H W,): ``UNAVAILABLE`` where the box holds a
    pixel that may not take the option. Those pixels are left out of the running sums: a 1e30 in them left
    round-off of the order of the errors themselves in the rest of the row and column (values off by their
    own size, some negative, which the choice then took)."""
    bad = s >= UNAVAILABLE
    if not bad.any() or bad.all():
        return np.asarray(ndimage.uniform_filter(s.reshape(hw), size=size, mode="nearest").ravel())
    out = ndimage.uniform_filter(np.where(bad, 0.0, s).reshape(hw), size=size, mode="nearest").ravel()
    near = ndimage.uniform_filter(bad.reshape(hw).astype(np.float64), size=size, mode="nearest").ravel()
    out[near > 0.5 / (size * size)] = UNAVAILABLE
    return np.asarray(out)


def fit_residual_cbm(inp: FitInput, *, kind: str = "cbm", physical: str | None = None,
                     response: str = "auto", space: str | None = None,
                     eps_factors: tuple[float, ...] = EPS_FACTORS, lambdas: tuple[float, ...] = LAMBDAS,
                     choice_radius: int = CHOICE_RADIUS, response_loo_rmse: dict[str, float] | None = None,
                     alternatives: tuple[str, ...] | str | None = None, reference: tuple[str, ...] | str = ("full",),
                     margin: float = ALTERNATIVE_MARGIN, rbf_kernel: tuple[float, float] | None = None,
                     physical_loo_rmse: dict[str, float] | None = None, **physical_opts: Any) -> ResidualModel:
    """Fit a CBM variant, then a kernel residual chosen per pixel by exact leave-one-out.

    Parameters
    ----------
    inp : FitInput
        Plain or separated input (a band of rows of a tiled fit, or the whole image).
    kind : str
        The registered name the model is stored as.
    physical : str, optional
        The physical part's registered kind (default ``cbm-phys`` for separated input, ``cbm-rti`` for plain);
        ``"auto"``: on separated input the one of :data:`PHYSICAL_CANDIDATES` that predicts left-out lights
        better (:func:`resolve_physical`), on plain input ``cbm-rti``.
    response : "auto" | "decoded" | "stored"
        What the physical part models on an sRGB input: linear radiance, or the stored values taken as
        linear; ``"auto"``: the one that predicts left-out lights better (:func:`resolve_response`).
        Ignored (the same thing) for linear inputs.
    space : "encoded" | "linear" | None
        The residual's space (default: encoded for sRGB inputs, :func:`cbm.fitspace.resolve_space`).
    eps_factors, lambdas : tuple of float
        The grid (:func:`residual_grid`).
    choice_radius : int
        Half-size of the box the LOO errors are pooled over before each pixel's choice.
    alternatives : tuple of str, optional
        What each pixel may add the residual to (:func:`add_residual`; default every one).
    response_loo_rmse, physical_loo_rmse : dict, optional
        What an ``"auto"`` response / physical part was chosen on before tiling (recorded in the params).
    **physical_opts
        Passed to the physical part's fit (``prepared`` from this kind's prepare, for instance).
    """
    grid: dict[str, Any] = {"space": space, "eps_factors": eps_factors, "lambdas": lambdas,
                            "choice_radius": choice_radius, "alternatives": alternatives, "reference": reference,
                            "margin": margin}
    resp, loo = resolve_response(inp, response, _physical_kind(inp, physical), **grid)
    pk, ploo = resolve_physical(inp, physical, resp, physical_opts=physical_opts, **grid)
    params: dict[str, Any] = {"physical_kind": pk}
    loo = loo or dict(response_loo_rmse or {})
    if loo:
        params["response_loo_rmse"] = loo
    ploo = ploo or dict(physical_loo_rmse or {})
    if ploo:
        params["physical_loo_rmse"] = ploo
    phys = registry.get(pk).fit(_physical_input(inp, resp), **physical_opts)
    return add_residual(inp, phys, kind=kind, response=resp, params=params, rbf_kernel=rbf_kernel, **grid)


def resolve_response(inp: FitInput, response: str, physical: str, *,
                     sample_pixels: int = RESPONSE_SAMPLE_PIXELS, **grid: Any) -> tuple[str, dict[str, float]]:
    """The response the physical part models: ``"decoded"`` for linear inputs (the two are the same); for
    sRGB inputs ``response`` itself, or with ``"auto"`` the one whose physics + residual has the lower
    leave-one-out RMSE (in the residual's space) on a strided sample of about ``sample_pixels`` pixels, as
    ``cbm.models.validated`` chooses its CBM candidate's response from held-out errors.

    Returns the response and, for ``"auto"``, each one's LOO RMSE on the sample (else ``{}``)."""
    if response not in RESPONSES:
        raise InputError(f"response: expected one of {', '.join(RESPONSES)}, got {response!r}")
    if inp.encoding != "srgb":
        return "decoded", {}
    if response != "auto":
        return response, {}
    sample = _sample(inp, sample_pixels)
    spec = registry.get(physical)
    loo: dict[str, float] = {}
    for resp in RESPONSES[:2]:
        m = add_residual(sample, spec.fit(_physical_input(sample, resp)), response=resp, **grid)
        loo[resp] = float(m.diagnostics["loo_rmse"])
    return min(loo, key=lambda k: loo[k]), loo


def _sample(inp: FitInput, sample_pixels: int) -> FitInput:
    h, w, _ = inp.shape
    return inp.strided(max(1, int(np.ceil(np.sqrt(h * w / sample_pixels)))))


def resolve_physical(inp: FitInput, physical: str | None, response: str, *,
                     sample_pixels: int = RESPONSE_SAMPLE_PIXELS, physical_opts: dict[str, Any] | None = None,
                     **grid: Any) -> tuple[str, dict[str, float]]:
    """The physical part's kind: ``physical`` itself, the input's default for None, and for ``"auto"`` on
    separated input the one of :data:`PHYSICAL_CANDIDATES` whose physics + residual has the lower leave-one-
    out RMSE on a strided sample of about ``sample_pixels`` pixels (the whole image up to 16k pixels), for
    the whole image (every tile must model the same terms), as :func:`resolve_response` chooses the response.

    Returns the kind and, for ``"auto"`` on separated input, each candidate's LOO RMSE (else ``{}``)."""
    kind, loo, _ = _resolve_physical(inp, physical, response, sample_pixels, physical_opts or {}, grid)
    return kind, loo


def _resolve_physical(inp: FitInput, physical: str | None, response: str, sample_pixels: int,
                      physical_opts: dict[str, Any], grid: dict[str, Any]) -> tuple[
                          str, dict[str, float], ResidualModel | None]:
    """:func:`resolve_physical`, and the chosen candidate's fit when the sample was the whole input."""
    if physical != "auto" or inp.global_ is None:
        return _physical_kind(inp, physical), {}, None
    sample = _sample(inp, sample_pixels)
    opts = {k: v for k, v in physical_opts.items() if k != "prepared"}
    fits = {pk: add_residual(sample, registry.get(pk).fit(_physical_input(sample, response), **opts),
                             response=response, **grid) for pk in PHYSICAL_CANDIDATES}
    loo = {pk: float(m.diagnostics["loo_rmse"]) for pk, m in fits.items()}
    kind = min(loo, key=lambda k: loo[k])
    return kind, loo, (fits[kind] if sample.shape == inp.shape else None)


F = TypeVar("F", bound=Callable[..., Any])


def one_blas_thread(fn: F) -> F:
    """Run ``fn`` with one BLAS thread. The residual's float32 products (``loo_kernel_ridge``, ``rbf_loo``)
    round differently when OpenBLAS splits them over a different number of threads (relative 1e-6 in the
    LOO errors), and the per-pixel choice between near-tied options then flips: an untiled local fit (all
    BLAS threads) differed from the same fit as a tile or a Dask task (one thread each), so a resumed
    ``cbm batch`` was not the local fit. On one thread everywhere the fit is the same wherever it runs."""
    from cbm.direct_base import _blas_controller

    @functools.wraps(fn)
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        with _blas_controller().limit(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return cast(F, wrapped)


@one_blas_thread
def add_residual(inp: FitInput, phys: FittedModel, *, kind: str = "cbm", response: str = "decoded",
                 space: str | None = None, eps_factors: tuple[float, ...] = EPS_FACTORS,
                 lambdas: tuple[float, ...] = LAMBDAS, choice_radius: int = CHOICE_RADIUS,
                 alternatives: tuple[str, ...] | str | None = None, reference: tuple[str, ...] | str = ("full",),
                 margin: float = ALTERNATIVE_MARGIN, rbf_kernel: tuple[float, float] | None = None,
                 params: dict[str, Any] | None = None) -> ResidualModel:
    """The residual component of :func:`fit_residual_cbm` on top of an already fitted physical model ``phys``
    (fitted to ``inp``, or with ``response="stored"`` to its stored values taken as linear).

    ``alternatives``: what each pixel may add its residual to (default: every one of :func:`alternatives_of`;
    ``("full",)`` or ``"full"``: the physical model everywhere; a string joins names with ``+``; ``"all"``: every
    one of :func:`alternatives_of`; ``"physical"``: every one but ``"trend"``, what ``cbm`` uses; ``"rbf"``,
    opt-in: :mod:`cbm.models.rbf`'s own interpolant, its kernel and plane fitted jointly with ``rbf_kernel``,
    the (eps, lam) rbf chooses for the image (default: chosen on ``inp``), scored by its exact LOO,
    :func:`rbf_loo`). Each pixel takes the (alternative, grid point) pair of least pooled LOO error, an
    alternative not in ``reference`` only where it is ``margin`` better (relative squared error)."""
    sp = resolve_space(space, inp.encoding)
    named = ("all",) if alternatives is None else (
        tuple(alternatives.split("+")) if isinstance(alternatives, str) else tuple(alternatives))

    def expand(a: str) -> tuple[str, ...]:
        if a == "all":
            return alternatives_of(phys)
        if a == PHYSICAL_ONLY:
            return tuple(x for x in alternatives_of(phys) if x != "trend")
        return (a,)

    alts = tuple(dict.fromkeys(x for a in named for x in expand(a)))
    allowed = (*alternatives_of(phys), *OPT_IN)
    unknown = sorted(set(alts) - set(allowed))
    if unknown or not alts:
        raise InputError(f"alternatives: {'+'.join(unknown) or 'none given'}: expected some of "
                         f"{', '.join(allowed)} for {phys.kind}")
    l = np.asarray(inp.light_dirs, np.float64)
    n, (h, w, c) = inp.n_lights, inp.shape
    fin, target = fitted_values(inp, sp, resolve_saturated(None, sp))
    target = np.asarray(target, np.float32)
    valid = fin.valid_or_none()
    ok = ~nonfinite_pixels(target)  # (one fast reduction where all is finite: not a reduce over C)
    if valid is not None:
        ok &= valid
    trend = _fit_trend(l, target, ok) if "trend" in alts else None
    grid = residual_grid(l, tuple(eps_factors), tuple(lambdas))
    extra = 0
    if "rbf" in alts:  # rbf's own (eps, lam), image-wide as rbf chooses them: one more grid point
        rbf_kernel = _rbf_kernel(inp, sp) if rbf_kernel is None else (float(rbf_kernel[0]), float(rbf_kernel[1]))
        grid, extra = [*grid, rbf_kernel], 1
    rs, sses = [], []
    solvers: list[np.ndarray] = []
    rbf_coef: np.ndarray | None = None
    # the physical alternatives in one banded pass, the terms they share evaluated once (2x three renders)
    pre = _physical_renders(phys, l, [a for a in alts if a not in ("trend", "rbf")], response, sp)
    for name in alts:
        if name == "rbf":
            sse, rbf_coef = rbf_loo(l, target, ok, grid[-1])
            sse = np.concatenate([np.full((len(grid), h * w), UNAVAILABLE), sse[None]])
            rs.append(np.zeros((n, 0, c), np.float32))
            sses.append(sse)
            continue
        r = target - (pre.pop(name) if name in pre else alternative_values(phys, name, l, response, sp, trend))
        r = np.where((ok & ~nonfinite_pixels(r))[..., None], r, np.float32(0.0)).reshape(n, h * w, c)
        sse, solvers = _loo_new_pixels(l, r, grid[:len(grid) - extra], ok.reshape(n, h * w),
                                       list(zip(rs, sses, strict=True)))
        if extra:
            sse = np.concatenate([sse, np.full((1, h * w), UNAVAILABLE)])
        rs.append(r)
        sses.append(sse)
    sse_all = np.concatenate(sses)  # (A (1 + G), P)
    refs = set(reference.split("+") if isinstance(reference, str) else reference)
    handicap = np.repeat([1.0 if a in refs else 1.0 + float(margin) for a in alts], 1 + len(grid))
    pick = _choose(sse_all * handicap[:, None], (h, w), int(choice_radius))
    base, choice = (pick // (1 + len(grid))).astype(np.uint8), (pick % (1 + len(grid))).astype(np.uint8)
    alpha = np.zeros((h * w, n, c), np.float32)
    for a, r in enumerate(rs):
        for g, m in enumerate(solvers):
            sel = np.flatnonzero((choice == g + 1) & (base == a))
            if sel.size:
                alpha[sel] = np.einsum("ij,jpc->pic", m, r[:, sel].astype(np.float64),
                                       optimize=True).astype(np.float32)
    if trend is None and rbf_coef is not None:
        trend = np.zeros((h, w, 3, c), np.float32)
    if trend is not None:
        keep = np.isin(base, [i for i, a in enumerate(alts) if a == "trend"]).reshape(h, w)
        trend[~keep] = 0.0
    if rbf_coef is not None:
        sel = np.flatnonzero(base == alts.index("rbf"))
        alpha[sel] = rbf_coef[:n, sel].transpose(1, 0, 2)
        assert trend is not None
        trend.reshape(h * w, 3, c)[sel] = rbf_coef[n:, sel].transpose(1, 0, 2)
    r0, r1 = inp.core if inp.core is not None else (0, h)
    core_c, core_b = choice.reshape(h, w)[r0:r1], base.reshape(h, w)[r0:r1]
    share = {"none": int((core_c == 0).sum())}
    share.update({f"eps{e:.3g}_lam{lm:g}": int((core_c == g + 1).sum()) for g, (e, lm) in enumerate(grid)})
    core_sse = sse_all.reshape(len(sse_all), h, w)[:, r0:r1].reshape(len(sse_all), -1)
    cnt = max(1, int(ok.reshape(n, h, w)[:, r0:r1].sum()) * c)
    picked = np.take_along_axis(core_sse, pick.reshape(h, w)[r0:r1].reshape(1, -1), 0)
    diag = {"residual_pixels": share,
            "base_pixels": {a: int((core_b == i).sum()) for i, a in enumerate(alts)},
            "loo_rmse_physical": float(np.sqrt(core_sse[0].sum() / cnt)),
            "loo_rmse": float(np.sqrt(picked.sum() / cnt))}
    params = {**(params or {}), "choice_radius": int(choice_radius), "reference": "+".join(sorted(refs)),
              "margin": float(margin)}
    return ResidualModel(kind, phys, l.astype(np.float32), alpha.reshape(h, w, n, c), choice.reshape(h, w),
                         grid, response, sp, params, diag, base=base.reshape(h, w), trend=trend, alternatives=alts)


def _loo_new_pixels(l: np.ndarray, r: np.ndarray, grid: list[tuple[float, float]], weight: np.ndarray,
                    earlier: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, list[np.ndarray]]:
    """:func:`loo_kernel_ridge` of an alternative's residuals ``r`` (N, P, C), its errors copied from an
    ``earlier`` alternative's (residuals, errors) at the pixels where the residuals are the same numbers (a
    CBM without its lobe, where the pixel has none, is the CBM): only the other pixels are computed."""
    p = r.shape[1]
    todo = np.ones(p, bool)
    copied: list[tuple[np.ndarray, np.ndarray]] = []
    for r0, sse0 in earlier:
        if r0.shape != r.shape or not todo.any():
            continue
        same = todo & (r0 == r).all(axis=(0, 2))
        if same.any():
            copied.append((same, sse0))
            todo &= ~same
    if not copied:
        return loo_kernel_ridge(l, r, grid, weight)
    idx = np.flatnonzero(todo)
    part, solvers = loo_kernel_ridge(l, r[:, idx], grid, weight[:, idx])
    sse = np.empty((len(part), p))
    sse[:, idx] = part
    for same, sse0 in copied:
        sse[:, same] = sse0[:len(part), same]
    return sse, solvers


def _rbf_kernel(inp: FitInput, space: str) -> tuple[float, float]:
    """The (eps, lam) that :mod:`cbm.models.rbf` chooses for this input (leave-one-out on a subsample)."""
    from cbm.models.rbf import prepare_rbf

    got = prepare_rbf(inp, space=space)
    return float(got["eps"]), float(got["lam"])


def rbf_loo(light_dirs: np.ndarray, target: np.ndarray, ok: np.ndarray, kernel: tuple[float, float]
            ) -> tuple[np.ndarray, np.ndarray]:
    """Exact leave-one-out errors and coefficients of :mod:`cbm.models.rbf`'s interpolant (Gaussian kernel +
    plane in (lx, ly), one (eps, lam)) per pixel, by Rippa's closed form ``e_i = c_i / (A^-1)_ii``.

    Parameters
    ----------
    light_dirs : (N, 3)
    target : (N, H, W, C)
        The values interpolated.
    ok : (N, H, W) bool
        Valid samples; a pixel with any invalid sample gets the error ``UNAVAILABLE`` (the shared system does not
        hold there) and zero coefficients.
    kernel : (eps, lam)

    Returns
    -------
    sse : (P,) float64
        Per pixel, the sum over lights and channels of the squared LOO errors.
    coef : (N + 3, P, C) float32
        Kernel weights then the plane (1, lx, ly).
    """
    from cbm.models.rbf import _constant_trend, _system, _trend_ok

    l = np.asarray(light_dirs, np.float64)
    n = len(l)
    c = target.shape[-1]
    a = _system(l, *kernel)
    if not _trend_ok(l):
        _constant_trend(a, n)
    ainv = np.linalg.inv(a)
    f = np.asarray(target, np.float32).reshape(n, -1, c)
    full = np.asarray(np.asarray(ok).reshape(n, -1).all(axis=0) & np.isfinite(f).all(axis=(0, 2)), bool)
    f = np.where(full[None, :, None], f, np.float32(0.0))
    coef = (ainv[:, :n].astype(np.float32) @ f.reshape(n, -1)).reshape(n + 3, -1, c)
    e = coef[:n] / np.diag(ainv)[:n, None, None].astype(np.float32)
    sse = np.einsum("npc,npc->p", e, e, dtype=np.float64)
    sse[~full] = UNAVAILABLE
    coef[:, ~full] = 0.0
    return sse, coef


def _fit_trend(l: np.ndarray, target: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """(H, W, 3, C) per-pixel least-squares plane c0 + c1 lx + c2 ly through the valid samples (a tiny ridge
    keeps pixels with fewer than 3 valid lights finite)."""
    n, h, w, c = target.shape
    f = _trend_features(l)
    wt = ok.reshape(n, -1).astype(np.float64)
    p = wt.shape[1]
    # the normal equations as two matrix products over the lights (4x the three-operand einsums)
    iu = np.triu_indices(3)
    upper = (f[:, iu[0]] * f[:, iu[1]]).T @ wt  # (6, P)
    gram = np.empty((p, 3, 3))
    gram[:, iu[0], iu[1]] = upper.T
    gram[:, iu[1], iu[0]] = upper.T
    gram += 1e-6 * np.eye(3)
    wtt = target.reshape(n, -1, c).astype(np.float64)
    wtt *= wt[..., None]
    rhs = (f.T @ wtt.reshape(n, -1)).reshape(3, p, c).transpose(1, 0, 2)
    return np.linalg.solve(gram, rhs).astype(np.float32).reshape(h, w, 3, c)


def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> FittedModel:
    p = dict(meta.get("params", {}))
    if "physical" not in p:  # a file of the earlier `cbm`, the physical terms alone: it loads as what it holds
        return registry.get("cbm-phys").load(meta, arrays)
    pm = dict(p.pop("physical"))
    diag = dict(meta.get("diagnostics", {}))
    pm["diagnostics"] = diag.pop("physical", {})
    sub = {k[len(PREFIX):]: v for k, v in arrays.items() if k.startswith(PREFIX)}
    phys = registry.load(pm, sub)
    grid = [(float(e), float(lm)) for e, lm in p.pop("grid")]
    response = str(p.pop("response"))
    space = str(p.pop("space"))
    alts = tuple(str(a) for a in p.pop("alternatives", ["full"]))
    return ResidualModel(str(meta["kind"]), phys, np.asarray(arrays["res.centers"]), np.asarray(arrays["res.alpha"]),
                         np.asarray(arrays["res.choice"]), grid, response, space, p, diag,
                         base=arrays.get("res.base"), trend=arrays.get("res.trend"), alternatives=alts)


def _split(opts: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    own = {k: v for k, v in opts.items() if k in OWN_OPTIONS}
    return own, {k: v for k, v in opts.items() if k not in OWN_OPTIONS}


def _grid_options(own: dict[str, Any]) -> dict[str, Any]:
    """The residual options of ``own`` that :func:`add_residual` takes (what a response is chosen with)."""
    return {k: own[k] for k in ("space", "eps_factors", "lambdas", "choice_radius", "alternatives", "reference",
                                "margin") if k in own}


def _own_response(inp: FitInput, own: dict[str, Any], physical: str) -> tuple[str, dict[str, float]]:
    """:func:`resolve_response` with this module's options ``own`` and physical part ``physical``."""
    return resolve_response(inp, str(own.get("response", "auto")), _physical_kind(inp, physical),
                            **_grid_options(own))


# registered name -> (its physical part, its default options)
KINDS: dict[str, tuple[str, dict[str, Any]]] = {}


def kind_response(name: str, inp: FitInput, **opts: Any) -> tuple[str, dict[str, float]]:
    """The response registered kind ``name`` (``cbm``, ``cbm-rti-res``...) models ``inp`` in when fitted with
    ``opts``, chosen as its ``prepare`` chooses it for the whole image (:func:`resolve_response`), and each
    response's LOO RMSE when ``"auto"`` chose. ``cbm.models.validated`` calls it once per fit, so that its
    fold fits and its refit all model the values that the kind fitted alone would."""
    physical, defaults = KINDS[name]
    own, _ = _split({**defaults, **opts})
    return _own_response(inp, own, str(own.get("physical", physical)))


def _register(name: str, physical: str, description: str, listed: bool = True,
              defaults: dict[str, Any] | None = None) -> None:
    def _split_own(opts: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
        return _split({**(defaults or {}), **opts})

    def fit_fn(inp: FitInput, **opts: Any) -> FittedModel:
        own, rest = _split_own(opts)
        whole = own.pop(WHOLE_FIT, None)
        if isinstance(whole, ResidualModel) and inp.row0 == 0 and inp.core is None and \
                tuple(whole.alpha.shape[:2]) == tuple(inp.shape[:2]):
            return whole  # prepare chose the physical part on the whole image: that fit is this one
        own.setdefault("physical", physical)
        return fit_residual_cbm(inp, kind=name, **own, **rest)

    def prepare(inp: FitInput, *, tile_pixels: int, progress: Callable[[int, int], None] | None = None,
                **opts: Any) -> dict[str, Any]:
        own, rest = _split_own(opts)
        pk = str(own.get("physical", physical))
        grid = _grid_options(own)
        alts = own.get("alternatives") or ""
        if "rbf" in (alts.split("+") if isinstance(alts, str) else alts) and "rbf_kernel" not in own:
            # rbf's (eps, lam) for the whole image, as rbf chooses them before tiling
            own["rbf_kernel"] = _rbf_kernel(inp, resolve_space(own.get("space"), inp.encoding))
        # one response and one physical part for the whole image, chosen before tiling (every tile must model
        # the same values with the same terms)
        own["response"], loo = _own_response(inp, own, pk)
        if loo:
            own["response_loo_rmse"] = loo
        own["physical"], ploo, whole = _resolve_physical(inp, pk, own["response"], RESPONSE_SAMPLE_PIXELS, rest,
                                                         grid)
        if ploo:
            own["physical_loo_rmse"] = ploo
        if whole is not None:  # a small image: the chosen candidate's fit is the whole-image fit
            whole_params = {**whole.params, "physical_kind": own["physical"], "physical_loo_rmse": ploo}
            if loo:
                whole_params["response_loo_rmse"] = loo
            own[WHOLE_FIT] = replace(whole, kind=name, params=whole_params)
        spec = registry.get(own["physical"])
        if spec.prepare is None:
            return {**own, **rest}
        got = spec.prepare(_physical_input(inp, own["response"]), tile_pixels=tile_pixels, progress=progress,
                           **rest)
        return {**own, **got}

    def halo(opts: dict[str, Any]) -> int:
        own, rest = _split(opts)
        pk = str(own.get("physical", physical))
        kinds = PHYSICAL_CANDIDATES if pk == "auto" else (pk,)
        return max(*(registry.get(k).halo_for(rest) for k in kinds), int(own.get("choice_radius", CHOICE_RADIUS)))

    KINDS[name] = (physical, dict(defaults or {}))
    fit_fn.__name__ = f"fit_{name.replace('-', '_')}"
    fit_fn.__module__ = __name__
    register(name, fit_fn, _load, description=description, input="components", halo=halo, prepare=prepare,
             listed=listed)


_register("cbm", "auto", "CBM (ours): physical terms (cbm-phys or cbm-horizon, by leave-one-out) + a residual kernel "
          "component, width/smoothing or none per pixel by leave-one-out", defaults={"alternatives": PHYSICAL_ONLY})
_register("cbm-res", "auto", "cbm under its earlier name (model files written as cbm-res)", listed=False,
          defaults={"alternatives": PHYSICAL_ONLY})
# plain images: rbf's own interpolant is an alternative and the reference the physics must beat by the margin
# (on RealRTI the physics' in-sample LOO is optimistic: docs/decisions/cbm-residual.md)
PLAIN_DEFAULTS: dict[str, Any] = {"alternatives": "all+rbf", "reference": "rbf"}
_register("cbm-rti-res", "cbm-rti", "cbm-rti (plain RTI images) + a residual kernel component, chosen per pixel "
          "by leave-one-out against rbf's own interpolant", defaults=PLAIN_DEFAULTS)
