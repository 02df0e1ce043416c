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
from cbm.plan import FrameSpec, Step, StepGroup
from rig.devices import ExposureControl, Rig, check_capabilities
from rig.errors import DeviceError, DeviceKind, RigError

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


# which device each step kind drives: a fault a device left unattributed is blamed on it
_STEP_DEVICE: dict[str, DeviceKind] = {"move": "arm", "show": "projector", "flush": "camera", "capture": "camera"}


class Sequencer:
    """Does a plan's steps on a rig into a session: one handler per step kind, retries per step group.

    The plan (`Plan.groups`) is the one place that says what happens and in which order, including when a
    pattern is shown again; the sequencer only dispatches each step to its device. Capabilities the plan
    needs (`Plan.requires`) are checked here, before any device is touched.

    Parameters
    ----------
    rig : Rig
        The devices, connected.
    writer : SessionWriter
        The session being written (its plan is the one done; a resumed writer starts mid-plan).
    sleep : callable, optional
        Waits the settle times (a simulated rig passes a no-op).
    on_position_done : callable, optional
        Called with the position name ("" for the ambient frames) and its frames once they are all captured.
    retry : RetryPolicy, optional
        How device faults are retried.
    progress : bool
        Show a progress bar.

    Raises
    ------
    CapabilityError
        When the rig lacks a capability the plan needs.
    """

    def __init__(self, rig: Rig, writer: SessionWriter, *, sleep: Callable[[float], None] = time.sleep,
                 on_position_done: PositionDone | None = None, retry: RetryPolicy | None = None,
                 progress: bool = True) -> None:
        check_capabilities(rig, writer.plan.requires())
        self.rig = rig
        self.writer = writer
        self.sleep = sleep
        self.on_position_done = on_position_done
        self.retry = retry or RetryPolicy()
        self.progress = progress
        self._retries = 0
        self._handlers: dict[str, Callable[[Step, FrameSpec | None], None]] = {
            "move": self._move, "settle": self._settle, "show": self._show, "flush": self._flush,
            "capture": self._capture}
        self._position: tuple[float, float] | None = None  # where the arm was last sent
        self._pending: dict[str, np.ndarray] = {}  # frames of the current position (or the ambient ones)
        self._frames: list[FrameSpec] = []
        self._bar: Callable[[FrameSpec], None] = lambda spec: None
        self._last = 0.0  # time.monotonic() when the last frame was stored

    def run(self) -> CaptureResult:
        """Do the rest of the plan (from the writer's first missing frame); the session ends complete.

        Returns
        -------
        CaptureResult

        Raises
        ------
        CaptureAborted
            When a fault outlasts its retries or recovery fails; the rig is left safe (projector dark,
            arm parked) and the session incomplete and resumable. Ctrl-C does the same and re-raises.
        """
        w = self.writer
        plan = w.plan
        self._frames = plan.frames()
        t0 = self._last = time.monotonic()
        start = w.done
        try:
            with _progress(self.progress, len(self._frames), start, len(plan.positions)) as bar:
                self._bar = bar
                for group in plan.groups(start):
                    self._run_group(group)
            w.set_status("complete")
        except BaseException:  # Ctrl-C included: leave the rig safe and the session resumable
            self._stop_safely()
            w.set_status("incomplete")
            raise
        finally:
            w.close()
        self._stop_safely()
        return CaptureResult(w.done - start, len(self._frames), time.monotonic() - t0, self._last, self._retries)

    def _run_group(self, group: StepGroup) -> None:
        """Do a group's steps; after a device fault recover the rig and do its retry steps, a bounded number
        of times."""
        steps, attempt = group.steps, 0
        while True:
            try:
                for step in steps:
                    self._do(step, group.frame)
                return
            except DeviceError as err:
                attempt += 1
                self._retries += 1
                what = group.describe()
                if attempt > self.retry.max_retries:
                    raise CaptureAborted(
                        f"{what}: {err} (gave up after {self.retry.max_retries} retries)") from err
                log.warning("%s failed (%s); recovering, retry %d of %d", what, err, attempt,
                            self.retry.max_retries)
                try:
                    (self.retry.recover or _default_recover)(self.rig, err)
                    if group.frame is not None and self._position is not None:
                        self.rig.arm.move_to(*self._position)  # back where the frame is taken
                except DeviceError as err2:  # a rig that cannot recover is not retried blind
                    raise CaptureAborted(f"{what}: {err}; recovery failed: {err2}") from err2
                steps = group.retry_steps

    def _do(self, step: Step, spec: FrameSpec | None) -> None:
        try:
            self._handlers[step.kind](step, spec)
        except DeviceError as err:
            if err.device is None and step.kind in _STEP_DEVICE:
                err.device = _STEP_DEVICE[step.kind]
            raise

    # ---- one handler per step kind
    def _move(self, step: Step, spec: FrameSpec | None) -> None:
        target = (float(step.args["azimuth"]), float(step.args["elevation"]))
        self.rig.arm.move_to(*target)
        self._position = target
        self._pending = self._already_captured(str(step.args["position"]))

    def _settle(self, step: Step, spec: FrameSpec | None) -> None:
        self.sleep(float(step.args["seconds"]))

    def _show(self, step: Step, spec: FrameSpec | None) -> None:
        assert spec is not None and spec.pattern.id == step.args["pattern"]
        self.rig.projector.show(spec.pattern)

    def _flush(self, step: Step, spec: FrameSpec | None) -> None:
        self.rig.camera.flush(int(step.args["frames"]))

    def _capture(self, step: Step, spec: FrameSpec | None) -> None:
        assert spec is not None
        cam = self.rig.camera
        if "exposure" in step.args:
            assert isinstance(cam, ExposureControl)  # checked against the plan in __init__
            cam.set_exposure_scale(float(step.args["exposure"]))
        img = cam.capture(int(step.args["average"]))
        self.writer.write_frame(spec, img)
        self._last = time.monotonic()
        self._bar(spec)
        self._pending[spec.frame_id] = img  # the ambient frames come first, before any move
        if spec.index == self._last_of_position(self._frames, spec).index:
            if self.on_position_done is not None:
                self.on_position_done(spec.position.name if spec.position is not None else "", self._pending)
            self._pending = {}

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
