"""Conformance of every registered model (baselines and CBM variants), tiling, and the model file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_models_ptm import hemisphere, ring

from cbm import models
from cbm.data import FitInput, make_fit_input
from cbm.errors import InputError
from cbm.fit import fit, fit_model
from cbm.io.modelfile import load_model, read_header, save_model

BASELINES = ["ptm", "ptm-lrgb", "hsh2", "hsh3", "rbf"]


def scene_input(n: int = 16, size: int = 16, seed: int = 0) -> tuple[FitInput, np.ndarray]:
    from cbm.synth.scene import make_scene

    s = make_scene("stone", size=(size, size), seed=seed)
    l = hemisphere(n + 3, seed=seed)
    d = np.stack([s.direct(x) for x in l]).astype(np.float32)
    g = np.stack([s.global_(x) for x in l]).astype(np.float32)
    inp = make_fit_input(l[:n], d[:n], g[:n])
    return inp, l[n:]


def test_every_baseline_is_registered_and_no_module_failed():
    assert set(BASELINES) <= set(models.names())
    assert models.failed_modules() == {}


def test_unknown_kind_is_an_input_error():
    with pytest.raises(InputError, match="unknown model kind"):
        models.get("nope")


@pytest.mark.parametrize("kind", models.names())
def test_conformance(kind, tmp_path):
    inp, held = scene_input()
    m = fit_model(inp, kind)
    out = m.render(held)
    assert out.shape == (3, 16, 16, 3) and out.dtype == np.float32 and np.isfinite(out).all()
    meta = m.meta
    assert meta["kind"] == kind == m.kind
    json.dumps(meta)  # JSON-able
    assert isinstance(meta["n_coefficients"], int) and meta["n_coefficients"] > 0
    # several lights with intensities = the weighted sum of single renders
    k = np.array([0.5, 1.0, 2.0], np.float32)
    comb = m.fitted.render(held, k, combine=True)
    np.testing.assert_allclose(comb[0], np.tensordot(k, m.fitted.render(held), axes=1), rtol=1e-4, atol=1e-5)
    # the file round trip renders the same
    save_model(m, tmp_path / "m")
    back = load_model(tmp_path / "m")
    assert back.kind == kind and back.shape == m.shape
    np.testing.assert_allclose(back.render(held), out, atol=1e-6)


@pytest.mark.parametrize("kind", BASELINES)
def test_tiled_fit_equals_whole_fit(kind):
    inp, held = scene_input()
    whole = fit(inp, kind)
    tiled = fit(inp, kind, tile_pixels=16 * 3)  # bands of 3 rows, the last one shorter
    np.testing.assert_allclose(tiled.render(held), whole.render(held), atol=1e-5)
    assert tiled.meta()["diagnostics"] == whole.meta()["diagnostics"]


@pytest.mark.parametrize("kind", BASELINES)
def test_degenerate_inputs_never_nan_and_are_recorded(kind):
    rng = np.random.default_rng(5)
    l = ring(12, 0.5)  # one elevation
    d = rng.random((12, 6, 6, 3)).astype(np.float32)
    d[:, 0, 0] = 0.0  # always in shadow
    d[:, 0, 1] = 1.0  # saturated
    valid = np.ones((12, 6, 6), bool)
    valid[:, 0, 1] = False
    valid[:, 2, 2] = False
    inp = make_fit_input(l, d, np.zeros_like(d), valid)  # zero global
    m = fit(inp, kind)
    out = m.render(hemisphere(5))
    assert np.isfinite(out).all()
    fb = m.meta()["diagnostics"]["fallback_pixels"]
    assert fb.get("no_data") == 2
    assert "full" not in fb or kind == "rbf"  # RBF needs no elevation spread


def test_components_separate_sums_two_fits(tmp_path):
    inp, held = scene_input()
    m = fit_model(inp, "ptm", components="separate")
    assert m.kind == "sum" and m.meta["components"] == ["direct", "global"]
    d = fit(inp.with_components(inp.direct, None), "ptm")
    g = fit(inp.with_components(inp.global_, None), "ptm")
    np.testing.assert_allclose(m.render(held), d.render(held) + g.render(held), atol=1e-5)
    save_model(m, tmp_path / "s")
    np.testing.assert_allclose(load_model(tmp_path / "s").render(held), m.render(held), atol=1e-6)


def test_baseline_on_separated_input_fits_the_full_image():
    inp, held = scene_input()
    a = fit(inp, "ptm")
    b = fit(inp.with_components(inp.total(), None), "ptm")
    np.testing.assert_allclose(a.render(held), b.render(held), atol=1e-6)


def test_model_file_is_memory_mapped_and_versioned(tmp_path):
    inp, held = scene_input()
    m = fit_model(inp, "hsh3")
    p = save_model(m, tmp_path / "model")
    h = read_header(p)
    assert h["format"] == "cbm-model" and h["version"] == 1 and h["kind"] == "hsh3"
    assert h["arrays"]["coef"]["shape"] == [16, 16, 9, 3]
    assert np.asarray(h["light_dirs"]).shape == (16, 3)
    back = load_model(p)
    assert isinstance(back.fitted.arrays()["coef"], np.memmap)
    save_model(m, p)  # replacing an existing model folder works
    (tmp_path / "model" / "model.json").write_text(json.dumps({**h, "version": 99}))
    with pytest.raises(InputError, match="newer"):
        load_model(p)


def test_save_refuses_to_replace_a_non_model_folder(tmp_path):
    inp, _ = scene_input()
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "keep.txt").write_text("x")
    with pytest.raises(InputError, match="not a model folder"):
        save_model(fit_model(inp, "ptm"), tmp_path / "data")
    assert (tmp_path / "data" / "keep.txt").exists()


def test_srgb_model_renders_back_in_srgb():
    from cbm.io.images import linear_to_srgb, srgb_to_linear

    l = hemisphere(20, seed=7)
    lin = (np.maximum(l[:, 2], 0) * 0.8)[:, None, None, None] * np.ones((1, 3, 3, 3), np.float32)
    enc = linear_to_srgb(lin)
    inp = make_fit_input(l, srgb_to_linear(enc), encoding="srgb")
    m = fit_model(inp, "rbf")
    assert m.encoding == "srgb"
    np.testing.assert_allclose(m.render(l), enc, atol=5e-3)  # the input's encoding
    np.testing.assert_allclose(m.render(l, encoded=False), lin, atol=5e-3)


def test_baselines_use_samples_whose_split_failed_but_sum_is_fine():
    from cbm.separation import REASON_LOW_CONTRAST, REASON_SATURATED

    inp, held = scene_input()
    reasons = np.zeros(inp.direct.shape[:3], np.uint8)
    reasons[:5, :4] = REASON_LOW_CONTRAST  # cast shadow: direct within noise of 0, the sum is still right
    reasons[5:8, 8:] = REASON_SATURATED  # the sum is clipped: truly missing
    sep = make_fit_input(inp.light_dirs, inp.direct, inp.global_, reasons == 0, reasons=reasons)
    tv = sep.total_valid()
    assert tv is not None and tv[:5, :4].all() and not tv[5:8, 8:].any()
    full = fit(make_fit_input(inp.light_dirs, inp.total()), "ptm")
    masked = fit(sep, "ptm")
    np.testing.assert_allclose(masked.render(held)[:, :4], full.render(held)[:, :4], atol=1e-5)
    assert sep.rows(2, 6).reasons.shape == (16, 4, 16) and sep.lights([0, 1]).reasons.shape == (2, 16, 16)


@pytest.mark.parametrize("kind", BASELINES)
def test_one_pixel_gives_the_whole_image_answer(kind):
    inp, held = scene_input()
    opts = {"eps": 0.5, "lam": 1e-3} if kind == "rbf" else {}  # the RBF width is image-wide: fix it
    whole = fit(inp, kind, **opts).render(held)
    one = fit(FitInput(inp.light_dirs, inp.direct[:, 7:8, 3:4], inp.global_[:, 7:8, 3:4]), kind, **opts)
    np.testing.assert_allclose(one.render(held)[:, 0, 0], whole[:, 7, 3], atol=1e-5)
