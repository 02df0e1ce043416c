"""`rig check`: one row per device, failures reported per device, non-zero exit when any fails."""

from __future__ import annotations

from pathlib import Path

import pytest

from rig.check import CheckRow, check_rig, format_table
from rig.cli import main
from rig.config import RigConfig


def test_devices_that_do_not_exist_fail_one_by_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "rig.yaml"
    cfg.write_text(f"arm: {{driver: grbl, port: {tmp_path}/ttyNONE}}\n"
                   "camera: {driver: v4l2, device: /dev/video-none}\n"
                   f"projector: {{driver: framebuffer, device: {tmp_path}/fbnone, sysfs: {tmp_path}/sys}}\n")
    assert main(["check", "--rig", str(cfg)]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0].split() == ["device", "driver", "status", "identity", "/", "differences"]
    assert out[1].startswith("arm        grbl         FAIL    arm: cannot open ")
    assert "ttyNONE" in out[1]
    assert out[2].startswith("projector  framebuffer  FAIL    projector: cannot read ")
    assert out[3] == ("camera     v4l2         FAIL    camera: cannot open /dev/video-none through V4L2 "
                      "(missing device, busy, or no permission)")


def test_all_simulated_rig_is_ok(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "rig.yaml"
    cfg.write_text("arm: {driver: sim}\ncamera: {driver: sim, size: [16, 16]}\nprojector: {driver: sim}\n")
    assert main(["check", "--rig", str(cfg)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert [line.split()[:3] for line in out[1:]] == [["arm", "sim", "ok"], ["projector", "sim", "ok"],
                                                      ["camera", "sim", "ok"]]


def test_grbl_on_the_emulator_reports_identity_and_differences() -> None:
    c = RigConfig.model_validate({
        "arm": {"driver": "grbl", "port": "grblemu://?rate=500&soft_limits=1", "feed_rate": 3000,
                "home_on_connect": False},
        "camera": {"driver": "sim", "size": [16, 16]}, "projector": {"driver": "sim"}})
    arm = check_rig(c)[0]
    assert (arm.device, arm.driver, arm.status) == ("arm", "grbl", "differs")
    assert arm.identity == "Grbl 1.1h ['$' for help] [VER:1.1h.20190825:] on grblemu://?rate=500&soft_limits=1"
    assert arm.differences == ["feed_rate 3000 exceeds $110=500 (X max rate)",
                               "feed_rate 3000 exceeds $111=500 (Y max rate)"]


def test_bad_config_is_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "rig.yaml"
    cfg.write_text("arm: {driver: grbl}\ncamera: {driver: sim}\nprojector: {driver: sim}\n")
    assert main(["check", "--rig", str(cfg)]) == 2
    assert capsys.readouterr().err == f"rig: error: {cfg}:1: arm.port: expected a value, got nothing (required field)\n"


def test_format_table() -> None:
    rows = [CheckRow("camera", "v4l2", "differs", "V4L2 /dev/video0 YUYV", ["exposure: asked 33, got 20"]),
            CheckRow("arm", "sim", "ok", "simulated arm")]
    assert format_table(rows).splitlines() == [
        "device  driver  status   identity / differences",
        "camera  v4l2    differs  V4L2 /dev/video0 YUYV; exposure: asked 33, got 20",
        "arm     sim     ok       simulated arm",
    ]
