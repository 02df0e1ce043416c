"""Near-light positions from two spheres, per-pixel directions and falloff, against simulated point lights."""

from __future__ import annotations

import numpy as np

from calib.nearlight import PARALLEL_RAYS, correct_falloff, falloff, pixel_directions, triangulate, triangulate_lights
from calib.sphere import angle_deg, calibrate_lights
from cbm.synth.scene import light_dir, make_scene
from cbm.synth.sphere import MirrorSphere, Props, sphere_frames

SIZE = (96, 96)


def test_triangulate_exact_rays_and_parallel_rays():
    p = np.array([10.0, -20.0, 150.0])
    o = np.array([[-30.0, 10, 5], [30.0, -25, 8], [0.0, 30, 2]])
    d = p - o
    got = triangulate(o, d)
    assert got.ok and np.allclose(got.position, p) and got.ray_rms < 1e-9
    par = triangulate(o[:2], np.array([[0, 0, 1.0], [0, 1e-5, 1.0]]))
    assert not par.ok and par.reason == PARALLEL_RAYS and np.all(par.position == 0)


def test_light_positions_from_two_spheres_in_simulated_frames():
    scene = make_scene("matte", SIZE, seed=1)
    spheres = (MirrorSphere((26.0, 28.0), 20.0), MirrorSphere((72.0, 70.0), 20.0))
    positions = np.array([250 * light_dir(a, e) for a, e in [(20, 40), (140, 55), (250, 35), (300, 70)]])
    fr = sphere_frames(scene, positions / np.linalg.norm(positions, axis=1, keepdims=True),
                       Props(spheres=spheres), light_positions=list(positions))
    cal = calibrate_lights(list(fr), spheres=2)
    assert cal.ok.all()
    lights = triangulate_lights(cal, SIZE)
    assert all(nl.ok for nl in lights)
    got = np.array([nl.position for nl in lights])
    err = np.linalg.norm(got - positions, axis=1) / 250
    assert err.max() < 0.05, err
    # per-pixel directions from the triangulated light vs the true ones, over the whole sample
    for g, t in zip(got, positions, strict=True):
        e = angle_deg(pixel_directions(g, SIZE).reshape(-1, 3), pixel_directions(t, SIZE).reshape(-1, 3))
        assert e.max() < 0.6


def test_falloff_is_inverse_square_and_correction_flattens_it():
    p = np.array([0.0, 0.0, 100.0])
    f = falloff(p, SIZE)
    h, w = SIZE
    assert np.isclose(f[h // 2, w // 2], 1.0)
    # a pixel 100 px right of the foot point is at distance 100*sqrt(2)... inside the image: 40 px
    assert np.isclose(f[h // 2, w // 2 + 40], 100**2 / (100**2 + 40**2), rtol=1e-5)
    lit = np.ones((1, h, w, 3), np.float32) * f[None, ..., None]
    assert np.allclose(correct_falloff(lit, p[None]), 1.0, atol=1e-6)
    d = pixel_directions(p, SIZE)
    assert np.allclose(d[h // 2, w // 2], [0, 0, 1]) and np.allclose(np.linalg.norm(d, axis=-1), 1, atol=1e-6)
