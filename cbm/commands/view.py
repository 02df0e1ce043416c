"""`cbm view MODEL [--with OTHER]`: write the WebGL2 viewer page to a temporary folder and print its path."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("view", help="write a viewer page for MODEL to a temporary folder and print its path")
    p.add_argument("model", help="model folder, .ptm or .rti")
    p.add_argument("--with", dest="other", help="a second model shown beside it (e.g. the PTM of the same set)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import tempfile
    from pathlib import Path

    from cbm.io.loaders import load_any
    from cbm.io.viewer import write_viewer

    models = [(Path(args.model).name, load_any(args.model))]
    if args.other:
        models.insert(0, (Path(args.other).name, load_any(args.other)))
    folder = tempfile.mkdtemp(prefix="cbm-view-")
    print(write_viewer(folder, models, title=f"cbm viewer: {Path(args.model).name}"))
    return 0
