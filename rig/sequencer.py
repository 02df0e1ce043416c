"""The sequencer: does a plan on a rig, frame by frame, into a session.

It never knows which devices it drives. Device faults are retried a bounded number of times (after
asking the rig to recover: reconnect and return to the current position); when retries run out, or on
Ctrl-C, it stops cleanly: projector dark, arm parked, session left incomplete and resumable.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from cbm.io.session import SessionWriter
from cbm.plan import FrameSpec
from rig.devices import Rig
from rig.errors import DeviceError, RigError

log = logging.getLogger(__name__)

PositionDone = Callable[[str, dict[str, np.ndarray]], None]


class CaptureAborted(RigError):
    """The capture stopped before the end; the session is incomplete and resumable."""


@dataclass
class RetryPolicy:
    """How device faults during a capture are handled."""

    max_retries: int = 2
    recover: Callable[[Rig, DeviceError], None] | None = None  # e.g. reconnect and re-home


@dataclass
class CaptureResult:
    frames_written: int
    frames_total: int
    seconds: float
    last_frame_time: float  # time.monotonic() when the last frame was stored
    retries: int = 0
    notes: list[str] = field(default_factory=list)


def _default_recover(rig: Rig, err: DeviceError) -> None:
    for dev in (rig.arm, rig.projector, rig.camera):
        try:
            dev.close()
        finally:
            dev.connect()


class Sequencer:
    def __init__(self, rig: Rig, writer: SessionWriter, *, sleep: Callable[[float], None] = time.sleep,
                 on_position_done: PositionDone | None = None, retry: RetryPolicy | None = None,
                 progress: bool = True) -> None:
        self.rig = rig
        self.writer = writer
        self.sleep = sleep
        self.on_position_done = on_position_done
        self.retry = retry or RetryPolicy()
        self.progress = progress
        self._retries = 0
        self._shown: object = None

    def _with_retry(self, what: str, fn: Callable[[], None], reposition: tuple[float, float] | None) -> None:
        attempt = 0
        while True:
            try:
                fn()
                return
            except DeviceError as err:
                attempt += 1
                self._retries += 1
                if attempt > self.retry.max_retries:
                    raise CaptureAborted(
                        f"{what}: {err} (gave up after {self.retry.max_retries} retries)") from err
                log.warning("%s failed (%s); recovering, retry %d of %d", what, err, attempt,
                            self.retry.max_retries)
                self._shown = None  # after a fault, show the pattern again
                try:
                    (self.retry.recover or _default_recover)(self.rig, err)
                    if reposition is not None:
                        self.rig.arm.move_to(*reposition)
                except DeviceError as err2:  # a rig that cannot recover is not retried blind
                    raise CaptureAborted(f"{what}: {err}; recovery failed: {err2}") from err2

    def run(self) -> CaptureResult:
        w = self.writer
        plan = w.plan
        frames = plan.frames()
        t0 = time.monotonic()
        last = t0
        pending: dict[str, np.ndarray] = {}
        pending_amb: dict[str, np.ndarray] = {}
        current_pos: tuple[float, float] | None = None
        start = w.done
        try:
            with _progress(self.progress, len(frames), start, len(plan.positions)) as bar:
                for step, spec in plan.steps(start):
                    if step.kind == "move":
                        target = (float(step.args["azimuth"]), float(step.args["elevation"]))
                        self._with_retry(f"move to {step.args['position']}",
                                         lambda t=target: self.rig.arm.move_to(*t), None)  # type: ignore[misc]
                        current_pos = target
                        pending = self._already_captured(step.args["position"])
                    elif step.kind == "settle":
                        self.sleep(float(step.args["seconds"]))
                    elif step.kind == "capture":
                        assert spec is not None
                        img = self._capture(spec, current_pos)
                        w.write_frame(spec, img)
                        last = time.monotonic()
                        bar(spec)
                        if spec.position is None:
                            pending_amb[spec.frame_id] = img
                            if self.on_position_done is not None and spec.index == self._last_of_position(
                                    frames, spec).index:
                                self.on_position_done("", pending_amb)
                        else:
                            pending[spec.frame_id] = img
                            if spec.index == self._last_of_position(frames, spec).index:
                                if self.on_position_done is not None:
                                    self.on_position_done(spec.position.name, pending)
                                pending = {}
                    # show/flush happen inside _capture so that a retry redoes them
            w.set_status("complete")
        except KeyboardInterrupt:
            self._stop_safely()
            w.set_status("incomplete")
            raise
        except Exception:
            self._stop_safely()
            w.set_status("incomplete")
            raise
        finally:
            w.close()
        self._stop_safely()
        return CaptureResult(w.done - start, len(frames), time.monotonic() - t0, last, self._retries)

    def _capture(self, spec: FrameSpec, pos: tuple[float, float] | None) -> np.ndarray:
        out: list[np.ndarray] = []
        plan = self.writer.plan
        cam = self.rig.camera

        def once() -> None:
            if spec.exposure == plan.exposures[0] or self._shown != spec.pattern:
                self.rig.projector.show(spec.pattern)
                if plan.flush:
                    cam.flush(plan.flush)
                self._shown = spec.pattern
            if spec.bracketed:
                set_exposure = getattr(cam, "set_exposure_scale", None)
                if set_exposure is None:
                    raise CaptureAborted(f"the camera ({cam.info().driver}) cannot change its exposure; "
                                         "exposure brackets need one that can")
                set_exposure(spec.exposure)
            out.append(cam.capture(plan.average))

        self._with_retry(f"frame {spec.index} ({spec.file})", once, pos)
        return out[-1]

    def _already_captured(self, position: str) -> dict[str, np.ndarray]:
        """Frames of this position captured before a resume (read back, so the fit sees all of them)."""
        from cbm.io.images import read_image

        got: dict[str, np.ndarray] = {}
        for f in self.writer.plan.frames_of(position):
            if f.index < self.writer.done:
                got[f.frame_id] = read_image(self.writer.root / f.file)
        return got

    @staticmethod
    def _last_of_position(frames: list[FrameSpec], spec: FrameSpec) -> FrameSpec:
        i = spec.index
        while i + 1 < len(frames) and frames[i + 1].position == spec.position:
            i += 1
        return frames[i]

    def _stop_safely(self) -> None:
        for action in (self.rig.projector.dark, self.rig.arm.park):
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - stopping must try every device
                log.warning("while stopping: %s", exc)


class _progress:
    """A rich progress bar over frames (and positions), or nothing when disabled."""

    def __init__(self, enabled: bool, total: int, start: int, positions: int) -> None:
        self.enabled, self.total, self.start, self.positions = enabled, total, start, positions
        self._p: Any = None

    def __enter__(self) -> Callable[[FrameSpec], None]:
        if not self.enabled:
            return lambda spec: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                           TimeRemainingColumn(), transient=False)
        p = self._p
        p.start()
        t = p.add_task("frames", total=self.total, completed=self.start)

        def update(spec: FrameSpec) -> None:
            where = spec.position.name if spec.position is not None else "ambient"
            p.update(t, advance=1, description=f"frames [{where}]")

        return update

    def __exit__(self, *exc: object) -> None:
        if self._p is not None:
            self._p.stop()
