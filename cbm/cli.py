"""`cbm`: separate, fit, render, evaluate, export. Each subcommand is a module in cbm.commands."""

from __future__ import annotations

from collections.abc import Sequence

from cbm import commands
from cbm.cli_common import run_cli
from cbm.errors import CbmError


def main(argv: Sequence[str] | None = None) -> int:
    user_errors: tuple[type[BaseException], ...] = (CbmError, FileNotFoundError, IsADirectoryError,
                                                     NotADirectoryError, PermissionError)
    return run_cli("cbm", __doc__ or "", commands, argv, user_errors)
