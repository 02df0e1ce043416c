"""The one owner of "session -> corrected frames -> components per position".

A position's frames are linearized (the recorded camera response), dark-subtracted and divided by the flat
field (`radiometric_correction`), then separated (`separate_frames`), with the projector-camera mapping
when the rig knows it (`lit_fraction_source`). `session_components` does this for a session on disk; it
is what `cbm fit SESSION`, `cbm separate SESSION` and `rig replay` use. The live fit during capture
(`rig.fitting.LiveFitter`) calls `separate_frames` with the same correction, so all four give identical
components.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.errors import SessionError
from cbm.io.images import to_float
from cbm.io.session import SessionData
from cbm.separation import Separation, separate

Correction = Callable[[np.ndarray], np.ndarray]


def radiometric_correction(manifest: dict[str, Any]) -> Correction | None:
    """The session's recorded radiometric calibration (`rig calib linearity/flat`) as one function applied
    to every float frame before separation: camera response linearized, then dark subtracted and divided by
    the flat field. None when nothing was recorded."""
    rad = (manifest.get("calibration") or {}).get("radiometry") or {}
    resp = (rad.get("linearity") or {}).get("response")
    if not (resp or rad.get("flat") or rad.get("dark")):
        return None
    from cbm.io.images import read_image
    from cbm.radiometry import ResponseCurve, apply_flat

    curve = ResponseCurve.from_dict(resp) if resp else None
    flat = to_float(read_image(rad["flat"])) if rad.get("flat") else None
    dark = to_float(read_image(rad["dark"])) if rad.get("dark") else None

    def correct(x: np.ndarray) -> np.ndarray:
        if curve is not None:
            x = curve.linearize(x)
        return apply_flat(x, flat, dark)

    return correct


LitFractions = Callable[[np.ndarray], np.ndarray]


def lit_fraction_source(manifest: dict[str, Any], patterns: list[Any]) -> LitFractions | None:
    """The rig's projector-camera mapping, when known: light direction -> (K, H, W) lit fraction of each
    checker at each camera pixel, which lets separation use least squares instead of max/min.

    The simulated rig knows it exactly (what a real rig gets from a calibrated projector-camera homography
    per arm position); for other sessions None."""
    spec = manifest.get("simulation")
    if not spec:
        return None
    from cbm.synth.capture import lit_fraction, projector_coords
    from cbm.synth.spec import simulation_from_spec

    scene, optics = simulation_from_spec(spec)

    def lit(l: np.ndarray) -> np.ndarray:
        coords = projector_coords(scene, l, optics)
        return np.asarray([lit_fraction(scene, l, p, optics, coords) for p in patterns], np.float32)

    return lit


def corrected_frames(frames: dict[str, np.ndarray], checker_ids: list[str], ambient: np.ndarray | None,
                     correct: Correction | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """One position's frames by pattern id (integer or float arrays) as corrected float32 frames.

    Returns
    -------
    stack, white, black, ambient
        (K, H, W, C) checkerboards in `checker_ids` order, the white and black frames and the ambient frame
        (None when there is none), each through `correct` when given.
    """
    missing = [p for p in (*checker_ids, "white", "black") if p not in frames]
    if missing:
        raise SessionError(f"position is missing frames: {', '.join(missing)}")

    def f(x: np.ndarray) -> np.ndarray:
        y = to_float(x)
        return correct(y) if correct is not None else y

    stack = np.stack([f(frames[p]) for p in checker_ids])
    return stack, f(frames["white"]), f(frames["black"]), None if ambient is None else f(ambient)


def separate_frames(frames: dict[str, np.ndarray], checker_ids: list[str], ambient: np.ndarray | None,
                    black_level: float | None = None, method: str = "auto",
                    correct: Correction | None = None, lit: np.ndarray | None = None) -> Separation:
    """Separate one position from its frames by pattern id (integer or float arrays)."""
    stack, white, black, amb = corrected_frames(frames, checker_ids, ambient, correct)
    return separate(stack, white=white, black=black, ambient=amb, black_level=black_level, method=method,
                    lit_fraction=lit)


@dataclass(frozen=True)
class PositionFrames:
    """One position of a session, ready to separate: corrected float32 frames and, when known, the lit
    fraction of each checkerboard at each pixel."""

    name: str
    light_dir: np.ndarray  # (3,) calibrated when the manifest has calibrated directions, else nominal
    stack: np.ndarray  # (K, H, W, C)
    white: np.ndarray
    black: np.ndarray
    ambient: np.ndarray | None
    lit_fraction: np.ndarray | None  # (K, H, W)

    def separate(self, black_level: float | None = None, method: str = "auto") -> Separation:
        """`cbm.separation.separate` on these frames."""
        return separate(self.stack, white=self.white, black=self.black, ambient=self.ambient,
                        black_level=black_level, method=method, lit_fraction=self.lit_fraction)


class SessionFrames:
    """The corrected frames of a complete session on disk, position by position (read when asked).

    Parameters
    ----------
    session
        A complete session.
    method
        The separation method that will be used; "maxmin" needs no lit fractions.
    """

    def __init__(self, session: SessionData, method: str = "auto") -> None:
        if not session.complete:
            raise SessionError(f"{session.root}: session is incomplete; finish it with: "
                               f"rig capture --resume {session.root}")
        self.session = session
        self.correct = radiometric_correction(session.manifest)
        patterns = session.plan.patterns.patterns()
        self.lit_of = lit_fraction_source(session.manifest, patterns) if method != "maxmin" else None
        self.checker_ids = session.checker_ids()
        self.names = session.position_names
        self.light_dirs = session.light_dirs
        self._ambient: list[np.ndarray | None] = []

    def ambient(self) -> np.ndarray | None:
        """The session's ambient frame as recorded (one for the session, read once)."""
        if not self._ambient:
            self._ambient.append(self.session.ambient())
        return self._ambient[0]

    def position(self, index: int) -> PositionFrames:
        """The corrected frames of the `index`-th position of the plan."""
        pos = self.session.plan.positions[index]
        frames = self.session.position_frames(pos.name)
        stack, white, black, amb = corrected_frames(frames, self.checker_ids, self.ambient(), self.correct)
        lit = self.lit_of(pos.light_dir) if self.lit_of is not None else None
        return PositionFrames(pos.name, np.asarray(self.light_dirs[index], np.float64), stack, white, black,
                              amb, lit)


@dataclass
class SeparatedSession:
    """Per position components and the summaries of their separation."""

    light_dirs: np.ndarray
    names: list[str]
    separations: list[Separation]

    def fit_input(self) -> FitInput:
        d = np.stack([s.direct for s in self.separations])
        g = np.stack([s.global_ for s in self.separations])
        valid = np.stack([s.valid for s in self.separations])
        reasons = np.stack([s.reasons for s in self.separations])
        return FitInput(light_dirs=self.light_dirs, direct=d, global_=g, valid=valid, reasons=reasons,
                        names=tuple(self.names))

    def summary(self) -> dict[str, Any]:
        warnings = sorted({w for s in self.separations for w in s.warnings})
        masked = float(np.mean([1.0 - s.valid.mean() for s in self.separations]))
        return {"positions": len(self.names), "masked_fraction": round(masked, 5), "warnings": warnings}


def session_components(session: SessionData, black_level: float | None = None,
                       method: str = "auto") -> SeparatedSession:
    """Every position of a complete session separated from its corrected frames."""
    src = SessionFrames(session, method)
    seps = [src.position(i).separate(black_level, method) for i in range(len(src.names))]
    return SeparatedSession(src.light_dirs, src.names, seps)
