"""`rig capture` options: the dry-run plan, and bad options exit 2 with one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.conftest import run_cli


def test_dry_run_lists_the_plan_without_writing(positions8: Path, tmp_path: Path) -> None:
    r = run_cli("rig", "capture", "--positions", str(positions8), "--dry-run", "--out", str(tmp_path / "S"))
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("rig: using the built-in simulated rig")
    steps = [ln.split()[0] for ln in lines[1:]]
    assert steps.count("move") == 8 and steps.count("settle") == 8
    assert steps.count("capture") == 1 + 8 * 10  # ambient + (white, black, 8 checkers) per position
    assert steps[:2] == ["show", "capture"]  # the ambient frame first, before any move
    assert "81 frames at 8 positions" in r.stderr
    assert not (tmp_path / "S").exists()


def test_custom_checker_square_and_step_change_the_pattern_count(positions8: Path) -> None:
    r = run_cli("rig", "capture", "--positions", str(positions8), "--dry-run", "--square", "12", "--step", "3")
    assert r.returncode == 0, r.stderr
    shows = [ln for ln in r.stdout.splitlines() if ln.startswith("show") and "checker_" in ln]
    assert len(shows) == 8 * (12 // 3) * (24 // 3)


@pytest.mark.parametrize("args, expect", [
    (["--square", "0"], "--square"),
    (["--size", "abc"], "--size"),
    (["--scene", "marble"], "--scene"),
    (["--black-level", "1.5"], "--black-level"),
    (["--square", "8", "--step", "9"], "step"),
    (["--average", "0"], "--average"),
])
def test_bad_options_exit_2_with_one_line(positions8: Path, tmp_path: Path, args: list[str], expect: str) -> None:
    r = run_cli("rig", "capture", "--positions", str(positions8), "--out", str(tmp_path / "S"), *args)
    assert r.returncode == 2, r.stdout
    assert expect in r.stderr and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "S").exists()


def test_missing_positions_file_and_missing_session(tmp_path: Path) -> None:
    r = run_cli("rig", "capture", "--positions", str(tmp_path / "nope.yaml"))
    assert r.returncode == 2 and "nope.yaml" in r.stderr
    r = run_cli("rig", "capture", "--resume", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "no such session" in r.stderr
    r = run_cli("rig", "replay", str(tmp_path / "nothing"))
    assert r.returncode == 2 and "no such session" in r.stderr


def test_arm_calibration_records_calibrated_directions_used_by_the_fit(positions8: Path, tmp_path: Path) -> None:
    import json

    import numpy as np

    from calib.kinematics import ArmModel
    from cbm.io.session import read_session

    arm = ArmModel(az0_deg=3.0, el0_deg=-2.0)
    (tmp_path / "arm.json").write_text(json.dumps({"schema": "cbm-rig.calib-arm/1", "model": arm.to_dict()}))
    out = tmp_path / "S"
    r = run_cli("rig", "capture", "--positions", str(positions8), "--out", str(out), "--size", "16",
                "--no-progress", "--arm-calibration", str(tmp_path / "arm.json"))
    assert r.returncode == 0, r.stderr
    s = read_session(out)
    nominal = np.array([p.light_dir for p in s.plan.positions])
    cmd = np.array([[p.azimuth, p.elevation] for p in s.plan.positions])
    assert np.allclose(s.light_dirs, arm.light_dirs(cmd), atol=1e-8)
    assert np.degrees(np.arccos(np.clip((s.light_dirs * nominal).sum(1), -1, 1))).min() > 1.0
    r = run_cli("rig", "capture", "--positions", str(positions8), "--out", str(tmp_path / "T"),
                "--arm-calibration", str(tmp_path / "nope.json"))
    assert r.returncode == 2 and "nope.json" in r.stderr and not (tmp_path / "T").exists()


def test_capture_on_a_rig_that_is_not_there_fails_cleanly_and_writes_nothing(positions8: Path,
                                                                             tmp_path: Path) -> None:
    rig = tmp_path / "rig.yaml"
    rig.write_text(f"arm: {{driver: grbl, port: {tmp_path / 'ttyNOPE'}}}\ncamera: {{driver: sim}}\n"
                   "projector: {driver: sim}\n")
    r = run_cli("rig", "capture", "--rig", str(rig), "--positions", str(positions8), "--out", str(tmp_path / "S"),
                "--no-progress")
    assert r.returncode == 2 and "ttyNOPE" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "S").exists()
