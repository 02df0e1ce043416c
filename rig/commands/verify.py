"""rig verify: check every frame of a session against its journal (size, SHA-256), and the session for
missing frames, unjournaled files and symbolic links."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("verify", help="check a session's frames against its journal")
    p.add_argument("session")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from cbm.io.session import verify_session

    v = verify_session(args.session)
    if v.ok:
        print(f"rig: {v.root}: {v.frames_ok} of {v.frames_total} frames verified (size and SHA-256 match the "
              f"journal); session {v.status}")
        return 0
    for p in v.problems:
        print(f"rig: {v.root}: {p}", file=sys.stderr)
    print(f"rig: {v.root}: {len(v.problems)} problem(s); {v.frames_ok} of {v.frames_total} frames verified. "
          f"A capture is repaired with: rig capture --resume {v.root}", file=sys.stderr)
    return 2
