"""rig check: connect to each device of a rig.yaml, read back identity and settings, show what differs."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("check", help="connect to each configured device and report (non-zero exit on failure)")
    p.add_argument("--rig", required=True, metavar="RIG_YAML", help="rig configuration file")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from rig.check import check_rig, format_table
    from rig.config import load_rig_config

    rows = check_rig(load_rig_config(args.rig))
    print(format_table(rows))
    return 1 if any(r.status == "FAIL" for r in rows) else 0
