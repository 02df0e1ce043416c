"""Light positions as data: a resolved position (name, angles, unit light direction, settle time), the
type the capture plan and the session format share, and `hemisphere`, the one generator of evenly spread
light sets (capture position files, benchmarks and the simulator all draw their lights from it)."""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict

__all__ = ["ResolvedPosition", "hemisphere"]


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
