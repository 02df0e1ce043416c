"""``auto``: Component Based Modeling with no more model than the data need, chosen per pixel / per tile.

The full CBM stores every component at every pixel (30-34 numbers per pixel). Most pixels of most surfaces need
less: no cast shadow falls on a flat patch, no highlight on a matte one, and the global light of a thin, smooth
layer follows a plane in ``l``. ``auto`` is built from the colleague's component modules and decides,
component by component, what to keep:

- **direct**: the registered ``cbm`` variant's direct fit (``direct_variant``; same labels, base refinement,
  tiling), so where ``auto`` keeps everything its direct render *is* that variant's. The lambertian base and
  chroma (``cbm.direct_base``) are kept everywhere. The eq. 7 lobe (``cbm.specular``) only where the
  detector found one *and* it lowers the pixel's training squared error on the direct luminance by more than
  ``2 k sigma^2`` (Akaike's criterion with known noise variance, i.e. Mallows' Cp; ``k`` = 4 coefficients,
  ``sigma`` = the robust residual level of the full direct model, floored at ``tolerance`` of the bright
  level). Shadows (``cbm.shadows``): a per-pixel horizon-logistic term is kept by the same criterion (k = 6);
  a height-field shadow predicts shadows at lights that were never captured, so it is applied wherever the
  height field shades the pixel anywhere on the dome above the lowest captured light, and its per-pixel
  horizon offset is stored only where it changes the mask by more than 1% somewhere on that dome.
- **global**: candidates (function, colour) from ``cbm.global_``: ``zero``, the paper's paraboloid /
  biquadratic / Gaussian and, where the module offers them, ``linear`` / ``cosine``; ``lrgb`` = one luminance
  function x constant chroma, ``rgb`` = per channel. Scored by **K-fold cross-validation over the lights**
  (fit on the other folds, squared error on the held-out one), summed over ``tile x tile`` blocks so the
  choice is spatially stable; per tile the *simplest* candidate whose extra CV error is within ``rel_tol`` of
  the error the model makes there anyway (best global CV error + direct residual) wins. ``zero`` (a
  single-component model) wins where the global light is negligible. The winner is refitted on all lights.

The model file stores only what was chosen: one ``select`` byte per pixel (bit 0 shadow applied, bit 1 lobe,
bit 2 horizon offset stored, bits 3-7 the global candidate), the dense base and chroma (and the dense height
field when any pixel is shadowed), and *packed* arrays whose rows are the pixels that chose the component, in
raster order (the row index is recovered from ``select``). ``meta()`` reports ``mean_coefficients`` (exact),
``coefficient_breakdown`` and ``bytes_per_pixel``; ``n_coefficients`` is the mean rounded up (the registry
asks for an int).

Options (``cbm fit --model auto`` uses the defaults): ``folds`` (4), ``tile`` (4), ``rel_tol`` (0.03),
``tolerance`` (1e-3), ``global_floor`` (1e-5), ``global_candidates`` (names like ``"paraboloid-lrgb"``;
default: every available one), ``force_shadow`` / ``force_specular`` (keep every term the full model has: for
tests), ``direct_variant`` (default ``cbm-height``: ``cbm`` without its shadow residual, or ``cbm-rti``
for plain RTI input where registered).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.direct_base import DirectBase, luminance
from cbm.global_ import GLOBAL_MODELS, GlobalModel, fit_global
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.models import names as registered_names
from cbm.shadows import HeightShadow, LogisticShadow
from cbm.specular import SpecularLobe

__all__ = ["AutoModel", "fit_auto", "global_candidate_names", "candidate_coefficients"]

SHADOW_BIT, SPEC_BIT, OFFSET_BIT, GLOBAL_SHIFT = 1, 2, 4, 3
MASK_TOL = 0.01  # a shadow mask change below 1% of the direct light is not worth a coefficient
_PREFERRED = ("linear", "paraboloid", "cosine", "biquadratic", "gaussian")


def global_candidate_names() -> list[str]:
    """Every global candidate this build offers, ``zero`` first, then ``KIND-lrgb`` and ``KIND-rgb``."""
    kinds = [k for k in _PREFERRED if k in GLOBAL_MODELS] + sorted(k for k in GLOBAL_MODELS if k not in _PREFERRED)
    return ["zero"] + [f"{k}-{c}" for c in ("lrgb", "rgb") for k in kinds]


def candidate_coefficients(name: str, channels: int = 3) -> int:
    """Stored numbers per pixel of a global candidate (``zero`` = 0)."""
    if name == "zero":
        return 0
    kind, color = name.rsplit("-", 1)
    f = GLOBAL_MODELS[kind]
    return f + channels if color == "lrgb" and channels > 1 else f * (channels if color == "rgb" else 1)


def _split(name: str) -> tuple[str, str]:
    kind, color = name.rsplit("-", 1)
    if kind not in GLOBAL_MODELS or color not in ("rgb", "lrgb"):
        raise ValueError(f"unknown global candidate {name!r}; expected one of {global_candidate_names()}")
    return kind, color


@dataclass(frozen=True, eq=False)
class AutoModel:
    """A fitted ``auto`` model: dense base, per-pixel choice byte, packed component coefficients.

    ``select`` (H, W) uint8; ``shadow`` a LogisticShadow with coef (1, n_s, 6) for the pixels with bit 0, or a
    HeightShadow (dense height field; applied at bit-0 pixels; horizon offsets stored for bit-2 pixels, 0
    elsewhere); ``specular`` (1, n_p, ...)
    for bit 1; ``globals_[j]`` the GlobalModel (1, n_j, ...) of candidate ``candidates[j]`` (j >= 1).
    """

    base: DirectBase
    select: np.ndarray
    shadow: LogisticShadow | HeightShadow | None
    specular: SpecularLobe | None
    candidates: tuple[str, ...]
    globals_: dict[int, GlobalModel]
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    kind: str = "auto"

    # ---- choices -------------------------------------------------------------------------------------
    @property
    def shape(self) -> tuple[int, int, int]:
        h, w = self.select.shape
        return int(h), int(w), int(self.base.chroma.shape[-1])

    def has_shadow(self) -> np.ndarray:
        return (np.asarray(self.select) & SHADOW_BIT) > 0

    def has_offset(self) -> np.ndarray:
        return (np.asarray(self.select) & OFFSET_BIT) > 0

    def has_specular(self) -> np.ndarray:
        return (np.asarray(self.select) & SPEC_BIT) > 0

    def global_choice(self) -> np.ndarray:
        """(H, W) index into ``candidates`` (0 = zero global)."""
        return np.asarray(self.select) >> GLOBAL_SHIFT

    # ---- rendering -----------------------------------------------------------------------------------
    def render_direct(self, light_dirs: np.ndarray) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        h, w, c = self.shape
        lum = self.base.luminance(l).reshape(len(l), h * w)
        sel = np.asarray(self.select).ravel()
        mask = np.ones((len(l), h * w), np.float32)  # the shadow term, where kept
        if isinstance(self.shadow, LogisticShadow):
            idx = np.flatnonzero(sel & SHADOW_BIT)
            mask[:, idx] = self.shadow.mask(l)[:, 0]
        elif isinstance(self.shadow, HeightShadow):
            idx = np.flatnonzero(sel & SHADOW_BIT)
            mask[:, idx] = self.shadow.mask(l).reshape(len(l), h * w)[:, idx]
        lum *= mask
        out = lum[..., None] * np.asarray(self.base.chroma).reshape(1, h * w, c)
        if self.specular is not None:
            idx = np.flatnonzero(sel & SPEC_BIT)
            spec = self.specular.luminance(l)[:, 0, :]
            if self.specular.space == "normal":  # shadowed with the base, as the full model renders it
                spec = spec * mask[:, idx]
            out[:, idx] += spec[..., None]
        return out.reshape(len(l), h, w, c).astype(np.float32)

    def render_global(self, light_dirs: np.ndarray) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        h, w, c = self.shape
        out = np.zeros((len(l), h * w, c), np.float32)
        choice = self.global_choice().ravel()
        for j, gm in self.globals_.items():
            idx = np.flatnonzero(choice == j)
            out[:, idx] = gm.render(l)[:, 0]
        return out.reshape(len(l), h, w, c)

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        l = check_light_dirs(light_dirs)
        out = self.render_direct(l)
        if self.globals_:
            out = out + self.render_global(l)
        return apply_intensities(out, intensities, combine)

    # ---- storage -------------------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        a: dict[str, np.ndarray] = {"select": np.asarray(self.select, np.uint8), "base.coef": self.base.coef,
                                    "base.chroma": self.base.chroma}
        if isinstance(self.shadow, LogisticShadow):
            a["shadow.coef"] = self.shadow.coef[0]
        elif isinstance(self.shadow, HeightShadow):
            a["shadow.height"] = self.shadow.height
            a["shadow.offset"] = np.asarray(self.shadow.offset).ravel()[self.has_offset().ravel()]
        if self.specular is not None:
            s = self.specular
            a["spec.params"] = np.stack([s.mu[0, :, 0], s.mu[0, :, 1], s.eta[0], s.delta[0]], axis=1)
        for j, gm in self.globals_.items():
            name = self.candidates[j]
            a[f"global.{name}.coef"] = gm.coef[0]
            if np.any(gm.reason):  # fallback / zero channels (per channel in newer global_ modules)
                a[f"global.{name}.reason"] = np.asarray(gm.reason[0], np.uint8)
            if gm.chroma is not None:
                a[f"global.{name}.chroma"] = gm.chroma[0]
        return a

    def coefficient_breakdown(self) -> dict[str, float]:
        """Mean stored numbers per pixel, by component (all channels)."""
        h, w, c = self.shape
        p = max(h * w, 1)
        b = {"base": float(self.base.coef.shape[-1]), "direct_chroma": float(c)}
        if isinstance(self.shadow, LogisticShadow):
            b["shadow"] = float(self.shadow.coef.size) / p
        elif isinstance(self.shadow, HeightShadow):
            b["shadow"] = 1.0 + float(self.has_offset().sum()) / p  # dense height + packed offsets
        if self.specular is not None:
            b["specular"] = 4.0 * self.specular.eta.size / p
        b["global"] = float(sum(candidate_coefficients(self.candidates[j], c) * gm.coef.shape[1]
                                for j, gm in self.globals_.items())) / p
        return b

    def coefficients_per_pixel(self) -> np.ndarray:
        """(H, W) stored numbers at each pixel (the dense height field of a height-field shadow counts 1
        everywhere once any pixel keeps a shadow)."""
        h, w, c = self.shape
        out = np.full((h, w), float(self.base.coef.shape[-1] + c))
        if isinstance(self.shadow, LogisticShadow):
            out += self.shadow.coef.shape[-1] * self.has_shadow()
        elif isinstance(self.shadow, HeightShadow):
            out += 1.0 + self.has_offset()
        if self.specular is not None:
            out += 4.0 * self.has_specular()
        choice = self.global_choice()
        for j in self.globals_:
            out += candidate_coefficients(self.candidates[j], c) * (choice == j)
        return out

    @property
    def mean_coefficients(self) -> float:
        return float(sum(self.coefficient_breakdown().values()))

    def bytes_per_pixel(self) -> float:
        h, w, _ = self.shape
        return float(sum(np.asarray(v).nbytes for v in self.arrays().values())) / max(h * w, 1)

    def meta(self) -> dict[str, Any]:
        h, w, c = self.shape
        choice = self.global_choice()
        counts = {self.candidates[j]: int((choice == j).sum()) for j in range(len(self.candidates))
                  if (choice == j).any()}
        params = dict(self.params)
        params["candidates"] = list(self.candidates)
        params["global_caps"] = {self.candidates[j]: gm.cap for j, gm in self.globals_.items()}
        if isinstance(self.shadow, LogisticShadow):
            params["shadow_features"] = self.shadow.features
        elif isinstance(self.shadow, HeightShadow):
            params["height_scale"] = self.shadow.scale
            params["shadow_softness"] = self.shadow.softness
        diag = dict(self.diagnostics)
        diag.update(shadow_pixels=int(self.has_shadow().sum()), specular_pixels=int(self.has_specular().sum()),
                    global_choice=counts)
        return {
            "kind": self.kind,
            "params": params,
            "diagnostics": diag,
            "components": ["direct", "global"] if self.globals_ else ["direct"],
            "n_coefficients": int(np.ceil(self.mean_coefficients - 1e-9)),
            "mean_coefficients": round(self.mean_coefficients, 4),
            "coefficient_breakdown": {k: round(v, 4) for k, v in self.coefficient_breakdown().items()},
            "bytes_per_pixel": round(self.bytes_per_pixel(), 4),
            "shared_arrays": [k for k in self.arrays() if k not in ("select", "shadow.height")
                              and not k.startswith("base.")],
            "channels": c,
        }


# ---------------------------------------------------------------------------------------------------------
def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.clip(z, -60.0, 60.0)))


def _row(a: np.ndarray) -> np.ndarray:
    """Per-pixel rows (n, ...) -> a one-row image (1, n, ...), the layout the component classes render."""
    return np.asarray(a)[None]


def _fold_of(light_dirs: np.ndarray, folds: int) -> np.ndarray:
    """Fold index per light: lights sorted by elevation, then dealt round-robin, so every fold spans the dome."""
    order = np.argsort(-np.asarray(light_dirs)[:, 2], kind="stable")
    f = np.empty(len(order), np.int64)
    f[order] = np.arange(len(order)) % folds
    return f


def _tile_sum(err: np.ndarray, tile: int) -> np.ndarray:
    """(H, W) -> (H, W): every pixel gets the sum over its ``tile x tile`` block."""
    h, w = err.shape
    th, tw = -(-h // tile), -(-w // tile)
    pad = np.zeros((th * tile, tw * tile), np.float64)
    pad[:h, :w] = err
    s = pad.reshape(th, tile, tw, tile).sum(axis=(1, 3))
    return np.repeat(np.repeat(s, tile, 0), tile, 1)[:h, :w]


def _global_cap(g: np.ndarray, color: str) -> float:
    chan = g if color == "rgb" else luminance(g)[..., None]
    return float(2.0 * max(float(chan.max(initial=0.0)), 1e-6))


def _cv_errors(g: np.ndarray, light_dirs: np.ndarray, valid: np.ndarray | None, names: list[str],
               folds: int) -> tuple[np.ndarray, np.ndarray]:
    """K-fold CV squared error per candidate and pixel (J, H, W), and the valid sample weights (N, H, W)."""
    n, h, w, c = g.shape
    fold = _fold_of(light_dirs, folds)
    vw = np.ones((n, h, w), np.float64) if valid is None else valid.astype(np.float64)
    errs = np.zeros((len(names), h, w), np.float64)
    for k in range(folds):
        test, train = fold == k, fold != k
        if not test.any() or train.sum() < 2:
            continue
        gt = g[test].astype(np.float64)
        wt = vw[test][..., None]
        for j, name in enumerate(names):
            if name == "zero":
                pred = np.zeros_like(gt)
            else:
                kind, color = _split(name)
                gm = fit_global(kind, g[train], light_dirs[train], None if valid is None else valid[train],
                                color=color)
                pred = gm.render(light_dirs[test])
            errs[j] += ((pred - gt) ** 2 * wt).sum(axis=(0, 3))
    return errs, vw


def _select_global(g: np.ndarray, light_dirs: np.ndarray, valid: np.ndarray | None, names: list[str],
                   folds: int, tile: int, rel_tol: float, floor2: float, direct_err: np.ndarray,
                   screen: int = 3) -> tuple[np.ndarray, dict[str, float], list[str]]:
    """Per-pixel index into ``names`` chosen by K-fold CV over the lights, aggregated over tiles.

    A candidate is "as good as the best" on a tile when its extra CV error is within ``rel_tol`` of the error
    the model makes there anyway (the best global's CV error plus the direct model's residual
    ``direct_err`` (H, W)), or below the noise floor: errors add in quadrature, so the render's RMSE grows
    by at most about ``rel_tol / 2``.

    The Gaussian's iterative log fit costs 20-50x a linear one, so candidates are first screened on every
    ``screen``-th pixel and row (per-pixel choice): a candidate no screened pixel would choose is not
    cross-validated on the whole image. Returns the choice, the CV RMSE per candidate, and the pruned ones.
    """
    n, h, w, c = g.shape
    pruned: list[str] = []
    if screen > 1 and min(h, w) >= 4 * screen and len(names) > 2:
        sub = g[:, ::screen, ::screen]
        vs = None if valid is None else valid[:, ::screen, ::screen]
        e, v = _cv_errors(sub, light_dirs, vs, names, folds)
        nv = v.sum(axis=0) * c
        de = direct_err[::screen, ::screen]
        ok = e <= e.min(axis=0)[None] + rel_tol * (e.min(axis=0) + de)[None] + nv[None] * floor2
        chosen = np.bincount(np.argmax(ok, axis=0).ravel(), minlength=len(names))
        keep = [nm for j, nm in enumerate(names) if j == 0 or chosen[j] > 0]
        pruned = [nm for nm in names if nm not in keep]
    else:
        keep = list(names)
    errs, vw = _cv_errors(g, light_dirs, valid, keep, folds)
    tiles = np.stack([_tile_sum(e, tile) for e in errs])
    nvals = _tile_sum(vw.sum(axis=0) * c, tile)
    best = tiles.min(axis=0)
    ok = tiles <= best[None] + rel_tol * (best + _tile_sum(direct_err, tile))[None] + nvals[None] * floor2
    local = np.argmax(ok, axis=0)  # names are ordered by size: the first acceptable is the simplest
    choice = np.asarray([names.index(nm) for nm in keep], np.uint8)[local]
    total = max(float(vw.sum() * c), 1.0)
    cv_rmse = {name: float(np.sqrt(errs[j].sum() / total)) for j, name in enumerate(keep)}
    return choice, cv_rmse, pruned


def fit_auto(
    inp: FitInput,
    *,
    folds: int = 4,
    tile: int = 4,
    rel_tol: float = 0.03,
    tolerance: float = 1e-3,
    global_floor: float = 1e-5,
    global_candidates: list[str] | tuple[str, ...] | None = None,
    force_shadow: bool = False,
    force_specular: bool = False,
    direct_variant: str | None = None,
) -> AutoModel:
    """Fit ``auto`` (see the module docstring). ``inp`` may be plain RTI input (no global component)."""
    if folds < 2 or tile < 1:
        raise ValueError(f"auto: folds must be >= 2 and tile >= 1, got {folds}, {tile}")
    light = np.asarray(inp.light_dirs, np.float64)
    valid = inp.valid_or_none()
    from cbm.fit import fit as fit_any  # cbm.fit imports the registry, which imports this module
    from cbm.models.cbm import CbmModel

    if direct_variant is None:  # the variant made for the input: plain RTI images have their own
        direct_variant = "cbm-rti" if inp.global_ is None and "cbm-rti" in registered_names() else "cbm-height"

    # the whole input, as the variant would see it: a direct-only call would look like plain RTI input, which
    # the height-field variants model differently (a global term fitted jointly with the base)
    full = fit_any(inp, direct_variant)
    if not isinstance(full, CbmModel):
        raise ValueError(f"auto: direct_variant {direct_variant!r} is not a CBM variant")
    base = getattr(full, "base", None)
    sh = getattr(full, "shadow", None)
    spec = getattr(full, "specular", None)
    if not isinstance(base, DirectBase) or not (sh is None or isinstance(sh, LogisticShadow | HeightShadow)):
        raise ValueError(f"auto: direct_variant {direct_variant!r} must be a CBM variant with a height-field, "
                         "horizon-logistic or no shadow model")
    n, h, w, c = inp.direct.shape
    p = h * w
    # float32 (N, P) working arrays, sums in float64: the selection sees the whole image at once
    lum = np.nan_to_num(luminance(np.asarray(inp.direct, np.float32))).reshape(n, p)
    vw = np.ones((n, p), np.float32) if valid is None else valid.reshape(n, p).astype(np.float32)
    b = base.luminance(light).reshape(n, p)
    m = np.ones((n, p), np.float32) if sh is None else sh.mask(light).reshape(n, p)
    s = np.zeros((n, p), np.float32) if spec is None else spec.luminance(light).reshape(n, p)
    if spec is not None and spec.space == "normal":  # a lobe around the normal is shadowed with the base
        s = s * m

    def sse(pred: np.ndarray) -> np.ndarray:
        return (((lum - pred) ** 2) * vw).sum(axis=0, dtype=np.float64)

    r_full = np.abs(lum - (b * m + s))[vw > 0]
    scale = float(np.percentile(lum[vw > 0], 99)) if r_full.size else 0.0
    sigma = max(1.4826 * float(np.median(r_full)) if r_full.size else 0.0, tolerance * scale, 1e-9)
    sigma2 = sigma * sigma
    # lobe: only a candidate where the detector found one; kept where it pays 2 k sigma^2 (k = 4)
    keep_spec = np.zeros(p, bool)
    if spec is not None:
        present = np.asarray(spec.present).ravel() & (np.asarray(spec.eta).ravel() > 0)
        gain = sse(b * m) - sse(b * m + s)
        keep_spec = present & (force_specular | (gain > 2 * 4 * sigma2))
    s_kept = np.where(keep_spec[None], s, np.float32(0.0))
    keep_shadow = np.zeros(p, bool)
    keep_offset = np.zeros(p, bool)
    gain_sh = sse(b + s_kept) - sse(b * m + s_kept)
    if isinstance(sh, LogisticShadow):
        keep_shadow = np.full(p, True) if force_shadow else gain_sh > 2 * sh.coef.shape[-1] * sigma2
    elif isinstance(sh, HeightShadow):
        # a height field predicts shadows at lights that were never captured, so it is applied wherever it
        # shades the pixel anywhere on the dome above the lowest captured light, or where the captured shadows
        # ask for it. A pixel's horizon offset (1 number) is stored only where it changes the mask by more
        # than MASK_TOL somewhere on that dome: the offset fit has no reason to stay at 0 where no shadow was
        # seen (on a plane it drifts to any value below the lowest light), and a training-error criterion
        # would drop offsets that matter at unseen lights (measured: +3% held-out error on stone).
        el0 = float(np.arcsin(np.clip(light[:, 2].min(), 0.0, 1.0)))
        az = np.deg2rad(np.arange(0.0, 360.0, 10.0))
        probe = np.stack([np.cos(el0) * np.cos(az), np.cos(el0) * np.sin(az), np.full(len(az), np.sin(el0))], 1)
        hor = replace(sh, offset=np.zeros_like(sh.offset)).horizon(probe).reshape(len(az), p)
        off = np.asarray(sh.offset, np.float32).ravel()
        soft = max(float(sh.softness), 1e-4)
        diff = np.zeros(p)
        for el in np.linspace(el0, np.pi / 2, 12):
            d = np.abs(_sigmoid((el - hor) / soft) - _sigmoid((el - hor - off) / soft))
            diff = np.maximum(diff, d.max(axis=0))
        keep_offset = force_shadow | (diff > MASK_TOL)
        low = _sigmoid((el0 - hor - np.where(keep_offset, off, 0.0)) / soft).min(axis=0)
        shades = low < 1.0 - MASK_TOL
        keep_shadow = force_shadow | shades | keep_offset | (gain_sh > 2 * sigma2)
    select = (keep_shadow.astype(np.uint8) * SHADOW_BIT | keep_spec.astype(np.uint8) * SPEC_BIT
              | keep_offset.astype(np.uint8) * OFFSET_BIT)
    diag: dict[str, Any] = {k: v for k, v in full.meta().get("diagnostics", {}).items()
                            if k in ("base_no_lit", "shadow_always_lit", "shadow_never_lit")}
    diag["noise_sigma"] = sigma
    shadow: LogisticShadow | HeightShadow | None = None
    if isinstance(sh, LogisticShadow) and keep_shadow.any():
        shadow = LogisticShadow(coef=_row(sh.coef.reshape(p, -1)[keep_shadow]), features=sh.features)
    elif isinstance(sh, HeightShadow) and keep_shadow.any():
        shadow = replace(sh, offset=np.where(keep_offset.reshape(h, w), sh.offset, 0.0).astype(np.float32))
    lobe = None
    if spec is not None and keep_spec.any():
        lobe = SpecularLobe(mu=_row(spec.mu.reshape(p, 2)[keep_spec]), eta=_row(spec.eta.ravel()[keep_spec]),
                            delta=_row(spec.delta.ravel()[keep_spec]), tint=None,
                            present=_row(np.ones(int(keep_spec.sum()), bool)), shape=spec.shape, space=spec.space)
    plain = None  # plain RTI input: the global term the variant fitted jointly with the base, kept as is
    if inp.global_ is None and full.global_ is not None:
        plain = (f"{full.global_.kind}-{'rgb' if full.global_.chroma is None else 'lrgb'}", full.global_)
    names = ["zero"] if inp.global_ is None else list(global_candidates or global_candidate_names())
    if plain is not None and plain[0] not in names:
        names.append(plain[0])
    if "zero" not in names:
        names = ["zero", *names]
    for nm in names[1:]:
        _split(nm)
    names = sorted(names, key=lambda x: (candidate_coefficients(x, c), names.index(x)))
    if len(names) > 31:
        raise ValueError("auto: at most 31 global candidates")
    globals_: dict[int, GlobalModel] = {}
    if inp.global_ is not None:
        g = np.nan_to_num(np.asarray(inp.global_, np.float32))
        scale_g = float(np.percentile(luminance(inp.total()), 99))
        res = (full.render_direct(light) - np.asarray(inp.direct, np.float32)) ** 2
        direct_err = (res.sum(axis=-1) * vw.reshape(n, h, w)).sum(axis=0)
        choice, cv, pruned = _select_global(g, light, valid, names, folds, tile, rel_tol,
                                            (global_floor * scale_g) ** 2, direct_err)
        diag["global_cv_rmse"] = cv
        diag["global_screened_out"] = ",".join(pruned)
        flat = choice.ravel()
        for j in np.unique(flat):
            if j == 0:
                continue
            kind, color = _split(names[int(j)])
            sel = flat == j
            sub = g.reshape(n, p, c)[:, sel][:, None]
            vsub = None if valid is None else valid.reshape(n, p)[:, sel][:, None]
            gm = fit_global(kind, sub, light, vsub, color=color)
            # the image-wide cap of the full model, so the same choice renders the same
            globals_[int(j)] = replace(gm, cap=_global_cap(g, color))
        select = (select | (choice.ravel().astype(np.uint8) << GLOBAL_SHIFT)).astype(np.uint8)
    elif plain is not None:
        j = names.index(plain[0])
        gp = plain[1]
        globals_[j] = replace(gp, coef=_row(gp.coef.reshape(p, *gp.coef.shape[2:])),
                              chroma=None if gp.chroma is None else _row(gp.chroma.reshape(p, -1)),
                              reason=_row(np.asarray(gp.reason).reshape(p, *np.asarray(gp.reason).shape[2:])))
        select = (select | np.uint8(j << GLOBAL_SHIFT)).astype(np.uint8)
    params = dict(folds=folds, tile=tile, rel_tol=rel_tol, tolerance=tolerance, global_floor=global_floor,
                  direct_variant=direct_variant,
                  base=base.kind, force_shadow=force_shadow, force_specular=force_specular)
    if lobe is not None:
        params.update(spec_shape=lobe.shape, spec_space=lobe.space)
    return AutoModel(base=base, select=select.reshape(h, w), shadow=shadow, specular=lobe,
                     candidates=tuple(names), globals_=globals_, params=params, diagnostics=diag)


# ---- registry ------------------------------------------------------------------------------------------
def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> AutoModel:
    p = dict(meta.get("params", {}))
    names = tuple(str(x) for x in p.pop("candidates"))
    caps = dict(p.pop("global_caps", {}))
    feats = str(p.pop("shadow_features", "horizon"))
    select = np.asarray(arrays["select"])
    base = DirectBase(kind=str(p["base"]), coef=np.asarray(arrays["base.coef"]),
                      chroma=np.asarray(arrays["base.chroma"]))
    shadow: LogisticShadow | HeightShadow | None = None
    if "shadow.coef" in arrays:
        shadow = LogisticShadow(coef=_row(arrays["shadow.coef"]), features=feats)
    elif "shadow.height" in arrays:
        height = np.asarray(arrays["shadow.height"])
        offset = np.zeros(height.size, np.float32)
        offset[np.flatnonzero(select.ravel() & OFFSET_BIT)] = np.asarray(arrays["shadow.offset"])
        shadow = HeightShadow(height=height, offset=offset.reshape(height.shape),
                              scale=float(p.pop("height_scale")), softness=float(p.pop("shadow_softness")))
    lobe = None
    if "spec.params" in arrays:
        sp = np.asarray(arrays["spec.params"], np.float32)
        lobe = SpecularLobe(mu=_row(sp[:, :2]), eta=_row(sp[:, 2]), delta=_row(sp[:, 3]), tint=None,
                            present=_row(np.ones(len(sp), bool)), shape=str(p.get("spec_shape", "gaussian")),
                            space=str(p.get("spec_space", "light")))
    globals_: dict[int, GlobalModel] = {}
    for j, name in enumerate(names):
        key = f"global.{name}.coef"
        if key not in arrays:
            continue
        kind, _ = _split(name)
        coef = np.asarray(arrays[key])
        reason = arrays.get(f"global.{name}.reason")
        chroma = arrays.get(f"global.{name}.chroma")
        globals_[j] = GlobalModel(kind=kind, coef=_row(coef),
                                  chroma=None if chroma is None else _row(chroma),
                                  cap=float(caps[name]),
                                  reason=_row(np.zeros(len(coef), np.uint8) if reason is None else reason))
    return AutoModel(base=base, select=select, shadow=shadow, specular=lobe, candidates=names,
                     globals_=globals_, params=p, diagnostics=dict(meta.get("diagnostics", {})),
                     kind=str(meta.get("kind", "auto")))


register("auto", fit_auto, _load, input="components", tileable=False,
         description="CBM with per-pixel/per-tile component selection: shadow/lobe only where observed, "
                     "global function by cross-validation; stores only what was chosen")
