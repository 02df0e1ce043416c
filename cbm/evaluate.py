"""Held-out evaluation: render the lights a model was not fitted on and compare with the captured truth.

Metrics (all in the units of the images compared, full scale 1.0; multiply by 255 for the paper's 8-bit
numbers):

- ``rmse`` / ``psnr``: over all pixels, channels and lights.
- absolute-error distribution, the paper's Fig. 9 boxplot: ``p25, p50, p75, p99, mean, max`` and
  ``outliers`` (count of values beyond the upper Tukey whisker ``p75 + 1.5 (p75 - p25)``, as a boxplot draws
  them) with ``outlier_fraction``.
- ``ssim``: mean structural similarity (Gaussian window sigma 1.5, K1 0.01, K2 0.03, data range 1), per
  channel and image.
- ``shadow_rmse``: RMSE inside cast shadows, given the true shadow mask (True = in shadow); NaN-free: None
  when no pixel is in shadow.
- ``sharpness``: gradient energy of the render over that of the truth (luminance, forward differences);
  1 = as sharp as the truth, < 1 = smoothed (PTM's signature), > 1 = spurious edges/noise.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.ndimage import gaussian_filter

from cbm.colour import luminance_or_mean

OUTLIER_WHISKER = 1.5


def _stack(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float32)
    if a.ndim == 2:
        a = a[None, :, :, None]
    elif a.ndim == 3:
        a = a[None]
    if a.ndim != 4:
        raise ValueError(f"expected (H, W), (H, W, C) or (M, H, W, C), got {a.shape}")
    return np.where(np.isfinite(a), a, 0.0).astype(np.float32, copy=False)


def _pair(pred: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p, t = _stack(pred), _stack(truth)
    if p.shape != t.shape:
        raise ValueError(f"render {p.shape} and truth {t.shape} differ in shape")
    return p, t


def rmse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float | None:
    """Root mean square error; ``mask`` (M, H, W) or (H, W) selects pixels (None if it selects none)."""
    p, t = _pair(pred, truth)
    d2 = (p - t) ** 2
    if mask is None:
        return float(np.sqrt(d2.mean()))
    m = np.asarray(mask, bool)
    m = np.broadcast_to(m[None] if m.ndim == 2 else m, p.shape[:3])
    if not m.any():
        return None
    return float(np.sqrt(d2[m].mean()))


def psnr(rmse_value: float, peak: float = 1.0) -> float:
    """PSNR in dB for an RMSE (capped at 100 dB for an exact match)."""
    return float(100.0 if rmse_value <= peak * 1e-5 else 20 * np.log10(peak / rmse_value))


def abs_error_stats(pred: np.ndarray, truth: np.ndarray) -> dict[str, float | int]:
    """Distribution of |pred - truth| over all values (the paper's Fig. 9 boxplot)."""
    p, t = _pair(pred, truth)
    e = np.abs(p - t).ravel()
    p25, p50, p75, p99 = (float(x) for x in np.percentile(e, [25, 50, 75, 99]))
    upper = p75 + OUTLIER_WHISKER * (p75 - p25)
    n_out = int((e > upper).sum())
    return {"p25": p25, "p50": p50, "p75": p75, "p99": p99, "mean": float(e.mean()), "max": float(e.max()),
            "whisker": upper, "outliers": n_out, "outlier_fraction": n_out / max(1, e.size)}


def ssim(pred: np.ndarray, truth: np.ndarray, sigma: float = 1.5, data_range: float = 1.0) -> float:
    """Mean SSIM (Wang et al. 2004) with a Gaussian window, over images and channels."""
    p, t = _pair(pred, truth)
    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    s = (0, sigma, sigma, 0)
    mp, mt = gaussian_filter(p, s), gaussian_filter(t, s)
    vp = gaussian_filter(p * p, s) - mp * mp
    vt = gaussian_filter(t * t, s) - mt * mt
    cov = gaussian_filter(p * t, s) - mp * mt
    num = (2 * mp * mt + c1) * (2 * cov + c2)
    den = (mp * mp + mt * mt + c1) * (vp + vt + c2)
    return float(np.mean(num / den))


def gradient_energy(img: np.ndarray) -> float:
    """Sum of squared forward differences of the luminance, over rows and columns."""
    y = luminance_or_mean(_stack(img))
    return float((np.diff(y, axis=1) ** 2).sum() + (np.diff(y, axis=2) ** 2).sum())


def sharpness_ratio(pred: np.ndarray, truth: np.ndarray) -> float | None:
    """Gradient energy of the render over that of the truth (None when the truth is flat)."""
    p, t = _pair(pred, truth)
    et = gradient_energy(t)
    return None if et <= 1e-20 else gradient_energy(p) / et


def compare(pred: np.ndarray, truth: np.ndarray, shadow: np.ndarray | None = None) -> dict[str, Any]:
    """All metrics for renders vs truth (M, H, W, C); ``shadow`` (M, H, W) True = in cast shadow."""
    p, t = _pair(pred, truth)
    r = rmse(p, t)
    assert r is not None
    out: dict[str, Any] = {"rmse": r, "psnr": psnr(r), "ssim": ssim(p, t), "sharpness": sharpness_ratio(p, t)}
    out.update(abs_error_stats(p, t))
    out["rmse_per_light"] = [float(np.sqrt(((p[i] - t[i]) ** 2).mean())) for i in range(p.shape[0])]
    if shadow is not None:
        s = np.asarray(shadow, bool)
        out["shadow_rmse"] = rmse(p, t, s)
        out["shadow_fraction"] = float(s.mean())
    return out


def evaluate(render: Callable[[np.ndarray], np.ndarray], light_dirs: np.ndarray, truth: np.ndarray,
             shadow: np.ndarray | None = None) -> dict[str, Any]:
    """Render the held-out ``light_dirs`` with ``render`` ((M, 3) -> (M, H, W, C)) and compare with truth."""
    return compare(render(np.asarray(light_dirs, np.float64)), truth, shadow)
