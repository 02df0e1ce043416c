"""Memory of one distributed tile task, per image size: what a Dask worker holds while it fits a band.

    .venv/bin/python bench/task_memory.py [--megapixels 1 2 4] [--lights 30] [--kind cbm-rti] [--tiles 2]
        [--environ NAME=VALUE ...]

For each size, the input of bench/scale_out.py (cached under bench/out/inputs/) is prepared as the Dask
client prepares it (``BandedInput``: from the bands, never the whole stack), its state staged as files
(``stage_state``), and ``--tiles`` tiles from the middle of the image are fitted one after another in a
fresh child process as a worker runs them (``cbm.distributed._fit_tiles``: the staged state memory-mapped,
the band read by path; the environment a Dask nanny gives its workers). Reported per size: the band's
pixels (its window, context rows included), the traced peak of each task (``tracemalloc``: numpy's
allocations, above what the process held before the task), the child's peak resident memory
(``VmHWM``: interpreter, libraries and the mapped pages included), the task's CPU seconds and the
prepare's. ``--environ``: the same tasks again with each variable set (glibc's malloc knobs, say).
Prints a table and writes bench/out/task_memory.csv.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import pickle
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Any

OUT = Path(__file__).resolve().parent / "out"


def child(state: str) -> dict[str, Any]:
    """Run the tasks described in the pickle ``state`` (bands, kind, windows, broadcast options)."""
    from scale_out import hwm_mb

    from cbm.distributed import _fit_tiles

    with open(state, "rb") as f:
        job = pickle.load(f)
    peaks, cpu = [], []
    tracemalloc.start()
    for a0, a1, r0, r1 in job["windows"]:
        tracemalloc.reset_peak()
        before = tracemalloc.get_traced_memory()[0]
        c0 = time.process_time()
        tile = _fit_tiles(job["bands"], job["kind"], ((a0, a1, (r0 - a0, r1 - a0)),), False, job["opts"])
        cpu.append(time.process_time() - c0)
        peaks.append((tracemalloc.get_traced_memory()[1] - before) / 1e6)
        del tile
    return {"traced_mb": peaks, "rss_mb": hwm_mb(), "cpu_s": cpu}


def _worker_environ() -> dict[str, str]:
    """The environment a Dask nanny gives its worker process (``distributed.nanny.pre-spawn-environ``:
    glibc's trim threshold, one BLAS thread)."""
    import dask.config
    import distributed  # noqa: F401 (its defaults into dask.config)

    extra = dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {}
    return {**os.environ, **{str(k): str(v) for k, v in extra.items()}}


def measure(megapixels: float, lights: int, kind: str, tiles: int,
            environs: list[dict[str, str]]) -> list[dict[str, Any]]:
    from scale_out import cached_input

    from cbm import models as registry
    from cbm.distributed import BandedInput, LpBands, _staging, bands_of, open_source, stage_state
    from cbm.fit import DEFAULT_TILE_PIXELS, TilePlan

    lp = cached_input(megapixels, lights)
    spec = registry.get(kind)
    src = open_source(lp)
    h, w, _ = src.shape
    plan = TilePlan.of(spec, {}, (h, w), DEFAULT_TILE_PIXELS)
    mid = len(plan.windows) // 2
    windows = plan.windows[max(0, mid - tiles // 2): max(0, mid - tiles // 2) + tiles]
    with bands_of(src, None) as bands, _staging(OUT) as folder:
        assert isinstance(bands, LpBands)
        c0 = time.process_time()
        opts: dict[str, Any] = {}
        if spec.prepare is not None:
            opts = dict(spec.prepare(BandedInput(bands), tile_pixels=DEFAULT_TILE_PIXELS))  # type: ignore[arg-type]
        prepare_cpu = time.process_time() - c0
        job = {"bands": bands, "kind": kind, "windows": windows, "opts": stage_state(opts, folder)}
        del opts
        state = folder / "job.pickle"
        with open(state, "wb") as f:
            pickle.dump(job, f)
        runs = []
        for extra in environs:
            out = subprocess.run([sys.executable, __file__, "--child", str(state)], capture_output=True, text=True,
                                 check=True, env={**_worker_environ(), **extra})
            runs.append((extra, json.loads(out.stdout.strip().splitlines()[-1])))
    band_px = max((a1 - a0) * w for a0, a1, _, _ in windows)
    return [{"kind": kind, "megapixels": megapixels, "shape": f"{h}x{w}", "tasks": len(plan.windows),
             "band_px": band_px, "environ": " ".join(f"{k}={v}" for k, v in extra.items()) or "nanny",
             "traced_peak_mb": round(max(res["traced_mb"]), 1),
             "traced_kb_per_band_px": round(max(res["traced_mb"]) * 1e3 / band_px, 2),
             "task_rss_mb": round(res["rss_mb"]), "task_cpu_s": round(max(res.get("cpu_s", [0.0])), 1),
             "prepare_cpu_s": round(prepare_cpu, 1)} for extra, res in runs]


def main() -> None:
    if len(sys.argv) > 2 and sys.argv[1] == "--child":
        print(json.dumps(child(sys.argv[2])))
        return
    ap = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    ap.add_argument("--megapixels", type=float, nargs="+", default=[1.0, 2.0, 4.0])
    ap.add_argument("--lights", type=int, default=30)
    ap.add_argument("--kind", default="cbm-rti")
    ap.add_argument("--tiles", type=int, default=2)
    ap.add_argument("--environ", nargs="*", default=[], metavar="NAME=VALUE",
                    help="also run the tasks with each of these set (e.g. MALLOC_MMAP_THRESHOLD_=131072)")
    a = ap.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    rows = []
    environs: list[dict[str, str]] = [{}]
    environs += [{k: v} for k, v in (e.split("=", 1) for e in a.environ)]
    for mp in a.megapixels:
        for r in measure(mp, a.lights, a.kind, a.tiles, environs):
            rows.append(r)
            print(" | ".join(f"{k}={v}" for k, v in r.items()), file=sys.stderr, flush=True)
    cols = list(rows[0])
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols))
    with open(OUT / "task_memory.csv", "w", newline="", encoding="utf-8") as f:
        wr = csv.DictWriter(f, fieldnames=cols)
        wr.writeheader()
        wr.writerows(rows)
    print(OUT / "task_memory.csv")


if __name__ == "__main__":
    main()
