"""Crash safety: SIGKILL at any instant, then `rig capture --resume`, gives the identical session."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cbm.io.session import read_session
from tests.conftest import run_cli

ARGS = ["--size", "32", "--no-progress", "--seed", "5", "--scene", "cloth"]


def files_of(root: Path) -> dict[str, bytes]:
    out = {str(p.relative_to(root)): p.read_bytes() for p in sorted((root / "frames").rglob("*")) if p.is_file()}
    out["journal.jsonl"] = (root / "journal.jsonl").read_bytes()
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("ref")
    from cbm.lights import hemisphere
    from rig.positions import positions_yaml

    pos = d / "pos.yaml"
    pos.write_text(positions_yaml(hemisphere(6), settle_s=0.0))
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(d / "S"), *ARGS)
    assert r.returncode == 0, r.stderr
    return pos, d / "S"


def test_uninterrupted_session_is_complete_and_readable(reference: tuple[Path, Path]) -> None:
    _, ref = reference
    s = read_session(ref, require_complete=True)
    assert len(s.entries) == 1 + 6 * 10  # ambient + 6 positions x (white, black, 8 checkers)
    st = s.stack("p00")
    assert st.shape == (8, 32, 32, 3) and st.dtype == np.float32
    assert np.allclose(np.linalg.norm(s.light_dirs, axis=1), 1)
    m = json.loads((ref / "manifest.json").read_text())
    assert m["status"] == "complete" and m["simulation"]["scene"] == "cloth"
    assert m["patterns"]["square"] == 8 and len(m["patterns"]["shifts"]) == 8


@pytest.mark.parametrize("point", ["before-frame:0", "mid-frame:7", "after-frame:12", "mid-journal:13",
                                   "mid-frame:60", "after-frame:60"])
def test_sigkill_at_a_point_then_resume_gives_identical_session(reference: tuple[Path, Path], tmp_path: Path,
                                                                  point: str) -> None:
    pos, ref = reference
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(out), *ARGS,
                env={"CBM_RIG_CRASH_AT": point})
    assert r.returncode == -signal.SIGKILL
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    with pytest.raises(Exception, match="incomplete"):
        read_session(out, require_complete=True)
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert files_of(out) == files_of(ref)


def test_sigkill_from_outside_at_random_instants(reference: tuple[Path, Path], tmp_path: Path) -> None:
    pos, ref = reference
    out = tmp_path / "S"
    cmd = [sys.executable, "-m", "rig", "capture", "--positions", str(pos), "--out", str(out), *ARGS]
    for kill_after_lines in (5, 23, 41):
        if not out.exists():
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        else:
            proc = subprocess.Popen([sys.executable, "-m", "rig", "capture", "--resume", str(out), "--no-progress"],
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        j = out / "journal.jsonl"
        while time.monotonic() < deadline and proc.poll() is None:
            if j.exists() and j.read_bytes().count(b"\n") >= kill_after_lines:
                break
            time.sleep(0.002)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert files_of(out) == files_of(ref)


def test_corrupt_trailing_frame_is_detected_and_retaken(reference: tuple[Path, Path], tmp_path: Path) -> None:
    pos, ref = reference
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(out), *ARGS,
                env={"CBM_RIG_CRASH_AT": "before-frame:30"})
    assert r.returncode == -signal.SIGKILL
    last = json.loads((out / "journal.jsonl").read_text().splitlines()[-1])
    f = out / last["file"]
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])  # truncated by a failing disk, say
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "corrupt" in r.stderr and last["file"] in r.stderr
    assert files_of(out) == files_of(ref)


def test_resume_of_complete_session_changes_nothing(reference: tuple[Path, Path]) -> None:
    _, ref = reference
    before = files_of(ref)
    r = run_cli("rig", "capture", "--resume", str(ref))
    assert r.returncode == 0 and "already complete" in r.stdout
    assert files_of(ref) == before


def test_existing_session_is_not_overwritten_without_asking(reference: tuple[Path, Path]) -> None:
    pos, ref = reference
    before = files_of(ref)
    r = run_cli("rig", "capture", "--positions", str(pos), "--out", str(ref), *ARGS)
    assert r.returncode == 2 and "--resume" in r.stderr and "Traceback" not in r.stderr
    assert files_of(ref) == before


def test_ctrl_c_leaves_session_resumable(reference: tuple[Path, Path], tmp_path: Path) -> None:
    pos, ref = reference
    seen = []
    for attempt in range(3):
        out = tmp_path / f"S{attempt}"
        # SIGINT at its default in the child (an ignored SIGINT is inherited across exec)
        proc = subprocess.Popen([sys.executable, "-m", "rig", "capture", "--positions", str(pos), "--out", str(out),
                                 *ARGS], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        j = out / "journal.jsonl"
        deadline = time.monotonic() + 60
        # early in the capture (5 of 61 frames): a 32 px frame takes milliseconds
        lines = 0
        while time.monotonic() < deadline and lines < 5:
            lines = j.read_bytes().count(b"\n") if j.exists() else 0
            time.sleep(0.002)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
        seen.append((lines, proc.returncode))
        # a test process starved on a loaded machine can signal after the capture's last frame (it then ends
        # complete, exit 0): that attempt did not test Ctrl-C, so take another
        if proc.returncode != 0:
            break
    assert proc.returncode == 130, (seen, err)
    assert "resume with: rig capture --resume" in err and "Traceback" not in err
    assert json.loads((out / "manifest.json").read_text())["status"] == "incomplete"
    r = run_cli("rig", "capture", "--resume", str(out), "--no-progress")
    assert r.returncode == 0
    assert files_of(out) == files_of(ref)
    assert os.path.exists(out / "manifest.json")


def test_calibration_recorded_during_a_capture_survives_the_final_manifest_write(tmp_path: Path) -> None:
    from cbm.io.session import SessionWriter, atomic_write_text, read_manifest
    from cbm.lights import hemisphere
    from cbm.patterns import PatternConfig
    from cbm.plan import Plan
    from rig.positions import parse_positions, positions_yaml

    plan = Plan(tuple(parse_positions(positions_yaml(hemisphere(6)))), PatternConfig())
    w = SessionWriter.create(tmp_path / "S", plan, {"simulation": None})
    m = read_manifest(tmp_path / "S")
    m["calibration"] = {"light_dirs": [[0, 0, 1]] * 6}
    atomic_write_text(tmp_path / "S" / "manifest.json", json.dumps(m))
    w.set_status("complete")
    w.close()
    after = read_manifest(tmp_path / "S")
    assert after["status"] == "complete" and after["calibration"] == m["calibration"]
