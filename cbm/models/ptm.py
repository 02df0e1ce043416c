"""Polynomial Texture Maps (Malzbender, Gelb, Wolters 2001): per pixel
``L(u, v) = a0 u^2 + a1 v^2 + a2 u v + a3 u + a4 v + a5`` with (u, v) = (lx, ly).

- ``ptm`` (RGB PTM): one coefficient set per channel, 6 C numbers per pixel.
- ``ptm-lrgb`` (LRGB PTM): one luminance polynomial and a per-pixel colour, output = L(u, v) * rgb;
  6 + C numbers per pixel. Luminance is Rec. 709 Y of linear RGB; rgb is the least-squares colour scale
  ``sum_n L_n RGB_n / sum_n L_n^2`` over valid samples, so Y(rgb) is about 1.

Fit space (``space``, :mod:`cbm.fitspace`): on 8-bit sRGB inputs the polynomial is fitted to the stored,
sRGB-encoded values by default, as RTIBuilder and PTMfitter do (``space="linear"``: to linear values); the
space is recorded in ``params`` and the model file, and ``render`` decodes encoded-space values to linear.

Degenerate light sets fall back (``cbm.linear``): a ring at one elevation makes u^2 + v^2 constant, so
u^2, v^2 and 1 are collinear; the fallback keeps the azimuthal terms (u^2 - v^2, uv, u, v, 1), then the
linear (u, v, 1), then the constant. The level per pixel is stored (``level``) and counted in diagnostics.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.colour import luminance_or_mean
from cbm.data import FitInput
from cbm.fitspace import fitted_values, resolve_saturated, resolve_space, to_linear
from cbm.linear import DEFAULT_MAX_VARIANCE, DEFAULT_RCOND, level_counts, solve_basis
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.models.basis_render import coef_t, render_basis

TERMS = ("u2", "v2", "uv", "u", "v", "1")
LEVELS = ("full", "azimuthal", "linear", "constant", "no_data")


def ptm_basis(light_dirs: np.ndarray) -> np.ndarray:
    """(N, 3) light directions -> (N, 6) PTM design [u^2, v^2, uv, u, v, 1] (float64)."""
    l = np.asarray(light_dirs, np.float64)
    u, v = l[:, 0], l[:, 1]
    return np.stack([u * u, v * v, u * v, u, v, np.ones_like(u)], axis=1)


def ptm_fallbacks() -> list[np.ndarray]:
    """Reduced bases (6, K_j) in the PTM coefficient layout, tried in order."""
    azim = np.zeros((6, 5))
    azim[0, 0], azim[1, 0] = 0.5, -0.5  # (u^2 - v^2)/2: the part of u^2, v^2 a ring still sees
    azim[2:, 1:] = np.eye(4)
    lin = np.zeros((6, 3))
    lin[3:, :] = np.eye(3)
    const = np.zeros((6, 1))
    const[5, 0] = 1.0
    return [azim, lin, const]


def _solve(inp: FitInput, values: np.ndarray, rcond: float, ridge: float,
           max_variance: float | None) -> tuple[np.ndarray, np.ndarray]:
    """values (N, H, W, C) -> coef (H, W, 6, C), level (H, W)."""
    n, h, w, c = values.shape
    valid = inp.valid_or_none()
    coef, level = solve_basis(ptm_basis(inp.light_dirs), values.reshape(n, h * w, c),
                              None if valid is None else valid.reshape(n, h * w),
                              ptm_fallbacks(), rcond=rcond, ridge=ridge, max_variance=max_variance)
    return coef.reshape(h, w, 6, c), level.reshape(h, w)


@dataclass(frozen=True, eq=False)
class PtmModel:
    """RGB (``rgb is None``) or LRGB PTM.

    coef: (H, W, 6, C) for RGB, (H, W, 6, 1) luminance for LRGB; rgb: (H, W, C) or None; level: (H, W) uint8;
    space: "linear" or "encoded" (the polynomial's values are sRGB-encoded; see :mod:`cbm.fitspace`).
    """

    coef: np.ndarray
    level: np.ndarray
    rgb: np.ndarray | None = None
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    space: str = "linear"

    @property
    def kind(self) -> str:  # type: ignore[override]
        return "ptm" if self.rgb is None else "ptm-lrgb"

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        return apply_intensities(to_linear(self.render_values(light_dirs), self.space), intensities, combine)

    def render_values(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, 3) lights -> the polynomial's values (M, H, W, C) float32 in the fit ``space``: for an
        encoded-space model the sRGB-encoded values a viewer shows (before it clamps them to 0..1)."""
        b = ptm_basis(check_light_dirs(light_dirs)).astype(np.float32)
        out = render_basis(b, self._coef_t, self.coef.shape)
        if self.rgb is not None:
            out = out * self.rgb[None]
        return out

    @functools.cached_property
    def _coef_t(self) -> np.ndarray:  # the coefficients in render order, made on the first render
        return coef_t(self.coef)

    def arrays(self) -> dict[str, np.ndarray]:
        a = {"coef": self.coef, "level": self.level}
        if self.rgb is not None:
            a["rgb"] = self.rgb
        return a

    def meta(self) -> dict[str, Any]:
        c = int(self.coef.shape[-1]) if self.rgb is None else int(self.rgb.shape[-1])
        return {
            "kind": self.kind,
            "params": {"terms": list(TERMS), "levels": list(LEVELS), **self.params, "space": self.space},
            "diagnostics": dict(self.diagnostics),
            "components": ["image"],
            "n_coefficients": 6 * c if self.rgb is None else 6 + c,
            "shared_arrays": [],
        }


def _diag(level: np.ndarray) -> dict[str, Any]:
    return {"fallback_pixels": level_counts(level, LEVELS)}


def fit_ptm(inp: FitInput, *, rcond: float = DEFAULT_RCOND, ridge: float = 0.0,
            max_variance: float | None = DEFAULT_MAX_VARIANCE, space: str | None = None,
            saturated: str | None = None) -> PtmModel:
    """RGB PTM of the images ``inp.total()``, one coefficient set per channel.

    space : "encoded", "linear" or None (default: "encoded" for sRGB inputs; see :mod:`cbm.fitspace`).
    saturated : "fit", "mask" or None (default: fit them in the encoded space, mask them in linear).
    """
    sp = resolve_space(space, inp.encoding)
    sat = resolve_saturated(saturated, sp)
    inp, values = fitted_values(inp, sp, sat)
    coef, level = _solve(inp, values, rcond, ridge, max_variance)
    return rgb_ptm(coef, level, rcond=rcond, ridge=ridge, max_variance=max_variance, saturated=sat, space=sp)


def rgb_ptm(coef: np.ndarray, level: np.ndarray, *, rcond: float, ridge: float, max_variance: float | None,
            saturated: str, space: str) -> PtmModel:
    """The RGB PTM of solved coefficients (H, W, 6, C) and levels (H, W), as :func:`fit_ptm` records it (a
    streamed fit, :mod:`cbm.stream`, solves them without a stack)."""
    return PtmModel(coef, level, None, {"rcond": rcond, "ridge": ridge, "max_variance": max_variance,
                                        "saturated": saturated}, _diag(level), space)


def fit_ptm_lrgb(inp: FitInput, *, rcond: float = DEFAULT_RCOND, ridge: float = 0.0,
                 max_variance: float | None = DEFAULT_MAX_VARIANCE, space: str | None = None,
                 saturated: str | None = None) -> PtmModel:
    """LRGB PTM: a luminance polynomial times a per-pixel colour (both in the fit ``space``; ``space`` and
    ``saturated`` as in :func:`fit_ptm`)."""
    sp = resolve_space(space, inp.encoding)
    sat = resolve_saturated(saturated, sp)
    inp, img = fitted_values(inp, sp, sat)
    lum = luminance_or_mean(img)  # (N, H, W)
    coef, level = _solve(inp, lum[..., None], rcond, ridge, max_variance)
    wts = np.ones(lum.shape, np.float32) if inp.valid is None else inp.valid.astype(np.float32)
    num = np.einsum("nhw,nhwc->hwc", wts * lum, img)
    den = np.einsum("nhw,nhw->hw", wts * lum, lum)
    ok = den > 1e-12
    rgb = np.where(ok[..., None], num / np.where(ok, den, 1.0)[..., None], 1.0).astype(np.float32)
    diag = _diag(level)
    diag["dark_pixels"] = int((~ok).sum())  # no luminance anywhere: colour set to white
    return PtmModel(coef, level, rgb, {"rcond": rcond, "ridge": ridge, "max_variance": max_variance,
                                       "luminance": "rec709", "saturated": sat}, diag, sp)


def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> PtmModel:
    params = {k: v for k, v in meta.get("params", {}).items() if k not in ("terms", "levels", "space")}
    space = str(meta.get("params", {}).get("space", "linear"))  # files before the option: linear
    return PtmModel(arrays["coef"], arrays["level"], arrays.get("rgb"), params, meta.get("diagnostics", {}),
                    space)


register("ptm", fit_ptm, _load, description="PTM RGB (Malzbender 2001), 6 coefficients per channel")
register("ptm-lrgb", fit_ptm_lrgb, _load, description="PTM LRGB: luminance biquadratic x per-pixel colour")
