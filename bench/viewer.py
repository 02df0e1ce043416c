"""The tiled viewer: export time at 24 MP against writing the `.ptm`, the error of coarse pyramid levels, frame
time at a 1920x1080 viewport, and the README's screenshots of each layer.

One command: ``.venv/bin/python -m bench.viewer [--export] [--export-cbm] [--coarse] [--frames]
[--screenshots DIR]`` (no flag: all five; screenshots to ``docs/viewer``). Headless Chromium renders with
SwiftShader (CPU) when no GPU is used, so frame times are software numbers; the renderer string is printed
with them. Writes ``bench/out/viewer.csv``.

- export: a 24.4 MP PTM (a fitted 64 x 96 PTM tiled 63 x 63 times) written as ``.ptm`` (`ptm_from_model` +
  `write_ptm`, what `cbm export --format ptm` does) and as the viewer's pyramid (8 and 16 bits); process CPU
  seconds (all threads) and wall seconds.
- coarse: each level k of a 256 px model's pyramid shown at 2^-k zoom (one screen pixel per level pixel)
  against the 2^k x 2^k mean of the full-resolution render, in 8-bit sRGB units (PTM/HSH: exact up to
  rounding, since renders are linear in the coefficients; CBM: its parameters are averaged).
- export-cbm: ``cbm`` (its shadow residual: 2 planes per captured light) and ``cbm-res`` (3 more per light)
  tiled to ``--cbm-mp`` megapixels (default 1.6: a fitted 64 x 96 model tiled 16 x 16; the cost is per
  pixel), written as the viewer's pyramid and as ``.ptm`` (``ptm_from_model`` fits the PTM to the model's
  renders: what ``cbm export --format ptm`` does for a CBM).
- frames: the light moving, each model (256 px) at 8x so that it fills the 1920 x 1080 framebuffer.
"""

from __future__ import annotations

import argparse
import csv
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from cbm.data import FitInput
from cbm.io.viewer import browser_frame_time, browser_screenshot, browser_view, find_browser, write_viewer
from cbm.lights import directions, hemisphere
from cbm.models import get
from cbm.synth.scene import make_scene

ROOT = Path(__file__).resolve().parents[1]
LIGHT = np.array([0.35, -0.25, np.sqrt(1 - 0.35**2 - 0.25**2)])


def _scene_fits(scene: str, h: int, w: int, kinds: tuple[str, ...]) -> tuple[dict[str, Any], Any, np.ndarray]:
    l = directions(hemisphere(30, 15, 80))
    sc = make_scene(scene, (h, w), seed=0)
    d = np.stack([sc.direct(x) for x in l])
    g = np.stack([sc.global_(x) for x in l])
    out = {}
    for k in kinds:
        inp = FitInput(light_dirs=l, direct=d, global_=g) if k.startswith("cbm") or k == "validated" else \
            FitInput(light_dirs=l, direct=d + g)
        out[k] = get(k).fit(inp)
    return out, sc, l


def _timed(fn: Any) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c0, time.perf_counter() - t0


def bench_export(tmp: Path) -> list[dict[str, Any]]:
    from cbm.io.ptm import ptm_from_model, write_ptm
    from cbm.models.ptm import PtmModel

    small = _scene_fits("stone", 64, 96, ("ptm",))[0]["ptm"]
    big = PtmModel(coef=np.tile(np.asarray(small.coef, np.float32), (63, 63, 1, 1)),
                   level=np.zeros((64 * 63, 96 * 63), np.uint8))
    rows: list[dict[str, Any]] = []
    cpu, wall = _timed(lambda: write_ptm(tmp / "big.ptm", ptm_from_model(big)))
    size = (tmp / "big.ptm").stat().st_size
    (tmp / "big.ptm").unlink()
    rows.append({"row": "export", "what": ".ptm (rgb)", "cpu_s": cpu, "wall_s": wall, "bytes": size})
    for bits in (8, 16):
        out = tmp / f"v{bits}"
        cpu, wall = _timed(lambda: write_viewer(out, [("ptm", big)], bits=bits))  # noqa: B023
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        rows.append({"row": "export", "what": f"viewer {bits}-bit", "cpu_s": cpu, "wall_s": wall, "bytes": size,
                     "x_ptm_cpu": cpu / rows[0]["cpu_s"], "x_ptm_wall": wall / rows[0]["wall_s"]})
        import shutil

        shutil.rmtree(out)
    for r in rows:
        print(f"export 24.4 MP {r['what']:16s} {r['cpu_s']:7.1f} CPU s {r['wall_s']:7.1f} s  "
              f"{r['bytes'] / 1e6:7.0f} MB" + (f"  {r['x_ptm_cpu']:.2f}x .ptm (CPU), {r['x_ptm_wall']:.2f}x (wall)"
                                               if "x_ptm_cpu" in r else ""))
    return rows


def tiled(model: Any, reps: tuple[int, int]) -> Any:
    """``model`` (any registered kind) with every per-pixel array tiled ``reps`` times (a large model without
    a large fit), through its own model-file arrays and loader."""
    from cbm.models import load

    meta = model.meta()
    h, w = np.asarray(model.arrays()["base.coef" if "base.coef" in model.arrays() else "phys.base.coef"]).shape[:2]
    arrays = {k: np.tile(a, (*reps, *([1] * (a.ndim - 2)))) if a.ndim >= 2 and a.shape[:2] == (h, w) else a
              for k, a in ((k, np.asarray(v)) for k, v in model.arrays().items())}
    return load(meta, arrays)


def bench_export_cbm(tmp: Path, mp: float) -> list[dict[str, Any]]:
    from cbm.io.ptm import ptm_from_model, write_ptm

    fits, _, _ = _scene_fits("stone", 64, 96, ("cbm", "cbm-res"))
    k = max(1, round(float(np.sqrt(mp * 1e6 / (64 * 96)))))
    rows: list[dict[str, Any]] = []
    for kind, small in fits.items():
        big = tiled(small, (k, k))
        cpu_p, wall_p = _timed(lambda: write_ptm(tmp / "big.ptm", ptm_from_model(big)))  # noqa: B023
        (tmp / "big.ptm").unlink()
        out = tmp / f"vc_{kind}"
        cpu, wall = _timed(lambda: write_viewer(out, [(kind, big)], bits=8))  # noqa: B023
        man = json.loads((out / "manifest.json").read_text())["models"][0]
        size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
        import shutil

        shutil.rmtree(out)
        r = {"row": "export-cbm", "what": kind, "megapixels": 64 * 96 * k * k / 1e6, "planes": man["nplanes"],
             "ptm_cpu_s": cpu_p, "ptm_wall_s": wall_p, "cpu_s": cpu, "wall_s": wall, "bytes": size,
             "x_ptm_cpu": cpu / cpu_p, "x_ptm_wall": wall / wall_p}
        rows.append(r)
        print(f"export {r['megapixels']:.1f} MP {kind:8s} ({r['planes']} planes, 8-bit): viewer {cpu:6.1f} CPU s "
              f"{wall:6.1f} s, .ptm {cpu_p:6.1f} CPU s {wall_p:6.1f} s: {r['x_ptm_cpu']:.2f}x (CPU), "
              f"{r['x_ptm_wall']:.2f}x (wall), {size / 1e6:.0f} MB")
    return rows


def _srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0, 1)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def bench_coarse(tmp: Path) -> list[dict[str, Any]]:
    n = 256
    fits, _, _ = _scene_fits("sponge", n, n, ("ptm", "hsh3", "cbm"))
    rows = []
    for kind, m in fits.items():
        page = write_viewer(tmp / f"c_{kind}", [(kind, m)], bits=16, tile=64)
        full = np.asarray(m.render(LIGHT[None])[0], np.float64)
        for k in (1, 2):
            s = n >> k
            got, info = browser_view(page, f"view={n / 2},{n / 2},{1 / (1 << k)}&light="
                                     + ",".join(f"{v:.8f}" for v in LIGHT), size=(s, s))
            want = _srgb(full.reshape(s, 1 << k, s, 1 << k, 3).mean(axis=(1, 3))) * 255
            err = got.astype(np.float64) - want
            rows.append({"row": "coarse", "what": kind, "level": info["level"], "rmse_8bit": float(np.sqrt((err**2)
                         .mean())), "max_8bit": float(np.abs(err).max())})
            r = rows[-1]
            print(f"coarse {kind:5s} level {r['level']}: RMSE {r['rmse_8bit']:.2f}, max {r['max_8bit']:.0f} "
                  "(8-bit sRGB, against the mean of the full-resolution render)")
    return rows


def bench_frames(tmp: Path, frames: int, kinds: tuple[str, ...]) -> list[dict[str, Any]]:
    fits, _, _ = _scene_fits("sponge", 256, 256, kinds)
    rows = []
    for kind, m in fits.items():
        page = write_viewer(tmp / f"f_{kind}", [(kind, m)])
        r = browser_frame_time(page, frames=frames, size=(1920, 1080), query="view=128,128,8", timeout=3000)
        rows.append({"row": "frame", "what": kind, "ms_per_frame": r["ms_per_frame"], "width": r["width"],
                     "height": r["height"], "tiles_drawn": r["tiles_drawn"], "renderer": r["renderer"]})
        print(f"frame {kind:10s} {r['ms_per_frame']:9.0f} ms at {r['width']}x{r['height']} "
              f"({r['tiles_drawn']} tiles)  [{r['renderer']}]")
    return rows


SHOTS = ("render", "normals", "albedo", "shadow", "highlight", "choice", "cv", "heldout")


def screenshots(tmp: Path, out: Path) -> list[dict[str, Any]]:
    """One PNG per layer of a validated fit of the simulated stone (held-out error from 8 lights the fit
    did not use), and the split against its PTM."""
    from cbm.io.viewer import heldout_error
    from cbm.model import Model

    h, w = 192, 288
    fits, sc, l = _scene_fits("sponge", h, w, ("ptm", "validated"))
    held = directions(hemisphere(8, 25, 70, offset=0.5))
    every = np.concatenate([l, held])
    truth = FitInput(light_dirs=every, direct=np.stack([sc.direct(x) + sc.global_(x) for x in every]))
    models = {k: Model(m, l, (h, w, 3)) for k, m in fits.items()}
    err = {i: heldout_error(models[k], truth) for i, k in enumerate(("ptm", "validated"))}
    page = write_viewer(tmp / "shots", [("ptm", models["ptm"]), ("validated", models["validated"])],
                        heldout=err, tile=128)
    out.mkdir(parents=True, exist_ok=True)
    low = np.array([np.cos(np.radians(25)) * np.cos(0.6), np.cos(np.radians(25)) * np.sin(0.6),
                    np.sin(np.radians(25))])
    light = ",".join(f"{v:.4f}" for v in low)
    rows: list[dict[str, Any]] = []
    for layer in SHOTS:
        png = browser_screenshot(page, f"ui=0&pair=second&layer={layer}&light={light}", out / f"{layer}.png",
                                 window=(400, 280))
        rows.append({"row": "screenshot", "what": layer, "bytes": png.stat().st_size})
    png = browser_screenshot(page, f"ui=0&pair=split&light={light}&view={w / 2},{h / 2},2", out / "split.png",
                             window=(400, 280))
    rows.append({"row": "screenshot", "what": "split", "bytes": png.stat().st_size})
    print(f"screenshots: {', '.join(r['what'] for r in rows)} -> {out}")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--export", action="store_true")
    ap.add_argument("--coarse", action="store_true")
    ap.add_argument("--export-cbm", action="store_true")
    ap.add_argument("--cbm-mp", type=float, default=1.6, help="export-cbm: megapixels of the tiled CBM models")
    ap.add_argument("--frames", action="store_true")
    ap.add_argument("--frame-models", default="ptm,hsh3,cbm-height,cbm,cbm-res",
                    help="frames: the models timed (comma-separated)")
    ap.add_argument("--screenshots", nargs="?", const=str(ROOT / "docs" / "viewer"), default=None)
    ap.add_argument("--n-frames", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "bench" / "out"))
    args = ap.parse_args(argv)
    every = not (args.export or args.export_cbm or args.coarse or args.frames or args.screenshots)
    if find_browser() is None and (every or args.coarse or args.frames or args.screenshots):
        print("no Chromium-family browser found (apt-get install chromium, or set CBM_BROWSER)")
        return 2
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        if every or args.export:
            rows += bench_export(t)
        if every or args.export_cbm:
            rows += bench_export_cbm(t, args.cbm_mp)
        if every or args.coarse:
            rows += bench_coarse(t)
        if every or args.frames:
            rows += bench_frames(t, args.n_frames, tuple(args.frame_models.split(",")))
        if every or args.screenshots:
            rows += screenshots(t, Path(args.screenshots or ROOT / "docs" / "viewer"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(out / "viewer.csv", "w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=keys)
        wr.writeheader()
        wr.writerows(rows)
    (out / "viewer.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
