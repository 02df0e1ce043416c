"""bench/mitsuba_scenes.py's sweep report: breakdown points, first losses to the best classic model, and the
chart and table rebuilt from the per-scene CSVs (no Mitsuba needed)."""

from __future__ import annotations

import pytest

from cbm.io.benchreport import write_csv
from tests.conftest import load_bench


@pytest.fixture(scope="module")
def ms():
    return load_bench("mitsuba_scenes.py")


def _rows(sweep: str, table: dict[str, list[float | None]], conds: list[str]) -> list[dict]:
    return [{"kind": k, "sweep": sweep, "condition": c, "x": float(c), "dataset": "s/true",
             "rmse": None if v is None else v / 255, "nonfinite": False}
            for k, vs in table.items() for c, v in zip(conds, vs, strict=True)]


def test_breakdown_is_the_first_condition_past_1_5x_and_loss_the_first_behind_the_best_classic(ms):
    rows = _rows("noise", {"ptm": [4.0, 5.0, 6.5], "rbf": [2.0, 2.9, 2.95], "cbm": [1.5, 2.0, 3.3]},
                 ["0", "0.01", "0.05"])
    from cbm.benchmark import breakdown

    assert breakdown(rows, "ptm", ms.FACTOR)["condition"] == "0.05"  # 6.5 > 1.5 x 4; 5.0 is not
    assert breakdown(rows, "rbf", ms.FACTOR) is None  # 2.95 < 1.5 x 2: holds
    assert breakdown(rows, "cbm", ms.FACTOR)["condition"] == "0.05"
    assert ms.first_loss(rows, "cbm")["condition"] == "0.05"  # 3.3 against rbf's 2.95
    assert ms.first_loss(rows, "rbf") is None  # a classic model is the reference, it cannot lose to it
    failed = _rows("lights", {"rbf": [2.0, 2.1], "cbm": [1.0, None]}, ["30", "6"])
    assert ms.first_loss(failed, "cbm")["condition"] == "6"
    table = ms.breakdown_table({"cloth": {"noise": rows, "lights": failed}}, ["ptm", "rbf", "cbm", "default"])
    lines = table.splitlines()
    assert lines[2] == "| cloth | noise | 0.05 (6.5) | holds | 0.05 (3.3); loses at 0.05 | - |"
    assert lines[3] == "| cloth | lights | - | holds | 6 (failed); loses at 6 | - |"


def test_sweep_report_rebuilds_chart_and_table_from_the_csvs(ms, tmp_path, capsys):
    rows = (_rows("noise", {"rbf": [2.0, 3.5], "cbm": [1.5, 2.0]}, ["0", "0.05"])
            + _rows("black_level", {"rbf": [9.0, 3.0, 3.1], "cbm": [8.0, 2.0, 3.2]}, ["0", "0.02", "0.35"]))
    write_csv([dict(r, scene="coin") for r in rows], tmp_path / "mitsuba_stability_coin.csv")
    assert ms.main(["--sweep-report", "--scenes", "coin,cloth", "--sweep-models", "rbf,cbm",
                    "--out", str(tmp_path)]) == 0
    assert (tmp_path / "mitsuba_stability.png").stat().st_size > 1000
    md = (tmp_path / "mitsuba_breakdowns.md").read_text().splitlines()
    # the black level's benign end is 0.02 (b = 0 breaks the separation's noise weights): its own table
    assert md[4:6] == ["| coin | noise | 0.05 (3.5) | holds; wins |",
                       "| coin | black_level | holds | 0.35 (3.2); loses at 0.35 |"]
    assert "| coin | 9.00 / 3.00 | 8.00 / 2.00 |" in md  # b = 0 / b = 0.02
    # the harsh ends: the best classic model there / cbm / the default (not run: -)
    assert md[-1] == ("| coin | RBF 2.0 / 1.5 / - | 0.05: RBF 3.5 / 2.0 / - | "
                      "0.35: RBF 3.1 / 3.2 / - |")
    assert "| coin | noise |" in capsys.readouterr().out
    assert ms.main(["--sweep-report", "--scenes", "cloth", "--out", str(tmp_path)]) == 2
    assert "no mitsuba_stability_SCENE.csv" in capsys.readouterr().err
