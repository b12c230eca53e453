"""Byte-exact Zaber ASCII codec tests, transcribed from the Zaber ASCII protocol manual."""

from __future__ import annotations

import warnings

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.stage import zaber as Z
from drivers.stage.base import TriggerStepWarning, quantize_step
from rigcore.errors import ConfigError, ProtocolError

# ------------------------------------------------------------------ commands


def test_commands_are_byte_exact() -> None:
    assert Z.format_command(1, 1, "move vel 10486", with_checksum=False) == b"/1 1 move vel 10486\n"
    assert Z.format_command(1, 1, "get pos", 7, with_checksum=False) == b"/1 1 07 get pos\n"
    assert Z.format_command(2, 0, "get system.serial", with_checksum=False) == b"/2 0 get system.serial\n"
    assert Z.format_command(1, 1, "move abs -3584", 99, False) == b"/1 1 99 move abs -3584\n"


def test_checksum_is_the_twos_complement_of_the_byte_sum() -> None:
    body = b"1 1 get pos"
    # 1+sp+1+sp+g+e+t+sp+p+o+s = 49+32+49+32+103+101+116+32+112+111+115 = 852; -852 mod 256 = 172
    assert sum(body) == 852
    assert Z.checksum(body) == 0xAC
    assert Z.format_command(1, 1, "get pos") == b"/1 1 get pos:AC\n"
    assert (sum(body) + Z.checksum(body)) % 256 == 0


def test_parse_command() -> None:
    c = Z.parse_command(b"/1 1 07 move abs 1000\r\n")
    assert (c.device, c.axis, c.message_id, c.words) == (1, 1, 7, ("move", "abs", "1000"))
    c = Z.parse_command(b"/get pos\n")  # no address: all devices, all axes
    assert (c.device, c.axis, c.message_id, c.words) == (0, 0, None, ("get", "pos"))
    assert Z.parse_command(b"/\n").words == ()
    assert Z.parse_command(b"/1 1 get pos:AC").words == ("get", "pos")
    for bad, why in [(b"/1 1 get pos:AD", "checksum mismatch"), (b"1 1 get pos", "starts with '/'"),
                     (b"/1 1 07 08 move", "too many numbers"), (b"/100 1 home", "out of range"),
                     (b"/1 1 get pos:ZZ", "bad checksum field")]:
        with pytest.raises(ProtocolError, match=why):
            Z.parse_command(bad)


def test_format_command_rejects_misuse() -> None:
    for args in [(1, 1, ""), (1, 1, "12 move"), (100, 1, "home"), (1, 10, "home")]:
        with pytest.raises(ValueError):
            Z.format_command(*args)
    with pytest.raises(ValueError):
        Z.format_command(1, 1, "home", 100)


# ------------------------------------------------------------------ replies, info, alerts


def test_reply_ok() -> None:
    r = Z.parse_reply(b"@01 1 OK IDLE -- 0\r\n")
    assert (r.kind, r.device, r.axis, r.message_id, r.flag, r.status, r.warning, r.data) == (
        "reply", 1, 1, None, "OK", "IDLE", "--", "0")
    assert not r.rejected and not r.busy and r.int_data() == 0


def test_reply_with_id_busy_and_warning() -> None:
    r = Z.parse_reply(b"@01 1 07 OK BUSY WR 153600\r\n")
    assert (r.message_id, r.status, r.warning, r.int_data()) == (7, "BUSY", "WR", 153600)
    assert r.busy


def test_rejection() -> None:
    r = Z.parse_reply(b"@01 1 12 RJ IDLE -- BADCOMMAND\r\n")
    assert r.rejected and r.data == "BADCOMMAND"


def test_warnings_reply_lists_all_flags() -> None:
    r = Z.parse_reply(b"@01 1 OK IDLE FS 02 FS WR\r\n")
    assert r.warning == "FS" and r.data == "02 FS WR"


def test_info_and_alert() -> None:
    i = Z.parse_reply(b"#01 1 07 trigger dist 1 enabled\r\n")
    assert (i.kind, i.message_id, i.data) == ("info", 7, "trigger dist 1 enabled")
    a = Z.parse_reply(b"!01 1 IDLE --\r\n")
    assert (a.kind, a.device, a.axis, a.status, a.warning) == ("alert", 1, 1, "IDLE", "--")
    a = Z.parse_reply(b"!02 1 IDLE FS\r\n")
    assert a.warning == "FS"


def test_reply_checksum() -> None:
    body = b"01 1 OK IDLE -- 0"
    line = b"@" + body + b":%02X\r\n" % Z.checksum(body)
    assert Z.parse_reply(line).data == "0"
    assert Z.format_reply(1, 1, "OK", "IDLE", "--", "0", with_checksum=True) == line
    corrupted = line.replace(b"-- 0", b"-- 1")
    with pytest.raises(ProtocolError, match="checksum mismatch"):
        Z.parse_reply(corrupted)


def test_formatters_round_trip() -> None:
    assert Z.format_reply(1, 1, "OK", "BUSY", "--", "12", 3) == b"@01 1 03 OK BUSY -- 12\r\n"
    assert Z.format_alert(1, 1, "IDLE", "--") == b"!01 1 IDLE --\r\n"
    assert Z.format_info(1, 0, "hello there", 5) == b"#01 0 05 hello there\r\n"
    for line in (Z.format_reply(1, 1, "RJ", "IDLE", "--", "BADDATA", 9, True),
                 Z.format_alert(3, 1, "IDLE", "WL", True), Z.format_info(1, 1, "x y", None, True)):
        Z.parse_reply(line)


@pytest.mark.parametrize(
    ("line", "why"),
    [
        (b"@1 1 OK IDLE -- 0", "2-digit device"),
        (b"@01 12 OK IDLE -- 0", "2-digit device and 1-digit axis"),
        (b"@01 1 XX IDLE -- 0", "OK or RJ"),
        (b"@01 1 OK WAIT -- 0", "IDLE or BUSY"),
        (b"@01 1 OK IDLE ZZ 0", "unknown Zaber warning flag"),
        (b"@01 1 RJ IDLE -- NOPE", "unknown Zaber rejection reason"),
        (b"@01 1 OK IDLE --", "flag, status, warning and data"),
        (b"!01 1 SLEEPY --", "status and warning"),
        (b"$01 1 OK IDLE -- 0", "starts with @, # or !"),
        (b"@01 1 OK IDLE -- \xff", "non-ASCII"),
        (b"@01 1 OK IDLE -- \x01", "unprintable"),
        (b"", "empty"),
        (b"@01 1 OK IDLE -- " + b"9" * 300, "exceeds"),
    ],
)
def test_malformed_lines_raise_protocol_error(line: bytes, why: str) -> None:
    with pytest.raises(ProtocolError, match=why):
        Z.parse_reply(line)


def test_reply_data_must_be_numeric_when_asked() -> None:
    with pytest.raises(ProtocolError):
        Z.parse_reply(b"@01 1 OK IDLE -- abc").int_data()


# ------------------------------------------------------------------ line decoding


def test_line_decoder_splits_cr_lf_and_partial_lines() -> None:
    dec = Z.LineDecoder()
    stream = b"@01 1 01 OK IDLE -- 0\r\n!01 1 IDLE --\r\n#01 1 text\n@01 1 02 OK BUSY -- 5\r"
    out = []
    for i in range(0, len(stream), 5):
        out += dec.feed(stream[i:i + 5])
    assert [m.kind for m in out] == ["reply", "alert", "info", "reply"]
    assert out[-1].int_data() == 5 and dec.pending == 0


def test_line_decoder_bounds_a_line_without_end() -> None:
    dec = Z.LineDecoder()
    with pytest.raises(ProtocolError, match="without a line end"):
        dec.feed(b"@" * (Z.MAX_LINE + 1))
    assert dec.pending == 0


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_reply_parser_raises_only_protocol_error(data: bytes) -> None:
    for parse in (Z.parse_reply, Z.parse_command):
        try:
            parse(data)
        except ProtocolError:
            pass


@settings(max_examples=200, deadline=None)
@given(st.lists(st.binary(max_size=80), max_size=12),
       st.sampled_from([Z.parse_reply, Z.parse_command]))
def test_line_decoder_raises_only_protocol_error(chunks: list[bytes], parse) -> None:
    dec = Z.LineDecoder(parse)
    for c in chunks:
        try:
            dec.feed(c)
        except ProtocolError:
            pass
        assert dec.pending <= Z.MAX_LINE


@settings(max_examples=100, deadline=None)
@given(st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=40))
def test_reply_text_parser_raises_only_protocol_error(text: str) -> None:
    for lead in "@#!":
        try:
            Z.parse_reply((lead + "01 1 " + text).encode())
        except ProtocolError:
            pass


# ------------------------------------------------------------------ triggers and resolution


def test_distance_trigger_commands() -> None:
    assert Z.trigger_dist(1, 1, 3584) == "trigger dist 1 1 3584"
    assert Z.trigger_dist_enable(1) == "trigger dist 1 enable"
    assert Z.trigger_dist_enable(2, 100) == "trigger dist 2 enable 100"
    assert Z.trigger_dist_disable(1) == "trigger dist 1 disable"
    assert Z.format_command(1, 0, Z.trigger_dist(1, 1, 3584), with_checksum=False) == (
        b"/1 0 trigger dist 1 1 3584\n")
    with pytest.raises(ValueError):
        Z.trigger_dist(1, 1, 0)


def test_rotary_resolution_and_units() -> None:
    s = Z.zaber_stage("x-rsw60c")
    assert s.microsteps_per_deg * 360 == pytest.approx(1_536_000)  # 0.000234375 deg per microstep
    # 1.5 deg/s = 6400 microsteps/s = 10485.76 data units of maxspeed
    assert 1.5 * s.microsteps_per_deg * Z.SPEED_UNITS == pytest.approx(10485.76)
    with pytest.raises(ConfigError):
        Z.zaber_stage("T-RS60")


def test_trigger_step_quantisation() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s = quantize_step(0.84, Z.zaber_stage("X-RSW60C").microsteps_per_deg)
    assert s.exact and s.counts == 3584
    with pytest.warns(TriggerStepWarning, match="1612.499"):
        s = quantize_step(0.84, 1919.6418578623391, what="PRM1-Z8")
    assert not s.exact and s.counts in (1612, 1613)
    with pytest.raises(ValueError):
        quantize_step(0.0, 1000.0)


def test_line_decoder_drops_a_bad_line_alone_and_keeps_the_rest(caplog) -> None:
    """Lines delimit themselves: a corrupted one is reported in its place, the next ones are kept."""
    good = Z.format_reply(1, 1, "OK", "IDLE", "--", "0", 7, True)
    bad = good.replace(b"OK", b"OJ")  # the checksum no longer matches
    dec = Z.LineDecoder(name="test port")
    with caplog.at_level("DEBUG", logger="drivers.stage.zaber"):
        out = dec.feed(bad + b"!01 1 IDLE --\r\n" + good)
    assert isinstance(out[0], ProtocolError) and "checksum mismatch" in str(out[0])
    assert [m.kind for m in out[1:]] == ["alert", "reply"] and out[2].message_id == 7
    assert "test port: dropped a line of 24 bytes" in caplog.text


def test_a_warning_flag_of_the_manuals_form_that_the_table_lacks_is_kept() -> None:
    r = Z.parse_reply(b"@01 1 OK IDLE FX 0")  # F*: a fault the table does not list
    assert r.warning == "FX"
    assert Z.is_fault_flag("FX") and not Z.is_fault_flag("WX")
    assert "manual" in Z.flag_text("FX")
    with pytest.raises(ProtocolError, match="unknown Zaber warning flag"):
        Z.parse_reply(b"@01 1 OK IDLE X1 0")  # not of the form [FWN][A-Z]
