"""Component Based Modeling (Kherada, Pandey, Namboodiri): direct and global components modelled apart.

``render(l) = chroma_d * base(l) * shadow(l) + tint * specular(l) + global(l)``, per pixel.

Registered variants (see docs/decisions/cbm-models.md for the study behind the defaults):

======================  ===========================================================================================
``cbm``                 ours: height-field horizon shadows (normals of the lambertian base integrated to a height
                        field, horizons marched, scale/softness/per-pixel offset fitted to the captured shadows),
                        lambertian base, eq. 7 lobe centred by the normal's mirror direction, cosine global
                        per channel. 30 numbers per pixel (2 + 3 + 3 + 4 + 18).
``cbm-compact``         ``cbm`` with a luminance x chroma global: 21 per pixel.
``cbm-rti``             ``cbm`` for plain RTI images (no separation): + a linear global term fitted jointly
                        with the base (21 per pixel); on separated input identical to ``cbm``.
``cbm-logistic``        ours, purely per pixel: horizon-logistic shadow (6) instead of the height field.
``cbm-paper-class``     the paper literally: threshold labels, Algorithm 1 classifier + distance soft mask,
                        bilinear eq. 6 base, eq. 7 lobe, Gaussian eq. 8 global.
``cbm-paper-interp``    the paper's interpolation (Sec. 2.1.1, eqs. 1-3) of the stored direct images, eq. 8 global.
``cbm-gaussian``,       ``cbm`` with the paper's global models, eq. 8 / 9 / 10.
``cbm-biquadratic``,
``cbm-paraboloid``
======================  ===========================================================================================

The height-field variants fit the whole image at once (``tileable=False``: a row band would cut shadows
cast across its border); their per-pixel work is tiled inside.

Plain RTI input (``inp.global_ is None``): the direct model is applied to the whole images. With
``plain_global`` (variant ``cbm-rti``), a global term linear in l (3 per channel) is fitted jointly with the
base: ``I = v (k . l) + g . l``, told apart by the shadowed samples (global light reaches cast shadows, direct
light does not). Off by default because ``auto`` fits ``cbm`` on the direct component alone.

Diagnostics (per-pixel failures are counted, never NaN): ``base_no_lit`` (pixels never lit: base 0),
``shadow_always_lit`` / ``shadow_never_lit``, ``specular_pixels``, ``global_fallback_biquadratic``,
``global_zero``, ``global_rank_deficient``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.direct_base import (
    BASES,
    DirectBase,
    base_features,
    eval_base,
    finite,
    fit_base,
    fit_chroma,
    joint_lstsq,
    luminance,
    masked_median_mad,
    percentile_high,
)
from cbm.global_ import GLOBAL_MODELS, GlobalModel, fit_global
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.shadows import (
    ClassifierShadow,
    HeightShadow,
    LogisticShadow,
    biquadratic_features,
    fit_classifier,
    fit_height_shadow,
    fit_logistic,
    interpolate_direct,
    ratio_visibility,
    threshold_labels,
)
from cbm.specular import SpecularLobe, fit_specular

__all__ = ["CbmModel", "fit_cbm", "VARIANTS"]

# options of each registered variant
VARIANTS: dict[str, dict[str, Any]] = {
    "cbm": dict(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine"),
    "cbm-compact": dict(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine",
                        global_color="lrgb"),
    "cbm-rti": dict(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine",
                    plain_global=True),
    "cbm-logistic": dict(shadow="logistic", labels="ratio", base="lambert", specular=True,
                         global_model="cosine"),
    "cbm-paper-class": dict(shadow="classifier", labels="threshold", base="bilinear", specular=True,
                            global_model="gaussian", use_normals=False),
    "cbm-paper-interp": dict(shadow="interp", labels="threshold", base="bilinear", specular=False,
                             global_model="gaussian"),
    "cbm-gaussian": dict(shadow="height", labels="ratio", base="lambert", specular=True,
                         global_model="gaussian"),
    "cbm-biquadratic": dict(shadow="height", labels="ratio", base="lambert", specular=True,
                            global_model="biquadratic"),
    "cbm-paraboloid": dict(shadow="height", labels="ratio", base="lambert", specular=True,
                           global_model="paraboloid"),
}


@dataclass(frozen=True, eq=False)
class CbmModel:
    """A fitted CBM. ``shadow`` is a ClassifierShadow, LogisticShadow, None (no shadow term) or, for the
    interpolation variant, None with ``stack``/``stack_lit``/``stack_dirs`` holding the captured direct."""

    kind: str
    base: DirectBase | None
    shadow: ClassifierShadow | LogisticShadow | HeightShadow | None
    specular: SpecularLobe | None
    global_: GlobalModel | None
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    stack: np.ndarray | None = None  # (H, W, N, C) interpolation variant
    stack_lit: np.ndarray | None = None  # (H, W, N) bool
    stack_dirs: np.ndarray | None = None  # (N, 3)
    channels: int = 3
    ambient: np.ndarray | None = None  # (H, W): fraction of the base left in cast shadow (plain RTI input)

    # ---- rendering ------------------------------------------------------------------------------------
    def shadow_mask(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, H, W) shadow mask of the direct component (1 where no shadow term)."""
        l = check_light_dirs(light_dirs)
        if isinstance(self.shadow, ClassifierShadow):
            return self.shadow.mask(l, soft=bool(self.params.get("soft_mask", True)))
        if isinstance(self.shadow, LogisticShadow | HeightShadow):
            v = self.shadow.mask(l)
            if self.ambient is not None:
                v = v + (1.0 - v) * self.ambient[None]
            return v
        assert self.base is not None
        H, W = self.base.coef.shape[:2]
        return np.ones((len(l), H, W), np.float32)

    def render_direct(self, light_dirs: np.ndarray) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        if self.stack is not None:
            assert self.stack_lit is not None and self.stack_dirs is not None
            return interpolate_direct(np.moveaxis(self.stack, 2, 0), np.moveaxis(self.stack_lit, 2, 0),
                                      self.stack_dirs, l)
        assert self.base is not None
        lum = self.base.luminance(l) * self.shadow_mask(l)
        out = lum[..., None] * self.base.chroma[None]
        if self.specular is not None:
            out = out + self.specular.render(l, out.shape[-1])
        return out.astype(np.float32)

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        out = self.render_direct(l)
        if self.global_ is not None:
            out = out + self.global_.render(l)
        return apply_intensities(out, intensities, combine)

    # ---- storage -------------------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        a: dict[str, np.ndarray] = {}
        if self.base is not None:
            a["base.coef"] = self.base.coef
            a["base.chroma"] = self.base.chroma
        if isinstance(self.shadow, ClassifierShadow):
            a["shadow.coef"] = self.shadow.coef
            a["shadow.dist_scale"] = self.shadow.dist_scale
        elif isinstance(self.shadow, LogisticShadow):
            a["shadow.coef"] = self.shadow.coef
        elif isinstance(self.shadow, HeightShadow):
            a["shadow.height"] = self.shadow.height
            a["shadow.offset"] = self.shadow.offset
        if self.ambient is not None:
            a["shadow.ambient"] = self.ambient
        if self.specular is not None:
            a["spec.mu"] = self.specular.mu
            a["spec.eta"] = self.specular.eta
            a["spec.delta"] = self.specular.delta
            a["spec.present"] = self.specular.present
            if self.specular.tint is not None:
                a["spec.tint"] = self.specular.tint
        if self.global_ is not None:
            a["global.coef"] = self.global_.coef
            a["global.reason"] = self.global_.reason
            if self.global_.chroma is not None:
                a["global.chroma"] = self.global_.chroma
        if self.stack is not None:
            assert self.stack_lit is not None and self.stack_dirs is not None
            a["interp.stack"] = self.stack
            a["interp.lit"] = self.stack_lit
            a["interp.light_dirs"] = self.stack_dirs
        return a

    def meta(self) -> dict[str, Any]:
        params = dict(self.params)
        if self.global_ is not None:
            params["global_cap"] = self.global_.cap
            params["global_rank_deficient"] = self.global_.rank_deficient
        if isinstance(self.shadow, LogisticShadow):
            params["shadow_features"] = self.shadow.features
        if isinstance(self.shadow, HeightShadow):
            params["height_scale"] = self.shadow.scale
            params["shadow_softness"] = self.shadow.softness
        return {
            "kind": self.kind,
            "params": params,
            "diagnostics": dict(self.diagnostics),
            "components": ["direct", "global"] if self.global_ is not None else ["direct"],
            "n_coefficients": self.n_coefficients,
            "coefficient_breakdown": self.coefficient_breakdown(),
            "shared_arrays": ["interp.light_dirs"] if self.stack is not None else [],
            "channels": self.channels,
        }

    def coefficient_breakdown(self) -> dict[str, int]:
        """Stored numbers per pixel, by component (all channels; the interpolation variant stores images)."""
        b: dict[str, int] = {}
        if self.stack is not None:
            b["direct_images"] = int(self.stack.shape[2] * self.stack.shape[3])
            b["lit_labels"] = int(self.stack.shape[2])
        if self.base is not None and self.stack is None:
            b["base"] = BASES[self.base.kind]
            b["direct_chroma"] = int(self.base.chroma.shape[-1])
        if self.shadow is not None:
            b["shadow"] = int(self.shadow.n_coefficients) + (0 if self.ambient is None else 1)
        if self.specular is not None:
            b["specular"] = self.specular.n_coefficients
        if self.global_ is not None:
            b["global"] = self.global_.n_coefficients
        return b

    @property
    def n_coefficients(self) -> int:
        return int(sum(self.coefficient_breakdown().values()))


# ---------------------------------------------------------------------------------------------------------
def _ratio_floor(pred: np.ndarray) -> float:
    """1e-3 of the base's 99th-percentile prediction (at least 1e-9): below it a ratio says nothing. The
    percentile does not depend on the order of the values, so they are read in memory order."""
    flat = pred.T if pred.T.flags.c_contiguous else pred
    return 1e-3 * max(percentile_high(flat, 99), 1e-6)


def _robust_fit_weights(lum: np.ndarray, pred: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """Lit samples that are not above the base by more than the pixel's own scatter (N, P) bool.

    Highlights only add light and shadows only remove it, so the smooth base is the *middle* of the lit
    samples: a sample more than 3 robust sigmas (1.4826 MAD of the lit residuals) above it is a highlight.
    """
    e = lum - pred
    med, mad = masked_median_mad(e, lit, axis=0)
    return lit & (e < med[None] + 3.0 * 1.4826 * mad[None] + 0.02 * pred)


def _lit_weights(lum: np.ndarray, light_dirs: np.ndarray, base: str, labels: str,
                 valid: np.ndarray | None, iterations: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lit labels (N, P), base-fit weights (N, P), base coefficients (P, F)) by alternating base fit and
    labelling: a sample is lit where it reaches half the unshadowed base (ratio labels) or the image's
    threshold (the paper's labels)."""
    N, P = lum.shape
    v = np.ones((N, P), bool) if valid is None else valid.reshape(N, P)
    lit = threshold_labels(lum[:, None, :]).reshape(N, P) & v
    coef = fit_base(base, lum.T, light_dirs, lit.T.astype(np.float32))
    if labels == "threshold":
        return lit, lit, coef
    fitw = lit
    for _ in range(iterations):
        pred = eval_base(base, coef, light_dirs).T  # (N, P)
        floor = _ratio_floor(pred)
        r, ok = ratio_visibility(lum, pred, floor)
        lit = v & ok & (r > 0.5)
        fitw = _robust_fit_weights(lum, pred, lit)
        coef = fit_base(base, lum.T, light_dirs, fitw.T.astype(np.float32))
    return lit, fitw, coef


def fit_cbm(
    inp: FitInput,
    *,
    shadow: str = "logistic",
    labels: str = "ratio",
    base: str = "lambert",
    specular: bool = True,
    global_model: str = "gaussian",
    global_color: str = "rgb",
    shadow_features: str = "horizon",
    prior: float = 1e-2,
    spatial: float = 0.0,
    use_normals: bool = True,
    spec_tint: bool = False,
    soft_mask: bool = True,
    refine_base: int = 1,
    spec_shape: str = "gaussian",
    spec_space: str = "light",
    spec_fill: bool = False,
    ambient: bool = False,
    plain_global: bool = False,
    kind: str = "cbm",
) -> CbmModel:
    """Fit a CBM variant to ``inp`` (see the module docstring and :data:`VARIANTS`).

    ``shadow``: ``height`` (ours, height-field horizon), ``logistic`` (ours, per-pixel horizon-logistic),
    ``classifier`` (Algorithm 1), ``interp`` (Sec. 2.1.1), ``none``, or ``true`` (fitted like ``none`` but
    with lit labels for the lobe; wrap in :class:`TrueShadowOracle` to render with given masks).
    """
    if base not in BASES:
        raise ValueError(f"base must be one of {sorted(BASES)}, got {base!r}")
    if global_model not in GLOBAL_MODELS:
        raise ValueError(f"global_model must be one of {sorted(GLOBAL_MODELS)}, got {global_model!r}")
    light = np.asarray(inp.light_dirs, np.float32)
    direct = finite(np.asarray(inp.direct, np.float32))
    N, H, W, C = direct.shape
    P = H * W
    valid = inp.valid_or_none()
    lum = luminance(direct).reshape(N, P)
    lit, fitw, coef = _lit_weights(lum, light, base, labels, valid)
    if specular and refine_base and labels == "ratio" and base.startswith("lambert") and shadow != "interp":
        # highlights bias the normals (and so the base and the height field): alternate lobe and base fits
        for _ in range(refine_base):
            pred = eval_base(base, coef, light).T
            # the full fall-off grid matters here too (a coarse one: glossy held-out RMSE +16% at 96 px)
            lobe = fit_specular((lum - lit * pred).reshape(N, H, W), lit.reshape(N, H, W).astype(np.float32),
                                light, normals=coef[:, :3].reshape(H, W, 3))
            diffuse = lum - lobe.luminance(light).reshape(N, P)
            floor = _ratio_floor(pred)
            r, ok = ratio_visibility(diffuse, pred, floor)
            lit = ok & (r > 0.5) & (True if valid is None else valid.reshape(N, P))
            fitw = _robust_fit_weights(diffuse, pred, lit)
            coef = fit_base(base, diffuse.T, light, fitw.T.astype(np.float32))
    diag: dict[str, Any] = {"base_no_lit": int((lit.sum(0) == 0).sum())}
    # light-set degeneracies (one ring, fewer lights than terms): the fits stay finite (ridge / pinv
    # minimum-norm solutions), recorded here so a user knows which terms the data could not determine
    for name, X in (("base", base_features(base, light)), ("shadow_classifier", biquadratic_features(light))):
        diag[f"{name}_rank_deficient"] = bool(np.linalg.matrix_rank(X.astype(np.float64), tol=1e-6) < X.shape[1])
    el = np.degrees(np.arcsin(np.clip(light[:, 2], -1, 1)))
    diag["light_elevation_range_deg"] = [float(el.min()), float(el.max())] if len(el) else [0.0, 0.0]
    rgb = np.moveaxis(direct.reshape(N, P, C), 0, 1)
    # with a white lobe the chroma is measured once the highlights are taken out (below)
    white_lobe = specular and shadow != "interp" and not spec_tint
    chroma = np.ones((P, C), np.float32) if white_lobe else fit_chroma(rgb, lum.T, fitw.T.astype(np.float32))
    dbase = DirectBase(kind=base, coef=coef.reshape(H, W, -1), chroma=chroma.reshape(H, W, C))
    params: dict[str, Any] = dict(shadow=shadow, labels=labels, base=base, specular=specular,
                                  global_model=global_model, global_color=global_color,
                                  shadow_features=shadow_features, prior=prior, spatial=spatial,
                                  use_normals=use_normals, spec_tint=spec_tint, soft_mask=soft_mask,
                                  spec_shape=spec_shape, spec_space=spec_space, spec_fill=spec_fill, ambient=ambient,
                                  plain_global=plain_global)
    pred = eval_base(base, coef, light).T  # (N, P)
    sh: ClassifierShadow | LogisticShadow | HeightShadow | None = None
    stack = stack_lit = stack_dirs = None
    amb_img: np.ndarray | None = None
    if shadow == "classifier":
        sh = fit_classifier(lit.reshape(N, H, W), light,
                            None if valid is None else valid)
        vis = sh.mask(light, soft=soft_mask).reshape(N, P)
    elif shadow in ("logistic", "height"):
        floor = _ratio_floor(pred)
        target, ok = ratio_visibility(lum, pred, floor)
        wt = np.where(ok, pred, 0.0)
        if valid is not None:
            wt = wt * valid.reshape(N, P)

        def fit_shadow(t: np.ndarray) -> tuple[LogisticShadow | HeightShadow, np.ndarray]:
            if shadow == "logistic":
                w1 = wt / np.maximum(wt.mean(axis=0, keepdims=True), 1e-12)
                lg, reason = fit_logistic(t.reshape(N, H, W), w1.reshape(N, H, W), light,
                                          features=shadow_features, prior=prior, spatial=spatial)
                diag["shadow_always_lit"] = int((reason == 1).sum())
                diag["shadow_never_lit"] = int((reason == 2).sum())
                return lg, lg.mask(light).reshape(N, P)
            # the bilinear base has no normal: a flat field (the offsets then carry the shadows)
            nrm = coef[:, :3].reshape(H, W, 3) if base.startswith("lambert") else np.dstack(
                [np.zeros((H, W, 2)), np.ones((H, W, 1))])
            hs = fit_height_shadow(nrm, t.reshape(N, H, W), wt.reshape(N, H, W), light)
            params["height_scale"] = hs.scale
            params["shadow_softness"] = hs.softness
            return hs, hs.mask(light).reshape(N, P)

        sh, vis = fit_shadow(target)
        params["ambient"] = bool(ambient)
        if ambient:
            # plain RTI images: global light (interreflection, subsurface) still reaches a pixel in cast
            # shadow, roughly following the same cosine: a shadowed sample is ambient x base. One number per
            # pixel, from its shadowed samples; the shadow model is refitted on targets without it
            sel = ok & (vis < 0.5) & (True if valid is None else valid.reshape(N, P))
            num = (np.where(sel, lum * pred, 0.0)).sum(axis=0)
            den = (np.where(sel, pred * pred, 0.0)).sum(axis=0)
            amb = np.clip(np.where(den > 1e-12, num / np.maximum(den, 1e-12), 0.0), 0.0, 0.9)
            sh, vis = fit_shadow(np.clip((target - amb[None]) / (1.0 - amb[None]), 0.0, 1.0))
            amb_img = amb.astype(np.float32).reshape(H, W)
            vis = vis + (1.0 - vis) * amb[None]
    elif shadow == "interp":
        stack = np.moveaxis(direct, 0, 2).copy()
        stack_lit = np.moveaxis(lit.reshape(N, H, W), 0, 2).copy()
        stack_dirs = light.astype(np.float32)
        vis = lit.astype(np.float32)
    elif shadow in ("none", "true"):
        vis = lit.astype(np.float32) if shadow == "true" else np.ones((N, P), np.float32)
    else:
        raise ValueError(f"unknown shadow model {shadow!r}")
    spec = None
    if specular and shadow != "interp":
        resid = lum - vis * pred
        normals: np.ndarray | None = None
        if use_normals and base.startswith("lambert"):
            normals = coef[:, :3].reshape(H, W, 3)
        rr = None
        if spec_tint:
            rr = direct - (vis * pred)[..., None].reshape(N, H, W, 1) * chroma.reshape(1, H, W, C)
        spec = fit_specular(resid.reshape(N, H, W), (vis * lit).reshape(N, H, W), light, normals=normals,
                            residual_rgb=rr, shape=spec_shape, space=spec_space,
                            fill_unobserved=spec_fill)
        diag["specular_pixels"] = int(spec.present.sum())
        if not spec_tint:
            # highlights are the light's colour: take them out before the diffuse chroma is measured, or
            # their tails pull the chroma of a dark, saturated material toward white
            S = spec.luminance(light).reshape(N, P)
            chroma = fit_chroma(rgb - S.T[..., None], lum.T - S.T, fitw.T.astype(np.float32))
            dbase = DirectBase(kind=base, coef=coef.reshape(H, W, -1), chroma=chroma.reshape(H, W, C))
    glob = None
    # needs shadows that are right at the fit lights *and* between them (the height-field model), a normal
    # (lambertian base) and whole images (no separated global)
    plain_global = bool(plain_global and inp.global_ is None and shadow == "height" and base.startswith("lambert"))
    params["plain_global"] = plain_global
    if plain_global:
        # plain RTI images hold global light too. It is linear in l (a linear functional of the irradiance)
        # and, unlike the direct part, reaches pixels in cast shadow: I = v (k . l) + g . l (+ highlight).
        # The two are told apart only by the shadowed samples; elsewhere the ridge gives the light to the
        # direct term. Luminance first (k, g_lum), then per channel the chroma and g_c with k fixed.
        Lw = light.astype(np.float64)
        S = spec.luminance(light).reshape(N, P) if spec is not None else np.zeros((N, P), np.float32)
        wv = np.broadcast_to((Lw[:, 2] > 0)[:, None], (N, P)).astype(np.float32)
        if valid is not None:
            wv = wv * valid.reshape(N, P)
        Lb = np.broadcast_to(Lw[:, None, :], (N, P, 3))
        vv = vis.astype(np.float64)
        kg = joint_lstsq(np.concatenate([vv[..., None] * Lb, Lb], axis=2), lum - S, wv,
                         np.array([1e-6] * 3 + [0.1] * 3))
        coef = kg[:, :3]
        kd = np.clip(Lw @ coef.T.astype(np.float64), 0.0, None)  # (N, P)
        Xc = np.concatenate([(vv * kd)[..., None], Lb], axis=2)
        gc = np.zeros((P, C, 3), np.float32)
        for c in range(C):
            sol = joint_lstsq(Xc, direct.reshape(N, P, C)[..., c] - S, wv, np.array([1e-6, 0.1, 0.1, 0.1]))
            chroma[:, c] = np.clip(sol[:, 0], 0.0, 50.0)
            gc[:, c] = sol[:, 1:]
        dbase = DirectBase(kind=base, coef=coef.reshape(H, W, -1), chroma=chroma.reshape(H, W, C))
        cap = float(2.0 * max(float(direct.max(initial=0.0)), 1e-6))
        glob = GlobalModel(kind="linear", coef=gc.reshape(H, W, C, 3), chroma=None, cap=cap,
                           reason=np.zeros((H, W, C), np.uint8), rank_deficient=False)
        params["global_model"] = "linear"
    elif inp.global_ is not None:
        glob = fit_global(global_model, inp.global_, light, valid, color=global_color)
        diag["global_fallback_biquadratic"] = int((glob.reason == 1).any(axis=-1).sum())
        diag["global_zero"] = int((glob.reason == 2).all(axis=-1).sum())
        diag["global_rank_deficient"] = bool(glob.rank_deficient)
    model = CbmModel(kind=kind, base=dbase, shadow=sh, specular=spec, global_=glob, params=params,
                     diagnostics=diag, stack=stack, stack_lit=stack_lit, stack_dirs=stack_dirs, channels=C,
                     ambient=amb_img)
    return model


class TrueShadowOracle:
    """Study helper: a model rendered with given (true) shadow masks (M, H, W), to bound what shadows cost."""

    def __init__(self, model: CbmModel, vis: np.ndarray | None):
        self.model = model
        self.vis = vis
        self.kind = model.kind

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        m = self.model
        l = check_light_dirs(light_dirs)
        assert m.base is not None and self.vis is not None and len(self.vis) == len(l)
        out = (m.base.luminance(l) * self.vis)[..., None] * m.base.chroma[None]
        if m.specular is not None:
            out = out + m.specular.render(l, out.shape[-1]) * self.vis[..., None]
        if m.global_ is not None:
            out = out + m.global_.render(l)
        return apply_intensities(out, intensities, combine)

    def arrays(self) -> dict[str, np.ndarray]:
        return self.model.arrays()

    def meta(self) -> dict[str, Any]:
        return self.model.meta()


# ---- registry ------------------------------------------------------------------------------------------
def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> CbmModel:
    p = dict(meta.get("params", {}))
    base = None
    if "base.coef" in arrays:
        base = DirectBase(kind=p["base"], coef=np.asarray(arrays["base.coef"]),
                          chroma=np.asarray(arrays["base.chroma"]))
    sh: ClassifierShadow | LogisticShadow | HeightShadow | None = None
    if "shadow.height" in arrays:
        sh = HeightShadow(height=np.asarray(arrays["shadow.height"]), offset=np.asarray(arrays["shadow.offset"]),
                          scale=float(p["height_scale"]), softness=float(p["shadow_softness"]))
    elif "shadow.dist_scale" in arrays:
        sh = ClassifierShadow(coef=np.asarray(arrays["shadow.coef"]),
                              dist_scale=np.asarray(arrays["shadow.dist_scale"]))
    elif "shadow.coef" in arrays:
        sh = LogisticShadow(coef=np.asarray(arrays["shadow.coef"]), features=p.get("shadow_features", "horizon"))
    spec = None
    if "spec.eta" in arrays:
        spec = SpecularLobe(mu=np.asarray(arrays["spec.mu"]), eta=np.asarray(arrays["spec.eta"]),
                            delta=np.asarray(arrays["spec.delta"]), tint=arrays.get("spec.tint"),
                            present=np.asarray(arrays["spec.present"]), shape=p.get("spec_shape", "gaussian"),
                            space=p.get("spec_space", "light"))
    glob = None
    if "global.coef" in arrays:
        glob = GlobalModel(kind=p["global_model"], coef=np.asarray(arrays["global.coef"]),
                           chroma=arrays.get("global.chroma"), cap=float(p.get("global_cap", 1.0)),
                           reason=np.asarray(arrays["global.reason"]),
                           rank_deficient=bool(p.get("global_rank_deficient", False)))
    for k in ("global_cap", "global_rank_deficient"):
        p.pop(k, None)
    return CbmModel(kind=str(meta["kind"]), base=base, shadow=sh, specular=spec, global_=glob, params=p,
                    diagnostics=dict(meta.get("diagnostics", {})), stack=arrays.get("interp.stack"),
                    stack_lit=arrays.get("interp.lit"), stack_dirs=arrays.get("interp.light_dirs"),
                    channels=int(meta.get("channels", 3)), ambient=arrays.get("shadow.ambient"))


def _make_fit(name: str, defaults: dict[str, Any]) -> Any:
    def fit_variant(inp: FitInput, **opts: Any) -> CbmModel:
        o = {**defaults, **opts}
        return fit_cbm(inp, kind=name, **o)

    fit_variant.__name__ = f"fit_{name.replace('-', '_')}"
    fit_variant.__module__ = __name__
    return fit_variant


_DESCRIPTIONS = {
    "cbm": "CBM, ours: height-field horizon shadows, lambertian base, eq.7 highlights, cosine global per channel",
    "cbm-compact": "CBM, ours, luminance x chroma global (21 coefficients per pixel)",
    "cbm-rti": "CBM for plain RTI images (no separation): cbm + a linear global term fitted jointly with the base",
    "cbm-logistic": "CBM, ours, per-pixel horizon-logistic shadows (no height field; purely per pixel)",
    "cbm-paper-class": "CBM as in the paper: Algorithm 1 shadow classifier, bilinear base, eq.7, eq.8 global",
    "cbm-paper-interp": "CBM as in the paper: shadow interpolation of stored direct images (eqs 1-3), eq.8",
    "cbm-gaussian": "CBM (ours) with the paper's Gaussian global model (eq. 8)",
    "cbm-biquadratic": "CBM (ours) with the biquadratic global model (eq. 9)",
    "cbm-paraboloid": "CBM (ours) with the paraboloid global model (eq. 10)",
}
# the height field is integrated over the whole image (a tile would cut shadows cast across its border);
# the per-pixel variants only look at neighbours through the lobe's roughness pooling and eqs 1-3
_HALO = {"cbm-paper-interp": 16, "cbm-logistic": 4, "cbm-paper-class": 4}

for _name, _defaults in VARIANTS.items():
    _tileable = _defaults["shadow"] != "height"
    register(_name, _make_fit(_name, _defaults), _load, description=_DESCRIPTIONS[_name], input="components",
             halo=_HALO.get(_name, 0), tileable=_tileable)
