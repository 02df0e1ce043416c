"""One owner of "session -> corrected frames -> components per position": `cbm fit S`, `cbm separate S`,
`rig replay S --fit` and the live fit of `rig capture --fit` give identical components on a session with a
recorded dark, flat field and camera response, and the corrected direct matches the simulator's truth."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from cbm.data import FitInput
from cbm.io.images import read_image, to_float, write_image
from cbm.lights import hemisphere
from cbm.radiometry import ResponseCurve
from rig.fitting import LiveFitter
from rig.positions import positions_yaml

SIZE = 32
SEED = 3
FLAT_LEFT, FLAT_RIGHT, DARK = 0.25, 0.5, 0.01


def _calibration(folder: Path) -> dict[str, Any]:
    """A recorded dark, a 0.25/0.5 flat (left/right halves) and a response curve (frame value v -> v**2)."""
    flat = np.full((SIZE, SIZE, 3), FLAT_RIGHT, np.float32)
    flat[:, : SIZE // 2] = FLAT_LEFT
    write_image(folder / "flat.exr", flat)
    write_image(folder / "dark.exr", np.full((SIZE, SIZE, 3), DARK, np.float32))
    v = np.linspace(0.0, 1.0, 257)
    curve = ResponseCurve(v, v**2)
    return {"radiometry": {"flat": str(folder / "flat.exr"), "dark": str(folder / "dark.exr"),
                           "linearity": {"response": curve.to_dict()}}}


def _sha(p: Path) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _through_the_camera(src: Path, dst: Path, calibration: dict[str, Any]) -> None:
    """`dst`: the session `src` as a camera with that dark, flat and response would have recorded it
    (frame = sqrt(flat * radiance + dark)), with the calibration recorded in its manifest."""
    shutil.copytree(src, dst)
    flat = to_float(read_image(calibration["radiometry"]["flat"]))
    entries = [json.loads(x) for x in (dst / "journal.jsonl").read_text().splitlines()]
    for e in entries:
        p = dst / e["file"]
        x = to_float(read_image(p))
        raw = np.sqrt(np.clip(flat * x + DARK, 0.0, 1.0))
        write_image(p, np.round(raw * 65535).astype(np.uint16), compression="none")
        e["sha256"], e["bytes"] = _sha(p), p.stat().st_size
    (dst / "journal.jsonl").write_text("".join(json.dumps(e, separators=(",", ":")) + "\n" for e in entries))
    m = json.loads((dst / "manifest.json").read_text())
    m["calibration"] = calibration
    (dst / "manifest.json").write_text(json.dumps(m, indent=1))


@pytest.fixture(scope="module")
def sessions(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from rig.cli import main as rig_main

    d = tmp_path_factory.mktemp("owner")
    pos = d / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(8), settle_s=0.0))
    assert rig_main(["capture", "--positions", str(pos), "--out", str(d / "plain"), "--size", str(SIZE),
                     "--scene", "stone", "--seed", str(SEED), "--no-progress"]) == 0
    cal = _calibration(d)
    _through_the_camera(d / "plain", d / "S", cal)
    return {"pos": pos, "S": d / "S", "dir": d}


@pytest.fixture
def live_fitters(monkeypatch: pytest.MonkeyPatch) -> list[LiveFitter]:
    """Every LiveFitter that finishes during the test (the sequencer's fit-after-capture path)."""
    done: list[LiveFitter] = []
    finish = LiveFitter.finish

    def spy(self: LiveFitter, *a: Any, **kw: Any) -> dict[str, Any]:
        out = finish(self, *a, **kw)
        done.append(self)
        return out

    monkeypatch.setattr(LiveFitter, "finish", spy)
    return done


def _assert_same(a: FitInput, b: FitInput) -> None:
    assert a.names == b.names
    np.testing.assert_allclose(a.light_dirs, b.light_dirs, atol=1e-6)
    np.testing.assert_array_equal(a.direct, b.direct)
    np.testing.assert_array_equal(a.global_, b.global_)
    np.testing.assert_array_equal(a.valid, b.valid)


def test_fit_separate_replay_and_live_fit_give_identical_components(sessions: dict[str, Path], tmp_path: Path,
                                                                    live_fitters: list[LiveFitter]) -> None:
    from cbm.cli import main as cbm_main
    from cbm.io.inputs import read_input
    from rig.cli import main as rig_main

    s = sessions["S"]
    fit_in = read_input(s)  # what `cbm fit S` fits
    assert cbm_main(["separate", str(s), "--out", str(tmp_path / "sep")]) == 0
    sep_in = read_input(tmp_path / "sep")  # what `cbm fit` reads back from `cbm separate S`
    _assert_same(fit_in, sep_in)

    assert rig_main(["replay", str(s), "--out", str(tmp_path / "R"), "--fit", "--model", "ptm",
                     "--no-progress"]) == 0
    assert len(live_fitters) == 1 and live_fitters[0].separated is not None
    _assert_same(fit_in, live_fitters[0].separated.fit_input())

    # the live fit of `rig capture --fit`: a session whose calibration is recorded before its frames
    from cbm.io.session import SessionWriter, read_manifest, read_session
    from cbm.io.session_components import session_components

    plain = read_manifest(sessions["dir"] / "plain")
    cal = json.loads((s / "manifest.json").read_text())["calibration"]
    live = tmp_path / "live"
    shutil.copytree(sessions["dir"] / "plain", live)
    for f in (live / "frames").rglob("*.tif"):
        f.unlink()
    (live / "journal.jsonl").write_text("")
    (live / "manifest.json").write_text(json.dumps({**plain, "status": "incomplete", "calibration": cal}))
    SessionWriter.open_for_resume(live)[0].close()
    assert rig_main(["capture", "--resume", str(live), "--fit", "--model", "ptm", "--no-report",
                     "--no-progress"]) == 0
    assert len(live_fitters) == 2 and live_fitters[1].separated is not None
    _assert_same(session_components(read_session(live)).fit_input(), live_fitters[1].separated.fit_input())


def test_the_corrected_direct_matches_the_truth_on_both_flat_halves(sessions: dict[str, Path],
                                                                   tmp_path: Path) -> None:
    """`cbm separate S` undoes the response, the dark and the 0.25/0.5 flat: the direct component on each
    half matches the simulator's true direct (what the camera would see with a flat of 1)."""
    from cbm.cli import main as cbm_main
    from cbm.io.inputs import read_input
    from cbm.synth.scene import make_scene

    assert cbm_main(["separate", str(sessions["S"]), "--out", str(tmp_path / "sep")]) == 0
    got = read_input(tmp_path / "sep")
    scene = make_scene("stone", (SIZE, SIZE), SEED)
    truth = np.stack([scene.direct(l) for l in got.light_dirs])
    half = SIZE // 2
    for cols in (slice(0, half), slice(half, SIZE)):
        ok = got.valid[:, :, cols]
        mean_got = float(got.direct[:, :, cols][ok].mean())
        mean_true = float(truth[:, :, cols][ok].mean())
        assert mean_got == pytest.approx(mean_true, rel=0.05)
