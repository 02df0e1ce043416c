"""Arm conformance, written once and run over every implementation: the simulated arm, the GRBL driver
talking to the emulator through a pty (real termios path), and through the `grblemu://` URL scheme.
Fault tests run the real driver against the emulator's injected faults on both links."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager

import pytest

from rig.config import ArmTimeouts, GrblArmConfig, RecoveryConfig
from rig.devices import Arm
from rig.drivers import protocol_grblemu
from rig.drivers.grbl import GrblAlarm, GrblArm, GrblError, LinkError, open_transport
from rig.drivers.grbl_emulator import GrblEmulator, parse_faults
from rig.drivers.pty_link import PtyLink
from rig.errors import DeviceError, DeviceTimeout, LimitError, ProtocolError
from rig.sim.devices import SimArm

RATE = 600000.0  # units/min: a 90-degree move takes 9 ms, so tests stay fast on real time
_names = itertools.count()


def grbl_config(port: str, **kw: object) -> GrblArmConfig:
    base: dict[str, object] = {
        "driver": "grbl",
        "port": port,
        "feed_rate": RATE,
        "timeouts": ArmTimeouts(banner_s=0.15, reply_s=0.5, move_s=0.5, home_s=1.0),
    }
    base.update(kw)
    return GrblArmConfig.model_validate(base)


@contextmanager
def pty_arm(faults: str = "", homing: bool = False, **kw: object) -> Iterator[tuple[GrblArm, GrblEmulator]]:
    emu = GrblEmulator(max_rate=RATE, homing=homing, faults=parse_faults(faults))
    with PtyLink(emu) as link:
        arm = GrblArm(open_transport(link.path), grbl_config(link.path, **kw))
        try:
            yield arm, emu
        finally:
            arm.close()


@contextmanager
def url_arm(faults: str = "", homing: bool = False, **kw: object) -> Iterator[tuple[GrblArm, GrblEmulator]]:
    name = f"test{next(_names)}"
    url = f"grblemu://{name}?rate={RATE:g}&homing={int(homing)}&faults={faults}"
    _, emu, _ = protocol_grblemu.make_emulator(url)  # registers it under `name` for the port to find
    arm = GrblArm(open_transport(url), grbl_config(url, **kw))
    try:
        yield arm, emu
    finally:
        arm.close()
        protocol_grblemu.forget(name)


LINKS: dict[str, Callable[..., AbstractContextManager[tuple[GrblArm, GrblEmulator]]]] = {"pty": pty_arm, "url": url_arm}


@contextmanager
def sim_arm() -> Iterator[tuple[Arm, None]]:
    arm = SimArm()
    yield arm, None
    arm.close()


@pytest.fixture(params=["sim", "pty", "url"])
def arm(request: pytest.FixtureRequest) -> Iterator[Arm]:
    factory = sim_arm if request.param == "sim" else LINKS[request.param]
    with factory() as (a, _):
        a.connect()
        yield a


# ------------------------------------------------------------------------------------- conformance
def test_is_an_arm(arm: Arm) -> None:
    assert isinstance(arm, Arm)
    assert arm.info().kind == "arm"


def test_moves_land_exactly_on_the_commanded_angles(arm: Arm) -> None:
    for az, el in [(0.0, 30.0), (90.0, 45.0), (217.5, 12.25), (-45.0, 80.0), (359.0, 0.0), (33.333, 66.667)]:
        arm.move_to(az, el)
        assert arm.position() == (az, el)


@pytest.mark.parametrize(("az", "el"), [(0.0, -1.0), (0.0, 91.0), (float("nan"), 10.0)])
def test_out_of_range_is_refused_and_the_arm_stays(arm: Arm, az: float, el: float) -> None:
    arm.move_to(10.0, 20.0)
    with pytest.raises(LimitError):
        arm.move_to(az, el)
    assert arm.position() == (10.0, 20.0)


def test_park(arm: Arm) -> None:
    arm.move_to(10.0, 20.0)
    arm.park()
    assert arm.position() == (0.0, 90.0)


def test_close_twice(arm: Arm) -> None:
    arm.close()
    arm.close()


# ---------------------------------------------------------------------------------- faults, real driver
@pytest.fixture(params=["pty", "url"])
def link(request: pytest.FixtureRequest) -> Callable[..., AbstractContextManager[tuple[GrblArm, GrblEmulator]]]:
    return LINKS[request.param]


def test_lost_reply_times_out_then_recovers_in_place(link: Callable[..., AbstractContextManager]) -> None:
    with link("lost_reply@move2") as (arm, emu):
        arm.connect()
        arm.move_to(10.0, 20.0)
        with pytest.raises(DeviceTimeout) as ei:
            arm.move_to(30.0, 40.0)
        assert ei.value.command == "G90 G1 X30.000 Y40.000 F600000"
        arm.recover()  # hold, reset, unlock, position verified
        arm.move_to(30.0, 40.0)
        assert arm.position() == (30.0, 40.0)


def test_garbage_is_a_protocol_error_then_recovers(link: Callable[..., AbstractContextManager]) -> None:
    with link("garbage@move1") as (arm, _):
        arm.connect()
        with pytest.raises(ProtocolError, match="unexpected reply"):
            arm.move_to(10.0, 20.0)
        arm.recover()
        arm.move_to(10.0, 20.0)
        assert arm.position() == (10.0, 20.0)


def test_error_reply_is_typed(link: Callable[..., AbstractContextManager]) -> None:
    with link("error:33@move1") as (arm, _):
        arm.connect()
        with pytest.raises(GrblError) as ei:
            arm.move_to(10.0, 20.0)
        assert ei.value.code == 33
        arm.move_to(10.0, 20.0)
        assert arm.position() == (10.0, 20.0)


def test_stall_times_out_then_recovers_with_position_kept(link: Callable[..., AbstractContextManager]) -> None:
    with link("stall@move2") as (arm, emu):
        arm.connect()
        arm.move_to(10.0, 20.0)
        with pytest.raises(DeviceTimeout):
            arm.move_to(30.0, 40.0)
        arm.recover()
        assert arm.position() == pytest.approx((20.0, 30.0), abs=1e-3)  # stopped halfway, position kept
        arm.move_to(30.0, 40.0)
        assert arm.position() == (30.0, 40.0)


def test_alarm_mid_move_needs_rehome(link: Callable[..., AbstractContextManager]) -> None:
    with link("alarm:1@move1", homing=True, home_on_connect=True) as (arm, _):
        arm.connect()
        with pytest.raises(GrblAlarm) as ei:
            arm.move_to(80.0, 80.0)
        assert ei.value.code == 1
        with pytest.raises(DeviceError, match="lost"):
            arm.recover()
    with link("alarm:1@move1", homing=True, home_on_connect=True, recovery=RecoveryConfig(rehome=True)) as (arm, _):
        arm.connect()
        with pytest.raises(GrblAlarm):
            arm.move_to(80.0, 80.0)
        arm.recover()
        assert arm.position() == (0.0, 0.0)
        arm.move_to(80.0, 80.0)
        assert arm.position() == (80.0, 80.0)


def test_disconnect_reconnects_and_rehomes(link: Callable[..., AbstractContextManager]) -> None:
    with link("disconnect@move2", homing=True, home_on_connect=True, recovery=RecoveryConfig(rehome=True)) as (
        arm,
        emu,
    ):
        arm.connect()
        arm.move_to(10.0, 20.0)
        with pytest.raises((LinkError, DeviceTimeout)):
            arm.move_to(30.0, 40.0)
        arm.recover()
        arm.move_to(30.0, 40.0)
        assert arm.position() == (30.0, 40.0)
        assert emu.power_cycles == 2


def test_disconnect_without_rehome_stops_cleanly(link: Callable[..., AbstractContextManager]) -> None:
    with link("disconnect@move1") as (arm, _):
        arm.connect()
        with pytest.raises((LinkError, DeviceTimeout)):
            arm.move_to(30.0, 40.0)
        with pytest.raises(DeviceError, match="unknown after reconnecting"):
            arm.recover()
        with pytest.raises(DeviceError, match="not known after a fault; home it"):
            arm.move_to(30.0, 40.0)  # refused without moving: the zero may be wrong
