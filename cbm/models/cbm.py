"""Component Based Modeling (Kherada, Pandey, Namboodiri): direct and global components modelled apart.

``render(l) = chroma_d * base(l) * shadow(l) + tint * specular(l) + global(l)``, per pixel.

Registered variants (see docs/decisions/cbm-models.md for the study behind the defaults):

======================  ===========================================================================================
``cbm``                 ours: height-field horizon shadows (normals of the lambertian base integrated to a height
                        field, horizons marched, scale/softness/per-pixel offset fitted to the captured shadows),
                        lambertian base, a microfacet lobe around the normal (GGX or Beckmann, width and peak
                        pooled over the material, the base corrected jointly; distribution and camera height
                        chosen from the data: ``cbm.specular.fit_microfacet``), cosine global per channel,
                        and the shadow term's residual at each captured light carried to new lights by a kernel
                        in light direction (``cbm.shadows.LightResidual``: pixel-scale partial shadows and
                        geometry that is no height field; docs/decisions/hard-geometry.md).
                        30 + N numbers per pixel (2 + N + 3 + 3 + 4 + 18; N captured lights).
``cbm-height``          ``cbm`` without the shadow residual (height-field horizons alone): 30 per pixel.
``cbm-compact``         ``cbm-height`` with a luminance x chroma global: 21 per pixel.
``cbm-rti``             ``cbm-height`` for plain RTI images (no separation): + a linear global term fitted jointly
                        with the base (21 per pixel); on separated input identical to ``cbm-height``.
``cbm-logistic``        ours, purely per pixel: horizon-logistic shadow (6) instead of the height field.
``cbm-paper-class``     (:mod:`cbm.study`) the paper literally: threshold labels, Algorithm 1 classifier + distance
                        soft mask, bilinear eq. 6 base, eq. 7 lobe (per-pixel peak direction), Gaussian eq. 8 global.
``cbm-paper-interp``    (:mod:`cbm.study`) the paper's interpolation (Sec. 2.1.1, eqs. 1-3) of the stored direct
                        images, eq. 8 global.
``cbm-gaussian``,       ``cbm-height`` with the paper's global models, eq. 8 / 9 / 10.
``cbm-biquadratic``,
``cbm-paraboloid``
======================  ===========================================================================================

Each variant is a :class:`cbm.parts.CbmConfig` (:data:`CONFIGS`; :data:`VARIANTS` the same as options), and
:func:`fit_cbm` runs the parts of :mod:`cbm.parts` in order: the base, the shadow model registered under the
config's name, the highlight, the global term. The paper's variants, the study's shadow models and the
true-shadow oracle live in :mod:`cbm.study`, which the product does not import (the registries import it
on first use of one of its names).

Tiled fits (``cbm.fit.fit`` on an image larger than a tile): :func:`prepare_cbm` records the image-wide
parameters (:class:`cbm.parts.ImageParams`) on a sparse sample and, for the height-field variants, fits the
base tile by tile and integrates its normals into one height field; each tile then fits its offsets, lobe and
global part with the whole image's horizons. Memory is bounded by the tile plus O(H W) per-pixel state, and
the result does not depend on the tile size.

Plain RTI input (``inp.global_ is None``): the direct model is applied to the whole images. With
``plain_global`` (variant ``cbm-rti``), a global term linear in l (3 per channel) is fitted jointly with the
base: ``I = v (k . l) + g . l``, told apart by the shadowed samples (global light reaches cast shadows, direct
light does not). Off by default because ``auto`` fits ``cbm`` on the direct component alone.

Diagnostics (per-pixel failures are counted, never NaN): ``base_no_lit`` (pixels never lit: base 0),
``shadow_always_lit`` / ``shadow_never_lit``, ``specular_pixels``, ``global_fallback_biquadratic``,
``global_zero``, ``global_rank_deficient``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.direct_base import BASES, DirectBase, base_features, eval_base, finite, luminance, parallel_map
from cbm.global_ import GlobalModel
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.parts import (
    Band,
    BaseContext,
    BaseState,
    CbmConfig,
    CbmPrepared,
    GlobalContext,
    HighlightContext,
    ImageParams,
    LabelledBase,
    ShadowContext,
    base_model,
    direct_chroma,
    global_fitter,
    height_normals,
    highlight_fitter,
    march_floors,
    ratio_floor,
    shadow_model,
)
from cbm.shadows import (
    ClassifierShadow,
    HeightShadow,
    LightResidual,
    LogisticShadow,
    azimuth_elevation,
    biquadratic_features,
    fit_height_offsets,
    fit_height_scalars,
    fit_light_residual,
    height_fit_weights,
    height_visibility,
    integrate_normals,
    interpolate_direct,
    ratio_visibility,
    tan_horizon,
)
from cbm.specular import Anisotropy, SpecularLobe, choose_lobe, fit_specular

__all__ = ["CbmModel", "CbmConfig", "fit_cbm", "prepare_cbm", "register_variant", "CONFIGS", "VARIANTS",
           "march_floors"]

# ours: a microfacet lobe around the normal, fitted with a correction of the base (cbm.specular.fit_microfacet),
# its distribution (GGX or Beckmann) and the camera's height chosen from the data (cbm.specular.choose_lobe)
_OURS = CbmConfig(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine",
                  spec_space="normal", spec_shape="auto", spec_camera="auto")
# the product's variants (the paper's, cbm-paper-class and cbm-paper-interp, are cbm.study's)
CONFIGS: dict[str, CbmConfig] = {
    # the shadow residual on `cbm-phys` alone (measured on the Mitsuba scenes: docs/decisions/hard-geometry.md);
    # the other variants keep the height-field term of issue 15 as it was, 30 numbers per pixel. The name `cbm`
    # is `cbm-phys` completed by a residual component (cbm.models.cbm_residual)
    "cbm-phys": CbmConfig.from_options(_OURS, shadow_residual=True),
    "cbm-height": _OURS,
    # the other physical candidate of `cbm` (cbm.models.cbm_residual.PHYSICAL_CANDIDATES): per-pixel horizons
    # fitted to the shadow observations, where the surface is no height field (undercut pores)
    "cbm-horizon": CbmConfig.from_options(_OURS, shadow="logistic", shadow_residual=True),
    "cbm-compact": CbmConfig.from_options(_OURS, global_color="lrgb"),
    "cbm-rti": CbmConfig.from_options(_OURS, plain_global=True),
    "cbm-logistic": CbmConfig.from_options(_OURS, shadow="logistic"),
    "cbm-gaussian": CbmConfig.from_options(_OURS, global_model="gaussian"),
    "cbm-biquadratic": CbmConfig.from_options(_OURS, global_model="biquadratic"),
    "cbm-paraboloid": CbmConfig.from_options(_OURS, global_model="paraboloid"),
}
# the same as options (``fit_cbm(inp, **VARIANTS[name])``; those equal to CbmConfig's defaults left out)
VARIANTS: dict[str, dict[str, Any]] = {name: cfg.options() for name, cfg in CONFIGS.items()}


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
    shadow_residual: LightResidual | None = None  # the shadow term's residual at the fit lights, carried over
    _memo: dict[bool, np.ndarray] = field(default_factory=dict, repr=False)
    _render_cache: dict[str, Any] = field(default_factory=dict, init=False, repr=False)  # cbm_render's (not replace()d)

    # ---- rendering ------------------------------------------------------------------------------------
    def shadow_mask(self, light_dirs: np.ndarray, ambient: bool = True) -> np.ndarray:
        """(M, H, W) shadow mask of the direct component (1 where no shadow term); ``ambient=False``: the
        cast-shadow visibility alone, without the light a plain-RTI fit found left in shadow."""
        l = check_light_dirs(light_dirs)
        if isinstance(self.shadow, ClassifierShadow):
            return self.shadow.mask(l, soft=bool(self.params.get("soft_mask", True)))
        if isinstance(self.shadow, LogisticShadow | HeightShadow):
            v = self.shadow.mask(l)
            if ambient and self.ambient is not None:
                v = v + (1.0 - v) * self.ambient[None]
            if self.shadow_residual is None:
                return v
            return self.shadow_residual.apply(v, l, self._fit_visibility(ambient))
        assert self.base is not None
        H, W = self.base.coef.shape[:2]
        return np.ones((len(l), H, W), np.float32)

    def _fit_visibility(self, ambient: bool) -> np.ndarray:
        """The shadow term's own visibility (N, H, W) at the residual's captured lights (cached)."""
        assert self.shadow_residual is not None and isinstance(self.shadow, LogisticShadow | HeightShadow)
        if ambient not in self._memo:
            l = self.shadow_residual.light_dirs
            v = self.shadow.mask(l)
            if ambient and self.ambient is not None:
                v = v + (1.0 - v) * self.ambient[None]
            self._memo[ambient] = v
        return self._memo[ambient]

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
            spec = self.specular.render(l, out.shape[-1])
            if self.specular.space == "normal":  # fitted as vis * D: a highlight needs the light to arrive
                vis = self.shadow_mask(l, ambient=False)
                if self.specular.metal is not None:  # the shadows come from a base a metal does not have
                    vis = np.where(self.specular.metal[None], 1.0, vis)
                spec *= vis[..., None]
            out = out + spec
        return out.astype(np.float32)

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        from cbm.models import cbm_render

        l = check_light_dirs(light_dirs)
        if cbm_render.supported(self):  # the same values, in cache-sized bands, each term once
            return apply_intensities(cbm_render.render_parts(self, l)["full"], intensities, combine)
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
        if self.shadow_residual is not None:
            a["shadow.residual"] = self.shadow_residual.residual
            a["shadow.residual_dirs"] = self.shadow_residual.light_dirs
        if self.specular is not None:
            a["spec.mu"] = self.specular.mu
            a["spec.eta"] = self.specular.eta
            a["spec.delta"] = self.specular.delta
            a["spec.present"] = self.specular.present
            if self.specular.tint is not None:
                a["spec.tint"] = self.specular.tint
            if self.specular.metal is not None:
                a["spec.metal"] = self.specular.metal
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
            "shared_arrays": (["interp.light_dirs"] if self.stack is not None else [])
            + (["shadow.residual_dirs"] if self.shadow_residual is not None else []),
            # a tile without a metal pixel stores no metal lobe: its rows are white (tint) and not metal
            "optional_arrays": {"spec.tint": 1.0, "spec.metal": False} if self.specular is not None else {},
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
            if self.shadow_residual is not None:
                b["shadow_residual"] = self.shadow_residual.n_coefficients
        if self.specular is not None:
            b["specular"] = self.specular.n_coefficients
        if self.global_ is not None:
            b["global"] = self.global_.n_coefficients
        return b

    @property
    def n_coefficients(self) -> int:
        return int(sum(self.coefficient_breakdown().values()))



# ---------------------------------------------------------------------------------------------------------
def fit_cbm(inp: FitInput, config: CbmConfig | None = None, *, kind: str = "cbm-phys",
            prepared: CbmPrepared | None = None, params: ImageParams | None = None, **options: Any) -> CbmModel:
    """Fit a CBM variant to ``inp`` (see the module docstring and :data:`CONFIGS`).

    Parameters
    ----------
    inp : FitInput
        The direct (and, when separated, global) component of a band of rows or the whole image.
    config : CbmConfig, optional
        The variant's options (default: ``CbmConfig()``); ``options`` replace single fields of it
        (``fit_cbm(inp, **VARIANTS["cbm-phys"])``; unknown names are a ValueError).
    kind : str
        The registered name the model is stored as.
    prepared : CbmPrepared, optional
        From :func:`prepare_cbm`: ``inp`` is the row band of a tiled fit starting at ``inp.row0``, and the
        image-wide parameters and state are replayed.
    params : ImageParams, optional
        Filled in with the image-wide parameters as the fit records them (a tiled fit records them on a
        sample; default: a fresh record, or the prepared one's copy).

    Shadow models (``config.shadow``) are looked up by name (:func:`cbm.parts.shadow_model`): the study's
    ``true`` is fitted like ``none`` but with lit labels for the lobe (wrap the model in
    ``cbm.study.TrueShadowOracle`` to render with given masks).
    """
    cfg = CbmConfig.from_options(config, **options) if options or config is None else config
    p = params if params is not None else (ImageParams() if prepared is None else prepared.params.copy())
    band = Band.of(inp)
    N, H, W, C = band.shape
    base = LabelledBase().fit(BaseContext(band, cfg, p, prepared))
    diag = _base_diagnostics(band, base, cfg)
    # with a white lobe the chroma is measured once the highlights are taken out (below)
    chroma = np.ones((H * W, C), np.float32) if cfg.fits_highlight and not cfg.spec_tint else \
        direct_chroma(band, base.fitw)
    mparams: dict[str, Any] = {k: getattr(cfg, k) for k in _PARAM_FIELDS}
    pred = eval_base(cfg.base, base.coef, band.light).T  # (N, P)
    sh = shadow_model(cfg.shadow).fit(ShadowContext(band, base, pred, cfg, p, prepared))
    mparams.update(sh.params)
    diag.update(sh.diagnostics)
    coef, spec, spec_fit = base.coef, None, None
    if cfg.fits_highlight:
        hl = highlight_fitter(cfg).fit(HighlightContext(band, base, pred, sh.vis, chroma, cfg, p))
        spec, coef = hl.lobe, hl.coef
        mparams.update(hl.params)
        diag["specular_pixels"] = band.count(spec.present)
        spec_fit = spec.luminance(band.light).reshape(N, -1)  # the lobe at the fit lights, as rendered
        if spec.space == "normal":
            spec_fit = spec_fit * sh.vis
        if not cfg.spec_tint:
            # highlights are the light's colour: take them out before the diffuse chroma is measured, or
            # their tails pull the chroma of a dark, saturated material toward white
            chroma = direct_chroma(band, base.fitw, spec_fit)
    glob = None
    fitter, plain = global_fitter(cfg, band)
    mparams["plain_global"] = plain
    if fitter is not None:
        g = fitter.fit(GlobalContext(band, coef, chroma, sh.vis, spec_fit, cfg, p))
        glob = g.global_
        coef = coef if g.coef is None else g.coef
        chroma = chroma if g.chroma is None else g.chroma
        mparams.update(g.params)
        diag.update(g.diagnostics)
    return CbmModel(kind=kind, base=base_model(cfg, coef, chroma, H, W), shadow=sh.shadow, specular=spec,
                    global_=glob, params=mparams, diagnostics=diag, stack=sh.stack, stack_lit=sh.stack_lit,
                    stack_dirs=sh.stack_dirs, channels=C, ambient=sh.ambient, shadow_residual=sh.residual)


# the options a model's params record (in this order)
_PARAM_FIELDS = ("shadow", "labels", "base", "specular", "global_model", "global_color", "shadow_features", "prior",
                 "spatial", "use_normals", "spec_tint", "soft_mask", "spec_shape", "spec_space", "spec_fill", "ambient",
                 "plain_global", "shadow_residual")


def _base_diagnostics(band: Band, base: BaseState, cfg: CbmConfig) -> dict[str, Any]:
    """Pixels never lit, and the light-set degeneracies (one ring, fewer lights than terms): the fits stay
    finite (ridge / pinv minimum-norm solutions), recorded so a user knows which terms the data could not
    determine."""
    light = band.light
    diag: dict[str, Any] = {"base_no_lit": band.count(base.lit.sum(0) == 0)}
    for name, X in (("base", base_features(cfg.base, light)), ("shadow_classifier", biquadratic_features(light))):
        diag[f"{name}_rank_deficient"] = bool(np.linalg.matrix_rank(X.astype(np.float64), tol=1e-6) < X.shape[1])
    el = np.degrees(np.arcsin(np.clip(light[:, 2], -1, 1)))
    diag["light_elevation_range_deg"] = [float(el.min()), float(el.max())] if len(el) else [0.0, 0.0]
    return diag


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
                            space=p.get("spec_space", "light"),
                            camera=None if p.get("spec_camera") is None else tuple(p["spec_camera"]),
                            metal=arrays.get("spec.metal"),
                            aniso=None if p.get("spec_aniso") is None else Anisotropy(*p["spec_aniso"]))
    glob = None
    if "global.coef" in arrays:
        glob = GlobalModel(kind=p["global_model"], coef=np.asarray(arrays["global.coef"]),
                           chroma=arrays.get("global.chroma"), cap=float(p.get("global_cap", 1.0)),
                           reason=np.asarray(arrays["global.reason"]),
                           rank_deficient=bool(p.get("global_rank_deficient", False)))
    for k in ("global_cap", "global_rank_deficient"):
        p.pop(k, None)
    res = None
    if "shadow.residual" in arrays:
        res = LightResidual(residual=np.asarray(arrays["shadow.residual"]),
                            light_dirs=np.asarray(arrays["shadow.residual_dirs"]),
                            width_el=float(p["residual_width_el"]), width_az=float(p["residual_width_az"]),
                            floor=float(p["residual_floor"]))
    return CbmModel(kind=str(meta["kind"]), base=base, shadow=sh, specular=spec, global_=glob, params=p,
                    diagnostics=dict(meta.get("diagnostics", {})), stack=arrays.get("interp.stack"),
                    stack_lit=arrays.get("interp.lit"), stack_dirs=arrays.get("interp.light_dirs"),
                    channels=int(meta.get("channels", 3)), ambient=arrays.get("shadow.ambient"), shadow_residual=res)

def _make_fit(name: str, config: CbmConfig) -> Any:
    def fit_variant(inp: FitInput, **opts: Any) -> CbmModel:
        return fit_cbm(inp, config, kind=name, **opts)

    fit_variant.__name__ = f"fit_{name.replace('-', '_')}"
    fit_variant.__module__ = __name__
    return fit_variant


# pixels of the sparse sample the image-wide scalars of a tiled fit are recorded on
SAMPLE_PIXELS = 4096
# rows x columns of the full-resolution sample the height scale and softness are chosen on
SCALAR_SAMPLE_PIXELS = 4096


def _config(config: CbmConfig | None, opts: dict[str, Any]) -> CbmConfig:
    """``config`` with the fit options ``opts`` (those of a tiled fit's machinery left out)."""
    return CbmConfig.from_options(config, **{k: v for k, v in opts.items() if k != "prepared"})


def tile_halo(opts: dict[str, Any] | CbmConfig) -> int:
    """Rows of context a CBM tile needs: the radius of the neighbourhood the lobe's fall-off is chosen over
    (7 px; 15 px to fill unobserved lobes); a shadow model may look further (the interpolation variant's
    eqs 1-3). ``opts``: a config or options (:data:`VARIANTS`)."""
    cfg = opts if isinstance(opts, CbmConfig) else _config(None, opts)
    h = 7 // 2
    if cfg.spec_fill:
        h = max(h, 15 // 2)
    return max(h, shadow_model(cfg.shadow).halo)


def prepare_cbm(inp: FitInput, config: CbmConfig | None = None, *, tile_pixels: int, kind: str = "cbm-phys",
                progress: Callable[[int, int], None] | None = None, **options: Any) -> CbmPrepared | None:
    """Image-wide state a tiled fit of ``inp`` shares between its tiles (None when one tile holds it all).

    1. The image-wide parameters (bright levels, ratio floors, noise levels, caps: :class:`ImageParams`) are
       recorded by fitting a sparse sample of the image (every k-th row and column, ~``SAMPLE_PIXELS``).
    2. Height-field variants: the base (and its labels) tile by tile, in parallel; the height field
       integrated from its normals (one (H, W) array: a tile would cut shadows cast across its border); the
       height scale and softness on ~``SCALAR_SAMPLE_PIXELS`` pixels of evenly spread rows at full
       resolution (horizons marched on the whole field).
    Memory: the input, O(H W) per-pixel state (3 coefficients, 2 x N bits, the height) and the tiles at work.
    ``progress(done, total)`` is called as the base's tiles complete.
    """
    from cbm.fit import tile_rows

    cfg = _config(config, options)
    H, W, _ = inp.shape
    rows = tile_rows(tile_pixels, W, H, tile_halo(cfg))
    if rows >= H:
        return None
    k = max(1, math.ceil(math.sqrt(H * W / SAMPLE_PIXELS)))
    p = ImageParams()
    sample = inp.strided(k)
    if not shadow_model(cfg.shadow).height_field:  # purely per-pixel variants: every parameter from the sample
        fit_cbm(sample, cfg, kind=kind, params=p)
        p.image_shape = (H, W)  # the sample's is smaller (the lobe's camera is in image widths)
        return CbmPrepared(params=p)
    light = np.asarray(inp.light_dirs, np.float32)
    # the base's parameters on the sample; those of later steps need the height field, so come further down
    hk, wk = sample.shape[:2]
    lum_k = luminance(finite(np.asarray(sample.direct, np.float32))).reshape(inp.n_lights, -1)
    valid_k = sample.valid_or_none()
    st_k = LabelledBase().state(lum_k, light, cfg, None if valid_k is None else valid_k.reshape(lum_k.shape), hk,
                                wk, p)
    p.shadow_floor = ratio_floor(eval_base(cfg.base, st_k.coef, light).T)
    if inp.global_ is not None:
        p.global_cap = _global_cap(inp, cfg.global_color)
    elif cfg.plain_global:
        p.plain_cap = 2.0 * max(_band_max(inp.direct), 1e-6)
    coef, lit_b, fitw_b = _image_base(inp, cfg, p, rows, progress)
    height = integrate_normals(height_normals(cfg.base, coef.reshape(H * W, -1), H, W))
    scale, softness = _height_scalars(inp, cfg, p, coef, lit_b, height)
    return CbmPrepared(params=p, coef=coef, lit=lit_b, fitw=fitw_b, height=height, scale=scale, softness=softness)


def _image_base(inp: FitInput, cfg: CbmConfig, p: ImageParams, rows: int,
                progress: Callable[[int, int], None] | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The base of the whole image, band by band in parallel with the image-wide parameters ``p``:
    coefficients (H, W, F), lit labels and fit weights bit-packed over the lights (H, W, ceil(N / 8))."""
    from cbm.fit import tile_windows

    H, W, _ = inp.shape
    N = inp.n_lights
    light = np.asarray(inp.light_dirs, np.float32)

    def band_state(window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a0, a1, r0, r1 = window
        t = inp.rows(a0, a1)
        lum = luminance(finite(np.asarray(t.direct, np.float32))).reshape(N, -1)
        valid = t.valid_or_none()
        st = LabelledBase().state(lum, light, cfg, None if valid is None else valid.reshape(lum.shape), a1 - a0, W,
                                  p.copy())
        c0, c1 = (r0 - a0) * W, (r1 - a0) * W

        def pack(b: np.ndarray) -> np.ndarray:
            return np.packbits(np.ascontiguousarray(b[:, c0:c1].T), axis=-1).reshape(r1 - r0, W, -1)

        return st.coef[c0:c1].reshape(r1 - r0, W, -1), pack(st.lit), pack(st.fitw)

    parts = parallel_map(band_state, tile_windows(H, rows, tile_halo(cfg)), progress)
    return (np.concatenate([x[0] for x in parts]), np.concatenate([x[1] for x in parts]),
            np.concatenate([x[2] for x in parts]))


def _height_scalars(inp: FitInput, cfg: CbmConfig, p: ImageParams, coef: np.ndarray, lit_b: np.ndarray,
                    height: np.ndarray) -> tuple[float, float]:
    """The height field's scale and softness at full resolution on evenly spread rows (whole rows: marching
    is per row); with a highlight, the final lobe's noise levels (and, where chosen from the data, its
    distribution and camera) on the same pixels, recorded in ``p``."""
    H, W, _ = inp.shape
    N = inp.n_lights
    light = np.asarray(inp.light_dirs, np.float32)
    n_rows = int(min(H, max(16, math.ceil(SCALAR_SAMPLE_PIXELS / W))))
    rs = np.unique(np.linspace(0, H - 1, n_rows).round().astype(int))
    cs = slice(None, None, max(1, (len(rs) * W) // SCALAR_SAMPLE_PIXELS))
    az, el = azimuth_elevation(light)
    th = np.stack([x[:, cs].ravel() for x in parallel_map(lambda a: tan_horizon(height, a, rows=rs), list(az))])
    lum_s = luminance(finite(np.asarray(inp.direct[:, rs][:, :, cs], np.float32))).reshape(N, -1)
    coef_s = np.ascontiguousarray(coef[rs][:, cs]).reshape(-1, coef.shape[-1])
    pred_s = eval_base(cfg.base, coef_s, light).T
    assert p.shadow_floor is not None
    target, ok = ratio_visibility(lum_s, pred_s, p.shadow_floor)
    wt = np.where(ok, pred_s, 0.0)
    if inp.valid is not None:
        wt = wt * np.asarray(inp.valid[:, rs][:, :, cs]).reshape(N, -1)
    y, w2 = height_fit_weights(target, wt)
    scale, softness = fit_height_scalars(th, y, w2, el)
    if cfg.specular:
        # the final lobe's noise levels, on the same pixels: their offsets, visibility and residual
        off = fit_height_offsets(th, y, w2, el, scale, softness)
        vis = height_visibility(th, off, el, scale, softness)
        if cfg.shadow_residual:  # the lobe is fitted under the corrected visibility, as in the tiles
            v3 = vis.reshape(N, 1, -1)
            vis = fit_light_residual(target, vis, wt, light, (1, vis.shape[1])).apply(v3, light, v3).reshape(N, -1)
        lit_s = np.unpackbits(lit_b[rs][:, cs], axis=-1, count=N).reshape(-1, N).T.astype(np.float32)
        rec: dict[str, float] = {}
        S = lum_s.shape[1]
        fit_specular((lum_s - vis * pred_s).reshape(N, S, 1), (vis * lit_s).reshape(N, S, 1), light, record=rec)
        p.final_noise = (rec["noise"], rec["scale"])
        p.image_shape = (H, W)
        shape_o, cam_o = cfg.spec_shape, cfg.camera_widths
        if cfg.spec_space == "normal" and (shape_o == "auto" or cam_o is None):
            cols = np.arange(W)[cs]
            grid = (N, len(rs), len(cols))
            p.lobe = choose_lobe((lum_s - vis * pred_s).reshape(grid), lit_s.reshape(grid) > 0.5, vis.reshape(grid),
                                 light, coef_s, base_features(cfg.base, light), rs, cols, (H, W), shape_o, cam_o,
                                 image_noise=(float(rec["noise"]), float(rec["scale"])))
    return scale, softness


def _band_max(a: np.ndarray, of: Callable[[np.ndarray], np.ndarray] | None = None, rows: int = 64) -> float:
    """Largest finite value of an (N, H, W, C) stack (or of ``of`` of it, e.g. its luminance), visited in row
    bands (no full-size temporary)."""
    m = 0.0
    for r0 in range(0, a.shape[1], rows):
        band = finite(np.asarray(a[:, r0 : r0 + rows], np.float32))
        m = max(m, float((band if of is None else of(band)).max(initial=0.0)))
    return m


def _global_cap(inp: FitInput, color: str) -> float:
    """:func:`fit_global`'s render cap for the whole image (twice its largest fitted value)."""
    assert inp.global_ is not None
    return float(2.0 * max(_band_max(inp.global_, None if color == "rgb" else luminance), 1e-6))


def _make_prepare(name: str, config: CbmConfig) -> Any:
    def prepare_variant(inp: FitInput, *, tile_pixels: int, progress: Callable[[int, int], None] | None = None,
                        **opts: Any) -> dict[str, Any]:
        if opts.get("prepared") is not None:
            return opts
        prep = prepare_cbm(inp, _config(config, opts), tile_pixels=tile_pixels, kind=name, progress=progress)
        return opts if prep is None else {**opts, "prepared": prep}

    return prepare_variant


def register_variant(name: str, config: CbmConfig, description: str) -> None:
    """Register a CBM variant (a name for a config) with the model registry (``cbm fit --model NAME``)."""
    register(name, _make_fit(name, config), _load, description=description, input="components",
             halo=lambda opts: tile_halo(_config(config, opts)), prepare=_make_prepare(name, config))


_DESCRIPTIONS = {
    "cbm-phys": "CBM's physical terms alone (the cbm of issue 16's first round): height-field horizon shadows + their "
                "residual between the captured lights, lambertian base, microfacet/metal lobes, cosine global",
    "cbm-compact": "CBM, ours, luminance x chroma global (21 coefficients per pixel)",
    "cbm-height": "CBM, ours, without the shadow residual: height-field horizons alone (the cbm of issue 15)",
    "cbm-horizon": "CBM's physical terms with per-pixel horizon-logistic shadows (no height field) + their residual "
                   "between the captured lights",
    "cbm-rti": "CBM for plain RTI images (no separation): cbm + a linear global term fitted jointly with the base",
    "cbm-logistic": "CBM, ours, per-pixel horizon-logistic shadows (no height field; purely per pixel)",
    "cbm-gaussian": "CBM (ours) with the paper's Gaussian global model (eq. 8)",
    "cbm-biquadratic": "CBM (ours) with the biquadratic global model (eq. 9)",
    "cbm-paraboloid": "CBM (ours) with the paraboloid global model (eq. 10)",
}
# the height field is integrated over the whole image before tiling (prepare_cbm); tiles then need context
# only for the lobe's roughness pooling, and the per-pixel variants for eqs 1-3 / the logistic's neighbours
for _name, _cfg in CONFIGS.items():
    register_variant(_name, _cfg, _DESCRIPTIONS[_name])
