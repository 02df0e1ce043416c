"""Calibration: pure estimators that turn captured frames into the quantities every fit depends on.

- `calib.sphere`: mirror-sphere outline and highlight -> light directions (orthographic or perspective).
- `calib.nearlight`: several spheres -> light positions, per-pixel directions and 1/d^2 falloff.
- `calib.kinematics`: commanded arm az/el vs measured directions -> arm offsets, and the inverse.
- `calib.radiometry`: dark frame, flat field, linearity / response curve, saturation, bracket merge,
  projector black level and ambient.
- `calib.io`: the only module that touches files.

Numerical modules use numpy/scipy (and OpenCV for contours); they never import `rig`.
"""
