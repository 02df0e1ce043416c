"""Near lights: light *positions* triangulated from the highlights on two or more mirror spheres, then the
per-pixel light direction and the 1/d^2 falloff over the sample.

Each sphere's highlight is a surface point X = C + r N (C the sphere's centre, N the normal at the
highlight) from which the light is seen along the reflected direction L: one ray (X, L). The light is the
point nearest to all rays in the least-squares sense, sum_i (I - L_i L_i^T)(P - X_i) = 0. Rays that are
nearly parallel (a distant light, spheres close together) do not fix P: such frames are reported, not
guessed.

World coordinates are those of the orthographic view (pixels; x right, y up, z toward the camera; origin
at the image centre on the sample plane), so an image point (u, v) on the sample is (u - W/2, -(v - H/2), 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calib.sphere import LightCalibration, SphereOutline

PARALLEL_RAYS = "parallel_rays"
TOO_FEW_SPHERES = "too_few_spheres"


@dataclass(frozen=True)
class NearLight:
    """A triangulated light position (zeros when not ok) and how well the rays meet."""

    ok: bool
    reason: str
    position: np.ndarray  # (3,)
    ray_rms: float  # rms distance of the rays to the position (world units)
    spheres_used: int


def sphere_centre(outline: SphereOutline, shape: tuple[int, int], height: float | None = None) -> np.ndarray:
    """World centre of a sphere seen in the orthographic view.

    Parameters
    ----------
    outline : SphereOutline
        The sphere's outline in the image (pixels).
    shape : (int, int)
        The image's (H, W).
    height : float, optional
        Height of the centre above the sample plane; default the radius (a sphere resting on the sample).

    Returns
    -------
    ndarray, shape (3,), float64
    """
    h, w = shape
    z = outline.radius if height is None else height
    return np.array([outline.cx - w / 2, -(outline.cy - h / 2), z], np.float64)


def highlight_point(outline: SphereOutline, uv: tuple[float, float], shape: tuple[int, int],
                    height: float | None = None) -> np.ndarray:
    """World point X = C + r N of a highlight.

    Parameters
    ----------
    outline : SphereOutline
        The sphere's outline.
    uv : (float, float)
        The highlight's image point (pixels).
    shape : (int, int)
        The image's (H, W).
    height : float, optional
        Height of the sphere's centre (see `sphere_centre`).

    Returns
    -------
    ndarray, shape (3,), float64
    """
    xy = outline.normalized(np.array([uv]))[0]
    nz = np.sqrt(max(1.0 - float(xy @ xy), 0.0))
    return sphere_centre(outline, shape, height) + outline.radius * np.array([xy[0], xy[1], nz])


def triangulate(origins: np.ndarray, dirs: np.ndarray, *, min_angle_deg: float = 0.2) -> NearLight:
    """Least-squares meeting point of rays.

    Parameters
    ----------
    origins, dirs : ndarray, shape (S, 3)
        Ray origins and directions (need not be unit); S >= 2.
    min_angle_deg : float
        Rays closer to parallel than this do not fix a point.

    Returns
    -------
    NearLight
        ``ok`` False with reason ``too_few_spheres`` (S < 2) or ``parallel_rays``; else the point and the
        rms distance of the rays to it.
    """
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(dirs, np.float64).reshape(-1, 3)
    if len(o) < 2:
        return NearLight(False, TOO_FEW_SPHERES, np.zeros(3), float("nan"), len(o))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    a = proj.sum(axis=0)
    b = (proj @ o[:, :, None]).sum(axis=0)[:, 0]
    # the smallest eigenvalue of sum(I - d d^T) is ~ sin^2 of the angle between the rays
    lam = float(np.linalg.eigvalsh(a)[0])
    if lam < np.sin(np.radians(min_angle_deg)) ** 2 / 2:
        return NearLight(False, PARALLEL_RAYS, np.zeros(3), float("nan"), len(o))
    p = np.linalg.solve(a, b)
    dist = np.linalg.norm((proj @ (p - o)[:, :, None])[:, :, 0], axis=1)
    return NearLight(True, "ok", p, float(np.sqrt(np.mean(dist**2))), len(o))


def triangulate_lights(cal: LightCalibration, shape: tuple[int, int], heights: list[float] | None = None,
                       min_angle_deg: float = 0.2) -> list[NearLight]:
    """One light position per frame of a calibration with two or more spheres (orthographic view).

    Parameters
    ----------
    cal : LightCalibration
        Sphere outlines and per-frame highlights and directions.
    shape : (int, int)
        The image's (H, W).
    heights : list of float, optional
        Height of each sphere's centre (default: each radius).
    min_angle_deg : float
        See `triangulate`.

    Returns
    -------
    list of NearLight
        One per frame, in frame order; frames with fewer than two usable highlights are not ok.
    """
    out = []
    for f in cal.frames:
        origins, dirs = [], []
        for k, (hl, o) in enumerate(zip(f.highlights, cal.outlines, strict=False)):
            if hl.ok and np.any(f.sphere_dirs[k]):
                origins.append(highlight_point(o, (hl.u, hl.v), shape, None if heights is None else heights[k]))
                dirs.append(f.sphere_dirs[k])
        if len(origins) < 2:
            out.append(NearLight(False, TOO_FEW_SPHERES if f.ok or not f.highlights else f.reason, np.zeros(3),
                                 float("nan"), len(origins)))
            continue
        out.append(triangulate(np.array(origins), np.array(dirs), min_angle_deg=min_angle_deg))
    return out


def _sample_points(shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    return np.stack([uu - w / 2, -(vv - h / 2), np.zeros_like(uu)], axis=-1)


def pixel_directions(position: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Unit direction from every sample pixel (on the plane z = 0) to a light.

    Parameters
    ----------
    position : ndarray, shape (3,)
        The light's world position.
    shape : (int, int)
        The image's (H, W).

    Returns
    -------
    ndarray, shape (H, W, 3), float32
    """
    d = np.asarray(position, np.float64)[None, None, :] - _sample_points(shape)
    return (d / np.linalg.norm(d, axis=-1, keepdims=True)).astype(np.float32)


def falloff(position: np.ndarray, shape: tuple[int, int], reference: np.ndarray | None = None) -> np.ndarray:
    """1/d^2 irradiance of a point light over the sample, relative to a reference point.

    Parameters
    ----------
    position : ndarray, shape (3,)
        The light's world position.
    shape : (int, int)
        The image's (H, W).
    reference : ndarray, shape (3,), optional
        Where the falloff is 1 (default the sample centre); it is > 1 nearer the light.

    Returns
    -------
    ndarray, shape (H, W), float32
    """
    p = np.asarray(position, np.float64)
    ref = np.zeros(3) if reference is None else np.asarray(reference, np.float64)
    d2 = ((p[None, None, :] - _sample_points(shape)) ** 2).sum(axis=-1)
    return (((p - ref) ** 2).sum() / d2).astype(np.float32)


def correct_falloff(stack: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Divide frames by each light's 1/d^2 falloff.

    The result is what a distant light of the centre's irradiance would give: what a model with one light
    direction per image expects.

    Parameters
    ----------
    stack : ndarray, shape (N, H, W, C)
    positions : ndarray, shape (N, 3)
        Each frame's light position.

    Returns
    -------
    ndarray, shape (N, H, W, C), float32

    Raises
    ------
    ValueError
        When the shapes do not match.
    """
    s = np.asarray(stack, np.float32)
    pos = np.asarray(positions, np.float64).reshape(-1, 3)
    if s.ndim != 4 or len(pos) != s.shape[0]:
        raise ValueError(f"stack {s.shape} and positions {pos.shape}: want (N, H, W, C) and (N, 3)")
    shape = (int(s.shape[1]), int(s.shape[2]))
    return np.stack([s[i] / falloff(pos[i], shape)[..., None] for i in range(len(pos))]).astype(np.float32)
