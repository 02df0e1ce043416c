"""The fit after capture: `LiveFitter` gets each position's frames from the sequencer as soon as they are
complete, separates them on a worker thread while the arm moves on, and fits right after the last frame.
Separation goes through `cbm.io.session_components.separate_frames` (the owner of session -> components),
with the session's recorded radiometric correction, so a live fit and a later `cbm fit SESSION` see
identical components.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from cbm.io.session import merge_exposures
from cbm.io.session_components import Correction, LitFractions, SeparatedSession, separate_frames
from cbm.separation import Separation


class LiveFitter:
    """Separates positions as they complete (on a worker thread) and fits when the capture ends."""

    def __init__(self, light_dirs: dict[str, np.ndarray], checker_ids: list[str], *, model: str = "ptm",
                 black_level: float | None = None, ambient: np.ndarray | None = None,
                 lit_of: LitFractions | None = None, fit_light_dirs: dict[str, np.ndarray] | None = None,
                 exposures: tuple[float, ...] = (1.0,), correct: Correction | None = None) -> None:
        self.light_dirs = light_dirs
        self.checker_ids = checker_ids
        self.model = model
        self.black_level = black_level
        self.ambient = ambient
        self.lit_of = lit_of
        self.exposures = exposures
        self.correct = correct  # the session's recorded radiometric correction (see radiometric_correction)
        self.separated: SeparatedSession | None = None  # the components, once finish() has run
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
        return separate_frames(frames, self.checker_ids, self.ambient, self.black_level, correct=self.correct,
                               lit=lit)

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
        self.separated = ss
        t_sep = time.monotonic()
        model = fit_model(ss.fit_input(), self.model)
        save_model(model, out)
        t_end = time.monotonic()
        from cbm.models.validated import summary_line

        return {**ss.summary(), "model": str(out), "model_kind": self.model, "choice": summary_line(model),
                "separation_wait_s": round(t_sep - last_frame_time, 3),
                "ready_after_last_frame_s": round(t_end - last_frame_time, 3)}
