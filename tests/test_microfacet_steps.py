"""The steps of cbm.specular.fit_microfacet, each alone: the closed-form per-pixel least squares, the width
pick, the window pooling and the peak's prior, the fill of undetected pixels and the normal refinement; and
those of fit_specular (eq. 7): the peak candidates, the search and pick, the fill of unsampled lobes."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.direct_base import base_features
from cbm.specular import (
    TAILS,
    fill_undetected,
    fill_unseen_lobes,
    fit_widths,
    half_cosines,
    lobe_stats,
    microfacet_falloff,
    microfacet_samples,
    peak_candidates,
    pick_lobes,
    pick_widths,
    pixel_design,
    pooled_eta,
    refine_normals_by_highlight,
    scan_widths,
    search_lobes,
    unit_normals,
    window_mean,
)


def dome(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = np.sin(np.radians(15)) + (np.sin(np.radians(85)) - np.sin(np.radians(15))) * k / n
    az = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def scene(normals: np.ndarray, eta: float, delta: float, dk: np.ndarray, shape: str = "ggx", n: int = 60):
    """Residuals ``dk . X + eta D(n . h)`` of pixels with ``normals`` (P, 3), unshadowed, all lit."""
    L = dome(n)
    X = base_features("lambert", L).astype(np.float64)
    c = half_cosines(L, normals.astype(np.float32), None)  # (N, P)
    S = microfacet_falloff(c, delta, TAILS[shape])
    R = (X @ dk.T + eta * S).astype(np.float32)  # (N, P)
    P = normals.shape[0]
    ones = np.ones((n, 1, P), np.float32)
    s = microfacet_samples(R.reshape(n, 1, P), ones > 0, ones, L, X, shape, None, np.arange(1), np.arange(P))
    return s, L


def test_closed_form_recovers_peak_and_base_correction_at_the_true_width() -> None:
    nrm = unit_normals(np.array([[0.1, -0.05, 1.0], [-0.2, 0.1, 1.0]]))
    dk = np.array([[0.02, -0.01, 0.03], [0.0, 0.01, -0.02]])
    s, _ = scene(nrm, eta=0.8, delta=0.01, dk=dk)
    d = pixel_design(s, np.arange(2), nrm)
    a, cc, gu = lobe_stats(s, d, 0.01)
    eta = a / cc
    np.testing.assert_allclose(eta, 0.8, rtol=1e-3)
    np.testing.assert_allclose(d.q - eta[:, None] * gu, dk, atol=2e-3)
    # a wrong width fits worse: err(eta*) = e0 - a^2 / cc is least at the true one
    e0 = np.einsum("nb,nb->b", d.y, d.y, dtype=np.float64) - (d.g * d.q).sum(1)
    errs = []
    for w in (0.003, 0.01, 0.03):
        a, cc, _ = lobe_stats(s, d, w)
        errs.append(e0 - a * a / cc)
    assert np.all(errs[1] < errs[0]) and np.all(errs[1] < errs[2])
    assert np.all(np.abs(errs[1]) < 1e-4 * e0)


def test_scan_gives_the_single_width_stats_and_zero_where_not_active() -> None:
    nrm = unit_normals(np.array([[0.1, 0.0, 1.0], [0.0, 0.1, 1.0], [0.05, 0.05, 1.0]]))
    s, _ = scene(nrm, eta=0.5, delta=0.02, dk=np.zeros((3, 3)))
    grid = np.array([0.005, 0.01, 0.02, 0.04], np.float32)
    e0, a, cc = scan_widths(s, np.arange(3), nrm, grid, active=[1, 2])
    assert np.all(a[[0, 3]] == 0) and np.all(cc[[0, 3]] == 0)
    q, e0w, aw, ccw, _ = fit_widths(s, np.arange(3), nrm, np.full(3, 0.02))
    np.testing.assert_allclose(a[2], aw, rtol=1e-6)
    np.testing.assert_allclose(cc[2], ccw, rtol=1e-6)
    np.testing.assert_array_equal(e0, e0w)


def test_pick_widths_refines_to_the_parabola_vertex() -> None:
    grid = np.geomspace(1e-3, 1e-1, 9).astype(np.float32)
    lg = np.log(grid.astype(np.float64))
    true = [lg[3] + 0.3 * (lg[1] - lg[0]), lg[5] - 0.2 * (lg[1] - lg[0])]
    perr = np.stack([(lg - t) ** 2 for t in true], axis=1)
    perr[0, 0] = np.inf  # a width not scanned
    di, d = pick_widths(perr, grid)
    assert list(di) == [3, 5]
    np.testing.assert_allclose(np.log(d), true, atol=1e-9)
    # at the edge of the grid no vertex is taken
    di, d = pick_widths(((lg - lg[0] + 1.0) ** 2)[:, None], grid)
    assert di[0] == 0
    np.testing.assert_allclose(d[0], float(grid[0]), rtol=1e-12)


def test_window_mean_and_pooled_eta() -> None:
    px = np.array([0, 12, 24])  # two corners and the centre of a 5 x 5 image
    m = window_mean(np.array([9.0, 18.0, 27.0]), px, (5, 5), 3)
    assert m.shape == (25,)
    np.testing.assert_allclose(m[12], 2.0)  # only the centre pixel (18) in its 3 x 3 window
    np.testing.assert_allclose(m[0], 4.0)  # the edge repeats: the corner counts 4 times in its window
    np.testing.assert_allclose(m[6], (9.0 + 18.0) / 9)
    np.testing.assert_allclose(pooled_eta(np.array([2.0, -1.0]), np.array([1.0, 1.0]), np.array([1.0, 0.0])),
                               [1.0, 0.0])


def test_fill_takes_the_material_unless_the_samples_contradict_it() -> None:
    H, W = 5, 5
    P = H * W
    nrm = unit_normals(np.tile([[0.05, 0.02, 1.0]], (P, 1)))
    eta, delta = 0.6, 0.01
    n = 60
    L = dome(n)
    X = base_features("lambert", L).astype(np.float64)
    S = microfacet_falloff(half_cosines(L, nrm.astype(np.float32), None), delta, TAILS["ggx"])
    R = (eta * S).astype(np.float32)
    R[:, 12] = 0.0  # the centre shows no highlight where the material's lobe would be bright: contradicted
    ones = np.ones((n, H, W), np.float32)
    s = microfacet_samples(R.reshape(n, H, W), ones > 0, ones, L, X, "ggx", None, np.arange(H), np.arange(W))
    idx = np.array([p for p in range(P) if p not in (6, 12)])  # 6 and 12 were not detected
    _, _, a, cc, _ = fit_widths(s, idx, nrm[idx], np.full(idx.size, delta))
    present = np.zeros(P, bool)
    present[idx] = True
    sel, eta_s, d_s, dk_s = fill_undetected(s, idx, present, a, cc, np.full(idx.size, delta),
                                            np.full(P, 1e-3, np.float32), np.full(P, eta, np.float32), nrm, 3)
    assert list(sel) == [6]
    np.testing.assert_allclose(eta_s, eta, rtol=0.05)
    np.testing.assert_allclose(d_s, delta, rtol=1e-6)
    assert dk_s.shape == (1, 3)


def test_refine_moves_a_tilted_normal_toward_the_highlight() -> None:
    true = unit_normals(np.array([[0.15, 0.05, 1.0]]))
    s, _ = scene(true, eta=1.0, delta=0.004, dk=np.zeros((1, 3)))
    start = unit_normals(np.array([[0.15 + 0.02, 0.05 - 0.015, 1.0]]))
    k = start * 0.5  # a weakly determined base: the prior lets the highlight move the normal
    out = refine_normals_by_highlight(s, np.arange(1), start, k, np.ones(1), np.full(1, 0.004), np.zeros((1, 3)))
    ang = lambda a, b: np.degrees(np.arccos(np.clip((a * b).sum(), -1, 1)))  # noqa: E731
    assert ang(out[0], true[0]) < 0.5 * ang(start[0], true[0])
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, rtol=1e-9)


# ---- eq. 7's lobe (cbm.specular.fit_specular) in steps ---------------------------------------------------
def eq7_residual(mu: np.ndarray, eta: float, delta: float, luv: np.ndarray) -> np.ndarray:
    """(P, N) eq. 7 lobes around ``mu`` (P, 2) at the lights ``luv`` (N, 2)."""
    return eta * np.exp(-((luv[None] - mu[:, None]) ** 2).sum(-1) / delta)


def test_peak_candidates_recover_an_eq7_peak_from_its_samples() -> None:
    luv = dome(60)[:, :2].astype(np.float32)
    mu = np.array([[0.2, -0.1], [-0.3, 0.25]])
    rc = eq7_residual(mu, 0.5, 0.08, luv).astype(np.float32)
    sig = rc > 0.01
    present = np.array([True, True])
    cands = peak_candidates(rc, sig, present, luv, None)
    assert len(cands) == 2  # centroid, log-domain fit (no normals: no mirror direction)
    np.testing.assert_allclose(cands[1], mu, atol=1e-3)  # exact on eq. 7 data
    assert np.all(np.linalg.norm(cands[0] - mu, axis=1) < 0.1)  # the centroid is near
    normals = np.array([[0.1, 0.0, 1.0], [0.0, 0.0, 1.0]])
    assert len(peak_candidates(rc, sig, present, luv, normals)) == 3


def test_search_and_pick_find_the_peak_and_width() -> None:
    luv = dome(80)[:, :2].astype(np.float32)
    H, W = 3, 3
    mu = np.tile([[0.15, 0.05]], (H * W, 1))
    grid = np.array([0.005, 0.02, 0.08], np.float32)
    y = eq7_residual(mu, 0.7, 0.02, luv).astype(np.float32)
    lit = np.ones_like(y, bool)
    cands = [mu.astype(np.float32), np.zeros((H * W, 2), np.float32)]
    errs, etas = search_lobes(y, lit, luv, cands, grid, np.full(H * W, 10.0, np.float32), "gaussian")
    assert errs.shape == (2, 3, H * W)
    np.testing.assert_allclose(etas[0, 1], 0.7, rtol=1e-4)
    mu_p, eta, delta, present = pick_lobes(errs, etas, cands, np.ones(H * W, bool), grid, (H, W), 3)
    np.testing.assert_allclose(mu_p, mu, atol=1e-7)
    np.testing.assert_allclose(delta, 0.02)
    np.testing.assert_allclose(eta, 0.7, rtol=1e-4)
    assert present.all()
    # the cap bounds the peak
    _, etas = search_lobes(y, lit, luv, cands, grid, np.full(H * W, 0.3, np.float32), "gaussian")
    assert etas.max() <= 0.3 + 1e-7


def test_fill_gives_an_unsampled_lobe_the_neighbours_material() -> None:
    H, W = 5, 5
    P = H * W
    n = np.tile([[0.0, 0.0, 1.0]], (P, 1))  # mirror direction straight up: (0, 0)
    luv = np.array([[0.6, 0.0], [0.0, 0.6], [-0.6, 0.0], [0.0, -0.6]], np.float32)  # no light near the top
    present = np.ones(P, bool)
    present[12] = False
    eta = np.where(present, 0.5, 0.0)
    delta = np.full(P, 0.01, np.float32)
    mu = np.zeros((P, 2))
    mu2, eta2, delta2, present2 = fill_unseen_lobes(mu, eta, delta, present, n, luv, (H, W), 3)
    assert present2[12] and eta2[12] == pytest.approx(0.5) and delta2[12] == pytest.approx(0.01)
    # a light at the mirror direction that showed nothing: the pixel stays matte
    luv_seen = np.vstack([luv, [[0.0, 0.0]]]).astype(np.float32)
    _, eta3, _, present3 = fill_unseen_lobes(mu, eta, delta, present, n, luv_seen, (H, W), 3)
    assert not present3[12] and eta3[12] == 0.0


def test_steps_give_one_pixel_what_they_give_it_among_many() -> None:
    nrm = unit_normals(np.random.default_rng(3).normal([0, 0, 4], 0.5, (7, 3)))
    s, _ = scene(nrm, eta=0.4, delta=0.01, dk=np.zeros((7, 3)))
    grid = np.array([0.005, 0.01, 0.02], np.float32)
    e0, a, cc = scan_widths(s, np.arange(7), nrm, grid, [0, 1, 2])
    # float32 products summed by BLAS in blocks that depend on the number of pixels: equal to ~1e-5
    for p in (0, 3, 6):
        e1, a1, c1 = scan_widths(s, np.array([p]), nrm[p : p + 1], grid, [0, 1, 2])
        np.testing.assert_allclose(e1[0], e0[p], rtol=1e-6)
        np.testing.assert_allclose(a1[:, 0], a[:, p], rtol=1e-4)
        np.testing.assert_allclose(c1[:, 0], cc[:, p], rtol=1e-4)
