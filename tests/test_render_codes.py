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
