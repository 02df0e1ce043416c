"""`rig`: capture, replay, positions, check. Each subcommand is a module in rig.commands."""

from __future__ import annotations

from collections.abc import Sequence

from cbm.cli_common import run_cli
from cbm.errors import CbmError
from rig import commands
from rig.errors import RigError


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli("rig", __doc__ or "", commands, argv,
                   (RigError, CbmError, FileNotFoundError, IsADirectoryError, NotADirectoryError,
                    PermissionError))
