"""Component Based Modeling (Kherada, Pandey, Namboodiri): direct and global components modelled apart.

``render(l) = chroma_d * base(l) * shadow(l) + tint * specular(l) + global(l)``, per pixel.

Registered variants (see docs/decisions/cbm-models.md for the study behind the defaults):

======================  ===========================================================================================
``cbm``                 ours: height-field horizon shadows (normals of the lambertian base integrated to a height
                        field, horizons marched, scale/softness/per-pixel offset fitted to the captured shadows),
                        lambertian base, a microfacet lobe around the normal (GGX or Beckmann, width and peak
                        pooled over the material, the base corrected jointly; distribution and camera height
                        chosen from the data: ``cbm.specular.fit_microfacet``), cosine global per channel.
                        30 numbers per pixel (2 + 3 + 3 + 4 + 18).
``cbm-compact``         ``cbm`` with a luminance x chroma global: 21 per pixel.
``cbm-rti``             ``cbm`` for plain RTI images (no separation): + a linear global term fitted jointly
                        with the base (21 per pixel); on separated input identical to ``cbm``.
``cbm-logistic``        ours, purely per pixel: horizon-logistic shadow (6) instead of the height field.
``cbm-paper-class``     the paper literally: threshold labels, Algorithm 1 classifier + distance soft mask,
                        bilinear eq. 6 base, eq. 7 lobe (per-pixel peak direction), Gaussian eq. 8 global.
``cbm-paper-interp``    the paper's interpolation (Sec. 2.1.1, eqs. 1-3) of the stored direct images, eq. 8 global.
``cbm-gaussian``,       ``cbm`` with the paper's global models, eq. 8 / 9 / 10.
``cbm-biquadratic``,
``cbm-paraboloid``
======================  ===========================================================================================

Tiled fits (``cbm.fit.fit`` on an image larger than a tile): :func:`prepare_cbm` records the image-wide
scalars on a sparse sample and, for the height-field variants, fits the base tile by tile and integrates its
normals into one height field; each tile then fits its offsets, lobe and global part with the whole image's
horizons. Memory is bounded by the tile plus O(H W) per-pixel state, and the result does not depend on the
tile size.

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
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.shadows import (
    OFFSETS_DEG,
    ClassifierShadow,
    HeightShadow,
    LogisticShadow,
    azimuth_elevation,
    biquadratic_features,
    bright_levels,
    fit_classifier,
    fit_height_offsets,
    fit_height_scalars,
    fit_height_shadow,
    fit_logistic,
    height_fit_weights,
    height_visibility,
    integrate_normals,
    interpolate_direct,
    ratio_visibility,
    tan_horizon,
    threshold_labels,
)
from cbm.specular import (
    SHAPES,
    TAILS,
    SpecularLobe,
    camera_above_centre,
    choose_lobe,
    fit_microfacet,
    fit_specular,
)

__all__ = ["CbmModel", "fit_cbm", "VARIANTS"]

# ours: a microfacet lobe around the normal, fitted with a correction of the base (cbm.specular.fit_microfacet),
# its distribution (GGX or Beckmann) and the camera's height chosen from the data (cbm.specular.choose_lobe)
_LOBE = dict(spec_space="normal", spec_shape="auto", spec_camera="auto")
LOBE_SAMPLE_PIXELS = 4096  # pixels the lobe's distribution and camera are chosen on


def _camera_option(value: str | float) -> float | None:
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
# options of each registered variant
VARIANTS: dict[str, dict[str, Any]] = {
    "cbm": dict(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine", **_LOBE),
    "cbm-compact": dict(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine",
                        global_color="lrgb", **_LOBE),
    "cbm-rti": dict(shadow="height", labels="ratio", base="lambert", specular=True, global_model="cosine",
                    plain_global=True, **_LOBE),
    "cbm-logistic": dict(shadow="logistic", labels="ratio", base="lambert", specular=True,
                         global_model="cosine", **_LOBE),
    "cbm-paper-class": dict(shadow="classifier", labels="threshold", base="bilinear", specular=True,
                            global_model="gaussian", use_normals=False),
    "cbm-paper-interp": dict(shadow="interp", labels="threshold", base="bilinear", specular=False,
                             global_model="gaussian"),
    "cbm-gaussian": dict(shadow="height", labels="ratio", base="lambert", specular=True,
                         global_model="gaussian", **_LOBE),
    "cbm-biquadratic": dict(shadow="height", labels="ratio", base="lambert", specular=True,
                            global_model="biquadratic", **_LOBE),
    "cbm-paraboloid": dict(shadow="height", labels="ratio", base="lambert", specular=True,
                           global_model="paraboloid", **_LOBE),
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
            spec = self.specular.render(l, out.shape[-1])
            if self.specular.space == "normal":  # fitted as vis * D: a highlight needs the light to arrive
                spec *= self.shadow_mask(l, ambient=False)[..., None]
            out = out + spec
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


class _Stats:
    """The image-wide scalars of a fit (bright levels, ratio floors, noise levels, caps), by name.

    Recording (``fixed`` None): each is computed from the data at hand and kept in ``values``. Replaying (a
    tile of a tiled fit): the value recorded on a sparse sample of the whole image is used instead, so no
    tile's fit depends on what else happens to lie in the tile, and the tiles agree with each other.
    """

    def __init__(self, fixed: dict[str, Any] | None = None):
        self.fixed = fixed
        self.values: dict[str, Any] = {} if fixed is None else dict(fixed)

    def get(self, name: str, compute: Any) -> Any:
        if self.fixed is not None and name in self.fixed:
            return self.fixed[name]
        v = compute()
        self.values[name] = v
        return v

    def lookup(self, name: str) -> Any:
        """The replayed value, or None when recording."""
        return None if self.fixed is None else self.fixed.get(name)

    def put(self, name: str, value: Any) -> None:
        if self.fixed is None or name not in self.fixed:
            self.values[name] = value


def _lit_weights(lum: np.ndarray, light_dirs: np.ndarray, base: str, labels: str,
                 valid: np.ndarray | None, iterations: int = 2,
                 stats: _Stats | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lit labels (N, P), base-fit weights (N, P), base coefficients (P, F)) by alternating base fit and
    labelling: a sample is lit where it reaches half the unshadowed base (ratio labels) or the image's
    threshold (the paper's labels)."""
    st = _Stats() if stats is None else stats
    N, P = lum.shape
    v = np.ones((N, P), bool) if valid is None else valid.reshape(N, P)
    bright = st.get("bright", lambda: bright_levels(lum[:, None, :]))
    lit = threshold_labels(lum[:, None, :], bright=bright).reshape(N, P) & v
    coef = fit_base(base, lum.T, light_dirs, lit.T)
    if labels == "threshold":
        return lit, lit, coef
    fitw = lit
    for i in range(iterations):
        pred = eval_base(base, coef, light_dirs).T  # (N, P)
        floor = st.get(f"floor.label{i}", lambda: _ratio_floor(pred))  # noqa: B023 (called at once)
        r, ok = ratio_visibility(lum, pred, floor)
        lit = v & ok & (r > 0.5)
        fitw = _robust_fit_weights(lum, pred, lit)
        coef = fit_base(base, lum.T, light_dirs, fitw.T)
    return lit, fitw, coef


def _spec_noise(st: _Stats, name: str) -> tuple[tuple[float, float] | None, dict[str, float]]:
    """(image_noise to pass to fit_specular, dict it records into); call ``_spec_recorded`` after."""
    fixed = st.lookup(name)
    return (None if fixed is None else (float(fixed[0]), float(fixed[1]))), {}


def _spec_recorded(st: _Stats, name: str, rec: dict[str, float]) -> None:
    st.put(name, (rec["noise"], rec["scale"]))


def _direct_state(lum: np.ndarray, light: np.ndarray, base: str, labels: str, valid: np.ndarray | None,
                  refine: bool, refine_base: int, H: int, W: int,
                  st: _Stats) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The unshadowed base and its labels: (lit (N, P), fit weights (N, P), base coefficients (P, F))."""
    N, P = lum.shape
    lit, fitw, coef = _lit_weights(lum, light, base, labels, valid, stats=st)
    if refine:
        # highlights bias the normals (and so the base and the height field): alternate lobe and base fits
        for i in range(refine_base):
            pred = eval_base(base, coef, light).T
            # the full fall-off grid matters here too (a coarse one: glossy held-out RMSE +16% at 96 px)
            noise, rec = _spec_noise(st, f"spec.refine{i}")
            lobe = fit_specular((lum - lit * pred).reshape(N, H, W), lit.reshape(N, H, W).astype(np.float32),
                                light, normals=coef[:, :3].reshape(H, W, 3), image_noise=noise, record=rec)
            _spec_recorded(st, f"spec.refine{i}", rec)
            diffuse = lum - lobe.luminance(light).reshape(N, P)
            floor = st.get(f"floor.refine{i}", lambda: _ratio_floor(pred))  # noqa: B023 (called at once)
            r, ok = ratio_visibility(diffuse, pred, floor)
            lit = ok & (r > 0.5) & (True if valid is None else valid.reshape(N, P))
            fitw = _robust_fit_weights(diffuse, pred, lit)
            coef = fit_base(base, diffuse.T, light, fitw.T)
    return lit, fitw, coef


def _refines_base(specular: bool, refine_base: int, labels: str, base: str, shadow: str) -> bool:
    """Whether the base is refitted around a first lobe: highlights bias the normals of a lambertian base
    fitted with ratio labels (the interpolation variant stores the direct images instead)."""
    return bool(specular and refine_base and labels == "ratio" and base.startswith("lambert") and shadow != "interp")


def _height_normals(base: str, coef: np.ndarray, H: int, W: int) -> np.ndarray:
    """(H, W, 3) normals the height field is integrated from: the lambertian base's (unnormalized) ``k``; the
    bilinear base has none, so a flat field (the per-pixel offsets then carry the shadows)."""
    if base.startswith("lambert"):
        return coef[:, :3].reshape(H, W, 3)
    return np.dstack([np.zeros((H, W, 2)), np.ones((H, W, 1))])


@dataclass(frozen=True, eq=False)
class CbmPrepared:
    """What a tiled CBM fit shares between its tiles, made once on the whole image (:func:`prepare_cbm`).

    ``stats``: the image-wide scalars (:class:`_Stats`) recorded on a sparse pixel sample. For the
    height-field variants also the per-pixel base state of the whole image (fitted tile by tile: base
    coefficients (H, W, F), lit labels and fit weights bit-packed over the lights (H, W, ceil(N / 8))), the
    height field integrated from its normals, and the image-wide height scale and softness.
    """

    stats: dict[str, Any]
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
    spec_camera: str | float = "auto",
    ambient: bool = False,
    plain_global: bool = False,
    kind: str = "cbm",
    prepared: CbmPrepared | None = None,
    _stats: _Stats | None = None,
) -> CbmModel:
    """Fit a CBM variant to ``inp`` (see the module docstring and :data:`VARIANTS`).

    ``shadow``: ``height`` (ours, height-field horizon), ``logistic`` (ours, per-pixel horizon-logistic),
    ``classifier`` (Algorithm 1), ``interp`` (Sec. 2.1.1), ``none``, or ``true`` (fitted like ``none`` but
    with lit labels for the lobe; wrap in :class:`TrueShadowOracle` to render with given masks).
    ``prepared`` (from :func:`prepare_cbm`): ``inp`` is the row band of a tiled fit starting at ``inp.row0``.
    """
    if base not in BASES:
        raise ValueError(f"base must be one of {sorted(BASES)}, got {base!r}")
    if (spec_space == "normal") != (spec_shape in (*TAILS, "auto")):
        raise ValueError(f"spec_shape {spec_shape!r} does not go with spec_space {spec_space!r}: the lobe around the "
                         f"normal takes 'auto' or one of {sorted(TAILS)}, eq. 7's (light, half) one of "
                         f"{list(SHAPES)}")
    camera_widths = _camera_option(spec_camera)
    if global_model not in GLOBAL_MODELS:
        raise ValueError(f"global_model must be one of {sorted(GLOBAL_MODELS)}, got {global_model!r}")
    light = np.asarray(inp.light_dirs, np.float32)
    direct = finite(np.asarray(inp.direct, np.float32))
    N, H, W, C = direct.shape
    P = H * W
    valid = inp.valid_or_none()
    lum = luminance(direct).reshape(N, P)
    st = _stats if _stats is not None else _Stats(None if prepared is None else prepared.stats)
    r0 = int(inp.row0)
    if prepared is not None and prepared.coef is not None:  # fitted before tiling (height-field variants)
        lit, fitw, coef = prepared.state(r0, r0 + H, N)
    else:
        lit, fitw, coef = _direct_state(lum, light, base, labels, valid, _refines_base(specular, refine_base, labels,
                                        base, shadow), refine_base, H, W, st)
    # per-pixel counts over the tile's own rows only (not its context rows, which the next tile owns)
    c0, c1 = inp.core if inp.core is not None else (0, H)

    def count(m: np.ndarray) -> int:
        return int(np.asarray(m).reshape(H, W)[c0:c1].sum())

    diag: dict[str, Any] = {"base_no_lit": count(lit.sum(0) == 0)}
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
        floor = st.get("floor.shadow", lambda: _ratio_floor(pred))
        target, ok = ratio_visibility(lum, pred, floor)
        wt = np.where(ok, pred, 0.0)
        if valid is not None:
            wt = wt * valid.reshape(N, P)

        def fit_shadow(t: np.ndarray) -> tuple[LogisticShadow | HeightShadow, np.ndarray]:
            if shadow == "logistic":
                w1 = wt / np.maximum(wt.mean(axis=0, keepdims=True), 1e-12)
                lg, reason = fit_logistic(t.reshape(N, H, W), w1.reshape(N, H, W), light,
                                          features=shadow_features, prior=prior, spatial=spatial)
                diag["shadow_always_lit"] = count(reason == 1)
                diag["shadow_never_lit"] = count(reason == 2)
                return lg, lg.mask(light).reshape(N, P)
            if prepared is not None and prepared.height is not None:
                # a tile: the height field, its scale and softness are the whole image's; offsets per pixel
                hp = prepared.height
                az, el = azimuth_elevation(light)
                reach = march_floors(el, prepared.scale, prepared.softness)
                jobs = list(zip(az, reach, strict=True))
                th = np.stack([x.ravel() for x in parallel_map(
                    lambda ae: tan_horizon(hp, ae[0], ae[1], rows=slice(r0, r0 + H)), jobs)])
                y2, w2 = height_fit_weights(t, wt)
                off = fit_height_offsets(th, y2, w2, el, prepared.scale, prepared.softness)
                hs = HeightShadow(height=hp[r0 : r0 + H], offset=off.reshape(H, W), scale=prepared.scale,
                                  softness=prepared.softness)
                params["height_scale"] = hs.scale
                params["shadow_softness"] = hs.softness
                return hs, height_visibility(th, off, el, hs.scale, hs.softness)
            hs = fit_height_shadow(_height_normals(base, coef, H, W), t.reshape(N, H, W), wt.reshape(N, H, W),
                                   light)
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
        noise, rec = _spec_noise(st, "spec.final")
        if spec_space == "normal":
            if normals is None:
                raise ValueError("spec_space='normal' needs a lambertian base and use_normals")
            image_shape = tuple(st.get("image_shape", lambda: (H, W)))
            feats = base_features(base, light)
            shape_c: str = spec_shape
            height_c: float = float("inf") if camera_widths is None else camera_widths
            if spec_shape == "auto" or camera_widths is None:
                # the distribution and the camera: image-wide, chosen on a sample (a tile replays the image's)
                def choose() -> tuple[str, float]:
                    k = max(1, math.ceil(math.sqrt(P / LOBE_SAMPLE_PIXELS)))
                    sub = (slice(None), slice(None, None, k), slice(None, None, k))
                    return choose_lobe(resid.reshape(N, H, W)[sub], lit.reshape(N, H, W)[sub],
                                       vis.reshape(N, H, W)[sub], light, coef.reshape(H, W, -1)[::k, ::k].reshape(
                                           -1, coef.shape[-1]), feats, r0 + np.arange(0, H, k), np.arange(0, W, k),
                                       image_shape, spec_shape, camera_widths, image_noise=noise)

                shape_c, height_c = st.get("spec.lobe", choose)
            camera = camera_above_centre(height_c, image_shape)
            params.update(spec_shape=shape_c, spec_camera=None if camera is None else [float(x) for x in camera])
            spec, dk = fit_microfacet(resid.reshape(N, H, W), lit.reshape(N, H, W), vis.reshape(N, H, W), light,
                                      coef, feats, shape=str(shape_c), residual_rgb=rr, image_noise=noise,
                                      record=rec, camera=camera, rows=r0 + np.arange(H))
            # the base corrected for the highlights' tails (fitted jointly with the lobe)
            coef = coef + dk
            dbase = DirectBase(kind=base, coef=coef.reshape(H, W, -1), chroma=dbase.chroma)
        else:
            spec = fit_specular(resid.reshape(N, H, W), (vis * lit).reshape(N, H, W), light, normals=normals,
                                residual_rgb=rr, shape=spec_shape, space=spec_space,
                                fill_unobserved=spec_fill, image_noise=noise, record=rec)
        _spec_recorded(st, "spec.final", rec)
        diag["specular_pixels"] = count(spec.present)
        spec_fit = spec.luminance(light).reshape(N, P)  # the lobe at the fit lights, as rendered
        if spec.space == "normal":
            spec_fit = spec_fit * vis
        if not spec_tint:
            # highlights are the light's colour: take them out before the diffuse chroma is measured, or
            # their tails pull the chroma of a dark, saturated material toward white
            S = spec_fit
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
        S = spec_fit if spec is not None else np.zeros((N, P), np.float32)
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
        cap = float(st.get("plain_cap", lambda: 2.0 * max(float(direct.max(initial=0.0)), 1e-6)))
        glob = GlobalModel(kind="linear", coef=gc.reshape(H, W, C, 3), chroma=None, cap=cap,
                           reason=np.zeros((H, W, C), np.uint8), rank_deficient=False)
        params["global_model"] = "linear"
    elif inp.global_ is not None:
        glob = fit_global(global_model, inp.global_, light, valid, color=global_color, cap=st.lookup("global_cap"))
        st.put("global_cap", glob.cap)
        diag["global_fallback_biquadratic"] = count((glob.reason == 1).any(axis=-1))
        diag["global_zero"] = count((glob.reason == 2).all(axis=-1))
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
                            space=p.get("spec_space", "light"),
                            camera=None if p.get("spec_camera") is None else tuple(p["spec_camera"]))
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


# pixels of the sparse sample the image-wide scalars of a tiled fit are recorded on
SAMPLE_PIXELS = 4096
# rows x columns of the full-resolution sample the height scale and softness are chosen on
SCALAR_SAMPLE_PIXELS = 4096


def tile_halo(opts: dict[str, Any]) -> int:
    """Rows of context a CBM tile needs: the radius of the neighbourhood the lobe's fall-off is chosen over
    (7 px; 15 px to fill unobserved lobes); the interpolation variant's eqs 1-3 look further."""
    h = 7 // 2
    if opts.get("spec_fill"):
        h = max(h, 15 // 2)
    return max(h, {"interp": 16}.get(str(opts.get("shadow")), 0))


def prepare_cbm(inp: FitInput, *, tile_pixels: int, kind: str = "cbm",
                progress: Callable[[int, int], None] | None = None, **o: Any) -> CbmPrepared | None:
    """Image-wide state a tiled fit of ``inp`` shares between its tiles (None when one tile holds it all).

    1. The image-wide scalars (bright levels, ratio floors, noise levels, caps) are recorded by fitting a
       sparse sample of the image (every k-th row and column, ~``SAMPLE_PIXELS``).
    2. Height-field variants: the base (and its labels) tile by tile, in parallel; the height field
       integrated from its normals (one (H, W) array: a tile would cut shadows cast across its border); the
       height scale and softness on ~``SCALAR_SAMPLE_PIXELS`` pixels of evenly spread rows at full
       resolution (horizons marched on the whole field).
    Memory: the input, O(H W) per-pixel state (3 coefficients, 2 x N bits, the height) and the tiles at work.
    ``progress(done, total)`` is called as the base's tiles complete.
    """
    from cbm.fit import tile_rows, tile_windows

    H, W, _ = inp.shape
    rows = tile_rows(tile_pixels, W, H, tile_halo(o))
    if rows >= H:
        return None
    k = max(1, math.ceil(math.sqrt(H * W / SAMPLE_PIXELS)))
    st = _Stats()
    sample = inp.strided(k)
    if o.get("shadow") != "height":  # purely per-pixel variants: every scalar recorded by fitting the sample
        fit_cbm(sample, kind=kind, **o, _stats=st)
        st.values["image_shape"] = (H, W)  # the sample's is smaller (the lobe's camera is in image widths)
        return CbmPrepared(stats=st.values)
    base = str(o.get("base", "lambert"))
    labels = str(o.get("labels", "ratio"))
    refine_base = int(o.get("refine_base", 1))
    refine = _refines_base(bool(o.get("specular", True)), refine_base, labels, base, "height")
    light = np.asarray(inp.light_dirs, np.float32)
    N = inp.n_lights
    # the base's scalars on the sample; those of later steps need the height field, so come further down
    hk, wk = sample.shape[:2]
    lum_k = luminance(finite(np.asarray(sample.direct, np.float32))).reshape(N, -1)
    _, _, coef_k = _direct_state(lum_k, light, base, labels, sample.valid_or_none(), refine, refine_base, hk, wk,
                                 st)
    st.put("floor.shadow", _ratio_floor(eval_base(base, coef_k, light).T))
    if inp.global_ is not None:
        st.put("global_cap", _global_cap(inp, str(o.get("global_color", "rgb"))))
    elif o.get("plain_global"):
        st.put("plain_cap", 2.0 * max(_band_max(inp.direct), 1e-6))

    def band_state(window: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        a0, a1, r0, r1 = window
        t = inp.rows(a0, a1)
        h = a1 - a0
        lum = luminance(finite(np.asarray(t.direct, np.float32))).reshape(N, -1)
        lit, fitw, coef = _direct_state(lum, light, base, labels, t.valid_or_none(), refine, refine_base, h, W,
                                        _Stats(st.values))
        c0, c1 = (r0 - a0) * W, (r1 - a0) * W

        def pack(b: np.ndarray) -> np.ndarray:
            return np.packbits(np.ascontiguousarray(b[:, c0:c1].T), axis=-1).reshape(r1 - r0, W, -1)

        return coef[c0:c1].reshape(r1 - r0, W, -1), pack(lit), pack(fitw)

    parts = parallel_map(band_state, tile_windows(H, rows, tile_halo(o)), progress)
    coef = np.concatenate([p[0] for p in parts])
    lit_b = np.concatenate([p[1] for p in parts])
    fitw_b = np.concatenate([p[2] for p in parts])
    del parts
    height = integrate_normals(_height_normals(base, coef.reshape(H * W, -1), H, W))
    # the two image-wide scalars at full resolution on evenly spread rows (whole rows: marching is per row)
    n_rows = int(min(H, max(16, math.ceil(SCALAR_SAMPLE_PIXELS / W))))
    rs = np.unique(np.linspace(0, H - 1, n_rows).round().astype(int))
    cs = slice(None, None, max(1, (len(rs) * W) // SCALAR_SAMPLE_PIXELS))
    az, el = azimuth_elevation(light)
    th = np.stack([x[:, cs].ravel() for x in parallel_map(lambda a: tan_horizon(height, a, rows=rs), list(az))])
    lum_s = luminance(finite(np.asarray(inp.direct[:, rs][:, :, cs], np.float32))).reshape(N, -1)
    pred_s = eval_base(base, np.ascontiguousarray(coef[rs][:, cs]).reshape(-1, coef.shape[-1]), light).T
    target, ok = ratio_visibility(lum_s, pred_s, st.values["floor.shadow"])
    wt = np.where(ok, pred_s, 0.0)
    if inp.valid is not None:
        wt = wt * np.asarray(inp.valid[:, rs][:, :, cs]).reshape(N, -1)
    y, w2 = height_fit_weights(target, wt)
    scale, softness = fit_height_scalars(th, y, w2, el)
    if o.get("specular", True):
        # the final lobe's noise levels, on the same pixels: their offsets, visibility and residual
        off = fit_height_offsets(th, y, w2, el, scale, softness)
        vis = height_visibility(th, off, el, scale, softness)
        lit_s = np.unpackbits(lit_b[rs][:, cs], axis=-1, count=N).reshape(-1, N).T.astype(np.float32)
        rec: dict[str, float] = {}
        S = lum_s.shape[1]
        fit_specular((lum_s - vis * pred_s).reshape(N, S, 1), (vis * lit_s).reshape(N, S, 1), light, record=rec)
        _spec_recorded(st, "spec.final", rec)
        st.put("image_shape", (H, W))
        shape_o, cam_o = str(o.get("spec_shape", "gaussian")), _camera_option(o.get("spec_camera", "auto"))
        if o.get("spec_space") == "normal" and (shape_o == "auto" or cam_o is None):
            cols = np.arange(W)[cs]
            grid = (N, len(rs), len(cols))
            st.put("spec.lobe", choose_lobe(
                (lum_s - vis * pred_s).reshape(grid), lit_s.reshape(grid) > 0.5, vis.reshape(grid), light,
                np.ascontiguousarray(coef[rs][:, cs]).reshape(-1, coef.shape[-1]), base_features(base, light), rs,
                cols, (H, W), shape_o, cam_o, image_noise=(float(rec["noise"]), float(rec["scale"]))))
    return CbmPrepared(stats=st.values, coef=coef, lit=lit_b, fitw=fitw_b, height=height, scale=scale,
                       softness=softness)


def march_floors(el: np.ndarray, scale: float, softness: float) -> list[float]:
    """Per fit light, the lowest horizon elevation (degrees) the march must resolve: a horizon more than
    the largest offset plus 8 softnesses below the light leaves it lit (visibility > 0.9996) whatever the
    offset, so occluders too far to rise above that need not be marched (``tan_horizon``'s
    ``min_elevation_deg``, for the unscaled height: the scale multiplies every tangent)."""
    margin = np.radians(max(abs(o) for o in OFFSETS_DEG)) + 8.0 * softness
    low = np.maximum(np.asarray(el, np.float64) - margin, np.radians(5.0))
    return [float(np.degrees(np.arctan(np.tan(x) / max(scale, 1e-6)))) for x in low]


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


def _make_prepare(name: str, defaults: dict[str, Any]) -> Any:
    def prepare_variant(inp: FitInput, *, tile_pixels: int, progress: Callable[[int, int], None] | None = None,
                        **opts: Any) -> dict[str, Any]:
        o = {**defaults, **opts}
        if o.get("prepared") is not None:
            return opts
        prep = prepare_cbm(inp, tile_pixels=tile_pixels, kind=name, progress=progress, **o)
        return opts if prep is None else {**opts, "prepared": prep}

    return prepare_variant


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
# the height field is integrated over the whole image before tiling (prepare_cbm); tiles then need context
# only for the lobe's roughness pooling, and the per-pixel variants for eqs 1-3 / the logistic's neighbours
def _make_halo(defaults: dict[str, Any]) -> Callable[[dict[str, Any]], int]:
    return lambda opts: tile_halo({**defaults, **opts})


for _name, _defaults in VARIANTS.items():
    register(_name, _make_fit(_name, _defaults), _load, description=_DESCRIPTIONS[_name], input="components",
             halo=_make_halo(_defaults), prepare=_make_prepare(_name, _defaults))
