"""The command-line frame shared by `rig` and `cbm`: subcommands live one per module in a `commands`
package, each exposing `register(subparsers)`, which adds a parser whose `handler(args) -> int` is set with
`set_defaults(handler=...)`.

The one error path of both tools (nothing prints a traceback unless CBM_RIG_DEBUG=1):

- bad input (the user's errors, ``InputError``, ``ConfigError``, a missing file): one line, exit 2;
- the environment (disk full, read-only, no permission, an I/O error; ``EnvironmentFailure`` or any other
  OSError): one line naming the target file, what to do and how to continue (the error's ``hint``), exit 1;
- stdout closed by its reader (``rig ... | head``): quiet, exit 1;
- Ctrl-C: exit 130; a bug: one line "internal error", exit 1.
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import importlib
import logging
import os
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType

from cbm.errors import CbmError, EnvironmentFailure, add_hint, remedy


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        # argparse's own usage dump is long; keep the contract of one line and exit 2.
        self.exit(2, f"{self.prog}: error: {message}\n")


def run_cli(prog: str, description: str, commands_pkg: ModuleType, argv: Sequence[str] | None,
            user_errors: tuple[type[BaseException], ...]) -> int:
    parser = _Parser(prog=prog, description=description)
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress details")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    for mod in sorted(pkgutil.iter_modules(commands_pkg.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands_pkg.__name__}.{mod.name}").register(sub)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format=f"{prog}: %(message)s")
    try:
        rc = int(args.handler(args) or 0)
        sys.stdout.flush()  # here, not at exit: a reader that went away is then answered below
        return rc
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError as exc:
        if os.environ.get("CBM_RIG_DEBUG"):
            raise
        if exc.filename is None:  # our stdout's reader went away (`| head`): nothing to say, nobody to say it to
            _silence_stdout()
            return 1
        return _environment_error(prog, exc)
    except OSError as exc:
        if os.environ.get("CBM_RIG_DEBUG"):
            raise
        return _environment_error(prog, exc) if is_environment(exc) else _user_error(prog, exc)
    except user_errors as exc:
        if os.environ.get("CBM_RIG_DEBUG"):
            raise
        return _user_error(prog, exc)
    except Exception as exc:  # a bug, not the user's fault: still one line, and a way to see more
        if os.environ.get("CBM_RIG_DEBUG"):
            raise
        print(f"{prog}: internal error: {type(exc).__name__}: {exc} (set CBM_RIG_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return 1


def is_environment(exc: OSError) -> bool:
    """Whether an OSError is the machine's failure (exit 1), not the user's (a missing file, a folder where
    a file was expected, a name too long: exit 2)."""
    if isinstance(exc, EnvironmentFailure):
        return True
    return not (isinstance(exc, FileNotFoundError | IsADirectoryError | NotADirectoryError | FileExistsError)
                or exc.errno == errno.ENAMETOOLONG)


def _say(line: str) -> None:
    with contextlib.suppress(OSError):  # stderr itself may be gone
        print(line, file=sys.stderr)


def _user_error(prog: str, exc: BaseException) -> int:
    if isinstance(exc, OSError) and exc.strerror and not isinstance(exc, CbmError):
        # "[Errno 17] File exists: 'x'" as "x: File exists"; a rename names its target, not the temporary
        msg = f"{exc.filename2 or exc.filename or 'output'}: {exc.strerror}"
    else:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    _say(f"{prog}: error: {msg}")
    return int(getattr(exc, "exit_code", 2))  # a busy session or a failed session write: 1 (the environment)


def _first_failure(exc: OSError) -> OSError:
    """The environment failure that started it: a full disk that fails a frame also fails the cleanup that
    records the stop (a manifest write), and the frame is what the user needs to hear about."""
    first, seen = exc, {id(exc)}
    above: BaseException = exc
    cur = exc.__context__
    while cur is not None and id(cur) not in seen:
        seen.add(id(cur))
        worded = cur is above.__cause__  # `raise ... from cur`: the same failure, worded above
        if (not worded and isinstance(cur, OSError) and is_environment(cur) and cur.errno == exc.errno
                and (isinstance(cur, EnvironmentFailure) or cur.filename is not None)):
            first = cur
        above, cur = cur, cur.__context__
    if first is not exc and getattr(exc, "hint", None):
        add_hint(first, exc.hint)  # type: ignore[attr-defined]
    return first


def _environment_error(prog: str, exc: OSError) -> int:
    exc = _first_failure(exc)
    if isinstance(exc, EnvironmentFailure):
        what = str(exc)
    else:
        target = exc.filename2 or exc.filename or "standard output"  # print() raises without a file name
        what = f"cannot access {target}: {exc.strerror or exc}"
    fix = remedy(exc)
    then = getattr(exc, "hint", None) or "run the command again"
    _say(f"{prog}: error: {what}; {fix + ', then ' if fix else ''}{then}")
    return 1


def _silence_stdout() -> None:
    """Point stdout at /dev/null so that the interpreter's final flush does not report the broken pipe."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        fd = sys.stdout.fileno()
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, fd)
        os.close(devnull)
