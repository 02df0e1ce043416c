"""Viewer frame rate at 4 MP, measured by the page itself (its overlay line) in headless Chromium.

One command: ``.venv/bin/python -m bench.viewer [--size 256] [--frames 2]``. Fits PTM, HSH3 and CBM on a
simulated scene, writes each viewer page and runs the page's 4 MP benchmark (2048 x 2048 offscreen, the
model stretched over it). Headless Chromium here renders with SwiftShader (CPU), so these are software
numbers; on a desktop GPU the same page reports its own rate in the overlay ("frame rate at 4 MP" button).
Writes ``bench/out/viewer.csv``.
"""

from __future__ import annotations

import argparse
import csv
import re
import tempfile
import time
from pathlib import Path

import numpy as np

from cbm.data import FitInput
from cbm.io.viewer import browser_bench, find_browser, write_viewer
from cbm.lights import directions, hemisphere
from cbm.models import get
from cbm.synth.scene import make_scene

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--scene", default="stone")
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    args = ap.parse_args(argv)
    if find_browser() is None:
        print("no Chromium-family browser found (apt-get install chromium, or set CBM_BROWSER)")
        return 2
    l = directions(hemisphere(30, 15, 80))
    sc = make_scene(args.scene, (args.size, args.size), seed=0)
    d = np.stack([sc.direct(x) for x in l])
    g = np.stack([sc.global_(x) for x in l])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for kind in ("ptm", "hsh3", "cbm"):
            inp = FitInput(light_dirs=l, direct=d, global_=g) if kind == "cbm" else FitInput(light_dirs=l,
                                                                                           direct=d + g)
            page = write_viewer(Path(tmp) / kind, [(kind, get(kind).fit(inp))])
            t0 = time.perf_counter()
            line = browser_bench(page, frames=args.frames, timeout=1800)
            m = re.match(r"([\d.]+) fps at 4 MP .*?, ([\d.]+) ms/frame, (.*)\)$", line)
            fps, ms, renderer = (float(m.group(1)), float(m.group(2)), m.group(3)) if m else (None, None, line)
            rows.append({"kind": kind, "fps_4mp": fps, "ms_per_frame": ms, "renderer": renderer,
                         "page_bytes": page.stat().st_size, "wall_s": time.perf_counter() - t0})
            print(f"{kind:6s} {fps} fps at 4 MP ({ms} ms/frame)  [{renderer}]  page {page.stat().st_size} B")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "viewer.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
