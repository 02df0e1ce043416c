"""calib depends on cbm (and numpy/scipy/OpenCV), never on rig or the serial stack; robust to bad arrays."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from calib.nearlight import falloff, pixel_directions
from calib.radiometry import black_level, merge_brackets
from calib.sphere import NO_HIGHLIGHT, SPHERE_NOT_VISIBLE, SphereNotFound, SphereOutline, calibrate_lights, find_sphere
from cbm.errors import InputError


def test_calib_does_not_import_rig_or_serial():
    code = ("import sys, calib, calib.sphere, calib.kinematics, calib.nearlight, calib.radiometry, calib.io; "
            "bad = [m for m in ('rig', 'serial') if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def test_non_finite_and_flat_inputs_do_not_crash():
    with pytest.raises(SphereNotFound):
        find_sphere(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(SphereNotFound):
        find_sphere(np.full((32, 32), np.nan, np.float32))
    nan = np.full((32, 32, 3), np.nan, np.float32)
    inf = np.full((32, 32, 3), np.inf, np.float32)
    cal = calibrate_lights([nan, inf], outlines=[SphereOutline.circle(16, 16, 8)], refine=False)
    assert [f.reason for f in cal.frames] in ([SPHERE_NOT_VISIBLE] * 2, [NO_HIGHLIGHT] * 2)
    assert np.isfinite(cal.directions).all()
    with pytest.raises(InputError):
        SphereOutline.circle(1, 2, float("nan"))
    with pytest.raises(InputError):
        black_level(np.zeros((8, 8, 3)), np.zeros((8, 8, 3)))
    with pytest.raises(InputError):
        merge_brackets(np.zeros((2, 4, 4, 3)), np.array([1.0, -1.0]))


def test_per_pixel_functions_one_pixel_equals_whole_image():
    p = np.array([12.0, -7.0, 60.0])
    d = pixel_directions(p, (9, 11))
    f = falloff(p, (9, 11))
    # pixel (row 2, col 3) is the world point (3 - 11/2, -(2 - 9/2), 0)
    x = np.array([3 - 5.5, -(2 - 4.5), 0.0])
    v = p - x
    assert np.allclose(d[2, 3], v / np.linalg.norm(v), atol=1e-6)
    assert np.isclose(f[2, 3], (p @ p) / (v @ v), rtol=1e-6)
