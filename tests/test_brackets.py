"""Exposure brackets: each frame captured at several exposures, stored raw, merged into one linear frame
for separation, so what clips at one exposure is recovered from another."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cbm.io.session import read_session
from cbm.synth.scene import make_scene
from tests.conftest import run_cli
from tests.test_session import files_of

ARGS = ["--size", "32", "--scene", "glossy", "--seed", "3", "--no-progress", "--sim-exposure", "5"]


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    d = tmp_path_factory.mktemp("br")
    from cbm.lights import hemisphere
    from rig.positions import positions_yaml

    pos = d / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(6), settle_s=0.0))
    for name, extra in (("plain", []), ("bracketed", ["--brackets", "0.25,1"])):
        r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(d / name), *ARGS, *extra)
        assert r.returncode == 0, r.stderr
    return pos, d / "plain", d / "bracketed"


def test_bracketed_session_stores_every_exposure_and_merges_them(sessions: tuple[Path, Path, Path]) -> None:
    _, plain, br = sessions
    s = read_session(br, require_complete=True)
    assert s.plan.exposures == (0.25, 1.0)
    assert len(s.entries) == 2 * (1 + 6 * 10)
    assert (br / "frames/p00/checker_03_x0.25.tif").is_file() and (br / "frames/p00/checker_03_x1.tif").is_file()
    # the long exposure is the plain capture's frame (same seed, same noise), the short one is 4x darker
    p = read_session(plain)
    where = max(p.position_names, key=lambda n: float((p.frame(n, "white") >= 0.999).mean()))
    long_ = s.raw_frame(where, "white_x1").astype(np.float64)
    assert np.array_equal(long_, p.raw_frame(where, "white").astype(np.float64))
    short = s.raw_frame(where, "white_x0.25").astype(np.float64)
    ok = (long_ < 60000) & (long_ > 2000)
    assert np.median(short[ok] / long_[ok]) == pytest.approx(0.25, rel=0.05)
    merged = s.frame(where, "white")
    clipped_plain = p.frame(where, "white") >= 0.999
    from cbm.synth.scene import light_dir

    pos = next(q for q in s.plan.positions if q.name == where)
    truth = 5 * make_scene("glossy", (32, 32), 3).full(light_dir(pos.azimuth, pos.elevation))
    assert clipped_plain.mean() > 0.01  # this exposure clips the highlights...
    rel = np.abs(merged[clipped_plain] - truth[clipped_plain]) / truth[clipped_plain]
    assert np.median(rel) < 0.03  # ...the bracket recovers them, in units of exposure 1 (above 1.0)
    assert merged.max() > 1.0


def test_bracket_separation_masks_fewer_saturated_pixels_and_is_accurate(sessions: tuple[Path, Path, Path]) -> None:
    from cbm.io.session_components import session_components
    from cbm.synth.scene import light_dir

    _, plain, br = sessions
    a, b = session_components(read_session(plain)), session_components(read_session(br))
    masked_a = np.mean([1 - s.valid.mean() for s in a.separations])
    masked_b = np.mean([1 - s.valid.mean() for s in b.separations])
    assert masked_b < 0.5 * masked_a
    scene = make_scene("glossy", (32, 32), 3)
    pos = read_session(br).plan.positions
    for k in range(6):
        truth = 5 * scene.direct(light_dir(pos[k].azimuth, pos[k].elevation))
        v = b.separations[k].valid
        err = np.linalg.norm((b.separations[k].direct - truth)[v]) / np.linalg.norm(truth[v])
        assert err < 0.05


def test_bracketed_session_replays_and_resumes_identically(sessions: tuple[Path, Path, Path], tmp_path: Path) -> None:
    pos, _, br = sessions
    r = run_cli("rig", "replay", str(br), "--out", str(tmp_path / "R"), "--no-progress")
    assert r.returncode == 0 and "identical to" in r.stdout, r.stderr
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(out), *ARGS, "--brackets", "0.25,1",
                env={"CBM_RIG_CRASH_AT": "after-frame:31"})
    assert r.returncode < 0
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert files_of(out) == files_of(br)


@pytest.mark.parametrize("bad", ["0,1", "1,1", "a,b", "-1"])
def test_bad_brackets_exit_2(sessions: tuple[Path, Path, Path], tmp_path: Path, bad: str) -> None:
    pos, _, _ = sessions
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(tmp_path / "S"), "--brackets", bad)
    assert r.returncode == 2 and "--brackets" in r.stderr and not (tmp_path / "S").exists()
