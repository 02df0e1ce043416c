"""Opt-in checks on a real GRBL arm (CBM_RIG_HARDWARE=1; CBM_RIG_ARM_PORT, default /dev/ttyUSB0).

The arm moves: small moves near the park position only, within the default soft limits."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from rig.config import GrblArmConfig
from rig.drivers.grbl import GrblArm, open_transport

pytestmark = [
    pytest.mark.hardware,
    pytest.mark.skipif(os.environ.get("CBM_RIG_HARDWARE") != "1", reason="opt-in: set CBM_RIG_HARDWARE=1"),
]


@pytest.fixture
def arm() -> Iterator[GrblArm]:
    port = os.environ.get("CBM_RIG_ARM_PORT", "/dev/ttyUSB0")
    cfg = GrblArmConfig(
        driver="grbl",
        port=port,
        feed_rate=float(os.environ.get("CBM_RIG_ARM_FEED", "500")),
        home_on_connect=os.environ.get("CBM_RIG_ARM_HOME") == "1",
    )
    a = GrblArm(open_transport(port, cfg.baudrate), cfg)
    a.connect()
    yield a
    a.close()


def test_identity_and_settings(arm: GrblArm) -> None:
    assert arm.banner is not None and arm.banner.startswith("Grbl ")
    assert any(s.startswith("[VER:") for s in arm.build_info)
    settings = arm.controller_settings()
    assert 110 in settings and 111 in settings


def test_small_moves_land_on_target(arm: GrblArm) -> None:
    az0, el0 = arm.position()
    for daz, del_ in ((1.0, 0.0), (0.0, -1.0), (0.0, 0.0)):
        arm.move_to(az0 + daz, min(90.0, el0 + del_))
        assert arm.position() == pytest.approx((az0 + daz, min(90.0, el0 + del_)), abs=arm.config.tolerance)
