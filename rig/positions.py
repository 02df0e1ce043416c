"""Light positions on the hemisphere: the positions file, its validation, and a generator of well-spread sets.

File format (YAML)::

    settle_s: 0.5                  # default settle time after each move (seconds)
    positions:
      - {name: p00, azimuth: 0.0, elevation: 15.0}    # degrees
      - {name: p01, direction: [0.3, 0.2, 0.93]}      # or a (not necessarily unit) direction
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cbm.lights import ResolvedPosition, name_problem
from rig.errors import ConfigError
from rig.yamlconf import format_validation_error, parse_yaml_with_lines, read_yaml_text

MIN_POSITIONS = 6  # PTM, the smallest model, has 6 coefficients per pixel


class Position(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str | None = None
    azimuth: float | None = Field(None, description="degrees, counter-clockwise from the image's +x axis")
    elevation: float | None = Field(None, description="degrees above the sample plane, in (0, 90]")
    direction: tuple[float, float, float] | None = None
    settle_s: float | None = Field(None, ge=0, le=600)

    @field_validator("azimuth")
    @classmethod
    def _az(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("expected a finite azimuth in degrees")
        return v

    @field_validator("elevation")
    @classmethod
    def _el(cls, v: float | None) -> float | None:
        if v is not None and not (0 < v <= 90):
            raise ValueError("expected 0 < elevation <= 90 degrees")
        return v

    @model_validator(mode="after")
    def _one_form(self) -> Position:
        angles = self.azimuth is not None or self.elevation is not None
        if self.direction is not None:
            if angles:
                raise ValueError("expected either azimuth/elevation or direction, not both")
            x, y, z = self.direction
            n = math.sqrt(x * x + y * y + z * z)
            if not math.isfinite(n) or n == 0:
                raise ValueError("expected a non-zero finite direction")
            el = math.degrees(math.asin(max(-1.0, min(1.0, z / n))))
            if not (0 < el <= 90):
                raise ValueError("expected a direction above the sample plane (z > 0)")
        elif self.azimuth is None or self.elevation is None:
            raise ValueError("expected both azimuth and elevation (or a direction)")
        return self

    def az_el(self) -> tuple[float, float]:
        if self.direction is not None:
            x, y, z = self.direction
            n = math.sqrt(x * x + y * y + z * z)
            return math.degrees(math.atan2(y, x)) % 360.0, math.degrees(math.asin(z / n))
        assert self.azimuth is not None and self.elevation is not None
        return self.azimuth % 360.0, self.elevation


class PositionsFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    settle_s: float = Field(0.5, ge=0, le=600)
    positions: list[Position]


def find_positions_file(path: str | Path) -> Path:
    """`path` if it exists; else, for a bare file name, the copy shipped with the package."""
    p = Path(path)
    if p.exists():
        return p
    if p.parent == Path("."):
        shipped = resources.files("rig") / "data" / p.name
        if shipped.is_file():
            return Path(str(shipped))
    raise ConfigError(f"{p}: no such positions file (and no built-in file of that name)")


def load_positions(path: str | Path) -> list[ResolvedPosition]:
    p = find_positions_file(path)
    return parse_positions(read_yaml_text(p), str(p))


def parse_positions(text: str, name: str = "<positions>") -> list[ResolvedPosition]:
    data, lines = parse_yaml_with_lines(text, name)
    if not isinstance(data, dict):
        raise ConfigError(f"{name}:1: <top>: expected a mapping with a 'positions' list, got "
                          f"{type(data).__name__ if data is not None else 'an empty file'}")
    try:
        pf = PositionsFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, data, lines, name)) from None
    out: list[ResolvedPosition] = []
    seen: dict[str, int] = {}
    for i, pos in enumerate(pf.positions):
        line = lines.get(("positions", i), 1)
        az, el = pos.az_el()
        nm = pos.name if pos.name is not None else f"p{i:02d}"
        problem = name_problem(nm)
        if problem:
            raise ConfigError(f"{name}:{line}: positions[{i}].name: {problem}")
        if nm.lower() in seen:  # case-insensitive: P00 and p00 are one folder on macOS and Windows
            raise ConfigError(f"{name}:{line}: positions[{i}].name: duplicate of "
                              f"positions[{seen[nm.lower()]}] ({nm!r})")
        seen[nm.lower()] = i
        out.append(ResolvedPosition(index=i, name=nm, azimuth=az, elevation=el,
                                    settle_s=pos.settle_s if pos.settle_s is not None else pf.settle_s))
    dup = _first_duplicate_direction(np.array([p.light_dir for p in out]).reshape(-1, 3))
    if dup is not None:
        i, j = dup
        raise ConfigError(f"{name}:{lines.get(('positions', i), 1)}: positions[{i}]: duplicate position (same "
                          f"direction as positions[{j}])")
    if len(out) < MIN_POSITIONS:
        raise ConfigError(f"{name}:{lines.get(('positions',), 1)}: positions: expected at least "
                          f"{MIN_POSITIONS} positions (the smallest model has {MIN_POSITIONS} coefficients), "
                          f"got {len(out)}")
    return out


DUPLICATE_DEG = 0.05  # two positions closer than this are one light


def _first_duplicate_direction(dirs: np.ndarray) -> tuple[int, int] | None:
    """The first position (in file order) whose direction is within `DUPLICATE_DEG` of an earlier one, and
    that earlier one (the first such): ``(i, j)`` with j < i, or None. A k-d tree over the unit vectors
    finds the close pairs in O(N log N) (10 000 positions in milliseconds, not minutes)."""
    if len(dirs) < 2:
        return None
    from scipy.spatial import cKDTree

    chord = 2.0 * math.sin(math.radians(DUPLICATE_DEG) / 2.0)
    pairs = cKDTree(dirs).query_pairs(chord, output_type="ndarray")
    best: tuple[int, int] | None = None
    for a, b in pairs:
        j, i = (int(a), int(b)) if a < b else (int(b), int(a))
        # the chord radius is exact up to rounding; confirm with the angle the old check used
        if float(np.degrees(np.arccos(np.clip(dirs[i] @ dirs[j], -1, 1)))) >= DUPLICATE_DEG:
            continue
        if best is None or (i, j) < best:
            best = (i, j)
    return best


def light_set_warnings(positions: list[ResolvedPosition]) -> list[str]:
    """`cbm.lightcheck.light_set_warnings` for a plan's positions: said before the capture, not after it."""
    from cbm.lightcheck import light_set_warnings as check

    return check(np.array([p.light_dir for p in positions]).reshape(-1, 3), [p.name for p in positions])


def positions_yaml(pairs: list[tuple[float, float]], settle_s: float = 0.5, prefix: str = "p") -> str:
    doc = {"settle_s": settle_s,
           "positions": [{"name": f"{prefix}{i:02d}", "azimuth": az, "elevation": el}
                         for i, (az, el) in enumerate(pairs)]}
    return yaml.safe_dump(doc, sort_keys=False, default_flow_style=None)
