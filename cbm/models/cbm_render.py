"""Rendering a fitted CBM fast: pixels in bands that stay in cache, each term once, the shadow residual pruned.

:meth:`cbm.models.cbm.CbmModel.render` evaluates ``chroma * base * shadow + tint * lobe * vis + global`` term by
term over whole (M, H, W) stacks; at 1024^2 every term streams its stacks through memory, and the shadow term
was evaluated twice (with and without the ambient light of a plain-RTI fit, identical where there is none).
:func:`render_parts` gives the same values (within float32 rounding, ``tests/test_cbm_render.py``) with:

- the image cut into bands of whole rows holding ~:data:`BAND_VALUES` values per light chunk, every term
  evaluated on the band (sliced sub-models: each term's own code) while its arrays are in cache;
- the shadow visibility computed once; the residual correction (:func:`residual_correction`) once per
  visibility that differs (twice only with an ambient term);
- the horizons' elevation angles (``arctan(scale * tan) + offset``, float32 ``arctan`` is a scalar loop)
  cached per azimuth beside the height field's tangents (:func:`horizon_angles`);
- the residual's kernel computed once per light, its captured lights whose weight cannot reach float32
  resolution of the result dropped (:data:`PRUNE`), and the gate's Gaussian and the kernel in one ``exp``.

The same parts give the alternatives a residual model adds its residual to (``no_lobe``, ``no_shadow``,
:mod:`cbm.models.cbm_residual`) without rendering the physical model once per alternative.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import replace
from typing import TYPE_CHECKING, Any

import numpy as np

from cbm.data import opencv
from cbm.shadows import HeightShadow, LightResidual, LogisticShadow, azimuth_elevation

if TYPE_CHECKING:
    from cbm.models.cbm import CbmModel

BAND_VALUES = 1 << 16  # lights x pixels per band (each (M, band) float32 temporary ~256 KB: L2 / L3)
# captured lights whose kernel weight is below PRUNE * floor / N are left out of a light's residual: together
# they move the correction by less than PRUNE (the correction's denominator is at least ``floor``)
PRUNE = 2.0**-25
MIN_BAND_PIXELS = 1 << 14  # pixels per band at least (the residual's per-light passes are rows this long)
ANGLE_CACHE = 64  # horizon-angle arrays kept per model (as HeightShadow keeps its tangents)
ALTERNATIVES = ("full", "no_lobe", "no_shadow")
USE_OPENCV = True  # False: numpy's exp only (the tests run both)


def exp(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """``exp(x)`` into ``out`` (float32, contiguous): OpenCV's vectorized ``exp`` where it can (numpy's float32
    ``exp`` is a scalar loop on CPUs without AVX-512, ~4x slower; both within 2.2e-7 relative of the exact
    value), numpy's otherwise."""
    cv2 = opencv() if USE_OPENCV else None
    if cv2 is None or x.dtype != np.float32 or out.dtype != np.float32 or not (x.flags.c_contiguous
                                                                             and out.flags.c_contiguous):
        return np.exp(x, out=out)
    cv2.exp(x.reshape(-1, 1) if x.ndim == 1 else x.reshape(len(x), -1), out.reshape(-1, 1) if out.ndim == 1
            else out.reshape(len(out), -1))
    return out


def sigmoid(z: np.ndarray) -> np.ndarray:
    """``1 / (1 + exp(-z))`` of float32 ``z`` (C-contiguous), in place: as ``cbm.shadows._sigmoid`` within
    3e-7 (its ``tanh`` is a scalar loop, ~4.5 ns a value; this is ~1.5)."""
    np.negative(z, out=z)
    np.minimum(z, np.float32(80.0), out=z)  # exp stays finite: 1 / (1 + e^80) is 0 in float32 anyway
    exp(z, z)
    z += np.float32(1.0)
    return np.divide(np.float32(1.0), z, out=z)


def supported(m: CbmModel) -> bool:
    """Whether :func:`render_parts` renders ``m`` (a base, and no shadow, a logistic or a height-field one)."""
    return m.stack is None and m.base is not None and (m.shadow is None or isinstance(m.shadow, LogisticShadow
                                                                                      | HeightShadow))


def render_parts(m: CbmModel, light_dirs: np.ndarray, want: Collection[str] = ("full",),
                 band_values: int = BAND_VALUES) -> dict[str, np.ndarray]:
    """The CBM ``m`` (direct + global, linear) at unit lights (M, 3): ``{name: (M, H, W, C) float32}`` for each
    name in ``want`` of :data:`ALTERNATIVES`: ``full`` (:meth:`CbmModel.render`), ``no_lobe`` (without the
    highlight) and ``no_shadow`` (without the cast-shadow term).

    Parameters
    ----------
    m : CbmModel
        A model :func:`supported` renders.
    light_dirs : (M, 3) array
        Unit light directions (``cbm.models.check_light_dirs``).
    want : names of :data:`ALTERNATIVES`
    band_values : int
        Lights x pixels evaluated at a time (rows of the image per band: ``band_values // (M W)``, at least 1).
    """
    assert m.base is not None
    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    H, W, _ = m.base.coef.shape
    C = m.base.chroma.shape[-1]
    M = len(l)
    out = {name: np.empty((M, H, W, C), np.float32) for name in want}
    if M == 0:
        return out
    shadow = shadow_term(m, l) if {"full", "no_lobe"} & set(want) else None
    rows = max(1, int(band_values) // max(1, M * W), MIN_BAND_PIXELS // max(1, W))
    for r0 in range(0, H, rows):
        _band(m, l, r0, min(H, r0 + rows), want, shadow, out)
    return out


def shadow_term(m: CbmModel, l: np.ndarray) -> _ShadowTerm | None:
    """The cast-shadow term of ``m`` at unit lights ``l`` (M, 3), evaluated band by band (None: no shadow term)."""
    return None if m.shadow is None else _ShadowTerm(m, np.asarray(l, np.float64).reshape(-1, 3))


def _band(m: CbmModel, l: np.ndarray, r0: int, r1: int, want: Collection[str], shadow: _ShadowTerm | None,
          out: dict[str, np.ndarray]) -> None:
    """:func:`render_parts` on image rows ``r0:r1`` into ``out[name][:, r0:r1]``, with the operations of
    ``CbmModel.render`` in its order (a white lobe times the visibility broadcast over the channels instead of
    repeated first: the same products)."""
    lum, chroma, vis_amb, vis, spec, glob = _terms(m, l, r0, r1, shadow if {"full", "no_lobe"} & set(want) else None,
                                                   bool({"full", "no_shadow"} & set(want)))
    for name in want:
        dst = out[name][:, r0:r1]
        if name == "no_shadow":
            _compose(m, dst, lum, chroma, None, None, spec, glob, r0, r1)
        else:
            _compose(m, dst, lum, chroma, vis_amb, vis, spec if name == "full" else None, glob, r0, r1)


def render_band(m: CbmModel, l: np.ndarray, r0: int, r1: int, shadow: _ShadowTerm | None, dst: np.ndarray, *,
                no_lobe: np.ndarray | None = None, no_shadow: np.ndarray | None = None) -> None:
    """Rows ``r0:r1`` of the CBM ``m`` at lights ``l`` into ``dst`` (M, r1 - r0, W, C), per pixel the alternative
    a mask picks: without the highlight where ``no_lobe`` (r1 - r0, W) is True, without the cast-shadow term
    where ``no_shadow`` is, ``full`` elsewhere; bitwise :func:`render_parts`' values of each, in one pass (a
    visibility of exactly 1 and a lobe of exactly 0 leave the other terms' products and sums unchanged).

    ``shadow``: :func:`shadow_term` of ``m`` at ``l`` (None: ``m`` has no shadow term)."""
    lobe = m.specular is not None and (no_lobe is None or not no_lobe.all())
    shade = shadow is not None and (no_shadow is None or not no_shadow.all())
    lum, chroma, vis_amb, vis, spec, glob = _terms(m, l, r0, r1, shadow if shade else None, lobe)
    if vis_amb is not None and vis is not None and no_shadow is not None and no_shadow.any():
        one, sel = np.float32(1.0), no_shadow[None]
        both = vis is vis_amb
        vis_amb = np.where(sel, one, vis_amb)
        vis = vis_amb if both else np.where(sel, one, vis)
    if spec is not None:
        spec = _lit_spec(m, spec, vis, r0, r1)
        if no_lobe is not None and no_lobe.any():
            spec = np.where(no_lobe[None, :, :, None], np.float32(0.0), spec)
    _compose(m, dst, lum, chroma, vis_amb, None, spec, glob, r0, r1)


def _terms(m: CbmModel, l: np.ndarray, r0: int, r1: int, shadow: _ShadowTerm | None, lobe: bool) -> tuple[
        np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None, np.ndarray | None, np.ndarray | None]:
    """The terms of rows ``r0:r1``: luminance (M, h, W), chroma (1, h, W, C), visibility with and without the
    ambient light (M, h, W) (None without ``shadow``), the highlight (M, h, W, 1 or C) (None without ``lobe``)
    and the global term (M, h, W, C) (None without one)."""
    assert m.base is not None
    base = replace(m.base, coef=m.base.coef[r0:r1], chroma=m.base.chroma[r0:r1])
    lum = base.luminance(l)
    chroma = base.chroma[None]
    vis_amb = vis = None
    if shadow is not None:
        vis_amb, vis = shadow.band(r0, r1)
    spec = None  # (M, h, W, 1) white or (M, h, W, C) tinted
    if m.specular is not None and lobe:
        s = m.specular
        band_spec = replace(s, mu=s.mu[r0:r1], eta=s.eta[r0:r1], delta=s.delta[r0:r1], present=s.present[r0:r1],
                            tint=None if s.tint is None else s.tint[r0:r1],
                            metal=None if s.metal is None else s.metal[r0:r1], row0=s.row0 + r0)
        spec = band_spec.luminance(l)[..., None]
        if band_spec.tint is not None:
            spec = (spec * band_spec.tint[None]).astype(np.float32)
    glob = None
    if m.global_ is not None:
        g = m.global_
        glob = replace(g, coef=g.coef[r0:r1], reason=g.reason[r0:r1],
                       chroma=None if g.chroma is None else g.chroma[r0:r1]).render(l)
    return lum, chroma, vis_amb, vis, spec, glob


def _compose(m: CbmModel, dst: np.ndarray, lum: np.ndarray, chroma: np.ndarray, vis_amb: np.ndarray | None,
             vis: np.ndarray | None, spec: np.ndarray | None, glob: np.ndarray | None, r0: int, r1: int) -> None:
    """``dst = lum vis_amb chroma + lit(spec) + glob`` (a term that is None left out; ``vis`` lights the
    highlight, :func:`_lit_spec`, unless None: ``spec`` is then taken as it is)."""
    if vis_amb is None:
        np.multiply(lum[..., None], chroma, out=dst)
    else:
        np.multiply((lum * vis_amb)[..., None], chroma, out=dst)
    if spec is not None:
        dst += spec if vis is None else _lit_spec(m, spec, vis, r0, r1)
    if glob is not None:
        dst += glob


def _lit_spec(m: CbmModel, spec: np.ndarray, vis: np.ndarray | None, r0: int, r1: int) -> np.ndarray:
    """The highlight ``spec`` (M, h, W, 1 or C) where the light arrives (a lobe around the normal is fitted as
    vis * D)."""
    assert m.specular is not None
    if m.specular.space != "normal":
        return spec
    if vis is None:  # no shadow term: the visibility is 1
        return spec
    if m.specular.metal is not None:  # the shadows come from a base a metal does not have
        vis = np.where(m.specular.metal[r0:r1][None], np.float32(1.0), vis)
    return spec * vis[..., None]


class _ShadowTerm:
    """The shadow term of ``m`` at lights ``l``, band by band: (visibility with the ambient light, without it)."""

    def __init__(self, m: CbmModel, l: np.ndarray) -> None:
        self.m, self.l = m, l
        sh = m.shadow
        self.angles: list[np.ndarray] | None = None
        if isinstance(sh, HeightShadow):
            _, el = azimuth_elevation(l)
            self.el = el.astype(np.float32)[:, None, None]
            self.angles = horizon_angles(m, l)
            self.inv_soft = np.float32(1.0 / max(sh.softness, 1e-4))
        self.res = m.shadow_residual
        if self.res is not None:
            self.k = self.res.kernel(l)
            self.r = _residual_t(m)
            self.fit_vis = {a: m._fit_visibility(a) for a in ((True, False) if m.ambient is not None else (False,))}

    def band(self, r0: int, r1: int) -> tuple[np.ndarray, np.ndarray]:
        m = self.m
        if self.angles is not None:
            z = np.empty((len(self.l), r1 - r0, self.angles[0].shape[1]), np.float32)
            for zj, a, e in zip(z, self.angles, self.el, strict=True):
                np.subtract(e, a[r0:r1], out=zj)
            z *= self.inv_soft
            v = sigmoid(z)
        else:
            assert isinstance(m.shadow, LogisticShadow)
            v = replace(m.shadow, coef=m.shadow.coef[r0:r1]).mask(self.l)
        amb = v
        if m.ambient is not None:
            amb = v + (1.0 - v) * m.ambient[r0:r1][None]
        if self.res is None:
            return amb, v
        shape = v.shape
        r = self.r[:, r0:r1].reshape(len(self.r), -1)

        def corrected(x: np.ndarray, ambient: bool) -> np.ndarray:
            vf = self.fit_vis[ambient][:, r0:r1].reshape(len(self.r), -1)
            assert self.res is not None
            return residual_correction(self.res, x.reshape(len(x), -1), vf, r, self.k).reshape(shape)

        cv = corrected(v, False)
        return (corrected(amb, True) if m.ambient is not None else cv), cv


def residual_correction(res: LightResidual, vis: np.ndarray, vis_fit: np.ndarray, r: np.ndarray,
                        k: np.ndarray, block: int = 1 << 14) -> np.ndarray:
    """:meth:`LightResidual.apply` on flattened pixels: ``vis`` (M, P) at lights whose kernel is ``k`` (M, N),
    ``vis_fit`` (N, P) and the residual ``r`` (N, P) float32 -> (M, P) corrected, clipped to [0, 1].

    Per light, the captured lights whose kernel weight is below ``PRUNE * floor / N`` are left out (their
    weights together move the result by less than :data:`PRUNE`); ``k_i exp(-(d / gate)^2 / 2)`` is one
    ``exp(log k_i - (d / gate)^2 / 2)``; pixels go ``block`` at a time, one (light, captured light) pair per
    pass over contiguous rows (no gathers, no reductions across rows).
    Parameters as :meth:`LightResidual.apply` (transposed, flattened)."""
    M, P = vis.shape
    N = len(r)
    out = np.array(vis, np.float32)
    if N == 0 or P == 0:
        return np.clip(out, 0.0, 1.0, out=out)
    s = np.float32(np.sqrt(0.5) / max(res.gate, 1e-6))
    floor = np.float32(res.floor)
    with np.errstate(divide="ignore"):
        logk = np.log(np.maximum(k.astype(np.float64), 0.0)).astype(np.float32)
    keep = k > PRUNE * res.floor / N
    pairs = [[(int(i), logk[j, i]) for i in np.flatnonzero(keep[j])] for j in range(M)]
    b = min(block, P)
    vs, t, num, den = (np.empty(b, np.float32) for _ in range(4))
    for p0 in range(0, P, b):
        p1 = min(P, p0 + b)
        n = p1 - p0
        vf = vis_fit[:, p0:p1] * s
        rb = r[:, p0:p1]
        vs_, t_, num_, den_ = vs[:n], t[:n], num[:n], den[:n]
        for j in range(M):
            if not pairs[j]:
                continue
            np.multiply(vis[j, p0:p1], s, out=vs_)
            num_.fill(0.0)
            den_.fill(floor)
            for i, lk in pairs[j]:
                np.subtract(vs_, vf[i], out=t_)
                np.square(t_, out=t_)
                np.subtract(lk, t_, out=t_)
                exp(t_, t_)
                den_ += t_
                t_ *= rb[i]
                num_ += t_
            num_ /= den_
            out[j, p0:p1] += num_
    return np.clip(out, 0.0, 1.0, out=out)


def _cache(m: CbmModel) -> dict[str, Any]:
    return vars(m).setdefault("_render_cache", {})  # type: ignore[no-any-return]  # (unpickled from before it: none)


def _residual_t(m: CbmModel) -> np.ndarray:
    """The shadow residual as float32 (N, H, W) (cached: the stored (H, W, N) float16 per call is a transpose)."""
    c = _cache(m)
    if "residual_t" not in c:
        assert m.shadow_residual is not None
        c["residual_t"] = np.ascontiguousarray(np.moveaxis(m.shadow_residual.residual, -1, 0), np.float32)
    return c["residual_t"]  # type: ignore[no-any-return]


def horizon_angles(m: CbmModel, l: np.ndarray) -> list[np.ndarray]:
    """Per light of ``l``, the height shadow's horizon elevation (H, W) float32, offset included, as
    :meth:`HeightShadow.horizon` gives it (cached per azimuth, the last :data:`ANGLE_CACHE`)."""
    sh = m.shadow
    assert isinstance(sh, HeightShadow)
    cache: dict[float, np.ndarray] = _cache(m).setdefault("angles", {})
    az, _ = azimuth_elevation(l)
    keys = [round(float(a), 9) for a in az]
    todo = sorted({k for k in keys if k not in cache})
    fresh: dict[float, np.ndarray] = {}
    if todo:
        first = {k: i for i, k in reversed(list(enumerate(keys)))}
        for k, h in zip(todo, sh.horizon(l[[first[k] for k in todo]]), strict=True):
            fresh[k] = h
    out = [fresh[k] if k in fresh else cache[k] for k in keys]
    for k, h in fresh.items():
        if len(cache) >= ANGLE_CACHE:
            cache.pop(next(iter(cache)))
        cache[k] = h
    return out
