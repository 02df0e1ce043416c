"""Light positions as data: a resolved position (name, angles, unit light direction, settle time), the
type the capture plan and the session format share, and the generators of light sets: `hemisphere`, the one
generator of evenly spread light sets (capture position files, benchmarks and the simulator all draw their
lights from it), `rings` and `random_dome`. The named fit/held-out protocols built from them are in
`cbm.heldout`."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict

__all__ = ["MIN_SEPARATION_DEG", "ResolvedPosition", "direction", "directions", "hemisphere", "random_dome", "rings"]

# held-out lights closer than this to a fit light are not held out
MIN_SEPARATION_DEG = 1.0


class ResolvedPosition(BaseModel):
    """A position as the plan uses it: a name, angles, the unit light direction and the settle time."""

    model_config = ConfigDict(frozen=True)

    index: int
    name: str
    azimuth: float
    elevation: float
    settle_s: float

    @property
    def light_dir(self) -> np.ndarray:
        az, el = math.radians(self.azimuth), math.radians(self.elevation)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def hemisphere(count: int, min_elevation: float = 15.0, max_elevation: float = 80.0,
               offset: float = 0.0) -> list[tuple[float, float]]:
    """`count` (azimuth, elevation) pairs spread evenly over the band of the hemisphere between the two
    elevations: a Fibonacci spiral, equal-area in z = sin(elevation), the golden angle between successive
    azimuths, so every light has its own elevation (no single ring) and neighbours differ in azimuth."""
    if count < 1:
        raise ValueError("count must be positive")
    if not (0 < min_elevation <= max_elevation <= 90):
        raise ValueError("need 0 < min_elevation <= max_elevation <= 90")
    z0, z1 = math.sin(math.radians(min_elevation)), math.sin(math.radians(max_elevation))
    golden = 180.0 * (3.0 - math.sqrt(5.0))
    out = []
    for i in range(count):
        z = z0 + (z1 - z0) * (i + 0.5) / count
        out.append((round((offset + i * golden) % 360.0, 3), round(math.degrees(math.asin(z)), 3)))
    return out


def direction(azimuth: float, elevation: float) -> np.ndarray:
    """The unit light direction (x right, y up, z to the camera) of an azimuth and elevation in degrees.

    Parameters
    ----------
    azimuth, elevation : float
        Degrees; azimuth from +x towards +y, elevation above the image plane.

    Returns
    -------
    (3,) float64 unit vector (numpy's trigonometry, bit for bit the simulator's ``light_dir``).
    """
    az, el = np.radians(azimuth), np.radians(elevation)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], np.float64)


def directions(angles: Sequence[tuple[float, float]]) -> np.ndarray:
    """(N, 3) unit light directions of (azimuth, elevation) pairs in degrees (see :func:`direction`)."""
    return np.array([direction(a, e) for a, e in angles], np.float64).reshape(-1, 3)


def rings(spec: Sequence[tuple[float, int, float]]) -> list[tuple[float, float]]:
    """(azimuth, elevation) pairs on rings of constant elevation.

    Parameters
    ----------
    spec : sequence of (elevation, count, first_azimuth)
        ``count`` lights evenly spaced in azimuth (360 / count apart) at ``elevation`` degrees, starting at
        ``first_azimuth``; ``(90, 1, 0)`` is the zenith.
    """
    out: list[tuple[float, float]] = []
    for el, n, off in spec:
        if n < 1 or not 0 < el <= 90:
            raise ValueError(f"ring ({el}, {n}, {off}): need count >= 1 and 0 < elevation <= 90")
        out += [(off + k * 360.0 / n, float(el)) for k in range(n)]
    return out


def random_dome(count: int, seed: int, min_elevation: float = 20.0, max_elevation: float = 75.0,
                avoid: np.ndarray | None = None, min_separation_deg: float = MIN_SEPARATION_DEG) -> np.ndarray:
    """``count`` random unit directions, uniform in solid angle between two elevations (a hand-held or
    irregular dome), from ``numpy.random.default_rng(seed)``.

    Parameters
    ----------
    count : int
    seed : int
    min_elevation, max_elevation : float
        Degrees.
    avoid : (K, 3) array, optional
        Directions to keep away from (the fit lights, for held-out ones): a draw within
        ``min_separation_deg`` of one of them is replaced by the next draw of the same generator, so the
        other draws do not change.

    Returns
    -------
    (count, 3) float64.
    """
    if count < 1:
        raise ValueError("count must be positive")
    if not (0 <= min_elevation <= max_elevation <= 90):
        raise ValueError("need 0 <= min_elevation <= max_elevation <= 90")
    rng = np.random.default_rng(seed)
    z0, z1 = np.sin(np.deg2rad(min_elevation)), np.sin(np.deg2rad(max_elevation))

    def draw(n: int) -> np.ndarray:
        az = rng.uniform(0, 2 * np.pi, n)
        z = rng.uniform(z0, z1, n)
        r = np.sqrt(1 - z * z)
        return np.stack([r * np.cos(az), r * np.sin(az), z], axis=1)

    out = draw(count)
    if avoid is None or len(avoid) == 0:
        return out
    cos_min = math.cos(math.radians(min_separation_deg))
    a = np.asarray(avoid, np.float64).reshape(-1, 3)
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    for i in range(count):
        for _ in range(1000):
            if float((a @ out[i]).max()) < cos_min:
                break
            out[i] = draw(1)[0]
        else:
            raise ValueError(f"no direction {min_separation_deg} deg away from the {len(a)} to avoid")
    return out


MAX_NAME_LENGTH = 64
_WINDOWS_RESERVED = {"con", "prn", "aux", "nul", *(f"com{i}" for i in range(10)), *(f"lpt{i}" for i in range(10))}


def name_problem(nm: str) -> str | None:
    """Why ``nm`` cannot name a position (it names the position's frame folder), or None: the one rule, for
    the positions file (`rig.positions`) and the session writer (`cbm.io.session`).

    A name is 1..64 ASCII letters, digits, '-', '_' or '.', starting with a letter, digit or '_' (not '.'
    or '-': hidden files, command-line options), and is no Windows device name (CON, NUL, COM1...)."""
    if not nm:
        return "expected a name (leave the key out for the default pNN), got ''"
    if len(nm) > MAX_NAME_LENGTH:
        return f"expected at most {MAX_NAME_LENGTH} characters (it names a folder), got {len(nm)}"
    if not nm.isascii() or not nm.replace("_", "").replace("-", "").replace(".", "").isalnum():
        return f"expected letters, digits, '-', '_' or '.', got {nm!r}"
    if not (nm[0].isalnum() or nm[0] == "_"):
        return f"expected a name starting with a letter or digit (or '_'), got {nm!r}"
    if nm.split(".")[0].lower() in _WINDOWS_RESERVED:
        return f"expected a name that is not a device name on Windows, got {nm!r}"
    return None
