"""Speed: fits against the read floor, renders in Mpx/s, measured side by side in one run.

    .venv/bin/python -m bench.speed [--size 1024] [--lights 30] [--repeats 3] [--out bench/out] [--quick]
                                    [--models ptm hsh3 cbm validated] [--formats png16 jpg] [--profile]
                                    [--capture MODEL [--arm-speed 60] [--frame-s S] [--capture-only]]

Simulates a 30-light RTI capture (a bumpy, glossy, colour-varying surface) as 16-bit PNG and as JPEG, then
measures in CPU seconds (``time.process_time``, all threads) and wall seconds:

- the **read floor**: one process reading the same files once with OpenImageIO into a float32 stack;
- ``read_input`` (the project's reader: decode, sRGB -> linear, saturation mask), taken in turns with the
  floor (the best of ``--repeats`` each), so a change of the machine's load shows in both;
- on the JPEGs, the streamed fits of ``ptm`` and ``hsh3`` (``cbm.stream``: what ``cbm fit`` runs there, read and
  fit in one pass with no image stack), taken in the same turns;
- each model's fit (``cbm.fit.fit_model``) on what ``read_input`` gave (the best of ``--repeats``; one run
  for the slow fits, cbm and validated), and read + fit together as a ratio to the read floor (what
  ``cbm fit X.lp --model M`` costs beyond writing the model);
- rendering each model at the capture's lights in Mpx/s per core of CPU time: ``Model.render`` (linear
  values) and the file arrays ``cbm render --lp`` writes (PNG for the JPEGs' sRGB, 16-bit TIFF otherwise);
- with ``--capture MODEL``: ``rig capture --fit`` on the simulated rig at ``--size`` with an arm of
  ``--arm-speed`` degrees per second, and how long after the last frame the model was on disk.

Prints the table, then one line per acceptance goal of issue 17 that the run measured, and writes
``speed.csv`` under ``--out``. relight-cli's PTM rows come from ``bench/relight_cli.py`` (skipped without the binary).
``--profile`` also prints cProfile's top functions of ``cbm fit X.lp --model ptm`` per format.
"""

from __future__ import annotations

import argparse
import csv
import time
from collections.abc import Callable
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from bench import relight_cli
from cbm.lights import directions, hemisphere

SLOW = ("cbm", "cbm-res", "validated")  # fitted once per format (tens of seconds each at 1024^2 on 2 cores)
STREAMED = ("ptm", "hsh3")  # kinds whose streamed fit (cbm.stream, what `cbm fit` runs on JPEGs) gets a JPEG row


def surface(size: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A size x size test surface: unit normals (H, W, 3), albedo (H, W, 3), specular weight (H, W)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size].astype(np.float32) / np.float32(size)
    hgt = np.zeros((size, size), np.float32)
    for _ in range(12):
        fx, fy, ph = rng.uniform(2, 24), rng.uniform(2, 24), rng.uniform(0, 2 * np.pi)
        hgt += np.float32(rng.uniform(0.002, 0.01)) * np.sin(2 * np.pi * (fx * x + fy * y) + ph)
    gy, gx = np.gradient(hgt * size)
    n = np.stack([-gx, -gy, np.ones_like(gx)], axis=-1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    albedo = np.stack([0.55 + 0.3 * np.sin(7 * x), 0.45 + 0.3 * np.cos(5 * y), 0.4 + 0.2 * x], -1)
    spec = (0.3 * (np.sin(11 * x + 3 * y) > 0)).astype(np.float32)
    return n.astype(np.float32), albedo.astype(np.float32), spec


def shade(n: np.ndarray, albedo: np.ndarray, spec: np.ndarray, light: np.ndarray) -> np.ndarray:
    """Linear radiance (H, W, 3): Lambert + a Blinn-Phong lobe, viewed from +z."""
    l = np.asarray(light, np.float32)
    ndl = np.maximum(n @ l, 0.0)
    h = l + np.array([0, 0, 1], np.float32)
    h /= np.linalg.norm(h)
    lobe = spec * np.maximum(n @ h, 0.0) ** 40 * (ndl > 0)
    return np.clip(0.8 * (albedo * ndl[..., None] + lobe[..., None]), 0.0, 1.0)


def make_capture(folder: Path, size: int, n_lights: int) -> dict[str, Path]:
    """Write the simulated capture as ``png16/lights.lp`` (16-bit linear PNG) and ``jpg/lights.lp``
    (8-bit sRGB JPEG, quality 95); returns {format: .lp path}. Existing files of the same size are kept."""
    from cbm.io.images import linear_to_srgb, write_image
    from cbm.io.lp import write_lp

    lights = directions(hemisphere(n_lights))
    out = {"png16": folder / "png16" / "lights.lp", "jpg": folder / "jpg" / "lights.lp"}
    stamp = folder / f"made-{size}-{n_lights}"
    if stamp.is_file() and all(p.is_file() for p in out.values()):
        return out
    n, albedo, spec = surface(size)
    names = {k: [] for k in out}  # type: dict[str, list[str]]
    for i, l in enumerate(lights):
        img = shade(n, albedo, spec, l)
        for fmt, ext in (("png16", "png"), ("jpg", "jpg")):
            name = f"img_{i:03d}.{ext}"
            if fmt == "png16":
                arr = np.round(img * 65535).astype(np.uint16)
            else:
                arr = np.round(linear_to_srgb(img) * 255).astype(np.uint8)
            write_image(out[fmt].parent / name, arr, fsync=False, verify=False)
            names[fmt].append(name)
    for fmt, lp in out.items():
        write_lp(lp, names[fmt], lights)
    stamp.write_text("ok\n")
    return out


def best_of(fn: Callable[[], Any], repeats: int) -> tuple[float, float, Any]:
    """(best CPU seconds, best wall seconds, last result) over ``repeats`` calls."""
    cpu, wall, res = [], [], None
    for _ in range(max(1, repeats)):
        res = None  # drop the previous result first: two 1024^2 stacks at once only add memory pressure
        c0, w0 = time.process_time(), time.perf_counter()
        res = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return min(cpu), min(wall), res


def read_floor(paths: list[Path]) -> np.ndarray:
    """The floor: every file read once with OpenImageIO (as stored), then into one float32 stack."""
    import OpenImageIO as oiio

    stack: np.ndarray | None = None
    for i, p in enumerate(paths):
        inp = oiio.ImageInput.open(str(p))
        if inp is None:
            raise SystemExit(f"{p}: {oiio.geterror()}")
        spec = inp.spec()
        if stack is None:
            stack = np.empty((len(paths), spec.height, spec.width, spec.nchannels), np.float32)
        stack[i] = inp.read_image(0, 0, 0, spec.nchannels, "float")
        inp.close()
    assert stack is not None
    return stack


def measure(lps: dict[str, Path], models: list[str], repeats: int) -> list[dict[str, Any]]:
    """The rows of the table: one per (format, what)."""
    from cbm.fit import fit_model
    from cbm.io.inputs import read_input
    from cbm.io.lp import read_lp
    from cbm.stream import fit_streamed

    rows: list[dict[str, Any]] = []
    for fmt, lp_path in lps.items():
        lp = read_lp(lp_path)
        dirs = np.asarray(lp.directions)
        streamed: dict[str, Callable[[], Any]] = {
            k: partial(fit_streamed, lp_path, k) for k in models if k in STREAMED} if fmt == "jpg" else {}
        (fc, fw), (rc, rw), inp, turns = _floor_and_read(list(lp.paths), partial(read_input, lp_path), repeats,
                                                         streamed)
        npx = inp.shape[0] * inp.shape[1]
        rows.append(_row(fmt, "read floor (OIIO -> float32)", fc, fw, fc, fw))
        rows.append(_row(fmt, "read_input", rc, rw, fc, fw))
        rows += [_row(fmt, f"{k}, streamed: read + fit", c, w, fc, fw) for k, (c, w) in turns.items()]
        file_fmt = "png" if inp.encoding == "srgb" else "tif"  # what `cbm render --lp` writes by default
        for kind in models:
            c, w, model = best_of(partial(fit_model, inp, kind), 1 if kind in SLOW else repeats)
            rows.append(_row(fmt, f"{kind}: read + fit", rc + c, rw + w, fc, fw))
            c2, w2, _ = best_of(partial(model.render, dirs, encoded=False), repeats)
            rows.append(_row(fmt, f"{kind}: render {len(dirs)} lights", c2, w2, None, None,
                             len(dirs) * npx / 1e6 / max(c2, 1e-9)))
            c3, w3, _ = best_of(partial(_render_files, model, dirs, file_fmt), repeats)
            rows.append(_row(fmt, f"{kind}: render {len(dirs)} lights to {file_fmt} arrays", c3, w3, None,
                             None, len(dirs) * npx / 1e6 / max(c3, 1e-9)))
            if kind in SLOW:  # what `cbm render MODEL --lp` does: nothing cached (a CBM marches its horizons)
                c4, w4 = _cold_render(model, dirs, file_fmt)
                rows.append(_row(fmt, f"{kind}: render {len(dirs)} lights to {file_fmt} arrays, model from its file",
                                 c4, w4, None, None, len(dirs) * npx / 1e6 / max(c4, 1e-9)))
            del model
        del inp
        if fmt == "jpg":  # relight-cli's PTM on the same JPEGs, in the same run (bench/relight_cli.py)
            rows += [_row(fmt, r["what"], r["cpu_s"], r["wall_s"], fc, fw)
                     for r in relight_cli.speed_rows(fmt, lp_path, repeats)]
    return rows


def _floor_and_read(paths: list[Path], read: Callable[[], Any], repeats: int,
                    others: dict[str, Callable[[], Any]] | None = None
                    ) -> tuple[tuple[float, float], tuple[float, float], Any, dict[str, tuple[float, float]]]:
    """The best (CPU, wall) seconds of the read floor, of ``read`` and of each of ``others`` (streamed fits:
    read + fit in one), taken in turns (floor, read, others, floor, read, ...) so that a change of the machine's
    load between them shows in all; ``read``'s result; and the others' best (CPU, wall) by name."""
    floor_c, floor_w, read_c, read_w, res = [], [], [], [], None
    times: dict[str, list[tuple[float, float]]] = {k: [] for k in others or {}}
    read_floor(paths[:1])  # OpenImageIO's import is not the floor
    for _ in range(max(1, repeats)):
        c, w, stack = best_of(partial(read_floor, paths), 1)
        del stack
        floor_c.append(c)
        floor_w.append(w)
        res = None
        c, w, res = best_of(read, 1)
        read_c.append(c)
        read_w.append(w)
        for k, fn in (others or {}).items():
            c, w, _ = best_of(fn, 1)
            times[k].append((c, w))
    best = {k: (min(c for c, _ in v), min(w for _, w in v)) for k, v in times.items()}
    return (min(floor_c), min(floor_w)), (min(read_c), min(read_w)), res, best


GOALS = (  # (format, row, column, "<=" or ">=", goal): issue 17's acceptance, as this table measures it
    ("png16", "ptm: read + fit", "cpu_x_floor", "<=", 1.2),
    ("jpg", "ptm: read + fit", "cpu_x_floor", "<=", 1.2),
    ("jpg", "ptm, streamed: read + fit", "cpu_x_floor", "<=", 1.2),
    ("png16", "validated: read + fit", "cpu_x_floor", "<=", 3.0),
    ("jpg", "validated: read + fit", "cpu_x_floor", "<=", 3.0),
    ("png16", "ptm: render", "mpx_s_core", ">=", 50.0),
    ("jpg", "ptm: render", "mpx_s_core", ">=", 50.0),
    ("png16", "cbm: render", "mpx_s_core", ">=", 10.0),
    ("jpg", "cbm: render", "mpx_s_core", ">=", 10.0),
    ("png16", "cbm-res: render", "mpx_s_core", ">=", 10.0),
    ("jpg", "cbm-res: render", "mpx_s_core", ">=", 10.0),
    ("capture", "model on disk after the last frame", "wall_s", "<=", 2.0),
)


def acceptance(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One line per goal of :data:`GOALS` that this run measured (a row whose ``what`` starts with the goal's
    row name; the best of several, e.g. a render and a render to file arrays), and against relight-cli's
    PTM where :func:`reference_rows` gave it (``--model ptm`` <= 0.7x, validated <= 2x its CPU seconds)."""
    out = []
    for fmt, what, col, op, goal in GOALS:
        vals = [float(r[col]) for r in rows if r["format"] == fmt and str(r["what"]).startswith(what)
                and r[col] != ""]
        if vals:
            v = min(vals) if op == "<=" else max(vals)
            out.append({"goal": f"{fmt} {what} {col} {op} {goal:g}", "value": v,
                        "ok": v <= goal if op == "<=" else v >= goal})
    for fmt in ("png16", "jpg"):
        ref = [float(r["cpu_s"]) for r in rows if r["format"] == fmt and r["what"] == "relight-cli ptm"]
        for kind, goal in (("ptm", 0.7), ("ptm, streamed", 0.7), ("validated", 2.0)):
            ours = [float(r["cpu_s"]) for r in rows if r["format"] == fmt and r["what"] == f"{kind}: read + fit"]
            if ref and ours:
                v = ours[0] / ref[0]
                out.append({"goal": f"{fmt} {kind} read + fit x relight-cli ptm <= {goal:g}", "value": v,
                            "ok": v <= goal})
    return out


def _cold_render(model: Any, dirs: np.ndarray, fmt: str) -> tuple[float, float]:
    """CPU and wall seconds of :func:`_render_files` on ``model`` saved and loaded again (memory-mapped, as
    ``cbm render`` loads it): the first render of a model, with none of the caches a render fills."""
    import tempfile

    from cbm.io.modelfile import load_model, save_model

    with tempfile.TemporaryDirectory() as td:
        path = save_model(model, Path(td) / "m.cbm")
        loaded = load_model(path)
        c0, w0 = time.process_time(), time.perf_counter()
        _render_files(loaded, dirs, fmt)
        return time.process_time() - c0, time.perf_counter() - w0


def _render_files(model: Any, dirs: np.ndarray, fmt: str) -> int:
    """What ``cbm render MODEL --lp`` computes before writing: the file arrays of every light."""
    from cbm.render import render_many_for_file

    return sum(1 for _ in render_many_for_file(model, dirs, fmt))


class _FramesOnce:
    """A simulated camera that renders each pattern's frame once (at the first position it is shown) and
    returns that frame at every later position, after ``frame_s`` seconds (a real camera's exposure and
    readout): the simulator's own render of a 1024^2 frame takes seconds of the same CPUs the separations
    and the fit need, which a real camera does not. The separation and the fit do the same work per pixel on
    any frames; the frames' content is that of the first position."""

    def __init__(self, camera: Any, frame_s: float) -> None:
        self.camera, self.frame_s = camera, frame_s
        self.frames: dict[tuple[str, float], np.ndarray] = {}

    def capture(self, average: int = 1) -> np.ndarray:
        pattern = self.camera.projector.current()
        key = (str(getattr(pattern, "id", pattern)), float(self.camera.exposure_scale))
        if key not in self.frames:
            self.frames[key] = self.camera.capture(average)
        else:
            time.sleep(self.frame_s)
        return self.frames[key].copy()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.camera, name)


def capture_rows(size: int, model: str, arm_speed: float, out: Path, positions: str = "hemisphere30.yaml",
                 scene_name: str = "matte", frame_s: float | None = None) -> list[dict[str, Any]]:
    """``rig capture --fit --model MODEL`` on the simulated rig at ``size`` x ``size`` with an arm that moves
    at ``arm_speed`` degrees per second and waits the positions' settle times: the rows say what was left
    after the last frame (the wait for the last separations, then fit and write) from ``fit-summary.json``.

    The scene is the flat matte one by default: the simulated camera renders every frame on the same CPUs
    (a real camera does not), and the other scenes' cast shadows cost it seconds per frame at 1024^2; the
    separation and the fit do the same work per pixel on any scene."""

    from cbm.io.session import SessionWriter
    from cbm.patterns import PatternConfig
    from cbm.plan import Plan
    from cbm.synth.capture import SimOptics
    from cbm.synth.spec import simulation_from_spec, simulation_spec
    from rig.capture import rig_snapshot, run_capture
    from rig.positions import load_positions
    from rig.sim.devices import sim_rig

    spec = simulation_spec(scene_name, 0, (size, size), SimOptics())
    scene, optics = simulation_from_spec(spec)
    rig = sim_rig(scene, optics=optics, seed=0, arm_speed_deg_s=arm_speed)
    if frame_s is not None:
        from rig.devices import Rig

        rig = Rig(rig.arm, rig.projector, _FramesOnce(rig.camera, frame_s), rig.description)  # type: ignore[arg-type]
    plan = Plan(tuple(load_positions(positions)), PatternConfig(), frame_format="tif")
    rig.connect()
    writer = SessionWriter.create(out / f"capture-fit-{size}", plan, {"simulation": spec, "rig": rig_snapshot(rig)},
                                  overwrite=True)
    c0, w0 = time.process_time(), time.perf_counter()
    result, summary = run_capture(rig, writer, fit=model, sleep=time.sleep, progress=False, connected=True)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    assert summary is not None
    what = f"{model}, {scene_name}, {len(plan.positions)} positions, arm {arm_speed:g} deg/s" + (
        "" if frame_s is None else f", frames rendered once, {frame_s:g} s a frame")
    return [_row("capture", f"capture + fit ({what})", cpu, wall, None, None),
            _row("capture", "separations still running at the last frame", 0.0, summary["separation_wait_s"],
                 None, None),
            _row("capture", "fit after the last frame", 0.0, summary["fit_s"], None, None),
            _row("capture", "model write after the last frame", 0.0, summary["write_s"], None, None),
            _row("capture", "model on disk after the last frame", 0.0, summary["ready_after_last_frame_s"],
                 None, None),
            _row("capture", "a position's separation (CPU s: slowest; wall: the last one's CPU s)",
                 summary["separation_cpu_s"]["max"], summary["separation_cpu_s"]["last"], None, None),
            _row("capture", "work after the last frame: last separation + fit + write (CPU s in both columns)",
                 summary["ready_cpu_s"], summary["ready_cpu_s"], None, None)]


def _row(fmt: str, what: str, cpu: float, wall: float, floor_cpu: float | None, floor_wall: float | None,
         mpx: float | None = None) -> dict[str, Any]:
    return {"format": fmt, "what": what, "cpu_s": cpu, "wall_s": wall,
            "cpu_x_floor": "" if floor_cpu is None else cpu / floor_cpu,
            "wall_x_floor": "" if floor_wall is None else wall / floor_wall,
            "mpx_s_core": "" if mpx is None else mpx}


def accuracy(models: list[str], scenes: list[str], size: int = 96) -> list[dict[str, Any]]:
    """Held-out RMSE (cbm.heldout, default protocol) of each model on each scene, on the true linear
    components and on the same images stored as 8-bit sRGB (so encoded-space fits are exercised too)."""
    from cbm import heldout
    from cbm.data import make_fit_input
    from cbm.io.images import linear_to_srgb, srgb_to_linear
    from cbm.synth.scene import make_scene

    rows = []
    split = heldout.light_split(heldout.DEFAULT_PROTOCOL, 0)
    for name in scenes:
        case = heldout.scene_case(make_scene(name, size=(size, size), seed=0), split, name=name)
        tot = case.fit.total()
        q = srgb_to_linear(np.round(linear_to_srgb(tot) * 255) / np.float32(255))
        srgb = replace(case, fit=make_fit_input(case.fit.light_dirs, q, None, None, "srgb"))
        for label, c in (("linear", case), ("srgb8", srgb)):
            for kind in models:
                m = heldout.run(c, kind).metrics
                rows.append({"scene": name, "input": label, "model": kind, "rmse": float(m["rmse"])})
    return rows


def profile(lps: dict[str, Path], out: Path) -> None:
    """cProfile of ``cbm fit X.lp --model ptm`` per format: the top functions by cumulative time."""
    import cProfile
    import pstats

    from cbm.cli import main

    for fmt, lp in lps.items():
        prof = cProfile.Profile()
        prof.enable()
        main(["fit", str(lp), "--model", "ptm", "--out", str(out / f"profile-{fmt}.model")])
        prof.disable()
        print(f"\n== cProfile: cbm fit {fmt} --model ptm ==")
        pstats.Stats(prof).sort_stats("cumulative").print_stats(25)


def _fmt(v: Any) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.speed", description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--lights", type=int, default=30)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--models", nargs="+", default=["ptm", "hsh3", "cbm", "validated"])
    ap.add_argument("--out", default="bench/out")
    ap.add_argument("--formats", nargs="+", default=["png16", "jpg"], choices=["png16", "jpg"],
                    help="which of the capture's two encodings to measure (default both)")
    ap.add_argument("--quick", action="store_true", help="256x256, 1 repeat, ptm and hsh3 only")
    ap.add_argument("--profile", action="store_true", help="also print cProfile of cbm fit --model ptm")
    ap.add_argument("--accuracy", action="store_true",
                    help="only print held-out RMSE (cbm.heldout) of --models on two scenes")
    ap.add_argument("--capture", metavar="MODEL", default=None,
                    help="also run rig capture --fit --model MODEL on the simulated rig at --size (slow: the "
                         "simulated camera renders every frame; ~10 min at 1024 on 2 busy cores)")
    ap.add_argument("--arm-speed", type=float, default=60.0,
                    help="simulated arm speed for --capture, degrees per second (default 60)")
    ap.add_argument("--capture-only", action="store_true", help="with --capture: skip the read/fit/render rows")
    ap.add_argument("--frame-s", type=float, default=None,
                    help="with --capture: render each pattern's frame once and return it at every position after "
                         "this many seconds (a real camera's frame time; the simulator's render is not one)")
    a = ap.parse_args(argv)
    if a.accuracy:
        for r in accuracy(a.models, ["stone", "cloth"]):
            print(f"{r['scene']} | {r['input']} | {r['model']} | {r['rmse']:.6g}")
        return 0
    if a.quick:
        a.size, a.repeats, a.models = 256, 1, ["ptm", "hsh3"]
    out = Path(a.out)
    lps = {} if a.capture_only else make_capture(out / f"speed-capture-{a.size}", a.size, a.lights)
    lps = {k: v for k, v in lps.items() if k in a.formats}
    if a.profile:
        profile(lps, out)
    rows = [] if a.capture_only else measure(lps, a.models, a.repeats)
    if a.capture:
        rows += capture_rows(a.size, a.capture, a.arm_speed, out, frame_s=a.frame_s)
    keys = ["format", "what", "cpu_s", "wall_s", "cpu_x_floor", "wall_x_floor", "mpx_s_core"]
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "speed.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, keys)
        wr.writeheader()
        wr.writerows(rows)
    print(f"{a.lights} x {a.size}x{a.size}, best of {a.repeats}; x floor = (read + fit) / read floor")
    print(" | ".join(keys))
    for r in rows:
        print(" | ".join(_fmt(r[k]) for k in keys))
    for line in relight_cli.speed_ratios(rows):
        print(line)
    print("\nacceptance (issue 17) | measured | met")
    for g in acceptance(rows):
        print(f"{g['goal']} | {g['value']:.2f} | {'yes' if g['ok'] else 'NO'}")
    print(f"wrote {out / 'speed.csv'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
