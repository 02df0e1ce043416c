"""`cbm bench --quick`: the one-command benchmark runs every registered method and writes its CSV and charts."""

from __future__ import annotations

import csv

import numpy as np

from cbm import models
from cbm.benchmark import pareto_front, summarize
from cbm.cli import main


def _csv(path):
    with open(path, encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def test_quick_bench_runs_every_method_and_writes_csv_and_charts(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["bench", "--quick", "--out", str(out), "--sweeps", "saturation"]) == 0
    text = capsys.readouterr().out
    rows = _csv(out / "bench.csv")
    assert {r["kind"] for r in rows} == set(models.names())
    for r in rows:
        assert r.get("error", "") == "", r
        assert np.isfinite(float(r["rmse"])) and float(r["fit_s"]) > 0 and int(r["disk_bytes"]) > 0
        assert r["nonfinite"] == "False"
    ptm = next(r for r in rows if r["kind"] == "ptm")
    assert float(ptm["fit_vs_ptm"]) == 1.0
    for name in ("pareto.png", "stability.png", "stability_saturation.png", "stability_saturation.csv",
                 "bench_summary.csv"):
        assert (out / name).stat().st_size > 0, name
    assert (out / "pareto.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "auto:" in text and "coefficients/pixel" in text and "Breakdown points" in text
    stab = _csv(out / "stability.csv")
    assert {r["sweep"] for r in stab} == {"saturation"}  # tests/test_stability.py runs every sweep


def test_bench_unknown_sweep_is_a_one_line_error(tmp_path, capsys):
    assert main(["bench", "--quick", "--no-stability", "--models", "ptm", "--sweeps", "nope",
                 "--out", str(tmp_path)]) == 2
    assert "unknown sweep" in capsys.readouterr().err


def test_pareto_front_keeps_only_undominated_points():
    x = [1.0, 2.0, 3.0, 0.5, 4.0, float("nan")]
    y = [5.0, 3.0, 4.0, 6.0, 1.0, 0.1]
    assert pareto_front(x, y) == [3, 0, 1, 4]


def test_summary_ratios_are_relative_to_ptm_on_the_same_dataset():
    rows = [
        {"dataset": "a", "kind": "ptm", "rmse": 0.02, "p99": 0.1, "ssim": 0.9, "sharpness": 0.8, "fit_s": 0.01,
         "fit_vs_ptm": 1.0, "render_mpix_s": 100.0, "render_vs_ptm": 1.0, "n_coefficients": 18.0,
         "bytes_per_pixel": 73.0},
        {"dataset": "a", "kind": "x", "rmse": 0.01, "p99": 0.05, "ssim": 0.95, "sharpness": 1.0, "fit_s": 0.1,
         "fit_vs_ptm": 10.0, "render_mpix_s": 10.0, "render_vs_ptm": 0.1, "n_coefficients": 9.0,
         "bytes_per_pixel": 37.0},
        {"dataset": "b", "kind": "x", "rmse": None},
    ]
    s = {r["kind"]: r for r in summarize(rows)}
    assert s["x"]["rmse_vs_ptm"] == 0.5 and s["x"]["fit_vs_ptm"] == 10.0 and s["x"]["failed"] == 1


def test_bench_on_an_lp_dataset_holds_lights_out(tmp_path, capsys):
    from test_models_ptm import hemisphere

    from cbm.io.images import write_image
    from cbm.io.lp import write_lp
    from cbm.synth.scene import make_scene

    s = make_scene("glossy", size=(16, 16), seed=1)
    l = hemisphere(20, seed=4)
    names = []
    for i, x in enumerate(l):
        img = np.clip(s.direct(x) + s.global_(x), 0, 1)
        names.append(f"img{i:02d}.png")
        write_image(tmp_path / names[-1], np.round(img * 65535).astype(np.uint16), fsync=False)
    write_lp(tmp_path / "set.lp", names, l)
    out = tmp_path / "o"
    assert main(["bench", "--lp", str(tmp_path / "set.lp"), "--models", "ptm,hsh3,auto", "--no-stability",
                 "--repeats", "1", "--out", str(out)]) == 0
    rows = _csv(out / "bench.csv")
    assert [r["dataset"] for r in rows] == ["set"] * 3 and {r["held_out"] for r in rows} == {"4"}
    assert all(np.isfinite(float(r["rmse"])) for r in rows)
    assert "auto" in capsys.readouterr().out


def test_unknown_scene_is_a_one_line_error() -> None:
    from tests.conftest import run_cli

    r = run_cli("cbm", "bench", "--scenes", "marble", "--quick")
    assert r.returncode == 2 and "--scenes: unknown scene 'marble'" in r.stderr and "Traceback" not in r.stderr
