"""The command-line frame shared by `rig` and `cbm`: subcommands live one per module in a `commands`
package, each exposing `register(subparsers)`, which adds a parser whose `handler(args) -> int` is set with
`set_defaults(handler=...)`. User errors print one line and exit 2; nothing prints a traceback unless
CBM_RIG_DEBUG=1."""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import sys
from collections.abc import Sequence
from types import ModuleType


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
        return int(args.handler(args) or 0)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except user_errors as exc:
        if os.environ.get("CBM_RIG_DEBUG"):
            raise
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug, not the user's fault: still one line, and a way to see more
        if os.environ.get("CBM_RIG_DEBUG"):
            raise
        print(f"{prog}: internal error: {type(exc).__name__}: {exc} (set CBM_RIG_DEBUG=1 for the traceback)",
              file=sys.stderr)
        return 1
