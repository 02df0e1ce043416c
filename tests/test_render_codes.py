"""The 8-bit codes of an encoded-space render (cbm.render._stored_codes) are stored_file_array's, bitwise."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import render


@pytest.mark.parametrize("fmt", ["png", "jpg"])
def test_stored_codes_are_stored_file_arrays_codes(fmt: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(render, "CODES_BAND", 96)  # several OpenCV calls, a shorter last one
    k = np.arange(256, dtype=np.float32) / np.float32(255)
    half = (np.arange(255, dtype=np.float32) + np.float32(0.5)) / np.float32(255)  # ties after the product
    edges = np.array([0.0, -0.0, -1e-8, -3.0, 1.0, 1.5, 1e30, np.nan, np.inf, -np.inf], np.float32)
    rnd = np.random.default_rng(2).uniform(-0.1, 1.1, 4000).astype(np.float32)
    vals = np.concatenate([k, np.nextafter(k, np.float32(2)), np.nextafter(k, np.float32(-1)), half,
                           np.nextafter(half, np.float32(2)), np.nextafter(half, np.float32(-1)), edges, rnd])
    vals = np.resize(vals, 37 * 11 * 3).reshape(37, 11, 3)
    finite = np.where(np.isfinite(vals), vals, 0.5).astype(np.float32)
    for x in (finite, vals):  # OpenCV's path, and the fallback a non-finite value takes
        want = render.stored_file_array(x, fmt)
        got = render._stored_codes(x.copy(), fmt)
        assert got.dtype == want.dtype == np.uint8
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(("fmt", "encoding"), [("tif", "linear"), ("png", "linear"), ("png", "srgb"),
                                               ("jpg", "srgb"), ("exr", "linear")])
def test_file_arrays_are_the_rounded_codes_of_the_clipped_values(fmt: str, encoding: str) -> None:
    """to_file_array: NaN and infinities 0, the sRGB curve for sRGB inputs, then round(x * 255 or 65535) of
    the values clipped to 0..1 (half to even), computed here in float64 from the formula; the input untouched."""
    scale = 65535 if fmt in ("tif", "png") and encoding == "linear" else 255
    k = np.arange(scale + 1, dtype=np.float64) / scale
    half = (np.arange(scale, dtype=np.float64) + 0.5) / scale
    edges = np.array([0.0, -0.0, -1e-8, -3.0, 1.0, 1.5, 1e30, np.nan, np.inf, -np.inf])
    vals = np.concatenate([k, half, np.nextafter(half, 2), edges,
                           np.random.default_rng(4).uniform(-0.1, 1.1, 3000)]).astype(np.float32)
    vals = np.resize(vals, 3 * ((vals.size + 2) // 3)).reshape(1, -1, 3)
    keep = vals.copy()
    got = render.to_file_array(vals, fmt, encoding)
    assert np.array_equal(vals, keep, equal_nan=True)
    x = np.where(np.isfinite(vals), vals, 0.0).astype(np.float32)
    if fmt == "exr":
        assert got.dtype == np.float32 and np.array_equal(got, x)
        return
    if encoding == "srgb":  # the curve in float32, as the renderer's files have always been written
        c = np.clip(x, 0.0, 1.0)
        x = np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055).astype(np.float32)
    # the product in float32 (the codes files hold), its rounding half to even, exactly
    want = np.rint(np.clip(x, 0.0, 1.0) * np.float32(scale)).astype(np.int64)
    assert got.dtype == (np.uint16 if scale == 65535 else np.uint8)
    np.testing.assert_array_equal(got.astype(np.int64), want)
    assert got.ravel()[vals.ravel() == np.inf].max(initial=0) == 0  # +inf is 0, not white
