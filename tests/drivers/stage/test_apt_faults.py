"""Faults users of Thorlabs APT stages report, met by the real driver over the simulator's pty.

Each fault is one the public issue trackers describe (see
:class:`drivers.stage.sim.AptControllerSim`): homing that ends without
``MOT_MOVE_HOMED`` (K10CR1), a channel that is disabled after power-up, and
velocity parameters at which a motion reports moving but never progresses. The
driver must say what happened and how to fix it, and nothing must be lost:
after the fix the same driver goes on. The world clock runs 20 times real time.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import types

import pytest

from drivers.stage import open_stage
from drivers.stage.base import StageFaultError
from drivers.stage.sim import Fault
from drivers.world import SimClock, StageAxis
from rigcore.config import StageConfig
from rigcore.errors import DeviceStateError


@pytest.fixture
def rig():
    axis = StageAxis(SimClock(20.0), initial_rad=math.radians(-20.0))
    cfg = StageConfig(driver="simulated", protocol="apt", model="K10CR1", timeout_s=0.5,
                      status_rate_hz=10.0)
    opened = open_stage(cfg, types.SimpleNamespace(stage=axis))
    yield types.SimpleNamespace(stage=opened.device, sim=opened.simulator, axis=axis,
                                q=opened.device.resolution_deg)
    opened.close()


@pytest.mark.timeout(60)
def test_homing_without_move_homed_ends_on_the_status_bits(rig, caplog) -> None:
    rig.sim.inject(Fault.NO_HOMED_MESSAGE)
    rig.stage.enable()
    with caplog.at_level(logging.INFO, logger="drivers.stage.apt"):
        rig.stage.home()
    st = rig.stage.status()
    assert st.homed and not st.homing and not st.moving
    assert st.position_deg == pytest.approx(0.0, abs=rig.q)
    assert rig.sim.homed_messages == 0  # the controller never said MOVE_HOMED
    assert "without a MOT_MOVE_HOMED message" in caplog.text
    rig.stage.move_to(3.0)  # and the stage goes on
    assert rig.stage.position().position_deg == pytest.approx(3.0, abs=rig.q)


@pytest.mark.timeout(60)
def test_a_channel_disabled_after_power_up_is_named_and_nothing_is_lost(rig) -> None:
    stage, sim = rig.stage, rig.sim
    stage.enable()
    stage.home()
    stage.move_to(5.0)
    sim.inject(Fault.POWER_CYCLE)  # power lost and back: channel disabled, reference and stream lost
    t0 = time.monotonic()
    with pytest.raises(DeviceStateError) as e:
        stage.move_to(10.0)
    msg = str(e.value)
    assert "ignored the move" in msg and "channel is disabled" in msg and "enable()" in msg
    assert "lost power" in msg and "home()" in msg
    assert time.monotonic() - t0 < 5.0  # said at once, not after a motion timeout
    st = stage.status()
    assert not st.enabled and not st.homed and not st.moving
    assert st.position_deg == pytest.approx(0.0, abs=rig.q)  # the counter restarted where it stood
    assert math.degrees(rig.axis.state()[0]) == pytest.approx(5.0, abs=rig.q)  # it did not move
    # the fix the message names, and the same driver goes on
    stage.enable()
    stage.home()
    stage.move_to(10.0)
    assert stage.position().position_deg == pytest.approx(10.0, abs=rig.q)
    update = threading.Event()
    unsub = stage.subscribe(lambda s: update.set() if s.source == "update" else None)
    # the status stream was restarted: an unrequested update comes (waited for, not slept
    # for: a loaded machine may hold the threads for longer than a simulated second)
    assert update.wait(timeout=20.0)
    unsub()


@pytest.mark.timeout(60)
def test_a_disabled_channel_at_power_up_refuses_moves_clearly(rig) -> None:
    with pytest.raises(DeviceStateError, match="enable"):
        rig.stage.home()
    rig.stage.enable()
    rig.stage.home()
    assert rig.stage.status().homed


@pytest.mark.timeout(60)
@pytest.mark.parametrize("motion", ["move", "home"])
def test_zero_velocity_parameters_stall_is_named_with_the_fix(rig, motion: str) -> None:
    stage, sim = rig.stage, rig.sim
    stage.enable()
    stage.home()
    sim.inject(Fault.ZERO_VELOCITY)  # the controller now holds max and home velocity 0
    stage.close()
    stage = rig.stage = type(stage)(sim.link_path, model="K10CR1", clock=rig.axis.clock,
                                    timeout_s=0.5, purge_dwell_s=0.0)
    try:
        assert stage.motion_params().velocity_deg_s == 0.0
        t0 = time.monotonic()
        with pytest.raises(StageFaultError) as e:
            if motion == "move":
                # the driver moves with the profile it read from the controller: velocity 0
                stage.move_to(5.0, timeout_s=600.0)
            else:
                stage.home(timeout_s=600.0)
        msg = str(e.value)
        what = "moving" if motion == "move" else "homing"
        assert f"reports {what} but the stage has stayed at" in msg and "stopped" in msg
        fix = "set_velocity(10)" if motion == "move" else "set_home_velocity(10)"
        assert fix in msg and "velocity is 0 deg/s" in msg
        assert time.monotonic() - t0 < 10.0  # named within the stall window, not the 600 s deadline
        st = stage.status()
        assert not st.moving and not st.homing  # the driver stopped the motion
        # the fix the message names, then the same motion works
        if motion == "move":
            stage.set_velocity(10.0)
            stage.move_to(5.0)
            assert stage.position().position_deg == pytest.approx(5.0, abs=rig.q)
        else:
            stage.set_home_velocity(10.0)
            stage.home()
            assert stage.status().homed
    finally:
        stage.close()
