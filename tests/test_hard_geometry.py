"""Shadows where the height field breaks: a raised block with vertical walls between pixels. Every pixel's
normal points straight up, so the normals integrate to a flat field that casts no shadow; the block's cast
shadows (analytic, with each pixel's lit fraction) are seen only in the images. The shadow residual carried
between the captured lights (:class:`cbm.shadows.LightResidual`, the ``cbm`` default) must recover them at
lights that were not captured, where the height-field term alone (``cbm-height``) cannot."""

from __future__ import annotations

import numpy as np
import pytest

from cbm.data import make_fit_input
from cbm.lights import hemisphere, random_dome
from cbm.models.cbm import CONFIGS, fit_cbm
from cbm.shadows import LightResidual, fit_light_residual, residual_kernel
from cbm.synth.scene import light_dir

H = W = 24
C0, C1, STEP = 8, 16, 3.0  # the block covers columns [C0, C1) of every row and stands STEP px high


def block_visibility(l: np.ndarray) -> np.ndarray:
    """(H, W) lit fraction of each pixel's footprint [x, x + 1) under light ``l`` (exact: the block's two walls
    cast shadows of length STEP * |lx| / lz along x onto the floor)."""
    lx, lz = float(l[0]), float(l[2])
    length = STEP * abs(lx) / max(lz, 1e-9)
    x = np.arange(W, dtype=np.float64)
    lo, hi = (C0 - length, float(C0)) if lx > 0 else (float(C1), C1 + length)
    shade = np.clip(np.minimum(x + 1, hi) - np.maximum(x, lo), 0.0, 1.0)
    return np.tile((1.0 - shade).astype(np.float32), (H, 1))


def block_direct(lights: np.ndarray) -> np.ndarray:
    albedo = np.array([0.7, 0.6, 0.5], np.float32)
    d = np.stack([block_visibility(l) * np.float32(l[2]) for l in lights])
    return d[..., None] * albedo


def fit_lights() -> np.ndarray:
    return np.array([light_dir(a, e) for a, e in hemisphere(30)])


def test_residual_kernel_and_apply_are_exact_where_they_should_be():
    lf = fit_lights()
    w_el, w_az, floor = residual_kernel(lf)
    ang = np.degrees(np.arccos(np.clip(lf @ lf.T, -1, 1)))
    np.fill_diagonal(ang, np.inf)
    spacing = np.median(ang.min(1))
    assert np.degrees(w_el) == pytest.approx(0.24 * spacing, rel=1e-6)
    assert np.degrees(w_az) == pytest.approx(0.57 * spacing, rel=1e-6)
    assert 0 < floor < 0.1
    r = np.zeros((2, 3, len(lf)), np.float32)
    r[0, 0, 4] = -0.5
    res = LightResidual(r.astype(np.float16), lf.astype(np.float32), w_el, w_az, floor)
    k = res.kernel(lf[4:5])[0]
    own = k / (k.sum() + floor)
    assert k[4] == pytest.approx(1.0) and own[4] > 0.9  # mostly its own residual; the floor keeps a little back
    out = res.apply(np.ones((3, 2, 3), np.float32), np.stack([lf[4], lf[5], [0.0, 0.0, 1.0]]),
                    np.ones((len(lf), 2, 3), np.float32))
    assert out[0, 0, 0] == pytest.approx(1 - 0.5 * own[4], abs=1e-3)
    # elsewhere in the image nothing; at the neighbouring captured light and at the zenith (far) almost nothing
    assert out[0, 1:].min() == 1.0 and out[0, 0, 1:].min() == 1.0
    assert out[1, 0, 0] > 0.99 and out[2, 0, 0] == pytest.approx(1.0, abs=1e-3)
    # narrower in elevation than in azimuth: 3 deg up weighs less than 3 deg around
    az, el = np.degrees(np.arctan2(lf[4, 1], lf[4, 0])), np.degrees(np.arcsin(lf[4, 2]))
    up, around = res.kernel(np.stack([light_dir(az, el + 3), light_dir(az + 3 / np.cos(np.radians(el)), el)]))[:, 4]
    assert up < 0.9 * around
    # the gate: where the model's own visibility changed since the captured light, its residual is not carried
    up_res = LightResidual(-res.residual, res.light_dirs, w_el, w_az, floor)  # +0.5 at light 4
    dark = np.zeros((1, 2, 3), np.float32)
    same = up_res.apply(dark, lf[4:5], np.zeros((len(lf), 2, 3), np.float32))[0, 0, 0]
    moved = up_res.apply(dark, lf[4:5], np.ones((len(lf), 2, 3), np.float32))[0, 0, 0]
    assert same == pytest.approx(0.5 * own[4], abs=1e-3) and moved < 0.3 * same
    assert res.n_coefficients == len(lf)
    # samples without weight say nothing: residual 0
    t = np.zeros((len(lf), 6), np.float32)
    fr = fit_light_residual(t, np.ones_like(t), np.zeros_like(t), lf, (2, 3))
    assert fr.residual.shape == (2, 3, len(lf)) and not fr.residual.any()


def test_block_shadows_at_unseen_lights_recovered_by_the_residual_not_by_the_height_field():
    lf = fit_lights()
    lh = random_dome(12, 5, avoid=lf)
    inp = make_fit_input(lf, block_direct(lf), np.zeros((len(lf), H, W, 3), np.float32))
    truth = block_direct(lh)
    vis_true = np.stack([block_visibility(l) for l in lh])
    assert (vis_true < 0.5).mean() > 0.08  # the held-out lights see real cast shadows
    errs = {}
    for name in ("cbm-height", "cbm-phys"):
        m = fit_cbm(inp, CONFIGS[name], kind=name)
        pred = m.render_direct(lh)
        assert np.isfinite(pred).all()
        errs[name] = float(np.sqrt(((pred - truth) ** 2).mean()))
        errs[name + " vis"] = float(np.abs(m.shadow_mask(lh) - vis_true).mean())
    # the flat field cannot cast the block's shadows; the residual carries them from the nearby captured lights
    assert errs["cbm-height vis"] > 0.05
    assert errs["cbm-phys vis"] < 0.45 * errs["cbm-height vis"]
    assert errs["cbm-phys"] < 0.6 * errs["cbm-height"]


def test_residual_survives_the_model_file_and_a_tiled_fit(tmp_path):
    from cbm.fit import fit_model
    from cbm.io.modelfile import load_model, save_model

    lf = fit_lights()
    lh = random_dome(4, 2, avoid=lf)
    inp = make_fit_input(lf, block_direct(lf), np.zeros((len(lf), H, W, 3), np.float32))
    whole = fit_model(inp, "cbm-phys")
    assert whole.fitted.shadow_residual is not None
    assert whole.meta["coefficient_breakdown"]["shadow_residual"] == len(lf)
    back = load_model(save_model(whole, tmp_path / "m"))
    np.testing.assert_allclose(back.render(lh, encoded=False), whole.render(lh, encoded=False), atol=1e-6)
    tiled = fit_model(inp, "cbm-phys", tile_pixels=8 * W)
    np.testing.assert_allclose(tiled.render(lh, encoded=False), whole.render(lh, encoded=False), atol=2e-3)
