"""The simulators' own behaviour: exact positions on a frozen clock, triggers, keepalive, framing faults."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import types
from collections.abc import Iterator

import pytest
import serial

from drivers.stage import apt as A
from drivers.stage import open_stage
from drivers.stage._link import SerialLink
from drivers.stage.apt import AptStage
from drivers.stage.base import TriggerStepWarning
from drivers.stage.sim import Fault, running, standalone_axis
from drivers.stage.zaber import ZaberStage
from drivers.world import ManualClock, StageAxis
from rigcore.clock import MONOTONIC
from rigcore.config import StageConfig
from rigcore.errors import ConfigError, DeviceNotFound, ProtocolError


def _manual_axis(**kw) -> StageAxis:
    return StageAxis(ManualClock(), homed=True, **kw)


@pytest.mark.parametrize("protocol,model", [("apt", "K10CR1"), ("apt", "DDR100"), ("zaber", "X-RSW60C")])
def test_positions_are_the_model_quantised_on_a_frozen_clock(protocol: str, model: str) -> None:
    """With the world clock stopped, every reading is exactly the model's position in whole counts."""
    axis = _manual_axis()
    clock = axis.clock
    with running(protocol, axis, model, status_rate_hz=10.0) as sim:
        if protocol == "apt":
            stage = AptStage(sim.link_path, model=model, clock=clock, timeout_s=1.0, purge_dwell_s=0)
        else:
            stage = ZaberStage(sim.link_path, model=model, clock=clock, timeout_s=1.0)
        try:
            stage.enable()
            stage.move_velocity(1.5)
            cpd = stage.counts_per_deg
            for _ in range(25):
                clock.advance(0.137)
                r = stage.position()
                assert r.host_time_s == clock.now() == r.sent_time_s
                want = round(math.degrees(axis.state()[0]) * cpd) / cpd
                assert r.position_deg == want  # exact: same count, same float
            # 25 x 0.137 s at 1.5 deg/s after the ramp, at the controller's quantised v and a
            v, a = math.degrees(axis.state()[1]), math.degrees(axis.acceleration)
            assert v == pytest.approx(1.5, rel=1e-4)
            assert r.position_deg == pytest.approx(v * (25 * 0.137 - v / a / 2), abs=1 / cpd)
            stage.stop(immediate=True, wait=False)
            clock.advance(0.01)
            assert not stage.status().moving
        finally:
            stage.close()


@pytest.fixture
def zaber_on_sim() -> Iterator[tuple[object, ZaberStage]]:
    """(simulator, driver): the Zaber driver on its simulator, the axis homed, real time."""
    axis = standalone_axis(20.0, homed=True)
    with running("zaber", axis, "X-RSW60C") as sim:
        stage = ZaberStage(sim.link_path, clock=axis.clock, timeout_s=0.5)
        try:
            yield sim, stage
        finally:
            stage.close()


def test_zaber_distance_trigger_toggles_every_step(zaber_on_sim) -> None:
    sim, stage = zaber_on_sim
    step = stage.arm_distance_trigger(0.84, output=1)
    assert step.exact and step.counts == 3584
    stage.enable()
    stage.move_to(5.0)  # 5 / 0.84 = 5.95: five toggles
    time.sleep(0.05)
    toggles = [pos for n, _, pos in sim.trigger_log if n == 1]
    assert len(toggles) == 5
    # the output toggles at the exact microstep of each step
    assert toggles == [k * 3584 for k in range(1, 6)]
    stage.disarm_distance_trigger(1)
    stage.move_to(0.0)
    assert len([1 for n, _, _ in sim.trigger_log if n == 1]) == 5
    with pytest.warns(TriggerStepWarning):
        stage.arm_distance_trigger(0.84 + 0.5 / 4266.67)


def test_zaber_rejections_are_typed(zaber_on_sim) -> None:
    _, stage = zaber_on_sim
    with pytest.raises(ProtocolError, match="BADCOMMAND"):
        stage._command("frobnicate")
    r = stage._command("move abs x", accept_reject=True)
    assert r.rejected and r.data == "BADDATA"
    assert stage.status().fault is None


def test_apt_dc_stream_pauses_without_keepalive_and_resumes() -> None:
    axis = standalone_axis(10.0, homed=True)
    # 200 updates per real second (20 Hz at 10x); the keepalive is in real seconds
    with running("apt", axis, "PRM1-Z8", status_rate_hz=20.0, keepalive_timeout_s=1.0) as sim:
        port = serial.serial_for_url(sim.device_path, timeout=0.05)
        dec = A.AptDecoder()
        try:
            port.write(A.hw_start_updatemsgs())

            def updates_for(seconds: float, enough: int | None = None) -> int:
                """Updates read over ``seconds`` (or until there are ``enough``)."""
                end, n = time.monotonic() + seconds, 0
                while time.monotonic() < end and (enough is None or n < enough):
                    n += sum(m.msg_id == A.MsgId.MOT_GET_DCSTATUSUPDATE for m in dec.feed(port.read(256)))
                return n

            # "within the keepalive", not "within 0.2 s": a loaded machine stalls for longer
            assert updates_for(1.0, enough=6) >= 6
            time.sleep(1.2)  # no MOT_ACK_DCSTATUSUPDATE: the controller gives up
            port.reset_input_buffer()
            dec.reset()
            assert updates_for(0.3) == 0
            port.write(A.mot_ack_dcstatusupdate())
            assert updates_for(1.0, enough=6) >= 6
        finally:
            port.close()


def test_truncated_frame_then_silence_is_a_protocol_error() -> None:
    """APT has no checksum: a frame cut short is caught when the rest never comes."""
    axis = standalone_axis(10.0, homed=True)
    with running("apt", axis, "K10CR1") as sim:
        # a reply timeout far longer than the link's 0.5 s truncation timer, so that the two
        # are told apart by more than a loaded machine's scheduling stall (3.7 s seen in CI)
        stage = AptStage(sim.link_path, clock=axis.clock, timeout_s=10.0, purge_dwell_s=0,
                         status_updates=False, query_retries=0)
        try:
            sim.inject(Fault.TRUNCATE)  # half a frame, then silence
            t0 = time.monotonic()
            with pytest.raises(ProtocolError, match="truncated"):
                stage.status()
            assert time.monotonic() - t0 < 5.0  # the truncation timer, not the reply timeout
            sim.clear_faults()
            assert not stage.status().moving
        finally:
            stage.close()


def test_link_reports_a_truncated_frame() -> None:
    class Port:
        in_waiting = 0
        chunks = [A.status_block(A.MsgId.MOT_GET_STATUSUPDATE, 1, 0)[:9]]

        def read(self, n: int) -> bytes:
            if self.chunks:
                return self.chunks.pop()
            time.sleep(0.01)
            return b""

        def write(self, data: bytes) -> None:
            pass

        def reset_input_buffer(self) -> None:
            pass

        def close(self) -> None:
            pass

    errors: list[Exception] = []
    got = threading.Event()
    link = SerialLink(Port, A.AptDecoder, lambda m, t, c: None,
                      lambda e: (errors.append(e), got.set()), clock=MONOTONIC, name="test",
                      truncated_after_s=0.1)
    link.open()
    try:
        assert got.wait(2.0)
        assert isinstance(errors[0], ProtocolError) and "truncated" in str(errors[0])
    finally:
        link.close()


def test_open_stage_configuration_errors() -> None:
    with pytest.raises(ConfigError, match="stage.port"):
        open_stage(StageConfig(driver="apt", port=None))
    with pytest.raises(ConfigError, match="unknown Zaber stage"):
        open_stage(StageConfig(driver="simulated", protocol="zaber", model="K10CR1"))
    with pytest.raises(DeviceNotFound, match="no such port|cannot open"):
        open_stage(StageConfig(driver="apt", port="/dev/labrig-no-such-port"))


def test_open_stage_checks_the_controller_model() -> None:
    """A PRM1-Z8 table on a K10CR1 controller would scale everything wrong: refuse."""
    axis = standalone_axis(10.0, homed=True)
    with running("apt", axis, "K10CR1") as sim:
        with pytest.raises(ConfigError, match="does not drive a PRM1-Z8"):
            AptStage(sim.link_path, model="PRM1-Z8", clock=axis.clock, purge_dwell_s=0)


def test_open_stage_simulated_on_a_world_warns_about_the_step() -> None:
    from drivers.world import SimClock

    world = types.SimpleNamespace(stage=StageAxis(SimClock(20.0), homed=True))
    cfg = StageConfig(driver="simulated", protocol="apt", model="PRM1-Z8", timeout_s=0.5)
    with pytest.warns(TriggerStepWarning, match="PRM1-Z8"):
        opened = open_stage(cfg, world, trigger_step_deg=0.84)
    stage = opened.device
    try:
        assert stage.clock is world.stage.clock
        assert stage.identify().model == "KDC101"
    finally:
        opened.close()
    assert opened.simulator.device_path and not os.path.exists(opened.simulator.link_path)


def test_cli_sim_stage_serves_until_interrupted() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "labrig", "sim", "stage", "--protocol", "zaber",
                             "--time-scale", "20", "--homed"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/"), path
        stage = ZaberStage(path, timeout_s=1.0, status_rate_hz=5.0)
        try:
            assert stage.identify().vendor == "Zaber"
            stage.enable()
            stage.move_to(1.0, timeout_s=30.0)
            assert stage.position().position_deg == pytest.approx(1.0, abs=stage.resolution_deg)
        finally:
            stage.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0
        assert "stopped:" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_zaber_reply_at_the_end_of_homing_is_consistent() -> None:
    """A reply's IDLE/BUSY and its warning flags describe one instant.

    The world clock moves on between the simulator's service pass and its reply
    (the pty thread is preempted); here it is made to jump past the end of homing
    at exactly that point. The reply must then say IDLE with the reference found,
    never "IDLE, WR" (homing over but not homed), which made a homed stage fail
    ``home()`` with "not homed" once in a few runs.
    """
    from drivers.stage import zaber as Z
    from drivers.stage.sim import ZaberControllerSim

    axis = StageAxis(ManualClock(), homed=False, initial_rad=math.radians(-20.0))
    sim = ZaberControllerSim(axis)  # not started: commands are fed by hand, replies read from the pty
    try:
        dec = Z.LineDecoder()

        def replies() -> list:
            # until a reply line is complete: a pty read may return part of what was written
            got: list = []
            deadline = time.monotonic() + 5.0
            while not any(m.kind == "reply" for m in got) and time.monotonic() < deadline:
                got += dec.feed(os.read(sim._slave, 65536))
            return got

        sim._feed(Z.format_command(1, 1, "home", 1))
        assert replies()[-1].busy
        service = sim._periodic

        def preempted(now: float) -> None:
            service(now)
            axis.clock.advance(1000.0)  # homing from -20 deg ends well within this

        sim._periodic = preempted
        sim._feed(Z.format_command(1, 1, "get pos", 2))
        r = [m for m in replies() if m.kind == "reply"][-1]
        assert (r.status, r.warning) == ("IDLE", "--")
        assert r.int_data() == 0
    finally:
        sim.stop()


@pytest.mark.parametrize(("command", "reply"), [
    # the firmware's rejection of a command it does not know, to the device and to the axis
    (b"/1 0 05 frobnicate\n", b"@01 0 05 RJ IDLE -- BADCOMMAND"),
    (b"/1 1 06 get nosuchsetting\n", b"@01 1 06 RJ IDLE -- BADCOMMAND"),
    (b"/1 0 07 move abs 10\n", b"@01 0 07 RJ IDLE -- BADAXIS"),
])
def test_zaber_simulator_rejects_what_it_does_not_implement(command: bytes, reply: bytes) -> None:
    axis = standalone_axis(20.0, homed=True)
    with running("zaber", axis, "X-RSW60C") as sim:
        port = serial.Serial(sim.device_path, 115200, timeout=0.05)
        try:
            # a corrupted line first: ignored alone, the command after it is served
            port.write(b"/1 1 04 get pos:00\n" + command)
            deadline = time.monotonic() + 5.0
            buf = b""
            while b"\n" not in buf and time.monotonic() < deadline:
                buf += port.read(256)
            assert buf.strip() == reply
            assert sim.host_errors == 1
        finally:
            port.close()


def test_serve_starts_with_the_faults_asked_for() -> None:
    from drivers.stage.sim import serve

    seen = {}

    def ready(sim) -> None:
        seen["velparams"], seen["home"] = sim.velparams, sim.home_params
        seen["no_homed"] = sim._fault_active(Fault.NO_HOMED_MESSAGE)

    serve("apt", "K10CR1", faults=("zero_velocity", "no_homed_message"), on_ready=ready,
          duration_s=0.05)
    assert seen["velparams"][2] == 0 and seen["home"][2] == 0 and seen["no_homed"]


def test_cli_sim_stage_refuses_an_apt_fault_for_zaber() -> None:
    from click.testing import CliRunner

    from labrig.cli import cli

    r = CliRunner().invoke(cli, ["sim", "stage", "--protocol", "zaber", "--fault", "zero_velocity"])
    assert r.exit_code == 2 and "fault of the APT simulator" in r.output


def test_apt_status_at_the_end_of_homing_is_consistent() -> None:
    """An APT status word describes one instant: a homing that ended is retired first.

    As for Zaber above: the clock jumps past the end of homing between the service
    pass and the reply. After a power cycle (reference lost) the word must then say
    homed, never "at rest, not homed" (which failed ``home()`` once in a few runs).
    """
    from drivers.stage.sim import AptControllerSim

    axis = StageAxis(ManualClock(), homed=True, initial_rad=math.radians(5.0))
    sim = AptControllerSim(axis, "K10CR1")  # not started: messages fed by hand
    try:
        sim.inject(Fault.POWER_CYCLE)
        sim._feed(A.mod_set_chanenablestate(True) + A.mot_move_home())
        service = sim._periodic

        def preempted(now: float) -> None:
            service(now)
            axis.clock.advance(1000.0)  # homing from 5 deg ends well within this

        sim._periodic = preempted
        sim._feed(A.mot_req_statusupdate())
        dec, got = A.AptDecoder(), []
        deadline = time.monotonic() + 5.0
        while len(got) < 2 and time.monotonic() < deadline:  # a pty read may return part of it
            got += dec.feed(os.read(sim._slave, 65536))
        assert [m.name for m in got] == ["MOT_MOVE_HOMED", "MOT_GET_STATUSUPDATE"]
        bits = got[-1]["status_bits"]
        assert bits & A.SB_HOMED and not bits & (A.SB_MOVING | A.SB_HOMING)
        assert got[-1]["position"] == 0
    finally:
        sim.stop()
