"""Speed against accuracy: every registered method on the simulator's scenes at held-out lights.

    .venv/bin/python -m bench.speed_accuracy [--out bench/out] [--scenes stone cloth] [--lp DATASET.lp] [--quick]

One command for `cbm bench --no-stability` (the library is cbm.benchmark): writes bench/out/bench.csv,
bench_summary.csv and pareto.png and prints the table.
"""

from __future__ import annotations

import sys

from cbm.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", "--no-stability", *sys.argv[1:]]))
