"""rig positions: print well-spread light positions as YAML, or check a positions file."""

from __future__ import annotations

import argparse
import sys

from cbm.lights import hemisphere
from rig.errors import ConfigError
from rig.positions import light_set_warnings, load_positions, positions_yaml


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("positions", help="generate or check light positions")
    s = p.add_subparsers(dest="positions_command", required=True)
    h = s.add_parser("hemisphere", help="print N positions spread over the hemisphere as YAML")
    h.add_argument("--count", type=int, default=30)
    h.add_argument("--min-elevation", type=float, default=15.0)
    h.add_argument("--max-elevation", type=float, default=80.0)
    h.add_argument("--settle", type=float, default=0.5, help="settle time after each move, seconds")
    h.set_defaults(handler=_hemisphere)
    c = s.add_parser("check", help="validate a positions file and list it")
    c.add_argument("file")
    c.set_defaults(handler=_check)


def _hemisphere(args: argparse.Namespace) -> int:
    if not (1 <= args.count <= 10000):
        raise ConfigError(f"--count: expected 1..10000, got {args.count}")
    if not (0 < args.min_elevation <= args.max_elevation <= 90):
        raise ConfigError("--min-elevation/--max-elevation: expected 0 < min <= max <= 90, got "
                          f"{args.min_elevation}, {args.max_elevation}")
    print(positions_yaml(hemisphere(args.count, args.min_elevation, args.max_elevation), args.settle), end="")
    return 0


def _check(args: argparse.Namespace) -> int:
    ps = load_positions(args.file)
    for p in ps:
        print(f"{p.name:>8s}  azimuth {p.azimuth:8.3f}  elevation {p.elevation:7.3f}  settle {p.settle_s:g} s")
    for w in light_set_warnings(ps):
        print(f"rig: warning: {w}", file=sys.stderr)
    print(f"{len(ps)} positions OK")
    return 0
