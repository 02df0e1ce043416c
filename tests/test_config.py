"""rig.yaml: models, defaults, errors naming file:line: field, and build_rig."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel, ConfigDict

from rig.config import (
    FramebufferProjectorConfig,
    GrblArmConfig,
    RigConfig,
    SimArmConfig,
    V4l2CameraConfig,
    build_rig,
    discard_frames,
    load_rig_config,
    retry_policy,
)
from rig.devices import Arm, Camera, Projector
from rig.drivers import recover_rig
from rig.drivers.framebuffer import FramebufferProjector
from rig.drivers.grbl import GrblArm
from rig.drivers.v4l2 import V4l2Camera
from rig.errors import ConfigError, DeviceError
from rig.sim.devices import SimArm, SimCamera, SimProjector
from rig.yamlconf import load_yaml_model, parse_yaml_model

ROOT = Path(__file__).resolve().parent.parent
MINIMAL = """\
arm:
  driver: grbl
  port: /dev/ttyUSB0
camera:
  driver: v4l2
projector:
  driver: framebuffer
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "rig.yaml"
    p.write_text(text)
    return p


def error_of(tmp_path: Path, text: str) -> str:
    with pytest.raises(ConfigError) as ei:
        load_rig_config(write(tmp_path, text))
    return str(ei.value).splitlines()[0]


def test_minimal_config_has_documented_defaults(tmp_path: Path) -> None:
    c = load_rig_config(write(tmp_path, MINIMAL))
    assert isinstance(c.arm, GrblArmConfig) and isinstance(c.camera, V4l2CameraConfig)
    a = c.arm
    assert (a.azimuth.axis, a.elevation.axis, a.azimuth.units_per_degree, a.baudrate) == ("X", "Y", 1.0, 115200)
    assert (a.elevation.min_deg, a.elevation.max_deg, a.home_on_connect, a.completion) == (0.0, 90.0, False, "both")
    assert (c.camera.device, c.camera.fourcc, c.camera.discard, c.camera.average) == ("/dev/video0", "YUYV", 2, 1)
    assert isinstance(c.projector, FramebufferProjectorConfig)
    assert c.projector.device == "/dev/fb0" and c.projector.settle_frames is None


def test_example_file_is_valid_and_round_trips_through_json() -> None:
    c = load_rig_config(ROOT / "rig.example.yaml")
    assert c.camera.driver == "v4l2" and c.camera.exposure_us == 33000
    assert RigConfig.model_validate(c.model_dump(mode="json")) == c


def test_unknown_key_names_file_line_and_field(tmp_path: Path) -> None:
    text = MINIMAL.replace("  port: /dev/ttyUSB0\n", "  port: /dev/ttyUSB0\n  baud: 9600\n")
    assert error_of(tmp_path, text) == \
        f"{tmp_path / 'rig.yaml'}:4: arm.baud: expected no such field (unknown key; check spelling)"


def test_bad_value_names_line_of_the_value(tmp_path: Path) -> None:
    text = MINIMAL + "  device: /dev/fb1\n  settle_frames: many\n"
    assert error_of(tmp_path, text) == (f"{tmp_path / 'rig.yaml'}:9: projector.settle_frames: expected a valid "
                                        "integer, unable to parse string as an integer, got 'many'")


def test_nested_field_error(tmp_path: Path) -> None:
    text = MINIMAL.replace("  port: /dev/ttyUSB0\n", "  port: /dev/ttyUSB0\n  elevation:\n    axis: W\n"
                           "    min_deg: 0\n    max_deg: 90\n")
    msg = error_of(tmp_path, text)
    assert msg.startswith(f"{tmp_path / 'rig.yaml'}:5: arm.elevation.axis: expected 'X', 'Y', 'Z', 'A', 'B' or 'C'")
    assert msg.endswith("got 'W'")


def test_unknown_driver_points_at_the_driver_line(tmp_path: Path) -> None:
    assert error_of(tmp_path, MINIMAL.replace("driver: v4l2", "driver: usb")) == \
        f"{tmp_path / 'rig.yaml'}:5: camera.driver: expected one of 'v4l2', 'sim', got 'usb'"


def test_missing_required_fields(tmp_path: Path) -> None:
    assert error_of(tmp_path, MINIMAL.replace("  port: /dev/ttyUSB0\n", "")) == \
        f"{tmp_path / 'rig.yaml'}:1: arm.port: expected a value, got nothing (required field)"
    assert error_of(tmp_path, "arm: {driver: sim}\ncamera: {driver: sim}\n") == \
        f"{tmp_path / 'rig.yaml'}:1: projector: expected a value, got nothing (required field)"
    assert error_of(tmp_path, "arm: {port: x}\ncamera: {driver: sim}\nprojector: {driver: sim}\n") == \
        f"{tmp_path / 'rig.yaml'}:1: arm.driver: expected a driver key, got none"


def test_cross_field_rules(tmp_path: Path) -> None:
    msg = error_of(tmp_path, MINIMAL.replace("  port: /dev/ttyUSB0\n",
                                             "  port: /dev/ttyUSB0\n  azimuth: {axis: Y, min_deg: 0, max_deg: 360}\n"))
    assert msg == f"{tmp_path / 'rig.yaml'}:1: arm: azimuth and elevation both on axis Y"
    msg = error_of(tmp_path, MINIMAL.replace("  driver: v4l2\n", "  driver: v4l2\n  width: 640\n"))
    assert msg == f"{tmp_path / 'rig.yaml'}:4: camera: set both width and height, or neither"


def test_yaml_syntax_error_and_duplicate_key(tmp_path: Path) -> None:
    assert error_of(tmp_path, "arm: [unclosed\n").startswith(f"{tmp_path / 'rig.yaml'}:2: invalid YAML")
    assert error_of(tmp_path, MINIMAL + "arm:\n  driver: sim\n") == \
        f"{tmp_path / 'rig.yaml'}:8: arm: duplicate key"


def test_missing_file_and_empty_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_rig_config(tmp_path / "nope.yaml")
    assert error_of(tmp_path, "") == f"{tmp_path / 'rig.yaml'}:1: arm: expected a value, got nothing (required field)"


def test_loader_is_generic_with_list_paths(tmp_path: Path) -> None:
    class Item(BaseModel):
        model_config = ConfigDict(extra="forbid")
        azimuth: float

    class Doc(BaseModel):
        model_config = ConfigDict(extra="forbid")
        positions: list[Item]

    text = "positions:\n  - azimuth: 1\n  - azimuth: 2\n  -\n    azimuth: east\n"
    with pytest.raises(ConfigError) as ei:
        parse_yaml_model(text, Doc, name="pos.yaml")
    assert str(ei.value) == ("pos.yaml:5: positions[2].azimuth: expected a valid number, unable to parse string "
                             "as a number, got 'east'")
    p = write(tmp_path, text.replace("east", "3"))
    assert [i.azimuth for i in load_yaml_model(p, Doc).positions] == [1.0, 2.0, 3.0]


def test_build_all_sim_rig() -> None:
    c = RigConfig.model_validate({"arm": {"driver": "sim"}, "camera": {"driver": "sim", "size": [16, 16]},
                                  "projector": {"driver": "sim"}})
    rig = build_rig(c)
    assert isinstance(rig.arm, SimArm) and isinstance(rig.projector, SimProjector)
    assert isinstance(rig.camera, SimCamera) and rig.camera.arm is rig.arm and rig.camera.projector is rig.projector
    assert rig.description == "rig: arm=sim camera=sim projector=sim"
    rig.connect()
    assert discard_frames(rig, c) == 2
    assert retry_policy(c).max_retries == 2


def test_build_real_rig_does_no_io() -> None:
    c = RigConfig.model_validate({"arm": {"driver": "grbl", "port": "/dev/does-not-exist"},
                                  "camera": {"driver": "v4l2", "device": "/dev/video99"},
                                  "projector": {"driver": "framebuffer", "device": "/dev/fb99"}})
    rig = build_rig(c)
    assert isinstance(rig.arm, GrblArm) and isinstance(rig.camera, V4l2Camera)
    assert isinstance(rig.projector, FramebufferProjector)
    for dev, proto in ((rig.arm, Arm), (rig.camera, Camera), (rig.projector, Projector)):
        assert isinstance(dev, proto)
    assert not rig.arm.transport.is_open
    with pytest.raises(DeviceError, match="cannot open /dev/does-not-exist"):
        rig.arm.connect()


def test_mixed_rig_real_arm_on_the_emulator_with_simulated_camera() -> None:
    c = RigConfig.model_validate({
        "arm": {"driver": "grbl", "port": "grblemu://?rate=600000", "feed_rate": 600000},
        "camera": {"driver": "sim", "size": [16, 16], "noise": False}, "projector": {"driver": "sim"}})
    rig = build_rig(c)
    rig.connect()
    try:
        rig.arm.move_to(30.0, 60.0)
        rig.projector.show(__import__("cbm.patterns", fromlist=["WHITE"]).WHITE)
        img = rig.camera.capture()
        assert img.shape == (16, 16, 3) and img.dtype.kind == "u" and img.max() > 0
        recover_rig(rig, DeviceError("arm: test"))
        assert rig.arm.position() == pytest.approx((30.0, 60.0), abs=1e-3)
    finally:
        rig.close()


def test_settle_frames_and_sim_arm_limits() -> None:
    c = RigConfig.model_validate({"arm": {"driver": "sim", "elevation": {"axis": "Y", "min_deg": 10,
                                                                          "max_deg": 80},
                                          "park": {"azimuth": 0, "elevation": 45}},
                                  "camera": {"driver": "sim", "discard": 1},
                                  "projector": {"driver": "sim", "settle_frames": 3}})
    assert isinstance(c.arm, SimArmConfig)
    rig = build_rig(c)
    assert discard_frames(rig, c) == 3
    with pytest.raises(DeviceError):
        rig.arm.move_to(0, 5)


@pytest.mark.parametrize(("text", "line"), [("arm:\n  driver: !foo sim\n", 2), ("=\n", 1),
                                            ("arm: !!python/object:os.system x\n", 1)])
def test_unknown_tags_are_config_errors(tmp_path: Path, text: str, line: int) -> None:
    assert error_of(tmp_path, text).startswith(f"{tmp_path / 'rig.yaml'}:{line}: invalid YAML: ")
