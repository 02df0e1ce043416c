"""The arm on a GRBL 1.1 controller, over any pyserial transport.

`GrblArm(transport, config)` never opens a port by itself: `open_transport(url)` (or `rig.config.build_rig`)
makes an unopened pyserial object for a device path, `loop://`, `spy://...` or the emulator's `grblemu://`,
and `connect()` opens it. Traffic is send-response: one line, then wait for its `ok` / `error:N`.

Moves are absolute (`G90 G1 <az axis> <el axis> F`), checked against the configured soft limits before
anything is sent (out of range is a `LimitError`, never clipped). Completion: `G4 P0.01` (its `ok` comes only
once the planner is empty) and/or `?` polling until Idle at the target within tolerance.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

from rig.config import GrblArmConfig
from rig.devices import DeviceInfo
from rig.errors import DeviceError, DeviceTimeout, LimitError, ProtocolError

STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep")
AXIS_INDEX = {a: i for i, a in enumerate("XYZABC")}

ERROR_MEANINGS: dict[int, str] = {
    1: "expected command letter: a G-code word has no letter",
    2: "bad number format: missing or invalid numeric value",
    3: "invalid statement: '$' system command not recognized or supported",
    4: "value < 0: negative value for an expected positive value",
    5: "setting disabled: homing is not enabled ($22)",
    6: "value < 3 usec: minimum step pulse time must exceed 3 us",
    7: "EEPROM read fail: restoring affected settings to defaults",
    8: "not idle: '$' command only valid when Idle",
    9: "G-code lock: G-code is locked out during alarm or jog state",
    10: "homing not enabled: soft limits need homing enabled",
    11: "line overflow: line longer than the controller's buffer",
    12: "step rate > 30 kHz: setting exceeds the maximum step rate",
    13: "check door: safety door opened",
    14: "line length exceeded: build info or startup line too long",
    15: "travel exceeded: jog target exceeds machine travel",
    16: "invalid jog command",
    17: "setting disabled: laser mode requires PWM output",
    20: "unsupported command: unsupported or invalid G-code in block",
    21: "modal group violation: more than one command of a modal group",
    22: "undefined feed rate: no feed rate set",
    23: "G-code command requires an integer value",
    24: "more than one G-code command requiring axis words",
    25: "repeated G-code word in block",
    26: "no axis words for a command that needs them",
    27: "invalid line number",
    28: "G-code command missing a required value word",
    29: "G59.x work coordinate systems not supported",
    30: "G53 only allowed with G0 and G1",
    31: "axis words found where no command uses them",
    32: "G2/G3 arcs need at least one in-plane axis word",
    33: "motion command target is invalid",
    34: "arc radius value is invalid",
    35: "G2/G3 arcs need at least one in-plane offset word",
    36: "unused value words in block",
    37: "G43.1 offset not assigned to the tool length axis",
    38: "tool number greater than the maximum supported",
}

ALARM_MEANINGS: dict[int, str] = {
    1: "hard limit triggered; position likely lost, re-homing recommended",
    2: "soft limit: motion target exceeds machine travel; position retained",
    3: "reset while in motion; position likely lost, re-homing recommended",
    4: "probe fail: probe not in the expected initial state",
    5: "probe fail: probe did not contact within the programmed travel",
    6: "homing fail: the active homing cycle was reset",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: pull-off travel failed to clear the limit switch",
    9: "homing fail: could not find the limit switch within the search distance",
    10: "homing fail: second dual-axis limit switch did not trigger",
}


class GrblError(DeviceError):
    """The controller rejected a line with `error:N`."""

    def __init__(self, code: int, command: str | None, reply: str) -> None:
        self.code = code
        self.meaning = ERROR_MEANINGS.get(code, "unknown error code")
        super().__init__(f"arm: GRBL error:{code} ({self.meaning}) for {command!r}", command=command, reply=reply)


class GrblAlarm(DeviceError):
    """The controller raised `ALARM:N` (it is now locked in the Alarm state)."""

    def __init__(self, code: int, command: str | None, reply: str) -> None:
        self.code = code
        self.meaning = ALARM_MEANINGS.get(code, "unknown alarm code")
        super().__init__(f"arm: GRBL ALARM:{code} ({self.meaning}) during {command!r}", command=command, reply=reply)


class ControllerReset(ProtocolError):
    """The controller printed its banner unasked: it was reset (power, DTR, watchdog)."""


class LinkError(DeviceError):
    """The serial link failed (port vanished, cable pulled, read/write error)."""


class Transport(Protocol):
    """The part of `serial.Serial` the driver uses."""

    timeout: float | None

    @property
    def is_open(self) -> bool: ...
    @property
    def in_waiting(self) -> int: ...
    def open(self) -> None: ...
    def close(self) -> None: ...
    def read(self, size: int = 1) -> bytes: ...
    def write(self, data: bytes, /) -> int | None: ...
    def reset_input_buffer(self) -> None: ...


@dataclass(frozen=True)
class StatusReport:
    """A parsed real-time status report `<State|MPos:...|FS:...|...>` (GRBL 1.1)."""

    state: str
    substate: int | None
    mpos: tuple[float, ...] | None
    wpos: tuple[float, ...] | None
    wco: tuple[float, ...] | None
    feed: float | None
    spindle: float | None
    buffer: tuple[int, int] | None
    line_number: int | None
    pins: str
    overrides: tuple[int, int, int] | None
    accessories: str
    raw: str
    fields: dict[str, str] = field(default_factory=dict)

    def work_position(self, wco: tuple[float, ...] | None) -> tuple[float, ...]:
        """WPos, or MPos - WCO (the last WCO seen, GRBL sends it only now and then)."""
        if self.wpos is not None:
            return self.wpos
        assert self.mpos is not None
        off = self.wco or wco
        if off is None:
            return self.mpos
        return tuple(m - o for m, o in zip(self.mpos, off, strict=False))


def _floats(text: str, raw: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise ProtocolError(f"arm: bad number in status report {raw!r}", reply=raw, device="arm") from None


def parse_status(raw: str) -> StatusReport:
    """Parse one status report line; `ProtocolError` when it is not a GRBL 1.1 report."""
    if not (raw.startswith("<") and raw.endswith(">")):
        raise ProtocolError(f"arm: not a status report: {raw!r}", reply=raw, device="arm")
    parts = raw[1:-1].split("|")
    state, _, sub = parts[0].partition(":")
    if state not in STATES:
        raise ProtocolError(f"arm: unknown state {state!r} in status report {raw!r}", reply=raw, device="arm")
    fields: dict[str, str] = {}
    for p in parts[1:]:
        k, sep, v = p.partition(":")
        if not sep:
            raise ProtocolError(f"arm: bad field {p!r} in status report {raw!r}", reply=raw, device="arm")
        fields[k] = v
    if ("MPos" in fields) == ("WPos" in fields):
        raise ProtocolError(f"arm: status report needs exactly one of MPos/WPos: {raw!r}", reply=raw, device="arm")
    feed = spindle = None
    if "FS" in fields:
        fs = _floats(fields["FS"], raw)
        feed, spindle = fs[0], (fs[1] if len(fs) > 1 else None)
    elif "F" in fields:
        feed = _floats(fields["F"], raw)[0]
    bf = _floats(fields["Bf"], raw) if "Bf" in fields else None
    ov = _floats(fields["Ov"], raw) if "Ov" in fields else None
    if sub and not sub.isdigit():
        raise ProtocolError(f"arm: bad substate in status report {raw!r}", reply=raw, device="arm")
    return StatusReport(
        state=state,
        substate=int(sub) if sub else None,
        mpos=_floats(fields["MPos"], raw) if "MPos" in fields else None,
        wpos=_floats(fields["WPos"], raw) if "WPos" in fields else None,
        wco=_floats(fields["WCO"], raw) if "WCO" in fields else None,
        feed=feed,
        spindle=spindle,
        buffer=(int(bf[0]), int(bf[1])) if bf is not None and len(bf) == 2 else None,
        line_number=int(fields["Ln"]) if "Ln" in fields else None,
        pins=fields.get("Pn", ""),
        overrides=(int(ov[0]), int(ov[1]), int(ov[2])) if ov is not None and len(ov) == 3 else None,
        accessories=fields.get("A", ""),
        raw=raw,
        fields=fields,
    )


_POSITION_LOST = {1, 3, 6, 7, 8, 9, 10}
_BANNER = re.compile(r"^Grbl \S+ \[.*\]")
_ERROR = re.compile(r"^error:(\d+)$")
_ALARM = re.compile(r"^ALARM:(\d+)$")


def _fmt(v: float) -> str:
    s = f"{v:.3f}"
    return "0.000" if s == "-0.000" else s


class GrblArm:
    """`rig.devices.Arm` on a GRBL controller. Azimuth/elevation map to axes per `config`."""

    driver = "grbl"

    def __init__(
        self,
        transport: Transport,
        config: GrblArmConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        read_timeout_s: float = 0.02,
    ) -> None:
        self.transport = transport
        self.config = config
        self._clock = clock
        self._sleep = sleep
        self._read_timeout = read_timeout_s
        self._buf = bytearray()
        self._wco: tuple[float, ...] | None = None
        self._target: tuple[float, float] | None = None  # the last move verified complete, in degrees
        self._link_broken = False
        self._position_lost = False
        self.banner: str | None = None
        self.build_info: list[str] = []
        self.messages: list[str] = []  # [MSG:...] pushed by the controller
        self.last_status: StatusReport | None = None
        self._connected = False

    # ------------------------------------------------------------------------------------ wire level
    def _port(self) -> str:
        return str(getattr(self.transport, "port", None) or self.config.port)

    def _write(self, data: bytes, command: str) -> None:
        try:
            self.transport.write(data)
        except OSError as exc:  # pyserial's SerialException is an OSError
            self._link_broken = True
            raise LinkError(f"arm: write to {self._port()} failed: {exc}", command=command) from exc

    def _fill(self, command: str) -> None:
        try:
            n = self.transport.in_waiting
            data = self.transport.read(n if n > 0 else 1)
        except OSError as exc:
            self._link_broken = True
            raise LinkError(f"arm: read from {self._port()} failed: {exc}", command=command) from exc
        self._buf += data

    def _readline(self, deadline: float, command: str) -> str:
        while True:
            i = self._buf.find(b"\n")
            if i >= 0:
                line = bytes(self._buf[:i]).decode("ascii", "replace").strip("\r")
                del self._buf[: i + 1]
                return line
            if self._clock() >= deadline:
                partial = bytes(self._buf).decode("ascii", "replace")
                raise DeviceTimeout(
                    f"arm: no reply to {command!r} from {self._port()} within the timeout",
                    command=command,
                    reply=partial or None,
                    device="arm",
                )
            self._fill(command)

    def _push(self, line: str, command: str) -> bool:
        """Handle lines the controller may push at any time; True when consumed."""
        if not line:
            return True
        if line.startswith("[MSG:"):
            self.messages.append(line)
            return True
        if line.startswith("<"):
            self._record(parse_status(line))
            return True
        m = _ALARM.match(line)
        if m:
            self._target = None
            code = int(m.group(1))
            if code in _POSITION_LOST:
                self._position_lost = True
            raise GrblAlarm(code, command, line)
        if _BANNER.match(line):
            self._target = None
            raise ControllerReset(f"arm: controller reset unexpectedly during {command!r}", command=command, reply=line)
        return False

    def _record(self, st: StatusReport) -> None:
        if st.wco is not None:
            self._wco = st.wco
        self.last_status = st

    def command(self, line: str, timeout_s: float | None = None) -> list[str]:
        """Send one line, wait for `ok`; the informational lines that came before it."""
        self._write(line.encode("ascii") + b"\n", line)
        deadline = self._clock() + (timeout_s if timeout_s is not None else self.config.timeouts.reply_s)
        info: list[str] = []
        while True:
            reply = self._readline(deadline, line)
            if self._push(reply, line):
                continue
            if reply == "ok":
                return info
            m = _ERROR.match(reply)
            if m:
                raise GrblError(int(m.group(1)), line, reply)
            if reply.startswith(("[", "$")):
                info.append(reply)
                continue
            raise ProtocolError(f"arm: unexpected reply {reply!r} to {line!r}", command=line, reply=reply, device="arm")

    def status(self) -> StatusReport:
        """One real-time status report (`?`)."""
        self._write(b"?", "?")
        deadline = self._clock() + self.config.timeouts.reply_s
        while True:
            reply = self._readline(deadline, "?")
            if reply.startswith("<"):
                st = parse_status(reply)
                self._record(st)
                return st
            if self._push(reply, "?"):
                continue
            raise ProtocolError(f"arm: unexpected reply {reply!r} to '?'", command="?", reply=reply, device="arm")

    def _wait_banner(self, timeout_s: float) -> str | None:
        deadline = self._clock() + timeout_s
        while True:
            try:
                line = self._readline(deadline, "<banner>")
            except DeviceTimeout:
                return None
            if _BANNER.match(line):
                return line
            # boot noise, ALARM:3 of a reset in motion, ... precede the banner: not ours to judge

    # ------------------------------------------------------------------------------------ Arm API
    def connect(self) -> None:
        """Open the port, wait for the banner (soft reset if none), read $I, unlock or home.

        Connecting trusts the controller's position (as GRBL does without homing); configure
        `home_on_connect` when it cannot be trusted. A second call on a healthy link does nothing."""
        if self._connected and self.transport.is_open and not self._link_broken:
            return
        self._position_lost = False
        self._open()
        self._boot()
        self.build_info = self.command("$I")
        st = self.status()
        if self.config.home_on_connect:
            self.home()
        elif st.state == "Alarm":
            if not self.config.unlock_on_connect:
                raise DeviceError(
                    f"arm: controller on {self._port()} is locked in Alarm; set unlock_on_connect or home_on_connect",
                    command="?",
                    reply=st.raw,
                    device="arm",
                )
            self.command("$X")
        self._connected = True

    def _open(self) -> None:
        if self._link_broken and self.transport.is_open:
            try:
                self.transport.close()
            except OSError:  # the port is already gone; closing it is only bookkeeping
                pass
        if not self.transport.is_open:
            try:
                self.transport.open()
            except OSError as exc:
                raise LinkError(f"arm: cannot open {self._port()}: {exc}") from exc
        self._link_broken = False
        self.transport.timeout = self._read_timeout
        self._buf.clear()

    def _reopen(self) -> None:
        """Open again, retrying for banner_s: a USB adapter takes a moment to come back."""
        deadline = self._clock() + self.config.timeouts.banner_s
        while True:
            try:
                self._open()
                return
            except LinkError:
                if self._clock() >= deadline:
                    raise
                self._sleep(self.config.poll_interval_s)

    def _soft_reset(self) -> str | None:
        """Send 0x18 and wait for the banner GRBL prints after a reset (None if it never came)."""
        self._buf.clear()
        self._write(b"\x18", "0x18")
        return self._wait_banner(self.config.timeouts.banner_s)

    def _boot(self) -> None:
        banner = self._wait_banner(self.config.timeouts.banner_s)
        if banner is None:
            banner = self._soft_reset()
        if banner is None:
            raise DeviceTimeout(f"arm: no GRBL banner from {self._port()}, even after a soft reset", command="0x18",
                                device="arm")
        self.banner = banner
        self._target = None

    def home(self) -> None:
        self.command("$H", self.config.timeouts.home_s)
        self._target = None
        self._position_lost = False

    def _controller_target(self, azimuth_deg: float, elevation_deg: float) -> dict[str, float]:
        c = self.config
        for name, axis, v in (("azimuth", c.azimuth, azimuth_deg), ("elevation", c.elevation, elevation_deg)):
            if not math.isfinite(v) or not axis.min_deg <= v <= axis.max_deg:
                raise LimitError(
                    f"arm: {name} {v} deg outside soft limits [{axis.min_deg}, {axis.max_deg}]",
                    command=f"move_to({azimuth_deg}, {elevation_deg})",
                    device="arm",
                )
        return {
            c.azimuth.axis: c.azimuth.to_controller(azimuth_deg),
            c.elevation.axis: c.elevation.to_controller(elevation_deg),
        }

    def move_command(self, azimuth_deg: float, elevation_deg: float) -> str:
        target = self._controller_target(azimuth_deg, elevation_deg)
        words = " ".join(f"{a}{_fmt(v)}" for a, v in target.items())
        return f"G90 G1 {words} F{self.config.feed_rate:g}"

    def move_to(self, azimuth_deg: float, elevation_deg: float) -> None:
        cmd = self.move_command(azimuth_deg, elevation_deg)
        if self._position_lost:
            # moving on a wrong zero would aim the light wrongly, or into the hard stops
            raise DeviceError(
                f"arm: position on {self._port()} is not known after a fault; home it (recovery.rehome"
                " or home_on_connect) before moving",
                command=cmd,
                device="arm",
            )
        target = self._controller_target(azimuth_deg, elevation_deg)
        self._target = None
        self.command(cmd)
        c = self.config
        deadline = self._clock() + c.timeouts.move_s
        if c.completion in ("sync", "both"):
            self.command("G4 P0.01", c.timeouts.move_s)
        if c.completion in ("poll", "both"):
            self._poll_idle(target, 1 if c.completion == "both" else c.idle_reports, deadline, cmd)
        self._target = (float(azimuth_deg), float(elevation_deg))

    def _at(self, st: StatusReport, target: dict[str, float]) -> bool:
        pos = st.work_position(self._wco)
        return all(
            AXIS_INDEX[a] < len(pos) and abs(pos[AXIS_INDEX[a]] - v) <= self.config.tolerance for a, v in target.items()
        )

    def _poll_idle(self, target: dict[str, float], needed: int, deadline: float, cmd: str) -> None:
        count = 0
        while True:
            st = self.status()
            if st.state == "Alarm":
                raise DeviceError(f"arm: controller in Alarm during {cmd!r}", command=cmd, reply=st.raw, device="arm")
            count = count + 1 if st.state == "Idle" and self._at(st, target) else 0
            if count >= needed:
                return
            if st.state == "Idle" and not self._at(st, target):
                raise DeviceError(f"arm: controller Idle away from the target of {cmd!r}", command=cmd, reply=st.raw,
                                  device="arm")
            if self._clock() >= deadline:
                raise DeviceTimeout(
                    f"arm: move {cmd!r} not complete within {self.config.timeouts.move_s}s",
                    command=cmd,
                    reply=st.raw,
                    device="arm",
                )
            self._sleep(self.config.poll_interval_s)

    def position(self) -> tuple[float, float]:
        """Where the controller says it is, in degrees (the commanded angles when within tolerance,
        so positions do not pick up the controller's 0.001-unit rounding)."""
        st = self.status()
        if self._target is not None and st.state == "Idle":
            if self._at(st, self._controller_target(*self._target)):
                return self._target
        pos = st.work_position(self._wco)
        c = self.config
        return (
            c.azimuth.to_degrees(pos[AXIS_INDEX[c.azimuth.axis]]),
            c.elevation.to_degrees(pos[AXIS_INDEX[c.elevation.axis]]),
        )

    def park(self) -> None:
        self.move_to(self.config.park.azimuth, self.config.park.elevation)

    def recover(self) -> None:
        """Bring the controller back after a failed step (timeout, lost reply, alarm, stall, disconnect).

        Reopens the link if it broke, else holds the feed (`!`) until the axes stand still; soft-resets
        (which also ends a stalled move) and waits for the banner; then homes (`recovery.rehome`) or unlocks
        and checks the position survived: no position-losing alarm (1, 3, 6-10) was seen and the position
        matches the status read before the reset. Otherwise the error says to re-home.
        """
        before: StatusReport | None = None
        if not self._link_broken:
            try:
                before = self._hold()
            except DeviceError:
                before = None
        if self._link_broken:
            self._reopen()
            self._boot()  # a reopened port may reboot the controller (DTR): banner, else soft reset
        else:
            banner = self._soft_reset()
            if banner is None:
                raise DeviceTimeout(f"arm: no GRBL banner from {self._port()} after a soft reset", command="0x18",
                                    device="arm")
            self.banner = banner
            self._target = None
        if self.config.recovery.rehome:
            self.home()
            self._position_lost = False
            return
        if self._position_lost:
            raise DeviceError(f"arm: position on {self._port()} lost (alarm); set recovery.rehome to home instead",
                              device="arm")
        st = self.status()
        if st.state == "Alarm":
            self.command("$X")
        st = self.status()
        if before is None:
            self._position_lost = True
            raise DeviceError(
                f"arm: position on {self._port()} unknown after reconnecting; set recovery.rehome to home instead",
                reply=st.raw,
                device="arm",
            )
        a, b = before.work_position(self._wco), st.work_position(self._wco)
        if any(abs(x - y) > self.config.tolerance for x, y in zip(a, b, strict=False)):
            self._position_lost = True
            raise DeviceError(
                f"arm: position changed over the reset ({before.raw} -> {st.raw}); set recovery.rehome to home instead",
                reply=st.raw,
                device="arm",
            )

    def _hold(self) -> StatusReport:
        """Feed hold (`!`) and wait until the axes stand still, so a reset keeps the position."""
        self._buf.clear()
        self.transport.reset_input_buffer()
        self._write(b"!", "!")
        deadline = self._clock() + self.config.timeouts.reply_s
        while True:
            st = self.status()
            if st.state not in ("Run", "Jog", "Home") and not (st.state == "Hold" and st.substate == 1):
                return st
            if self._clock() >= deadline:
                raise DeviceTimeout("arm: axes still moving after a feed hold", command="!", reply=st.raw, device="arm")
            self._sleep(self.config.poll_interval_s)

    def controller_settings(self) -> dict[int, float]:
        """`$$` as {number: value}."""
        out: dict[int, float] = {}
        for line in self.command("$$"):
            m = re.fullmatch(r"\$(\d+)=(-?[\d.]+).*", line)
            if m:
                out[int(m.group(1))] = float(m.group(2))
        return out

    def info(self) -> DeviceInfo:
        ver = next((s for s in self.build_info if s.startswith("[VER:")), "")
        c = self.config
        return DeviceInfo(
            "arm",
            "grbl",
            f"{self.banner or 'GRBL (not connected)'} {ver} on {self._port()}".strip(),
            {
                "port": self._port(),
                "baudrate": c.baudrate,
                "feed_rate": c.feed_rate,
                "azimuth_axis": c.azimuth.axis,
                "elevation_axis": c.elevation.axis,
                "completion": c.completion,
                "state": self.last_status.state if self.last_status else None,
            },
        )

    def close(self) -> None:
        self._connected = False
        self._target = None
        if self.transport.is_open:
            try:
                self.transport.close()
            finally:
                self._buf.clear()

    def __enter__(self) -> GrblArm:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_transport(port: str, baudrate: int = 115200) -> Transport:
    """An unopened pyserial object for any URL (the emulator's `grblemu://` included)."""
    import serial

    if "rig.drivers" not in serial.protocol_handler_packages:
        serial.protocol_handler_packages.append("rig.drivers")
    try:
        t: Transport = serial.serial_for_url(port, baudrate=baudrate, timeout=0.02, do_not_open=True)
    except ValueError as exc:
        raise DeviceError(f"arm: bad port {port!r}: {exc}", device="arm") from exc
    return t
