"""From a session to a model: separation of each position's pattern stack, then the fit.

`LiveFitter` is the fit-after-capture path: the sequencer hands it each position's frames as soon as they
are complete, separation runs on a worker thread while the arm moves on, and the model is fitted right
after the last frame. `session_fit_input` is the same separation for a session already on disk; both go
through `separate_frames`, so a live fit and a later `cbm fit SESSION` see identical components.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.io.images import to_float
from cbm.separation import Separation, separate
from rig.errors import SessionError
from rig.session import SessionData, merge_exposures

Correction = Callable[[np.ndarray], np.ndarray]


def radiometric_correction(manifest: dict[str, Any]) -> Correction | None:
    """The session's recorded radiometric calibration (`rig calib linearity/flat`) as one function applied
    to every float frame before separation: camera response linearized, then dark subtracted and divided by
    the flat field. None when nothing was recorded."""
    rad = (manifest.get("calibration") or {}).get("radiometry") or {}
    resp = (rad.get("linearity") or {}).get("response")
    if not (resp or rad.get("flat") or rad.get("dark")):
        return None
    from calib.radiometry import ResponseCurve, apply_flat
    from cbm.io.images import read_image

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
    from rig.capture import rig_from_simulation
    from rig.sim.capture import lit_fraction, projector_coords
    from rig.sim.devices import SimCamera

    cam = rig_from_simulation(spec).camera
    assert isinstance(cam, SimCamera)
    scene, optics = cam.scene, cam.optics

    def lit(l: np.ndarray) -> np.ndarray:
        coords = projector_coords(scene, l, optics)
        return np.asarray([lit_fraction(scene, l, p, optics, coords) for p in patterns], np.float32)

    return lit


def separate_frames(frames: dict[str, np.ndarray], checker_ids: list[str], ambient: np.ndarray | None,
                    black_level: float | None = None, method: str = "auto",
                    correct: Correction | None = None, lit: np.ndarray | None = None) -> Separation:
    """Separate one position from its frames by pattern id (integer or float arrays)."""
    missing = [p for p in (*checker_ids, "white", "black") if p not in frames]
    if missing:
        raise SessionError(f"position is missing frames: {', '.join(missing)}")

    def f(x: np.ndarray) -> np.ndarray:
        y = to_float(x)
        return correct(y) if correct is not None else y

    stack = np.stack([f(frames[p]) for p in checker_ids])
    return separate(stack, white=f(frames["white"]), black=f(frames["black"]),
                    ambient=None if ambient is None else f(ambient), black_level=black_level, method=method,
                    lit_fraction=lit)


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
    if not session.complete:
        raise SessionError(f"{session.root}: session is incomplete; finish it with: "
                           f"rig capture --resume {session.root}")
    amb = session.ambient()
    ids = session.checker_ids()
    correct = radiometric_correction(session.manifest)
    lit_of = lit_fraction_source(session.manifest, session.plan.patterns.patterns()) if method != "maxmin" else None
    seps = []
    for pos in session.plan.positions:
        frames = session.position_frames(pos.name)
        lit = lit_of(pos.light_dir) if lit_of is not None else None
        seps.append(separate_frames(frames, ids, amb, black_level, method, correct, lit))
    return SeparatedSession(session.light_dirs, session.position_names, seps)


class LiveFitter:
    """Separates positions as they complete (on a worker thread) and fits when the capture ends."""

    def __init__(self, light_dirs: dict[str, np.ndarray], checker_ids: list[str], *, model: str = "ptm",
                 black_level: float | None = None, ambient: np.ndarray | None = None,
                 lit_of: LitFractions | None = None, fit_light_dirs: dict[str, np.ndarray] | None = None,
                 exposures: tuple[float, ...] = (1.0,)) -> None:
        self.light_dirs = light_dirs
        self.checker_ids = checker_ids
        self.model = model
        self.black_level = black_level
        self.ambient = ambient
        self.lit_of = lit_of
        self.exposures = exposures
        self.fit_light_dirs = fit_light_dirs or light_dirs  # calibrated directions, when recorded
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="separate")
        self._futures: dict[str, Future[Separation]] = {}

    def position_done(self, name: str, frames: dict[str, np.ndarray]) -> None:
        if name == "":  # the ambient (projector off) frame opens the session
            self.ambient = merge_exposures(frames, ["off"], self.exposures).get("off", self.ambient)
            return
        if name in self._futures:
            return
        merged = merge_exposures(dict(frames), [*self.checker_ids, "white", "black"], self.exposures)
        self._futures[name] = self._pool.submit(self._separate, name, merged)

    def _separate(self, name: str, frames: dict[str, np.ndarray]) -> Separation:
        lit = self.lit_of(self.light_dirs[name]) if self.lit_of is not None else None
        return separate_frames(frames, self.checker_ids, self.ambient, self.black_level, lit=lit)

    def finish(self, order: list[str], out: Path, last_frame_time: float) -> dict[str, Any]:
        """Wait for the separations, fit, save the model at `out`; returns a summary with the seconds from
        the last frame to the model on disk."""
        from cbm.fit import fit_model
        from cbm.io.modelfile import save_model

        try:
            seps = [self._futures[n].result() for n in order]
        finally:
            self._pool.shutdown(wait=True)
        ss = SeparatedSession(np.asarray([self.fit_light_dirs[n] for n in order]), order, seps)
        t_sep = time.monotonic()
        model = fit_model(ss.fit_input(), self.model)
        save_model(model, out)
        t_end = time.monotonic()
        return {**ss.summary(), "model": str(out), "model_kind": self.model,
                "separation_wait_s": round(t_sep - last_frame_time, 3),
                "ready_after_last_frame_s": round(t_end - last_frame_time, 3)}
