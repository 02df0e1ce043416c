"""Projector patterns as plain data. A `Pattern` knows how to draw itself at any projector resolution,
so the same plan drives a simulated projector, a framebuffer or a replay."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

PatternKind = Literal["checker", "white", "black", "off"]


@dataclass(frozen=True)
class Pattern:
    """One projected image.

    kind: "checker" (square `square` px, shifted by (shift_x, shift_y) px), "white", "black" (the projector
    on but showing black: it still leaks its black level b) or "off" (no light at all: the ambient frame).
    """

    id: str
    kind: PatternKind
    square: int = 0
    shift_x: int = 0
    shift_y: int = 0

    @property
    def lit_fraction(self) -> float:
        """Fraction of projector pixels that are on (the 'a' of Nayar et al.)."""
        return {"checker": 0.5, "white": 1.0, "black": 0.0, "off": 0.0}[self.kind]

    def image(self, width: int, height: int) -> np.ndarray:
        """The pattern as a (height, width) uint8 image, 255 = on."""
        return _draw(self, width, height)


@lru_cache(maxsize=64)
def _draw(p: Pattern, width: int, height: int) -> np.ndarray:
    if p.kind == "checker":
        x = (np.arange(width) + p.shift_x) // p.square
        y = (np.arange(height) + p.shift_y) // p.square
        img = (((x[None, :] + y[:, None]) % 2) == 0).astype(np.uint8) * 255
    elif p.kind == "white":
        img = np.full((height, width), 255, np.uint8)
    else:
        img = np.zeros((height, width), np.uint8)
    img.setflags(write=False)
    return img


WHITE = Pattern("white", "white")
BLACK = Pattern("black", "black")
OFF = Pattern("off", "off")


class PatternConfig(BaseModel):
    """The shifted checkerboards of a capture.

    Shifts cover dx over [0, square) and dy over [0, 2*square) (the checker's full period in y), in steps of
    `step` px, so every projector pixel is fully lit and fully dark at least once and lies near a square's
    centre in some pattern (which survives blur).
    """

    model_config = ConfigDict(extra="forbid")

    square: int = Field(8, ge=2, le=256, description="checker square size in projector pixels")
    step: int | None = Field(None, ge=1, description="shift step in px (default square/2)")

    @model_validator(mode="after")
    def _check(self) -> PatternConfig:
        step = self.step_px
        if step > self.square:
            raise ValueError(f"step {step} must not exceed the square size {self.square}")
        if len(self.patterns()) < 8:
            raise ValueError(f"square {self.square} with step {step} gives fewer than 8 patterns; use a smaller step")
        return self

    @property
    def step_px(self) -> int:
        return self.step if self.step is not None else max(1, self.square // 2)

    def patterns(self) -> list[Pattern]:
        s, st = self.square, self.step_px
        out: list[Pattern] = []
        for dy in range(0, 2 * s, st):
            for dx in range(0, s, st):
                out.append(Pattern(f"checker_{len(out):02d}", "checker", s, dx, dy))
        return out
