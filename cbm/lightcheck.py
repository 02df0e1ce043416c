"""Checks of a fit's light set and images that do not stop a fit but make its result doubtful: too few or
degenerate light directions (the fit is rank-deficient), lights below the horizon, non-finite or negative
linear pixel values. Each check returns sentences; the CLI prints them on stderr as warnings and records them
in the model's ``info["warnings"]`` (model.json).

Why these: the smallest model (PTM) has 6 coefficients per pixel in the projected light direction
``(lu, lv)``; with fewer than 6 distinct directions, or directions whose PTM design matrix has rank < 6 (all on
one elevation ring: ``lu^2 + lv^2`` is then constant), the least-squares fit is underdetermined and its
renders away from the captured lights are the solver's choice, not the surface's. Light directions spanning
fewer than 3 dimensions (all in one plane through the surface point) leave the surface normal undetermined.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

PTM_TERMS = 6
SAME_DEG = 0.5  # directions closer than this count as one light


def distinct_directions(light_dirs: np.ndarray, tol_deg: float = SAME_DEG) -> int:
    """How many directions remain when those within ``tol_deg`` of an earlier one are merged."""
    from scipy.spatial import cKDTree

    d = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    if len(d) == 0:
        return 0
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = d / np.where(n > 0, n, 1.0)
    chord = 2.0 * np.sin(np.radians(tol_deg) / 2.0)
    tree = cKDTree(d)
    merged = np.zeros(len(d), bool)
    count = 0
    for i in range(len(d)):
        if merged[i]:
            continue
        count += 1
        merged[tree.query_ball_point(d[i], chord)] = True
    return count


def light_set_warnings(light_dirs: np.ndarray, names: Sequence[str] = ()) -> list[str]:
    """Sentences about a light set (N, 3) that make a fit doubtful; empty when there is nothing to say."""
    d = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    out: list[str] = []
    if len(d) == 0:
        return ["no lights"]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = d / np.where(n > 0, n, 1.0)
    below = horizon_warning(d, names)
    if below:
        out.append(below)
    k = distinct_directions(d)
    if k < PTM_TERMS:
        out.append(f"rank-deficient light set: {k} distinct light direction{'s' if k != 1 else ''} "
                   f"({len(d)} lights) for the {PTM_TERMS} coefficients of the smallest model (PTM); the fit is "
                   "underdetermined and renders away from these lights are not measured")
    else:
        lu, lv = d[:, 0], d[:, 1]
        design = np.stack([lu * lu, lv * lv, lu * lv, lu, lv, np.ones_like(lu)], axis=1)
        r = int(np.linalg.matrix_rank(design, tol=1e-6 * max(1.0, float(np.abs(design).max()))))
        if r < PTM_TERMS:
            out.append(f"degenerate light set: the {len(d)} directions give a PTM design of rank {r} < "
                       f"{PTM_TERMS} (all at one elevation, or on one line); the fit is rank-deficient")
    if k >= 1 and int(np.linalg.matrix_rank(d, tol=1e-3)) < 3:
        out.append("degenerate light set: all light directions lie in one plane through the surface point; "
                   "the surface normal is not determined")
    return out


def horizon_warning(light_dirs: np.ndarray, names: Sequence[str] = ()) -> str | None:
    """A sentence when some lights (N, 3) are at or below the horizon (z <= 0), else None."""
    d = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    below = np.flatnonzero(d[:, 2] <= 0.0)
    if not below.size:
        return None
    first = int(below[0])
    label = names[first] if len(names) == len(d) else f"light {first}"
    n = float(np.linalg.norm(d[first])) or 1.0
    el = float(np.degrees(np.arcsin(np.clip(d[first, 2] / n, -1, 1))))
    return (f"{below.size} of {len(d)} lights below the horizon (first: {label}, elevation {el:.1f} deg): "
            "they cannot light a surface that faces the camera")


def pixel_warnings(name: str, img: np.ndarray) -> list[str]:
    """Sentences about one linear float image: non-finite values (masked in the fit) and negative values
    (no radiance is negative: a black level subtracted twice, or a bad conversion)."""
    a = np.asarray(img)
    if a.dtype.kind != "f" or a.size == 0:
        return []
    out = []
    bad = ~np.isfinite(a)
    nb = int(bad.sum())
    if nb:
        out.append(f"{name}: {nb} non-finite (NaN/inf) values; those pixels are masked")
    neg = int((a[~bad] < 0).sum()) if nb else int((a < 0).sum())
    if neg:
        low = float(np.min(np.where(bad, 0.0, a)))
        out.append(f"{name}: {neg} negative values (down to {low:.3g}); linear radiance is never negative")
    return out
