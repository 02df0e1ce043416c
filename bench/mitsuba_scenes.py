"""Relighting on scenes rendered by Mitsuba 3 (meshes of real geometry, an independent renderer).

    .venv/bin/python bench/mitsuba_scenes.py [--scenes cloth,gravel] [--size 64] [--spp 64] [--separated]
                                             [--models ptm,hsh3,rbf,cbm,default] [--noise]
                                             [--sweeps [--sweeps-only]] [--sweep-report]
                                             [--candidates cbm-res,ptm,hsh3,rbf] [--target dome|captured]

Needs the optional extra (``pip install -e '.[mitsuba]'``); without it the script says so and exits 0.

For each scene (``cbm.synth.mitsuba3``): fit on the 30 lights of hemisphere30 (``cbm.lights.hemisphere(30)``,
15-80 deg), render 6 held-out lights (``cbm.benchmark.held_out_lights``, 20-75 deg) and compare with the
rendered truth (direct + global, full path tracing). Inputs: ``true`` = the rendered components (direct =
one bounce, global = the rest); with ``--separated`` also ``sep`` = components separated by the project
(``cbm.synth.capture.separated_captures``: 8 shifted 8 px checkerboards rendered by Mitsuba's projector,
camera noise, b = 0.02, known projector-camera mapping as in ``rig capture --fit``) and ``plain`` = the
captured full (white) frames, which the classic models are fitted to (``sep`` rows are compared with them).
``default`` is the model ``cbm fit`` uses when no ``--model`` is given (read from its parser), fitted through
``cbm.fit``; ``--candidates`` gives it another candidate list (e.g. ``cbm-res`` as its CBM variant) and
``--target`` the distance its candidates are scored at (``cbm fit --target``). ``default`` may also be named
in ``--sweep-models``.

Reported per scene and input: held-out RMSE (x255), its ratio to the best classic model (PTM, HSH3, RBF)
on the same input, SSIM, sharpness (render gradient energy over truth's), RMSE inside true cast shadows.
``--noise`` also measures the render noise left at these sample counts: two renders with different sampler
seeds at two lights, relative RMS of direct, global and full (RMS difference / sqrt 2 over the mean).
``--sweeps`` runs stability sweeps, no new renders where the cache holds the separated captures' frames:
on the rendered truth camera noise (sigma 0, 0.01, 0.05), fewer lights (30, 12, 6 of the 30, nearest to
``hemisphere(n)``), grazing lights only (elevation <= 80 = all, <= 35 deg) and saturation (gain 1, 4, clipped
samples masked); on separated captures the projector's black level b (0, 0.02, 0.1, 0.2, 0.35: the checkerboard
frames cached at b = 0.02 made into frames at b by linearity of light transport,
``cbm.synth.black_level``, then separated as ``--separated`` does; its benign end is b = 0.02, the product's
default, and b = 0 is reported apart: an ideal projector is harder for the separation). A method breaks down
at the first condition where its held-out RMSE exceeds 1.5x its benign-end RMSE (and 1/255); for ``cbm`` and
``default`` the table also gives the first condition where they are worse than the best classic model there.
Per scene
bench/out/mitsuba_stability_SCENE.csv and .png; all scenes in bench/out/mitsuba_stability.png (X: breakdown,
open circle: first loss to the best classic) and the table in bench/out/mitsuba_breakdowns.md.
``--sweeps-only`` skips the held-out table; ``--sweep-report`` rebuilds chart and table from the CSVs (scenes
run in separate processes, e.g. ``--scenes cloth,foam,coin`` and ``--scenes gravel,painted,brushed``).

Renders are cached (``cbm.synth.mitsuba3.cache_dir()``); a second run only fits. Writes
bench/out/mitsuba_scenes.csv, bench/out/mitsuba_noise.csv and bench/out/mitsuba_scenes.png.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from cbm import benchmark as bm
from cbm.data import make_fit_input
from cbm.io.benchreport import write_csv
from cbm.lights import random_dome

ROOT = Path(__file__).resolve().parents[1]

OUT = ROOT / "bench" / "out"
CLASSIC = ("ptm", "hsh3", "rbf")
METHODS = ("ptm", "hsh3", "rbf", "cbm", "default")
HELD = 6


def default_kind() -> str:
    """The model ``cbm fit`` fits without ``--model`` (its parser's default)."""
    from cbm.commands import fit as fit_cmd

    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers(dest="command")
    fit_cmd.register(sub)
    ns = ap.parse_args(["fit", "x"])
    return str(ns.model)


def fit_lights() -> np.ndarray:
    from cbm.lights import hemisphere
    from cbm.synth.scene import light_dir

    return np.array([light_dir(a, e) for a, e in hemisphere(30)])


def scene_datasets(name: str, size: int, seed: int, spp: int, frame_spp: int, separated: bool) -> tuple[
        list[bm.Dataset], dict[str, Any]]:
    """The ``true`` (and ``sep``) datasets of one scene, and what rendering them cost."""
    from cbm.synth.scene import make_scene

    s: Any = make_scene(f"mitsuba:{name}", size, seed, spp=spp, frame_spp=frame_spp)
    lf = fit_lights()
    lh = random_dome(HELD, seed + 1000, avoid=lf)  # 20-75 deg, uniform in solid angle, none at a fit light
    t0 = time.perf_counter()
    d = np.stack([s.direct(x) for x in lf])
    g = np.stack([s.global_(x) for x in lf])
    truth = np.stack([s.full(x) for x in lh])
    shadow = np.stack([s.visibility(x) < 0.5 for x in lh])
    info: dict[str, Any] = {"scene": name, "about": s.definition.about, "truth_renders": s.renderer.renders,
                            "truth_render_s": round(s.renderer.render_s, 1),
                            "truth_wall_s": round(time.perf_counter() - t0, 1),
                            "shadow_fraction": float(shadow.mean()),
                            "global_fraction": float(g.mean() / max(float((d + g).mean()), 1e-12))}
    out = [bm.Dataset(f"{name}/true", make_fit_input(lf, d, g), lh, truth, shadow, info={"input": "true"})]
    if separated:
        from cbm.synth.capture import SimOptics, separated_captures

        n0, t0 = s.renderer.renders, time.perf_counter()
        c = separated_captures(s, lf, seed=seed, optics=SimOptics(black_level=0.02), known_lit_fraction=True)
        info.update(frame_renders=s.renderer.renders - n0, frames_wall_s=round(time.perf_counter() - t0, 1),
                    sep_direct_rmse=float(np.sqrt(np.mean((c.direct - d) ** 2))),
                    sep_global_rmse=float(np.sqrt(np.mean((c.global_ - g) ** 2))),
                    sep_invalid=float(1 - c.valid.mean()), sep_warnings=",".join(c.warning_codes))
        out.append(bm.Dataset(f"{name}/sep", make_fit_input(lf, c.direct, c.global_, c.valid), lh, truth, shadow,
                              info={"input": "sep"}))
        # what the classic models are fitted to on a real rig: the captured full (white) frames
        out.append(bm.Dataset(f"{name}/plain", make_fit_input(lf, c.full), lh, truth, shadow,
                              info={"input": "plain"}))
    return out, info


def noise_rows(name: str, size: int, seed: int, spp: int) -> list[dict[str, Any]]:
    """Render noise at two lights: relative RMS between renders with different sampler seeds."""
    from cbm.synth.scene import light_dir, make_scene

    a: Any = make_scene(f"mitsuba:{name}", size, seed, spp=spp)
    b = a.with_params(sample_seed=1)
    rows = []
    for az, el in ((30.0, 40.0), (200.0, 20.0)):
        l = light_dir(az, el)
        row: dict[str, Any] = {"scene": name, "spp": spp, "light": f"{az:g}/{el:g}"}
        for part in ("direct", "global_", "full"):
            x, y = getattr(a, part)(l), getattr(b, part)(l)
            row[f"{part.rstrip('_')}_rel_rms"] = float(np.sqrt(np.mean((x - y) ** 2) / 2)
                                                       / max(float((x + y).mean() / 2), 1e-12))
            row[f"{part.rstrip('_')}_abs_rms_x255"] = float(255 * np.sqrt(np.mean((x - y) ** 2) / 2))
        rows.append(row)
    return rows


def spread_subset(dirs: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` of the light directions spread over the dome like ``cbm.lights.hemisphere(n)``: for each
    of its directions the nearest light not taken yet. (Every k-th light of a golden-angle spiral is no good:
    k = 3 of 30 puts them all at one azimuth; farthest-point selection takes the lowest ring.)"""
    from cbm.lights import hemisphere
    from cbm.synth.scene import light_dir

    free = np.ones(len(dirs), bool)
    chosen = []
    for a, e in hemisphere(min(n, len(dirs))):
        cos = np.where(free, dirs @ light_dir(a, e), -np.inf)
        k = int(np.argmax(cos))
        free[k] = False
        chosen.append(k)
    return np.sort(np.asarray(chosen))


NOISE = (0.0, 0.01, 0.05)
LIGHTS = (30, 12, 6)
GRAZING = (80.0, 35.0)
GAINS = (1.0, 4.0)
BLACK_LEVELS = (0.0, 0.02, 0.1, 0.2, 0.35)
RENDERED_BLACK = 0.02  # the black level of the cached checkerboard frames (the separated captures')
FACTOR = 1.5  # a method breaks down where its RMSE first exceeds FACTOR x its benign-end RMSE (and 1/255)
SWEEP_LABELS = {"noise": "camera noise sigma (full scale 1)", "lights": "fit lights (of the 30)",
                "grazing": "fit lights at elevation <= (deg)", "saturation": "exposure gain (clipped masked)",
                "black_level": "projector black level b (separated)"}


def black_level_datasets(scene: Any, ds: bm.Dataset, seed: int,
                         levels: tuple[float, ...] = BLACK_LEVELS) -> list[tuple[Any, bm.Dataset]]:
    """Separated captures at each projector black level, as the product separates them (8 shifted 8 px
    checkerboards, camera noise, least squares with the known projector-camera mapping; the defaults of
    ``SimOptics`` otherwise). The frames at each level come from those cached at ``RENDERED_BLACK`` by
    linearity (``cbm.synth.black_level``): no new renders when they are cached."""
    from cbm.synth.black_level import ReleveledScene
    from cbm.synth.capture import SimOptics, separated_captures

    f = ds.fit
    assert f.global_ is not None
    out = []
    wrapped: Any = ReleveledScene(scene, RENDERED_BLACK)  # a Scene by duck typing, as the Mitsuba scene is
    for b in levels:
        n0 = scene.renderer.renders
        c = separated_captures(wrapped, np.asarray(f.light_dirs), seed=seed, optics=SimOptics(black_level=b),
                               known_lit_fraction=True)
        info = {"sep_direct_rmse": float(np.sqrt(np.mean((c.direct - f.direct) ** 2))),
                "sep_global_rmse": float(np.sqrt(np.mean((c.global_ - f.global_) ** 2))),
                "sep_invalid": float(1 - c.valid.mean()), "separation_warnings": ",".join(c.warning_codes),
                "frame_renders": scene.renderer.renders - n0}
        out.append((b, bm.Dataset(ds.name, make_fit_input(f.light_dirs, c.direct, c.global_, c.valid),
                                  ds.held_dirs, ds.truth, ds.shadow, info=info)))
    return out


def sweep_datasets(ds: bm.Dataset, seed: int, scene: Any = None) -> dict[str, list[tuple[Any, bm.Dataset]]]:
    """Harsher inputs built from one scene's rendered truth (no new renders): camera noise, fewer lights
    (subsets of the 30 spread over the dome), grazing lights only (elevation at most a bound) and saturation
    (``cbm.benchmark.saturate``: exposure gain, clipped samples masked); with ``scene``, the projector's black
    level too (:func:`black_level_datasets`). Benign end first; the benign conditions of the noise, lights and
    grazing sweeps are ``ds`` itself (one fit serves them)."""
    f = ds.fit
    assert f.global_ is not None
    el = np.degrees(np.arcsin(np.asarray(f.light_dirs)[:, 2]))
    out: dict[str, list[tuple[Any, bm.Dataset]]] = {"noise": [], "lights": [], "grazing": [], "saturation": []}
    rng = np.random.default_rng(seed + 7)
    for sigma in NOISE:
        if sigma == 0:
            out["noise"].append((sigma, ds))
            continue
        s = sigma / np.sqrt(2.0)  # split between the components: the full image gets sigma
        d = f.direct + rng.normal(0, s, f.direct.shape).astype(np.float32)
        g = f.global_ + rng.normal(0, s, f.global_.shape).astype(np.float32)
        out["noise"].append((sigma, bm.Dataset(ds.name, make_fit_input(f.light_dirs, d, g), ds.held_dirs, ds.truth,
                                               ds.shadow)))
    for n in LIGHTS:
        idx = spread_subset(np.asarray(f.light_dirs), n)
        out["lights"].append((n, ds if len(idx) == f.n_lights else
                              bm.Dataset(ds.name, f.lights(idx), ds.held_dirs, ds.truth, ds.shadow)))
    for top in GRAZING:
        idx = np.flatnonzero(el <= top + 1e-6)
        out["grazing"].append((top, ds if len(idx) == f.n_lights else
                               bm.Dataset(ds.name, f.lights(idx), ds.held_dirs, ds.truth, ds.shadow)))
    for gain in GAINS:
        inp, frac = bm.saturate(f, gain)
        out["saturation"].append((gain, bm.Dataset(ds.name, inp, ds.held_dirs, ds.truth, ds.shadow, scale=gain,
                                                   info={"saturated_fraction": frac})))
    if scene is not None:
        out["black_level"] = black_level_datasets(scene, ds, seed)
    return out


def run_default(kind: str, ds: bm.Dataset, default: str, default_opts: dict[str, Any]) -> dict[str, Any]:
    """``bm.run_method`` of ``kind``, ``"default"`` being the default model fitted with ``default_opts``; the
    row's ``kind`` stays ``"default"`` for the latter."""
    if kind != "default":
        return bm.run_method(kind, ds, repeats=1)
    r = bm.run_method(default, ds, repeats=1, **default_opts)
    r["kind"] = "default"
    return r


def run_conditions(name: str, conds: list[tuple[Any, bm.Dataset]], kinds: list[str], default: str,
                   default_opts: dict[str, Any], done: dict[tuple[int, str], dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows of one sweep: every method at every condition; ``done`` keeps fits of datasets seen before."""
    rows = []
    for value, d in conds:
        for k in kinds:
            if (id(d), k) not in done:
                done[(id(d), k)] = run_default(k, d, default, default_opts)
            r = dict(done[(id(d), k)], sweep=name, condition=str(value), x=float(value))
            print(f"  sweep {name:11s} {str(value):6s} {k:10s} "
                  + ("FAILED" if r.get("rmse") is None else f"rmse {255 * r['rmse']:6.2f}"),
                  file=sys.stderr, flush=True)
            rows.append(r)
    return rows


def run_sweeps(ds: bm.Dataset, kinds: list[str], seed: int, default: str = "validated",
               default_opts: dict[str, Any] | None = None, scene: Any = None,
               only: list[str] | None = None) -> dict[str, list[dict[str, Any]]]:
    """Every sweep's rows (``only``: these sweeps; the black level needs ``scene``)."""
    done: dict[tuple[int, str], dict[str, Any]] = {}  # a dataset shared by several sweeps is fitted once
    wanted = set(only or SWEEP_LABELS)
    return {name: run_conditions(name, conds, kinds, default, default_opts or {}, done)
            for name, conds in sweep_datasets(ds, seed, scene if "black_level" in wanted else None).items()
            if name in wanted}


def first_loss(rows: list[dict[str, Any]], kind: str) -> dict[str, Any] | None:
    """First condition (benign to harsh) where ``kind`` fails or is worse than the best classic model (PTM,
    HSH3, RBF) at that condition; None when it never is. Classic models themselves: None."""
    if kind in CLASSIC:
        return None
    for r in (x for x in rows if x["kind"] == kind):
        classic = [x["rmse"] for x in rows if x["kind"] in CLASSIC and x["condition"] == r["condition"]
                   and x.get("rmse") is not None]
        if r.get("rmse") is None or (classic and r["rmse"] > min(classic)):
            return r
    return None


def breakdown_table(per_scene: dict[str, dict[str, list[dict[str, Any]]]], kinds: list[str]) -> str:
    """Markdown: per scene and sweep, each method's breakdown condition (``FACTOR`` x its benign RMSE) and,
    for ``cbm`` and the default, the first condition where it loses to the best classic model."""
    hdr = "| scene | sweep | " + " | ".join(kinds) + " |"
    lines = [hdr, "|" + "---|" * (len(kinds) + 2)]
    for scene, sweeps in per_scene.items():
        for name, rows in sweeps.items():
            cells = []
            for k in kinds:
                if not any(r["kind"] == k for r in rows):
                    cells.append("-")
                    continue
                b = bm.breakdown(rows, k, FACTOR)
                cell = "holds" if b is None else (f"{b['condition']} (failed)" if b.get("rmse") is None
                                                  else f"{b['condition']} ({255 * b['rmse']:.1f})")
                if k not in CLASSIC:
                    lost = first_loss(rows, k)
                    cell += "; wins" if lost is None else f"; loses at {lost['condition']}"
                cells.append(cell)
            lines.append(f"| {scene} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def harsh_table(per_scene: dict[str, dict[str, list[dict[str, Any]]]]) -> str:
    """Markdown: per scene, each sweep's harsh end: the best classic model there / ``cbm`` / the default
    (RMSE x255; ``-`` where a method was not run)."""
    names = list(dict.fromkeys(n for sw in per_scene.values() for n in sw))
    hdr = ["| scene | benign | " + " | ".join(f"{n} (harsh end)" for n in names) + " |",
           "|" + "---|" * (len(names) + 2)]

    def cell(rows: list[dict[str, Any]], cond: str) -> str:
        at = {r["kind"]: r.get("rmse") for r in rows if r["condition"] == cond}
        cl = [(v, k) for k, v in at.items() if k in CLASSIC and v is not None]
        best = f"{min(cl)[1].upper()} {255 * min(cl)[0]:.1f}" if cl else "-"
        rest = [f"{255 * v:.1f}" if (v := at.get(k)) is not None else "-" for k in ("cbm", "default")]
        return f"{best} / {rest[0]} / {rest[1]}"

    lines = list(hdr)
    for scene, sweeps in per_scene.items():
        first = next(iter(sweeps.values()))
        cells = [cell(first, first[0]["condition"])]
        for n in names:
            rows = sweeps.get(n, [])
            cells.append(f"{rows[-1]['condition']}: {cell(rows, rows[-1]['condition'])}" if rows else "-")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def load_sweep_csv(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Rows of one scene's ``mitsuba_stability_SCENE.csv`` by sweep, with numbers and flags typed again."""
    import csv

    out: dict[str, list[dict[str, Any]]] = {}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            row: dict[str, Any] = dict(r)
            for key in ("rmse", "x", "sharpness"):
                row[key] = float(r[key]) if r.get(key) else None
            row["nonfinite"] = r.get("nonfinite") == "True"
            out.setdefault(r["sweep"], []).append(row)
    return out


def split_ideal(per_scene: dict[str, dict[str, list[dict[str, Any]]]], kinds: list[str]) -> tuple[
        dict[str, dict[str, list[dict[str, Any]]]], str]:
    """The black-level sweeps from ``RENDERED_BLACK`` on, and a markdown table of each method's RMSE at b = 0
    against b = ``RENDERED_BLACK``. The benign end of the black level is the product's default b, not 0: an
    ideal projector is no easier for the separation (its noise weights on samples that are exactly dark)."""
    trimmed: dict[str, dict[str, list[dict[str, Any]]]] = {}
    lines = ["| scene | " + " | ".join(kinds) + " |", "|" + "---|" * (len(kinds) + 1)]
    for scene, sweeps in per_scene.items():
        trimmed[scene] = dict(sweeps)
        rows = sweeps.get("black_level")
        if not rows:
            continue
        trimmed[scene]["black_level"] = [r for r in rows if float(r["x"]) >= RENDERED_BLACK - 1e-9]
        cells = []
        for k in kinds:
            at = {float(r["x"]): r.get("rmse") for r in rows if r["kind"] == k}
            a, b = at.get(0.0), at.get(RENDERED_BLACK)
            cells.append("-" if a is None or b is None else f"{255 * a:.2f} / {255 * b:.2f}")
        lines.append(f"| {scene} | " + " | ".join(cells) + " |")
    return trimmed, "\n".join(lines)


def sweep_report(per_scene: dict[str, dict[str, list[dict[str, Any]]]], kinds: list[str], out: Path) -> None:
    """The chart of every scene's sweeps (``mitsuba_stability.png``) and the breakdown table, printed and
    written to ``mitsuba_breakdowns.md`` with the table of b = 0 (:func:`split_ideal`)."""
    from cbm.io.benchreport import scenes_stability_png

    per_scene, ideal = split_ideal(per_scene, kinds)
    losses = {sc: {n: {k: first_loss(rows, k) for k in kinds} for n, rows in sw.items()}
              for sc, sw in per_scene.items()}
    scenes_stability_png(per_scene, kinds, out / "mitsuba_stability.png", factor=FACTOR, labels=SWEEP_LABELS,
                         losses=losses)
    table = breakdown_table(per_scene, kinds)
    head = (f"Breakdown points (first condition with RMSE > {FACTOR:g}x the method's benign end and > 1/255, "
            f"its RMSE x255 in brackets; for {', '.join(k for k in kinds if k not in CLASSIC)}: the first condition "
            "where it is worse than the best classic model there):")
    tail = f"Projector black level 0 against {RENDERED_BLACK:g} (the black-level sweep's benign end), RMSE x255:"
    harsh = "Harsh ends, best classic model / cbm / default, RMSE x255:\n\n" + harsh_table(per_scene)
    (out / "mitsuba_breakdowns.md").write_text(f"{head}\n\n{table}\n\n{tail}\n\n{ideal}\n\n{harsh}\n",
                                               encoding="utf-8")
    print(f"\n{head}\n{table}\n\n{tail}\n{ideal}\n\n{harsh}")


def run_scene(ds: bm.Dataset, kinds: list[str], default: str, classic_rmse: float | None = None,
              default_opts: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Every method on one dataset; ``vs_best_classic`` against ``classic_rmse`` when given (the classic models
    on the captured full frames, for separated components), else against the classic models on ``ds``."""
    rows = []
    for k in kinds:
        r = run_default(k, ds, default, default_opts or {})
        r["kind"] = default if k == "default" else k
        r["method"] = k if k != "default" else f"default({default})"
        rows.append(r)
        rm = r.get("rmse")
        print(f"  {ds.name:16s} {r['method']:18s} " + ("FAILED " + str(r.get("error")) if rm is None else
              f"rmse {255 * rm:6.2f}  sharp {r['sharpness']:.2f}  fit {r['fit_s']:6.2f}s  {r.get('choice', '')}"),
              file=sys.stderr, flush=True)
    best = classic_rmse or min((r["rmse"] for r in rows if r["kind"] in CLASSIC and r.get("rmse")), default=None)
    for r in rows:
        r["vs_best_classic"] = (r["rmse"] / best) if best and r.get("rmse") else None
    return rows


def render_png(datasets: list[bm.Dataset], kinds: list[str], default: str, path: Path,
               default_opts: dict[str, Any] | None = None) -> None:
    """Held-out light 0 of each (true-component) dataset: truth, then each method's render."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cbm.fit import fit_model

    fig, axes = plt.subplots(len(datasets), 1 + len(kinds), figsize=(1.9 * (1 + len(kinds)), 2.0 * len(datasets)),
                             squeeze=False)
    for i, ds in enumerate(datasets):
        peak = float(np.percentile(ds.truth[0], 99.5)) or 1.0
        ims = [("truth", ds.truth[0])]
        for k in kinds:
            m = fit_model(ds.fit, default, **(default_opts or {})) if k == "default" else fit_model(ds.fit, k)
            ims.append((k, m.render(ds.held_dirs[:1], encoded=False)[0]))
        for j, (label, im) in enumerate(ims):
            ax = axes[i, j]
            ax.imshow(np.clip(im / peak, 0, 1) ** (1 / 2.2))
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(ds.name, fontsize=8)
            if i == 0:
                ax.set_title(label, fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    from cbm.synth.mitsuba3 import SCENES, available

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=64, help="samples per pixel of the truth renders (1, 4, 16, 64...)")
    ap.add_argument("--frame-spp", type=int, default=16, help="samples per pixel of the checkerboard frames")
    ap.add_argument("--separated", action="store_true", help="also render checkerboard frames and separate them")
    ap.add_argument("--models", default=",".join(METHODS))
    ap.add_argument("--noise", action="store_true", help="measure render noise (two sampler seeds)")
    ap.add_argument("--sweeps", action="store_true",
                    help="stability sweeps: noise, fewer lights, grazing only, saturation on the rendered truth; "
                         "projector black level on separated captures (cached frames, by linearity)")
    ap.add_argument("--sweeps-only", action="store_true", help="with --sweeps: skip the held-out table")
    ap.add_argument("--sweep-report", action="store_true",
                    help="no fits: the chart and breakdown table from the per-scene CSVs already under --out")
    ap.add_argument("--only-sweeps", default=",".join(SWEEP_LABELS),
                    help=f"with --sweeps: comma list of the sweeps to run (of {','.join(SWEEP_LABELS)})")
    ap.add_argument("--more-black-levels", default="",
                    help="with --sweeps: only the black-level sweep at these levels (comma list in [0, 1)), its "
                         "rows added to the scene's CSV from an earlier --sweeps run")
    ap.add_argument("--sweep-models", default="ptm,hsh3,rbf,cbm,default",
                    help="comma list; 'default' is the default fit")
    ap.add_argument("--candidates", default="",
                    help="comma list of the default fit's candidates (default: its own, cbm first); "
                         "e.g. cbm-res,ptm,hsh3,rbf")
    ap.add_argument("--target", choices=("dome", "captured"), default=None,
                    help="distance the default fit scores its candidates at (as cbm fit --target)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)
    scenes = [s for s in args.scenes.split(",") if s]
    bad = [s for s in scenes if s not in SCENES]
    if bad:
        ap.error(f"--scenes: expected a comma list from {','.join(SCENES)}, got {bad[0]!r}")
    kinds = [k for k in args.models.split(",") if k]
    sk = [k for k in args.sweep_models.split(",") if k]
    out = Path(args.out)
    only = [n for n in args.only_sweeps.split(",") if n]
    if any(n not in SWEEP_LABELS for n in only):
        ap.error(f"--only-sweeps: expected a comma list from {','.join(SWEEP_LABELS)}, got {args.only_sweeps!r}")
    try:
        more_black = tuple(float(v) for v in args.more_black_levels.split(",") if v.strip())
    except ValueError:
        ap.error(f"--more-black-levels: expected a comma list of numbers, got {args.more_black_levels!r}")
    if any(not 0.0 <= b < 1.0 for b in more_black):
        ap.error(f"--more-black-levels: expected black levels in [0, 1), got {args.more_black_levels!r}")
    if args.sweep_report:  # from the CSVs: no Mitsuba needed
        have = [n for n in scenes if (out / f"mitsuba_stability_{n}.csv").exists()]
        if not have:
            print(f"mitsuba_scenes: --sweep-report: no mitsuba_stability_SCENE.csv under {out}; run with --sweeps "
                  "first", file=sys.stderr)
            return 2
        sweep_report({n: load_sweep_csv(out / f"mitsuba_stability_{n}.csv") for n in have}, sk, out)
        return 0
    if not available():
        print("mitsuba_scenes: Mitsuba 3 is not installed (pip install -e '.[mitsuba]'); nothing to do")
        return 0
    default = default_kind()
    default_opts: dict[str, Any] = {}
    if args.candidates:
        from cbm import models

        default_opts["candidates"] = [c for c in args.candidates.split(",") if c]
        for c in default_opts["candidates"]:
            if c not in models.names():
                ap.error(f"--candidates: unknown model kind {c!r}; known: {','.join(models.names())}")
    if args.target:
        default_opts["target"] = args.target
    rows, infos, noise, all_ds = [], [], [], []
    sweep_out: dict[str, dict[str, list[dict[str, Any]]]] = {}
    for name in scenes:
        print(f"{name}: rendering (cached renders are reused)", file=sys.stderr, flush=True)
        datasets, info = scene_datasets(name, args.size, args.seed, args.spp, args.frame_spp, args.separated)
        infos.append(info)
        print(f"{name}: {info}", file=sys.stderr, flush=True)
        by_input: dict[str, list[dict[str, Any]]] = {}
        # plain first: sep is compared to it
        for ds in sorted(datasets, key=lambda d: d.info["input"] != "plain") if not args.sweeps_only else []:
            ref = None
            if ds.info["input"] == "sep":
                ref = min((r["rmse"] for r in by_input["plain"] if r.get("rmse")), default=None)
            ks = [k for k in kinds if k in CLASSIC] if ds.info["input"] == "plain" else kinds
            by_input[ds.info["input"]] = run_scene(ds, ks, default, ref, default_opts)
            for r in by_input[ds.info["input"]]:
                r.update(scene=name, size=args.size, spp=args.spp, input=ds.info["input"])
                rows.append(r)
        all_ds += datasets
        if args.sweeps:
            from cbm.io.benchreport import stability_grid_png
            from cbm.synth.scene import make_scene

            scene = make_scene(f"mitsuba:{name}", args.size, args.seed, spp=args.spp, frame_spp=args.frame_spp)
            csv_path = out / f"mitsuba_stability_{name}.csv"
            if more_black:
                sweep_out[name] = load_sweep_csv(csv_path) if csv_path.exists() else {}
                sweep_out[name].setdefault("black_level", []).extend(run_conditions(
                    "black_level", black_level_datasets(scene, datasets[0], args.seed, more_black), sk, default,
                    default_opts, {}))
            else:
                sweep_out[name] = run_sweeps(datasets[0], sk, args.seed, default, default_opts, scene, only)
            write_csv([dict(r, scene=name) for rs in sweep_out[name].values() for r in rs], csv_path)
            stability_grid_png(sweep_out[name], sk, out / f"mitsuba_stability_{name}.png", factor=FACTOR)
        if args.noise:
            noise += noise_rows(name, args.size, args.seed, args.spp)
    if args.sweeps_only:
        sweep_report(sweep_out, sk, out)
        print(f"\nwrote {out}/mitsuba_stability_SCENE.csv and .png, mitsuba_stability.png, mitsuba_breakdowns.md")
        return 0
    write_csv(rows, out / "mitsuba_scenes.csv")
    write_csv(infos, out / "mitsuba_scenes_info.csv")
    if noise:
        write_csv(noise, out / "mitsuba_noise.csv")
    render_png([d for d in all_ds if d.info["input"] == "true"], kinds, default, out / "mitsuba_scenes.png",
               default_opts)
    print(f"\nHeld-out RMSE x255 (ratio to the best of PTM/HSH3/RBF on the same input; sharpness), "
          f"{args.size}x{args.size}, {args.spp} spp, 30 fit + {HELD} held-out lights; default = {default}"
          + (f" {default_opts}" if default_opts else ""))
    for r in rows:
        if r.get("choice"):
            print(f"  {r['dataset']:16s} {r['choice']}")
    print(f"{'dataset':16s} " + " ".join(f"{k:>20s}" for k in kinds))
    for ds in all_ds:
        cells = []
        for k in kinds:
            cell = next((x for x in rows if x["dataset"] == ds.name and x["method"].split("(")[0] == k), None)
            if cell is None:
                cells.append(f"{'-':>20s}")
            elif cell.get("rmse") is None:
                cells.append(f"{'failed':>20s}")
            else:
                ratio = cell["vs_best_classic"]  # None when --models names no classic model
                cells.append(f"{255 * cell['rmse']:6.2f} ({'-' if ratio is None else f'{ratio:4.2f}'}x; "
                             f"{cell['sharpness']:4.2f})")
        print(f"{ds.name:16s} " + " ".join(f"{c:>20s}" for c in cells))
    if noise:
        print("\nRender noise (two sampler seeds; relative RMS, and absolute x255):")
        for n in noise:
            print(f"  {n['scene']:8s} light {n['light']:7s} direct {n['direct_rel_rms']:.3f} "
                  f"({n['direct_abs_rms_x255']:.2f})  global {n['global_rel_rms']:.3f} ({n['global_abs_rms_x255']:.2f})"
                  f"  full {n['full_rel_rms']:.3f} ({n['full_abs_rms_x255']:.2f})")
    if sweep_out:
        sweep_report(sweep_out, sk, out)
    print(f"\nwrote {out}/mitsuba_scenes.csv, mitsuba_scenes_info.csv, mitsuba_scenes.png"
          + (", mitsuba_stability_SCENE.csv and .png, mitsuba_stability.png, mitsuba_breakdowns.md"
             if sweep_out else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
