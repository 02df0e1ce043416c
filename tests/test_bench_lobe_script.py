"""bench/lobe_robustness.py: argument errors, and the study's claim at a small size: where the camera is near,
the lobe whose camera is chosen from the data beats both the distant-camera lobe and eq. 7's."""

from __future__ import annotations

import pytest

from tests.conftest import load_bench


@pytest.fixture(scope="module")
def lobe_bench():
    return load_bench("lobe_robustness.py")


@pytest.mark.parametrize("argv", [["--lobes", "phong"], ["--lights", "ring"], ["--camera", "0"]])
def test_bad_arguments_exit_2_with_one_line(lobe_bench, capsys, argv):
    assert lobe_bench.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "lobe_robustness" in err[0]


def test_a_near_camera_is_found_and_pays(lobe_bench):
    rows = lobe_bench.run("perspective", 48, 0, "dome30+8random", 2.0)
    rmse = {r["model"]: r["rmse"] for r in rows}
    assert rmse["cbm"] < 0.5 * rmse["cbm (ggx, distant)"], rmse
    assert rmse["cbm"] < 0.5 * rmse["cbm (eq. 7 lobe)"], rmse
