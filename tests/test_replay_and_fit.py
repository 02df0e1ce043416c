"""Replay reproduces a recorded session through the whole pipeline; fit straight after capture."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cbm.lights import hemisphere
from rig.positions import positions_yaml
from tests.conftest import run_cli
from tests.test_session import files_of


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("rec")
    pos = d / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(12), settle_s=0.0))
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(d / "S"), "--size", "40", "--scene",
                "stone", "--seed", "2", "--no-progress", "--fit", "--model", "cbm")
    assert r.returncode == 0, r.stderr
    assert "ready" in r.stdout and "after the last frame" in r.stdout
    return pos, d / "S"


def test_replay_reproduces_the_recording(session: tuple[Path, Path], tmp_path: Path) -> None:
    _, s = session
    out = tmp_path / "R"
    r = run_cli("rig", "replay", str(s), "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "identical to" in r.stdout
    assert files_of(out) == files_of(s)


def test_replay_fails_clearly_when_the_plan_asks_for_a_missing_step(session: tuple[Path, Path],
                                                                      tmp_path: Path) -> None:
    _, s = session
    other = tmp_path / "other.yaml"
    other.write_text(positions_yaml(hemisphere(12, offset=7.0), settle_s=0.0))
    r = run_cli("rig", "replay", str(s), "--out", str(tmp_path / "R"), "--positions", str(other), "--no-progress")
    assert r.returncode == 2
    assert "the recording does not have" in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_fit_after_capture_leaves_a_model_that_matches_a_later_fit(session: tuple[Path, Path],
                                                                     tmp_path: Path) -> None:
    """The live path (separation overlapping capture) and `cbm fit SESSION` see the same components."""
    _, s = session
    assert (s / "model.cbm").exists()
    summary = json.loads((s / "fit-summary.json").read_text())
    assert summary["positions"] == 12 and summary["model_kind"] == "cbm"
    r = run_cli("cbm", "fit", str(s), "--model", "cbm", "--out", str(tmp_path / "later.cbm"))
    assert r.returncode == 0, r.stderr
    from cbm.io.modelfile import load_model

    live, later = load_model(s / "model.cbm"), load_model(tmp_path / "later.cbm")
    l = np.array([[0.3, -0.2, 0.93]])
    l /= np.linalg.norm(l)
    assert np.allclose(live.render(l), later.render(l), atol=1e-6)


def test_live_fitted_model_relights_close_to_the_truth(session: tuple[Path, Path]) -> None:
    """The live-fitted CBM model vs the simulator's truth at an unseen light, and against PTM."""
    from cbm.fit import fit_model
    from cbm.io.modelfile import load_model
    from cbm.io.session import read_session
    from cbm.io.session_components import session_components
    from cbm.synth.scene import light_dir, make_scene

    _, s = session
    scene = make_scene("stone", (40, 40), 2)
    ls = np.array([light_dir(100, 55), light_dir(250, 25), light_dir(10, 40)])
    truth = np.stack([scene.full(l) for l in ls])
    cbm_render = load_model(s / "model.cbm").render(ls)
    ptm_render = fit_model(session_components(read_session(s)).fit_input(), "ptm").render(ls)
    err = lambda r: float(np.sqrt(np.mean((r - truth) ** 2)))  # noqa: E731
    print("rmse x255: cbm", 255 * err(cbm_render), "ptm", 255 * err(ptm_render))
    assert err(cbm_render) < 0.8 * err(ptm_render)
    assert np.linalg.norm(cbm_render - truth) / np.linalg.norm(truth) < 0.1


def test_import_cbm_loads_no_device_or_rig_code() -> None:
    code = ("import sys, cbm, cbm.separation, cbm.fit, cbm.models; "
            "bad = [m for m in ('serial', 'cv2', 'rig') if m in sys.modules]; print(bad)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.strip() == "[]"


def test_recorded_flat_field_and_dark_are_applied_before_separation(session: tuple[Path, Path],
                                                                      tmp_path: Path) -> None:
    import shutil

    from cbm.io.images import write_image
    from cbm.io.session import read_session
    from cbm.io.session_components import session_components

    _, s = session
    s2 = tmp_path / "S"
    shutil.copytree(s, s2)
    plain = session_components(read_session(s2))
    m = json.loads((s2 / "manifest.json").read_text())
    flat = np.full((40, 40, 3), 0.5, np.float32)
    flat[:, :20] = 0.25  # a vignetted left half
    write_image(tmp_path / "flat.exr", flat)
    m["calibration"] = {"radiometry": {"flat": str(tmp_path / "flat.exr")}}
    (s2 / "manifest.json").write_text(json.dumps(m))
    corrected = session_components(read_session(s2))
    k = 3
    ok = plain.separations[k].valid & corrected.separations[k].valid
    ratio = corrected.separations[k].direct[ok] / np.maximum(plain.separations[k].direct[ok], 1e-6)
    left = np.zeros((40, 40), bool)
    left[:, :20] = True
    big = plain.separations[k].direct[ok].mean(axis=-1) > 0.02
    assert np.median(ratio[(left[ok]) & big]) == pytest.approx(4.0, rel=0.02)
    assert np.median(ratio[(~left[ok]) & big]) == pytest.approx(2.0, rel=0.02)
