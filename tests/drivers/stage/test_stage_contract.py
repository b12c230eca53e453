"""One contract, every stage implementation: the real drivers against their pty simulators.

Each case runs the real driver (APT or Zaber) over a real pty against the
controller simulator, which drives a :class:`drivers.world.StageAxis` on an
accelerated :class:`drivers.world.SimClock`. Positions are compared with the
motion model at the host times the driver stamped; tolerances come from the
stage's count size and the request/reply bracket of each reading.
"""

from __future__ import annotations

import math
import threading
import time
import types

import numpy as np
import pytest

from drivers.stage import open_stage
from drivers.stage import zaber as Z
from drivers.stage.base import StageFaultError, TriggerStepWarning
from drivers.stage.sim import Fault
from drivers.world import SimClock, StageAxis
from rigcore.config import StageConfig
from rigcore.errors import (
    DeviceError,
    DeviceNotFound,
    DeviceStateError,
    DeviceTimeout,
    ProtocolError,
)
from rigcore.streams import STAGE_COLUMNS

TIME_SCALE = 20.0
TIMEOUT_S = 2.0  # real seconds per reply (a loaded CI machine stalls a process for seconds)

IMPLEMENTATIONS = [
    pytest.param(("apt", "K10CR1"), id="apt-K10CR1-stepper"),
    pytest.param(("apt", "PRM1-Z8"), id="apt-PRM1Z8-dcservo"),
    pytest.param(("zaber", "X-RSW60C"), id="zaber-X-RSW60C"),
]


class Rig:
    """A stage driver, its simulator and the axis behind it."""

    def __init__(self, protocol: str, model: str, *, initial_deg: float = -20.0, homed: bool = False,
                 allow_homing: bool = True, limits_deg: tuple[float, float] | None = None) -> None:
        lim = (math.radians(limits_deg[0]), math.radians(limits_deg[1])) if limits_deg else None
        self.axis = StageAxis(SimClock(TIME_SCALE), initial_rad=math.radians(initial_deg),
                              homed=homed, limits_rad=lim)
        cfg = StageConfig(driver="simulated", protocol=protocol, model=model, timeout_s=TIMEOUT_S,
                          allow_homing=allow_homing, status_rate_hz=10.0)
        opened = open_stage(cfg, types.SimpleNamespace(stage=self.axis))
        self.stage, self._close, self.sim = opened.device, opened.close, opened.simulator
        self.q_deg = self.stage.resolution_deg

    def model_deg(self, t: float) -> float:
        return math.degrees(self.axis.state(t)[0])

    def close(self) -> None:
        self._close()


@pytest.fixture(params=IMPLEMENTATIONS)
def rig(request):
    protocol, model = request.param
    r = Rig(protocol, model)
    yield r
    r.close()


def _home_ready(rig: Rig) -> None:
    rig.stage.enable()
    rig.stage.home()


class TestStageContract:
    """The behaviour the acquisition relies on, for every protocol."""

    def test_identify(self, rig: Rig) -> None:
        ident = rig.stage.identify()
        assert ident.protocol == rig.stage.protocol
        assert ident.vendor in ("Thorlabs", "Zaber")
        assert ident.model and ident.serial_number and ident.firmware
        assert ident.stage_model == rig.stage.stage_model
        assert isinstance(rig.stage.enable_may_move, bool)

    def test_enable_guards_motion(self, rig: Rig) -> None:
        rig.stage.disable()
        assert not rig.stage.status().enabled
        with pytest.raises(DeviceStateError, match="enable"):
            rig.stage.move_to(5.0)
        rig.stage.enable()
        assert rig.stage.status().enabled

    def test_home(self, rig: Rig) -> None:
        rig.stage.enable()
        assert not rig.stage.status().homed
        rig.stage.home()
        st = rig.stage.status()
        assert st.homed and not st.moving and not st.homing
        assert st.position_deg == pytest.approx(0.0, abs=rig.q_deg)
        # the home switch sits at mechanical angle 0 (mod one turn)
        mech = math.degrees(rig.axis.mechanical_angle_rad()) % 360.0
        assert min(mech, 360.0 - mech) < 1e-6

    def test_absolute_and_relative_moves(self, rig: Rig) -> None:
        _home_ready(rig)
        rig.stage.move_to(10.0)
        r = rig.stage.position()
        assert r.position_deg == pytest.approx(10.0, abs=rig.q_deg)
        assert rig.model_deg(r.host_time_s) == pytest.approx(10.0, abs=rig.q_deg)
        assert r.sent_time_s <= r.host_time_s
        rig.stage.move_by(-4.0)
        assert rig.stage.position().position_deg == pytest.approx(6.0, abs=2 * rig.q_deg)
        rig.stage.move_to(-30.0)  # continuous, not wrapped: negative angles are fine
        assert rig.stage.position().position_deg == pytest.approx(-30.0, abs=rig.q_deg)

    def test_continuous_move_matches_the_motion_model(self, rig: Rig) -> None:
        _home_ready(rig)
        speed, arc = 1.5, 3.0
        stream = rig.stage.status_stream()
        readings, brackets, samples, sample_model = [], [], [], []
        rig.stage.move_velocity(speed)
        clock = rig.axis.clock
        ramp_end = speed / math.degrees(rig.axis.acceleration)
        # a reading whose round trip the host's scheduler stretched (a loaded CI machine
        # can hold one for seconds) is still checked against its bracket, but the slope
        # is fitted on tight ones only: read on until there are enough of those
        tight_s, needed, give_up_s = 0.25, 6, 600.0

        def tight_cv() -> list:
            t0 = readings[0].sent_time_s + ramp_end
            return [r for r in readings if r.sent_time_s > t0 and r.host_time_s - r.sent_time_s <= tight_s]

        # the motion model is evaluated while its plan is the velocity move (a later
        # stop re-plans it and forgets the past)
        while True:
            r = rig.stage.position()
            readings.append(r)
            brackets.append((rig.model_deg(r.sent_time_s), rig.model_deg(r.host_time_s)))
            new = stream.drain()
            samples += new
            sample_model += [rig.model_deg(s.host_time_s) for s in new]
            if r.position_deg >= arc and len(tight_cv()) >= needed:
                break
            assert r.host_time_s - readings[0].sent_time_s < give_up_s, "too few prompt position replies"
            clock.sleep(0.1)
        rig.stage.stop()
        stream.close()
        q = rig.q_deg
        # each reading was sampled by the controller between its request and its reply
        for r, (lo, hi) in zip(readings, brackets, strict=True):
            assert lo - q - 1e-9 <= r.position_deg <= hi + q + 1e-9
        # at constant speed the readings advance at 1.5 deg/s, to within their time brackets
        cv = tight_cv()
        assert len(cv) >= needed
        t = np.array([(r.sent_time_s + r.host_time_s) / 2 for r in cv])
        p = np.array([r.position_deg for r in cv])
        slope = np.polyfit(t, p, 1)[0]
        bracket = max(r.host_time_s - r.sent_time_s for r in cv)
        assert slope == pytest.approx(speed, abs=speed * 2 * bracket / (t[-1] - t[0]) + 2 * q / (t[-1] - t[0]))
        # the controller's status stream: stamped on arrival, so never ahead of the model
        moving = [(s, m) for s, m in zip(samples, sample_model, strict=True) if s.moving]
        assert len(moving) >= 5
        for s, m in moving:
            assert s.position_deg <= m + q + 1e-9
        assert all(b.host_time_s >= a.host_time_s for a, b in zip(samples, samples[1:], strict=False))
        st = rig.stage.status()
        assert not st.moving

    def test_profiled_and_immediate_stop(self, rig: Rig) -> None:
        _home_ready(rig)
        acc = math.degrees(rig.axis.acceleration)
        rig.stage.move_velocity(6.0)
        rig.axis.clock.sleep(1.5)
        t0 = rig.stage.position()
        rig.stage.stop()  # profiled: decelerates over v^2 / 2a
        end = rig.stage.position().position_deg
        assert end - t0.position_deg >= 0.8 * 6.0**2 / (2 * acc) - rig.q_deg
        rig.stage.move_velocity(-6.0)
        rig.axis.clock.sleep(1.5)
        rig.stage.stop(immediate=True)
        r = rig.stage.position()
        rig.axis.clock.sleep(0.5)
        assert rig.stage.position().position_deg == pytest.approx(r.position_deg, abs=rig.q_deg)
        assert not rig.stage.status().moving

    def test_velocity_and_acceleration(self, rig: Rig) -> None:
        rig.stage.set_velocity(4.0)
        rig.stage.set_acceleration(8.0)
        p = rig.stage.motion_params()
        # quantised to the controller's units: half a unit at most
        if rig.stage.protocol == "apt":
            dv, da = 1 / rig.stage.spec.velocity_scale, 1 / rig.stage.spec.acceleration_scale
        else:
            cpd = rig.stage.counts_per_deg
            dv, da = 1 / (Z.SPEED_UNITS * cpd), 1 / (Z.ACCEL_UNITS * cpd)
        assert p.velocity_deg_s == pytest.approx(4.0, abs=dv / 2 + 1e-12)
        assert p.acceleration_deg_s2 == pytest.approx(8.0, abs=da / 2 + 1e-12)
        # the simulated controller applies them to the mechanics
        assert math.degrees(rig.axis.max_velocity) == pytest.approx(p.velocity_deg_s, rel=1e-9)
        assert math.degrees(rig.axis.acceleration) == pytest.approx(p.acceleration_deg_s2, rel=1e-9)

    def test_status_samples_are_rows_of_the_stage_stream(self, rig: Rig) -> None:
        assert rig.stage.clock is rig.axis.clock  # the world's clock, given by open_stage
        _home_ready(rig)
        rig.stage.move_to(2.0)
        st = rig.stage.status()
        row = st.stream_row()
        assert tuple(row) == STAGE_COLUMNS
        assert (row["host_time_s"], row["position_deg"]) == (st.host_time_s, st.position_deg)
        assert row["moving"] is False and row["homed"] is True
        v = row["velocity_deg_s"]
        assert math.isnan(v) if st.velocity_deg_s is None else v == st.velocity_deg_s

    def test_bad_arguments_raise_value_error(self, rig: Rig) -> None:
        rig.stage.enable()
        for call in (lambda: rig.stage.move_to(float("nan")), lambda: rig.stage.move_by(float("inf")),
                     lambda: rig.stage.move_velocity(1e6), lambda: rig.stage.set_velocity(-1.0),
                     lambda: rig.stage.set_acceleration(0.0), lambda: rig.stage.move_to("ten")):
            with pytest.raises(ValueError):
                call()
        assert not rig.stage.status().moving

    def test_trigger_step_check(self, rig: Rig) -> None:
        step = rig.stage.check_trigger_step(10 * rig.q_deg)
        assert step.exact and step.counts == 10
        with pytest.warns(TriggerStepWarning):
            rig.stage.check_trigger_step(10.5 * rig.q_deg)

    @pytest.mark.parametrize("fault", ["no_reply", "corrupt", "unexpected", "stall", "disconnect"])
    def test_fault_gives_typed_error_then_recovers(self, rig: Rig, fault: str) -> None:
        stage, sim = rig.stage, rig.sim
        _home_ready(rig)
        expected = {"no_reply": DeviceTimeout, "corrupt": ProtocolError, "unexpected": ProtocolError,
                    "stall": StageFaultError, "disconnect": DeviceError}[fault]
        t0 = time.monotonic()
        if fault == "stall":
            stage.move_velocity(5.0)
            rig.axis.clock.sleep(0.5)
            sim.inject(Fault.STALL)
            with pytest.raises(StageFaultError):
                stage.wait_until_stopped(timeout_s=30.0)
            with pytest.raises(StageFaultError):  # the fault is latched: moves are refused
                stage.move_to(1.0)
        else:
            sim.inject(fault, count=1 if fault in ("corrupt", "unexpected") else None)
            with pytest.raises(expected):
                for _ in range(3):
                    stage.status()
            if fault == "disconnect":
                with pytest.raises(DeviceNotFound):  # unplugged: the port cannot be reopened
                    for _ in range(4):
                        try:
                            stage.status()
                        except DeviceNotFound:
                            raise
                        except DeviceError:
                            pass  # the loss itself, reported once more by another thread
        # bounded: the worst case is a reply timeout with one retry (4 s), never the 30 s
        # motion wait; the bound leaves room for a loaded machine's stalls (3.7 s seen in CI)
        assert time.monotonic() - t0 < 15.0
        sim.clear_faults()
        if fault == "stall":
            stage.clear_fault()
        deadline = time.monotonic() + 3.0
        while True:  # a fault seen by the receive thread may surface once more
            try:
                st = stage.status()
                break
            except DeviceError:
                if time.monotonic() > deadline:
                    raise
        assert st.fault is None
        stage.move_to(2.0)
        assert stage.position().position_deg == pytest.approx(2.0, abs=rig.q_deg)


@pytest.mark.parametrize("then", ["raise_pending", "stop"])
def test_a_pulled_cable_wakes_a_status_stream_reader_with_the_drivers_words(
        rig: Rig, then: str) -> None:
    # the sweep reads only the status stream while turning: a lost port must end its wait
    # (a get with no timeout returns None once the samples sent before the cut are read)
    # and raise_pending must then name the lost connection; so must the stop that the
    # acquisition sends next, although reopening the port fails first
    _home_ready(rig)
    stream = rig.stage.status_stream()
    samples: list[object] = []

    def read_until_woken() -> None:
        while (s := stream.get(timeout_s=None)) is not None:
            samples.append(s)

    reader = threading.Thread(target=read_until_woken, daemon=True)
    rig.stage.move_velocity(5.0)
    reader.start()
    while not samples:
        time.sleep(0.01)
    rig.sim.inject("disconnect")
    reader.join(timeout=60.0)  # a bound for a broken driver only: it would wait for ever
    assert not reader.is_alive(), "the stream reader was not woken by the lost connection"
    with pytest.raises(DeviceError, match="connection was lost"):
        if then == "stop":
            rig.stage.stop(immediate=True)
        else:
            rig.stage.raise_pending()
    stream.close()
    rig.sim.clear_faults()


def test_homing_can_be_forbidden() -> None:
    r = Rig("apt", "K10CR1", allow_homing=False)
    try:
        r.stage.enable()
        with pytest.raises(DeviceStateError, match="allow_homing"):
            r.stage.home()
    finally:
        r.close()


@pytest.mark.parametrize("protocol,model", [("apt", "K10CR1"), ("zaber", "X-RSW60C")])
def test_limit_switch_is_reported(protocol: str, model: str) -> None:
    r = Rig(protocol, model, initial_deg=0.0, homed=True, limits_deg=(-5.0, 5.0))
    try:
        r.stage.enable()
        with pytest.raises(StageFaultError, match="not at the target|fault"):
            r.stage.move_to(20.0)
        st = r.stage.status()
        assert st.limit is not None
        assert st.position_deg == pytest.approx(5.0, abs=r.q_deg)
    finally:
        r.close()


def test_status_updates_keep_flowing_while_moving() -> None:
    """The APT DC servo stream stays alive through the host's keepalives."""
    r = Rig("apt", "PRM1-Z8", homed=True, initial_deg=0.0)
    try:
        r.stage.enable()
        got = []
        done = threading.Event()
        unsub = r.stage.subscribe(lambda s: (got.append(s), len(got) > 40 and done.set()))
        r.stage.move_velocity(2.0)
        assert done.wait(10.0)
        unsub()
        r.stage.stop()
        updates = [s for s in got if s.source == "update"]
        assert len(updates) >= 20
        assert r.sim.keepalive_timeout_s > 0 and r.sim.updates
    finally:
        r.close()
