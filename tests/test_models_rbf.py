"""RBF interpolation: exact at the samples, masked samples drop out exactly, LOO picks a usable width."""

from __future__ import annotations

import numpy as np
from test_models_ptm import hemisphere, ring

from cbm.data import make_fit_input
from cbm.fit import fit
from cbm.models.rbf import fit_rbf


def smooth(l: np.ndarray, h: int = 4, w: int = 5) -> np.ndarray:
    v = np.maximum(l[:, 2], 0) ** 2 + 0.3 * l[:, 0]
    return (v[:, None, None, None] * np.ones((1, h, w, 3))).astype(np.float32)


def test_interpolates_samples_and_generalizes():
    l = hemisphere(30, seed=31)
    m = fit(make_fit_input(l, smooth(l)), "rbf")
    np.testing.assert_allclose(m.render(l), smooth(l), atol=5e-3)
    lt = hemisphere(6, seed=32)
    assert np.abs(m.render(lt) - smooth(lt)).max() < 0.05
    assert m.meta()["params"]["eps"] > 0


def test_linear_trend_is_reproduced_exactly():
    l = hemisphere(20, seed=33)
    plane = (0.2 + 0.5 * l[:, 0] - 0.3 * l[:, 1])[:, None, None, None] * np.ones((1, 2, 3, 1))
    m = fit_rbf(make_fit_input(l, plane.astype(np.float32)), eps=0.5, lam=1e-6)
    lt = hemisphere(5, seed=34)
    truth = (0.2 + 0.5 * lt[:, 0] - 0.3 * lt[:, 1])[:, None, None, None]
    np.testing.assert_allclose(m.render(lt), np.broadcast_to(truth, (5, 2, 3, 1)), atol=1e-4)


def test_masked_sample_equals_dropping_it():
    l = hemisphere(25, seed=35)
    img = smooth(l) + np.random.default_rng(3).normal(0, 0.01, (25, 4, 5, 3)).astype(np.float32)
    valid = np.ones((25, 4, 5), bool)
    valid[3, 1, 2] = False
    a = fit_rbf(make_fit_input(l, img, valid=valid), eps=0.6, lam=1e-3)
    keep = np.arange(25) != 3
    b = fit_rbf(make_fit_input(l[keep], img[keep][:, 1:2, 2:3]), eps=0.6, lam=1e-3)
    lt = hemisphere(4, seed=36)
    np.testing.assert_allclose(a.render(lt)[:, 1:2, 2:3], b.render(lt), atol=1e-5)
    other = fit_rbf(make_fit_input(l, img), eps=0.6, lam=1e-3)  # unmasked pixels: shared system
    np.testing.assert_allclose(a.render(lt)[:, 0], other.render(lt)[:, 0], atol=1e-5)


def test_degenerate_never_nan():
    l = ring(8, 0.5)
    img = np.random.default_rng(4).random((8, 3, 3, 3)).astype(np.float32)
    valid = np.ones((8, 3, 3), bool)
    valid[:, 0, 0] = False
    valid[2:, 1, 1] = False  # two samples only: no trend
    m = fit(make_fit_input(l, img, valid=valid), "rbf")
    out = m.render(hemisphere(5))
    assert np.isfinite(out).all()
    fb = m.meta()["diagnostics"]["fallback_pixels"]
    assert fb["no_data"] == 1 and fb["constant_trend"] >= 1
    assert np.all(out[:, 0, 0] == 0)
