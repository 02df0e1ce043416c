"""Atomic file writes: a temporary file in the target's folder, fsynced, renamed over the target, and the
folder fsynced, so a crash leaves either the old file or the new one, never half of one. Files get the
ordinary permissions of the umask (mkstemp alone makes them 0600)."""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from cbm.errors import as_environment_failure


def fsync_dir(path: str | os.PathLike[str]) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


_UMASK: list[int] = []


def _umask() -> int:
    if not _UMASK:  # read once: os.umask can only be read by setting it, which races with other threads
        u = os.umask(0o022)
        os.umask(u)
        _UMASK.append(u)
    return _UMASK[0]


def _umask_mode() -> int:
    return 0o666 & ~_umask()


def make_public(path: str | os.PathLike[str], directory: bool = False) -> None:
    """Give a file (0666) or folder (0777) made by mkstemp / mkdtemp (0600 / 0700) the umask's ordinary
    permissions, as ``open`` and ``mkdir`` would: sessions, models and renders are shared in a lab."""
    os.chmod(path, (0o777 if directory else 0o666) & ~_umask())


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file, fsync, rename, folder fsync).

    Raises
    ------
    EnvironmentFailure
        Disk full, read-only folder, no permission...: names ``path``, never the temporary file.
    """
    p = Path(path)
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", dir=p.parent)
    except OSError as exc:
        raise as_environment_failure(p, exc) from exc
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _umask_mode())
        os.replace(tmp, p)
        fsync_dir(p.parent)
    except OSError as exc:
        raise as_environment_failure(p, exc) from exc
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return p


def atomic_write_text(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> Path:
    return atomic_write_bytes(path, text.encode(encoding))
