"""The APT simulator against what public clients send, byte for byte, and against a real public client.

Transcripts: the bytes a host sends at set-up are written out by hand (ids and
layouts from the Thorlabs APT communications protocol; the order is what the
public ``thorlabs-apt-device`` client's ``APTDevice_Motor`` sends at
construction with the controller at the USB end point 0x50). The expected
replies are hand-written too, from the simulated K10CR1's parameters.

The public client: ``thorlabs-apt-device`` 0.3.8 (PyPI), the package as
published, opened on the simulator's pty by its ``serial_port`` argument (it
would otherwise look the port up by USB serial number through pyserial's
``list_ports``, which lists no pty). Every wait is bounded in real time.
"""

from __future__ import annotations

import contextlib
import math
import signal
import struct
import subprocess
import sys
import time

import pytest
import serial

from drivers.stage import apt as A
from drivers.stage.sim import running, standalone_axis

H = bytes.fromhex
K10CR1_CPD = 409600 / 3  # counts per degree


class Port:
    """The host end of the simulator's pty, with the codec reading the replies."""

    def __init__(self, path: str) -> None:
        self.s = serial.Serial(path, 115200, timeout=0.02)
        self.dec = A.AptDecoder("transcript")
        self.got: list[A.AptMessage] = []

    def send(self, data: bytes) -> None:
        self.s.write(data)

    def until(self, pred, timeout_s: float = 5.0) -> list[A.AptMessage]:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.got += self.dec.feed(self.s.read(4096))
            if pred(self.got):
                return self.got
        raise AssertionError(f"no such reply within {timeout_s} s; got {[m.name for m in self.got]}")

    def frames(self, timeout_s: float = 1.0, n: int = 1) -> list[bytes]:
        return [_raw(m) for m in self.until(lambda g: len(g) >= n, timeout_s)]

    def close(self) -> None:
        self.s.close()


def _raw(m: A.AptMessage) -> bytes:
    if m.long:
        return struct.pack("<HHBB", m.msg_id, len(m.data), m.dest | 0x80, m.source) + m.data
    return struct.pack("<HBBBB", m.msg_id, m.param1, m.param2, m.dest, m.source)


SETUP = [
    # (what the client sends, the reply the firmware gives)
    (H("14 04 01 00 50 01"),  # MOT_REQ_VELPARAMS: min 0, acc 15020 (10 deg/s2), max 73291093 (10 deg/s)
     H("15 04 0e 00 81 50 01 00 00 00 00 00 ac 3a 00 00 55 55 5e 04")),
    (H("3b 04 01 00 50 01"),  # MOT_REQ_GENMOVEPARAMS: backlash 0
     H("3c 04 06 00 81 50 01 00 00 00 00 00")),
    (H("17 04 01 00 50 01"),  # MOT_REQ_JOGPARAMS: step mode, 1 deg step, default profile, profiled stop
     H("18 04 16 00 81 50 01 00 02 00 55 15 02 00 00 00 00 00 ac 3a 00 00 55 55 5e 04 02 00")),
    (H("41 04 01 00 50 01"),  # MOT_REQ_HOMEPARAMS: reverse, reverse switch, 10 deg/s, offset 0
     H("42 04 0e 00 81 50 01 00 02 00 01 00 55 55 5e 04 00 00 00 00")),
    (H("0a 04 01 00 50 01"),  # MOT_REQ_ENCCOUNTER at 0
     H("0b 04 06 00 81 50 01 00 00 00 00 00")),
    (H("24 04 01 00 50 01"),  # MOT_REQ_LIMSWITCHPARAMS
     H("25 04 10 00 81 50 01 00 01 00 04 00 00 00 00 00 00 00 00 00 01 00")),
    (H("27 04 01 00 50 01"),  # MOT_REQ_POWERPARAMS
     H("28 04 06 00 81 50 01 00 0a 00 1e 00")),
    (H("11 04 01 00 50 01"),  # MOT_REQ_POSCOUNTER at 0
     H("12 04 06 00 81 50 01 00 00 00 00 00")),
    (H("11 02 01 00 50 01"),  # MOD_REQ_CHANENABLESTATE: disabled after power-up
     H("12 02 01 02 01 50")),
]


@pytest.fixture
def sim():
    axis = standalone_axis(20.0, initial_deg=0.0)
    with running("apt", axis, "K10CR1") as s:
        yield s


@pytest.mark.timeout(60)
@pytest.mark.parametrize(("request_bytes", "reply"), SETUP, ids=[r[:2][::-1].hex() for r, _ in SETUP])
def test_setup_requests_get_the_firmware_replies(sim, request_bytes: bytes, reply: bytes) -> None:
    p = Port(sim.device_path)
    try:
        p.send(request_bytes)
        assert p.frames() == [reply]
    finally:
        p.close()


@pytest.mark.timeout(60)
def test_client_setup_in_one_burst_then_enable_and_home(sim) -> None:
    """The issue's transcript: the set-up burst, messages the simulator does not implement among
    it, then channel enable and home. Nothing after an unknown message is lost."""
    p = Port(sim.device_path)
    try:
        burst = b"".join(r for r, _ in SETUP[:6])
        burst += H("b4 04 01 00 50 01")  # MOT_REQ_AVMODES: not implemented, skipped
        burst += H("f4 04 04 00 d0 01 01 00 03 00")  # MOT_SET_BOWINDEX, long: skipped whole
        burst += H("10 02 01 01 50 01")  # MOD_SET_CHANENABLESTATE enable
        burst += H("43 04 01 00 50 01")  # MOT_MOVE_HOME
        p.send(burst)
        got = p.until(lambda g: any(m.name == "MOT_MOVE_HOMED" for m in g), timeout_s=10.0)
        assert [_raw(m) for m in got[:6]] == [r for _, r in SETUP[:6]]
        assert sim._decoder.skipped == 2
        p.send(H("29 04 01 00 50 01"))  # MOT_REQ_STATUSBITS
        bits = p.until(lambda g: g[-1].name == "MOT_GET_STATUSBITS")[-1]["status_bits"]
        assert bits & A.SB_HOMED and bits & A.SB_ENABLED and not bits & A.SB_MOVING
    finally:
        p.close()


@pytest.mark.timeout(60)
def test_the_simulator_keeps_what_the_host_sets(sim) -> None:
    p = Port(sim.device_path)
    try:
        sets = [
            H("3a 04 06 00 d0 01 01 00 e8 03 00 00"),  # backlash 1000 counts
            H("16 04 16 00 d0 01 01 00 01 00 10 27 00 00 00 00 00 00 64 00 00 00 e8 03 00 00 01 00"),
            H("23 04 10 00 d0 01 01 00 02 00 03 00 10 27 00 00 f0 d8 ff ff 03 00"),
            H("26 04 06 00 d0 01 01 00 05 00 32 00"),  # power: rest 5 %, move 50 %
            H("40 04 0e 00 d0 01 01 00 01 00 04 00 a0 86 01 00 64 00 00 00"),  # home params
            H("13 04 0e 00 d0 01 01 00 00 00 00 00 10 27 00 00 40 42 0f 00"),  # velocity params
            H("09 04 06 00 d0 01 01 00 39 30 00 00"),  # encoder counter 12345
            H("10 04 06 00 d0 01 01 00 d2 04 00 00"),  # position counter 1234
        ]
        p.send(b"".join(sets))
        reqs = [H("3b 04 01 00 50 01"), H("17 04 01 00 50 01"), H("24 04 01 00 50 01"),
                H("27 04 01 00 50 01"), H("41 04 01 00 50 01"), H("14 04 01 00 50 01"),
                H("0a 04 01 00 50 01"), H("11 04 01 00 50 01")]
        p.send(b"".join(reqs))
        got = p.frames(n=len(reqs))
        # each reply carries exactly the data packet that was set (a GET id is its SET id + 2,
        # except the counters: SET_ENCCOUNTER 0x0409 -> GET 0x040B, SET_POSCOUNTER 0x0410 -> 0x0412)
        assert [g[6:] for g in got] == [s[6:] for s in sets]
        assert sim.axis.max_velocity == pytest.approx(math.radians(1e6 / sim.spec.velocity_scale))
    finally:
        p.close()


# ------------------------------------------------------------------ a real public client


def _wait(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not within {timeout_s} s")
        time.sleep(0.01)


@contextlib.contextmanager
def _served(how: str, status_rate_hz: float):
    """A simulated K10CR1 at -20 deg, 20 x real time: in this process, or ``labrig sim stage``."""
    if how == "in-process":
        axis = standalone_axis(20.0, initial_deg=-20.0)
        with running("apt", axis, "K10CR1", status_rate_hz=status_rate_hz) as sim:
            yield sim.device_path, lambda: math.degrees(axis.state()[0])
        return
    proc = subprocess.Popen([sys.executable, "-m", "labrig", "sim", "stage", "--protocol", "apt",
                             "--model", "K10CR1", "--time-scale", "20", "--initial-deg", "-20"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/pts/"), path
        yield path, None
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0 and "stopped:" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("how", "updates"), [("in-process", "polled"), ("in-process", "auto"),
                                              ("labrig sim stage", "polled")])
def test_public_apt_client_homes_moves_stops_and_reads_status(how: str, updates: str) -> None:
    """thorlabs-apt-device 0.3.8 drives the simulated K10CR1: home, move, stop, status.

    ``polled``: the client asks for MOT_REQ_STATUSUPDATE every 10 ms; ``auto``: it asks
    for the controller's stream (HW_START_UPDATEMSGS) and sends its keepalives. The
    ``labrig sim stage`` case is the issue's measurement: the simulator in its own
    process. The stream runs at 2 Hz of real time here (0.1 Hz of simulated time at
    20 x): the client reads in the event loop that also sends its commands, until a
    read times out (0.1 s), so a stream much faster than the hardware's 10 Hz would
    starve its commands (a property of the client, seen at 200 Hz).
    """
    import thorlabs_apt_device as tad
    from thorlabs_apt_device.enums import EndPoint

    with _served(how, 10.0 if updates == "polled" else 0.1) as (path, model_deg):
        dev = tad.APTDevice_Motor(serial_port=path, controller=EndPoint.USB, bays=(EndPoint.USB,),
                                  channels=(1,), home=True, status_updates=updates)
        try:
            st = dev.status_[0][0]
            # its construction: the set-up requests were answered (none lost behind 0x043B) ...
            _wait(lambda: dev.velparams_[0][0]["max_velocity"] == 73291093, 10.0, "velocity params")
            _wait(lambda: dev.homeparams_[0][0]["home_velocity"] == 73291093, 10.0, "home params")
            _wait(lambda: dev.jogparams_[0][0]["step_size"] == 136533, 10.0, "jog params")
            _wait(lambda: dev.genmoveparams_[0][0]["msg"] == "mot_get_genmoveparams", 10.0,
                  "general move params")
            # ... then it enabled the channel and homed (1 s after enabling)
            _wait(lambda: st["homed"] and not st["homing"] and st["channel_enabled"], 30.0, "homed")
            assert abs(st["position"]) <= 1

            target = round(10.0 * K10CR1_CPD)
            dev.move_absolute(target)
            _wait(lambda: st["position"] == target and not (st["moving_forward"] or st["moving_reverse"]),
                  30.0, "absolute move to 10 deg")
            if model_deg is not None:
                assert model_deg() == pytest.approx(10.0, abs=1 / K10CR1_CPD)

            dev.move_velocity("forward")
            _wait(lambda: st["moving_forward"], 10.0, "velocity move")
            dev.stop(immediate=False)
            _wait(lambda: not (st["moving_forward"] or st["moving_reverse"]), 10.0, "stop")
            p = st["position"]
            assert p > target
            time.sleep(0.3)
            assert st["position"] == p  # at rest
        finally:
            dev.close()
            dev._thread.join(timeout=5.0)


@pytest.mark.timeout(60)
def test_the_stage_conversation_is_logged_in_hex_at_debug(caplog) -> None:
    """Every byte both ways, for an operator's -vv log (labrig's own driver, both protocols)."""
    from drivers.stage.apt import AptStage
    from drivers.stage.zaber import ZaberStage

    for protocol, model in (("apt", "K10CR1"), ("zaber", "X-RSW60C")):
        axis = standalone_axis(20.0, homed=True)
        with running(protocol, axis, model) as sim:
            caplog.clear()
            with caplog.at_level("DEBUG", logger="drivers.stage"):
                if protocol == "apt":
                    st = AptStage(sim.link_path, model=model, clock=axis.clock, timeout_s=1.0,
                                  purge_dwell_s=0.0)
                else:
                    st = ZaberStage(sim.link_path, model=model, clock=axis.clock, timeout_s=1.0,
                                    status_rate_hz=0.0)
                st.position()
                st.close()
            text = caplog.text
            if protocol == "apt":
                assert "APT K10CR1 > 05 00 00 00 50 01" in text  # HW_REQ_INFO out
                assert f"APT {sim.link_path} < 06 00 54 00 81 50" in text  # HW_GET_INFO in, whole
                assert ("< 12 04 06 00 81 50 01 00 00 00 00 00" in text  # MOT_GET_POSCOUNTER
                        and "MOT_GET_POSCOUNTER {'chan_ident': 1, 'position': 0}" in text)
            else:
                assert "Zaber X-RSW60C > " + b"/1 0 00 set comm.checksum 1".hex(" ") in text
                assert f"Zaber {sim.link_path} < " + b"@01 0 00 OK IDLE".hex(" ") in text
