"""Typed errors of the rig. Every error carries enough context to print one line a user can act on."""

from __future__ import annotations

from cbm.errors import SessionError  # the session format lives in cbm.io.session

__all__ = ["ConfigError", "DeviceError", "DeviceTimeout", "LimitError", "ProtocolError", "ReplayError",
           "RigError", "SessionError"]


class RigError(Exception):
    """Base of all rig errors."""


class ConfigError(RigError):
    """A config or positions file is invalid. The message names file, line and field."""


class DeviceError(RigError):
    """A device failed. Carries the command that was sent and the reply, when there was one."""

    def __init__(self, message: str, *, command: str | None = None, reply: str | None = None) -> None:
        super().__init__(message)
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
