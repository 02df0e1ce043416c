"""`cbm report SESSION_OR_INPUT_OR_MODEL --out report.html`: a single self-contained HTML report."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("report", help="one HTML page: capture summary, components, held-out renders, errors")
    p.add_argument("source", help="a rig session, an INPUT (.lp, cbm separate output) or a MODEL")
    p.add_argument("--out", required=True, help="report .html file")
    p.add_argument("--kinds", default="validated,cbm,ptm,hsh3",
                   help="models to fit and compare (comma-separated)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from cbm.io.report import write_report

    kinds = tuple(k.strip() for k in args.kinds.split(",") if k.strip())
    print(write_report(args.source, args.out, kinds=kinds))
    return 0
