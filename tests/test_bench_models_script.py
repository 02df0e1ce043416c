"""bench/models.py: its argument errors, and the tiled-vs-whole comparison it reports."""

from __future__ import annotations

import pytest

from tests.conftest import load_bench


@pytest.fixture(scope="module")
def bench_models():
    return load_bench("models.py")


@pytest.mark.parametrize("argv,what", [(["--tiling", "abc"], "--tiling"), (["--tiling", "4"], "--tiling"),
                                       (["--models", "nosuch", "--no-cost"], "unknown model kind 'nosuch'"),
                                       (["--cost-scenes", "marble"], "--cost-scenes")])
def test_bad_arguments_exit_2_with_one_line(bench_models, capsys, argv, what):
    with pytest.raises(SystemExit) as e:
        bench_models.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert what in err and "Traceback" not in err


def test_tiling_rows_compare_tiled_and_whole_fits(bench_models):
    rows = bench_models.tiling(["ptm", "cbm-height", "cbm"], [80], 12, 0, tile_pixels=80 * 8)
    assert [r["kind"] for r in rows] == ["ptm", "cbm-height", "cbm"]
    for r in rows:
        # the same held-out error either way (sampled image-wide scalars move CBM by well under 1%)
        assert abs(r["tiled_rmse"] - r["whole_rmse"]) <= 0.01 * r["whole_rmse"] + 1e-6, r
        # the memory claim on the models without cbm's context rows: at this tile budget (below the default) a
        # cbm band keeps the 48-row floor (cbm.fit.tile_rows), 2/3 of this 80-row image, so its two concurrent
        # bands are not smaller than the whole fit; at the default budget a band's window is at most 2 tiles'
        # pixels (cbm.fit.MAX_WINDOW_TILES), which bench/task_memory.py measures at 6 and 24 MP
        if r["kind"] != "cbm":
            assert r["tiled_peak_mb"] < r["whole_peak_mb"], r
