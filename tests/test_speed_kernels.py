"""The fast kernels give the formulas' values: sRGB encode/decode bitwise, basis renders as the einsum."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.data import make_fit_input
from cbm.fitspace import decode, encode, fit_input, fit_values, fitted_values
from cbm.lights import directions, hemisphere
from cbm.models.basis_render import coef_t, render_basis
from cbm.models.hsh import fit_hsh, hsh_basis
from cbm.models.ptm import fit_ptm, ptm_basis


def _encode_formula(linear: np.ndarray) -> np.ndarray:
    x = np.maximum(np.asarray(linear, np.float32), 0.0)
    return np.where(x <= 0.0031308, x * 12.92, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)


def _decode_formula(encoded: np.ndarray) -> np.ndarray:
    x = np.maximum(np.nan_to_num(np.asarray(encoded, np.float32), nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    return np.where(x <= 0.04045, x / 12.92, np.power((x + 0.055) / 1.055, 2.4)).astype(np.float32)


def _samples() -> np.ndarray:
    x = np.random.default_rng(5).uniform(-0.2, 1.5, 20000).astype(np.float32)
    edges = np.float32([0.0031308, 0.04045, 0.0, -0.0, 1.0, np.nan, np.inf, -np.inf])
    ramp = np.linspace(0.0, 0.05, 5001, dtype=np.float32)
    return np.concatenate([x, edges, ramp, np.nextafter(edges[:2], np.float32(1))])


def test_encode_decode_bitwise_the_formulas_and_inputs_untouched() -> None:
    x = _samples()
    keep = x.copy()
    np.testing.assert_array_equal(encode(x), _encode_formula(x))
    np.testing.assert_array_equal(decode(x), _decode_formula(x))
    np.testing.assert_array_equal(x, keep)
    x64 = x.astype(np.float64)
    np.testing.assert_array_equal(decode(x64), _decode_formula(x64))
    assert encode(x).dtype == decode(x64).dtype == np.float32


def test_render_basis_is_the_einsum() -> None:
    rng = np.random.default_rng(2)
    coef = rng.normal(size=(5, 7, 9, 3)).astype(np.float32)
    b = rng.normal(size=(4, 9)).astype(np.float32)
    want = np.einsum("mk,hwkc->mhwc", b, coef)
    np.testing.assert_allclose(render_basis(b, coef_t(coef), coef.shape), want, rtol=1e-5, atol=1e-5)


def test_models_render_as_their_basis_and_encoded_fit_values_shared() -> None:
    l = directions(hemisphere(20))
    rng = np.random.default_rng(4)
    img = rng.uniform(0.0, 1.0, (20, 6, 5, 3)).astype(np.float32)
    valid = rng.random((20, 6, 5)) > 0.1
    inp = make_fit_input(l, img, None, valid, "srgb")
    want_inp, want_vals = fit_input(inp, "encoded", "fit"), fit_values(inp.total(), "encoded")
    got_inp, got_vals = fitted_values(inp, "encoded", "fit")
    np.testing.assert_array_equal(got_vals, want_vals)
    assert got_inp.valid is not None and want_inp.valid is not None
    np.testing.assert_array_equal(got_inp.valid, want_inp.valid)
    held = directions([(30.0, 40.0), (200.0, 65.0)])
    for m, b in ((fit_ptm(inp), ptm_basis(held)), (fit_hsh(inp, order=3), hsh_basis(held, 3))):
        raw = np.einsum("mk,hwkc->mhwc", b.astype(np.float32), m.coef)
        np.testing.assert_allclose(m.render(held), _decode_formula(raw), rtol=1e-5, atol=1e-6)


def test_render_many_for_file_is_each_light_alone() -> None:
    from cbm.fit import fit_model
    from cbm.render import render_for_file, render_many_for_file

    l = directions(hemisphere(12))
    img = np.random.default_rng(6).uniform(0.0, 1.0, (12, 4, 5, 3)).astype(np.float32)
    model = fit_model(make_fit_input(l, img, None, None, "srgb"), "ptm")
    held = directions([(a, 50.0) for a in range(0, 360, 50)])
    many = list(render_many_for_file(model, held, "png", chunk_values=3 * 4 * 5 * 3))  # chunks of 3 lights
    assert len(many) == len(held)
    for i, got in enumerate(many):
        np.testing.assert_array_equal(got, render_for_file(model, held[i:i + 1], "png")[0])


def test_decode_fast_is_decode_within_its_tolerance_and_never_nan() -> None:
    from cbm.fitspace import decode_fast

    x = _samples()
    for a in (x, np.tile(x, 3).reshape(-1, 3), x[:24000].reshape(40, 200, 3)):
        want = _decode_formula(a)
        got = decode_fast(a.copy())
        assert got.dtype == np.float32 and not np.isnan(got).any()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-8)
    zero = decode_fast(np.zeros((4, 3), np.float32))
    assert (zero == 0).all()  # black stays black exactly
    strided = x[:24000].reshape(-1, 4)[:, ::2]  # not contiguous, float64: decode itself, bitwise
    np.testing.assert_array_equal(decode_fast(strided), decode(strided))
    np.testing.assert_array_equal(decode_fast(x.astype(np.float64)), decode(x.astype(np.float64)))


@pytest.mark.parametrize("kind", ["ptm", "ptm-lrgb", "hsh3", "rbf"])
def test_files_from_stored_values_are_the_linear_paths_codes(kind: str) -> None:
    from cbm.fit import fit_model
    from cbm.render import render_for_file, to_file_array

    l = directions(hemisphere(14))
    img = np.random.default_rng(8).uniform(0.0, 1.2, (14, 30, 20, 3)).astype(np.float32)
    model = fit_model(make_fit_input(l, img, None, None, "srgb"), kind)
    held = directions([(a, e) for a in range(0, 360, 45) for e in (20.0, 70.0)])
    lin = model.render(held, encoded=False)
    for fmt in ("png", "jpg", "tif", "exr"):
        got = render_for_file(model, held, fmt)
        want = [to_file_array(x, fmt, "srgb") for x in lin]
        for g, w in zip(got, want, strict=True):
            assert g.dtype == w.dtype
            if fmt == "exr":  # linear: no shortcut
                np.testing.assert_array_equal(g, w)
            else:  # the same codes but where x * 255 (65535) rounds at a hair from a half
                assert np.abs(g.astype(np.int64) - w).max() <= 1
                assert np.mean(g != w) < (1e-3 if g.dtype == np.uint8 else 2e-2)
    k = np.full(len(held), 0.5, np.float32)  # intensities: the linear path, unchanged
    np.testing.assert_array_equal(render_for_file(model, held, "png", k)[0],
                                  to_file_array(model.render(held, k, encoded=False)[0], "png", "srgb"))


def test_height_shadow_mask_in_float32_is_the_float64_formula() -> None:
    from cbm.shadows import HeightShadow, azimuth_elevation, tan_horizon

    rng = np.random.default_rng(9)
    y, x = np.mgrid[0:24, 0:20] / 6.0
    height = (3 * np.sin(x) * np.cos(y) + rng.normal(0, 0.1, x.shape)).astype(np.float32)
    sh = HeightShadow(height=height, offset=rng.normal(0, 0.05, x.shape).astype(np.float32), scale=0.9,
                      softness=0.03)
    l = directions([(a, e) for a in (10.0, 100.0, 250.0) for e in (15.0, 40.0, 75.0)])
    az, el = azimuth_elevation(l)
    hz = np.stack([np.arctan(0.9 * tan_horizon(height, a).astype(np.float64)) for a in az]) + sh.offset
    want = 1.0 / (1.0 + np.exp(-(el[:, None, None] - hz) / 0.03))
    got = sh.mask(l)
    assert got.dtype == np.float32 and got.shape == (9, 24, 20)
    np.testing.assert_allclose(got, want, atol=2e-5)
    np.testing.assert_allclose(sh.horizon(l), hz, atol=1e-6)


def _fields() -> list[np.ndarray]:
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:53, 0:71].astype(np.float32)
    bumps = 9.0 * np.exp(-((yy - 20) ** 2 + (xx - 40) ** 2) / 30.0) + 4.0 * (np.sin(xx / 5.0) > 0.6)
    noise = rng.normal(0.0, 3.0, (40, 47)).astype(np.float32).cumsum(axis=1)  # tall ridges: long marches
    # signed zeros: ties between +0 and -0 samples. Their max's sign is not defined (numpy's own SIMD and scalar
    # loops return different operands on a tie), so the comparisons below are of values, where -0 == +0
    zeros = np.where(rng.random((6, 10)) < 0.5, np.float32(-0.0), np.float32(0.0)).astype(np.float32)
    return [bumps.astype(np.float32), noise, np.zeros((5, 9), np.float32), zeros]


@pytest.mark.parametrize("azimuth", [0.0, 0.37, np.pi / 2, 2.2, -np.pi, -0.9, -np.pi / 2])
def test_compiled_march_is_the_numpy_march_bitwise(azimuth: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """The numba horizon march (cbm._kernels) gives tan_horizon's numpy values bitwise: whole fields, bands of
    consecutive rows and scattered rows; and CBM_NUMBA=0 runs the numpy code (the fallback tested here)."""
    from cbm import _kernels, shadows

    monkeypatch.delenv("CBM_NUMBA", raising=False)
    monkeypatch.setattr(shadows, "KERNEL_MIN_PIXELS", 0)  # small fields load the kernel too
    if _kernels.kernels() is None:
        pytest.skip("numba not installed (the 'fast' extra): only the numpy march exists")
    seen: list[str] = []
    numpy_march = shadows._march_numpy
    monkeypatch.setattr(shadows, "_march_numpy", lambda *a: (seen.append("numpy"), numpy_march(*a))[1])
    for h in _fields():
        monkeypatch.setenv("CBM_NUMBA", "0")
        ref = shadows.tan_horizon(h, azimuth)
        ref_band = shadows.tan_horizon(h, azimuth, rows=slice(2, 4))
        ref_rows = shadows.tan_horizon(h, azimuth, rows=np.array([4, 0, 3]))
        assert seen == ["numpy"] * 3
        seen.clear()
        monkeypatch.setenv("CBM_NUMBA", "1")
        got = shadows.tan_horizon(h, azimuth)
        assert not seen  # the kernel ran
        assert got.dtype == np.float32 and np.array_equal(got, ref)
        assert np.array_equal(shadows.tan_horizon(h, azimuth, rows=slice(2, 4)), ref_band)
        assert np.array_equal(shadows.tan_horizon(h, azimuth, rows=np.array([4, 0, 3])), ref_rows)
    # the values are horizons, not a shared wrong answer: a wall east of a pixel is seen from it looking east
    wall = np.zeros((3, 12), np.float32)
    wall[:, 8] = 4.0
    t = shadows.tan_horizon(wall, 0.0)
    assert t[1, 4] == pytest.approx(1.0) and t[1, 0] == pytest.approx(0.5) and t[1, 10] == 0.0  # flat beyond the wall


def test_compiled_residual_layout_is_the_numpy_layout(monkeypatch: pytest.MonkeyPatch) -> None:
    """The residual's render layout (cbm_residual._BandResidual: per band, its pixels with a residual sorted
    by kernel width, their weights transposed to (N, pixels * C)) gathered by the numba kernel is the numpy
    gather's, bitwise, and the pixels find their own weights in it."""
    from cbm import _kernels
    from cbm.models import cbm_residual

    monkeypatch.delenv("CBM_NUMBA", raising=False)
    if _kernels.kernels() is None:
        pytest.skip("numba not installed (the 'fast' extra): only the numpy layout exists")
    rng = np.random.default_rng(5)
    h, w, n, c = 13, 17, 9, 3
    alpha = rng.normal(size=(h, w, n, c)).astype(np.float32)
    grid = [(0.3, 1e-3), (0.3, 1e-2), (0.6, 1e-3), (1.2, 1e-1)]
    choice = rng.integers(0, len(grid) + 1, (h, w)).astype(np.uint8)
    choice[:4] = 2  # a band where every pixel has a residual of one width
    monkeypatch.setattr(cbm_residual, "LAYOUT_KERNEL_VALUES", 0)
    got = cbm_residual._BandResidual(alpha, choice, grid, rows=4)
    monkeypatch.setenv("CBM_NUMBA", "0")
    want = cbm_residual._BandResidual(alpha, choice, grid, rows=4)
    assert len(got.bands) == len(want.bands) == 4
    for (gb, gs, gw), (wb, ws, ww) in zip(got.bands, want.bands, strict=True):
        assert gb.dtype == np.float32 and np.array_equal(gb.view(np.uint32), wb.view(np.uint32)) and gs == ws
        assert (gw is None and ww is None) or np.array_equal(gw, ww)
    # band 1 (rows 4..7): each pixel with a residual finds its weights at its place in the block
    block, _, where = got.bands[1]
    flat = alpha[4:8].reshape(-1, n, c)
    has = choice[4:8].ravel() > 0
    assert where is not None and has.any()
    cols = block.reshape(n, -1, c)
    for p in np.flatnonzero(has):
        assert np.array_equal(cols[:, where[p]], flat[p])


def test_compiled_light_pairs_are_the_numpy_passes(monkeypatch: pytest.MonkeyPatch) -> None:
    """The LOO quadratic forms' light pairs (cbm_residual.light_pairs: per pair k <= l, the products summed over
    the channels) compiled are the numpy passes' bitwise, and the LOO errors through either are the same."""
    from cbm import _kernels
    from cbm.lights import directions, hemisphere
    from cbm.models import cbm_residual

    monkeypatch.delenv("CBM_NUMBA", raising=False)
    fast = _kernels.kernels()
    if fast is None:
        pytest.skip("numba not installed (the 'fast' extra): only the numpy passes exist")
    rng = np.random.default_rng(8)
    rc = rng.normal(size=(3, 11, 300))
    got, want = np.empty((66, 300)), np.empty((66, 300))
    fast["light_pairs"](rc, got)
    cbm_residual.light_pairs(rc, want)
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64))
    k, l = np.triu_indices(11)
    np.testing.assert_allclose(want, (rc[:, k] * rc[:, l]).sum(0), rtol=1e-12)
    lights = directions(hemisphere(11))
    r = rng.normal(size=(11, 500, 3)).astype(np.float32)
    grid = cbm_residual.residual_grid(lights, (0.75, 2.0), (1e-3, 0.3))
    monkeypatch.setattr(cbm_residual, "PAIRS_KERNEL_VALUES", 0)
    compiled, _ = cbm_residual.loo_kernel_ridge(lights, r, grid)
    monkeypatch.setenv("CBM_NUMBA", "0")
    passes, _ = cbm_residual.loo_kernel_ridge(lights, r, grid)
    assert np.array_equal(compiled, passes)
