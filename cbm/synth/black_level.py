"""Pattern frames at another projector black level, made from frames rendered at one (no new renders).

A projector whose "off" pixels still emit ``b`` of an "on" one shows the texture ``b + (1 - b) * pattern``.
Light transport is linear in what the emitter sends, so with ``I(t)`` the image of texture ``t``,

    frame(b) = b * I(1) + (1 - b) * I(pattern) = b * white + (1 - b) * (frame(b0) - b0 * white) / (1 - b0)

for any black level ``b0`` the frames were rendered at (``white`` the full-white frame, ambient light left
out and added back). :class:`ReleveledScene` wraps a scene so that ``cbm.synth.capture`` draws its pattern
frames this way: a Mitsuba scene's checkerboard frames cached at one black level serve a whole black-level
sweep; white, black and projector-off frames are the scene's own.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np

from cbm.synth.capture import SimOptics, radiance


def relevel(frame: np.ndarray, white: np.ndarray, rendered_at: float, black_level: float) -> np.ndarray:
    """A pattern frame at ``black_level`` from the same pattern's frame at ``rendered_at`` and the white frame.

    Parameters
    ----------
    frame, white : (H, W, C) float
        Noise-free radiance of the pattern at black level ``rendered_at`` and of full white, no ambient light.
    rendered_at, black_level : float
        Black levels in [0, 1); ``rendered_at`` must be below 1 (a frame at 1 is white and holds no pattern).

    Returns
    -------
    (H, W, C) float32, never negative (render noise can take the pattern's estimate below zero where it is dark).

    Raises
    ------
    ValueError
        For a black level outside [0, 1) or shapes that differ.
    """
    for name, v in (("rendered_at", rendered_at), ("black_level", black_level)):
        if not 0.0 <= float(v) < 1.0:
            raise ValueError(f"{name}: expected a black level in [0, 1), got {v}")
    f, w = np.asarray(frame, np.float32), np.asarray(white, np.float32)
    if f.shape != w.shape:
        raise ValueError(f"frame {f.shape} and white {w.shape}: expected the same shape")
    b0, b = np.float32(rendered_at), np.float32(black_level)
    pattern_only = (f - b0 * w) / (np.float32(1.0) - b0)
    return np.clip(b * w + (np.float32(1.0) - b) * pattern_only, 0.0, None).astype(np.float32)


class ReleveledScene:
    """``scene`` with its pattern frames at any black level made from those at ``rendered_at``
    (:func:`relevel`); every other attribute is the scene's own.

    Parameters
    ----------
    scene
        A simulated scene (built-in or Mitsuba): what ``cbm.synth.capture.radiance`` takes.
    rendered_at : float
        The black level whose pattern frames are rendered (cached), e.g. 0.02 for the Mitsuba scenes'
        separated captures.
    """

    def __init__(self, scene: Any, rendered_at: float) -> None:
        if not 0.0 <= float(rendered_at) < 1.0:
            raise ValueError(f"rendered_at: expected a black level in [0, 1), got {rendered_at}")
        self.scene = scene
        self.rendered_at = float(rendered_at)

    def __getattr__(self, name: str) -> Any:
        if name == "scene":  # not set yet (copy, pickle): no recursion
            raise AttributeError(name)
        return getattr(self.scene, name)

    def pattern_radiance(self, l: np.ndarray, pattern: Any, optics: SimOptics) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free (H, W, 3) frame of ``pattern`` at ``optics.black_level`` and its (H, W) lit fraction
        (as ``cbm.synth.capture.radiance``)."""
        if pattern.kind in ("white", "black", "off") or float(optics.black_level) == self.rendered_at:
            return radiance(self.scene, l, pattern, optics)
        from cbm.patterns import WHITE

        dark = replace(optics, ambient=0.0)
        frame, lit = radiance(self.scene, l, pattern, replace(dark, black_level=self.rendered_at))
        white, _ = radiance(self.scene, l, WHITE, dark)
        img = relevel(frame, white, self.rendered_at, float(optics.black_level))
        if optics.ambient > 0:
            img = img + np.float32(optics.ambient) * self.scene.albedo
        return img.astype(np.float32), lit
