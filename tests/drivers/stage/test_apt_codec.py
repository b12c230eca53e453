"""Byte-exact APT codec tests, transcribed from the Thorlabs APT communications protocol.

Every expected frame below is written out by hand from the protocol manual's
layouts (little-endian; header ``id(2) p1 p2 dest source`` or ``id(2) len(2)
dest|0x80 source``), not produced by the code under test.
"""

from __future__ import annotations

import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.stage import apt as A
from rigcore.errors import ConfigError, ProtocolError

H = bytes.fromhex


# ------------------------------------------------------------------ host -> controller


@pytest.mark.parametrize(
    ("packed", "expected"),
    [
        (A.hw_req_info(), H("05 00 00 00 50 01")),
        (A.hw_start_updatemsgs(), H("11 00 00 00 50 01")),
        (A.hw_stop_updatemsgs(), H("12 00 00 00 50 01")),
        (A.hw_no_flash_programming(), H("18 00 00 00 50 01")),
        (A.mod_set_chanenablestate(True), H("10 02 01 01 50 01")),
        (A.mod_set_chanenablestate(False), H("10 02 01 02 50 01")),
        (A.mod_req_chanenablestate(), H("11 02 01 00 50 01")),
        (A.mot_move_home(), H("43 04 01 00 50 01")),
        # the manual's example: move channel 1 to absolute position 2048
        (A.mot_move_absolute(2048), H("53 04 06 00 d0 01 01 00 00 08 00 00")),
        (A.mot_move_relative(-100), H("48 04 06 00 d0 01 01 00 9c ff ff ff")),
        (A.mot_move_velocity(True), H("57 04 01 01 50 01")),
        (A.mot_move_velocity(False), H("57 04 01 02 50 01")),
        (A.mot_move_stop(True), H("65 04 01 01 50 01")),
        (A.mot_move_stop(False), H("65 04 01 02 50 01")),
        # K10CR1 at 10 deg/s (73291093) and 10 deg/s^2 (15020)
        (A.mot_set_velparams(0, 15020, 73291093),
         H("13 04 0e 00 d0 01 01 00 00 00 00 00 ac 3a 00 00 55 55 5e 04")),
        (A.mot_req_velparams(), H("14 04 01 00 50 01")),
        (A.mot_req_poscounter(), H("11 04 01 00 50 01")),
        (A.mot_req_statusupdate(), H("80 04 01 00 50 01")),
        (A.mot_req_dcstatusupdate(), H("90 04 01 00 50 01")),
        (A.mot_ack_dcstatusupdate(), H("92 04 00 00 50 01")),
        (A.mot_move_home(dest=0x21), H("43 04 01 00 21 01")),
    ],
)
def test_host_messages_are_byte_exact(packed: bytes, expected: bytes) -> None:
    assert packed == expected
    # and the parser reads them back (the simulator parses exactly these)
    m = A.parse_message(expected)
    assert m.msg_id == struct.unpack("<H", expected[:2])[0]
    assert m.source == A.HOST


def test_move_absolute_fields() -> None:
    m = A.parse_message(H("53 04 06 00 d0 01 01 00 00 08 00 00"))
    assert (m.name, m.long, m.dest, m["chan_ident"], m["position"]) == (
        "MOT_MOVE_ABSOLUTE", True, A.USB_UNIT, 1, 2048)
    short = A.parse_message(H("53 04 01 00 50 01"))  # the short form uses the stored position
    assert not short.long and short["chan_ident"] == 1


# ------------------------------------------------------------------ controller -> host


def _info_frame() -> bytes:
    data = (
        struct.pack("<l", 55001234)
        + b"K10CR1\x00\x00"
        + H("2c 00")  # hardware type 44
        + H("0a 00 03 00")  # firmware minor 10, interim 0, major 3, unused
        + b"APT stepper".ljust(48, b"\x00")
        + bytes(12)
        + H("02 00 00 00 01 00")  # hw version 2, mod state 0, 1 channel
    )
    assert len(data) == 84
    return H("06 00 54 00 81 50") + data


def test_hw_get_info() -> None:
    m = A.parse_message(_info_frame())
    assert m.name == "HW_GET_INFO" and m.dest == A.HOST and m.source == A.USB_UNIT
    assert m["serial_number"] == 55001234
    assert m["model_number"] == "K10CR1"
    assert m["firmware"] == "3.0.10"
    assert (m["hw_type"], m["hw_version"], m["n_channels"]) == (44, 2, 1)
    assert m["notes"] == "APT stepper"
    assert A.hw_get_info(55001234, "K10CR1", 44, (3, 0, 10), "APT stepper", hw_version=2) == _info_frame()


def test_stepper_status_update() -> None:
    # channel 1, position 136533 (1 deg on a K10CR1), encoder 136530, homed+enabled+moving fwd
    frame = H("81 04 0e 00 81 50 01 00 55 15 02 00 52 15 02 00 10 05 00 80")
    m = A.parse_message(frame)
    assert m.name == "MOT_GET_STATUSUPDATE"
    assert (m["chan_ident"], m["position"], m["enc_count"]) == (1, 136533, 136530)
    bits = m["status_bits"]
    assert bits == A.SB_ENABLED | A.SB_HOMED | A.SB_CONNECTED | A.SB_MOVING_FWD
    assert A.status_block(A.MsgId.MOT_GET_STATUSUPDATE, 136533, bits, enc_count=136530) == frame


def test_dc_status_update() -> None:
    # DC servo form: position -1920, velocity -512, motor current 7, homing + moving reverse
    frame = H("91 04 0e 00 81 50 01 00 80 f8 ff ff 00 fe 07 00 20 03 00 80")
    m = A.parse_message(frame)
    assert m.name == "MOT_GET_DCSTATUSUPDATE"
    assert (m["position"], m["velocity"], m["motor_current"]) == (-1920, -512, 7)
    assert m["status_bits"] == A.SB_ENABLED | A.SB_HOMING | A.SB_CONNECTED | A.SB_MOVING_REV
    assert A.status_block(A.MsgId.MOT_GET_DCSTATUSUPDATE, -1920, m["status_bits"], velocity=-512,
                          motor_current=7, dc_form=True) == frame


@pytest.mark.parametrize(("head", "name"), [("64 04", "MOT_MOVE_COMPLETED"), ("66 04", "MOT_MOVE_STOPPED")])
def test_end_of_move_messages(head: str, name: str) -> None:
    frame = H(head + " 0e 00 81 50 01 00 00 08 00 00 00 08 00 00 00 04 00 80")
    m = A.parse_message(frame)
    assert m.name == name and m["position"] == 2048 and m["status_bits"] == A.SB_ENABLED | A.SB_HOMED


def test_short_replies() -> None:
    homed = A.parse_message(H("44 04 01 00 01 50"))
    assert homed.name == "MOT_MOVE_HOMED" and homed["chan_ident"] == 1 and homed.dest == A.HOST
    en = A.parse_message(H("12 02 01 02 01 50"))
    assert en.name == "MOD_GET_CHANENABLESTATE" and en["enable_state"] == A.DISABLE
    assert A.parse_message(H("80 00 00 00 01 50")).name == "HW_RESPONSE"


def test_velparams_and_poscounter_replies() -> None:
    v = A.parse_message(H("15 04 0e 00 81 50 01 00 00 00 00 00 ac 3a 00 00 55 55 5e 04"))
    assert (v["min_velocity"], v["acceleration"], v["max_velocity"]) == (0, 15020, 73291093)
    p = A.parse_message(H("12 04 06 00 81 50 01 00 ff ff ff ff"))
    assert p.name == "MOT_GET_POSCOUNTER" and p["position"] == -1
    b = A.parse_message(H("2a 04 06 00 81 50 01 00 00 40 00 80"))
    assert b["status_bits"] == A.SB_ENABLED | A.SB_MOTION_ERROR


def test_rich_response_error_frame() -> None:
    notes = b"channel disabled".ljust(64, b"\x00")
    frame = H("81 00 44 00 81 50 53 04 01 00") + notes
    m = A.parse_message(frame)
    assert m.name == "HW_RICHRESPONSE"
    assert (m["msg_ident"], m["code"], m["notes"]) == (0x0453, 1, "channel disabled")


# ------------------------------------------------------------------ malformed frames


@pytest.mark.parametrize(
    ("frame", "why"),
    [
        (H("ff ff 00 00 01 50"), "unknown APT message id"),
        (H("81 04 0d 00 81 50") + bytes(13), "declares 13 data bytes"),  # wrong data length
        (H("81 04 00 00 01 50"), "needs a data packet"),  # a long-only message, header-only
        (H("05 00 00 00 d0 01"), "long form"),  # a header-only message flagged long
        (H("44 04 01 00 42 50"), "destination address"),
        (H("44 04 01 00 01 77"), "source address"),
        (H("10 02 01 03 50 01"), "enable_state"),  # enable state must be 1 or 2
        (H("57 04 01 00 50 01"), "direction"),
        (H("65 04 01 07 50 01"), "stop_mode"),
        (H("43 04 09 00 50 01"), "chan_ident"),
        (H("12 04 06 00 81 50 00 00 00 00 00 00"), "channel 0"),
        (H("44 04 01 00 01"), "needs 6 bytes"),  # truncated header
        (H("53 04 06 00 d0 01 01 00 00 08"), "header says 12"),  # truncated data packet
        (_info_frame()[:10] + b"\xff" + _info_frame()[11:], "not ASCII"),
    ],
)
def test_malformed_frames_raise_protocol_error(frame: bytes, why: str) -> None:
    with pytest.raises(ProtocolError, match=why):
        A.parse_message(frame)


def test_pack_rejects_misuse() -> None:
    with pytest.raises(ValueError):
        A.mot_move_absolute(2**31)  # beyond the 32-bit counter
    with pytest.raises(ValueError):
        A.pack_short(A.MsgId.HW_GET_INFO)  # has no header-only form
    with pytest.raises(ValueError):
        A.pack_long(A.MsgId.MOT_MOVE_HOME, 1)


# ------------------------------------------------------------------ stream decoding


def test_decoder_reassembles_frames_split_anywhere() -> None:
    stream = (A.status_block(A.MsgId.MOT_GET_STATUSUPDATE, 5, A.SB_ENABLED)
              + H("44 04 01 00 01 50") + _info_frame())
    dec = A.AptDecoder()
    got = []
    for i in range(len(stream)):  # one byte at a time
        got += dec.feed(stream[i:i + 1])
    assert [m.name for m in got] == ["MOT_GET_STATUSUPDATE", "MOT_MOVE_HOMED", "HW_GET_INFO"]
    assert dec.pending == 0
    assert [m.name for m in A.AptDecoder().feed(stream)] == [m.name for m in got]


def test_decoder_resets_after_garbage() -> None:
    dec = A.AptDecoder()
    with pytest.raises(ProtocolError):
        dec.feed(H("de ad be ef 00 00"))
    assert dec.pending == 0
    assert [m.name for m in dec.feed(H("44 04 01 00 01 50"))] == ["MOT_MOVE_HOMED"]


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_parser_raises_only_protocol_error(data: bytes) -> None:
    try:
        A.parse_message(data)
    except ProtocolError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=64), max_size=12))
def test_decoder_raises_only_protocol_error_and_stays_bounded(chunks: list[bytes]) -> None:
    dec = A.AptDecoder()
    for c in chunks:
        try:
            dec.feed(c)
        except ProtocolError:
            pass
        assert dec.pending < A.HEADER_SIZE + A.MAX_DATA_LENGTH


# ------------------------------------------------------------------ stage table


def test_stage_table_scaling_matches_the_manual() -> None:
    k = A.apt_stage("K10CR1")
    assert k.counts_per_deg == pytest.approx(136533.33, abs=0.01)
    assert k.velocity_scale == pytest.approx(7329109, abs=1)
    assert k.acceleration_scale == pytest.approx(1502, abs=0.1)
    p = A.apt_stage("prm1-z8")
    assert p.counts_per_deg == pytest.approx(1919.64, abs=0.01)
    assert p.velocity_scale == pytest.approx(42941.66, abs=0.01)
    assert p.acceleration_scale == pytest.approx(14.66, abs=0.01)
    d = A.apt_stage("DDR100")
    assert d.counts_per_deg == pytest.approx(3276800 / 360)
    assert d.dc_status and d.enable_may_move
    h = A.apt_stage("HDR50")
    assert h.counts_per_deg == pytest.approx(75093.33, abs=0.01) and not h.dc_status
    with pytest.raises(ConfigError, match="known: K10CR1"):
        A.apt_stage("NR360")


# ------------------------------------------------------------------ parameter messages and skipping


@pytest.mark.parametrize(
    ("frame", "name", "fields"),
    [
        # requests public clients send at set-up (hand-written from the manual's ids)
        (H("3b 04 01 00 50 01"), "MOT_REQ_GENMOVEPARAMS", {"chan_ident": 1}),
        (H("17 04 01 00 50 01"), "MOT_REQ_JOGPARAMS", {"chan_ident": 1}),
        (H("0a 04 01 00 50 01"), "MOT_REQ_ENCCOUNTER", {"chan_ident": 1}),
        (H("24 04 01 00 50 01"), "MOT_REQ_LIMSWITCHPARAMS", {"chan_ident": 1}),
        (H("27 04 01 00 50 01"), "MOT_REQ_POWERPARAMS", {"chan_ident": 1}),
        # replies and settings: chan 1, then the values
        (H("3c 04 06 00 81 50 01 00 e8 03 00 00"), "MOT_GET_GENMOVEPARAMS",
         {"chan_ident": 1, "backlash_distance": 1000}),
        (H("3a 04 06 00 d0 01 01 00 18 fc ff ff"), "MOT_SET_GENMOVEPARAMS",
         {"chan_ident": 1, "backlash_distance": -1000}),
        (H("0b 04 06 00 81 50 01 00 40 e2 01 00"), "MOT_GET_ENCCOUNTER",
         {"chan_ident": 1, "encoder_count": 123456}),
        (H("10 04 06 00 d0 01 01 00 00 00 00 00"), "MOT_SET_POSCOUNTER",
         {"chan_ident": 1, "position": 0}),
        (H("18 04 16 00 81 50 01 00 02 00 55 15 02 00 00 00 00 00 ac 3a 00 00 55 55 5e 04 02 00"),
         "MOT_GET_JOGPARAMS", {"chan_ident": 1, "jog_mode": 2, "step_size": 136533, "min_velocity": 0,
                               "acceleration": 15020, "max_velocity": 73291093, "stop_mode": 2}),
        (H("25 04 10 00 81 50 01 00 01 00 04 00 00 00 00 00 00 00 00 00 01 00"),
         "MOT_GET_LIMSWITCHPARAMS", {"chan_ident": 1, "cw_hardlimit": 1, "ccw_hardlimit": 4,
                                     "cw_softlimit": 0, "ccw_softlimit": 0, "soft_limit_mode": 1}),
        (H("28 04 06 00 81 50 01 00 0a 00 1e 00"), "MOT_GET_POWERPARAMS",
         {"chan_ident": 1, "rest_factor": 10, "move_factor": 30}),
    ],
)
def test_parameter_messages(frame: bytes, name: str, fields: dict) -> None:
    m = A.parse_message(frame)
    assert m.name == name
    assert m.fields == fields


def test_decoder_skips_well_formed_messages_it_does_not_implement(caplog) -> None:
    """A header gives every message's length: the unknown one goes, every byte after it stays."""
    avmodes = H("b4 04 01 00 50 01")  # MOT_REQ_AVMODES (0x04B4), short form: not implemented here
    bowindex = H("f4 04 04 00 d0 01 01 00 03 00")  # MOT_SET_BOWINDEX (0x04F4), 4 data bytes
    homed = H("44 04 01 00 01 50")
    stream = avmodes + bowindex + homed + H("3b 04 01 00 50 01")
    dec = A.AptDecoder("test port")
    with caplog.at_level("DEBUG", logger="drivers.stage.apt"):
        got = []
        for i in range(len(stream)):  # one byte at a time: the skip survives any split
            got += dec.feed(stream[i:i + 1])
    assert [m.name for m in got] == ["MOT_MOVE_HOMED", "MOT_REQ_GENMOVEPARAMS"]
    assert dec.skipped == 2 and dec.pending == 0
    text = caplog.text
    assert "0x04B4 (6 bytes" in text and "0x04F4 (10 bytes" in text and "test port" in text
    # a single unknown frame handed to the parser is still refused
    with pytest.raises(ProtocolError, match="unknown APT message id 0x04B4"):
        A.parse_message(avmodes)


def test_decoder_still_refuses_garbage_after_the_skip_rule() -> None:
    dec = A.AptDecoder()
    # an unknown id with an address no unit has: garbage, the buffer is dropped
    with pytest.raises(ProtocolError, match="source address"):
        dec.feed(H("b4 04 01 00 50 77") + H("44 04 01 00 01 50"))
    assert dec.pending == 0
    # an unknown long message declaring more than any message has
    with pytest.raises(ProtocolError, match="no message has more than 255"):
        dec.feed(H("f4 04 00 01 d0 01"))
    assert [m.name for m in dec.feed(H("44 04 01 00 01 50"))] == ["MOT_MOVE_HOMED"]
