"""The fit after capture: `LiveFitter` gets each position's frames from the sequencer as soon as they are
complete, separates them on a worker thread while the arm moves on, and fits right after the last frame.
Each separation is copied into its slot of the fit's stacks on that thread too, so after the last frame
only the last position's separation, the fit and the write are left (stacking 30 positions of 1024 x 1024
direct and global components is ~750 MB of copies).
Separation goes through `cbm.io.session_components.separate_frames` (the owner of session -> components),
with the session's recorded radiometric correction, so a live fit and a later `cbm fit SESSION` see
identical components.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.io.session import merge_exposures
from cbm.io.session_components import Correction, LitFractions, SeparatedSession, separate_frames
from cbm.separation import Separation
from cbm.stream import KINDS as STREAMED_KINDS
from cbm.stream import LiveBasisFit


class LiveFitter:
    """Separates positions as they complete (on a worker thread) and fits when the capture ends."""

    def __init__(self, light_dirs: dict[str, np.ndarray], checker_ids: list[str], *, model: str = "ptm",
                 black_level: float | None = None, ambient: np.ndarray | None = None,
                 lit_of: LitFractions | None = None, fit_light_dirs: dict[str, np.ndarray] | None = None,
                 exposures: tuple[float, ...] = (1.0,), correct: Correction | None = None,
                 fit_options: dict[str, Any] | None = None) -> None:
        self.light_dirs = light_dirs
        self.checker_ids = checker_ids
        self.model = model
        self.fit_options = dict(fit_options or {})  # passed to the fit (e.g. the validated fit's target)
        self.black_level = black_level
        self.ambient = ambient
        self.lit_of = lit_of
        self.exposures = exposures
        self.correct = correct  # the session's recorded radiometric correction (see radiometric_correction)
        self.separated: SeparatedSession | None = None  # the components, once finish() has run
        self.fit_light_dirs = fit_light_dirs or light_dirs  # calibrated directions, when recorded
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="separate")
        self._futures: dict[str, Future[Separation]] = {}
        self._slot = {n: i for i, n in enumerate(light_dirs)}  # plan order: a position's row in the stacks
        self._stacks: dict[str, np.ndarray] = {}  # direct, global_, valid, reasons (P, ...), made on first use
        self._filled: set[str] = set()
        self._cpu: dict[str, float] = {}  # CPU seconds of each position's work on the separation thread
        # ptm/hsh with default options: accumulated position by position on the separation thread, so the fit
        # after the last frame is that position's share, the pixels with an invalid sample and the layout
        self._live: LiveBasisFit | None = None
        if model in STREAMED_KINDS and not self.fit_options:
            live = LiveBasisFit(model, np.asarray([self.fit_light_dirs[n] for n in light_dirs], np.float64))
            self._live = live if live.usable else None

    def position_done(self, name: str, frames: dict[str, np.ndarray]) -> None:
        if name == "":  # the ambient (projector off) frame opens the session
            self.ambient = merge_exposures(frames, ["off"], self.exposures).get("off", self.ambient)
            return
        if name in self._futures:
            return
        merged = merge_exposures(dict(frames), [*self.checker_ids, "white", "black"], self.exposures)
        self._futures[name] = self._pool.submit(self._separate, name, merged)

    def _separate(self, name: str, frames: dict[str, np.ndarray]) -> Separation:
        t0 = time.thread_time()
        lit = self.lit_of(self.light_dirs[name]) if self.lit_of is not None else None
        sep = separate_frames(frames, self.checker_ids, self.ambient, self.black_level, correct=self.correct,
                              lit=lit)
        kept = self._keep(name, sep)
        self._cpu[name] = time.thread_time() - t0  # this position's separation and its share of a live fit
        return kept

    def _keep(self, name: str, sep: Separation) -> Separation:
        """Copy ``sep`` into its slot of the stacks (on the worker thread: separations run one at a time)
        and return it with its arrays as views of the stacks (the copies are not held twice)."""
        parts = {"direct": sep.direct, "global_": sep.global_, "valid": sep.valid, "reasons": sep.reasons}
        if not self._stacks:
            self._stacks = {k: np.empty((len(self._slot), *a.shape), a.dtype) for k, a in parts.items()}
        i = self._slot.get(name)
        if i is None or any(self._stacks[k].shape[1:] != a.shape or self._stacks[k].dtype != a.dtype
                            for k, a in parts.items()):
            return sep  # not a planned position, or another shape: finish() stacks the separations itself
        for k, a in parts.items():
            self._stacks[k][i] = a
        self._filled.add(name)
        if self._live is not None:
            self._live.add(i, self._stacks["direct"][i], self._stacks["global_"][i])
        return replace(sep, **{k: self._stacks[k][i] for k in parts})

    def _stacked(self, ss: SeparatedSession) -> bool:
        """Whether every position of ``ss`` is in the stacks filled while capturing, in plan order."""
        return bool(self._stacks) and self._filled == set(ss.names) and [self._slot[n] for n in ss.names] == list(
            range(len(self._slot)))

    def _fit_input(self, ss: SeparatedSession) -> FitInput:
        """The components of ``ss`` as one FitInput: the stacks filled while capturing when every position
        of ``ss`` is in them in plan order (no copy), else stacked now."""
        if self._stacked(ss):
            st = self._stacks
            return FitInput(light_dirs=ss.light_dirs, direct=st["direct"], global_=st["global_"],
                            valid=st["valid"], reasons=st["reasons"], names=tuple(ss.names))
        return ss.fit_input()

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
        t_sep, c_sep = time.monotonic(), time.process_time()
        inp = self._fit_input(ss)
        live = self._live.model(inp) if self._live is not None and self._stacked(ss) else None
        if live is not None:  # what fit_model gives, its sums made while the arm moved
            from cbm.fit import _version
            from cbm.model import Model

            info = {"fit_seconds": round(time.monotonic() - t_sep, 4), "fit_options": {},
                    "cbm_version": _version(), "separated": True, "live_accumulated": True}
            model = Model(live, np.asarray(inp.light_dirs, np.float64), inp.shape, inp.encoding, inp.names, info)
        else:
            model = fit_model(inp, self.model, **self.fit_options)
        t_fit, c_fit = time.monotonic(), time.process_time()
        save_model(model, out)
        t_end, c_end = time.monotonic(), time.process_time()
        from cbm.models.validated import summary_line

        # the work left after the last frame in CPU seconds (the wall seconds above also hold the separations
        # still queued when the machine could not keep up, and any other load): the last position's
        # separation, the fit, the write
        last = self._cpu.get(order[-1], 0.0) if order else 0.0
        return {**ss.summary(), "model": str(out), "model_kind": self.model, "choice": summary_line(model),
                "separation_wait_s": round(t_sep - last_frame_time, 3), "fit_s": round(t_fit - t_sep, 3),
                "write_s": round(t_end - t_fit, 3),
                "ready_after_last_frame_s": round(t_end - last_frame_time, 3),
                "separation_cpu_s": {"last": round(last, 3), "max": round(max(self._cpu.values(), default=0.0), 3)},
                "fit_cpu_s": round(c_fit - c_sep, 3), "write_cpu_s": round(c_end - c_fit, 3),
                "ready_cpu_s": round(last + c_end - c_sep, 3)}
