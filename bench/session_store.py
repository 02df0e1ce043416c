"""Session store benchmark: what a frame write costs (encode, read back and decode, rename, fsyncs, journal).

    .venv/bin/python bench/session_store.py [--sizes 256 512] [--frames 60]

Writes the same uint16 RGB frame `--frames` times per size through `SessionWriter.write_frame` into a
temporary session and reports milliseconds per frame and MB/s. Prints a table and writes
bench/out/session_store.csv.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from cbm.io.benchreport import write_csv
from cbm.io.session import SessionWriter
from cbm.lights import hemisphere
from cbm.patterns import PatternConfig
from cbm.plan import Plan
from rig.positions import parse_positions, positions_yaml

OUT = Path(__file__).resolve().parent / "out"


def per_frame(size: int, frames: int, fmt: str) -> float:
    positions = -(-frames // 10)
    plan = Plan(tuple(parse_positions(positions_yaml(hemisphere(max(6, positions)), 0.0))), PatternConfig(),
                frame_format=fmt)  # type: ignore[arg-type]
    img = np.random.default_rng(0).integers(0, 65535, (size, size, 3), dtype=np.uint16)
    with tempfile.TemporaryDirectory(dir=OUT) as d:
        w = SessionWriter.create(Path(d) / "S", plan, {"simulation": None})
        specs = plan.frames()[:frames]
        t0 = time.perf_counter()
        for spec in specs:
            w.write_frame(spec, img)
        dt = time.perf_counter() - t0
        w.close()
    return dt / len(specs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--formats", nargs="+", default=["tif"])
    args = ap.parse_args()
    OUT.mkdir(exist_ok=True)
    rows = []
    for fmt in args.formats:
        for size in args.sizes:
            t = per_frame(size, args.frames, fmt)
            rows.append({"format": fmt, "size": size, "frames": args.frames, "ms_per_frame": round(1e3 * t, 2),
                         "MB_per_s": round(size * size * 6 / t / 1e6, 1)})
    path = write_csv(rows, OUT / "session_store.csv")
    print(f"{'format':>6s} {'size':>5s} {'ms/frame':>9s} {'MB/s':>6s}")
    for r in rows:
        print(f"{r['format']:>6s} {r['size']:5d} {r['ms_per_frame']:9.2f} {r['MB_per_s']:6.1f}")
    print(f"# {args.frames} frames per row; {path}")

if __name__ == "__main__":
    main()
