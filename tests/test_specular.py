"""Eq. 7 highlight lobe: recovery of peak direction, magnitude and fall-off from a sparse light set,
detection only where a highlight exists, mirror directions, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.specular import SpecularLobe, fit_specular, mirror_direction


def dome(n_az: int = 16, elevations=(15, 30, 45, 60, 75, 88)) -> np.ndarray:
    rows = []
    for k, el in enumerate(elevations):
        e = np.radians(el)
        for a in np.linspace(0, 2 * np.pi, n_az, endpoint=False) + 0.2 * k:
            rows.append([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return np.array(rows)


def lobe(l, mu, eta, delta):
    d2 = (l[:, 0] - mu[0]) ** 2 + (l[:, 1] - mu[1]) ** 2
    return eta * np.exp(-d2 / delta)


def test_mirror_direction():
    np.testing.assert_allclose(mirror_direction(np.array([0.0, 0.0, 1.0])), [0, 0, 1], atol=1e-6)
    n = np.array([np.sin(0.2), 0.0, np.cos(0.2)])
    # the mirror direction of a normal tilted by t is tilted by 2 t
    np.testing.assert_allclose(mirror_direction(n), [np.sin(0.4), 0, np.cos(0.4)], atol=1e-6)


def test_lobe_recovered_on_a_uniform_patch():
    l = dome()
    mu, eta, delta = np.array([0.25, -0.1]), 0.6, 0.04
    r = np.broadcast_to(lobe(l, mu, eta, delta)[:, None, None], (len(l), 9, 9)).astype(np.float32)
    sp = fit_specular(r, np.ones_like(r), l)
    assert sp.present.all()
    np.testing.assert_allclose(sp.mu[4, 4], mu, atol=0.03)
    assert sp.delta[4, 4] == pytest.approx(delta, rel=0.5)
    test = dome(7, (22, 52, 80))
    truth = lobe(test, mu, eta, delta)
    pred = sp.luminance(test)[:, 4, 4]
    assert np.abs(pred - truth).max() < 0.1 * eta
    assert sp.n_coefficients == 4


def test_mirror_candidate_from_normals_is_used():
    l = dome()
    n = np.array([np.sin(0.15), 0.05, np.cos(0.15)])
    n /= np.linalg.norm(n)
    mu = mirror_direction(n)[:2]
    r = np.broadcast_to(lobe(l, mu, 0.5, 0.01)[:, None, None], (len(l), 5, 5)).astype(np.float32)
    normals = np.broadcast_to(n, (5, 5, 3))
    sp = fit_specular(r, np.ones_like(r), l, normals=normals)
    np.testing.assert_allclose(sp.mu[2, 2], mu, atol=0.02)


def test_half_vector_lobe_recovered():
    l = dome()
    n = np.array([np.sin(0.3), 0.0, np.cos(0.3)])  # tilted normal: mirror direction at 0.6 rad
    h = l + np.array([0.0, 0.0, 1.0])
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    truth = 0.4 * np.exp(-((h[:, 0] - n[0]) ** 2 + (h[:, 1] - n[1]) ** 2) / 0.01)
    r = np.broadcast_to(truth[:, None, None], (len(l), 5, 5)).astype(np.float32)
    sp = fit_specular(r, np.ones_like(r), l, normals=np.broadcast_to(n, (5, 5, 3)), space="half")
    test = dome(9, (25, 50))
    ht = test + np.array([0.0, 0.0, 1.0])
    ht /= np.linalg.norm(ht, axis=1, keepdims=True)
    want = 0.4 * np.exp(-((ht[:, 0] - n[0]) ** 2 + (ht[:, 1] - n[1]) ** 2) / 0.01)
    assert np.abs(sp.luminance(test)[:, 2, 2] - want).max() < 0.05


def test_no_highlight_no_lobe_and_noise_is_not_detected():
    l = dome()
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.01, (len(l), 12, 12)).astype(np.float32)
    r[:, 6, 6] += lobe(l, np.array([0.0, 0.3]), 0.5, 0.02)  # one pixel with a highlight
    sp = fit_specular(r, np.ones_like(r), l)
    assert sp.present[6, 6]
    assert sp.present.sum() <= 3  # noise alone (6 sigma) does not make highlights
    assert np.all(sp.eta[~sp.present] == 0)


def test_degenerate_and_non_finite():
    l = dome(6, (30, 60))
    r = np.zeros((len(l), 4, 4), np.float32)
    r[:, 0, 0] = np.nan
    w = np.ones_like(r)
    w[:, 1, 1] = 0  # never lit
    sp = fit_specular(r, w, l, normals=np.dstack([np.zeros((4, 4, 2)), np.ones((4, 4, 1))]))
    out = sp.render(dome(3, (45,)), 3)
    assert np.isfinite(out).all() and not sp.present.any()


def test_render_with_tint_and_below_horizon():
    sp = SpecularLobe(mu=np.zeros((1, 1, 2), np.float32), eta=np.ones((1, 1), np.float32),
                      delta=np.full((1, 1), 0.1, np.float32), tint=np.array([[[1.0, 0.5, 0.25]]], np.float32),
                      present=np.ones((1, 1), bool))
    out = sp.render(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), 3)
    np.testing.assert_allclose(out[0, 0, 0], [1.0, 0.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(out[1], 0.0)  # light behind the surface


def test_unobserved_lobes_are_filled_from_neighbours_only_where_no_light_could_show_them():
    # lights on two low rings: a flat facet's mirror direction (the zenith) is never sampled
    l = dome(24, (20, 35))
    H, W = 12, 12
    n = np.zeros((H, W, 3))
    n[..., 2] = 1.0
    t = np.radians(27.5)  # tilted facets: mirror direction at 35 deg elevation, az 0 -> sampled
    n[:, :6] = [np.cos(t), 0.0, np.sin(t)]
    mir = mirror_direction(n)
    d2 = ((l[:, None, None, :2] - mir[None, ..., :2]) ** 2).sum(-1)
    r = (0.5 * np.exp(-d2 / 0.01)).astype(np.float32)  # same material everywhere
    r[:, :, 9:] = 0.0  # ...except a matte strip, whose lobe would also be unsampled
    zen = np.array([[0.0, 0.0, 1.0]])
    plain = fit_specular(r, np.ones_like(r), l, normals=n)
    filled = fit_specular(r, np.ones_like(r), l, normals=n, fill_unobserved=True, fill_window=15)
    assert plain.present[:, :6].all() and not plain.present[:, 6:].any()
    assert plain.luminance(zen)[0, :, 6:].max() < 1e-6
    # flat pixels next to glossy ones get the neighbours' lobe around their own mirror direction
    assert filled.luminance(zen)[0, :, 6:8].min() > 0.2
    np.testing.assert_allclose(filled.mu[:, 6:8], 0.0, atol=1e-5)
    # tilted pixels (sampled) keep their own fit
    np.testing.assert_allclose(filled.eta[:, :6], plain.eta[:, :6])


def test_a_peak_between_the_lights_is_bounded_by_the_neighbours_highlights_not_its_own_samples():
    # one material (the same height and fall-off everywhere), mirror directions sweeping across the image:
    # pixels whose lobe centre meets a light show its true height; those between the lights only see its flank
    l = dome(n_az=12, elevations=(20, 35, 50, 65, 80))
    from cbm.specular import _DELTAS

    eta, delta = 0.5, float(_DELTAS[np.argmin(np.abs(_DELTAS - 0.01))])  # a fall-off on the search grid
    H, W = 9, 24
    cols = np.linspace(-0.35, 0.35, W)
    mus = np.stack(np.broadcast_arrays(cols[None, :], np.zeros((H, 1))), -1) + np.array([0.0, 0.05])
    d2 = ((l[:, None, None, :2] - mus[None]) ** 2).sum(-1)
    r = (eta * np.exp(-d2 / delta)).astype(np.float32)
    own_peak = r.max(axis=0)
    hidden = own_peak < 0.35 * eta  # a cap of twice the pixel's own samples would stop it at 0.7 of the height
    assert hidden.sum() >= 10 and (~hidden).sum() >= 10
    sp = fit_specular(r, np.ones_like(r), l, normals=None)
    # where the lobe centre was found (the log-domain fit, exact on eq. 7 data), its least-squares height is
    # the truth's, bounded only by the neighbours' highlights (which met the lights)
    from scipy import ndimage

    centred = np.linalg.norm(sp.mu - mus, axis=-1) < 0.01
    seen_nearby = ndimage.maximum_filter(own_peak, size=7, mode="nearest") > 0.9 * eta  # a neighbour met a light
    ok = sp.present & hidden & centred & seen_nearby
    assert ok.sum() >= 6
    np.testing.assert_allclose(sp.eta[ok], eta, rtol=0.2)
