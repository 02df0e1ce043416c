"""Radiometry against the simulator's known black level, ambient, vignetting, exposure and clipping."""

from __future__ import annotations

import numpy as np
import pytest

from calib.radiometry import (
    ResponseCurve,
    ambient_stats,
    apply_flat,
    black_level,
    dark_frame,
    fit_response,
    flat_field,
    linearity,
    merge_brackets,
    patch_gains,
    saturation,
    saturation_per_frame,
)
from cbm.errors import InputError
from cbm.patterns import OFF, WHITE
from cbm.synth.capture import SimOptics, radiance, simulate_stack
from cbm.synth.scene import light_dir, make_scene
from cbm.synth.sphere import Props, WhitePatch, composite, sphere_frames, white_card

SIZE = (48, 48)
L = light_dir(30, 50)


@pytest.fixture(scope="module")
def scene():
    return make_scene("stone", SIZE, seed=5)


def test_black_level_and_ambient_recovered(scene):
    opt = SimOptics(black_level=0.035, ambient=0.03)
    st = simulate_stack(scene, L, [], seed=2, optics=opt)
    b, per = black_level(st.white, st.black, st.ambient)
    assert abs(b - 0.035) < 0.004 and np.all(np.abs(per - 0.035) < 0.006)
    amb = ambient_stats(st.ambient, st.white)
    true_amb = 0.03 * scene.albedo.mean()
    assert abs(amb["mean"] - true_amb) < 0.003 and 0 < amb["relative_to_white"] < 0.5


def test_flat_field_from_white_card_removes_vignetting(scene):
    props = Props(vignetting=0.3, psf_px=0.0)
    opt = SimOptics(noise=True)
    card = sphere_frames(white_card(SIZE), [L, L, L], props, optics=opt, seed=1)
    dark = dark_frame(sphere_frames(white_card(SIZE), [L, L, L], props, optics=opt, seed=1, pattern=OFF))
    flat = flat_field(card, dark)
    assert abs(float(flat[0, 0].mean()) - (1 - 0.3 * 0.96) / 1.0) < 0.03  # corner falloff
    vig = sphere_frames(scene, [L], props, optics=opt, seed=3)[0]
    plain = sphere_frames(scene, [L], Props(psf_px=0.0), optics=opt, seed=3)[0]
    corrected = apply_flat(vig, flat, dark)
    err = np.abs(corrected - plain).mean() / plain.mean()
    assert err < 0.02 and np.abs(vig - plain).mean() / plain.mean() > 0.08


def test_linearity_detects_gamma_and_passes_linear(scene):
    sig, _ = radiance(scene, L, WHITE, SimOptics())
    t = np.array([0.25, 0.5, 1.0, 1.6])
    lin = np.clip(np.stack([sig * k for k in t]), 0, 1)
    rep = linearity(lin, t)
    assert rep.linear and abs(rep.exponent - 1) < 0.01, rep
    gam = lin ** (1 / 2.2)
    rep2 = linearity(gam, t)
    assert not rep2.linear and abs(rep2.exponent - 1 / 2.2) < 0.02 and "NOT linear" in rep2.message()


def test_response_curve_recovers_a_gamma_camera(scene):
    sig, _ = radiance(scene, L, WHITE, SimOptics())
    t = np.array([0.1, 0.2, 0.4, 0.8, 1.6, 3.2])
    frames = np.clip(np.stack([sig * k for k in t]), 0, 1) ** (1 / 2.2)
    curve = fit_response(frames, t)
    v = np.linspace(0.2, 0.95, 20)
    rel = curve.linearize(v) / v**2.2
    assert np.ptp(rel) / rel.mean() < 0.06, rel  # proportional to the true inverse response
    assert ResponseCurve.from_dict(curve.to_dict()).linearize(v).tolist() == pytest.approx(
        curve.linearize(v).tolist(), rel=1e-4)
    with pytest.raises(InputError):
        ResponseCurve.from_dict({"values": [0, 0.5, 0.4], "linear": [0, 1, 2]})


def test_bracket_merge_recovers_clipped_highlights():
    sc = make_scene("glossy", SIZE, seed=1)
    l = light_dir(0, 80)
    sig, _ = radiance(sc, l, WHITE, SimOptics())
    sig = sig * (1.5 / sig.max())  # the brightest pixel at 1.5x full scale at exposure 1
    t = np.array([0.25, 1.0, 4.0])
    from cbm.synth.capture import expose

    frames = np.stack([expose(sig, SimOptics(gain=float(k)), np.random.default_rng(i)).astype(np.float32) / 65535
                       for i, k in enumerate(t)])
    assert saturation_per_frame(frames)[1] > 0 and saturation(frames[0]).fraction == 0
    merged, valid = merge_brackets(frames, t)
    assert valid.all()
    rel = np.abs(merged - sig) / np.maximum(sig, 0.02)
    assert np.median(rel) < 0.01 and rel.max() < 0.08
    # clipped in every exposure: invalid, not guessed
    _, v2 = merge_brackets(frames[1:], t[1:])
    assert not v2.all() and (~v2).sum() == (frames[1] >= 0.999).any(-1).sum()


def test_white_patch_gains_follow_the_cosine(scene):
    lights = [light_dir(0, 30), light_dir(90, 60), light_dir(200, 85)]
    patch = WhitePatch((2, 2, 10, 10))
    fr = sphere_frames(scene, lights, Props(patches=(patch,), psf_px=0.0), optics=SimOptics(noise=False))
    g = patch_gains(fr, (3, 3, 9, 9))
    want = scene.exposure * 0.95 * np.array([lt[2] for lt in lights])
    assert np.allclose(g.mean(axis=1), want, rtol=0.01)


def test_composite_patch_value(scene):
    e = np.ones(SIZE, np.float32)
    out = composite(np.zeros((*SIZE, 3), np.float32), scene, L, e, Props(patches=(WhitePatch((0, 0, 4, 4)),),
                                                                          psf_px=0.0))
    assert np.allclose(out[0, 0], scene.exposure * 0.95 * L[2])
    dark = composite(np.zeros((*SIZE, 3), np.float32), scene, L, np.zeros(SIZE, np.float32),
                     Props(patches=(WhitePatch((0, 0, 4, 4)),), psf_px=0.0))
    assert np.allclose(dark[0, 0], 0.0)
