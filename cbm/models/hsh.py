"""Hemispherical harmonics (Gautron et al. 2004) as fitted by RTIBuilder and rendered by RTIViewer/Relight:
``hsh2`` (order 2, 4 terms per channel) and ``hsh3`` (order 3, 9 terms per channel).

Basis in theta (from the surface normal, z) and phi (azimuth from +x), with the normalization and term order
of the RTI viewers, so coefficients can be exported to .rti unchanged. theta is clamped to
``pi/2 - theta_margin`` (Relight uses 0.01) at fit and render alike, so grazing lights stay in the basis's
domain. Fallbacks for degenerate light sets: fewer lights than terms drop to order 2; a ring at one
elevation cannot separate the theta-only terms, so the next fallback keeps the azimuthal ones (1, cos phi,
sin phi, cos 2phi, sin 2phi), then (1, cos phi, sin phi); then the constant.

Fit space (``space``, :mod:`cbm.fitspace`): sRGB inputs are fitted in their stored encoded values by
default, as RTIBuilder and Relight do; ``space="linear"`` fits linear values.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.fitspace import fitted_values, resolve_saturated, resolve_space, to_linear
from cbm.linear import DEFAULT_MAX_VARIANCE, DEFAULT_RCOND, level_counts, solve_basis
from cbm.models import apply_intensities, check_light_dirs, register
from cbm.models.basis_render import coef_t, render_basis

THETA_MARGIN = 0.01


def hsh_basis(light_dirs: np.ndarray, order: int, theta_margin: float = THETA_MARGIN) -> np.ndarray:
    """(N, 3) light directions -> (N, order^2) HSH design (order 1..3), float64."""
    l = np.asarray(light_dirs, np.float64)
    phi = np.arctan2(l[:, 1], l[:, 0])
    theta = np.minimum(np.arccos(np.clip(l[:, 2], -1.0, 1.0)), np.pi / 2 - theta_margin)
    ct = np.cos(theta)
    ct2 = ct * ct
    s = np.sqrt(np.maximum(ct - ct2, 0.0))
    cp, sp = np.cos(phi), np.sin(phi)
    pi = np.pi
    cols = [np.full_like(ct, 1 / np.sqrt(2 * pi))]
    if order >= 2:
        cols += [np.sqrt(6 / pi) * cp * s, np.sqrt(3 / (2 * pi)) * (-1 + 2 * ct), np.sqrt(6 / pi) * s * sp]
    if order >= 3:
        cols += [
            np.sqrt(30 / pi) * np.cos(2 * phi) * (-ct + ct2),
            np.sqrt(30 / pi) * cp * (-1 + 2 * ct) * s,
            np.sqrt(5 / (2 * pi)) * (1 - 6 * ct + 6 * ct2),
            np.sqrt(30 / pi) * (-1 + 2 * ct) * s * sp,
            np.sqrt(30 / pi) * (-ct + ct2) * np.sin(2 * phi),
        ]
    if order not in (1, 2, 3):
        raise ValueError(f"HSH order must be 1, 2 or 3, got {order}")
    return np.stack(cols, axis=1)


def _select(k: int, keep: list[int]) -> np.ndarray:
    t = np.zeros((k, len(keep)))
    t[keep, range(len(keep))] = 1.0
    return t


def hsh_fallbacks(order: int) -> tuple[list[np.ndarray], tuple[str, ...]]:
    if order == 3:
        keep = ([0, 1, 2, 3], [0, 1, 3, 4, 8], [0, 1, 3], [0])
        labels = ("full", "order2", "azimuthal", "azimuthal2", "constant", "no_data")
        return [_select(9, k) for k in keep], labels
    if order == 2:
        return [_select(4, [0, 1, 3]), _select(4, [0])], ("full", "azimuthal", "constant", "no_data")
    return [], ("full", "no_data")


@dataclass(frozen=True, eq=False)
class HshModel:
    """coef: (H, W, order^2, C); level: (H, W) uint8 fallback level; space: "linear" or "encoded"."""

    coef: np.ndarray
    level: np.ndarray
    order: int
    params: dict[str, Any] = field(default_factory=dict)
    diagnostics: dict[str, Any] = field(default_factory=dict)
    space: str = "linear"

    @property
    def kind(self) -> str:
        return f"hsh{self.order}"

    def render(self, light_dirs: np.ndarray, intensities: np.ndarray | None = None, *,
               combine: bool = False) -> np.ndarray:
        return apply_intensities(to_linear(self.render_values(light_dirs), self.space), intensities, combine)

    def render_values(self, light_dirs: np.ndarray) -> np.ndarray:
        """(M, 3) lights -> the HSH's values (M, H, W, C) float32 in the fit ``space`` (as a PTM's)."""
        margin = float(self.params.get("theta_margin", THETA_MARGIN))
        b = hsh_basis(check_light_dirs(light_dirs), self.order, margin).astype(np.float32)
        return render_basis(b, self._coef_t, self.coef.shape)

    @functools.cached_property
    def _coef_t(self) -> np.ndarray:  # the coefficients in render order, made on the first render
        return coef_t(self.coef)

    def arrays(self) -> dict[str, np.ndarray]:
        return {"coef": self.coef, "level": self.level}

    def meta(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "params": {"order": self.order, "levels": list(hsh_fallbacks(self.order)[1]), **self.params,
                       "space": self.space},
            "diagnostics": dict(self.diagnostics),
            "components": ["image"],
            "n_coefficients": int(self.coef.shape[2] * self.coef.shape[3]),
            "shared_arrays": [],
        }


def fit_hsh(inp: FitInput, *, order: int = 3, rcond: float = DEFAULT_RCOND, ridge: float = 0.0,
            theta_margin: float = THETA_MARGIN, max_variance: float | None = DEFAULT_MAX_VARIANCE,
            space: str | None = None, saturated: str | None = None) -> HshModel:
    """HSH of the given order fitted to ``inp.total()`` per pixel and channel.

    space : "encoded", "linear" or None (default: "encoded" for sRGB inputs; see :mod:`cbm.fitspace`).
    saturated : "fit", "mask" or None (default: fit them in the encoded space, mask them in linear).
    """
    sp = resolve_space(space, inp.encoding)
    sat = resolve_saturated(saturated, sp)
    inp, img = fitted_values(inp, sp, sat)
    n, h, w, c = img.shape
    valid = inp.valid_or_none()
    fallbacks, _ = hsh_fallbacks(order)
    coef, level = solve_basis(hsh_basis(inp.light_dirs, order, theta_margin), img.reshape(n, h * w, c),
                              None if valid is None else valid.reshape(n, h * w), fallbacks, rcond, ridge,
                              max_variance)
    return hsh_model(coef.reshape(h, w, order * order, c), level.reshape(h, w), order, rcond=rcond, ridge=ridge,
                     theta_margin=theta_margin, max_variance=max_variance, saturated=sat, space=sp)


def hsh_model(coef: np.ndarray, level: np.ndarray, order: int, *, rcond: float, ridge: float, theta_margin: float,
              max_variance: float | None, saturated: str, space: str) -> HshModel:
    """The HSH of solved coefficients (H, W, order^2, C) and levels (H, W), as :func:`fit_hsh` records it (a
    streamed fit, :mod:`cbm.stream`, solves them without a stack)."""
    return HshModel(coef, level, order,
                    {"rcond": rcond, "ridge": ridge, "theta_margin": theta_margin, "max_variance": max_variance,
                     "saturated": saturated},
                    {"fallback_pixels": level_counts(level, hsh_fallbacks(order)[1])}, space)


def _load(meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> HshModel:
    p = dict(meta.get("params", {}))
    order = int(p.pop("order"))
    p.pop("levels", None)
    space = str(p.pop("space", "linear"))  # files before the option: linear
    return HshModel(arrays["coef"], arrays["level"], order, p, meta.get("diagnostics", {}), space)


def _fit2(inp: FitInput, **opts: Any) -> HshModel:
    return fit_hsh(inp, order=2, **opts)


def _fit3(inp: FitInput, **opts: Any) -> HshModel:
    return fit_hsh(inp, order=3, **opts)


register("hsh2", _fit2, _load, description="hemispherical harmonics order 2 (4 terms per channel)")
register("hsh3", _fit3, _load, description="hemispherical harmonics order 3 (9 terms per channel)")
