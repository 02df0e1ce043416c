"""bench/lobe_robustness.py: argument errors, and the study's claim at a small size: where the camera is near,
the lobe whose camera is chosen from the data beats both the distant-camera lobe and eq. 7's."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def lobe_bench():
    sys.path.insert(0, str(ROOT / "bench"))
    spec = importlib.util.spec_from_file_location("bench_lobe_script", ROOT / "bench" / "lobe_robustness.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_lobe_script"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("argv", [["--lobes", "phong"], ["--lights", "ring"], ["--camera", "0"]])
def test_bad_arguments_exit_2_with_one_line(lobe_bench, capsys, argv):
    assert lobe_bench.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lobe_robustness" in err[0]


def test_a_near_camera_is_found_and_pays(lobe_bench):
    rows = lobe_bench.run("perspective", 64, 0, "dome", 2.0)
    rmse = {r["model"]: r["rmse"] for r in rows}
    assert rmse["cbm"] < 0.5 * rmse["cbm (ggx, distant)"], rmse
    assert rmse["cbm"] < 0.5 * rmse["cbm (eq. 7 lobe)"], rmse
