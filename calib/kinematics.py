"""Arm kinematics: how commanded azimuth/elevation map to the true light direction, fitted from a sphere
capture, and inverted to turn wanted light directions into arm commands.

Model (an azimuth turntable carrying an elevation arm, the projector at its tip):

- the turntable axis is tilted from the sample normal by the small rotation ``R = rotvec(tilt_x, tilt_y, 0)``;
- the angles read off by zero offsets: true azimuth = commanded + ``az0``, true elevation = commanded + ``el0``
  (both measured in the turntable's frame);
- the projector sits at ``distance`` from the pivot, which is at the centre of the sample plane; the light
  position is ``P = distance * R @ dir(az + az0, el + el0)`` and the direction seen from a point X is
  ``(P - X) / |P - X|``. ``distance = inf`` is a distant light (the direction is the same everywhere).

The distance is identifiable only from directions measured away from the pivot (a sphere off the sample
centre sees the light at a slightly different angle, the more so the nearer the light): it is fitted as its
inverse (0 = distant, well-conditioned) when such points are given, and left at infinity otherwise.
Units of `distance` are those of the points (pixels of the orthographic view in the simulator).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from calib.sphere import angle_deg

PARAMS = ("az0_deg", "el0_deg", "tilt_x_deg", "tilt_y_deg", "distance")


def direction(az_deg: np.ndarray, el_deg: np.ndarray) -> np.ndarray:
    """Unit vectors for azimuths and elevations (project convention: azimuth counter-clockwise from +x,
    elevation from the sample plane).

    Parameters
    ----------
    az_deg, el_deg : array_like, shape (N,)
        Degrees.

    Returns
    -------
    ndarray, shape (N, 3), float64
    """
    az, el = np.radians(np.asarray(az_deg, np.float64)), np.radians(np.asarray(el_deg, np.float64))
    return np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)


@dataclass(frozen=True)
class ArmModel:
    """The arm's offsets (see the module docstring)."""

    az0_deg: float = 0.0
    el0_deg: float = 0.0
    tilt_x_deg: float = 0.0
    tilt_y_deg: float = 0.0
    distance: float = math.inf

    def tilt(self) -> np.ndarray:
        return Rotation.from_rotvec(np.radians([self.tilt_x_deg, self.tilt_y_deg, 0.0])).as_matrix()

    def arm_dirs(self, commanded: np.ndarray) -> np.ndarray:
        """(N, 2) commanded (az, el) degrees -> (N, 3) unit vectors from the pivot to the projector."""
        c = np.asarray(commanded, np.float64).reshape(-1, 2)
        return direction(c[:, 0] + self.az0_deg, c[:, 1] + self.el0_deg) @ self.tilt().T

    def light_positions(self, commanded: np.ndarray) -> np.ndarray | None:
        """(N, 3) projector positions, or None for a distant light."""
        if not math.isfinite(self.distance):
            return None
        return self.distance * self.arm_dirs(commanded)

    def light_dirs(self, commanded: np.ndarray, at: np.ndarray | None = None) -> np.ndarray:
        """True light directions: (N, 3) at the pivot, or (S, N, 3) seen from the S points `at` (S, 3)."""
        a = self.arm_dirs(commanded)
        if at is None:
            return a
        pts = np.asarray(at, np.float64).reshape(-1, 3)
        if not math.isfinite(self.distance):
            return np.broadcast_to(a, (len(pts), *a.shape)).copy()
        d = self.distance * a[None, :, :] - pts[:, None, :]
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def commands(self, light_dirs: np.ndarray) -> np.ndarray:
        """(N, 3) wanted light directions at the sample centre -> (N, 2) arm commands (az in [0, 360), el).

        Exact: the direction at the pivot does not depend on the distance."""
        d = np.asarray(light_dirs, np.float64).reshape(-1, 3)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
        local = d @ self.tilt()  # R^T d, row-wise
        az = np.degrees(np.arctan2(local[:, 1], local[:, 0])) - self.az0_deg
        el = np.degrees(np.arcsin(np.clip(local[:, 2], -1.0, 1.0))) - self.el0_deg
        return np.stack([np.mod(az, 360.0), el], axis=1)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["distance"] = None if not math.isfinite(self.distance) else self.distance
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ArmModel:
        kw = {k: float(d[k]) for k in PARAMS if k in d and d[k] is not None}
        if d.get("distance") is None:
            kw["distance"] = math.inf
        return cls(**kw)


@dataclass(frozen=True)
class ArmFit:
    """A fitted arm model and how well it explains the measurements."""

    model: ArmModel
    residuals_deg: np.ndarray  # (S, N) angle between measured and modelled direction (0 where unused)
    used: np.ndarray  # (S, N) bool
    rms_deg: float
    max_deg: float
    stderr: dict[str, float]
    fitted: tuple[str, ...]
    notes: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict[str, Any]:
        return {"model": self.model.to_dict(), "rms_deg": round(self.rms_deg, 5), "max_deg": round(self.max_deg, 5),
                "stderr": {k: (None if not math.isfinite(v) else round(v, 6)) for k, v in self.stderr.items()},
                "fitted": list(self.fitted), "notes": list(self.notes),
                "residuals_deg": np.round(self.residuals_deg, 5).tolist(), "used": self.used.tolist()}


def fit_arm(commanded: np.ndarray, measured: np.ndarray, *, valid: np.ndarray | None = None,
            points: np.ndarray | None = None, fit_tilt: bool = True, fit_distance: bool | None = None,
            initial: ArmModel | None = None) -> ArmFit:
    """Fit the arm's offsets to measured light directions.

    Parameters
    ----------
    commanded : ndarray, shape (N, 2)
        Commanded (azimuth, elevation) in degrees.
    measured : ndarray, shape (N, 3) or (S, N, 3)
        Measured light directions, from one sphere or from S spheres at `points`.
    valid : ndarray of bool, shape (N,) or (S, N), optional
        False where a measurement was rejected.
    points : ndarray, shape (S, 3), optional
        Where each sphere sees the light (world units); default at the pivot.
    fit_tilt : bool
        Fit the turntable axis tilt (else fixed at 0).
    fit_distance : bool, optional
        Fit the projector distance; default: when `points` are away from the pivot.
    initial : ArmModel, optional
        Starting values (default: no offsets).

    Returns
    -------
    ArmFit
        The model, per-measurement residuals and standard errors.

    Raises
    ------
    ValueError
        When the shapes of `measured`, `valid` or `points` do not match `commanded`.
    """
    c = np.asarray(commanded, np.float64).reshape(-1, 2)
    m = np.asarray(measured, np.float64)
    if m.ndim == 2:
        m = m[None]
    if m.shape[1:] != (len(c), 3):
        raise ValueError(f"measured: expected ({len(c)}, 3) or (S, {len(c)}, 3), got {np.asarray(measured).shape}")
    s = m.shape[0]
    pts = np.zeros((s, 3)) if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    if len(pts) != s:
        raise ValueError(f"points: expected ({s}, 3), got {pts.shape}")
    v = np.ones((s, len(c)), bool) if valid is None else np.asarray(valid, bool).reshape(s, len(c))
    norms = np.linalg.norm(m, axis=-1)
    v = v & np.isfinite(norms) & (norms > 0.5)
    m = np.where(v[..., None], m / np.where(norms > 0, norms, 1.0)[..., None], 0.0)
    spread = float(np.linalg.norm(pts[:, :2], axis=1).max()) if s else 0.0
    if fit_distance is None:
        fit_distance = points is not None and spread > 0
    names = ["az0_deg", "el0_deg"] + (["tilt_x_deg", "tilt_y_deg"] if fit_tilt else [])
    notes: list[str] = []
    need = len(names) + (1 if fit_distance else 0)
    if int(v.sum()) * 2 < need + 1:
        raise ValueError(f"fit_arm: {int(v.sum())} usable directions are too few for {need} parameters")
    init = initial or ArmModel()
    x0 = [getattr(init, n) for n in names]
    scale = max(spread, 1.0)
    if fit_distance:
        # the inverse distance, in units of 1/spread: 0 = distant, ~0.01-1 for a real arm
        x0.append(0.0 if not math.isfinite(init.distance) else scale / init.distance)

    def model_of(x: np.ndarray) -> ArmModel:
        kw: dict[str, float] = dict(zip(names, (float(t) for t in x[: len(names)]), strict=True))
        if fit_distance:
            q = float(x[len(names)])
            kw["distance"] = scale / q if q > 1e-12 else math.inf
        return ArmModel(**kw)

    def resid(x: np.ndarray) -> np.ndarray:
        pred = model_of(x).light_dirs(c, pts)
        return (pred - m)[v].ravel()

    lb = [-np.inf] * len(names) + ([0.0] if fit_distance else [])
    ub = [np.inf] * len(names) + ([np.inf] if fit_distance else [])
    sol = least_squares(resid, np.asarray(x0, np.float64), bounds=(lb, ub), x_scale=1.0, method="trf",
                        xtol=1e-12, ftol=1e-12, gtol=1e-12)
    model = model_of(sol.x)
    pred = model.light_dirs(c, pts)
    res = np.where(v, angle_deg(pred.reshape(-1, 3), m.reshape(-1, 3)).reshape(s, len(c)), 0.0)
    used_res = res[v]
    # standard errors from the Jacobian (degrees, and the distance by the delta method)
    dof = max(sol.fun.size - sol.x.size, 1)
    s2 = float((sol.fun**2).sum() / dof)
    stderr: dict[str, float] = {}
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
        se = np.sqrt(np.clip(np.diag(cov), 0, None))
    except np.linalg.LinAlgError:
        se = np.full(sol.x.size, np.inf)
        notes.append("parameters not identifiable from these positions (singular normal equations)")
    for k, n in enumerate(names):
        stderr[n] = float(se[k])
    fitted = tuple(names)
    if fit_distance:
        q = float(sol.x[len(names)])
        stderr["distance"] = float(scale * se[len(names)] / q**2) if q > 1e-12 else math.inf
        fitted = (*fitted, "distance")
        if q <= 1e-12:
            notes.append("distance fitted as infinite (no parallax between the spheres' directions)")
    else:
        notes.append("distance not fitted (directions measured at the pivot only): distant light assumed")
    return ArmFit(model, res, v, float(np.sqrt(np.mean(used_res**2))), float(used_res.max()), stderr, fitted,
                  tuple(notes))
