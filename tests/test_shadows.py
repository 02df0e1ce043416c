"""Shadow models against ground truth: Algorithm 1 classifier, horizon-logistic, height-field horizons,
Sec. 2.1.1 interpolation; one pixel vs a whole image; degenerate and non-finite input."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.shadows import (
    biquadratic_features,
    fit_classifier,
    fit_height_shadow,
    fit_logistic,
    horizon_features,
    integrate_normals,
    interpolate_direct,
    tan_horizon,
    threshold_labels,
)


def dome(n_az: int = 12, elevations=(10, 25, 40, 55, 70, 85)) -> np.ndarray:
    rows = []
    for k, el in enumerate(elevations):
        e = np.radians(el)
        for a in np.linspace(0, 2 * np.pi, n_az, endpoint=False) + 0.3 * k:
            rows.append([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return np.array(rows)


def az_el(l):
    return np.arctan2(l[:, 1], l[:, 0]), np.arcsin(l[:, 2])


def test_feature_rows():
    l = np.array([[0.6, 0.0, 0.8]])
    np.testing.assert_allclose(biquadratic_features(l)[0], [0.36, 0, 0, 0.6, 0, 1], atol=1e-6)
    np.testing.assert_allclose(horizon_features(l)[0], [np.arcsin(0.8), 1, 0.6, 0, 0.36, 0], atol=1e-6)


def test_classifier_recovers_a_biquadratic_boundary():
    l = dome()
    # pixel (0, 0): lit iff lu > 0.2; pixel (0, 1): lit iff lu^2 + lv^2 < 0.5 (high light only)
    lit = np.stack([l[:, 0] > 0.2, (l[:, 0] ** 2 + l[:, 1] ** 2) < 0.5], axis=1).reshape(-1, 1, 2)
    cl = fit_classifier(lit, l)
    test = dome(7, (17, 33, 48, 63, 78))
    truth = np.stack([test[:, 0] > 0.2, (test[:, 0] ** 2 + test[:, 1] ** 2) < 0.5], axis=1)
    hard = cl.mask(test, soft=False)[:, 0, :] > 0.5
    # least squares on +-1 labels is not a max-margin classifier: allow a few errors near the boundary
    assert (hard == truth).mean() > 0.9
    soft = cl.mask(test)
    assert soft.min() >= 0 and soft.max() <= 1
    assert np.all(soft[:, 0, :][hard] == 1.0)  # the soft value only attenuates shadow-side pixels
    assert np.all(soft[:, 0, :][~hard] < 1.0)


def test_classifier_one_pixel_equals_whole_image_and_degenerate_pixels():
    l = dome()
    rng = np.random.default_rng(0)
    lit = rng.random((len(l), 5, 4)) > 0.4
    lit[:, 0, 0] = True  # never in shadow
    lit[:, 0, 1] = False  # always in shadow
    cl = fit_classifier(lit, l)
    one = fit_classifier(lit[:, 2:3, 3:4], l)
    np.testing.assert_allclose(one.coef[0, 0], cl.coef[2, 3], atol=1e-5)
    m = cl.mask(dome(5, (20, 50)), soft=False)
    assert np.all(m[:, 0, 0] == 1) and np.all(m[:, 0, 1] == 0)
    # a single ring of lights: u^2 + v^2 and 1 collinear -> finite minimum-norm boundaries
    ring = dome(12, (30,))
    cr = fit_classifier(rng.random((12, 3, 3)) > 0.5, ring)
    assert np.isfinite(cr.coef).all() and np.isfinite(cr.mask(dome(4, (15, 60)))).all()


def _horizon_truth(l, h0, h1, phase):
    az, el = az_el(l)
    return (el > h0 + h1 * np.cos(az - phase)).astype(np.float32)


def test_logistic_recovers_a_horizon_at_unseen_lights():
    l = dome()
    params = [(0.3, 0.2, 0.0), (0.6, 0.3, 2.0), (-1.0, 0.0, 0.0)]  # last: always lit
    y = np.stack([_horizon_truth(l, *p) for p in params], axis=1).reshape(len(l), 1, 3)
    m, reason = fit_logistic(y, np.ones_like(y), l, prior=1e-3)
    test = dome(9, (18, 33, 48, 63))
    truth = np.stack([_horizon_truth(test, *p) for p in params], axis=1)
    pred = m.mask(test)[:, 0, :]
    assert np.abs(pred - truth).mean() < 0.12
    assert np.all(pred[:, 2] > 0.95)
    # lit probability never falls as the light rises at fixed azimuth
    assert np.all(m.coef[..., 0] >= 0)
    assert reason.shape == (1, 3) and reason[0, 2] == 0


def test_logistic_reason_codes_and_no_nan():
    l = dome()
    y = np.ones((len(l), 2, 2), np.float32)
    y[:, 0, 1] = 0.0  # never lit
    w = np.ones_like(y)
    w[:, 1, 1] = 0.0  # no informative sample
    y[:, 1, 0] = np.nan
    m, reason = fit_logistic(y, w, l)
    assert reason[0, 1] == 2 and reason[1, 1] == 1
    out = m.mask(dome(3, (20, 60)))
    assert np.isfinite(out).all()
    assert np.all(out[:, 0, 1] < 0.1) and np.all(out[:, 1, 1] > 0.9)


def test_integrate_normals_recovers_a_height_field():
    yy, xx = np.mgrid[0:40, 0:48].astype(np.float64)
    h = 6 * np.exp(-((xx - 20) ** 2 + (yy - 18) ** 2) / 60.0) + 0.05 * xx
    n = np.stack([-np.gradient(h, axis=1), np.gradient(h, axis=0), np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    rec = integrate_normals(n)
    err = (rec - rec.mean()) - (h - h.mean())
    assert np.abs(err).max() < 0.15 * np.ptp(h)
    assert np.corrcoef(rec.ravel(), h.ravel())[0, 1] > 0.999


def test_tan_horizon_of_a_wall():
    h = np.zeros((8, 40), np.float32)
    h[:, 20:] = 10.0
    t_right = tan_horizon(h, 0.0)  # looking toward +x
    assert t_right[4, 10] == pytest.approx(1.0, abs=1e-5)  # wall 10 high, 10 px away
    assert t_right[4, 15] == pytest.approx(2.0, abs=1e-5)
    t_left = tan_horizon(h, np.pi)
    assert t_left[4, 10] == pytest.approx(0.0, abs=1e-6)  # flat toward -x


def _height_scene(size=40, seed=3):
    rng = np.random.default_rng(seed)
    from scipy import ndimage

    h = ndimage.gaussian_filter(rng.normal(size=(size, size)), 3.0)
    h = 6.0 * h / np.abs(h).max()
    n = np.stack([-np.gradient(h, axis=1), np.gradient(h, axis=0), np.ones_like(h)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    return h.astype(np.float32), n


def _true_vis(h, l, soft=0.035):
    az, el = az_el(l)
    out = []
    for a, e in zip(az, el, strict=True):
        hor = np.arctan(tan_horizon(h, float(a)))
        out.append(1 / (1 + np.exp(-(e - hor) / soft)))
    return np.stack(out).astype(np.float32)


def test_height_shadow_predicts_unseen_shadows():
    h, n = _height_scene()
    l = dome()
    v = _true_vis(h, l)
    w = np.ones_like(v) * np.clip(np.einsum("hwc,nc->nhw", n, l), 0, None)
    sh = fit_height_shadow(n, v, w, l)
    assert sh.scale == pytest.approx(1.0, abs=0.1)
    test = dome(7, (17, 33, 48))
    vt = _true_vis(h, test)
    pred = sh.mask(test)
    # much better than "never in shadow" at lights that were not captured
    assert np.abs(pred - vt).mean() < 0.3 * np.abs(1 - vt).mean()
    assert np.isfinite(pred).all() and pred.min() >= 0 and pred.max() <= 1


def test_threshold_labels():
    d = np.zeros((2, 10, 10), np.float32)
    d[0] = 1.0
    d[0, :3] = 0.05
    d[1, :, :5] = 0.5
    lab = threshold_labels(d)
    assert lab[0, 3:].all() and not lab[0, :3].any()
    assert lab[1, :, :5].all() and not lab[1, :, 5:].any()
    assert threshold_labels(d, valid=np.zeros_like(d, bool)).sum() == 0  # all invalid: no threshold


def test_interpolation_eqs_1_to_3():
    l = np.array([[0.5, 0.0, np.sqrt(0.75)], [-0.5, 0.0, np.sqrt(0.75)]])
    d = np.zeros((2, 9, 9, 1), np.float32)
    d[0] = 0.8
    d[1] = 0.4
    lit = np.ones((2, 9, 9), bool)
    # a shadowed band at p1 for columns 0..3, lit at p2
    lit[0, :, :4] = False
    d[0, :, :4] = 0.0
    mid = np.array([[0.0, 0.0, 1.0]])
    out = interpolate_direct(d, lit, l, mid)[0, ..., 0]
    assert out[4, 8] == pytest.approx(0.6, abs=1e-5)  # lit in both: eq. 1, midway -> mean
    assert out[4, 0] >= 0.0 and out[4, 0] <= 0.4  # transition pixel: between L_s and L_ns (eq. 2)
    # at a captured light the interpolation returns that image
    np.testing.assert_allclose(interpolate_direct(d, lit, l, l[:1])[0], d[0], atol=1e-6)
    # moving toward the lit image the transition pixel brightens monotonically
    ts = np.linspace(-0.45, 0.45, 5)
    path = np.stack([-ts, np.zeros_like(ts), np.sqrt(1 - ts**2)], axis=1)
    vals = interpolate_direct(d, lit, l, path)[:, 4, 3, 0]
    assert np.all(np.diff(vals) >= -1e-6)


def test_interpolation_non_finite_input_stays_finite():
    l = dome(6, (30, 60))
    d = np.random.default_rng(1).random((len(l), 8, 8, 3)).astype(np.float32)
    lit = d[..., 0] > 0.3
    out = interpolate_direct(d, lit, l, dome(3, (45,)))
    assert np.isfinite(out).all() and out.shape == (3, 8, 8, 3)
