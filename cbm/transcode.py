"""Re-expressing any fitted model in another light basis (PTM, HSH) for interchange formats.

A model that is not already a PTM (or HSH), or one that must be stored in another encoding than the one it
renders in (linear vs sRGB-encoded values, which RTIViewer and Relight display as they are), is projected by
least squares onto the target basis from its own renders at a dense set of lights. All pixels share the
design, so one pseudo-inverse serves every pixel; the lights are rendered in small chunks and the right-hand
side accumulated, so memory stays at a few images whatever the number of lights.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from cbm.models import FittedModel


def hemisphere_lights(n: int = 200, min_elevation_deg: float = 10.0) -> np.ndarray:
    """(n, 3) roughly uniform light directions on the hemisphere above `min_elevation_deg` (Fibonacci)."""
    if n < 1:
        raise ValueError("n must be >= 1")
    zmin = np.sin(np.deg2rad(min_elevation_deg))
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1.0 - i / n * (1.0 - zmin)  # uniform in z = uniform in solid angle
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def project(model: FittedModel, basis: Callable[[np.ndarray], np.ndarray], light_dirs: np.ndarray,
            encode: Callable[[np.ndarray], np.ndarray] | None = None, chunk: int = 8) -> np.ndarray:
    """Least-squares coefficients (H, W, K, C) of `model`'s renders in `basis`.

    Parameters
    ----------
    model : any fitted model (renders (M, H, W, C) linear images).
    basis : (M, 3) light directions -> (M, K) design.
    light_dirs : (M, 3) lights to sample; M >= K and well spread, or the fit is singular.
    encode : optional map applied to the renders before fitting (e.g. linear -> sRGB).
    chunk : lights rendered at a time.
    """
    l = np.asarray(light_dirs, np.float64)
    b = basis(l)
    if b.shape[0] < b.shape[1]:
        raise ValueError(f"{b.shape[0]} lights cannot determine {b.shape[1]} basis terms")
    pinv = np.linalg.pinv(b).astype(np.float32)  # (K, M)
    acc: np.ndarray | None = None
    for s in range(0, len(l), chunk):
        img = np.asarray(model.render(l[s:s + chunk]), np.float32)
        if encode is not None:
            img = np.asarray(encode(img), np.float32)
        part = np.einsum("km,mhwc->hwkc", pinv[:, s:s + chunk], img, optimize=True)
        acc = part if acc is None else acc + part
    assert acc is not None
    return acc


def refit_lights(fit_lights: np.ndarray | None, n: int = 200) -> np.ndarray:
    """Lights to project a model at for export: the hemisphere down to the lowest fitted elevation
    (clamped to 5..45 degrees; 10 when the fit lights are unknown), where the model was constrained by data."""
    el = 10.0
    if fit_lights is not None and len(fit_lights):
        z = np.clip(np.asarray(fit_lights, np.float64).reshape(-1, 3)[:, 2], -1.0, 1.0)
        el = float(np.clip(np.degrees(np.arcsin(z.min())), 5.0, 45.0))
    return hemisphere_lights(n, el)
