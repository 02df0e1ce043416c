"""CBM study: held-out-light accuracy of the CBM variants against PTM and HSH3 on the simulator's scenes.

One command: ``.venv/bin/python -m bench.cbm_study [--size 128] [--scenes stone,cloth,...] [--variants ...]``.
Light protocol ``rings`` of ``cbm.heldout`` (30 lights on rings and the zenith, 10 held out between them;
``--lights random-dome``: 30 + 10 at random), the simulator's *true* direct/global components (separation is
studied elsewhere); every model is fitted through the registry (``cbm.fit``), a variant being a registered
kind plus options. Prints a table and writes ``bench/out/cbm_study.csv``. A baseline (PTM, HSH3) that fails
is an error naming it (exit 1), never replaced by another fit.

Metrics on the full image (direct + global), in full-scale units, from the evaluation core
(``cbm.heldout.score``): RMSE, p99 of |error|, RMSE inside cast shadows (true visibility < 0.5; 0 when
there is none), sharpness ratio (luminance gradient energy of the render over that of the truth); and the
highlight recall / false highlights below.
"""

from __future__ import annotations

import argparse
import csv
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.models import SHADOW_RICH, separated_input
from cbm import heldout, models
from cbm.data import make_fit_input
from cbm.evaluate import rmse
from cbm.heldout import Case
from cbm.study import ABLATIONS, TrueShadowOracle  # registers the paper variants too
from cbm.synth.scene import SCENES, Scene, make_scene

ROOT = Path(__file__).resolve().parents[1]
BASELINES = ("ptm", "hsh3")
LIGHTS = ("rings", "random-dome")


class BaselineError(RuntimeError):
    """A baseline failed to fit or render: the study has no reference for the scene."""


def baseline(name: str, case: Case) -> heldout.Scored:
    """Baseline ``name`` (a registered model) fitted on the case's whole images through the evaluation core;
    its failure is an error naming it."""
    try:
        return heldout.run(replace(case, fit=make_fit_input(case.fit.light_dirs, case.fit.total())), name)
    except Exception as exc:
        raise BaselineError(f"baseline {name} failed on {case.name}: {type(exc).__name__}: {exc}") from exc


def metrics(pred: np.ndarray, case: Case, spec: np.ndarray) -> dict[str, float]:
    """The evaluation core's metrics of ``pred`` and, ``spec`` (M, H, W) being the true highlight luminance,
    highlight_recall: of the pixels with a true highlight above 0.05, the fraction rendered with at least half
    of it; false_highlights: of the pixels without one (< 0.01), the fraction rendered more than 0.05 too
    bright."""
    r = heldout.score(pred, case)
    lum_err = (np.asarray(pred, np.float32) - case.truth).mean(axis=-1)
    hi, lo = spec > 0.05, spec < 0.01
    return {
        "rmse": float(r["rmse"]),
        "p99": float(r["p99"]),
        "rmse_shadow": float(r.get("shadow_rmse") or 0.0),
        "sharpness": float(r["sharpness"] or 0.0),
        "highlight_recall": float((lum_err[hi] > -0.5 * spec[hi]).mean()) if hi.any() else float("nan"),
        "false_highlights": float((lum_err[lo] > 0.05).mean()) if lo.any() else float("nan"),
    }


def true_specular(scene: Any, l: np.ndarray) -> np.ndarray:
    """The highlight part of the simulator's direct component (H, W), as in cbm.synth.scene.Scene.direct."""
    return (scene.exposure * scene.visibility(l) * scene.ks * scene.specular_lobe(l)
            * (scene.cosine(l) > 0)).astype(np.float32)


# ---- variants -------------------------------------------------------------------------------------------
# name -> (registered kind, options over its defaults): the registered CBM variants, then ablations of the best
_CBM = "cbm-phys"
VARIANTS: dict[str, tuple[str, dict[str, Any]]] = {
    **{k: (k, {}) for k in models.names() if k.startswith("cbm")},
    # ablations (cbm.study.ABLATIONS): each a full option set of the variant it changes, fitted as "cbm-phys"
    **{name: (_CBM, opts) for name, opts in ABLATIONS.items()},
}


def study_case(scene: Scene, name: str, seed: int, noise: float, sep: bool, plain: bool,
               lights: str) -> tuple[Case, str]:
    """The scene's case under protocol ``lights``: true components (plus independent ``noise`` per
    component), or separated from simulated captures; ``plain``: whole images, no separation."""
    split = heldout.light_split(lights, seed)
    case = heldout.scene_case(scene, split, name=name)
    inp = case.fit
    assert inp.global_ is not None
    if noise > 0:
        # separation noise: independent per component (the max-min / least-squares estimates amplify the
        # camera's), so negative values occur, as in real separated data
        rng = np.random.default_rng(seed + 1)
        inp = make_fit_input(split.fit, (inp.direct + rng.normal(0, noise, inp.direct.shape)).astype(np.float32),
                             (inp.global_ + rng.normal(0, noise, inp.global_.shape)).astype(np.float32))
    if sep:
        inp = separated_input(scene, split.fit, seed)
    cond = "separated" if sep else f"noise={noise:g}"
    if plain:  # ordinary RTI images: no separation, the direct model sees the whole image
        inp = make_fit_input(split.fit, inp.total())
        cond += ",plain"
    return replace(case, fit=inp), cond


def run_scene(name: str, size: int, variants: list[str], seed: int = 0, noise: float = 0.0,
              sep: bool = False, plain: bool = False, lights: str = "rings") -> list[dict[str, Any]]:
    """One row per baseline and variant on scene ``name``."""
    scene = make_scene(name, size=(size, size), seed=seed)
    case, cond = study_case(scene, name, seed, noise, sep, plain, lights)
    vis = np.stack([scene.visibility(l) for l in case.held_dirs])
    spec_t = np.stack([true_specular(scene, l) for l in case.held_dirs])
    rows = []
    for b in BASELINES:
        done = baseline(b, case)
        rows.append(dict(scene=name, seed=seed, input=cond, method=b, ncoef=int(done.model.meta["n_coefficients"]),
                         fit_s=done.fit_s, **metrics(done.pred, case, spec_t)))
    for v in variants:
        kind, opts = VARIANTS[v]
        done = heldout.run(case, kind, **opts)
        pred = done.pred
        if opts.get("shadow") == "true":  # the same fit rendered with the true shadow masks
            cbm_fit: Any = done.model.fitted  # a CbmModel, whose parts the oracle renders
            pred = TrueShadowOracle(cbm_fit, vis).render(case.held_dirs)
        rows.append(dict(scene=name, seed=seed, input=cond, method=v, ncoef=int(done.model.meta["n_coefficients"]),
                         fit_s=done.fit_s, **metrics(pred, case, spec_t)))
    return rows


def global_table(scenes: list[str], size: int, seed: int) -> list[dict[str, Any]]:
    """Table-1-style: held-out RMSE of each global model alone, on the true global component."""
    from cbm.global_ import GLOBAL_MODELS, fit_global

    rows = []
    split = heldout.light_split("rings", seed)
    for name in scenes:
        scene = make_scene(name, size=(size, size), seed=seed)
        g = np.stack([scene.global_(l) for l in split.fit])
        gt = np.stack([scene.global_(l) for l in split.held])
        for kind in GLOBAL_MODELS:
            for color in ("rgb", "lrgb"):
                m = fit_global(kind, g, split.fit, color=color)
                rows.append(dict(scene=name, model=kind, color=color, ncoef=m.n_coefficients,
                                 rmse=rmse(m.render(split.held), gt)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.0, help="separation noise sigma added to both components")
    ap.add_argument("--global-table", action="store_true", help="also the Table-1-style global model comparison")
    ap.add_argument("--plain", action="store_true", help="fit CBM on whole images (plain RTI input)")
    ap.add_argument("--lights", choices=LIGHTS, default="rings",
                    help="light protocol (cbm.heldout): rings = 30 on rings + 10 between them; random-dome = 30 + 10 "
                         "uniform on the dome")
    ap.add_argument("--separated", action="store_true",
                    help="fit on components separated from simulated checkerboard captures")
    ap.add_argument("--out", default=None, help="CSV path (default bench/out/cbm_study[_noiseX].csv)")
    a = ap.parse_args(argv)
    variants = [v for v in a.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"--variants: unknown {unknown}; expected some of {', '.join(VARIANTS)}")
    rows: list[dict[str, Any]] = []
    try:
        for s in a.scenes.split(","):
            rows += run_scene(s, a.size, variants, a.seed, a.noise, a.separated, a.plain, a.lights)
    except BaselineError as exc:
        print(f"cbm_study: {exc}", file=sys.stderr)
        return 1
    best_base: dict[str, float] = {}
    for r in rows:
        if r["method"] in BASELINES:
            best_base[r["scene"]] = min(best_base.get(r["scene"], np.inf), r["rmse"])
    for r in rows:
        r["rmse_vs_best_baseline"] = r["rmse"] / best_base[r["scene"]]
    hdr = f"{'scene':8s} {'method':26s} {'ncoef':>5s} {'rmse':>8s} {'xbest':>6s} {'p99':>7s} {'rmse_sh':>8s} " \
          f"{'sharp':>6s} {'hl_rec':>6s} {'hl_fp':>6s} {'fit_s':>6s}"
    print(hdr)
    for r in rows:
        print(f"{r['scene']:8s} {r['method']:26s} {r['ncoef']:5d} {r['rmse']:8.5f} {r['rmse_vs_best_baseline']:6.3f} "
              f"{r['p99']:7.4f} {r['rmse_shadow']:8.5f} {r['sharpness']:6.3f} {r['highlight_recall']:6.3f} "
              f"{r['false_highlights']:6.3f} {r['fit_s']:6.2f}")
    # geometric mean over the shadow-rich scenes of the ratio to the better baseline
    print("\ngeometric mean of rmse / min(PTM, HSH3) over shadow-rich scenes present:")
    methods = list(dict.fromkeys(r["method"] for r in rows))
    for mth in methods:
        rs = [r["rmse_vs_best_baseline"] for r in rows if r["method"] == mth and r["scene"] in SHADOW_RICH]
        if rs:
            print(f"  {mth:26s} {float(np.exp(np.mean(np.log(rs)))):.3f}")
    out = Path(a.out) if a.out else ROOT / "bench" / "out" / (
        "cbm_study_random_lights.csv" if a.lights == "random-dome" else
        "cbm_study_plain.csv" if a.plain else "cbm_study_separated.csv" if a.separated else
        "cbm_study.csv" if a.noise == 0 else f"cbm_study_noise{a.noise:g}.csv")
    out.parent.mkdir(parents=True, exist_ok=True)
    with out.open("w", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=list(rows[0]))
        wr.writeheader()
        wr.writerows(rows)
    print(f"\nwrote {out}")
    if a.global_table:
        gt = global_table(a.scenes.split(","), a.size, a.seed)
        print("\nglobal component alone, held-out RMSE x 1000 (Table 1 style; rgb = per channel):")
        models_ = list(dict.fromkeys((r["model"], r["color"]) for r in gt))
        print(f"{'scene':8s} " + " ".join(f"{m + '/' + c:>17s}" for m, c in models_))
        for sc in dict.fromkeys(r["scene"] for r in gt):
            vals = {(r["model"], r["color"]): r["rmse"] for r in gt if r["scene"] == sc}
            print(f"{sc:8s} " + " ".join(f"{1000 * vals[k]:17.3f}" for k in models_))
        gout = out.with_name("cbm_global_table.csv")
        with gout.open("w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=list(gt[0]))
            wr.writeheader()
            wr.writerows(gt)
        print(f"wrote {gout}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
