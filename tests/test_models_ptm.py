"""PTM RGB/LRGB against analytic biquadratic data, tiling, masks and degenerate light sets."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import models
from cbm.data import make_fit_input
from cbm.fit import fit
from cbm.models.ptm import ptm_basis


def hemisphere(n: int, seed: int = 0, el_range: tuple[float, float] = (0.25, 1.45)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, n)
    el = rng.uniform(*el_range, n)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=1)


def ring(n: int, el: float) -> np.ndarray:
    az = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.full(n, np.sin(el))], axis=1)


def biquadratic_stack(l: np.ndarray, h: int = 12, w: int = 10, c: int = 3, seed: int = 1):
    coef = np.random.default_rng(seed).normal(size=(h, w, 6, c)).astype(np.float32)
    return coef, np.einsum("nk,hwkc->nhwc", ptm_basis(l), coef).astype(np.float32)


def test_registered():
    assert {"ptm", "ptm-lrgb"} <= set(models.names())


def test_ptm_recovers_exact_biquadratic():
    l = hemisphere(30)
    coef, imgs = biquadratic_stack(l)
    m = fit(make_fit_input(l, imgs), "ptm")
    np.testing.assert_allclose(m.arrays()["coef"], coef, atol=1e-4)
    lt = hemisphere(5, seed=9)
    truth = np.einsum("nk,hwkc->nhwc", ptm_basis(lt), coef)
    np.testing.assert_allclose(m.render(lt), truth, atol=1e-4)
    assert m.meta()["diagnostics"]["fallback_pixels"] == {"full": 120}
    assert m.meta()["n_coefficients"] == 18


def test_tiles_and_one_pixel_match_whole_image():
    l = hemisphere(25, seed=3)
    rng = np.random.default_rng(4)
    imgs = rng.random((25, 12, 10, 3)).astype(np.float32)
    valid = rng.random((25, 12, 10)) > 0.2
    whole = fit(make_fit_input(l, imgs, valid=valid), "ptm")
    tiled = fit(make_fit_input(l, imgs, valid=valid), "ptm", tile_pixels=25)  # bands of 2 rows
    np.testing.assert_allclose(tiled.arrays()["coef"], whole.arrays()["coef"], atol=1e-5)
    assert tiled.meta()["diagnostics"] == whole.meta()["diagnostics"]
    one = fit(make_fit_input(l, imgs[:, 5:6, 7:8], valid=valid[:, 5:6, 7:8]), "ptm")
    np.testing.assert_allclose(one.arrays()["coef"][0, 0], whole.arrays()["coef"][5, 7], atol=1e-5)


def test_masked_samples_are_ignored():
    l = hemisphere(30, seed=5)
    coef, imgs = biquadratic_stack(l)
    valid = np.random.default_rng(6).random(imgs.shape[:3]) > 0.3
    corrupt = np.where(valid[..., None], imgs, 50.0).astype(np.float32)
    # the extrapolation guard off: exact data is recovered from whatever samples are left
    m = fit(make_fit_input(l, corrupt, valid=valid), "ptm", max_variance=None)
    np.testing.assert_allclose(m.arrays()["coef"], coef, atol=1e-3)
    guarded = fit(make_fit_input(l, corrupt, valid=valid), "ptm")
    full = guarded.arrays()["level"] == 0
    assert full.mean() > 0.3  # many pixels keep the full basis ...
    np.testing.assert_allclose(guarded.arrays()["coef"][full], coef[full], atol=1e-3)  # ... exactly
    assert np.abs(guarded.render(l)).max() < 50.0  # the corrupt values never leak in


def test_extrapolation_guard_falls_back_when_only_high_lights_are_valid():
    l = hemisphere(30, seed=5)
    rng = np.random.default_rng(7)
    imgs = rng.normal(0.5, 0.05, (30, 4, 4, 1)).astype(np.float32)  # noise around a constant
    valid = np.broadcast_to((l[:, 2] > np.sin(np.deg2rad(60)))[:, None, None], (30, 4, 4)).copy()
    assert 6 <= valid[:, 0, 0].sum() <= 15
    wild = fit(make_fit_input(l, imgs, valid=valid), "ptm", max_variance=None)
    safe = fit(make_fit_input(l, imgs, valid=valid), "ptm")
    low = hemisphere(20, seed=8, el_range=(0.2, 0.4))  # far from every valid light
    assert "full" not in safe.meta()["diagnostics"]["fallback_pixels"]
    err_safe = np.abs(safe.render(low) - 0.5).max()
    assert err_safe < 0.1 < np.abs(wild.render(low) - 0.5).max()


def test_ring_of_lights_falls_back_to_azimuthal_terms():
    l = ring(24, 0.6)
    coef, imgs = biquadratic_stack(l)
    m = fit(make_fit_input(l, imgs), "ptm")
    assert m.meta()["diagnostics"]["fallback_pixels"] == {"azimuthal": 120}
    np.testing.assert_allclose(m.render(l), imgs, atol=1e-4)  # still exact on the ring
    other = m.render(hemisphere(7, seed=2))
    assert np.isfinite(other).all() and np.abs(other).max() < 10 * np.abs(imgs).max()


@pytest.mark.parametrize("kind", ["ptm", "ptm-lrgb"])
def test_degenerate_inputs_never_nan(kind):
    l = hemisphere(4, seed=7)  # fewer lights than coefficients
    imgs = np.random.default_rng(8).random((4, 6, 5, 3)).astype(np.float32)
    imgs[:, 0, 0] = np.nan  # non-finite samples become invalid
    valid = np.ones((4, 6, 5), bool)
    valid[:, 1, 1] = False  # a pixel with no valid sample
    m = fit(make_fit_input(l, imgs, valid=valid), kind)
    out = m.render(hemisphere(6, seed=1))
    assert np.isfinite(out).all()
    fb = m.meta()["diagnostics"]["fallback_pixels"]
    assert "full" not in fb and fb["no_data"] == 2


def test_lrgb_recovers_luminance_times_colour():
    l = hemisphere(30, seed=11)
    lum_coef = np.random.default_rng(2).normal(size=(8, 9, 6, 1)).astype(np.float32)
    lum = np.einsum("nk,hwkc->nhwc", ptm_basis(l), lum_coef)
    rgb = np.random.default_rng(3).uniform(0.2, 1.0, (8, 9, 3)).astype(np.float32)
    imgs = (lum * rgb[None]).astype(np.float32)
    m = fit(make_fit_input(l, imgs), "ptm-lrgb")
    lt = hemisphere(4, seed=12)
    truth = np.einsum("nk,hwkc->nhwc", ptm_basis(lt), lum_coef) * rgb[None]
    np.testing.assert_allclose(m.render(lt), truth, atol=1e-3)
    assert m.meta()["n_coefficients"] == 9


def test_multi_light_render_is_weighted_sum():
    l = hemisphere(30, seed=13)
    _, imgs = biquadratic_stack(l)
    m = fit(make_fit_input(l, imgs), "ptm")
    lt = hemisphere(3, seed=14)
    k = np.array([0.5, 1.0, 2.0])
    single = m.render(lt)
    combined = m.render(lt, k, combine=True)
    assert combined.shape == (1, 12, 10, 3)
    np.testing.assert_allclose(combined[0], np.tensordot(k, single, axes=1), atol=1e-4)
