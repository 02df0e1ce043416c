"""Capture pipeline benchmark: what the session store, sequencer and live fit cost on top of the frames.

    .venv/bin/python -m bench.capture [--sizes 128 256 512] [--positions 30]

For each image size: the time to simulate the frames alone (the floor on the simulated rig), a full
`rig capture` into a session (crash-safe writes, journal, fsync), the same with --fit, and the seconds from
the last frame to the model on disk. Prints a table and writes bench/out/capture.csv.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import time
from pathlib import Path

from cbm.io.session import SessionWriter
from cbm.lights import hemisphere
from cbm.patterns import PatternConfig
from cbm.plan import Plan
from cbm.synth.capture import SimOptics, projector_coords, simulate_frame
from cbm.synth.scene import light_dir, make_scene
from cbm.synth.spec import simulation_spec
from rig.capture import no_sleep, rig_from_simulation, run_capture
from rig.positions import parse_positions, positions_yaml

OUT = Path(__file__).resolve().parent / "out"


def simulate_only(size: int, plan: Plan) -> float:
    scene = make_scene("stone", (size, size), 0)
    opt = SimOptics()
    t0 = time.perf_counter()
    for pos in plan.positions:
        l = light_dir(pos.azimuth, pos.elevation)
        c = projector_coords(scene, l, opt)
        for p in plan.position_patterns():
            simulate_frame(scene, l, p, opt, 0, 1, c)
    return time.perf_counter() - t0


def capture(size: int, plan: Plan, fit: str | None) -> tuple[float, float | None]:
    sim = simulation_spec("stone", 0, (size, size), SimOptics())
    with tempfile.TemporaryDirectory() as d:
        w = SessionWriter.create(Path(d) / "S", plan, {"simulation": sim})
        t0 = time.perf_counter()
        _, summary = run_capture(rig_from_simulation(sim), w, fit=fit, sleep=no_sleep, progress=False)
        total = time.perf_counter() - t0
    return total, (summary or {}).get("ready_after_last_frame_s")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 512])
    ap.add_argument("--positions", type=int, default=30)
    ap.add_argument("--model", default="ptm")
    args = ap.parse_args()
    plan = Plan(tuple(parse_positions(positions_yaml(hemisphere(args.positions), 0.0))), PatternConfig())
    rows = []
    for size in args.sizes:
        sim = simulate_only(size, plan)
        cap, _ = capture(size, plan, None)
        capfit, ready = capture(size, plan, args.model)
        n = len(plan.frames())
        rows.append({"size": size, "frames": n, "simulate_s": round(sim, 3), "capture_s": round(cap, 3),
                     "capture_fit_s": round(capfit, 3), "store_overhead_ratio": round(cap / sim, 3),
                     "fit_overhead_ratio": round(capfit / cap, 3), "model_ready_after_last_frame_s": ready,
                     "frames_per_s": round(n / cap, 1)})
    OUT.mkdir(exist_ok=True)
    with open(OUT / "capture.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    keys = list(rows[0])
    print(" ".join(f"{k:>14s}" for k in keys))
    for r in rows:
        print(" ".join(f"{str(r[k]):>14s}" for k in keys))
    print(json.dumps({"csv": str(OUT / "capture.csv")}))


if __name__ == "__main__":
    main()
