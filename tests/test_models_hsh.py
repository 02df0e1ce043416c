"""HSH order 2/3: functions in the span are reproduced exactly; fallbacks on degenerate light sets."""

from __future__ import annotations

import numpy as np
import pytest
from test_models_ptm import hemisphere, ring

from cbm.data import make_fit_input
from cbm.fit import fit
from cbm.models.hsh import hsh_basis


@pytest.mark.parametrize("order", [2, 3])
def test_hsh_reproduces_function_in_span(order):
    l = hemisphere(30, seed=21)
    coef = np.random.default_rng(order).normal(size=(7, 9, order * order, 3)).astype(np.float32)
    imgs = np.einsum("nk,hwkc->nhwc", hsh_basis(l, order), coef).astype(np.float32)
    m = fit(make_fit_input(l, imgs), f"hsh{order}")
    np.testing.assert_allclose(m.arrays()["coef"], coef, atol=1e-4)
    lt = hemisphere(6, seed=22)
    np.testing.assert_allclose(m.render(lt), np.einsum("nk,hwkc->nhwc", hsh_basis(lt, order), coef), atol=1e-4)
    assert m.meta()["n_coefficients"] == order * order * 3


def test_basis_matches_viewer_normalization_at_zenith():
    b = hsh_basis(np.array([[0.0, 0.0, 1.0]]), 3, theta_margin=0.0)[0]
    # at the zenith cos(theta) = 1: only the m = 0 terms survive
    np.testing.assert_allclose(b[[1, 3, 4, 5, 7, 8]], 0.0, atol=1e-12)
    np.testing.assert_allclose(b[0], 1 / np.sqrt(2 * np.pi))
    np.testing.assert_allclose(b[2], np.sqrt(3 / (2 * np.pi)))
    np.testing.assert_allclose(b[6], np.sqrt(5 / (2 * np.pi)))


def test_hsh3_lambertian_pixel_is_close():
    # a cosine lobe is not in the span, but order 3 is close on the hemisphere above 15 degrees
    l = hemisphere(40, seed=23)
    lam = np.maximum(l[:, 2], 0)[:, None, None, None] * np.ones((1, 2, 2, 1))
    m = fit(make_fit_input(l, lam.astype(np.float32)), "hsh3")
    lt = hemisphere(8, seed=24)
    assert np.abs(m.render(lt) - lt[:, 2, None, None, None]).max() < 0.02


def test_ring_falls_back_and_stays_finite():
    l = ring(16, 0.4)
    imgs = np.random.default_rng(0).random((16, 5, 4, 3)).astype(np.float32)
    for kind, label in (("hsh3", "azimuthal"), ("hsh2", "azimuthal")):
        m = fit(make_fit_input(l, imgs), kind)
        assert m.meta()["diagnostics"]["fallback_pixels"] == {label: 20}
        assert np.isfinite(m.render(hemisphere(5))).all()


def test_few_lights_fall_back_to_order2():
    l = hemisphere(6, seed=25)  # < 9 terms, >= 4
    imgs = np.random.default_rng(1).random((6, 3, 3, 1)).astype(np.float32)
    m = fit(make_fit_input(l, imgs), "hsh3")
    assert m.meta()["diagnostics"]["fallback_pixels"] == {"order2": 9}
