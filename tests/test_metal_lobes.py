"""Highlights where the data show them and none where they do not (issue 16): the metal path (a lobe alone, its
normal from the highlight, anisotropic where the data are) on a synthetic brushed metal, and the leave-one-out
refusal of lobes on a Lambertian surface whose pores brighten abruptly once the light reaches into them."""

from __future__ import annotations

import numpy as np

from cbm.data import make_fit_input
from cbm.direct_base import base_features
from cbm.models.cbm import CONFIGS, fit_cbm
from cbm.specular import Anisotropy, fit_microfacet, lobe_normals, metal_lobe
from tests.test_microfacet import bumpy_normals, fib_dome, ggx


def aniso_ggx_smith(l: np.ndarray, n: np.ndarray, alpha_t: float, alpha_b: float, angle_deg: float) -> np.ndarray:
    """Anisotropic GGX times the height-correlated Smith term, written out per pixel (not via cbm.specular),
    1 at the mirror direction seen head-on: (M, H, W). ``t`` is the image direction at ``angle_deg``
    projected onto the tangent plane."""
    a = np.radians(angle_deg)
    d = np.array([np.cos(a), np.sin(a), 0.0])
    t = d - (n @ d)[..., None] * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    b = np.cross(n, t)
    v = np.array([0.0, 0.0, 1.0])
    h = l[:, None, None, :] + v
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    c = np.einsum("mhwk,hwk->mhw", h, n)
    sx, sy = np.einsum("mhwk,hwk->mhw", h, t) / c, np.einsum("mhwk,hwk->mhw", h, b) / c
    dist = 1.0 / (c**4 * (1 + sx**2 / alpha_t**2 + sy**2 / alpha_b**2) ** 2)

    def lam(x: np.ndarray) -> np.ndarray:  # x (..., 3): a direction; Lambda of GGX in the anisotropic metric
        cn = np.einsum("...k,hwk->...hw", x, n)
        xt, xb = np.einsum("...k,hwk->...hw", x, t), np.einsum("...k,hwk->...hw", x, b)
        a2t2 = (xt**2 * alpha_t**2 + xb**2 * alpha_b**2) / np.maximum(cn, 1e-3) ** 2
        return 0.5 * (np.sqrt(1 + a2t2) - 1)

    lv = lam(v)
    g = (1 + lv) / (1 + lam(l) + lv)
    return np.where((c > 0) & (np.einsum("mk,hwk->mhw", l, n) > 0), dist * g, 0.0)


def brushed_case(h: int = 16, w: int = 16):
    n = bumpy_normals(h, w, seed=3, amp=0.3)
    fit_l, held_l = fib_dome(40, seed=0), fib_dome(8, lo=25, hi=75, seed=1)
    tint = np.array([0.95, 0.9, 0.85])

    def direct(l: np.ndarray) -> np.ndarray:
        lum = 0.6 * aniso_ggx_smith(l, n, 0.35, 0.1, 90.0)
        return (lum[..., None] * tint).astype(np.float32)

    return n, fit_l, held_l, direct


def test_metal_lobe_written_here_matches_the_library():
    n = bumpy_normals(6, 6, seed=1, amp=0.3)
    l = fib_dome(12, seed=2)
    ours = metal_lobe(l, n.reshape(-1, 3).astype(np.float32), None, Anisotropy(90.0, 3.5), 0.35 * 0.1 / 2, 2.0)
    np.testing.assert_allclose(ours.reshape(12, 6, 6), aniso_ggx_smith(l, n, 0.35, 0.1, 90.0), rtol=2e-3, atol=1e-5)


def test_brushed_metal_gets_a_lobe_alone_with_the_brushing_direction_and_predicts_unseen_lights():
    n, fit_l, held_l, direct = brushed_case()
    d = direct(fit_l)
    inp = make_fit_input(fit_l, d, np.zeros_like(d))
    # the camera is given (distant): chosen from the data, it is chosen by the dielectric lobe, which a metal
    # misleads, and the metal's normals then make up for a near camera (held-out error as low, normals tilted)
    m = fit_cbm(inp, CONFIGS["cbm-phys"], spec_camera="distant", spec_shape="ggx")
    truth = direct(held_l)
    err = np.sqrt(np.mean((m.render(held_l) - truth) ** 2))
    m0 = fit_cbm(inp, CONFIGS["cbm-phys"], spec_metal=False, spec_camera="distant", spec_shape="ggx")
    err0 = np.sqrt(np.mean((m0.render(held_l) - truth) ** 2))
    assert m.specular is not None and m.specular.metal is not None
    assert m.specular.metal.mean() > 0.9
    angle, ratio = m.params["spec_aniso"]
    assert angle == 90.0 and ratio >= 2.0  # truth: wide along y (alpha 0.35 against 0.1: ratio 3.5)
    assert err < 0.35 * err0, (err, err0)
    assert err < 0.1 * float(truth.max())
    # the normals come from the highlights (the base of a metal is 0)
    got = lobe_normals(m.specular.mu)[m.specular.metal]
    tilt = np.degrees(np.arccos(np.clip((got * n[m.specular.metal]).sum(-1), -1, 1)))
    assert np.median(tilt) < 2.0
    assert np.abs(m.base.coef[m.specular.metal]).max() == 0.0
    # the tint is the metal's colour
    tint = m.specular.tint[m.specular.metal]
    np.testing.assert_allclose(np.median(tint / tint[:, 1:2], axis=0), [0.95 / 0.9, 1.0, 0.85 / 0.9], rtol=0.02)


def test_brushed_metal_is_the_same_in_tiles_and_survives_the_model_file(tmp_path):
    from cbm.fit import fit_model
    from cbm.io.modelfile import load_model, save_model

    n, fit_l, held_l, direct = brushed_case(20, 12)
    d = direct(fit_l)
    inp = make_fit_input(fit_l, d, np.zeros_like(d))
    whole = fit_model(inp, "cbm-phys", tile_pixels=1 << 20, spec_camera="distant", spec_shape="ggx")
    tiled = fit_model(inp, "cbm-phys", tile_pixels=12 * 12, spec_camera="distant", spec_shape="ggx")
    assert whole.fitted.specular.metal is not None and whole.fitted.specular.metal.mean() > 0.9
    assert tiled.fitted.params["spec_aniso"] == whole.fitted.params["spec_aniso"]
    truth = direct(held_l)
    e_whole = np.sqrt(np.mean((whole.render(held_l, encoded=False) - truth) ** 2))
    e_tiled = np.sqrt(np.mean((tiled.render(held_l, encoded=False) - truth) ** 2))
    assert e_tiled < 1.1 * e_whole
    save_model(tiled, tmp_path / "m")
    back = load_model(tmp_path / "m")
    np.testing.assert_allclose(back.render(held_l, encoded=False), tiled.render(held_l, encoded=False), atol=1e-6)


def pore_case(h: int = 24, w: int = 24):
    """Lambertian (albedo 0.5, gentle normals) on the left, the same with a GGX highlight on the right; in small
    'pores' (single pixels, 5 apart) of the left, light from within 20 degrees of one direction (azimuth 60,
    elevation 40: a pore's opening seen from inside) reaches the interior and triples it: abrupt over the light
    directions and off the mirror direction, not a peak around it. Returns the true base coefficients, the
    lights, the residual over the base, the pores and the glossy half."""
    n = bumpy_normals(h, w, seed=5, amp=0.2)
    yy, xx = np.mgrid[:h, :w]
    pores = (yy % 5 == 2) & (xx % 5 == 2) & (xx < w // 2)
    glossy = xx >= w // 2
    l = fib_dome(30, seed=0)
    k = 0.5 * n.reshape(-1, 3)
    lam = np.clip(l @ k.T, 0, None).reshape(len(l), h, w)
    el, az = np.radians(40.0), np.radians(60.0)
    into = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    step = (l @ into > np.cos(np.radians(20)))[:, None, None] & pores[None]
    resid = 2.0 * lam * step + 0.4 * ggx(l, n, 0.12) * glossy[None]
    return k, l, resid.astype(np.float32), pores, glossy


def test_abrupt_pore_brightening_on_a_lambertian_surface_gets_no_lobe_but_a_highlight_keeps_its_own():
    k, l, resid, pores, glossy = pore_case()
    args = (resid, np.ones(resid.shape, bool), np.ones(resid.shape, np.float32), l, k, base_features("lambert", l))
    lobe, dk = fit_microfacet(*args, loo=True)
    assert not lobe.present[pores].any()
    assert lobe.present[glossy].all()
    assert not lobe.present[~glossy & ~pores].any()
    assert np.abs(dk[pores.ravel()]).max() == 0.0  # no base correction for a refused lobe
    # without the leave-one-out test the same data give the pores lobes (the failure this guards against)
    lobe0, _ = fit_microfacet(*args, loo=False)
    assert lobe0.present[pores].mean() > 0.5
    # the highlight is the same either way
    np.testing.assert_allclose(lobe.eta[glossy], lobe0.eta[glossy], rtol=1e-5)


def test_the_metal_screen_samples_blocks_whose_interiors_hold_whole_windows():
    from cbm.specular import METAL_SCREEN_BLOCK, metal_screen

    cand = np.ones((70, 100), bool)
    cand[40:44, 50:52] = False
    sample, core = metal_screen(cand, 7)
    b = METAL_SCREEN_BLOCK
    ys, xs = np.divmod(sample, 100)
    assert set(np.unique(ys // b)) == {1, 4} and set(np.unique(xs // b)) == {1, 4}  # every third block
    assert np.all(cand.ravel()[sample]) and np.isin(core, sample).all()
    inside = np.zeros(70 * 100, bool)
    inside[sample] = True
    inside = inside.reshape(70, 100)
    for p in core:  # each interior pixel's 7 x 7 window lies in the sample's blocks, wholly
        y, x = divmod(int(p), 100)
        win = cand[y - 3:y + 4, x - 3:x + 4]
        assert np.array_equal(inside[y - 3:y + 4, x - 3:x + 4], win)
    assert metal_screen(np.ones((18, 100), bool), 7) is None  # no block interior: no screen


def test_the_metal_screen_keeps_a_metal_and_skips_the_search_where_there_is_none(monkeypatch):
    """With the screen on (its threshold lowered to these small images): a brushed metal, which the screen
    finds, is fitted bitwise as without the screen; a glossy dielectric whose every pixel is a candidate gets
    no metal lobe, and only the screen's ninth of the image is searched."""
    from cbm import specular

    n, fit_l, held_l, direct = brushed_case(40, 40)
    d = direct(fit_l)
    inp = make_fit_input(fit_l, d, np.zeros_like(d))
    kw = {"spec_camera": "distant", "spec_shape": "ggx"}
    monkeypatch.setattr(specular, "METAL_SCREEN_MIN", 1 << 30)
    off = fit_cbm(inp, CONFIGS["cbm-phys"], **kw).arrays()
    monkeypatch.setattr(specular, "METAL_SCREEN_MIN", 0)
    searched: list[int] = []
    fit_metal = specular.fit_metal
    monkeypatch.setattr(specular, "fit_metal",
                        lambda *a, **k: (searched.append(len(k["pixels"])), fit_metal(*a, **k))[1])
    on = fit_cbm(inp, CONFIGS["cbm-phys"], **kw).arrays()
    assert searched[0] < 40 * 40 / 4 and max(searched) > 0.9 * 40 * 40  # the screen, then the whole search
    assert on["spec.metal"].mean() > 0.9
    assert sorted(on) == sorted(off) and all(np.array_equal(on[k], off[k]) for k in off)
    # a dielectric: lambertian plus a lobe, noisy, so that the dielectric model misses > 2% of the energy
    nd = bumpy_normals(40, 40, seed=4, amp=0.2)
    lam = np.clip(fit_l @ (0.5 * nd.reshape(-1, 3)).T, 0, None).reshape(len(fit_l), 40, 40)
    img = lam + 0.5 * ggx(fit_l, nd, 0.2)
    img = img * (1 + 0.15 * np.random.default_rng(1).standard_normal(img.shape))
    rgb = np.repeat(np.clip(img, 0, None)[..., None], 3, -1).astype(np.float32)
    searched.clear()
    m = fit_cbm(make_fit_input(fit_l, rgb, np.zeros_like(rgb)), CONFIGS["cbm-phys"], **kw)
    assert searched and max(searched) < 40 * 40 / 4  # only the screen ran
    assert m.specular is None or m.specular.metal is None
