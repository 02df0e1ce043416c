"""A GRBL 1.1 firmware emulator: bytes in, bytes out, time from an injectable clock.

It models the subset this rig uses, with GRBL's own replies and timing rules:

- banner ``Grbl 1.1h ['$' for help]`` at power-on and after every soft reset (0x18); with homing enabled
  ($22=1), or after an alarm that loses position, the controller starts locked in Alarm
  (``[MSG:'$H'|'$X' to unlock]``);
- lines answered ``ok`` / ``error:N``; ``G0``/``G1`` with X/Y/Z/F in G90/G91 (queued: ``ok`` at once),
  ``G4 P<s>`` (blocking: ``ok`` once all motion is done and the dwell has passed), ``G20/G21/G17/G94/G54``
  accepted, ``$H`` (blocking homing cycle to machine zero), ``$X``, ``$I``, ``$$``, ``$G``, ``$N=V``;
- real-time bytes ``?`` (status report), ``!`` feed hold, ``~`` resume, 0x18 soft reset;
- timed linear motion at the feed rate (capped per axis by $110-$112), no acceleration;
- soft limits ($20=1): a target outside travel raises ``ALARM:2`` and the critical-event lock
  (``[MSG:Reset to continue]``: nothing but ``?`` and reset until 0x18);
- injected faults (`Fault`), each firing once at the Nth line or the Nth motion command.

`step(data)` feeds the bytes the host wrote and returns whatever the controller sent since the last call.
"""

from __future__ import annotations

import math
import re
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

VERSION = "1.1h"
BUILD = "20190825"
BANNER = f"Grbl {VERSION} ['$' for help]"
AXES = ("X", "Y", "Z")

FaultKind = Literal["lost_reply", "garbage", "error", "alarm", "stall", "disconnect"]
_FAULT_KINDS = ("lost_reply", "garbage", "error", "alarm", "stall", "disconnect")
GARBAGE = b"\x8f#~*\xffnoise"


@dataclass
class Fault:
    """One injected fault. It fires once, at the `at`-th line received (`on="line"`, counting every line
    since the emulator was created) or the `at`-th motion command (`on="move"`).

    lost_reply: the line is executed but its reply is never sent. garbage: a garbage line precedes the
    reply. error: the line is rejected with error:`code`. alarm: ALARM:`code` halfway through the move
    (at once for other lines). stall: the move stops halfway and never completes. disconnect: the link drops
    (the line is lost); `reconnect()` powers the controller up again.
    """

    kind: FaultKind
    at: int
    on: Literal["line", "move"] = "move"
    code: int = 0
    fired: bool = False

    @classmethod
    def parse(cls, spec: str) -> Fault:
        """``KIND[:CODE]@(line|move)N``, e.g. ``alarm:1@move3``, ``lost_reply@line5``, ``stall@move2``."""
        m = re.fullmatch(r"([a-z_]+)(?::(\d+))?@(line|move)(\d+)", spec.strip())
        if not m or m.group(1) not in _FAULT_KINDS:
            raise ValueError(
                f"bad fault {spec!r}: expected KIND[:CODE]@(line|move)N with KIND one of {', '.join(_FAULT_KINDS)}"
            )
        kind, code, on, at = m.group(1), int(m.group(2) or 0), m.group(3), int(m.group(4))
        if kind in ("error", "alarm") and not code:
            raise ValueError(f"bad fault {spec!r}: {kind} needs a code, e.g. {kind}:2@move1")
        return cls(kind, at, on, code)  # type: ignore[arg-type]


def parse_faults(spec: str) -> list[Fault]:
    return [Fault.parse(s) for s in spec.split(",") if s.strip()]


DEFAULT_SETTINGS: dict[int, float] = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 0,
    21: 0,
    22: 0,
    23: 0,
    24: 25.0,
    25: 500.0,
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
    100: 250.0,
    101: 250.0,
    102: 250.0,
    110: 500.0,
    111: 500.0,
    112: 500.0,
    120: 10.0,
    121: 10.0,
    122: 10.0,
    130: 200.0,
    131: 200.0,
    132: 200.0,
}

_FLOAT_SETTINGS = {11, 12, 24, 25, 27}


@dataclass
class _Segment:
    kind: Literal["move", "dwell", "home"]
    target: tuple[float, float, float]
    duration: float
    feed: float = 0.0
    reply: bool = False  # send "ok" when it completes (blocking commands)
    suppress: bool = False  # lost_reply fault: complete silently
    start: float | None = None
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    fault: Fault | None = None  # alarm / stall halfway


@dataclass
class GrblEmulator:
    """The controller. Positions are machine coordinates in controller units ("mm")."""

    clock: Callable[[], float] = time.monotonic
    homing: bool = False  # $22
    soft_limits: bool = False  # $20
    travel: tuple[tuple[float, float], ...] = ((-400.0, 400.0), (-400.0, 400.0), (-400.0, 400.0))
    max_rate: float = 500.0  # $110-$112, units/min
    faults: list[Fault] = field(default_factory=list)
    status_mask: int = 1  # $10: 1 = MPos, 0 = WPos

    def __post_init__(self) -> None:
        self.settings = dict(DEFAULT_SETTINGS)
        self.settings[20] = int(self.soft_limits)
        self.settings[22] = int(self.homing)
        self.settings[10] = self.status_mask
        self.settings[25] = self.max_rate  # homing seek as fast as the axes go, so tests stay quick
        for i in range(3):
            self.settings[110 + i] = self.max_rate
            self.settings[130 + i] = self.travel[i][1] - self.travel[i][0]
        self.lines_received = 0
        self.moves_received = 0
        self.log: list[str] = []  # every line received, for tests
        self.disconnected = False
        self.power_cycles = 0
        self.pos = (0.0, 0.0, 0.0)
        self._out = bytearray()
        self._rx = bytearray()
        self._lines: deque[str] = deque()
        self._queue: deque[_Segment] = deque()
        self._t = self.clock()
        self.power_on()

    # ------------------------------------------------------------------------------------ host side
    def power_on(self) -> None:
        """Boot (power-up, or the DTR reset of opening the port): machine position and unsent output are lost."""
        self._out.clear()
        self.pos = (0.0, 0.0, 0.0)
        self.homed = False
        self.power_cycles += 1
        self._boot(lost=self.homing)

    def reconnect(self) -> None:
        """The link comes back after a `disconnect` fault; the controller has rebooted."""
        self.disconnected = False
        self._out.clear()
        self.power_on()

    def step(self, data: bytes = b"") -> bytes:
        """Feed host bytes; return the controller's output since the last call."""
        if self.disconnected:
            return b""
        self._advance()
        for b in data:
            if self.disconnected:
                break
            self._byte(b)
        self._process_lines()
        self._advance()
        self._process_lines()
        if self.disconnected:
            return b""
        out = bytes(self._out)
        self._out.clear()
        return out

    @property
    def state(self) -> str:
        return self._state

    # ------------------------------------------------------------------------------------- internals
    def _emit(self, line: str | bytes) -> None:
        self._out += (line.encode("ascii") if isinstance(line, str) else line) + b"\r\n"

    def _boot(self, lost: bool) -> None:
        self._queue.clear()
        self._lines.clear()
        self._rx.clear()
        self._critical = False
        self._hold = False
        self._absolute = True
        self._feed = 0.0
        self._wco_sent = False
        self._t = self.clock()
        self._emit(b"")
        self._emit(BANNER)
        if lost:
            self._state = "Alarm"
            self._emit("[MSG:'$H'|'$X' to unlock]")
        else:
            self._state = "Idle"

    def _soft_reset(self) -> None:
        # a reset while the axes move loses position (ALARM:3); once a feed hold has stopped them it does not
        moving = not self._hold and any(s.kind != "dwell" for s in self._queue)
        if moving:
            self._emit("ALARM:3")
        self._boot(lost=moving or self._state == "Alarm" or (self.homing and not self.homed))

    def _byte(self, b: int) -> None:
        if b == 0x3F:  # '?'
            self._advance()
            self._emit(self._status())
        elif b == 0x18:
            self._advance()
            self._soft_reset()
        elif b == 0x21:  # '!'
            if self._state == "Run":
                self._advance()
                self._hold = True
                self._state = "Hold"
        elif b == 0x7E:  # '~'
            if self._hold:
                self._hold = False
                self._state = "Run" if self._queue else "Idle"
                if self._queue:
                    self._queue[0].start = None  # resume the rest of the segment from now
                    seg = self._queue[0]
                    seg.origin = self.pos
                    seg.duration = self._duration(seg.origin, seg.target, seg.feed)
        elif b == 0x0A:
            self._lines.append(self._rx.decode("ascii", "replace"))
            self._rx.clear()
        elif b != 0x0D:
            self._rx.append(b)

    def _duration(self, a: tuple[float, ...], b: tuple[float, ...], feed: float) -> float:
        d = [abs(q - p) for p, q in zip(a, b, strict=True)]
        t = math.hypot(*d) / feed if feed > 0 else 0.0
        for i, di in enumerate(d):
            t = max(t, di / self.settings[110 + i])
        return t * 60.0

    def _advance(self) -> None:
        """Move time forward to now: complete segments, fire mid-move faults."""
        now = self.clock()
        if self._hold or self._critical:
            self._t = now
            return
        t = self._t
        while self._queue:
            seg = self._queue[0]
            if seg.start is None:
                seg.start = t
                seg.origin = self.pos
            f = seg.fault
            if f is not None and now >= seg.start + seg.duration / 2:
                self.pos = self._interp(seg, seg.start + seg.duration / 2)
                if f.kind == "alarm":
                    self._alarm(f.code)
                    break
                # a stall: the axes stop halfway and the segment never completes
                self._t = now
                return
            if now < seg.start + seg.duration:
                self.pos = self._interp(seg, now)
                break
            self.pos = seg.target
            t = seg.start + seg.duration
            self._queue.popleft()
            if seg.kind == "home":
                self.homed = True
                self._state = "Idle"
            if seg.reply and not seg.suppress:
                self._emit("ok")
        if not self._queue and self._state in ("Run", "Home"):
            self._state = "Idle"
        self._t = now

    def _interp(self, seg: _Segment, t: float) -> tuple[float, float, float]:
        assert seg.start is not None
        a = min(1.0, max(0.0, (t - seg.start) / seg.duration)) if seg.duration > 0 else 1.0
        o, g = seg.origin, seg.target
        return (o[0] + a * (g[0] - o[0]), o[1] + a * (g[1] - o[1]), o[2] + a * (g[2] - o[2]))

    def _alarm(self, code: int) -> None:
        self._queue.clear()
        self._lines.clear()
        self._state = "Alarm"
        self._emit(f"ALARM:{code}")
        if code in (1, 2):
            self._critical = True
            self._emit("[MSG:Reset to continue]")

    def _blocked(self) -> bool:
        return self._critical or any(s.reply for s in self._queue)

    def _process_lines(self) -> None:
        while self._lines and not self._blocked() and not self.disconnected:
            self._line(self._lines.popleft())

    def _fault_for(self, is_move: bool) -> Fault | None:
        for f in self.faults:
            if not f.fired and (
                (f.on == "line" and f.at == self.lines_received)
                or (f.on == "move" and is_move and f.at == self.moves_received)
            ):
                f.fired = True
                return f
        return None

    def _line(self, raw: str) -> None:
        line = raw.replace(" ", "").strip().upper()
        self.lines_received += 1
        self.log.append(raw)
        is_move = (
            self._state != "Alarm"
            and not line.startswith("$")
            and re.search(r"[XYZ]-?[\d.]", line) is not None
            and re.search(r"G0*4(?![\d.])", line) is None
        )
        if is_move:
            self.moves_received += 1
        fault = self._fault_for(is_move)
        if fault is not None:
            if fault.kind == "disconnect":
                self.disconnected = True
                return
            if fault.kind == "garbage":
                self._emit(GARBAGE)
            if fault.kind == "error":
                self._emit(f"error:{fault.code}")
                return
            if fault.kind == "alarm" and not is_move:
                self._alarm(fault.code)
                return
        result = self._execute(line, fault)
        if result is not None and not (fault is not None and fault.kind == "lost_reply"):
            self._emit(result)

    def _execute(self, line: str, fault: Fault | None) -> str | None:
        """Run one line; the reply to send now, or None when it comes later (blocking) or never."""
        if not line:
            return "ok"
        if len(line) > 80:
            return "error:11"
        if line.startswith("$"):
            return self._system(line, fault)
        if self._state == "Alarm":
            return "error:9"
        return self._gcode(line, fault)

    def _system(self, line: str, fault: Fault | None) -> str | None:
        if line == "$$":
            for k in sorted(self.settings):
                v = self.settings[k]
                self._emit(f"${k}={v:.3f}" if k in _FLOAT_SETTINGS or k >= 100 else f"${k}={int(v)}")
            return "ok"
        if line == "$I":
            self._emit(f"[VER:{VERSION}.{BUILD}:]")
            self._emit("[OPT:V,15,128]")
            return "ok"
        if line == "$G":
            mode = "G90" if self._absolute else "G91"
            self._emit(f"[GC:G0 G54 G17 G21 {mode} G94 M5 M9 T0 F{self._feed:g} S0]")
            return "ok"
        if line == "$X":
            if self._state == "Alarm":
                self._emit("[MSG:Caution: Unlocked]")
                self._state = "Idle"
            return "ok"
        if line == "$H":
            if not self.settings[22]:
                return "error:5"
            if self._state not in ("Idle", "Alarm"):
                return "error:8"
            seek = self.settings[25]
            seg = _Segment(
                "home",
                (0.0, 0.0, 0.0),
                self._duration(self.pos, (0.0, 0.0, 0.0), seek) + 0.05,
                seek,
                reply=True,
                suppress=fault is not None and fault.kind == "lost_reply",
            )
            self._state = "Home"
            self._queue.append(seg)
            return None
        m = re.fullmatch(r"\$(\d+)=(-?\d*\.?\d+)", line)
        if m:
            key = int(m.group(1))
            if key not in self.settings:
                return "error:3"
            if self._state != "Idle":
                return "error:8"
            self.settings[key] = float(m.group(2))
            return "ok"
        return "error:3"

    def _gcode(self, line: str, fault: Fault | None) -> str | None:
        words = re.findall(r"([A-Z])(-?\d*\.?\d*)", line)
        if "".join(a + b for a, b in words) != line:
            return "error:1"
        motion: int | None = None
        axes: dict[str, float] = {}
        dwell: float | None = None
        seen: set[str] = set()
        for letter, num in words:
            if num in ("", "-", ".", "-."):
                return "error:2"
            v = float(num)
            if letter == "G":
                if v in (0, 1):
                    motion = int(v)
                elif v == 4:
                    motion = 4
                elif v == 90:
                    self._absolute = True
                elif v == 91:
                    self._absolute = False
                elif v in (17, 21, 54, 94):
                    pass
                else:
                    return "error:20"
            elif letter in AXES:
                if letter in seen:
                    return "error:25"
                axes[letter] = v
            elif letter == "F":
                if v <= 0:
                    return "error:4" if v < 0 else "error:22"
                self._feed = v
            elif letter == "P":
                dwell = v
            else:
                return "error:20"
            seen.add(letter)
        if motion == 4:
            if dwell is None:
                return "error:28"
            base = self._queue[-1].target if self._queue else self.pos
            self._queue.append(
                _Segment(
                    "dwell",
                    base,
                    dwell,
                    reply=True,
                    suppress=fault is not None and fault.kind == "lost_reply",
                )
            )
            self._advance()
            return None
        if not axes:
            return "ok"
        if motion is None:
            motion = 0
        if motion == 1 and self._feed <= 0:
            return "error:22"
        base = self._queue[-1].target if self._queue else self.pos
        target = tuple(
            axes.get(a, base[i]) if self._absolute else base[i] + axes.get(a, 0.0) for i, a in enumerate(AXES)
        )
        if self.settings[20]:
            for i, (lo, hi) in enumerate(self.travel):
                if not lo <= target[i] <= hi:
                    self._alarm(2)
                    return None
        feed = self._feed if motion == 1 else max(self.settings[110 + i] for i in range(3))
        seg = _Segment("move", (target[0], target[1], target[2]), self._duration(base, target, feed), feed)
        if fault is not None and fault.kind in ("alarm", "stall"):
            seg.fault = fault
        self._queue.append(seg)
        self._state = "Run"
        return "ok"

    def _status(self) -> str:
        state = "Hold:0" if self._state == "Hold" else self._state
        pos = ",".join(f"{p:.3f}" for p in self.pos)
        kind = "MPos" if self.settings[10] != 0 else "WPos"
        feed = self._queue[0].feed if self._queue and self._state == "Run" else 0.0
        parts = [state, f"{kind}:{pos}", f"FS:{feed:g},0"]
        if not self._wco_sent:
            parts.append("WCO:0.000,0.000,0.000")
            self._wco_sent = True
        return "<" + "|".join(parts) + ">"


def run_script(emu: GrblEmulator, chunks: Iterable[bytes]) -> list[bytes]:
    """Feed each chunk in turn; the outputs (a helper for tests and the bench)."""
    return [emu.step(c) for c in chunks]
