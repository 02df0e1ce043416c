"""Stability sweeps: held-out error of each method against one condition at a time (lights, elevation range,
noise, saturation, shadow density, specular sharpness, separation black level and blur), breakdown points marked.

    .venv/bin/python bench/stability.py [--out bench/out] [--sweeps lights,elevation] [--sweep-size 48] [--quick]

One command for `cbm bench --only-stability` (the library is cbm.benchmark): writes bench/out/stability_*.csv,
stability_*.png and stability.png and prints the breakdown points.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from cbm.cli import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(["bench", "--only-stability", *sys.argv[1:]]))
