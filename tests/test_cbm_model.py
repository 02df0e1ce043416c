"""CBM variants end to end on simulated ground truth: held-out accuracy against PTM, honest coefficient
counts, plain RTI input, multi-light renders, and degenerate inputs (never NaN, always recorded)."""

from __future__ import annotations

import numpy as np
import pytest

from cbm import models
from cbm.data import make_fit_input
from cbm.fit import fit
from cbm.models.cbm import VARIANTS, fit_cbm
from cbm.study import VARIANTS as ALL_VARIANTS
from cbm.study import TrueShadowOracle


def light(az_deg: float, el_deg: float) -> np.ndarray:
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def fit_set() -> np.ndarray:
    rows = []
    for el, n, off in ((15, 8, 0.0), (30, 8, 22.5), (50, 8, 0.0), (70, 5, 36.0)):
        rows += [light(off + k * 360.0 / n, el) for k in range(n)]
    return np.array([*rows, light(0, 90)])


def held_out() -> np.ndarray:
    return np.array([light(a, e) for a, e in ((11, 22), (101, 22), (191, 22), (34, 40), (154, 40), (67, 60))])


@pytest.fixture(scope="module")
def cloth():
    from cbm.synth.scene import make_scene

    s = make_scene("cloth", size=(48, 48), seed=0)
    lf, lt = fit_set(), held_out()
    inp = make_fit_input(lf, np.stack([s.direct(x) for x in lf]), np.stack([s.global_(x) for x in lf]))
    truth = np.stack([s.full(x) for x in lt])
    vis = np.stack([s.visibility(x) for x in lt])
    return inp, lt, truth, vis


def rmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_all_variants_registered():
    assert set(VARIANTS) <= set(models.names())
    assert models.failed_modules() == {}


def test_cbm_beats_ptm_and_hsh3_at_held_out_lights(cloth):
    inp, lt, truth, _ = cloth
    best = rmse(fit(inp, "cbm-phys").render(lt), truth)
    ptm = rmse(fit(inp, "ptm").render(lt), truth)
    hsh = rmse(fit(inp, "hsh3").render(lt), truth)
    assert best < 0.8 * min(ptm, hsh)


def test_true_shadows_bound_and_shadow_term_matters(cloth):
    inp, lt, truth, vis = cloth
    m = fit_cbm(inp, **VARIANTS["cbm-phys"])
    oracle = TrueShadowOracle(fit_cbm(inp, **{**VARIANTS["cbm-phys"], "shadow": "true"}), vis)
    none = fit_cbm(inp, **{**VARIANTS["cbm-phys"], "shadow": "none"})
    e, eo, en = (rmse(x.render(lt), truth) for x in (m, oracle, none))
    assert eo < e < en


def test_shadow_mask_follows_the_true_visibility(cloth):
    inp, lt, _, vis = cloth
    m = fit_cbm(inp, **VARIANTS["cbm-phys"])
    pred = m.shadow_mask(lt)
    assert np.abs(pred - vis).mean() < 0.5 * np.abs(1 - vis).mean()


@pytest.mark.parametrize("kind,n", [("cbm-height", 30), ("cbm-compact", 21), ("cbm-logistic", 34),
                                    ("cbm-paper-class", 35), ("cbm-paraboloid", 27)])
def test_coefficient_counts_are_honest(cloth, kind, n):
    inp, lt, _, _ = cloth
    m = fit(inp, kind)
    meta = m.meta()
    assert meta["n_coefficients"] == n == sum(meta["coefficient_breakdown"].values())
    # every per-pixel array stored is counted (bool flags and reason codes aside)
    per_pixel = sum(int(np.prod(a.shape[2:])) for k, a in m.arrays().items()
                    if a.dtype != bool and not k.endswith("reason"))
    assert per_pixel == n


def test_paper_count_is_19_for_luminance_only():
    # the paper's 19: classifier 6 + bilinear 3 + lobe 4 + Gaussian 6 (one channel, no chroma)
    rng = np.random.default_rng(0)
    l = fit_set()
    d = rng.random((len(l), 6, 6, 1)).astype(np.float32)
    g = rng.random((len(l), 6, 6, 1)).astype(np.float32) * 0.1 + 0.05
    m = fit(make_fit_input(l, d, g), "cbm-paper-class")
    b = m.meta()["coefficient_breakdown"]
    assert b["shadow"] - 1 + b["base"] + b["specular"] + b["global"] == 19  # -1: the distance scale


def test_plain_rti_input_and_multi_light_render(cloth):
    inp, lt, truth, _ = cloth
    rti = make_fit_input(inp.light_dirs, inp.total())
    assert fit(rti, "cbm-phys").meta()["components"] == ["direct"]
    m = fit(rti, "cbm-rti")
    # global light still reaches cast shadows in whole images: a linear global term, fitted jointly
    assert m.meta()["params"]["plain_global"] is True and m.meta()["n_coefficients"] == 30 - 18 + 9
    assert rmse(m.render(lt), truth) < rmse(fit(rti, "ptm").render(lt), truth)
    k = np.array([0.5, 1.0, 2.0, 0.0, 1.0, 1.0], np.float32)
    comb = m.render(lt, k, combine=True)
    np.testing.assert_allclose(comb[0], np.tensordot(k, m.render(lt), axes=1), rtol=1e-4, atol=1e-5)


def test_one_pixel_equals_whole_image_for_a_per_pixel_variant():
    rng = np.random.default_rng(4)
    l = fit_set()
    n = rng.normal(0, 0.2, (5, 5, 3))
    n[..., 2] = 1
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    d = np.clip(np.einsum("hwc,nc->nhw", n, l), 0, None)[..., None] * np.array([0.5, 0.4, 0.3])
    d[l[:, 2] < 0.3, 2, 2] *= 0.1  # a pixel shadowed at low light
    g = 0.05 * np.clip(l[:, 2], 0, None)[:, None, None, None] * np.ones((1, 5, 5, 3))
    opts = {**VARIANTS["cbm-logistic"], "specular": False}
    whole = fit_cbm(make_fit_input(l, d, g), **opts).render(held_out())
    one = fit_cbm(make_fit_input(l, d[:, 2:3, 2:3], g[:, 2:3, 2:3]), **opts).render(held_out())
    np.testing.assert_allclose(one[:, 0, 0], whole[:, 2, 2], rtol=1e-4, atol=1e-6)


def _degenerate(l: np.ndarray):
    rng = np.random.default_rng(5)
    N = len(l)
    d = (rng.random((N, 8, 8, 3)) * 0.5).astype(np.float32)
    d[:, 0, 0] = 0.0  # always in shadow
    d[:, 0, 1] = 1.0  # saturated
    d[:, 0, 2] = 0.4  # never in shadow, flat
    valid = np.ones((N, 8, 8), bool)
    valid[:, 0, 1] = False
    valid[: N // 2, 3, 3] = False  # half the samples masked
    return make_fit_input(l, d, np.zeros_like(d), valid)  # zero global


@pytest.mark.parametrize("kind", list(ALL_VARIANTS))  # the product's and the paper's
@pytest.mark.parametrize("lights", ["ring", "few", "hemisphere"])
def test_degenerate_inputs_never_nan_and_are_recorded(kind, lights):
    l = {"ring": np.array([light(a, 35) for a in range(0, 360, 30)]),
         "few": np.array([light(0, 40), light(120, 60), light(240, 30), light(60, 80)]),
         "hemisphere": fit_set()}[lights]
    inp = _degenerate(l)
    m = fit(inp, kind)
    out = m.render(np.vstack([held_out(), light(0, 90), light(45, 5)]))
    assert np.isfinite(out).all()
    diag = m.meta()["diagnostics"]
    assert diag["global_zero"] == 64  # zero global everywhere, recorded
    if lights in ("ring", "few"):
        assert diag["global_rank_deficient"] is True
        assert diag["shadow_classifier_rank_deficient"] is True
    else:
        assert diag["base_rank_deficient"] is False
    if kind not in ("cbm-paper-class", "cbm-paper-interp"):
        assert diag["base_no_lit"] >= 1  # the always-dark pixel: no base, recorded
    np.testing.assert_allclose(out[:, 0, 0], 0.0, atol=1e-6)  # never lit stays dark


def test_nan_input_is_masked_not_propagated():
    l = fit_set()
    d = np.random.default_rng(6).random((len(l), 6, 6, 3)).astype(np.float32)
    d[3, 2, 2] = np.nan
    d[5, 1, 1] = np.inf
    m = fit(make_fit_input(l, d, 0.1 * d), "cbm-phys")
    assert np.isfinite(m.render(held_out())).all()
