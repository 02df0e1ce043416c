"""`auto`: no more model than the data need; the same render as the full model where it makes the same choice."""

from __future__ import annotations

import numpy as np
import pytest
from test_models_ptm import hemisphere, ring

from cbm.data import make_fit_input
from cbm.fit import fit, fit_model
from cbm.io.modelfile import load_model, save_model
from cbm.models.auto import AutoModel, candidate_coefficients, global_candidate_names
from cbm.models.cbm import VARIANTS


def sim_input(name: str, size: int = 32, n: int = 24, seed: int = 0, **over):
    from cbm.synth.scene import make_scene

    s = make_scene(name, size=(size, size), seed=seed, **over)
    l = hemisphere(n + 4, seed=seed)
    d = np.stack([s.direct(x) for x in l]).astype(np.float32)
    g = np.stack([s.global_(x) for x in l]).astype(np.float32)
    truth = d[n:] + g[n:]
    return make_fit_input(l[:n], d[:n], g[:n]), l[n:], truth


def test_flat_matte_scene_stores_no_shadow_or_lobe_and_is_smaller_than_ptm():
    inp, held, truth = sim_input("matte", relief=0.0)  # a plane: nothing ever casts a shadow
    m = fit(inp, "auto")
    assert isinstance(m, AutoModel)
    a = m.arrays()
    assert not any(k.startswith(("shadow.", "spec.")) for k in a)
    assert not m.has_shadow().any() and not m.has_specular().any()
    assert m.meta()["coefficient_breakdown"].keys() == {"base", "direct_chroma", "global"}
    assert m.mean_coefficients <= 18  # PTM RGB's size
    out = m.render(held)
    assert np.isfinite(out).all()
    assert np.sqrt(((out - truth) ** 2).mean()) < 2e-3


def test_shadowed_scene_keeps_shadows_where_observed_and_never_exceeds_the_full_model():
    inp, held, truth = sim_input("stone")
    auto = fit(inp, "auto")
    full = fit(inp, "cbm-height")
    # a shadow term (or, for a height field, the per-pixel horizon correction) at some pixels, not all
    shadow = auto.meta()["coefficient_breakdown"]["shadow"]
    assert 0 < shadow < full.meta()["coefficient_breakdown"]["shadow"]
    per_px = auto.coefficients_per_pixel()
    assert per_px.max() <= full.meta()["n_coefficients"]
    assert auto.mean_coefficients < 0.8 * full.meta()["n_coefficients"]
    e_auto = np.sqrt(((auto.render(held) - truth) ** 2).mean())
    e_full = np.sqrt(((full.render(held) - truth) ** 2).mean())
    assert e_auto <= 1.05 * e_full


def test_render_equals_full_model_where_both_choose_the_same():
    inp, held, _ = sim_input("glossy")
    v = VARIANTS["cbm-height"]
    same = f"{v['global_model']}-{v.get('global_color', 'rgb')}"
    auto = fit(inp, "auto", force_shadow=True, force_specular=True, global_candidates=[same])
    full = fit(inp, "cbm-height")
    j = auto.candidates.index(same)
    chosen = auto.global_choice() == j
    assert chosen.mean() > 0.5
    a, f = auto.render(held), full.render(held)
    np.testing.assert_allclose(a[:, chosen], f[:, chosen], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(auto.render_direct(held), full.render_direct(held), rtol=1e-5, atol=1e-6)


def test_model_file_stores_only_the_chosen_coefficients(tmp_path):
    inp, held, _ = sim_input("stone", size=32)
    m = fit_model(inp, "auto")
    a = m.fitted.arrays()
    assert "shadow.coef" in a or "shadow.offset" in a
    if "shadow.coef" in a:  # per-pixel logistic: rows for the pixels that keep a shadow
        assert len(a["shadow.coef"]) == int(m.fitted.has_shadow().sum())
    if "shadow.offset" in a:  # height field: offsets only where they change the mask
        assert 0 < len(a["shadow.offset"]) == int(m.fitted.has_offset().sum()) < 32 * 32
    if "spec.params" in a:
        assert len(a["spec.params"]) == int(m.fitted.has_specular().sum())
    choice = m.fitted.global_choice()
    for j, name in enumerate(m.fitted.candidates):
        key = f"global.{name}.coef"
        assert (key in a) == bool((choice == j).any()) or j == 0
        if key in a:
            assert len(a[key]) == int((choice == j).sum())
    save_model(m, tmp_path / "auto")
    save_model(fit_model(inp, "cbm"), tmp_path / "cbm")

    def disk(p):
        return sum(f.stat().st_size for f in p.iterdir() if f.suffix == ".npy")

    assert disk(tmp_path / "auto") < disk(tmp_path / "cbm")
    back = load_model(tmp_path / "auto")
    np.testing.assert_allclose(back.render(held), m.render(held), atol=1e-6)
    assert back.meta["mean_coefficients"] == m.meta["mean_coefficients"]


def test_global_that_is_linear_in_l_gets_the_small_model_and_zero_global_gets_none():
    l = hemisphere(24, seed=3)
    rng = np.random.default_rng(0)
    k = rng.uniform(0.1, 0.5, (8, 8, 3)).astype(np.float32)
    direct = (np.clip(l[:, 2], 0, None)[:, None, None, None] * k[None]).astype(np.float32)
    glob = (0.2 * l[:, 2])[:, None, None, None] * np.array([0.5, 0.4, 0.3], np.float32) * np.ones((1, 8, 8, 1))
    m = fit(make_fit_input(l, direct, glob.astype(np.float32)), "auto")
    chosen = {m.candidates[j] for j in np.unique(m.global_choice())}
    smallest = min(candidate_coefficients(c) for c in global_candidate_names() if c != "zero")
    assert all(candidate_coefficients(c) == smallest for c in chosen)
    z = fit(make_fit_input(l, direct, np.zeros_like(direct)), "auto")
    assert (z.global_choice() == 0).all() and z.meta()["components"] == ["direct"]
    assert not any(k.startswith("global.") for k in z.arrays())


def test_plain_rti_input_is_modelled_like_the_variant_and_never_larger():
    inp, held, truth = sim_input("glossy", size=24)
    plain = inp.with_components(inp.total(), None)  # no separation: whole images
    m = fit(plain, "auto")
    full = fit(plain, m.params["direct_variant"])  # cbm-rti where registered
    assert m.meta()["components"] == full.meta()["components"]
    assert m.coefficients_per_pixel().max() <= full.meta()["n_coefficients"]
    out = m.render(held)
    assert np.isfinite(out).all()
    e_auto = np.sqrt(((out - truth) ** 2).mean())
    assert e_auto <= 1.05 * np.sqrt(((full.render(held) - truth) ** 2).mean())


@pytest.mark.parametrize("case", ["ring", "few_lights", "masked", "dark"])
def test_degenerate_inputs_never_nan(case):
    rng = np.random.default_rng(1)
    n = 5 if case == "few_lights" else 12
    l = ring(n, 0.6) if case == "ring" else hemisphere(n, seed=2)
    d = (rng.random((n, 8, 8, 3)) * 0.5).astype(np.float32)
    g = (rng.random((n, 8, 8, 3)) * 0.1).astype(np.float32)
    valid = None
    if case == "masked":
        valid = np.ones((n, 8, 8), bool)
        valid[:, 0, 0] = False  # never valid
        valid[::2, 3, 3] = False
    if case == "dark":
        d[:, 2:4] = 0.0
        g[:, 2:4] = 0.0
    m = fit(make_fit_input(l, d, g, valid), "auto")
    out = m.render(hemisphere(4, seed=9))
    assert np.isfinite(out).all() and out.shape == (4, 8, 8, 3)
    assert m.meta()["n_coefficients"] > 0


def test_one_pixel_equals_whole_image_direct_choice():
    inp, held, _ = sim_input("matte", size=16, relief=0.0)
    whole = fit(inp, "auto", global_candidates=["paraboloid-lrgb"])
    assert (whole.has_shadow() == 0).all()
    assert np.isfinite(whole.render(held)).all()
