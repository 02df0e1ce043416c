"""The microfacet lobe around the normal (cbm.specular.fit_microfacet): recovery of the material and of the base's
bias from the highlight tails, prediction at unseen lights against eq. 7's per-pixel peak, bounded peaks where
the lights barely sample a lobe, the width grid the light set allows, rendering under cast shadows."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.direct_base import base_features
from cbm.specular import (
    fit_microfacet,
    fit_specular,
    light_spacing_deg,
    microfacet_deltas,
    microfacet_falloff,
)


def fib_dome(n: int, lo: float = 15.0, hi: float = 85.0, seed: int = 0) -> np.ndarray:
    """n directions spread over the elevation band [lo, hi] degrees (Fibonacci spiral, rotated by seed)."""
    k = np.arange(n) + 0.5
    z = np.sin(np.radians(lo)) + (np.sin(np.radians(hi)) - np.sin(np.radians(lo))) * k / n
    az = np.pi * (1 + 5**0.5) * k + seed
    r = np.sqrt(1 - z * z)
    return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)


def bumpy_normals(h: int, w: int, seed: int, amp: float = 0.35) -> np.ndarray:
    """Smoothly varying unit normals (h, w, 3): slopes of a sum of random sinusoids."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:h, :w].astype(np.float64)
    gx = np.zeros((h, w))
    gy = np.zeros((h, w))
    for _ in range(4):
        fx, fy, ph = rng.uniform(0.05, 0.2), rng.uniform(0.05, 0.2), rng.uniform(0, 2 * np.pi)
        a = amp * rng.uniform(0.5, 1.0)
        gx += a * np.cos(fx * x + fy * y + ph) * fx / (fx + fy)
        gy += a * np.cos(fx * x + fy * y + ph) * fy / (fx + fy)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def ggx(l: np.ndarray, n: np.ndarray, alpha: float) -> np.ndarray:
    """The GGX distribution written directly (not via cbm.specular), 1 at the mirror direction: (M, H, W)."""
    hv = l + np.array([0.0, 0.0, 1.0])
    hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
    c = np.clip(np.einsum("mk,hwk->mhw", hv, n), 0.0, 1.0)
    a2 = alpha * alpha
    return (a2 / (c * c * (a2 - 1) + 1)) ** 2


def scene(h: int = 24, w: int = 24, seed: int = 0, alpha: float = 0.12, eta: float = 0.5, n_lights: int = 30):
    n = bumpy_normals(h, w, seed)
    albedo = 0.4
    k = albedo * n.reshape(-1, 3)  # lambertian base coefficients
    l = fib_dome(n_lights, seed=seed)
    spec = eta * ggx(l, n, alpha)
    lum = np.clip(l @ k.T, 0.0, None).reshape(len(l), h, w) + spec
    return n, k, l, lum


def test_ggx_falloff_is_the_distribution_in_closed_form():
    c = np.linspace(0.5, 1.0, 50)
    for alpha in (0.05, 0.2, 0.6):
        a2 = alpha * alpha
        want = (a2 / (c * c * (a2 - 1) + 1)) ** 2
        np.testing.assert_allclose(microfacet_falloff(c, a2 / 2, 2.0), want, rtol=1e-5)
    # Beckmann: exp(-tan^2 / m^2) / cos^4, 1 at the peak
    np.testing.assert_allclose(microfacet_falloff(np.array([1.0]), 0.01, np.inf), [1.0])
    t = np.radians(10.0)
    assert microfacet_falloff(np.cos(t), 0.01, np.inf) == pytest.approx(np.exp(-np.tan(t) ** 2 / 0.01)
                                                                         / np.cos(t) ** 4, rel=1e-5)


def test_material_and_the_bases_tail_bias_are_recovered():
    n, k, l, lum = scene()
    h, w = n.shape[:2]
    # the base as a highlight-contaminated fit leaves it: too bright, its normal tilted by 1.4 degrees
    bias = np.array([0.008, -0.006, 0.02])
    k_b = k + bias
    resid = lum - np.clip(l @ k_b.T, 0.0, None).reshape(lum.shape)
    ones = np.ones_like(resid)
    lobe, dk = fit_microfacet(resid, ones > 0, ones, l, k_b, base_features("lambert", l))
    # detected where a light fell well inside the lobe (6 noise levels above the residual's median)
    assert lobe.present.mean() > 0.9 and lobe.space == "normal" and lobe.n_coefficients == 4
    on = lobe.present
    assert np.median(lobe.eta[on]) == pytest.approx(0.5, rel=0.05)
    assert np.median(lobe.delta[on]) == pytest.approx(0.12**2 / 2, rel=0.15)  # GGX alpha^2 = 2 delta
    np.testing.assert_allclose(np.median(dk.reshape(h, w, 3)[on], axis=0), -bias, atol=1e-3)
    # the lobe's normal is the corrected base's: a third or less of the biased base's error
    def err(m: np.ndarray) -> float:
        m = m / np.linalg.norm(m, axis=-1, keepdims=True)
        return float(np.median(np.degrees(np.arccos(np.clip((m * n).sum(-1), -1, 1)))[on]))

    nl = np.concatenate([lobe.mu, np.sqrt(1 - (lobe.mu**2).sum(-1, keepdims=True))], axis=-1)
    assert err(k_b.reshape(h, w, 3)) > 1.0
    assert err(nl) < 0.35 * err(k_b.reshape(h, w, 3))


def test_unseen_lights_are_predicted_far_better_than_by_eq7s_per_pixel_peak():
    n, k, l, lum = scene(seed=1, alpha=0.08)
    resid = lum - np.clip(l @ k.T, 0.0, None).reshape(lum.shape)
    ones = np.ones_like(resid)
    lobe, _ = fit_microfacet(resid, ones > 0, ones, l, k, base_features("lambert", l))
    eq7 = fit_specular(resid, ones, l, normals=n)
    test = fib_dome(40, 20, 80, seed=7)
    truth = 0.5 * ggx(test, n, 0.08)
    e_mf = np.sqrt(((lobe.luminance(test) - truth) ** 2).mean())
    e_eq7 = np.sqrt(((eq7.luminance(test) - truth) ** 2).mean())
    assert e_mf < 0.3 * e_eq7, (e_mf, e_eq7)
    # the highlights are as high as the truth's where it has them (eq. 7's are lowered and blurred)
    hot = truth > 0.25
    assert hot.sum() > 50
    assert np.median(lobe.luminance(test)[hot] / truth[hot]) == pytest.approx(1.0, abs=0.1)


def test_a_lobe_the_lights_barely_sample_stays_bounded():
    # a mirror-like material (alpha 0.02): almost every pixel's highlight falls between the lights, so
    # its samples are far tails, where noise is no smaller than the signal
    n, k, l, lum = scene(seed=2, alpha=0.02, eta=0.4)
    rng = np.random.default_rng(0)
    resid = lum - np.clip(l @ k.T, 0.0, None).reshape(lum.shape) + rng.normal(0, 0.004, lum.shape)
    ones = np.ones_like(resid)
    lobe, dk = fit_microfacet(resid.astype(np.float32), ones > 0, ones, l, k, base_features("lambert", l))
    assert np.isfinite(lobe.eta).all() and np.isfinite(dk).all()
    test = fib_dome(200, 15, 88, seed=3)
    pred = lobe.luminance(test)
    assert np.isfinite(pred).all()
    assert pred.max() < 2.0 * max(resid.max(), 0.4)  # no lobe extrapolated far beyond anything observed


def test_pure_noise_gives_no_lobe_and_no_base_change():
    rng = np.random.default_rng(1)
    l = fib_dome(30)
    n = bumpy_normals(16, 16, 3)
    k = 0.5 * n.reshape(-1, 3)
    resid = rng.normal(0, 0.003, (30, 16, 16)).astype(np.float32)
    ones = np.ones_like(resid)
    lobe, dk = fit_microfacet(resid, ones > 0, ones, l, k, base_features("lambert", l))
    assert lobe.present.mean() < 0.02
    assert np.abs(dk).max() < 0.01


def test_width_grid_follows_the_light_spacing():
    sparse, dense = fib_dome(20), fib_dome(120)
    assert light_spacing_deg(sparse) > 1.8 * light_spacing_deg(dense)
    top_s, top_d = microfacet_deltas(sparse)[-1], microfacet_deltas(dense)[-1]
    assert top_s > 3 * top_d
    # the broadest lobe's 1/e half-width in light directions (twice the half-vector angle) is the spacing
    assert 2 * np.degrees(np.arctan(np.sqrt(top_s))) == pytest.approx(light_spacing_deg(sparse), rel=1e-3)
    # one light, or none above the horizon: still a usable grid
    for few in (sparse[:1], -sparse[:3]):
        g = microfacet_deltas(few)
        assert np.isfinite(g).all() and g[-1] > g[0]


def test_the_cbm_highlight_needs_the_light_to_arrive():
    from cbm.data import FitInput
    from cbm.models import get
    from cbm.synth.scene import make_scene

    s = make_scene("glossy", (40, 40), seed=0, relief=2.5)
    l = fib_dome(30)
    inp = FitInput(light_dirs=l, direct=np.stack([s.direct(x) for x in l]),
                   global_=np.stack([s.global_(x) for x in l]))
    m = get("cbm-phys").fit(inp)
    assert m.specular is not None and m.specular.space == "normal"
    low = fib_dome(60, 10, 25, seed=5)  # grazing: cast shadows
    vis = m.shadow_mask(low, ambient=False)
    assert (vis < 0.05).mean() > 0.02
    spec = m.specular.luminance(low)
    direct = m.render_direct(low)
    base = (m.base.luminance(low) * m.shadow_mask(low))[..., None] * m.base.chroma[None]
    np.testing.assert_allclose(direct - base, (spec * vis)[..., None] * np.ones(3), atol=1e-5)


def perspective_ggx(l: np.ndarray, n: np.ndarray, alpha: float, camera: tuple[float, float, float]) -> np.ndarray:
    """GGX (M, H, W) seen from a pinhole camera (column, row, height in pixels), written directly."""
    h, w = n.shape[:2]
    r, c = np.mgrid[:h, :w].astype(np.float64)
    v = np.stack([camera[0] - c, r - camera[1], np.full(r.shape, camera[2])], -1)
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    hv = l[:, None, None, :] + v[None]
    hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
    cth = np.clip((hv * n[None]).sum(-1), 0.0, 1.0)
    a2 = alpha * alpha
    return (a2 / (cth * cth * (a2 - 1) + 1)) ** 2


@pytest.mark.parametrize("truth", ["ggx-distant", "beckmann-distant", "ggx-camera"])
def test_distribution_and_camera_are_chosen_from_the_data(truth):
    from cbm.specular import camera_above_centre, choose_lobe

    h = w = 40
    n = bumpy_normals(h, w, 4)
    k = 0.4 * n.reshape(-1, 3)
    l = fib_dome(30, seed=4)
    alpha = 0.1
    if truth == "beckmann-distant":
        hv = l + np.array([0.0, 0.0, 1.0])
        hv /= np.linalg.norm(hv, axis=-1, keepdims=True)
        c = np.clip(np.einsum("mk,hwk->mhw", hv, n), 1e-3, 1.0)
        spec = np.exp(-(1 - c * c) / (c * c) / alpha**2) / c**4
    elif truth == "ggx-camera":
        spec = perspective_ggx(l, n, alpha, camera_above_centre(2.0, (h, w)))
    else:
        spec = ggx(l, n, alpha)
    resid = (0.5 * spec).astype(np.float32)
    ones = np.ones_like(resid)
    shape, height = choose_lobe(resid, ones > 0, ones, l, k, base_features("lambert", l), np.arange(h),
                                np.arange(w), (h, w))
    assert shape == ("beckmann" if truth.startswith("beckmann") else "ggx")
    if truth == "ggx-camera":
        assert height == pytest.approx(2.0, rel=0.2)
    else:
        assert np.isinf(height)


def test_camera_option_is_checked_and_a_fixed_camera_is_used():
    from cbm.data import FitInput
    from cbm.models import get
    from cbm.synth.scene import make_scene

    s = make_scene("glossy", (24, 24), seed=1)
    l = fib_dome(30)
    inp = FitInput(light_dirs=l, direct=np.stack([s.direct(x) for x in l]),
                   global_=np.stack([s.global_(x) for x in l]))
    for bad in ("near", -1.0, 0):
        with pytest.raises(ValueError, match="spec_camera"):
            get("cbm-phys").fit(inp, spec_camera=bad)
    with pytest.raises(ValueError, match="spec_shape"):
        get("cbm-phys").fit(inp, spec_shape="gaussian")  # eq. 7's shape, not a distribution around the normal
    m = get("cbm-phys").fit(inp, spec_camera=3.0, spec_shape="beckmann")
    assert m.specular.shape == "beckmann" and m.specular.camera == (11.5, 11.5, 72.0)
    assert m.params["spec_camera"] == [11.5, 11.5, 72.0]


def test_a_camera_fit_is_the_same_in_tiles_and_survives_the_model_file(tmp_path):
    from cbm.data import make_fit_input
    from cbm.fit import fit_model, tile_rows
    from cbm.io.modelfile import load_model, save_model
    from cbm.models.cbm import VARIANTS, tile_halo
    from cbm.specular import camera_above_centre
    from cbm.synth.scene import make_scene

    s = make_scene("glossy", (120, 40), seed=2)
    n = s.normals
    cam = camera_above_centre(2.0, (120, 40))
    l = fib_dome(30, seed=1)
    spec = 0.6 * 0.55 * perspective_ggx(l, n, 0.1, cam)
    vis = np.stack([s.visibility(x) for x in l])
    d = np.stack([s.direct(x) for x in l])
    d = d - (0.6 * vis * s.ks * np.stack([s.specular_lobe(x) for x in l]))[..., None] + (vis * spec)[..., None]
    inp = make_fit_input(l, d.astype(np.float32), np.stack([s.global_(x) for x in l]))
    whole = fit_model(inp, "cbm-phys", tile_pixels=1 << 20)
    tiled = fit_model(inp, "cbm-phys", tile_pixels=40 * 48)
    assert tile_rows(40 * 48, 40, 120, tile_halo(VARIANTS["cbm-phys"])) < 120  # really in bands
    assert whole.fitted.specular.camera is not None
    assert whole.fitted.specular.camera[2] == pytest.approx(80.0, rel=0.25)  # 2 widths of 40 px
    assert tiled.fitted.specular.camera == whole.fitted.specular.camera
    test = fib_dome(12, 20, 80, seed=9)
    truth = np.stack([s.global_(x) for x in test]) + (
        np.stack([s.direct(x) for x in test])
        - (0.6 * np.stack([s.visibility(x) * s.ks * s.specular_lobe(x) for x in test]))[..., None]
        + (np.stack([s.visibility(x) for x in test]) * 0.6 * 0.55 * perspective_ggx(test, n, 0.1, cam))[..., None])
    e_whole = np.sqrt(((whole.render(test, encoded=False) - truth) ** 2).mean())
    e_tiled = np.sqrt(((tiled.render(test, encoded=False) - truth) ** 2).mean())
    assert e_tiled < 1.1 * e_whole
    save_model(tiled, tmp_path / "m")
    back = load_model(tmp_path / "m")
    np.testing.assert_allclose(back.render(test, encoded=False), tiled.render(test, encoded=False), atol=1e-5)


def test_highlights_between_the_lights_are_filled_but_a_matte_patch_stays_matte():
    h = w = 40
    n = bumpy_normals(h, w, 5)
    k = 0.4 * n.reshape(-1, 3)
    l = fib_dome(24, seed=5)  # sparse: many highlights fall between the lights
    eta = np.full((h, w), 0.5)
    eta[14:26, 14:26] = 0.0  # a matte patch inside the glossy material
    spec = eta[None] * ggx(l, n, 0.06)
    resid = (spec + np.random.default_rng(3).normal(0, 0.003, spec.shape)).astype(np.float32)
    ones = np.ones_like(resid)
    args = (resid, ones > 0, ones, l, k, base_features("lambert", l))
    plain, _ = fit_microfacet(*args, fill=False)
    filled, _ = fit_microfacet(*args)
    glossy = eta > 0
    assert filled.present[glossy].mean() > plain.present[glossy].mean() + 0.02
    core = np.zeros_like(glossy)
    core[16:24, 16:24] = True  # the patch's inside (its rim shares windows with the glossy pixels)
    assert not filled.present[core].any()
    test = fib_dome(60, 20, 85, seed=8)
    truth = eta[None] * ggx(test, n, 0.06)
    err = [np.sqrt(((m.luminance(test) - truth) ** 2).mean()) for m in (plain, filled)]
    assert err[1] < 0.9 * err[0], err


def test_the_highlight_refines_a_noisy_normal():
    h = w = 32
    n = bumpy_normals(h, w, 6)
    rng = np.random.default_rng(2)
    noisy = n + rng.normal(0, 0.015, n.shape)  # ~1 degree of per-pixel normal noise
    noisy /= np.linalg.norm(noisy, axis=-1, keepdims=True)
    l = fib_dome(30, seed=6)
    k_true = 0.4 * n.reshape(-1, 3)
    resid = (0.5 * ggx(l, n, 0.08)).astype(np.float32)
    # the base residual is exact (the diffuse part subtracted with the true k); only the lobe's normal is noisy
    ones = np.ones_like(resid)
    k_noisy = 0.4 * noisy.reshape(-1, 3)
    feats = base_features("lambert", l)
    plain, _ = fit_microfacet(resid - (np.clip(l @ k_true.T, 0, None) - np.clip(l @ k_noisy.T, 0, None)).reshape(
        resid.shape), ones > 0, ones, l, k_noisy, feats, refine_normals=False)
    refined, _ = fit_microfacet(resid - (np.clip(l @ k_true.T, 0, None) - np.clip(l @ k_noisy.T, 0, None)).reshape(
        resid.shape), ones > 0, ones, l, k_noisy, feats)

    def err(lobe) -> float:
        m = np.concatenate([lobe.mu, np.sqrt(1 - (lobe.mu**2).sum(-1, keepdims=True))], axis=-1)
        return float(np.median(np.degrees(np.arccos(np.clip((m * n).sum(-1), -1, 1)))[lobe.present]))

    assert err(refined) < 0.6 * err(plain), (err(refined), err(plain))
