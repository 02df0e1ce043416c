"""Device interfaces. Real drivers, simulated devices and replay devices all satisfy these Protocols,
so the sequencer never knows which it drives.

Conventions: angles in degrees; azimuth counter-clockwise from the image's +x axis, elevation from the
sample plane (90 = straight above). Light directions are unit vectors (x right, y up, z toward the camera).
Images are numpy arrays (H, W, C), integer (uint8/uint16) as the camera delivers them.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from cbm.patterns import Pattern
from rig.errors import CapabilityError

log = logging.getLogger(__name__)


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


@runtime_checkable
class ExposureControl(Protocol):
    """A camera that can change its exposure between frames (exposure brackets need one)."""

    def set_exposure_scale(self, scale: float) -> None:
        """Exposure `scale` times the configured one, in effect from the next frame."""


@runtime_checkable
class ConfiguredCapabilities(Protocol):
    """A device whose capabilities depend on its configuration (a V4L2 camera changes its exposure only
    when a manual exposure is configured): `check_capabilities` asks it besides checking its type."""

    def missing_capability(self, name: str) -> str | None:
        """Why the device, as configured, lacks capability `name`; None when it has it."""


@runtime_checkable
class SettingsReadback(Protocol):
    """A device that reads its settings back after connecting and lists what differs from its config
    (`rig check` shows them)."""

    mismatches: list[str]


# capability name (as a plan states its needs, `Plan.requires()`) -> (device, Protocol, why a plan needs it)
CAPABILITIES: dict[str, tuple[str, type, str]] = {
    "exposure_control": ("camera", ExposureControl, "exposure brackets change the exposure between frames"),
}


def check_capabilities(rig: Rig, needs: Iterable[str]) -> None:
    """Raise `CapabilityError` unless the rig's devices satisfy every capability in `needs`.

    Parameters
    ----------
    rig : Rig
        The rig the plan will run on (connected or not: only types are checked, no I/O happens).
    needs : iterable of str
        Capability names, keys of `CAPABILITIES` (what `Plan.requires()` returns).

    Raises
    ------
    CapabilityError
        Naming the device, its driver class and the capability it lacks (by type, or as configured:
        `ConfiguredCapabilities`), before anything moves.
    """
    for name in needs:
        if name not in CAPABILITIES:
            raise ValueError(f"unknown capability {name!r}; expected one of {', '.join(CAPABILITIES)}")
        kind, proto, why = CAPABILITIES[name]
        dev = getattr(rig, kind)
        if not isinstance(dev, proto):
            raise CapabilityError(f"the {kind} ({type(dev).__name__}) has no {name.replace('_', ' ')}, "
                                  f"which the plan needs ({why})")
        if isinstance(dev, ConfiguredCapabilities) and (reason := dev.missing_capability(name)) is not None:
            raise CapabilityError(f"the {kind} ({type(dev).__name__}) has no {name.replace('_', ' ')} as "
                                  f"configured ({reason}), which the plan needs ({why})")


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
        """Close every device (projector, arm, camera), even when one of them raises.

        Each close runs as an `ExitStack` callback, so a failing or interrupted close (Ctrl-C included)
        cannot leave the others open (the arm's port above all). Once all were closed, the first error
        is raised; later ones are logged and added to it as notes.
        """
        errors: list[Exception] = []
        with ExitStack() as stack:
            for dev in (self.camera, self.arm, self.projector):  # callbacks run last in, first out
                stack.callback(_close_noting, dev, errors)
        if errors:
            for later in errors[1:]:
                log.warning("while closing the rig: %s", later)
                errors[0].add_note(f"also while closing the rig: {later}")
            raise errors[0]


def _close_noting(dev: Arm | Projector | Camera, errors: list[Exception]) -> None:
    try:
        dev.close()
    except Exception as exc:  # noqa: BLE001 - kept, and raised once every device was closed
        errors.append(exc)
