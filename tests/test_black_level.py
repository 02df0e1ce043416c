"""Pattern frames at another projector black level from frames rendered at one (``cbm.synth.black_level``):
checked against frames computed directly at that level, on a built-in scene (always) and on a tiny Mitsuba
scene (with the optional extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.patterns import PatternConfig
from cbm.synth.black_level import ReleveledScene, relevel
from cbm.synth.capture import SimOptics, radiance, separated_captures
from cbm.synth.scene import light_dir, make_scene


def test_relevel_is_the_linear_combination_of_frame_and_white():
    rng = np.random.default_rng(0)
    pattern_only = rng.uniform(0, 0.5, (3, 4, 3)).astype(np.float32)
    white = pattern_only + rng.uniform(0, 0.5, (3, 4, 3)).astype(np.float32)
    at = {b: b * white + (1 - b) * pattern_only for b in (0.0, 0.02, 0.3)}
    for b in (0.0, 0.3):
        assert np.allclose(relevel(at[0.02], white, 0.02, b), at[b], atol=1e-6)
    assert np.allclose(relevel(at[0.3], white, 0.3, 0.02), at[0.02], atol=1e-6)
    with pytest.raises(ValueError, match="black_level"):
        relevel(at[0.0], white, 0.02, 1.0)
    with pytest.raises(ValueError, match="same shape"):
        relevel(at[0.0], white[:2], 0.02, 0.1)


def test_releveled_frames_match_frames_simulated_at_that_black_level():
    s = make_scene("stone", 24, 0)
    pats = PatternConfig(square=4).patterns()[:3]
    wrapped = ReleveledScene(s, 0.02)
    assert wrapped.shape == s.shape and wrapped.height is s.height
    for l in (light_dir(30.0, 40.0), light_dir(250.0, 20.0)):
        for b, ambient in ((0.0, 0.0), (0.1, 0.0), (0.35, 0.05)):
            opt = SimOptics(black_level=b, ambient=ambient)
            for p in pats:
                want, lit_want = radiance(s, l, p, opt)
                got, lit = wrapped.pattern_radiance(l, p, opt)
                assert np.allclose(got, want, atol=2e-6), (b, p.id)
                assert np.array_equal(lit, lit_want)
        # the black level changes the frames: a test that compared a frame with itself would pass anyway
        lo, _ = radiance(s, l, pats[0], SimOptics(black_level=0.02))
        hi, _ = wrapped.pattern_radiance(l, pats[0], SimOptics(black_level=0.35))
        assert np.abs(hi - lo).mean() > 0.05 * lo.mean()


def test_separation_of_releveled_captures_is_that_of_direct_captures():
    s = make_scene("stone", 24, 0)
    dirs = np.array([light_dir(30.0, 40.0), light_dir(200.0, 60.0)])
    opt = SimOptics(black_level=0.2)
    want = separated_captures(s, dirs, seed=3, optics=opt)
    got = separated_captures(ReleveledScene(s, 0.02), dirs, seed=3, optics=opt)
    assert np.abs(got.direct - want.direct).mean() < 1e-4
    assert np.abs(got.global_ - want.global_).mean() < 1e-4
    assert np.array_equal(got.valid, want.valid)


def test_mitsuba_frames_are_linear_in_the_black_level(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    pytest.importorskip("mitsuba")
    from cbm.synth.mitsuba3 import MitsubaScene, available
    from cbm.synth.mitsuba3.meshes import height_field
    from cbm.synth.mitsuba3.scenes import Part, SceneDef, _diffuse, _rgb

    if not available():
        pytest.skip("Mitsuba has no scalar_rgb variant")
    monkeypatch.setenv("CBM_MITSUBA_CACHE", str(tmp_path / "cache"))
    size, e = 16, 16 / 2 + 16
    x = np.linspace(-e, e, 65)  # a V-groove: its walls light each other, so the frames carry global light
    h = -(e - np.abs(x))[None, :].repeat(3, 0).astype(np.float32)
    part = Part("groove", height_field(h, e), _diffuse(_rgb((0.8, 0.8, 0.8))))
    s = MitsubaScene(SceneDef("groove", size, 0, (part,), 0.6, "groove"), spp=16, frame_spp=16)
    l = light_dir(60.0, 50.0)
    pat = PatternConfig(square=4).patterns()[2]
    opt = SimOptics(black_level=0.3)
    want, _ = s.pattern_radiance(l, pat, opt)  # rendered with the texture at b = 0.3
    got, _ = ReleveledScene(s, 0.02).pattern_radiance(l, pat, opt)  # from the render at 0.02 and the white frame
    assert s.renderer.renders == 3
    lo, _ = s.pattern_radiance(l, pat, SimOptics(black_level=0.02))
    # light transport is linear in the texture: with the pattern frames' own samples, a white texture gives
    # exactly the b = 0.3 frame from the b = 0.02 one
    tex = s.pattern_texture(pat, opt, l)
    white_same = s._render(l, (np.ones_like(tex[0]), tex[1]), -1, s.frame_spp, f"pattern:{pat.id}")
    assert np.abs(relevel(lo, white_same, 0.02, 0.3) - want).max() < 1e-5
    # the white frame itself has other samples: what is left is its render noise times 0.3 - 0.02 * 0.7 / 0.98
    coef = 0.3 - 0.02 * 0.7 / 0.98
    assert np.allclose(got - want, coef * (s.full(l) - white_same), atol=1e-5)
    assert np.abs(want - lo).mean() > 0.02  # and the black level does change the frame
