"""Mirror-sphere light calibration against the simulator's known sphere and light directions."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from calib.sphere import (
    NO_HIGHLIGHT,
    NO_SPHERE,
    OK,
    SEVERAL_HIGHLIGHTS,
    SPHERE_NOT_VISIBLE,
    UNREADABLE,
    Intrinsics,
    SphereOutline,
    angle_deg,
    calibrate_lights,
    find_sphere,
    reflect,
    summary_image,
)
from cbm.lights import hemisphere
from cbm.patterns import OFF
from cbm.synth.capture import SimOptics
from cbm.synth.scene import light_dir, make_scene
from cbm.synth.sphere import MirrorSphere, PinholeView, Props, composite, sphere_frames

SIZE = (96, 96)
SPHERE = MirrorSphere((45.4, 50.7), 26.3)
LIGHTS = np.array([light_dir(a, e) for a, e in hemisphere(10, 15, 80)])


@pytest.fixture(scope="module")
def scene():
    return make_scene("stone", SIZE, seed=3)


@pytest.fixture(scope="module")
def frames(scene):
    return sphere_frames(scene, LIGHTS, Props(spheres=(SPHERE,)), seed=1)


def test_outline_found_automatically_to_a_tenth_of_a_pixel(frames):
    o = find_sphere(summary_image(list(frames)))
    assert o.kind == "circle"
    assert abs(o.cx - 45.4) < 0.1 and abs(o.cy - 50.7) < 0.1
    assert abs(o.radius - 26.3) < 0.1


def test_directions_within_half_a_degree_at_default_noise(frames):
    cal = calibrate_lights(list(frames), nominal=LIGHTS)
    assert cal.ok.all(), [f.detail for f in cal.frames if not f.ok]
    err = angle_deg(cal.directions, LIGHTS)
    assert err.max() < 0.5, err
    assert all(f.reason == OK and f.nominal_error_deg is not None for f in cal.frames)


def test_manual_outline_overrides_the_search(frames):
    true = SphereOutline.circle(45.4, 50.7, 26.3)
    cal = calibrate_lights(list(frames), outlines=[true], refine=False)
    assert cal.outlines[0] is true
    assert angle_deg(cal.directions, LIGHTS).max() < 0.2
    # a wrong manual outline (2 px off) gives wrong directions unless refined
    off = SphereOutline.circle(47.4, 50.7, 26.3)
    assert angle_deg(calibrate_lights(list(frames), outlines=[off], refine=False).directions,
                     LIGHTS).max() > 2.0
    assert angle_deg(calibrate_lights(list(frames), outlines=[off]).directions, LIGHTS).max() < 0.5


def test_reflection_orthographic_formula_and_batch_equals_single():
    o = SphereOutline.circle(10.0, 20.0, 5.0)
    # highlight at the centre: light toward the camera; at (x, y) = (sin 22.5, 0): light at 45 degrees
    uv = np.array([[10.0, 20.0], [10.0 + 5 * np.sin(np.radians(22.5)), 20.0], [10.0, 15.0 - 1e-9]])
    l, inside = reflect(o, uv)
    assert np.allclose(l[0], [0, 0, 1])
    assert np.allclose(l[1], [np.sin(np.radians(45)), 0, np.cos(np.radians(45))])
    assert not inside[2] and np.all(l[2] == 0)
    for k in range(2):
        assert np.allclose(reflect(o, uv[k : k + 1])[0][0], l[k])
    # y is up: a highlight above the centre (smaller row) is a light from +y
    assert reflect(o, np.array([[10.0, 17.0]]))[0][0, 1] > 0


def test_bad_frames_get_reasons_not_a_crash(scene, frames):
    blocked = replace(SPHERE, light_radiance=0.0)  # the sample is lit, the sphere shows no highlight
    missing = sphere_frames(scene, LIGHTS[1:2], Props(spheres=(blocked,)))[0]
    dark = sphere_frames(scene, LIGHTS[:1], Props(spheres=(SPHERE,)), pattern=OFF)[0]
    nan = frames[2].copy()
    nan[0:5, 0:5] = np.nan
    two = np.maximum(frames[3], frames[6])  # two lights at once: two highlights
    fl = [frames[0], missing, nan, two, None, dark, *frames[6:]]
    cal = calibrate_lights(fl)
    reasons = [f.reason for f in cal.frames]
    assert reasons[1] == NO_HIGHLIGHT
    assert reasons[2] == OK
    assert reasons[3] == SEVERAL_HIGHLIGHTS
    assert reasons[4] == UNREADABLE
    assert reasons[5] == SPHERE_NOT_VISIBLE  # projector off, no ambient: a black frame
    assert all(r == OK for i, r in enumerate(reasons) if i not in (1, 3, 4, 5))
    assert all(cal.frames[i].detail for i in (1, 3, 4, 5))
    assert np.all(cal.directions[[1, 3, 4, 5]] == 0) and np.isfinite(cal.directions).all()
    assert angle_deg(cal.directions[cal.ok], LIGHTS[cal.ok]).max() < 0.5


def test_no_sphere_in_view_rejects_every_frame(scene):
    plain = sphere_frames(scene, LIGHTS[:4], Props())
    cal = calibrate_lights(list(plain))
    assert cal.outlines == () and cal.outline_error
    assert [f.reason for f in cal.frames] == [NO_SPHERE] * 4


def test_perspective_correction_with_intrinsics(scene):
    view = PinholeView(focal_px=110.0, distance_px=140.0)
    sph = MirrorSphere((28.0, 30.0), 20.0)  # off-axis, close to the camera: visibly elliptical
    props = Props(spheres=(sph,), view=view)
    fr = sphere_frames(scene, LIGHTS, props, optics=SimOptics(noise=False))
    k = Intrinsics(*view.intrinsics(SIZE))
    # the true direction the sphere sees is that of the distant light: compare to LIGHTS
    with_k = calibrate_lights(list(fr), intrinsics=k)
    without = calibrate_lights(list(fr))
    assert with_k.ok.all()
    e_k = angle_deg(with_k.directions, LIGHTS)
    e_0 = angle_deg(without.directions[without.ok], LIGHTS[without.ok])
    assert e_k.max() < 0.6, e_k
    assert e_0.mean() > 3 * e_k.mean()


def test_two_spheres_give_a_spread_and_agree(scene):
    s2 = MirrorSphere((80.0, 15.0), 12.5)
    fr = sphere_frames(scene, LIGHTS[:5], Props(spheres=(SPHERE, s2)))
    cal = calibrate_lights(list(fr), spheres=2)
    assert len(cal.outlines) == 2 and cal.ok.all()
    assert angle_deg(cal.directions, LIGHTS[:5]).max() < 0.5
    assert all(0 <= f.spread_deg < 0.8 for f in cal.frames)


def test_composite_keeps_the_scene_outside_the_sphere(scene):
    l = LIGHTS[0]
    base = scene.full(l)
    out = composite(base, scene, l, np.ones(SIZE, np.float32), Props(spheres=(SPHERE,), psf_px=0.0))
    far = np.ones(SIZE, bool)
    yy, xx = np.mgrid[0 : SIZE[0], 0 : SIZE[1]]
    far &= np.hypot(xx - 45.4, yy - 50.7) > 26.3 + 2
    assert np.allclose(out[far], base[far])
    assert out[50, 45].max() < 0.05  # the dark mirror, not the scene
