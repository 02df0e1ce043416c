"""Bounded reads of user files: a regular file, at most so many bytes. ``--positions /dev/zero``, a FIFO or a
multi-gigabyte file given where a small text file belongs fails at once with one line, instead of reading
without end."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from cbm.errors import InputError


def read_bytes_bounded(path: str | os.PathLike[str], max_bytes: int, what: str = "file",
                       error: type[Exception] = InputError) -> bytes:
    """The bytes of the regular file ``path``, refused (``error``, one line naming the file) when it is not a
    regular file (a device, a FIFO, a folder) or holds more than ``max_bytes``.

    A missing file raises FileNotFoundError, for the caller to word; a file that grows while it is read is
    still cut at ``max_bytes + 1`` and refused.
    """
    p = Path(path)
    # open first, then look at what was opened (no race with a swapped path); non-blocking, so that a FIFO
    # without a writer is refused instead of waited for (it changes nothing for a regular file)
    fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise error(f"{p}: not a regular file (a device, pipe or folder); expected a {what}")
    with os.fdopen(fd, "rb") as f:
        if st.st_size > max_bytes:
            raise error(f"{p}: {st.st_size} bytes is more than a {what} may hold ({max_bytes} bytes)")
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise error(f"{p}: more than {max_bytes} bytes; too large for a {what}")
    return data
