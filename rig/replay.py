"""Replay devices: serve a recorded session's frames to the same sequencer that captured them.

The arm accepts only the recorded positions, the projector records what it is asked to show, and the
camera serves the recorded frame for the arm's position and the projector's pattern, in the recorded
order. Any step the recording does not have is a `ReplayError` naming it. This re-runs an old capture
through the whole pipeline (fit after capture included) and is the project's end-to-end regression harness.
"""

from __future__ import annotations

import numpy as np

from cbm.io.session import SessionData
from cbm.patterns import BLACK, Pattern
from rig.devices import DeviceInfo, Rig
from rig.errors import ReplayError


class ReplayArm:
    def __init__(self, session: SessionData) -> None:
        self._by_angles = {(round(p.azimuth % 360, 3), round(p.elevation, 3)): p.name
                           for p in session.plan.positions}
        self._pos: tuple[float, float] = (0.0, 90.0)
        self.current_name: str | None = None
        self._root = session.root

    def connect(self) -> None:
        pass

    def move_to(self, azimuth_deg: float, elevation_deg: float) -> None:
        key = (round(azimuth_deg % 360, 3), round(elevation_deg, 3))
        name = self._by_angles.get(key)
        if name is None:
            raise ReplayError(f"{self._root}: the plan moves to azimuth {azimuth_deg:g}, elevation "
                              f"{elevation_deg:g}, a position the recording does not have")
        self._pos = (azimuth_deg, elevation_deg)
        self.current_name = name

    def position(self) -> tuple[float, float]:
        return self._pos

    def park(self) -> None:
        self.current_name = None

    def info(self) -> DeviceInfo:
        return DeviceInfo("arm", "replay", f"replay of {self._root}", {})

    def close(self) -> None:
        pass


class ReplayProjector:
    def __init__(self) -> None:
        self._pattern: Pattern | None = None

    def connect(self) -> None:
        pass

    def show(self, pattern: Pattern) -> None:
        self._pattern = pattern

    def dark(self) -> None:
        self._pattern = BLACK

    def current(self) -> Pattern | None:
        return self._pattern

    def info(self) -> DeviceInfo:
        return DeviceInfo("projector", "replay", "replay projector", {})

    def close(self) -> None:
        pass


class ReplayCamera:
    """Serves recorded frames in the recorded order."""

    def __init__(self, session: SessionData, arm: ReplayArm, projector: ReplayProjector) -> None:
        self.session = session
        self.arm = arm
        self.projector = projector
        self._order = [(e["position"], e["pattern"]) for e in
                       sorted(session.entries.values(), key=lambda e: int(e["i"]))]
        self._next = 0
        self._exposure = 1.0
        self._bracketed = len(session.plan.exposures) > 1

    def connect(self) -> None:
        pass

    def flush(self, n: int) -> None:
        pass

    def set_exposure_scale(self, scale: float) -> None:
        self._exposure = float(scale)

    @property
    def bit_depth(self) -> int:
        return 16

    def skip_to(self, index: int) -> None:
        self._next = index

    def capture(self, average: int = 1) -> np.ndarray:
        pat = self.projector.current()
        where = "" if pat is not None and pat.kind == "off" else (self.arm.current_name or "")
        pid = pat.id if pat is not None else ""
        want = (where, f"{pid}_x{self._exposure:g}" if self._bracketed else pid)
        if self._next >= len(self._order):
            raise ReplayError(f"{self.session.root}: the plan asks for frame {self._next} "
                              f"(position {want[0] or 'ambient'!r}, pattern {want[1]!r}) but the recording "
                              f"has only {len(self._order)} frames")
        have = self._order[self._next]
        if have != want:
            raise ReplayError(f"{self.session.root}: the plan asks for frame {self._next} as position "
                              f"{want[0] or 'ambient'!r}, pattern {want[1]!r}; the recording has position "
                              f"{have[0] or 'ambient'!r}, pattern {have[1]!r} there")
        self._next += 1
        return self.session.raw_frame(*have)

    def info(self) -> DeviceInfo:
        return DeviceInfo("camera", "replay", f"replay of {self.session.root}", {})

    def close(self) -> None:
        pass


def replay_rig(session: SessionData) -> Rig:
    arm = ReplayArm(session)
    proj = ReplayProjector()
    return Rig(arm, proj, ReplayCamera(session, arm, proj), description=f"replay of {session.root}")
