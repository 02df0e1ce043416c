"""Arm kinematics: offsets recovered from directions (the simulator's own implementation of the arm is the
truth), the inverse, and end to end through a simulated capture with a mirror sphere."""

from __future__ import annotations

import math

import numpy as np
import pytest

from calib.kinematics import ArmModel, fit_arm
from calib.sphere import angle_deg, calibrate_lights
from cbm.lights import hemisphere
from cbm.patterns import WHITE
from cbm.synth.scene import make_scene
from cbm.synth.sphere import ArmOffsets, MirrorSphere, Props
from rig.sim.calib_rig import calib_rig

CMD = np.array(hemisphere(20, 15, 80))
TRUE = ArmOffsets(az0_deg=1.5, el0_deg=-0.8, tilt_x_deg=0.6, tilt_y_deg=-0.4, distance_px=900.0)


def _measure(off: ArmOffsets, points: np.ndarray) -> np.ndarray:
    return np.stack([[off.light_dir(a, e, at=p) for a, e in CMD] for p in points])


def test_model_matches_the_simulators_arm_exactly():
    m = ArmModel(1.5, -0.8, 0.6, -0.4, 900.0)
    pts = np.array([[0.0, 0, 0], [-20.0, 15, 26]])
    assert np.allclose(m.light_dirs(CMD, pts), _measure(TRUE, pts), atol=1e-12)


def test_offsets_recovered_from_two_spheres_with_noise():
    pts = np.array([[-30.0, 20, 20], [35.0, -25, 15]])
    meas = _measure(TRUE, pts)
    meas = meas + np.random.default_rng(0).normal(0, np.radians(0.05), meas.shape)
    fit = fit_arm(CMD, meas, points=pts)
    m = fit.model
    assert abs(m.az0_deg - 1.5) < 0.05 and abs(m.el0_deg + 0.8) < 0.05
    assert abs(m.tilt_x_deg - 0.6) < 0.05 and abs(m.tilt_y_deg + 0.4) < 0.05
    assert abs(m.distance - 900.0) / 900.0 < 0.05
    assert fit.rms_deg < 0.1 and "distance" in fit.fitted
    assert all(math.isfinite(v) for v in fit.stderr.values())


def test_distant_fit_at_the_pivot_and_rejected_frames():
    off = ArmOffsets(2.0, 0.5, -0.3, 0.7)
    meas = _measure(off, np.zeros((1, 3)))[0]
    valid = np.ones(len(CMD), bool)
    valid[[3, 7]] = False
    meas[[3, 7]] = 0.0  # rejected frames carry zero rows
    fit = fit_arm(CMD, meas, valid=valid)
    assert math.isinf(fit.model.distance) and "distance" not in fit.fitted
    assert fit.max_deg < 1e-6
    assert np.allclose([fit.model.az0_deg, fit.model.el0_deg, fit.model.tilt_x_deg, fit.model.tilt_y_deg],
                       [2.0, 0.5, -0.3, 0.7], atol=1e-6)
    assert not fit.used[0, 3] and fit.residuals_deg[0, 3] == 0


def test_commands_for_light_directions_invert_the_model():
    m = ArmModel(1.5, -0.8, 0.6, -0.4, 900.0)
    want = m.light_dirs(CMD)
    got = m.commands(want)
    assert np.allclose(np.mod(got[:, 0] - CMD[:, 0] + 180, 360) - 180, 0, atol=1e-9)
    assert np.allclose(got[:, 1], CMD[:, 1], atol=1e-9)
    assert angle_deg(m.light_dirs(got), want).max() < 1e-9


def test_round_trip_through_dict():
    for m in (ArmModel(1, 2, 3, 4, 500.0), ArmModel(1, 2, 3, 4)):
        assert ArmModel.from_dict(m.to_dict()) == m


def test_too_few_directions_is_an_error():
    with pytest.raises(ValueError, match="too few"):
        fit_arm(CMD[:2], _measure(ArmOffsets(), np.zeros((1, 3)))[0][:2], valid=np.array([True, False]))


def test_end_to_end_sphere_capture_recovers_the_arm():
    """A simulated capture with an arm that misses its commands and two spheres in view."""
    size = (96, 96)
    scene = make_scene("matte", size, seed=2)
    spheres = (MirrorSphere((28.0, 30.0), 20.0), MirrorSphere((72.0, 70.0), 18.0))
    off = ArmOffsets(az0_deg=1.2, el0_deg=-0.7, tilt_x_deg=0.5, tilt_y_deg=0.3, distance_px=400.0)
    rig = calib_rig(scene, Props(spheres=spheres), offsets=off, seed=4)
    cmd = CMD[:14]
    frames = []
    for az, el in cmd:
        rig.arm.move_to(az, el)
        rig.projector.show(WHITE)
        frames.append(rig.camera.capture().astype(np.float32) / 65535)
    cal = calibrate_lights(frames, spheres=2, nominal=ArmModel().light_dirs(cmd))
    assert cal.ok.all(), [f.detail for f in cal.frames if not f.ok]
    pts = np.array([s.center_world(size) for s in spheres])
    # match outlines (sorted by size) to the spheres by position
    order = [int(np.argmin([np.hypot(o.cx - s.center_px[0], o.cy - s.center_px[1]) for o in cal.outlines]))
             for s in spheres]
    meas = np.stack([[f.sphere_dirs[k] for f in cal.frames] for k in order])
    fit = fit_arm(cmd, meas, points=pts)
    m = fit.model
    assert abs(m.az0_deg - 1.2) < 0.25 and abs(m.el0_deg + 0.7) < 0.25
    assert abs(m.tilt_x_deg - 0.5) < 0.25 and abs(m.tilt_y_deg - 0.3) < 0.25
    assert abs(m.distance - 400.0) / 400.0 < 0.25
    # the fitted model predicts the true direction at the sample centre better than the commands do
    true_c = np.array([off.light_dir(a, e) for a, e in cmd])
    assert angle_deg(m.light_dirs(cmd), true_c).max() < 0.3
    assert angle_deg(ArmModel().light_dirs(cmd), true_c).min() > 0.3
