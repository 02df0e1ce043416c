"""The parts a CBM fit is made of (``cbm.models.cbm.fit_cbm`` runs them in order).

``render(l) = chroma * base(l) * shadow(l) + highlight(l) + global(l)``: one part per physical component,
each a :class:`typing.Protocol` that fits from a typed context (a frozen dataclass holding what that part
needs: the band of rows being fitted, the parts fitted before it, the variant's :class:`CbmConfig`, the
image-wide :class:`ImageParams`) and returns what it fitted, which then masks or renders:

==============  =============================  ==================================================================
component       fitter protocol                implementations
==============  =============================  ==================================================================
base            :class:`BaseFitter`            :class:`LabelledBase` (lit labels and base fitted in turn)
shadow          :class:`ShadowFitter`          registered by name (:func:`register_shadow`, :func:`shadow_model`):
                                               ``height``, ``logistic``, ``none`` here; the study models
                                               (``classifier``, ``interp``, ``true``) in :mod:`cbm.study`
highlight       :class:`HighlightFitter`       :class:`MicrofacetHighlight` (around the normal),
                                               :class:`Eq7Highlight` (eq. 7 in light or half-vector space)
global          :class:`GlobalFitter`          :class:`SeparatedGlobal` (the separated component),
                                               :class:`PlainGlobal` (linear in l, jointly with the base)
==============  =============================  ==================================================================

A new shadow model is a class with the :class:`ShadowFitter` attributes (:class:`ShadowModelBase` gives
their defaults) and ``fit``, registered under its name; ``CbmConfig(shadow=name)`` then selects it.

Image-wide parameters (:class:`ImageParams`): bright levels, ratio floors, noise levels, caps, the lobe's
distribution and camera. A whole-image fit records each from its own data; the tiles of a tiled fit replay
the values recorded on a sparse sample of the whole image (``cbm.models.cbm.prepare_cbm``), so that no
tile's fit depends on what else lies in the tile and the tiles agree with each other.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from numbers import Integral, Real
from typing import Any, Protocol, TypeVar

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
    parallel_map,
    percentile_high,
)
from cbm.global_ import GLOBAL_MODELS, GlobalModel, fit_global
from cbm.shadows import (
    OFFSETS_DEG,
    ClassifierShadow,
    HeightShadow,
    LightResidual,
    LogisticShadow,
    azimuth_elevation,
    bright_levels,
    fit_height_offsets,
    fit_height_shadow,
    fit_light_residual,
    fit_logistic,
    height_fit_weights,
    height_visibility,
    ratio_visibility,
    tan_horizon,
    threshold_labels,
)
from cbm.specular import (
    SHAPES,
    TAILS,
    Anisotropy,
    SpecularLobe,
    camera_above_centre,
    choose_lobe,
    fit_microfacet,
    fit_specular,
    with_metal,
)

__all__ = [
    "CbmConfig", "ImageParams", "CbmPrepared", "Band", "BaseState", "BaseContext", "ShadowContext", "ShadowFit",
    "HighlightContext", "HighlightFit", "GlobalContext", "GlobalFit", "BaseFitter", "ShadowFitter",
    "HighlightFitter", "GlobalFitter", "ShadowModelBase", "register_shadow", "shadow_model", "shadow_names",
    "LabelledBase", "MicrofacetHighlight", "Eq7Highlight", "SeparatedGlobal", "PlainGlobal", "highlight_fitter",
    "global_fitter",
]

LOBE_SAMPLE_PIXELS = 4096  # pixels the lobe's distribution and camera are chosen on
LABELS = ("ratio", "threshold")


def camera_option(value: str | float) -> float | None:
    """``spec_camera``: "auto" (None: chosen from the data), "distant" (inf) or a height in image widths."""
    if value == "auto":
        return None
    if value == "distant":
        return float("inf")
    try:
        h = float(value)
    except (TypeError, ValueError):
        h = float("nan")
    if not h > 0:
        raise ValueError(f"spec_camera must be 'auto', 'distant' or a camera height in image widths > 0, got {value!r}")
    return h


# ---- configuration -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CbmConfig:
    """The options of a CBM variant (``cbm.models.cbm.VARIANTS`` names the registered ones), checked when made.

    ``shadow``: a registered shadow model (:func:`shadow_names`: ``height``, ours, height-field horizon;
    ``logistic``, ours, per-pixel horizon-logistic; ``none``; the study's ``classifier`` (Algorithm 1),
    ``interp`` (Sec. 2.1.1) and ``true`` (fitted like ``none`` but with lit labels for the lobe)).
    ``labels``: ``ratio`` (lit where the sample reaches half the unshadowed base) or ``threshold`` (the
    paper's). ``base``: a direct base of :data:`cbm.direct_base.BASES`. ``specular``: fit a highlight;
    ``spec_space`` ``normal`` (a microfacet lobe around the normal, ``spec_shape`` "auto" or one of
    :data:`cbm.specular.TAILS`, ``spec_camera`` "auto", "distant" or a height in image widths) or eq. 7's
    ``light`` / ``half`` (``spec_shape`` one of :data:`cbm.specular.SHAPES`, ``spec_fill``: fill unobserved
    lobes); ``spec_tint``: a coloured highlight; ``use_normals``: the mirror direction as a peak candidate;
    ``spec_metal``: the metal path (:func:`cbm.specular.with_metal`); ``spec_loo``: the lobe's leave-one-out
    test (:func:`cbm.specular.loo_supported`).
    ``refine_base``: lobe/base refits before the shadows. ``global_model`` / ``global_color``: the separated
    global component's model. ``shadow_features``, ``prior``, ``spatial``: the logistic shadow's;
    ``soft_mask``: the classifier's distance soft mask. ``ambient``: the fraction of the base left in cast
    shadow (plain RTI input); ``plain_global``: a global term linear in l fitted jointly with the base on
    plain RTI input (height-field shadows and a lambertian base only). ``shadow_residual``: the ratio shadow
    models (``height``, ``logistic``) also keep what they got wrong at each captured light and carry it to new
    lights by a kernel in light direction (:class:`cbm.shadows.LightResidual`, N numbers per pixel).
    """

    shadow: str = "logistic"
    labels: str = "ratio"
    base: str = "lambert"
    specular: bool = True
    global_model: str = "gaussian"
    global_color: str = "rgb"
    shadow_features: str = "horizon"
    prior: float = 1e-2
    spatial: float = 0.0
    use_normals: bool = True
    spec_tint: bool = False
    soft_mask: bool = True
    refine_base: int = 1
    spec_shape: str = "gaussian"
    spec_space: str = "light"
    spec_fill: bool = False
    spec_camera: str | float = "auto"
    ambient: bool = False
    plain_global: bool = False
    shadow_residual: bool = False
    spec_metal: bool = True
    spec_loo: bool = False

    def __post_init__(self) -> None:
        if self.base not in BASES:
            raise ValueError(f"base must be one of {sorted(BASES)}, got {self.base!r}")
        if (self.spec_space == "normal") != (self.spec_shape in (*TAILS, "auto")):
            raise ValueError(f"spec_shape {self.spec_shape!r} does not go with spec_space {self.spec_space!r}: the "
                             f"lobe around the normal takes 'auto' or one of {sorted(TAILS)}, eq. 7's (light, half) "
                             f"one of {list(SHAPES)}")
        camera_option(self.spec_camera)
        if self.global_model not in GLOBAL_MODELS:
            raise ValueError(f"global_model must be one of {sorted(GLOBAL_MODELS)}, got {self.global_model!r}")
        if self.labels not in LABELS:
            raise ValueError(f"labels must be one of {list(LABELS)}, got {self.labels!r}")
        if isinstance(self.refine_base, bool) or not isinstance(self.refine_base, Integral) or self.refine_base < 0:
            raise ValueError(f"refine_base must be an integer >= 0, got {self.refine_base!r}")
        for name in ("prior", "spatial"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, Real) or not v >= 0:
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        shadow_model(self.shadow)  # unknown names fail here

    @classmethod
    def from_options(cls, config: CbmConfig | None = None, /, **options: Any) -> CbmConfig:
        """``config`` (default: the defaults) with ``options`` replaced; unknown names are a ValueError."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(options) - known)
        if unknown:
            raise ValueError(f"unknown CBM option(s) {unknown}; known: {sorted(known)}")
        return dataclasses.replace(config if config is not None else cls(), **options)

    def options(self) -> dict[str, Any]:
        """The options that differ from the defaults (what ``from_options`` makes this config from)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if getattr(self, f.name) != f.default}

    @property
    def camera_widths(self) -> float | None:
        return camera_option(self.spec_camera)

    @property
    def shadow_fitter(self) -> ShadowFitter:
        return shadow_model(self.shadow)

    @property
    def refines_base(self) -> bool:
        """Whether the base is refitted around a first lobe: highlights bias the normals of a lambertian base
        fitted with ratio labels (a shadow model that keeps the direct images has no lobe)."""
        return bool(self.specular and self.refine_base and self.labels == "ratio" and self.base.startswith("lambert")
                    and not self.shadow_fitter.keeps_direct_images)

    @property
    def fits_highlight(self) -> bool:
        return bool(self.specular and not self.shadow_fitter.keeps_direct_images)


# ---- image-wide parameters -----------------------------------------------------------------------------
Noise = tuple[float, float]  # (noise level, scale) of a highlight detection (cbm.specular._detect)
T = TypeVar("T")


@dataclass
class ImageParams:
    """The image-wide scalars of a fit, filled in as the fit reaches them (None / empty: not yet).

    ``bright``: each image's bright level (N,); ``label_floors``: the ratio floor of each labelling
    iteration; ``refine_noise`` / ``refine_floors``: the noise levels and ratio floors of each base
    refinement; ``shadow_floor``: the ratio floor of the shadow targets; ``final_noise``: the final lobe's
    noise levels; ``image_shape``: (H, W) of the whole image (the lobe's camera is in image widths);
    ``lobe``: the microfacet distribution and camera height chosen; ``global_cap`` / ``plain_cap``: the
    global term's render cap. Replaying (a tile): a value already here is used, not computed again.
    """

    bright: np.ndarray | None = None
    label_floors: tuple[float, ...] = ()
    refine_noise: tuple[Noise, ...] = ()
    refine_floors: tuple[float, ...] = ()
    shadow_floor: float | None = None
    final_noise: Noise | None = None
    image_shape: tuple[int, int] | None = None
    lobe: tuple[str, float] | None = None
    global_cap: float | None = None
    plain_cap: float | None = None
    metal: tuple[float, float] | None = None

    def copy(self) -> ImageParams:
        """A copy a tile may fill in without touching the recorded values."""
        return dataclasses.replace(self)


def nth(values: tuple[T, ...], i: int, compute: Callable[[], T]) -> tuple[T, ...]:
    """``values`` with its ``i``-th entry computed where it is not there yet (the entries come in order)."""
    if i < len(values):
        return values
    if i != len(values):
        raise ValueError(f"image parameter {i} recorded before {len(values)}")
    return (*values, compute())


def as_noise(v: Noise | None) -> Noise | None:
    return None if v is None else (float(v[0]), float(v[1]))


def ratio_floor(pred: np.ndarray) -> float:
    """1e-3 of the base's 99th-percentile prediction (at least 1e-9): below it a ratio says nothing. The
    percentile does not depend on the order of the values, so they are read in memory order."""
    flat = pred.T if pred.T.flags.c_contiguous else pred
    return 1e-3 * max(percentile_high(flat, 99), 1e-6)


@dataclass(frozen=True, eq=False)
class CbmPrepared:
    """What a tiled CBM fit shares between its tiles, made once on the whole image
    (``cbm.models.cbm.prepare_cbm``).

    ``params``: the image-wide parameters recorded on a sparse pixel sample. For the height-field variants
    also the per-pixel base state of the whole image (fitted tile by tile: base coefficients (H, W, F), lit
    labels and fit weights bit-packed over the lights (H, W, ceil(N / 8))), the height field integrated from
    its normals, and the image-wide height scale and softness.
    """

    params: ImageParams
    coef: np.ndarray | None = None
    lit: np.ndarray | None = None
    fitw: np.ndarray | None = None
    height: np.ndarray | None = None
    scale: float = 1.0
    softness: float = 0.02

    def state(self, r0: int, r1: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(lit (N, P), fit weights (N, P), coefficients (P, F)) of rows [r0, r1)."""
        assert self.coef is not None and self.lit is not None and self.fitw is not None
        F = self.coef.shape[-1]

        def unpack(b: np.ndarray) -> np.ndarray:
            bits = np.unpackbits(b[r0:r1], axis=-1, count=n).reshape(-1, n)
            return np.ascontiguousarray(bits.T).astype(bool)

        return unpack(self.lit), unpack(self.fitw), np.ascontiguousarray(self.coef[r0:r1]).reshape(-1, F)


# ---- contexts and results ------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Band:
    """The rows being fitted (a tile, or the whole image): the input, its finite direct component (N, H, W,
    C) float32 and luminance (N, P), the lights (N, 3) float32, the valid samples (N, H, W) or None, the
    image row of its first row and the rows it owns (its other rows are context)."""

    inp: FitInput
    direct: np.ndarray
    lum: np.ndarray
    light: np.ndarray
    valid: np.ndarray | None
    row0: int
    core: tuple[int, int]

    @classmethod
    def of(cls, inp: FitInput) -> Band:
        direct = finite(np.asarray(inp.direct, np.float32))
        N, H = direct.shape[:2]
        return cls(inp, direct, luminance(direct).reshape(N, -1), np.asarray(inp.light_dirs, np.float32),
                   inp.valid_or_none(), int(inp.row0), inp.core if inp.core is not None else (0, H))

    @property
    def shape(self) -> tuple[int, int, int, int]:
        N, H, W, C = self.direct.shape
        return N, H, W, C

    def valid_flat(self) -> np.ndarray | None:
        return None if self.valid is None else self.valid.reshape(self.lum.shape)

    def count(self, m: np.ndarray) -> int:
        """Pixels where ``m`` (P,) or (H, W) holds, over the rows the band owns (not its context rows)."""
        _, H, W, _ = self.shape
        c0, c1 = self.core
        return int(np.asarray(m).reshape(H, W)[c0:c1].sum())


@dataclass(frozen=True, eq=False)
class BaseState:
    """The unshadowed base: lit labels and base-fit weights (N, P) bool, coefficients (P, F)."""

    lit: np.ndarray
    fitw: np.ndarray
    coef: np.ndarray


@dataclass(frozen=True, eq=False)
class BaseContext:
    band: Band
    config: CbmConfig
    params: ImageParams
    prepared: CbmPrepared | None = None


@dataclass(frozen=True, eq=False)
class ShadowContext:
    """What a shadow model fits from: the band, the base (its state and prediction ``pred`` (N, P) at the
    fit lights), the options, the image-wide parameters and, in a tiled fit, the prepared image-wide state."""

    band: Band
    base: BaseState
    pred: np.ndarray
    config: CbmConfig
    params: ImageParams
    prepared: CbmPrepared | None = None


@dataclass(frozen=True, eq=False)
class ShadowFit:
    """A fitted shadow term: the model (None: no stored term), its visibility at the fit lights ``vis``
    (N, P), the ambient fraction (H, W) or None, the stored direct images of a model that keeps them
    (``stack`` (H, W, N, C), ``stack_lit`` (H, W, N), ``stack_dirs`` (N, 3)), the visibility residual
    carried to new lights (``residual``, or None), and what it adds to the model's ``params`` and
    ``diagnostics``."""

    shadow: ClassifierShadow | LogisticShadow | HeightShadow | None
    vis: np.ndarray
    ambient: np.ndarray | None = None
    stack: np.ndarray | None = None
    stack_lit: np.ndarray | None = None
    stack_dirs: np.ndarray | None = None
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    residual: LightResidual | None = None


@dataclass(frozen=True, eq=False)
class HighlightContext:
    """What a highlight fits from: the band, the base, its shadowed prediction's residual ``resid`` (N, P),
    the visibility ``vis`` (N, P), the chroma (P, C), the options and the image-wide parameters."""

    band: Band
    base: BaseState
    pred: np.ndarray
    vis: np.ndarray
    chroma: np.ndarray
    config: CbmConfig
    params: ImageParams

    @property
    def resid(self) -> np.ndarray:
        return self.band.lum - self.vis * self.pred


@dataclass(frozen=True, eq=False)
class HighlightFit:
    """A fitted lobe, the base coefficients (P, F) it corrected (or the base's own) and what it adds to the
    model's ``params``."""

    lobe: SpecularLobe
    coef: np.ndarray
    params: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class GlobalContext:
    """What a global term fits from: the band, the base coefficients (P, F) and chroma (P, C), the
    visibility (N, P), the highlight at the fit lights as rendered (N, P) or None, the options and the
    image-wide parameters."""

    band: Band
    coef: np.ndarray
    chroma: np.ndarray
    vis: np.ndarray
    highlight: np.ndarray | None
    config: CbmConfig
    params: ImageParams


@dataclass(frozen=True, eq=False)
class GlobalFit:
    """A fitted global term; a term fitted jointly with the base also returns the base's new coefficients
    (P, F) and chroma (P, C)."""

    global_: GlobalModel
    coef: np.ndarray | None = None
    chroma: np.ndarray | None = None
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)


# ---- protocols -----------------------------------------------------------------------------------------
class BaseFitter(Protocol):
    """Fits the unshadowed direct base and its lit labels."""

    def fit(self, ctx: BaseContext) -> BaseState: ...


class ShadowFitter(Protocol):
    """A shadow model, registered by ``name``. ``halo``: rows of context a tile needs; ``height_field``: the
    model integrates one height field over the whole image before tiling (``prepare_cbm``) and its shadows
    are right between the fit lights too (what a plain-RTI global term needs); ``keeps_direct_images``: the
    model stores the captured direct images instead of a base, shadow and lobe (no highlight is fitted)."""

    name: str
    halo: int
    height_field: bool
    keeps_direct_images: bool

    def fit(self, ctx: ShadowContext) -> ShadowFit: ...


class HighlightFitter(Protocol):
    """Fits the highlight on the residual of the shadowed base."""

    def fit(self, ctx: HighlightContext) -> HighlightFit: ...


class GlobalFitter(Protocol):
    """Fits the global term."""

    def fit(self, ctx: GlobalContext) -> GlobalFit: ...


# ---- the shadow registry --------------------------------------------------------------------------------
_SHADOWS: dict[str, ShadowFitter] = {}
STUDY_MODULE = "cbm.study"  # registers the study's shadow models and variants when imported


def register_shadow(model: ShadowFitter) -> ShadowFitter:
    """Register a shadow model under its name (re-registering replaces it).

    Parameters
    ----------
    model : ShadowFitter
        An instance with ``name``, ``halo``, ``height_field``, ``keeps_direct_images`` and ``fit(ctx)``
        (:class:`ShadowModelBase` gives the defaults).

    Returns
    -------
    ShadowFitter
        ``model``.
    """
    _SHADOWS[model.name] = model
    return model


def shadow_names() -> list[str]:
    """The registered shadow models (the study's only once :mod:`cbm.study` is imported)."""
    return list(_SHADOWS)


def shadow_model(name: str) -> ShadowFitter:
    """The shadow model registered as ``name``.

    Parameters
    ----------
    name : str
        A registered name; a study model's imports :mod:`cbm.study` on first use (the product never imports
        it otherwise).

    Returns
    -------
    ShadowFitter

    Raises
    ------
    ValueError
        For an unknown name.
    """
    if name not in _SHADOWS:
        importlib.import_module(STUDY_MODULE)
    if name not in _SHADOWS:
        raise ValueError(f"unknown shadow model {name!r}")
    return _SHADOWS[name]


class ShadowModelBase:
    """Defaults of the :class:`ShadowFitter` attributes for a shadow model: no context rows, no height field,
    no stored direct images (a subclass sets ``name`` and what differs, and defines ``fit``)."""

    name: str
    halo: int = 0
    height_field: bool = False
    keeps_direct_images: bool = False


class _RatioShadow(ShadowModelBase):
    """A shadow model fitted to the ratio of the samples to the unshadowed base, weighted by the base (dim
    samples say little), optionally with an ambient fraction (plain RTI input)."""

    def fit_targets(self, ctx: ShadowContext, target: np.ndarray,
                    wt: np.ndarray) -> tuple[LogisticShadow | HeightShadow, np.ndarray, dict[str, Any], dict[str, Any]]:
        """(model, visibility (N, P), what it adds to params, to diagnostics) for targets and weights (N, P)."""
        raise NotImplementedError

    def fit(self, ctx: ShadowContext) -> ShadowFit:
        band, p = ctx.band, ctx.params
        N, H, W, _ = band.shape
        if p.shadow_floor is None:
            p.shadow_floor = ratio_floor(ctx.pred)
        target, ok = ratio_visibility(band.lum, ctx.pred, p.shadow_floor)
        wt = np.where(ok, ctx.pred, 0.0)
        valid = band.valid_flat()
        if valid is not None:
            wt = wt * valid
        sh, vis, params, diag = self.fit_targets(ctx, target, wt)
        amb_img = None
        if ctx.config.ambient:
            # plain RTI images: global light (interreflection, subsurface) still reaches a pixel in cast
            # shadow, roughly following the same cosine: a shadowed sample is ambient x base. One number per
            # pixel, from its shadowed samples; the shadow model is refitted on targets without it
            lum, pred = band.lum, ctx.pred
            sel = ok & (vis < 0.5) & (True if valid is None else valid)
            num = (np.where(sel, lum * pred, 0.0)).sum(axis=0)
            den = (np.where(sel, pred * pred, 0.0)).sum(axis=0)
            amb = np.clip(np.where(den > 1e-12, num / np.maximum(den, 1e-12), 0.0), 0.0, 0.9)
            sh, vis, params, diag = self.fit_targets(ctx, np.clip((target - amb[None]) / (1.0 - amb[None]), 0.0, 1.0),
                                                     wt)
            amb_img = amb.astype(np.float32).reshape(H, W)
            vis = vis + (1.0 - vis) * amb[None]
        residual = None
        if ctx.config.shadow_residual:
            # what the model got wrong at the captured lights, carried to new lights (the fit lights' visibility
            # is then the rendered one, which the lobe and the global term are fitted under)
            residual = fit_light_residual(target, vis, wt, band.light, (H, W))
            v3 = vis.reshape(N, H, W)
            vis = residual.apply(v3, band.light, v3).reshape(N, -1)
            params = {**params, "residual_width_el": residual.width_el, "residual_width_az": residual.width_az,
                      "residual_floor": residual.floor}
        return ShadowFit(sh, vis, ambient=amb_img, params={**params, "ambient": bool(ctx.config.ambient)},
                         diagnostics=diag, residual=residual)


class LogisticShadowModel(_RatioShadow):
    """Ours, purely per pixel: a horizon-logistic lit probability (:func:`cbm.shadows.fit_logistic`)."""

    name = "logistic"

    def fit_targets(self, ctx: ShadowContext, target: np.ndarray,
                    wt: np.ndarray) -> tuple[LogisticShadow, np.ndarray, dict[str, Any], dict[str, Any]]:
        band, cfg = ctx.band, ctx.config
        N, H, W, _ = band.shape
        w1 = wt / np.maximum(wt.mean(axis=0, keepdims=True), 1e-12)
        lg, reason = fit_logistic(target.reshape(N, H, W), w1.reshape(N, H, W), band.light,
                                  features=cfg.shadow_features, prior=cfg.prior, spatial=cfg.spatial)
        return lg, lg.mask(band.light).reshape(N, -1), {}, {"shadow_always_lit": band.count(reason == 1),
                                                            "shadow_never_lit": band.count(reason == 2)}


def height_normals(base: str, coef: np.ndarray, H: int, W: int) -> np.ndarray:
    """(H, W, 3) normals the height field is integrated from: the lambertian base's (unnormalized) ``k``; the
    bilinear base has none, so a flat field (the per-pixel offsets then carry the shadows)."""
    if base.startswith("lambert"):
        return coef[:, :3].reshape(H, W, 3)
    return np.dstack([np.zeros((H, W, 2)), np.ones((H, W, 1))])


def march_floors(el: np.ndarray, scale: float, softness: float) -> list[float]:
    """Per fit light, the lowest horizon elevation (degrees) the march must resolve: a horizon more than
    the largest offset plus 8 softnesses below the light leaves it lit (visibility > 0.9996) whatever the
    offset, so occluders too far to rise above that need not be marched (``tan_horizon``'s
    ``min_elevation_deg``, for the unscaled height: the scale multiplies every tangent)."""
    margin = np.radians(max(abs(o) for o in OFFSETS_DEG)) + 8.0 * softness
    low = np.maximum(np.asarray(el, np.float64) - margin, np.radians(5.0))
    return [float(np.degrees(np.arctan(np.tan(x) / max(scale, 1e-6)))) for x in low]


class HeightFieldShadowModel(_RatioShadow):
    """Ours: horizons of a height field integrated from the base's normals, with a fitted scale, softness
    and per-pixel offset (:func:`cbm.shadows.fit_height_shadow`); in a tile, the whole image's field, scale
    and softness, the offsets fitted per pixel."""

    name = "height"
    height_field = True

    def fit_targets(self, ctx: ShadowContext, target: np.ndarray,
                    wt: np.ndarray) -> tuple[HeightShadow, np.ndarray, dict[str, Any], dict[str, Any]]:
        band, prep = ctx.band, ctx.prepared
        N, H, W, _ = band.shape
        light = band.light
        if prep is not None and prep.height is not None:
            # a tile: the height field, its scale and softness are the whole image's; offsets per pixel
            hp, r0 = prep.height, band.row0
            az, el = azimuth_elevation(light)
            reach = march_floors(el, prep.scale, prep.softness)
            jobs = list(zip(az, reach, strict=True))
            th = np.stack([x.ravel() for x in parallel_map(
                lambda ae: tan_horizon(hp, ae[0], ae[1], rows=slice(r0, r0 + H)), jobs)])
            y2, w2 = height_fit_weights(target, wt)
            off = fit_height_offsets(th, y2, w2, el, prep.scale, prep.softness)
            hs = HeightShadow(height=hp[r0 : r0 + H], offset=off.reshape(H, W), scale=prep.scale,
                              softness=prep.softness)
            vis = height_visibility(th, off, el, hs.scale, hs.softness)
        else:
            hs = fit_height_shadow(height_normals(ctx.config.base, ctx.base.coef, H, W), target.reshape(N, H, W),
                                   wt.reshape(N, H, W), light)
            vis = hs.mask(light).reshape(N, -1)
        return hs, vis, {"height_scale": hs.scale, "shadow_softness": hs.softness}, {}


class NoShadowModel(ShadowModelBase):
    """No shadow term (visibility 1)."""

    name = "none"

    def fit(self, ctx: ShadowContext) -> ShadowFit:
        return ShadowFit(None, np.ones(ctx.band.lum.shape, np.float32))


for _model in (HeightFieldShadowModel(), LogisticShadowModel(), NoShadowModel()):
    register_shadow(_model)


# ---- the base ------------------------------------------------------------------------------------------
def robust_fit_weights(lum: np.ndarray, pred: np.ndarray, lit: np.ndarray) -> np.ndarray:
    """Lit samples that are not above the base by more than the pixel's own scatter (N, P) bool.

    Highlights only add light and shadows only remove it, so the smooth base is the *middle* of the lit
    samples: a sample more than 3 robust sigmas (1.4826 MAD of the lit residuals) above it is a highlight.
    """
    e = lum - pred
    med, mad = masked_median_mad(e, lit, axis=0)
    return lit & (e < med[None] + 3.0 * 1.4826 * mad[None] + 0.02 * pred)


class LabelledBase:
    """The unshadowed base and its lit labels, fitted in turn: a sample is lit where it reaches half the
    unshadowed base (ratio labels) or the image's threshold (the paper's labels); with
    ``CbmConfig.refines_base``, lobe and base are refitted in turn (highlights bias the normals, and so the
    base and the height field). A tile of a height-field fit takes the state prepared on the whole image."""

    iterations = 2

    def fit(self, ctx: BaseContext) -> BaseState:
        band = ctx.band
        N, H, W, _ = band.shape
        if ctx.prepared is not None and ctx.prepared.coef is not None:  # fitted before tiling
            lit, fitw, coef = ctx.prepared.state(band.row0, band.row0 + H, N)
            return BaseState(lit, fitw, coef)
        return self.state(band.lum, band.light, ctx.config, band.valid_flat(), H, W, ctx.params)

    def state(self, lum: np.ndarray, light: np.ndarray, cfg: CbmConfig, valid: np.ndarray | None, H: int, W: int,
              p: ImageParams) -> BaseState:
        """The base of luminances ``lum`` (N, P) of an H x W band, filling in ``p``'s base parameters."""
        st = self.labelled(lum, light, cfg.base, cfg.labels, valid, p)
        for i in range(cfg.refine_base if cfg.refines_base else 0):
            st = self.refined(st, lum, light, cfg.base, valid, H, W, p, i)
        return st

    def labelled(self, lum: np.ndarray, light: np.ndarray, base: str, labels: str, valid: np.ndarray | None,
                 p: ImageParams) -> BaseState:
        N, P = lum.shape
        v = np.ones((N, P), bool) if valid is None else valid
        if p.bright is None:
            p.bright = bright_levels(lum[:, None, :])
        lit = threshold_labels(lum[:, None, :], bright=p.bright).reshape(N, P) & v
        coef = fit_base(base, lum.T, light, lit.T)
        if labels == "threshold":
            return BaseState(lit, lit, coef)
        fitw = lit
        for i in range(self.iterations):
            pred = eval_base(base, coef, light).T  # (N, P)
            p.label_floors = nth(p.label_floors, i, lambda: ratio_floor(pred))  # noqa: B023 (called at once)
            r, ok = ratio_visibility(lum, pred, p.label_floors[i])
            lit = v & ok & (r > 0.5)
            fitw = robust_fit_weights(lum, pred, lit)
            coef = fit_base(base, lum.T, light, fitw.T)
        return BaseState(lit, fitw, coef)

    def refined(self, st: BaseState, lum: np.ndarray, light: np.ndarray, base: str, valid: np.ndarray | None,
                H: int, W: int, p: ImageParams, i: int) -> BaseState:
        """Refinement ``i``: a lobe fitted around the base's normals, the base refitted without it."""
        N, P = lum.shape
        pred = eval_base(base, st.coef, light).T
        # the full fall-off grid matters here too (a coarse one: glossy held-out RMSE +16% at 96 px)
        rec: dict[str, float] = {}
        lobe = fit_specular((lum - st.lit * pred).reshape(N, H, W), st.lit.reshape(N, H, W).astype(np.float32),
                            light, normals=st.coef[:, :3].reshape(H, W, 3),
                            image_noise=as_noise(p.refine_noise[i]) if i < len(p.refine_noise) else None,
                            record=rec)
        p.refine_noise = nth(p.refine_noise, i, lambda: (rec["noise"], rec["scale"]))
        diffuse = lum - lobe.luminance(light).reshape(N, P)
        p.refine_floors = nth(p.refine_floors, i, lambda: ratio_floor(pred))
        r, ok = ratio_visibility(diffuse, pred, p.refine_floors[i])
        lit = ok & (r > 0.5) & (True if valid is None else valid)
        fitw = robust_fit_weights(diffuse, pred, lit)
        return BaseState(lit, fitw, fit_base(base, diffuse.T, light, fitw.T))


# ---- the highlight -------------------------------------------------------------------------------------
class MicrofacetHighlight:
    """A microfacet lobe around the normal, fitted jointly with a correction of the base
    (:func:`cbm.specular.fit_microfacet`); its distribution and the camera height, where not given, are
    chosen image-wide on a sample (:func:`cbm.specular.choose_lobe`; a tile replays the image's)."""

    def fit(self, ctx: HighlightContext) -> HighlightFit:
        band, cfg, p, coef = ctx.band, ctx.config, ctx.params, ctx.base.coef
        N, H, W, C = band.shape
        if not (cfg.use_normals and cfg.base.startswith("lambert")):
            raise ValueError("spec_space='normal' needs a lambertian base and use_normals")
        resid, light, lit = ctx.resid, band.light, ctx.base.lit
        if p.image_shape is None:
            p.image_shape = (H, W)
        image_shape = (int(p.image_shape[0]), int(p.image_shape[1]))
        feats = base_features(cfg.base, light)
        noise = as_noise(p.final_noise)
        camera_widths = cfg.camera_widths
        shape_c: str = cfg.spec_shape
        height_c: float = float("inf") if camera_widths is None else camera_widths
        if cfg.spec_shape == "auto" or camera_widths is None:
            if p.lobe is None:
                k = max(1, math.ceil(math.sqrt(H * W / LOBE_SAMPLE_PIXELS)))
                sub = (slice(None), slice(None, None, k), slice(None, None, k))
                p.lobe = choose_lobe(resid.reshape(N, H, W)[sub], lit.reshape(N, H, W)[sub],
                                     ctx.vis.reshape(N, H, W)[sub], light,
                                     coef.reshape(H, W, -1)[::k, ::k].reshape(-1, coef.shape[-1]), feats,
                                     band.row0 + np.arange(0, H, k), np.arange(0, W, k), image_shape, cfg.spec_shape,
                                     camera_widths, image_noise=noise)
            shape_c, height_c = p.lobe
        camera = camera_above_centre(height_c, image_shape)
        rec: dict[str, float] = {}
        rr = _rgb_residual(ctx)
        spec, dk = fit_microfacet(resid.reshape(N, H, W), lit.reshape(N, H, W), ctx.vis.reshape(N, H, W), light,
                                  coef, feats, shape=str(shape_c), residual_rgb=rr, image_noise=noise, record=rec,
                                  camera=camera, rows=band.row0 + np.arange(H), loo=cfg.spec_loo)
        _record_final_noise(p, rec)
        # the base corrected for the highlights' tails (fitted jointly with the lobe)
        coef = coef + dk
        extra: dict[str, Any] = {}
        if cfg.spec_metal:  # where a lobe alone explains the direct light better: a metal (no base)
            spec, coef, aniso = with_metal(spec, coef, band.lum, band.direct.reshape(N, H * W, C),
                                           front_weight(band), ctx.vis, light, cfg.base, camera,
                                           band.row0 + np.arange(H), None if p.metal is None else Anisotropy(*p.metal))
            if aniso is not None:
                p.metal = (aniso.angle_deg, aniso.ratio)
                extra["spec_aniso"] = [aniso.angle_deg, aniso.ratio]
        return HighlightFit(spec, coef, params=dict(spec_shape=shape_c, spec_camera=None if camera is None else
                                                    [float(x) for x in camera], **extra))


class Eq7Highlight:
    """Eq. 7's lobe, per-pixel peak in light or half-vector coordinates (:func:`cbm.specular.fit_specular`)."""

    def fit(self, ctx: HighlightContext) -> HighlightFit:
        band, cfg, p, coef = ctx.band, ctx.config, ctx.params, ctx.base.coef
        N, H, W, _ = band.shape
        normals = coef[:, :3].reshape(H, W, 3) if cfg.use_normals and cfg.base.startswith("lambert") else None
        rec: dict[str, float] = {}
        spec = fit_specular(ctx.resid.reshape(N, H, W), (ctx.vis * ctx.base.lit).reshape(N, H, W), band.light,
                            normals=normals, residual_rgb=_rgb_residual(ctx), shape=cfg.spec_shape,
                            space=cfg.spec_space, fill_unobserved=cfg.spec_fill, image_noise=as_noise(p.final_noise),
                            record=rec)
        _record_final_noise(p, rec)
        return HighlightFit(spec, coef)


def front_weight(band: Band) -> np.ndarray:
    """(N, P) float32: 1 where a sample counts for a model of the whole direct light (valid, light in front)."""
    N, H, W, _ = band.shape
    w = np.broadcast_to((band.light[:, 2] > 0)[:, None], (N, H * W)).astype(np.float32)
    valid = band.valid_flat()
    return w if valid is None else w * valid


def _rgb_residual(ctx: HighlightContext) -> np.ndarray | None:
    """The RGB residual (N, H, W, C) a tinted lobe is coloured from (None for a white lobe)."""
    if not ctx.config.spec_tint:
        return None
    N, H, W, C = ctx.band.shape
    return ctx.band.direct - (ctx.vis * ctx.pred)[..., None].reshape(N, H, W, 1) * ctx.chroma.reshape(1, H, W, C)


def _record_final_noise(p: ImageParams, rec: dict[str, float]) -> None:
    if p.final_noise is None:
        p.final_noise = (rec["noise"], rec["scale"])


def highlight_fitter(cfg: CbmConfig) -> HighlightFitter:
    return MicrofacetHighlight() if cfg.spec_space == "normal" else Eq7Highlight()


# ---- the global term -----------------------------------------------------------------------------------
class SeparatedGlobal:
    """The separated global component's model (:func:`cbm.global_.fit_global`), capped image-wide."""

    def fit(self, ctx: GlobalContext) -> GlobalFit:
        band, cfg, p = ctx.band, ctx.config, ctx.params
        assert band.inp.global_ is not None
        glob = fit_global(cfg.global_model, band.inp.global_, band.light, band.valid, color=cfg.global_color,
                          cap=p.global_cap)
        if p.global_cap is None:
            p.global_cap = glob.cap
        return GlobalFit(glob, diagnostics={
            "global_fallback_biquadratic": band.count((glob.reason == 1).any(axis=-1)),
            "global_zero": band.count((glob.reason == 2).all(axis=-1)),
            "global_rank_deficient": bool(glob.rank_deficient)})


class PlainGlobal:
    """Plain RTI images hold global light too. It is linear in l (a linear functional of the irradiance)
    and, unlike the direct part, reaches pixels in cast shadow: ``I = v (k . l) + g . l`` (+ highlight).
    The two are told apart only by the shadowed samples; elsewhere the ridge gives the light to the direct
    term. Luminance first (k, g_lum), then per channel the chroma and g_c with k fixed."""

    def fit(self, ctx: GlobalContext) -> GlobalFit:
        band, p = ctx.band, ctx.params
        N, H, W, C = band.shape
        P = H * W
        lum, direct = band.lum, band.direct
        chroma = ctx.chroma
        Lw = band.light.astype(np.float64)
        S = ctx.highlight if ctx.highlight is not None else np.zeros((N, P), np.float32)
        wv = np.broadcast_to((Lw[:, 2] > 0)[:, None], (N, P)).astype(np.float32)
        valid = band.valid_flat()
        if valid is not None:
            wv = wv * valid
        Lb = np.broadcast_to(Lw[:, None, :], (N, P, 3))
        vv = ctx.vis.astype(np.float64)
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
        if p.plain_cap is None:
            p.plain_cap = 2.0 * max(float(direct.max(initial=0.0)), 1e-6)
        glob = GlobalModel(kind="linear", coef=gc.reshape(H, W, C, 3), chroma=None, cap=float(p.plain_cap),
                           reason=np.zeros((H, W, C), np.uint8), rank_deficient=False)
        return GlobalFit(glob, coef=coef, chroma=chroma, params={"global_model": "linear"})


def global_fitter(cfg: CbmConfig, band: Band) -> tuple[GlobalFitter | None, bool]:
    """The global term of a band, and whether it is the plain-RTI one: plain-RTI input fits it jointly with
    the base where asked (``plain_global``), which needs shadows right at the fit lights *and* between them
    (a height field), a normal (a lambertian base) and whole images (no separated global)."""
    plain = bool(cfg.plain_global and band.inp.global_ is None and cfg.shadow_fitter.height_field
                 and cfg.base.startswith("lambert"))
    if plain:
        return PlainGlobal(), True
    return (SeparatedGlobal() if band.inp.global_ is not None else None), False


def direct_chroma(band: Band, fitw: np.ndarray, highlight: np.ndarray | None = None) -> np.ndarray:
    """The diffuse chroma (P, C) of the band's direct component on the base-fit samples, the highlight at
    the fit lights (N, P) taken out first where given."""
    N, H, W, C = band.shape
    rgb = np.moveaxis(band.direct.reshape(N, H * W, C), 0, 1)
    if highlight is None:
        return fit_chroma(rgb, band.lum.T, fitw.T.astype(np.float32))
    S = highlight
    return fit_chroma(rgb - S.T[..., None], band.lum.T - S.T, fitw.T.astype(np.float32))


def base_model(cfg: CbmConfig, coef: np.ndarray, chroma: np.ndarray, H: int, W: int) -> DirectBase:
    return DirectBase(kind=cfg.base, coef=coef.reshape(H, W, -1), chroma=chroma.reshape(H, W, -1))
