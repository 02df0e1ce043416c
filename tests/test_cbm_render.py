"""The banded CBM render (cbm.models.cbm_render) gives the term-by-term render's values within 1e-6 relative."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from cbm.direct_base import DirectBase
from cbm.global_ import GlobalModel, global_features
from cbm.lights import directions, hemisphere
from cbm.models import cbm_render
from cbm.models.cbm import CbmModel
from cbm.shadows import HeightShadow, LightResidual, LogisticShadow, residual_kernel
from cbm.specular import SpecularLobe

H, W = 21, 17  # bands of a few rows with a remainder (band_values below)
FIT = directions(hemisphere(12))
NEW = directions([(a, e) for a in (5.0, 130.0, 200.0, 300.0) for e in (18.0, 45.0, 70.0)])


def _model(rng: np.random.Generator, *, shadow: str = "height", residual: bool = True, ambient: bool = False,
           tint: bool = False, metal: bool = False, camera: bool = False) -> CbmModel:
    y, x = np.mgrid[0:H, 0:W] / 5.0
    f32 = np.float32
    base = DirectBase("lambert", rng.normal([0, 0, 0.6], 0.15, (H, W, 3)).astype(f32),
                      rng.uniform(0.3, 1.2, (H, W, 3)).astype(f32))
    sh: HeightShadow | LogisticShadow | None = None
    if shadow == "height":
        sh = HeightShadow(height=(4 * np.sin(x) * np.cos(y)).astype(f32),
                          offset=rng.normal(0, 0.05, (H, W)).astype(f32), scale=0.8, softness=0.05)
    elif shadow == "logistic":
        sh = LogisticShadow(coef=rng.normal(0, 2, (H, W, 6)).astype(f32))
    res = None
    if residual and sh is not None:
        w_el, w_az, floor = residual_kernel(FIT)
        res = LightResidual(rng.normal(0, 0.2, (H, W, len(FIT))).astype(np.float16), FIT.astype(f32), w_el, w_az,
                            floor)
    mu = rng.normal(0, 0.2, (H, W, 2)).astype(f32)
    spec = SpecularLobe(mu=mu, eta=rng.uniform(0, 0.5, (H, W)).astype(f32),
                        delta=rng.uniform(0.002, 0.05, (H, W)).astype(f32),
                        tint=rng.uniform(0.5, 1, (H, W, 3)).astype(f32) if tint else None,
                        present=np.ones((H, W), bool), shape="ggx", space="normal",
                        camera=(W / 2, H / 2, 40.0) if camera else None,
                        metal=(rng.random((H, W)) < 0.2) if metal else None)
    reason = np.zeros((H, W, 3), np.uint8)
    reason[rng.random((H, W, 3)) < 0.1] = 2
    glob = GlobalModel("cosine", rng.normal(0, 0.1, (H, W, 3, 6)).astype(f32), None, 0.5, reason)
    return CbmModel(kind="cbm", base=base, shadow=sh, specular=spec, global_=glob, shadow_residual=res,
                    ambient=rng.uniform(0, 0.3, (H, W)).astype(f32) if ambient else None)


def _reference(m: CbmModel, l: np.ndarray) -> np.ndarray:
    """The term-by-term render (``render_direct``) plus the global term by the einsum of its formula."""
    assert m.global_ is not None
    g = m.global_
    z = np.einsum("hwkf,mf->mhwk", g.coef, global_features(g.kind, l))
    glob = np.where((g.reason == 2)[None], 0.0, np.clip(z, 0.0, g.cap))
    return m.render_direct(l) + glob


def _close(got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape and got.dtype == np.float32
    assert np.abs(got - want).max() <= 1e-6 * np.abs(want).max()


@pytest.mark.parametrize(("opts", "opencv"), [
    (dict(), True), (dict(), False), (dict(ambient=True), True), (dict(ambient=True), False),
    (dict(tint=True, metal=True, camera=True), True), (dict(residual=False), True), (dict(shadow="logistic"), True),
    (dict(shadow="none"), True), (dict(ambient=True, shadow="logistic", tint=True), True)])
def test_banded_render_equals_term_by_term(opts: dict, opencv: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cbm_render, "USE_OPENCV", opencv)
    m = _model(np.random.default_rng(3), **opts)
    assert cbm_render.supported(m)
    l = np.concatenate([FIT, NEW])
    want = _reference(m, l)
    for band in (W * 4 * 24, 1 << 16):  # 4-row bands (and a shorter last one), and one band
        monkeypatch.setattr(cbm_render, "MIN_BAND_PIXELS", 1)
        parts = cbm_render.render_parts(m, l, ("full", "no_lobe", "no_shadow"), band_values=band)
        _close(parts["full"], want)
        _close(parts["no_lobe"], _reference(replace(m, specular=None), l))
        _close(parts["no_shadow"], _reference(replace(m, shadow=None, ambient=None), l))
    _close(m.render(l), want)  # CbmModel.render takes the banded path
    _close(m.render(l), want)  # and again with its caches (horizon angles, residual) filled


def test_residual_correction_is_light_residual_apply() -> None:
    rng = np.random.default_rng(4)
    m = _model(rng)
    res = m.shadow_residual
    assert res is not None
    l = np.concatenate([FIT, NEW])
    P = H * W
    vis = rng.uniform(0, 1, (len(l), H, W)).astype(np.float32)
    vis[:, :3] = np.round(vis[:, :3])  # hard 0 / 1 visibilities too
    vis_fit = rng.uniform(0, 1, (len(FIT), H, W)).astype(np.float32)
    want = res.apply(vis, l, vis_fit)
    r = np.moveaxis(res.residual, -1, 0).astype(np.float32).reshape(len(FIT), P)
    for block in (100, 1 << 14):
        got = cbm_render.residual_correction(res, vis.reshape(len(l), P), vis_fit.reshape(len(FIT), P), r,
                                             res.kernel(l), block=block)
        assert got.dtype == np.float32 and np.abs(got.reshape(want.shape) - want).max() <= 1e-6
    # pruning leaves lights out, and the dropped ones are the far ones
    keep = res.kernel(l) > cbm_render.PRUNE * res.floor / len(FIT)
    assert keep.sum() < keep.size and keep[np.arange(len(FIT)), np.arange(len(FIT))].all()


def test_exp_and_sigmoid_within_float_rounding_of_the_formulas() -> None:
    z = np.concatenate([np.linspace(-100, 100, 20001), [0.0, -0.0, 88.0, -88.0]]).astype(np.float32)
    want = 1.0 / (1.0 + np.exp(-z.astype(np.float64)))
    got = cbm_render.sigmoid(z.copy())
    assert np.isfinite(got).all() and np.abs(got - want).max() <= 3e-7
    x = np.linspace(-80, 10, 5001, dtype=np.float32)
    out = np.empty_like(x)
    e = cbm_render.exp(x, out)
    assert e is out
    np.testing.assert_allclose(out, np.exp(x.astype(np.float64)), rtol=3e-7)


def test_residual_model_render_equals_its_formula() -> None:
    """cbm-res: per pixel the alternative it chose (the CBM, without lobe, without shadow, or a plane) plus the
    kernel residual of its width, as the einsum of the formula; the alternatives now come from one banded pass."""
    from cbm.models.cbm_residual import ResidualModel, _kernel

    rng = np.random.default_rng(6)
    m = _model(rng, tint=True)
    grid = [(0.3, 0.01), (0.3, 0.1), (0.6, 0.01)]
    choice = rng.integers(0, len(grid) + 1, (H, W)).astype(np.uint8)
    alpha = rng.normal(0, 0.05, (H, W, len(FIT), 3)).astype(np.float32) * (choice > 0)[..., None, None]
    alts = ("full", "no_lobe", "no_shadow", "trend")
    base = rng.integers(0, len(alts), (H, W)).astype(np.uint8)
    trend = rng.normal(0, 0.2, (H, W, 3, 3)).astype(np.float32)
    rm = ResidualModel(kind="cbm-res", physical=m, centers=FIT.astype(np.float32), alpha=alpha, choice=choice,
                       grid=grid, base=base, trend=trend, alternatives=alts)
    l = np.concatenate([FIT, NEW])
    feats = np.stack([np.ones(len(l)), l[:, 0], l[:, 1]], axis=1).astype(np.float32)
    options = [_reference(m, l), _reference(replace(m, specular=None), l),
               _reference(replace(m, shadow=None, ambient=None), l), np.einsum("mk,hwkc->mhwc", feats, trend)]
    want = np.choose(base[None, :, :, None], options)
    for g, (eps, _) in enumerate(grid):
        k = _kernel(l, FIT, eps)
        want += np.einsum("mn,hwnc->mhwc", k, alpha) * (choice == g + 1)[None, :, :, None]
    want = np.maximum(want, 0.0)
    _close(rm.render(l), want.astype(np.float32))
    _close(rm.render(l), want.astype(np.float32))  # cached layouts


def _residual_model(rng: np.random.Generator, space: str = "linear", response: str = "decoded", **opts: object):
    """A cbm (physics + residual) on :func:`_model` with every alternative, a choice map with pixels of no
    residual, whole bands of one kernel width (rows 0-3) and of no residual at all (rows 4-7)."""
    from cbm.models.cbm_residual import ResidualModel

    m = _model(rng, tint=True, **opts)  # type: ignore[arg-type]
    grid = [(0.3, 0.01), (0.3, 0.1), (0.6, 0.01), (1.2, 0.1)]
    choice = rng.integers(0, len(grid) + 1, (H, W)).astype(np.uint8)
    choice[:4], choice[4:8] = 3, 0
    alpha = rng.normal(0, 0.05, (H, W, len(FIT), 3)).astype(np.float32) * (choice > 0)[..., None, None]
    alts = ("full", "no_lobe", "no_shadow", "trend")
    base = rng.integers(0, len(alts), (H, W)).astype(np.uint8)
    base[:2] = 0
    trend = rng.normal(0, 0.2, (H, W, 3, 3)).astype(np.float32)
    return ResidualModel(kind="cbm", physical=m, centers=FIT.astype(np.float32), alpha=alpha, choice=choice,
                         grid=grid, base=base, trend=trend, alternatives=alts, space=space, response=response)


def test_one_pass_alternatives_are_bitwise_those_rendered_apart(monkeypatch: pytest.MonkeyPatch) -> None:
    """render_band: a visibility of exactly 1 (no_shadow) and a lobe of exactly 0 (no_lobe) per pixel give the
    alternatives' own values, bitwise, with or without an ambient term, on bands of any height."""
    monkeypatch.setattr(cbm_render, "MIN_BAND_PIXELS", 1)
    l = np.concatenate([FIT, NEW])
    for opts in (dict(), dict(ambient=True), dict(metal=True, residual=False), dict(shadow="logistic")):
        m = _model(np.random.default_rng(8), **opts)
        names = ("full", "no_lobe", "no_shadow")
        parts = cbm_render.render_parts(m, l, names)
        pick = np.random.default_rng(9).integers(0, 3, (H, W))
        pick[5:9] = 2  # rows where every pixel is without its shadow: the shadow term is not evaluated there
        want = np.choose(pick[None, :, :, None], [parts[n] for n in names])
        shadow = cbm_render.shadow_term(m, l)
        for rows in (4, H):
            got = np.full_like(want, np.nan)
            for r0 in range(0, H, rows):
                p = pick[r0:r0 + rows]
                cbm_render.render_band(m, l, r0, min(H, r0 + rows), shadow, got[:, r0:r0 + rows],
                                       no_lobe=p == 1, no_shadow=p == 2)
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize(("space", "response"), [("linear", "decoded"), ("encoded", "decoded"), ("encoded", "stored")])
def test_banded_residual_render_equals_whole_image_render(space: str, response: str,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """cbm's render in bands (alternative, residual and decoding per band) gives the whole-image path's values:
    physical_values + residual, decoded (within float32 rounding: the residual's products are BLAS products of
    other shapes); bands of one width, of no residual, and a last shorter band; one light and many."""
    from cbm.fitspace import decode

    rm = _residual_model(np.random.default_rng(6), space, response)
    l = np.concatenate([FIT, NEW])
    v = rm.physical_values(l) + rm.residual(l)
    want = decode(v) if space == "encoded" else np.maximum(v, 0.0)
    for band_pixels in (4 * W, 1 << 14):
        monkeypatch.setattr(cbm_render, "MIN_BAND_PIXELS", band_pixels)
        banded = rm._render_banded(l)
        assert banded is not None
        _close(banded, want)
        _close(rm.render(l), want)
        _close(rm.render(l[7:8]), want[7:8])
    assert rm._render_banded(l[:0]) is not None and rm.render(l[:0]).shape == (0, H, W, 3)


def test_model_render_in_chunks_equals_one_chunk() -> None:
    """Model.render: the default chunk renders all lights in one call (no copy); a small max_pixels renders them
    a few at a time into the same values; combine sums them; no lights combine to black."""
    from cbm.model import Model

    rm = _residual_model(np.random.default_rng(7))
    model = Model(rm, FIT, (H, W, 3))
    l = np.concatenate([FIT, NEW])
    one = model.render(l)
    _close(model.render(l, max_pixels=3 * H * W * 3), one)
    _close(model.render(l, combine=True, max_pixels=5 * H * W * 3), one.sum(0, keepdims=True))
    assert np.array_equal(model.render(l[:0], combine=True), np.zeros((1, H, W, 3), np.float32))
