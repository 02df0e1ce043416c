"""Device interfaces. Real drivers, simulated devices and replay devices all satisfy these Protocols,
so the sequencer never knows which it drives.

Conventions: angles in degrees; azimuth counter-clockwise from the image's +x axis, elevation from the
sample plane (90 = straight above). Light directions are unit vectors (x right, y up, z toward the camera).
Images are numpy arrays (H, W, C), integer (uint8/uint16) as the camera delivers them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from cbm.patterns import Pattern


@dataclass(frozen=True)
class DeviceInfo:
    """What a device reports about itself (for `rig check` and the session manifest)."""

    kind: str  # "arm" | "camera" | "projector"
    driver: str
    identity: str
    settings: dict[str, object]


@runtime_checkable
class Arm(Protocol):
    """Moves the light (projector) to an azimuth/elevation on the hemisphere."""

    def connect(self) -> None: ...
    def move_to(self, azimuth_deg: float, elevation_deg: float) -> None:
        """Absolute move; returns once motion is complete (settling is the sequencer's job)."""
    def position(self) -> tuple[float, float]:
        """Current (azimuth_deg, elevation_deg)."""
    def park(self) -> None: ...
    def info(self) -> DeviceInfo: ...
    def close(self) -> None: ...


@runtime_checkable
class Projector(Protocol):
    """Shows a pattern over the sample."""

    def connect(self) -> None: ...
    def show(self, pattern: Pattern) -> None: ...
    def dark(self) -> None:
        """Show full black (the projector still leaks its black level)."""
    def current(self) -> Pattern | None: ...
    def info(self) -> DeviceInfo: ...
    def close(self) -> None: ...


@runtime_checkable
class Camera(Protocol):
    """Delivers linear frames of the sample."""

    def connect(self) -> None: ...
    def flush(self, n: int) -> None:
        """Discard n frames (stale frames queued before the last pattern change)."""
    def capture(self, average: int = 1) -> np.ndarray:
        """One frame (H, W, C), the mean of `average` exposures, in the camera's integer dtype."""
    @property
    def bit_depth(self) -> int: ...
    def info(self) -> DeviceInfo: ...
    def close(self) -> None: ...


@dataclass(frozen=True)
class Rig:
    """The three devices of a rig, plus a human-readable description of where they came from."""

    arm: Arm
    projector: Projector
    camera: Camera
    description: str = ""

    def connect(self) -> None:
        for dev in (self.arm, self.projector, self.camera):
            dev.connect()

    def close(self) -> None:
        for dev in (self.projector, self.arm, self.camera):
            dev.close()
