"""Typed errors of the rig. Every error carries enough context to print one line a user can act on."""

from __future__ import annotations

from typing import Literal

from cbm.errors import SessionError  # the session format lives in cbm.io.session

__all__ = ["CapabilityError", "ConfigError", "DeviceError", "DeviceKind", "DeviceTimeout", "LimitError",
           "ProtocolError", "ReplayError", "RigError", "SessionError"]


class RigError(Exception):
    """Base of all rig errors."""


class ConfigError(RigError):
    """A config or positions file is invalid. The message names file, line and field."""


class CapabilityError(ConfigError):
    """The plan needs a device capability (e.g. exposure control) that the rig's device lacks."""


DeviceKind = Literal["arm", "camera", "projector"]


class DeviceError(RigError):
    """A device failed.

    Parameters
    ----------
    message : str
        One line a user can act on.
    device : {"arm", "camera", "projector"}, optional
        Which device failed. Drivers set it; the sequencer fills it in from the step that failed when a
        device left it unset. Fault recovery chooses what to reopen from it.
    command, reply : str, optional
        The command that was sent and the reply, when there was one.
    """

    def __init__(self, message: str, *, device: DeviceKind | None = None, command: str | None = None,
                 reply: str | None = None) -> None:
        super().__init__(message)
        self.device: DeviceKind | None = device
        self.command = command
        self.reply = reply


class DeviceTimeout(DeviceError):
    """A device did not answer in time."""


class ProtocolError(DeviceError):
    """A device answered something the protocol does not allow."""


class LimitError(DeviceError):
    """A request was outside the device's limits. Never clipped silently."""


class ReplayError(RigError):
    """The replayed plan asked for a step that the recording does not have."""
