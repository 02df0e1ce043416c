"""Errors of cbm. `InputError` is the user's fault (bad file, bad option): the CLI prints its message as one
line and exits 2. `EnvironmentFailure` is the machine's (disk full, read-only, no permission): the CLI prints
one line naming the file that could not be written or read, what to do, and exits 1.

Any exception may carry a ``hint`` attribute (see :func:`add_hint` and :func:`hint_on_error`): how to continue
after fixing the cause (for a capture: the ``rig capture --resume S`` command). The CLI prints it after the
message, on the same line."""

from __future__ import annotations

import contextlib
import errno
import os
from collections.abc import Iterator


class CbmError(Exception):
    """Base of cbm errors."""


class InputError(CbmError, ValueError):
    """Bad input; the message names the file/field and what was expected."""


class SessionError(CbmError):
    """A session folder is missing, corrupt or does not match what was asked (the CLIs exit 2)."""


# what the user can do about each environment errno (the first half of the hint)
_REMEDY = {
    errno.ENOSPC: "free some space",
    errno.EDQUOT: "free some space (disk quota exceeded)",
    errno.EFBIG: "write to a file system that takes larger files",
    errno.EROFS: "choose a writable folder",
    errno.EACCES: "check the permissions",
    errno.EPERM: "check the permissions",
    errno.EIO: "check the disk or device",
}


class EnvironmentFailure(CbmError, OSError):
    """The file system or the machine failed while reading or writing ``target``.

    Carries the errno and the target file (the file the user asked for, never a temporary beside it), so
    that the CLI can print ``cannot write TARGET: No space left on device; free some space, then ...``.
    Being an `OSError`, it is caught wherever OSErrors are.

    Parameters
    ----------
    target : the file or folder the operation was for.
    cause : the OSError that was raised.
    action : "write" or "read".
    hint : how to continue once the cause is fixed (default: run the command again).
    """

    def __init__(self, target: str | os.PathLike[str], cause: OSError, action: str = "write",
                 hint: str | None = None) -> None:
        super().__init__(cause.errno, cause.strerror or str(cause))
        self.target = str(target)
        self.action = action
        self.hint = hint

    def __str__(self) -> str:
        return f"cannot {self.action} {self.target}: {self.strerror}"

    def __reduce__(self):  # type: ignore[no-untyped-def]  # pickles (worker processes) with its own signature
        return (type(self), (self.target, OSError(self.errno, self.strerror), self.action, self.hint))


def remedy(exc: OSError) -> str:
    """What to do about an environment error, from its errno ('' when there is nothing specific)."""
    return _REMEDY.get(exc.errno or 0, "")


def add_hint(exc: BaseException, hint: str) -> BaseException:
    """Set ``exc.hint`` (how to continue) unless it already has one; returns ``exc``."""
    if not getattr(exc, "hint", None):
        with contextlib.suppress(AttributeError):  # exceptions with __slots__ take no attributes
            exc.hint = hint  # type: ignore[attr-defined]
    return exc


@contextlib.contextmanager
def hint_on_error(hint: str) -> Iterator[None]:
    """Attach ``hint`` to any OSError (disk full, read-only, ...) raised in the block, e.g.
    ``with hint_on_error(f"continue with: rig capture --resume {root}"): ...``."""
    try:
        yield
    except OSError as exc:
        add_hint(exc, hint)
        raise


def as_environment_failure(target: str | os.PathLike[str], exc: OSError, action: str = "write"
                           ) -> OSError:
    """``exc`` as an `EnvironmentFailure` about ``target``, or ``exc`` itself when it is not one of the
    machine's failures (a missing file, a name that is a folder: the caller's own errors)."""
    if isinstance(exc, EnvironmentFailure) or isinstance(exc, FileNotFoundError | IsADirectoryError
                                                          | NotADirectoryError | FileExistsError):
        return exc
    return EnvironmentFailure(target, exc, action, getattr(exc, "hint", None))
