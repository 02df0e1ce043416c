"""Stability sweeps: held-out error of each method against one condition at a time (lights, elevation range,
noise, saturation, shadow density, specular sharpness, separation black level and blur), breakdown points marked.

    .venv/bin/python -m bench.stability [--out bench/out] [--sweeps lights,elevation] [--sweep-size 48] [--quick]

One command for `cbm bench --only-stability` (the library is cbm.benchmark): writes bench/out/stability_*.csv,
stability_*.png and stability.png and prints the breakdown points.
"""

from __future__ import annotations

import sys

from cbm.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", "--only-stability", *sys.argv[1:]]))
