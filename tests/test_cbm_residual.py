"""CBM + residual component (cbm.models.cbm_residual): the LOO formula, what the residual captures and where it
is dropped, the response and space options, the model file, tiling."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.data import FitInput, make_fit_input
from cbm.fit import fit, fit_model
from cbm.io.modelfile import load_model, save_model
from cbm.models.cbm_residual import (
    UNAVAILABLE,
    ResidualModel,
    _choose,
    _fit_trend,
    _kernel,
    _loo_new_pixels,
    loo_kernel_ridge,
    rbf_loo,
    residual_grid,
)
from cbm.models.rbf import fit_rbf
from tests.test_validated import dome, held_lights  # the benches' fit set, and held-out lights


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2)))


def lambert(l: np.ndarray, size: int = 24, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A tilted-normal Lambertian surface (no shadows, no lobe): images (N, H, W, 3) and the albedo."""
    rng = np.random.default_rng(seed)
    n = np.concatenate([rng.normal(0, 0.25, (size, size, 2)), np.ones((size, size, 1))], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = 0.25 + 0.5 * rng.uniform(size=(size, size, 3))
    cos = np.maximum(np.einsum("mk,hwk->mhw", l, n), 0.0)
    return (0.8 * albedo[None] * cos[..., None]).astype(np.float32), albedo


def sheen(l: np.ndarray, size: int = 24, seed: int = 1) -> np.ndarray:
    """A component no CBM term models: a broad bump of light around a per-pixel direction far from the normal
    and the mirror direction (a retro-reflective sheen), smooth in l (wider than the light spacing)."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(0, 2 * np.pi, (size, size))
    c = np.stack([0.7 * np.cos(az), 0.7 * np.sin(az), np.full_like(az, np.sqrt(1 - 0.49))], axis=-1)
    d2 = ((l[:, None, None, :] - c[None]) ** 2).sum(-1)
    return (0.25 * np.exp(-d2 / 0.35**2))[..., None].astype(np.float32) * np.ones(3, np.float32)


def split(images: np.ndarray, n: int) -> tuple[FitInput, np.ndarray]:
    lf = dome(n)
    return make_fit_input(lf, images[:n], None), images[n:]


# ---- the closed form ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("weights", ["mixed", "all valid", "none given"])
def test_leave_one_out_is_exact(weights: str):
    """The closed-form LOO error equals refitting the kernel ridge without each light, for every grid point:
    pixels with invalid samples (weighted squares of the errors), pixels whose samples are all valid (the
    quadratic forms), and both in one block."""
    rng = np.random.default_rng(0)
    l = dome(20).astype(np.float64)
    r = rng.normal(size=(20, 5, 3))
    w = (rng.uniform(size=(20, 5)) > 0.2).astype(float)
    w[:, [0, 3]] = 1.0
    if weights != "mixed":
        w[:] = 1.0
    grid = residual_grid(l, (0.75, 2.0), (1e-3, 0.3))
    sse, solvers = loo_kernel_ridge(l, r, grid, None if weights == "none given" else w, dtype=np.float64)
    np.testing.assert_allclose(sse[0], (w * (r**2).sum(-1)).sum(0))
    for g, (eps, lam) in enumerate(grid):
        brute = np.zeros(5)
        for i in range(20):
            keep = np.arange(20) != i
            k = _kernel(l[keep], l[keep], eps)
            alpha = np.linalg.solve(k + lam * np.eye(19), r[keep].reshape(19, -1))
            pred = (_kernel(l[i:i + 1], l[keep], eps) @ alpha).reshape(5, 3)
            brute += w[i] * ((r[i] - pred) ** 2).sum(-1)
        np.testing.assert_allclose(sse[g + 1], brute, rtol=1e-6)
        np.testing.assert_allclose(solvers[g], np.linalg.inv(_kernel(l, l, eps) + lam * np.eye(20)), atol=1e-8)


@pytest.mark.parametrize(("n", "p"), [(12, 5000), (120, 1300)])  # 120 lights: products of 577 pixels
def test_quadratic_forms_equal_the_weighted_squares_across_blocks(n: int, p: int):
    """The quadratic forms (pixels whose weights are all 1) give the weighted squares' errors, over more pixels
    than a block or a product (weights of 2 take the other path: twice the errors)."""
    rng = np.random.default_rng(5)
    l = dome(n).astype(np.float64)
    r = rng.normal(size=(n, p, 3)).astype(np.float32)
    grid = residual_grid(l, (0.75, 2.0), (1e-3, 0.3))
    sse, _ = loo_kernel_ridge(l, r, grid)
    twice, _ = loo_kernel_ridge(l, r, grid, np.full((n, p), 2.0), dtype=np.float64)
    np.testing.assert_allclose(2 * sse, twice, rtol=1e-9)


def test_an_alternatives_errors_are_copied_only_where_its_residuals_are_the_same():
    """Where an alternative's residuals are an earlier one's numbers (a CBM without its lobe where it has
    none), its LOO errors are copied, and computed elsewhere: the errors of the whole computation."""
    rng = np.random.default_rng(6)
    l = dome(12).astype(np.float64)
    first = rng.normal(size=(12, 300, 3)).astype(np.float32)
    second = first.copy()
    second[:, 100:180] += rng.normal(size=(12, 80, 3)).astype(np.float32)
    second[5, 250, 1] += np.float32(1e-3)  # one value off: computed, not copied
    w = np.ones((12, 300))
    w[3, 10] = 0.0
    grid = residual_grid(l, (0.75, 2.0), (1e-3, 0.3))
    sse1, _ = loo_kernel_ridge(l, first, grid, w)
    want, solvers = loo_kernel_ridge(l, second, grid, w)
    got, got_solvers = _loo_new_pixels(l, second, grid, w, [(np.zeros((12, 0, 3), np.float32), sse1[:, :0]),
                                                            (first, sse1)])
    np.testing.assert_allclose(got, want, rtol=1e-12)
    np.testing.assert_array_equal(got[:, :100], sse1[:, :100])
    assert not np.allclose(got[:, 250], sse1[:, 250], rtol=1e-9)
    np.testing.assert_array_equal(np.array(got_solvers), np.array(solvers))


def test_an_unavailable_option_is_out_of_the_boxes_that_hold_it_and_nowhere_else():
    """The per-pixel choice's box filter: a pixel that may not take an option (an rbf with an invalid sample)
    rules it out within the box radius; the rest of its row and column see the box means of their own
    errors. (The 1e30 in the running sums left round-off as large as the errors along them.)"""
    rng = np.random.default_rng(7)
    h, w = 24, 40
    a = 1.0 + 0.001 * rng.standard_normal(h * w)  # option 0: a little better everywhere ...
    a[10 * w + 5] = UNAVAILABLE  # ... but at one pixel it may not be taken
    b = np.full(h * w, 1.01)
    c = 1.02 + 0.001 * rng.standard_normal(h * w)  # option 2: worse everywhere, and unavailable at one pixel
    c[3 * w + 30] = UNAVAILABLE
    pick = _choose(np.stack([a, b, c]), (h, w), 2).reshape(h, w)
    yy, xx = np.mgrid[:h, :w]
    near = (np.abs(yy - 10) <= 2) & (np.abs(xx - 5) <= 2)
    assert (pick[near] == 1).all() and (pick[~near] == 0).all()


def test_trend_is_each_pixels_weighted_least_squares_plane():
    """_fit_trend's plane c0 + c1 lx + c2 ly per pixel and channel is the least-squares fit through that pixel's
    valid samples (with its tiny ridge), also where a pixel has fewer than 3 valid lights."""
    rng = np.random.default_rng(3)
    l = dome(20).astype(np.float64)
    t = rng.normal(size=(20, 2, 3, 3)).astype(np.float32)
    ok = rng.uniform(size=(20, 2, 3)) > 0.3
    ok[:, 0, 0] = True
    ok[:, 1, 2] = False
    ok[[2, 7], 1, 2] = True  # 2 valid lights: the ridge keeps it finite
    got = _fit_trend(l, t, ok)
    f = np.stack([np.ones(20), l[:, 0], l[:, 1]], axis=1)
    for y in range(2):
        for x in range(3):
            wv = ok[:, y, x].astype(np.float64)
            a = (f * wv[:, None]).T @ f + 1e-6 * np.eye(3)
            want = np.linalg.solve(a, (f * wv[:, None]).T @ t[:, y, x].astype(np.float64))
            np.testing.assert_allclose(got[y, x], want, rtol=1e-5, atol=1e-6)
    assert np.isfinite(got).all()


def test_rbf_leave_one_out_is_exact():
    """rbf_loo's closed form equals refitting rbf's interpolant (kernel + plane, jointly) without each light,
    and its coefficients are rbf's own; a pixel with an invalid sample may not take it."""
    rng = np.random.default_rng(1)
    l = dome(20).astype(np.float64)
    t = rng.normal(size=(20, 2, 3, 3)).astype(np.float32)
    ok = np.ones((20, 2, 3), bool)
    ok[4, 1, 2] = False
    eps, lam = 0.6, 1e-3
    sse, coef = rbf_loo(l, t, ok, (eps, lam))
    inp = make_fit_input(l, t, None)
    ref = fit_rbf(inp, eps=eps, lam=lam, space="linear")
    np.testing.assert_allclose(coef[:, :5].transpose(1, 0, 2), ref.coef.reshape(6, 23, 3)[:5], atol=2e-4)
    brute = np.zeros(6)
    for i in range(20):
        keep = np.arange(20) != i
        m = fit_rbf(make_fit_input(l[keep], t[keep], None), eps=eps, lam=lam, space="linear")
        brute += ((m.render_values(l[i:i + 1])[0] - t[i]) ** 2).sum(-1).ravel()
    np.testing.assert_allclose(sse[:5], brute[:5], rtol=1e-3)
    assert sse[5] >= 1e29


def test_rbf_alternative_alone_is_rbf(with_sheen):
    """With rbf's interpolant as the only alternative the model renders what rbf renders (same kernel), clamped
    at 0 as every residual render is."""
    inp, lh, _, _, _ = with_sheen
    ref = fit(inp, "rbf")
    m = fit(inp, "cbm-rti-res", alternatives="rbf", reference="rbf", rbf_kernel=(ref.eps, ref.params["lam"]))
    assert m.alternatives == ("rbf",) and (m.choice == len(m.grid)).all() and m.grid[-1][0] == ref.eps
    np.testing.assert_allclose(m.render(lh), np.maximum(ref.render(lh), 0.0), atol=2e-4)  # renders clamp at 0


# ---- what the residual does ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def with_sheen():
    lf, lh = dome(40), held_lights()
    l = np.concatenate([lf, lh])
    d, _ = lambert(l)
    img = d + sheen(l)
    inp, truth = split(img, 40)
    return inp, lh, truth, fit(inp, "cbm-rti-res"), fit(inp, "cbm-rti")


def test_residual_captures_what_the_physics_does_not_model(with_sheen):
    inp, lh, truth, res, phys = with_sheen
    assert isinstance(res, ResidualModel) and res.params["physical_kind"] == "cbm-rti"
    e_res, e_phys = rmse(res.render(lh), truth), rmse(phys.render(lh), truth)
    assert e_res < 0.35 * e_phys, (e_res, e_phys)
    assert e_res < 0.01  # of a signal up to ~0.65
    share = res.diagnostics["residual_pixels"]
    assert share["none"] < 0.05 * sum(share.values())
    # the physical part inside is the plain cbm-rti fit
    np.testing.assert_allclose(res.physical.render(lh), phys.render(lh), atol=1e-6)


def test_physics_kept_against_rbf_where_it_predicts_better(with_sheen):
    """The plain-image default has rbf's interpolant as its reference: on a Lambertian surface with a sheen the
    physics + residual predicts left-out lights better, so it keeps nearly every pixel, and held-out lights
    are predicted better than by rbf itself."""
    inp, lh, truth, res, _ = with_sheen
    assert res.alternatives[-1] == "rbf" and res.params["reference"] == "rbf"
    assert res.diagnostics["base_pixels"]["rbf"] < 0.1 * inp.shape[0] * inp.shape[1]
    assert rmse(res.render(lh), truth) < 0.9 * rmse(fit(inp, "rbf").render(lh), truth)


def test_residual_is_dropped_where_it_does_not_predict():
    """Lambertian truth plus white noise: the physics is right, the residual would only fit the noise, so LOO
    drops it on most pixels, and the render stays as close to the truth as the physics alone."""
    lf, lh = dome(40), held_lights()
    l = np.concatenate([lf, lh])
    d, _ = lambert(l, size=32)
    noisy = d + np.random.default_rng(2).normal(0, 0.02, d.shape).astype(np.float32)
    inp, _ = split(noisy, 40)
    m = fit(inp, "cbm-rti-res", alternatives="all", reference="full")  # the residual alone, not rbf's interpolant
    share = m.diagnostics["residual_pixels"]
    assert share["none"] > 0.8 * sum(share.values()), share
    phys = m.physical.render(lh)
    assert rmse(m.render(lh), d[40:]) < 1.1 * rmse(phys, d[40:])
    assert m.diagnostics["base_pixels"]["full"] > 0.95 * sum(share.values())


def test_fit_lights_reproduced_up_to_the_chosen_smoothing(with_sheen):
    """At the fit lights the physics + residual reproduces the input: exactly as lam -> 0 (here within the
    smoothing the LOO chose, far below the physics' own error there)."""
    inp, _, _, res, _ = with_sheen
    lf = np.asarray(inp.light_dirs)
    e_fit = rmse(res.render(lf), inp.direct)
    assert e_fit < 0.2 * rmse(res.physical.render(lf), inp.direct)
    exact = fit(inp, "cbm-rti-res", lambdas=(1e-9,), eps_factors=(1.0,), choice_radius=0, alternatives="all")
    share = exact.diagnostics["residual_pixels"]
    assert share["none"] == 0
    np.testing.assert_allclose(exact.render(lf), inp.direct, atol=2e-4)


def test_stored_response_and_encoded_space_on_srgb_tagged_files():
    """8-bit files tagged sRGB that hold linear values (RealRTI): with response='stored' the physical part
    models the stored values, the residual lives in the stored (encoded) space, and held-out lights are
    predicted better than with the sRGB curve undone first."""
    from cbm.io.images import srgb_to_linear

    lf, lh = dome(40), held_lights()
    l = np.concatenate([lf, lh])
    d, _ = lambert(l)
    stored = np.round(np.clip(d + sheen(l), 0, 1) * 255) / 255
    inp = make_fit_input(lf, srgb_to_linear(stored[:40]).astype(np.float32), None, encoding="srgb")
    m_st = fit_model(inp, "cbm-rti-res", response="stored")
    m_de = fit_model(inp, "cbm-rti-res", response="decoded")
    assert m_st.fitted.space == "encoded" and m_st.fitted.response == "stored"
    e_st = rmse(m_st.render(lh, encoded=True), stored[40:])
    e_de = rmse(m_de.render(lh, encoded=True), stored[40:])
    assert e_st < e_de and e_st < 0.01, (e_st, e_de)
    with pytest.raises(Exception, match="response"):
        fit(inp, "cbm-rti-res", response="gamma")


@pytest.mark.parametrize("files_hold", ["linear", "srgb"])
def test_auto_response_follows_what_the_files_hold(files_hold):
    """The default response is chosen by leave-one-out: the stored values where the files hold linear values,
    the sRGB curve undone where they hold sRGB-encoded ones."""
    from cbm.io.images import srgb_to_linear
    from cbm.model import linear_to_srgb

    lf = dome(40)
    d, _ = lambert(lf, size=32)
    radiance = np.clip(d + sheen(lf, size=32), 0, 1)
    stored = np.round((radiance if files_hold == "linear" else linear_to_srgb(radiance)) * 255) / 255
    inp = make_fit_input(lf, srgb_to_linear(stored).astype(np.float32), None, encoding="srgb")
    m = fit(inp, "cbm-rti-res")
    assert m.response == ("stored" if files_hold == "linear" else "decoded")
    loo = m.params["response_loo_rmse"]
    assert loo[m.response] < loo["decoded" if m.response == "stored" else "stored"]


def test_pixels_where_the_physics_is_wrong_drop_it_for_a_trend():
    """Left half Lambertian, right half a response no CBM term holds (bright from one side whatever the
    elevation, a constant plus a plane in lx): the right half's pixels add the residual to the per-pixel
    plane instead of the physics, the left half keeps the physics, and held-out lights on the right are
    predicted far better than with the physics forced everywhere."""
    lf, lh = dome(40), held_lights()
    l = np.concatenate([lf, lh])
    d, albedo = lambert(l)
    odd = (albedo[None] * (0.35 + 0.3 * l[:, 0, None, None, None])).astype(np.float32)
    d[:, :, 12:] = odd[:, :, 12:]
    inp, truth = split(d, 40)
    m = fit(inp, "cbm-rti-res", alternatives="all", reference="full")  # the options before rbf's interpolant
    forced = fit(inp, "cbm-rti-res", alternatives="full")
    assert m.alternatives[-1] == "trend" and forced.alternatives == ("full",)
    trend = m.alternatives.index("trend")
    assert (m.base[:, 14:] == trend).mean() > 0.8 and (m.base[:, :10] == 0).mean() > 0.8
    right = (slice(None), slice(None), slice(12, None))
    assert rmse(m.render(lh)[right], truth[right]) < 0.5 * rmse(forced.render(lh)[right], truth[right])
    with pytest.raises(Exception, match="alternatives"):
        fit(inp, "cbm-rti-res", alternatives="full+gloss")


# ---- storage and tiling -----------------------------------------------------------------------------------
def test_model_file_round_trip(with_sheen, tmp_path):
    inp, lh, _, _, _ = with_sheen
    m = fit_model(inp, "cbm-rti-res")
    back = load_model(save_model(m, tmp_path / "res.cbm"))
    assert isinstance(back.fitted, ResidualModel) and back.kind == "cbm-rti-res"
    np.testing.assert_allclose(back.render(lh), m.render(lh), atol=1e-6)
    meta = m.fitted.meta()
    n = inp.n_lights
    # alpha (N per channel), the choice, the base and the trend plane (3 per channel)
    assert meta["n_coefficients"] == meta["params"]["physical"]["n_coefficients"] + 3 * n + 1 + 1 + 9
    assert "residual" in meta["components"]


def test_tiled_fit_matches_whole_image(with_sheen):
    inp, lh, _, whole, _ = with_sheen
    tiled = fit(inp, "cbm-rti-res", tile_pixels=200)
    assert rmse(tiled.render(lh), whole.render(lh)) < 2e-3


def separated_sheen() -> tuple[FitInput, np.ndarray, np.ndarray]:
    """Separated input of a Lambertian surface with a sheen and a smooth global term: (input, held-out lights,
    their truth)."""
    lf, lh = dome(30), held_lights()
    l = np.concatenate([lf, lh])
    d, _ = lambert(l, size=16)
    g = (0.05 * np.ones_like(d) * (0.5 + 0.5 * l[:, 2])[:, None, None, None]).astype(np.float32)
    s = sheen(l, size=16)
    return make_fit_input(lf, d[:30] + s[:30], g[:30]), lh, d[30:] + s[30:] + g[30:]


def test_separated_input_gets_cbm_inside():
    inp, lh, truth = separated_sheen()
    m = fit(inp, "cbm")
    assert m.kind == "cbm" and m.params["physical_kind"] in ("cbm-phys", "cbm-horizon")
    assert set(m.params["physical_loo_rmse"]) == {"cbm-phys", "cbm-horizon"}
    assert rmse(m.render(lh), truth) < 0.5 * rmse(m.physical.render(lh), truth)
    # the earlier name fits the same model
    alias = fit(inp, "cbm-res")
    assert alias.kind == "cbm-res" and rmse(alias.render(lh), m.render(lh)) < 1e-6


def test_cbm_on_separated_input_survives_the_model_file_and_tiling(tmp_path):
    inp, lh, _ = separated_sheen()
    whole = fit_model(inp, "cbm")
    assert isinstance(whole.fitted, ResidualModel)
    back = load_model(save_model(whole, tmp_path / "m"))
    np.testing.assert_allclose(back.render(lh, encoded=False), whole.render(lh, encoded=False), atol=1e-6)
    tiled = fit_model(inp, "cbm", tile_pixels=4 * 16)
    assert rmse(tiled.render(lh, encoded=False), whole.render(lh, encoded=False)) < 2e-3


def test_a_file_of_the_earlier_cbm_loads_as_its_physical_terms(tmp_path):
    from dataclasses import replace

    from cbm.models.cbm import CbmModel

    lf, lh = dome(30), held_lights()
    d, _ = lambert(np.concatenate([lf, lh]), size=12)
    phys = fit_model(make_fit_input(lf, d[:30], 0.1 * d[:30]), "cbm-phys")
    old = replace(phys, fitted=replace(phys.fitted, kind="cbm"))  # what `cbm` stored before it had a residual
    back = load_model(save_model(old, tmp_path / "old"))
    assert isinstance(back.fitted, CbmModel) and back.kind == "cbm"
    np.testing.assert_allclose(back.render(lh, encoded=False), phys.render(lh, encoded=False), atol=1e-6)


def test_physical_part_is_the_candidate_that_predicts_left_out_lights():
    from cbm.data import make_fit_input as mk
    from cbm.synth.scene import make_scene
    from tests.test_hard_geometry import H, W, block_direct, block_visibility, fit_lights

    lf = fit_lights()
    lh = held_lights()
    # a block whose walls fall between pixels: the normals integrate to a flat field that casts no shadow;
    # per-pixel horizons fitted to the shadows seen at the captured lights do cast them
    block = mk(lf, block_direct(lf), np.zeros((len(lf), H, W, 3), np.float32))
    m = fit(block, "cbm")
    assert m.params["physical_kind"] == "cbm-horizon"
    loo = m.params["physical_loo_rmse"]
    assert loo["cbm-horizon"] < 0.95 * loo["cbm-phys"]
    other = fit(block, "cbm", physical="cbm-phys")
    truth = block_direct(lh)
    assert (np.stack([block_visibility(x) for x in lh]) < 0.5).mean() > 0.05
    assert rmse(m.render(lh), truth) < rmse(other.render(lh), truth)
    # a height field (the simulator's sponge): its integrated heights cast the shadows, and are kept
    s = make_scene("sponge", size=(32, 32), seed=0)
    sponge = mk(lf, np.stack([s.direct(x) for x in lf]), np.stack([s.global_(x) for x in lf]))
    m = fit(sponge, "cbm")
    assert m.params["physical_kind"] == "cbm-phys"
    assert m.params["physical_loo_rmse"]["cbm-phys"] < 0.9 * m.params["physical_loo_rmse"]["cbm-horizon"]
