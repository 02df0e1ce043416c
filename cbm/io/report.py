"""`cbm report SESSION_OR_INPUT_OR_MODEL --out report.html`: one self-contained HTML page (images inline as
data URIs, no network) summarizing a capture and what the models make of it.

Sections, each shown when its data exists (and said to be missing when not):

1. capture summary: the light positions on the hemisphere (polar plot, held-out ones marked), image size,
   encoding, exposure and warnings from the session manifest, separation validity;
2. components: direct and global of a few positions side by side;
3. held out: every 5th light is held out, the models (default ``validated``, ``cbm``, ``ptm``, ``hsh3``) are
   fitted on the rest; renders beside the captured truth with absolute-error heat maps; for a validated model
   its choice map (which model each region chose, and the cross-validated error per region);
4. the paper's Fig. 9 boxplot of per-pixel absolute errors (8-bit units) per model;
5. model size (coefficients per pixel, bytes per pixel) and the speed / accuracy chart (fit time and render
   throughput against held-out RMSE).

For a MODEL alone there is no truth: the page shows its renders, size and diagnostics.
"""

from __future__ import annotations

import base64
import html
import io
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from cbm.errors import InputError
from cbm.io.jsondoc import read_json_object

DEFAULT_KINDS = ("validated", "cbm", "ptm", "hsh3")
THUMB = 256


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _img_uri(img: np.ndarray, encode: bool = True) -> str:
    """(H, W, C) linear float -> PNG data URI (sRGB-encoded for display), downsampled to <= THUMB px."""
    import matplotlib.pyplot as plt

    from cbm.io.images import linear_to_srgb

    a = np.asarray(img, np.float32)
    step = max(1, int(np.ceil(max(a.shape[:2]) / THUMB)))
    a = a[::step, ::step]
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    a = linear_to_srgb(a) if encode else np.clip(a, 0, 1)
    buf = io.BytesIO()
    plt.imsave(buf, a, format="png", cmap="gray" if a.ndim == 2 else None, vmin=0, vmax=1)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _heat_uri(err: np.ndarray, vmax: float) -> str:
    import matplotlib.pyplot as plt

    e = np.asarray(err, np.float32)
    step = max(1, int(np.ceil(max(e.shape[:2]) / THUMB)))
    buf = io.BytesIO()
    plt.imsave(buf, e[::step, ::step], format="png", cmap="magma", vmin=0, vmax=max(vmax, 1e-6))
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _figure(w: float, h: float) -> tuple[Any, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(w, h))


def positions_plot(light_dirs: np.ndarray, held: np.ndarray | None = None) -> str:
    """Polar plot of light positions: azimuth around, elevation from 90 (centre) to 0 (rim)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    l = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    az = np.arctan2(l[:, 1], l[:, 0])
    el = np.degrees(np.arcsin(np.clip(l[:, 2], -1, 1)))
    fig = plt.figure(figsize=(4, 4))
    ax: Any = fig.add_subplot(projection="polar")
    mask = np.zeros(len(l), bool) if held is None else np.isin(np.arange(len(l)), held)
    ax.scatter(az[~mask], 90 - el[~mask], c="tab:blue", s=22, label="fitted")
    if mask.any():
        ax.scatter(az[mask], 90 - el[mask], c="tab:red", marker="x", s=40, label="held out")
    ax.set_rlim(0, 90)
    ax.set_rticks([30, 60, 90])
    ax.set_yticklabels(["60", "30", "0 deg"])
    ax.legend(loc="lower left", fontsize=8, bbox_to_anchor=(-0.1, -0.12))
    ax.set_title("light positions (elevation from the rim)", fontsize=9)
    return _png(fig)


def _table(rows: list[list[str]], head: list[str]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    b = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{b}</table>"


CSS = """body{font:14px/1.45 sans-serif;margin:24px;max-width:1200px;color:#222}
h1{font-size:22px}h2{font-size:17px;margin-top:28px;border-bottom:1px solid #ccc}
table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f2f2f2}.grid{display:flex;flex-wrap:wrap;gap:10px}.grid figure{margin:0;text-align:center;
font-size:11px}.grid img{display:block;image-rendering:pixelated;width:160px}.warn{color:#a40}
.missing{color:#777;font-style:italic}"""


def _section(title: str, body: str, anchor: str) -> str:
    return f'<h2 id="{anchor}">{html.escape(title)}</h2>\n{body}\n'


def _missing(what: str) -> str:
    return f'<p class="missing">{html.escape(what)}</p>'


def _figure_grid(items: list[tuple[str, str]]) -> str:
    cells = "".join(f'<figure><img src="{u}" alt="{html.escape(c)}"><figcaption>{html.escape(c)}'
                    "</figcaption></figure>" for c, u in items)
    return f'<div class="grid">{cells}</div>'


def choice_map_uri(fitted: Any) -> str:
    """PNG data URI of a validated model's choice map: each pixel in the colour of its region's model."""
    import matplotlib.pyplot as plt

    from cbm.io.viewer import CHOICE_COLORS

    idx = fitted.pixel_choice()
    step = max(1, int(np.ceil(max(idx.shape) / THUMB)))
    pal = np.array([CHOICE_COLORS[j % len(CHOICE_COLORS)] for j in range(len(fitted.candidates))], np.float32)
    buf = io.BytesIO()
    plt.imsave(buf, pal[idx[::step, ::step]], format="png")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def choice_section(fitted: Any) -> str:
    """The section for a validated model: its choice map; each model's share, the score the choice minimized
    (the error at a new light of the fit's target) and the K-fold held-out error, over the fold fits' sample
    and over the regions it won; and the chosen model's score and K-fold error per region (heat maps)."""
    from cbm.io.viewer import CHOICE_COLORS
    from cbm.models.validated import region_errors, summary_line, target_words

    won = fitted.won()
    cv = fitted.diagnostics.get("cv_rmse", {})
    sc = fitted.diagnostics.get("score_rmse", cv)
    regions = region_errors(fitted)

    def x255(d: dict[str, Any], name: str) -> str:
        return f"{255 * d[name]:.2f}" if name in d else "n/a"

    def by_region(name: str) -> list[str]:
        e = regions.get(name)
        return ["-", "-"] if e is None else [f"{255 * e[1]:.2f}", f"{255 * e[2]:.2f}"]

    rows = []
    for j, name in enumerate(fitted.candidates):
        col = ",".join(str(int(255 * x)) for x in CHOICE_COLORS[j % len(CHOICE_COLORS)])
        sw = f'<span style="display:inline-block;width:12px;height:12px;background:rgb({col})"></span>'
        rows.append([f"{sw} {html.escape(name)}", f"{100 * won.get(name, 0.0):.1f} %", x255(sc, name),
                     x255(cv, name), *by_region(name)])
    if "validated" in cv:
        rows.append(["the choice", "100 %", x255(sc, "validated"), x255(cv, "validated"), *by_region("validated")])
    tiles = np.arange(fitted.shape[0]) // fitted.tile, np.arange(fitted.shape[1]) // fitted.tile
    idx = np.asarray(fitted.choice)[..., None].astype(int)
    target = target_words(fitted.params)
    items = [("choice map (one colour per model)", choice_map_uri(fitted))]
    for what, a in ((f"score of the chosen model per region (RMSE {target})", fitted.score_rmse()),
                    ("K-fold held-out RMSE of the chosen model per region", fitted.cv_rmse)):
        per_px = np.take_along_axis(np.asarray(a), idx, axis=2)[..., 0][tiles[0]][:, tiles[1]]
        items.append((f"{what}, 0 to {255 * float(per_px.max()):.1f} / 255", _heat_uri(per_px, float(per_px.max()))))
    enc = fitted.params.get("score_encoding", "")
    tab = _table(rows, ["model", "pixels won", f"score: {enc} RMSE {target} (8-bit)",
                        f"{enc} K-fold CV RMSE (8-bit)", "score, its regions", "K-fold, its regions"])
    return (f"<p>{html.escape(summary_line(fitted))}; regions of {fitted.tile} x {fitted.tile} px, blended over "
            f"{fitted.params.get('blend')} px. The choice minimizes the score: each candidate's error estimated "
            f"{html.escape(target)} (distance factor {fitted.params.get('distance_factor', 1.0)}: from its "
            "fold fits' error at their own lights towards their K-fold held-out error). The first two error "
            "columns are over the pixels the fold fits saw, the last two over the regions the model won.</p>"
            + _figure_grid(items) + tab)


def report_for_input(inp: Any, *, title: str, summary: dict[str, Any] | None = None,
                     kinds: tuple[str, ...] = DEFAULT_KINDS, every: int = 5) -> str:
    """The report page for captured data (a `cbm.data.FitInput`): held-out evaluation of `kinds`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from cbm.evaluate import compare
    from cbm.fit import fit_model

    summary = dict(summary or {})
    n = inp.n_lights
    held = np.arange(n)[every // 2::every] if n >= 2 * every else np.array([n // 2])
    keep = np.setdiff1d(np.arange(n), held)
    fit_inp = inp.lights(keep)
    hold = inp.lights(held)
    truth = hold.total()
    held_dirs = np.asarray(hold.light_dirs, np.float64)
    h, w, c = inp.shape
    parts: list[str] = []
    # 1. capture summary
    rows = [["lights", str(n)], ["held out", f"{len(held)} (every {every}th)"], ["image", f"{w} x {h} x {c}"],
            ["encoding of the sources", html.escape(str(inp.encoding))],
            ["separated (direct / global)", "yes" if inp.global_ is not None else "no (plain RTI images)"]]
    if inp.valid is not None:
        rows.append(["valid samples", f"{100 * float(np.mean(inp.valid)):.2f} %"])
    for k, v in summary.get("fields", {}).items():
        rows.append([html.escape(str(k)), html.escape(str(v))])
    warns = list(summary.get("warnings", []))
    if inp.valid is not None and float(np.mean(inp.valid)) < 0.95:
        warns.append(f"{100 * (1 - float(np.mean(inp.valid))):.1f} % of samples invalid (saturated / masked)")
    wtxt = ("<ul>" + "".join(f'<li class="warn">{html.escape(str(x))}</li>' for x in warns) + "</ul>") if warns \
        else "<p>no warnings</p>"
    body = (f'<div class="grid"><figure><img src="{positions_plot(inp.light_dirs, held)}" alt="positions">'
            f"</figure><div>{_table(rows, ['', ''])}<h3>warnings</h3>{wtxt}</div></div>")
    parts.append(_section("Capture summary", body, "capture"))
    # 2. components
    idx = np.linspace(0, n - 1, min(4, n)).round().astype(int)
    if inp.global_ is not None:
        items = []
        for i in idx:
            nm = inp.names[i] if inp.names else f"light {i}"
            items.append((f"{nm}: direct", _img_uri(inp.direct[i])))
            items.append((f"{nm}: global", _img_uri(inp.global_[i])))
        parts.append(_section("Direct and global components", _figure_grid(items), "components"))
    else:
        parts.append(_section("Direct and global components",
                              _missing("the input was not separated (plain RTI images): no components"),
                              "components"))
    # 3. held-out renders
    results: list[dict[str, Any]] = []
    for kind in kinds:
        try:
            t0 = time.perf_counter()
            m = fit_model(fit_inp, kind)
            fit_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            pred = m.render(held_dirs, encoded=False)
            render_s = time.perf_counter() - t0
        except Exception as exc:  # noqa: BLE001 - one failing model is a finding of the report, not a crash
            results.append({"kind": kind, "error": f"{type(exc).__name__}: {exc}"})
            continue
        res = compare(pred, truth)
        results.append({"kind": kind, "pred": pred, "res": res, "fit_s": fit_s, "fitted": m.fitted,
                        "mpix_s": len(held_dirs) * h * w / max(render_s, 1e-9) / 1e6,
                        "ncoef": float(m.meta.get("n_coefficients", 0)),
                        "bytes_pp": float(sum(np.asarray(a).nbytes for a in m.fitted.arrays().values())) / (h * w),
                        "abs": np.abs(pred - truth).mean(axis=-1)})
    ok = [r for r in results if "error" not in r]
    if ok:
        vmax = float(max(np.percentile(r["abs"], 99) for r in ok))
        show = list(range(min(3, len(held))))
        body = (f"<p>Absolute error heat maps share one scale: 0 (black) to {vmax * 255:.1f} / 255 (p99 of all "
                "models). Images are sRGB-encoded for display.</p>")
        for j in show:
            el = np.degrees(np.arcsin(np.clip(held_dirs[j, 2], -1, 1)))
            items = [(f"truth: held-out light {held[j]} ({el:.0f} deg)", _img_uri(truth[j]))]
            for r in ok:
                items.append((f"{r['kind']} render", _img_uri(r["pred"][j])))
                items.append((f"{r['kind']} |error|", _heat_uri(r["abs"][j], vmax)))
            body += _figure_grid(items)
    else:
        body = _missing("no model could be fitted")
    errs = [r for r in results if "error" in r]
    if errs:
        body += "<ul>" + "".join(f'<li class="warn">{html.escape(r["kind"])}: {html.escape(r["error"])}</li>'
                                 for r in errs) + "</ul>"
    parts.append(_section("Renders at held-out lights", body, "heldout"))
    for r in ok:
        if r["kind"] == "validated":
            parts.append(_section("Validated fit: which model each region chose", choice_section(r["fitted"]),
                                  "choice"))
    # 4. boxplot
    if ok:
        fig, ax = _figure(1.6 + 1.2 * len(ok), 3.4)
        data = [r["abs"].ravel() * 255 for r in ok]
        ax.boxplot(data, showfliers=False, whis=1.5)
        ax.set_xticks(range(1, len(ok) + 1), [r["kind"] for r in ok])
        ax.set_ylabel("|error| per pixel (8-bit units)")
        ax.set_title("held-out absolute error (Fig. 9 style; outliers not drawn)", fontsize=9)
        rows = [[html.escape(r["kind"]), f"{r['res']['rmse'] * 255:.2f}", f"{r['res']['p50'] * 255:.2f}",
                 f"{r['res']['p75'] * 255:.2f}", f"{r['res']['p99'] * 255:.2f}", f"{r['res']['ssim']:.4f}",
                 f"{100 * r['res']['outlier_fraction']:.2f} %"] for r in ok]
        tab = _table(rows, ["model", "RMSE", "median", "p75", "p99", "SSIM", "outliers"])
        parts.append(_section("Error distribution", f'<img src="{_png(fig)}" alt="boxplot">{tab}', "boxplot"))
    else:
        parts.append(_section("Error distribution", _missing("no fitted model"), "boxplot"))
    # 5. size and speed/accuracy
    if ok:
        rows = [[html.escape(r["kind"]), f"{r['ncoef']:.0f}", f"{r['bytes_pp']:.0f}", f"{r['fit_s']:.2f}",
                 f"{r['mpix_s']:.1f}"] for r in ok]
        tab = _table(rows, ["model", "coefficients / pixel", "bytes / pixel", "fit s", "render Mpx/s"])
        fig, ax = plt.subplots(1, 2, figsize=(8, 3.2))
        for r in ok:
            ax[0].scatter(r["fit_s"], r["res"]["rmse"] * 255)
            ax[0].annotate(r["kind"], (r["fit_s"], r["res"]["rmse"] * 255), fontsize=8)
            ax[1].scatter(r["mpix_s"], r["res"]["rmse"] * 255)
            ax[1].annotate(r["kind"], (r["mpix_s"], r["res"]["rmse"] * 255), fontsize=8)
        ax[0].set_xlabel("fit time (s)")
        ax[1].set_xlabel("render throughput (Mpx/s)")
        for a in ax:
            a.set_ylabel("held-out RMSE (8-bit)")
            a.set_xscale("log")
        fig.suptitle("speed / accuracy", fontsize=9)
        parts.append(_section("Model size, speed and accuracy", f'{tab}<img src="{_png(fig)}" alt="speed">',
                              "size"))
    else:
        parts.append(_section("Model size, speed and accuracy", _missing("no fitted model"), "size"))
    return _page(title, parts)


def report_for_model(model: Any, *, title: str) -> str:
    """The page for a model alone: renders at four lights, size, diagnostics (no truth to compare with)."""
    from cbm.transcode import hemisphere_lights

    h, w, c = model.shape
    lights = hemisphere_lights(4, 30.0)
    imgs = model.render(lights, encoded=False)
    items = [(f"light {np.round(l, 2).tolist()}", _img_uri(im)) for l, im in zip(lights, imgs, strict=True)]
    meta = model.meta
    rows = [["kind", html.escape(model.kind)], ["image", f"{w} x {h} x {c}"],
            ["coefficients / pixel", str(meta.get("n_coefficients", "?"))],
            ["bytes / pixel", f"{sum(np.asarray(a).nbytes for a in model.fitted.arrays().values()) / (h * w):.0f}"],
            ["fit lights", str(len(model.light_dirs))], ["encoding", html.escape(model.encoding)]]
    parts = []
    plot = (f'<img src="{positions_plot(model.light_dirs)}" alt="positions">' if len(model.light_dirs)
            else _missing("the model does not record its fit lights"))
    parts.append(_section("Capture summary", plot + _table(rows, ["", ""]), "capture"))
    parts.append(_section("Direct and global components", _missing("a model alone holds no captured images"),
                          "components"))
    parts.append(_section("Renders", _figure_grid(items) + _missing(
        "no held-out truth: run `cbm report` on the session or input to compare with captured images"), "heldout"))
    if model.kind == "validated":
        parts.append(_section("Validated fit: which model each region chose", choice_section(model.fitted),
                              "choice"))
    diag = html.escape(json.dumps(model.diagnostics, indent=1, default=str)[:4000])
    parts.append(_section("Model size and diagnostics", f"<pre>{diag}</pre>", "size"))
    return _page(title, parts)


def _page(title: str, parts: list[str]) -> str:
    try:
        from importlib.metadata import version

        v = version("cbm-rig")
    except Exception:  # noqa: BLE001 - a source tree without metadata
        v = "unknown"

    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{CSS}</style></head><body><h1>{html.escape(title)}</h1><p>cbm-rig {html.escape(str(v))}, "
            f"{stamp}</p>" + "".join(parts) + "</body></html>\n")


def session_summary(root: Path) -> dict[str, Any]:
    """Fields and warnings from a rig session's manifest (empty when not a session)."""
    mp = root / "manifest.json"
    if not mp.is_file():
        return {}
    try:
        m = read_json_object(mp)
    except InputError as exc:  # a report still comes out, saying why the capture summary is missing
        return {"warnings": [str(exc)]}
    fields: dict[str, Any] = {"status": m.get("status", "?")}
    for key in ("exposure", "exposure_us", "camera", "rig", "created", "positions_file"):
        if key in m:
            val = m[key]
            fields[key] = json.dumps(val, default=str)[:200] if isinstance(val, dict | list) else val
    cam = m.get("devices", {}).get("camera") if isinstance(m.get("devices"), dict) else None
    if cam:
        fields["camera"] = json.dumps(cam, default=str)[:200]
    warns = m.get("warnings", [])
    return {"fields": fields, "warnings": warns if isinstance(warns, list) else [str(warns)]}


def write_report(source: str | os.PathLike[str], out: str | os.PathLike[str], *,
                 kinds: tuple[str, ...] = DEFAULT_KINDS) -> Path:
    """Build the report for a session / input (.lp, cbm separate output) or a model, and write it."""
    from cbm.io.atomic import atomic_write_bytes

    p = Path(source)
    title = f"cbm report: {p.name}"
    is_model = (p / "model.json").is_file() or p.suffix.lower() in (".ptm", ".rti")
    if is_model:
        from cbm.io.loaders import load_any

        page = report_for_model(load_any(p), title=title)
    else:
        from cbm.io.inputs import read_input

        if not p.exists():
            raise InputError(f"{p}: no such session, input or model")
        page = report_for_input(read_input(p), title=title, summary=session_summary(p) if p.is_dir() else None,
                                kinds=kinds)
    o = Path(out)
    atomic_write_bytes(o, page.encode("utf-8"))
    return o
