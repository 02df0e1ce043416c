"""Test doubles at the drivers' boundaries (importable by any test, like pymeasure's `expected_protocol`).

- `FakeClock`: monotonic time that only moves when told (`advance`) or when a fake waits.
- `Dialogue`: a transport that holds the driver to an exact byte script `[(sent, reply), ...]`; a `None`
  sent is a reply the device pushes unasked (served when the driver reads with nothing pending).
  `check()` fails if any exchange is left unused.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np


class FakeClock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    def sleep(self, dt: float) -> None:
        self.sleeps.append(dt)
        self.t += dt


class DialogueError(AssertionError):
    pass


class Dialogue:
    """pyserial-like transport scripted as `[(sent, reply), ...]` (bytes; `sent=None`: pushed unasked)."""

    def __init__(
        self, script: Iterable[tuple[bytes | None, bytes]], clock: FakeClock, port: str = "dialogue://"
    ) -> None:
        self.script = list(script)
        self.clock = clock
        self.port = port
        self.timeout: float | None = 0.02
        self.is_open = False
        self.opens = 0
        self.written: list[bytes] = []
        self._rx = bytearray()

    def open(self) -> None:
        if self.is_open:
            raise DialogueError("open() on an open port")
        self.is_open = True
        self.opens += 1

    def close(self) -> None:
        self.is_open = False

    def _serve_pushed(self) -> None:
        if not self._rx and self.script and self.script[0][0] is None:
            self._rx += self.script.pop(0)[1]

    @property
    def in_waiting(self) -> int:
        self._require_open()
        self._serve_pushed()
        return len(self._rx)

    def read(self, size: int = 1) -> bytes:
        self._require_open()
        self._serve_pushed()
        if not self._rx:
            self.clock.advance(self.timeout or 0.0)  # a real port would block for its timeout
            return b""
        data = bytes(self._rx[:size])
        del self._rx[:size]
        return data

    def write(self, data: bytes) -> int:
        self._require_open()
        data = bytes(data)
        self.written.append(data)
        if not self.script:
            raise DialogueError(f"driver sent {data!r} after the dialogue ended")
        sent, reply = self.script[0]
        if sent is None:
            raise DialogueError(f"driver sent {data!r} while the device was to push {reply!r} unasked")
        if sent != data:
            raise DialogueError(f"driver sent {data!r}, expected {sent!r}")
        self.script.pop(0)
        self._rx += reply
        return len(data)

    def reset_input_buffer(self) -> None:
        self._rx.clear()

    def _require_open(self) -> None:
        if not self.is_open:
            raise DialogueError("I/O on a closed port")

    def check(self) -> None:
        if self.script:
            raise DialogueError(f"{len(self.script)} exchange(s) left unused, next {self.script[0]!r}")
        if self._rx:
            raise DialogueError(f"driver left reply bytes unread: {bytes(self._rx)!r}")


class FakeVideoCapture:
    """Stands in for `cv2.VideoCapture` at the V4L2 driver's boundary.

    Records every `set`/`get`; `clamp[prop] = (lo, hi)` clamps a value, `ignore` holds properties whose
    `set` is ignored, `exposure_quirk` makes `CAP_PROP_EXPOSURE` stick only after AUTO_EXPOSURE went 3 then
    1. Frames come from `source()` (called once per driver read) delayed by `lag` reads (the buffered queue
    of a real camera); `fail` holds read numbers (1-based) that fail, `stall_from` makes every read from
    that number on repeat the previous frame and timestamp; `skip` holds read numbers after which the
    driver's timestamp jumps a frame (a dropped frame).
    """

    def __init__(
        self, source: Callable[[], np.ndarray], *, fps: float = 30.0, lag: int = 0, opened: bool = True
    ) -> None:
        self.source = source
        self.props: dict[int, float] = {0: 0.0, 5: fps, 21: 3.0, 15: 156.0, 44: 1.0, 39: 1.0, 16: 1.0}
        self.sets: list[tuple[int, float]] = []
        self.gets: list[int] = []
        self.clamp: dict[int, tuple[float, float]] = {}
        self.ignore: set[int] = set()
        self.exposure_quirk = False
        self.fail: set[int] = set()
        self.stall_from: int | None = None
        self.skip: set[int] = set()
        self.lag = lag
        self.opened = opened
        self.released = False
        self.reads = 0
        self._queue: list[np.ndarray] = []
        self._last: np.ndarray | None = None

    def isOpened(self) -> bool:  # noqa: N802
        return self.opened and not self.released

    def set(self, prop: int, value: float) -> bool:
        self.sets.append((prop, value))
        if prop in self.ignore:
            return True  # like many drivers: claims success
        if prop == 15 and self.exposure_quirk:
            autos = [v for p, v in self.sets if p == 21]
            if autos[-2:] != [3.0, 1.0]:
                return True
        if prop in self.clamp:
            lo, hi = self.clamp[prop]
            value = min(max(value, lo), hi)
        self.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        self.gets.append(prop)
        return self.props.get(prop, 0.0)

    def _next(self) -> np.ndarray | None:
        self.reads += 1
        n = self.reads
        if n in self.fail:
            return None
        if self.stall_from is not None and n >= self.stall_from and self._last is not None:
            return self._last
        self._queue.append(self.source())
        frame = self._queue.pop(0) if len(self._queue) > self.lag else self._queue[0]
        step = 1000.0 / self.props.get(5, 30.0)
        self.props[0] = self.props.get(0, 0.0) + step * (2 if n - 1 in self.skip else 1)
        self._last = frame
        return frame

    def read(self) -> tuple[bool, np.ndarray | None]:
        f = self._next()
        return (f is not None), (None if f is None else f.copy())

    def grab(self) -> bool:
        return self._next() is not None

    def release(self) -> None:
        self.released = True
