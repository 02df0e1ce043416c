"""Serve a `GrblEmulator` on a pseudo-terminal, so the driver goes through pyserial's real termios path.

`PtyLink(emulator).start()` opens a pty (`os.openpty`, slave in raw mode), runs the emulator on the master
side in a thread, and exposes the slave through a stable symlink (`link.path`), the way udev gives a USB
adapter a `/dev/serial/by-id/...` name. A `disconnect` fault closes the pty (the driver's next read or
write fails with EIO, as when a cable is pulled); after `reconnect_after_s` a new pty appears behind the
same symlink and the controller has rebooted. Time is real; the emulator's clock is `time.monotonic`.
"""

from __future__ import annotations

import os
import select
import tempfile
import threading
import time
import tty
from pathlib import Path
from types import TracebackType

from rig.drivers.grbl_emulator import GrblEmulator


class PtyLink:
    def __init__(
        self, emulator: GrblEmulator, *, folder: str | Path | None = None, reconnect_after_s: float = 0.0
    ) -> None:
        self.emulator = emulator
        self.reconnect_after_s = reconnect_after_s
        self._folder = Path(folder) if folder is not None else None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        self._master = -1
        self._slave = -1
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.lock = threading.Lock()  # held while the emulator runs; take it to inspect the emulator
        self.disconnects = 0
        self.error: BaseException | None = None

    @property
    def path(self) -> str:
        return str(self._dir() / "ttyGRBL")

    def _dir(self) -> Path:
        if self._folder is None:
            self._tmp = tempfile.TemporaryDirectory(prefix="grblemu-")
            self._folder = Path(self._tmp.name)
        return self._folder

    def _open_pty(self) -> None:
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        link = Path(self.path)
        tmp = link.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(self._slave))
        os.replace(tmp, link)

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1

    def start(self) -> PtyLink:
        self._open_pty()
        with self.lock:
            boot = self.emulator.step()
        os.write(self._master, boot)
        self._thread = threading.Thread(target=self._run, name="grbl-pty", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                r, _, _ = select.select([self._master], [], [], 0.001)
                data = os.read(self._master, 4096) if r else b""
                with self.lock:
                    out = self.emulator.step(data)
                    dropped = self.emulator.disconnected
                if out:
                    os.write(self._master, out)
                if dropped:
                    self._close_pty()
                    self.disconnects += 1
                    self._stop.wait(self.reconnect_after_s)
                    if self._stop.is_set():
                        return
                    with self.lock:
                        self.emulator.reconnect()
                        boot = self.emulator.step()
                    self._open_pty()
                    os.write(self._master, boot)
        except BaseException as exc:  # surfaced by stop(), so a test sees the emulator's own crash
            self.error = exc

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._close_pty()
        Path(self.path).unlink(missing_ok=True)
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        if self.error is not None:
            err, self.error = self.error, None
            raise RuntimeError(f"GRBL emulator thread failed: {err!r}") from err

    def __enter__(self) -> PtyLink:
        return self.start()

    def __exit__(self, t: type[BaseException] | None, v: BaseException | None, tb: TracebackType | None) -> None:
        self.stop()


def wait_until(cond: object, timeout_s: float = 1.0) -> bool:
    """Poll `cond()` until true (for tests synchronising with the emulator thread)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if callable(cond) and cond():
            return True
        time.sleep(0.001)
    return False
