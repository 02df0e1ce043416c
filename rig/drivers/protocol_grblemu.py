"""pyserial URL scheme `grblemu://` serving the GRBL emulator, so the real driver code runs unchanged::

    serial.protocol_handler_packages.append("rig.drivers")   # done by rig.drivers.grbl.open_transport
    serial.serial_for_url("grblemu://bench?faults=alarm:1@move3&homing=1&rate=60000")

Options (query string): `faults` (comma-separated `Fault` specs, e.g. `lost_reply@line4,stall@move2`),
`homing` (0/1, $22), `soft_limits` (0/1, $20), `rate` (max rate per axis in units/min, $110-$112),
`reset_on_open` (0/1, default 1: opening the port reboots the controller, like an Arduino's DTR reset).
A non-empty name (`grblemu://bench`) shares one emulator between port objects, so a reopened port finds
the same controller (fired faults stay fired). Time is real (`time.monotonic`).
"""

from __future__ import annotations

import threading
import time
import urllib.parse
from typing import Any

from serial.serialutil import PortNotOpenError, SerialBase, SerialException

from rig.drivers.grbl_emulator import GrblEmulator, parse_faults

_REGISTRY: dict[str, GrblEmulator] = {}
_LOCK = threading.Lock()


def emulator_for(name: str) -> GrblEmulator | None:
    """The shared emulator behind `grblemu://name` (for tests to inspect)."""
    return _REGISTRY.get(name)


def forget(name: str) -> None:
    _REGISTRY.pop(name, None)


def _flag(opts: dict[str, list[str]], key: str, default: bool) -> bool:
    v = opts.get(key, ["1" if default else "0"])[-1].lower()
    if v not in ("0", "1", "true", "false", "yes", "no"):
        raise SerialException(f"grblemu: option {key} expects 0 or 1, got {v!r}")
    return v in ("1", "true", "yes")


def make_emulator(url: str) -> tuple[str, GrblEmulator, bool]:
    parts = urllib.parse.urlsplit(url)
    if parts.scheme != "grblemu":
        raise SerialException(f"expected a grblemu:// URL, got {url!r}")
    opts = urllib.parse.parse_qs(parts.query, keep_blank_values=True)
    unknown = set(opts) - {"faults", "homing", "soft_limits", "rate", "reset_on_open"}
    if unknown:
        raise SerialException(f"grblemu: unknown option(s) {', '.join(sorted(unknown))} in {url!r}")
    name = parts.netloc
    reset = _flag(opts, "reset_on_open", True)
    with _LOCK:
        if name and name in _REGISTRY:
            return name, _REGISTRY[name], reset
        try:
            faults = parse_faults(opts.get("faults", [""])[-1])
            rate = float(opts.get("rate", ["500"])[-1])
        except ValueError as exc:
            raise SerialException(f"grblemu: {exc}") from None
        emu = GrblEmulator(
            homing=_flag(opts, "homing", False),
            soft_limits=_flag(opts, "soft_limits", False),
            max_rate=rate,
            faults=faults,
        )
        if name:
            _REGISTRY[name] = emu
        return name, emu, reset


class Serial(SerialBase):
    """A serial port whose far end is a `GrblEmulator`."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self._emu: GrblEmulator | None = None
        self._reset_on_open = True
        self._rx = bytearray()
        self._opened_before = False
        super().__init__(*args, **kwargs)

    def open(self) -> None:
        if self.is_open:  # type: ignore[has-type]
            raise SerialException("Port is already open.")
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self._emu is None:
            _, self._emu, self._reset_on_open = make_emulator(str(self.port))
            fresh = not self._opened_before
        else:
            fresh = False
        emu = self._emu
        if emu.disconnected:
            emu.reconnect()
        elif self._reset_on_open and not fresh:
            emu.power_on()
        self._opened_before = True
        self._rx.clear()
        self.is_open = True

    def close(self) -> None:
        self.is_open = False
        self._rx.clear()

    def _reconfigure_port(self) -> None:
        pass

    def _update_dtr_state(self) -> None:
        pass

    def _update_rts_state(self) -> None:
        pass

    def _update_break_state(self) -> None:
        pass

    def _pump(self, data: bytes = b"") -> None:
        if not self.is_open:
            raise PortNotOpenError()
        assert self._emu is not None
        if self._emu.disconnected:
            raise SerialException("grblemu: device disconnected")
        self._rx += self._emu.step(data)
        if self._emu.disconnected:
            raise SerialException("grblemu: device disconnected")

    @property
    def in_waiting(self) -> int:
        self._pump()
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        self._pump()
        deadline = None if self._timeout is None else time.monotonic() + self._timeout
        while len(self._rx) < size:
            if deadline is not None and time.monotonic() >= deadline:
                break
            time.sleep(0.0005)
            self._pump()
        data = bytes(self._rx[:size])
        del self._rx[:size]
        return data

    def write(self, data: bytes) -> int:  # type: ignore[override]
        self._pump(bytes(data))
        return len(data)

    def reset_input_buffer(self) -> None:
        self._pump()
        self._rx.clear()

    def reset_output_buffer(self) -> None:
        pass

    @property
    def cts(self) -> bool:
        return True

    @property
    def dsr(self) -> bool:
        return True

    @property
    def ri(self) -> bool:
        return False

    @property
    def cd(self) -> bool:
        return True
