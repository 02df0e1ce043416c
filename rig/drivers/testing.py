"""Test doubles at the drivers' boundaries (importable by any test, like pymeasure's `expected_protocol`).

- `FakeClock`: monotonic time that only moves when told (`advance`) or when a fake waits.
- `Dialogue`: a transport that holds the driver to an exact byte script `[(sent, reply), ...]`; a `None`
  sent is a reply the device pushes unasked (served when the driver reads with nothing pending).
  `check()` fails if any exchange is left unused.
"""

from __future__ import annotations

from collections.abc import Iterable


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
