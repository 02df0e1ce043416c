"""Held-out metrics against values computed by hand."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.evaluate import abs_error_stats, compare, psnr, rmse, sharpness_ratio, ssim


def test_rmse_and_psnr():
    t = np.zeros((2, 4, 4, 3), np.float32)
    p = t + 0.1
    assert rmse(p, t) == pytest.approx(0.1)
    assert psnr(0.1) == pytest.approx(20.0)
    assert psnr(0.0) == 100.0


def test_rmse_inside_mask_only():
    t = np.zeros((1, 4, 4, 1), np.float32)
    p = t.copy()
    p[0, :2] = 0.5  # wrong only in the top half
    shadow = np.zeros((1, 4, 4), bool)
    shadow[0, :2] = True
    assert rmse(p, t, shadow) == pytest.approx(0.5)
    assert rmse(p, t, ~shadow) == pytest.approx(0.0)
    assert rmse(p, t, np.zeros((4, 4), bool)) is None


def test_abs_error_distribution_and_outliers():
    t = np.zeros((1, 10, 10, 1), np.float32)
    p = t.copy()
    p.ravel()[:] = np.linspace(0, 0.1, 100)
    p.ravel()[-3:] = 1.0  # three gross outliers
    s = abs_error_stats(p, t)
    assert s["p50"] == pytest.approx(np.percentile(np.abs(p), 50))
    assert s["outliers"] == 3
    assert s["max"] == pytest.approx(1.0)


def test_ssim_identity_and_degradation():
    rng = np.random.default_rng(0)
    t = rng.random((2, 32, 32, 3)).astype(np.float32)
    assert ssim(t, t) == pytest.approx(1.0, abs=1e-6)
    # uniform signal (variance 1/12) plus noise variance 0.04: SSIM ~ 2 var / (2 var + 0.04) = 0.81
    assert ssim(t + rng.normal(0, 0.2, t.shape).astype(np.float32), t) == pytest.approx(0.806, abs=0.02)
    # constant images: only the luminance term, (2 a b + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.5, 0.6, 0.01**2
    assert ssim(np.full((1, 16, 16, 1), a), np.full((1, 16, 16, 1), b)) == pytest.approx(
        (2 * a * b + c1) / (a * a + b * b + c1), rel=1e-5)


def test_sharpness_ratio_detects_smoothing():
    from scipy.ndimage import gaussian_filter

    rng = np.random.default_rng(1)
    t = rng.random((1, 32, 32, 1)).astype(np.float32)
    assert sharpness_ratio(t, t) == pytest.approx(1.0)
    assert sharpness_ratio(gaussian_filter(t, (0, 1.5, 1.5, 0)), t) < 0.3
    assert sharpness_ratio(t, np.ones_like(t)) is None  # flat truth


def test_compare_is_nan_free_on_bad_input():
    t = np.zeros((1, 8, 8, 3), np.float32)
    p = t.copy()
    p[0, 0, 0] = np.nan
    p[0, 1, 1] = np.inf
    out = compare(p, t, np.ones((1, 8, 8), bool))
    for k, v in out.items():
        if isinstance(v, float):
            assert np.isfinite(v), k
