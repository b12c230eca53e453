"""NatNet codec: transcripts written from the SDK layouts, round trips, hostile bytes."""

from __future__ import annotations

import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.mocap import natnet as nn
from rigcore.errors import ProtocolError

ALL_VERSIONS = nn.SUPPORTED_VERSIONS


# =========================================================================== sample messages


def _rb(i: int, tracked: bool = True) -> nn.RigidBody:
    return nn.RigidBody(i, 0.25 * i, -0.5, 1.0 + i, 0.0, 0.0, 0.6, 0.8, 0.00025,
                        1 if tracked else 0)


def full_frame(version=(4, 1)) -> nn.FrameOfData:
    """A frame with every section populated (assets only where the version has them)."""
    assets = ()
    prec = (0, 0)
    if version >= (4, 1):
        assets = (nn.Asset(7, (_rb(70), _rb(71, False)),
                           (nn.AssetMarker(nn.marker_id(7, 1), 0.5, 0.25, 0.125, 0.01, 4, 0.0005),)),)
        prec = (1_700_000_000, 123456)
    return nn.FrameOfData(
        frame_number=4242,
        marker_sets=(nn.MarkerSet("cubesat", ((0.5, 0.25, 0.125), (1.0, 2.0, 3.0))),
                     nn.MarkerSet("empty", ()), nn.MarkerSet("all", ((4.0, 5.0, 6.0),))),
        legacy_markers=((0.0, 1.0, 2.0), (3.0, 4.0, 5.0)),
        rigid_bodies=tuple(_rb(i, tracked=i != 3) for i in range(1, 6)),
        skeletons=(nn.Skeleton(9, (_rb(91), _rb(92))), nn.Skeleton(10, ())),
        assets=assets,
        labeled_markers=(nn.LabeledMarker(nn.marker_id(1, 2), 0.5, 0.5, 0.5, 0.014, 0x08, 0.0001),
                         nn.LabeledMarker(nn.marker_id(1000, 12), 1.5, 0.5, -0.5, 0.014, 0x11, 0.0)),
        force_plates=(nn.AnalogDevice(1, ((1.0, 2.0, 3.0), (), (4.0,))),),
        devices=(nn.AnalogDevice(2, ((0.5,) * 4,)), nn.AnalogDevice(3, ())),
        timecode=0x01020304, timecode_sub=5, timestamp_s=12.345678901234,
        stamp_camera_mid_exposure=12_345_678_901_234, stamp_data_received=12_345_678_951_234,
        stamp_transmit=12_345_679_001_234, precision_timestamp_s=prec[0],
        precision_timestamp_frac=prec[1], params=nn.FRAME_MODELS_CHANGED,
    )


def full_model_defs(version=(4, 1)) -> nn.ModelDefinitions:
    has_names = version >= (4, 0)
    rb = nn.RigidBodyDescription(
        "cubesat", 1, -1, (0.0, 0.0, 0.125), ((0.05, 0.0, 0.1), (-0.05, 0.0, 0.1)), (0, 0),
        ("cubesat_1", "cubesat_2") if has_names else ())
    bone = nn.RigidBodyDescription("bone", 11, 10, (0.0, 0.0, 0.0), (), (), ())
    ds = [
        nn.MarkerSetDescription("cubesat", ("cubesat_1", "cubesat_2")),
        nn.MarkerSetDescription("empty", ()),
        rb,
        nn.RigidBodyDescription("camera_support", 2),
        nn.SkeletonDescription("skel", 10, (bone,)),
        nn.ForcePlateDescription(5, "FP-001", 0.4, 0.6, (0.0, 0.0, 0.0), tuple(float(i) for i in range(144)),
                                 tuple(float(i) for i in range(12)), 1, 2, ("Fx", "Fy", "Fz")),
        nn.DeviceDescription(6, "nidaq", "SN-6", 3, 4, ("ai0", "ai1")),
        nn.CameraDescription("cam_1", (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
        nn.AssetDescription("asset", 1, 7, (bone,), (nn.MarkerDescription("m1", 3, (0.5, 0.25, 0.0), 0.01, 2),)),
    ]
    if version >= (4, 1):
        ds.append(nn.UnknownDescription(42, b"\x01\x02\x03"))
    return nn.ModelDefinitions(tuple(ds))


# =========================================================================== transcripts


def _transcript_frame_41() -> bytes:
    """A 4.1 frame written field by field from PacketClient.cpp (not with the codec)."""
    p = bytearray()
    p += struct.pack("<i", 77)  # frame number
    ms = b"body\0" + struct.pack("<i", 1) + struct.pack("<3f", 1.0, 2.0, 3.0)
    p += struct.pack("<ii", 1, len(ms)) + ms  # marker sets, 4.1 byte size
    p += struct.pack("<ii", 0, 0)  # legacy markers
    rb = struct.pack("<i3f4ffh", 3, 0.5, -0.25, 2.0, 0.0, 0.0, 0.0, 1.0, 0.001, 1)
    assert len(rb) == 38
    p += struct.pack("<ii", 1, len(rb)) + rb
    p += struct.pack("<ii", 0, 0)  # skeletons
    p += struct.pack("<ii", 0, 0)  # assets (4.1)
    lm = struct.pack("<i3ffhf", (3 << 16) | 2, 0.5, 0.5, 0.5, 0.014, 8, 0.0002)
    assert len(lm) == 26
    p += struct.pack("<ii", 1, len(lm)) + lm
    fp = struct.pack("<ii", 4, 1) + struct.pack("<i2f", 2, 1.5, 2.5)
    p += struct.pack("<ii", 1, len(fp)) + fp
    p += struct.pack("<ii", 0, 0)  # devices
    p += struct.pack("<IIdQQQII", 9, 1, 0.25, 10_000, 10_050, 10_100, 42, 7)
    p += struct.pack("<h", 1)
    return struct.pack("<HH", 7, len(p)) + bytes(p)


def _transcript_frame_31() -> bytes:
    """The same content in 3.1: no byte sizes, no assets, no precision timestamp."""
    p = bytearray()
    p += struct.pack("<i", 77)
    p += struct.pack("<i", 1) + b"body\0" + struct.pack("<i", 1) + struct.pack("<3f", 1.0, 2.0, 3.0)
    p += struct.pack("<i", 0)
    p += struct.pack("<i", 1) + struct.pack("<i3f4ffh", 3, 0.5, -0.25, 2.0, 0.0, 0.0, 0.0, 1.0, 0.001, 1)
    p += struct.pack("<i", 0)
    p += struct.pack("<i", 1) + struct.pack("<i3ffhf", (3 << 16) | 2, 0.5, 0.5, 0.5, 0.014, 8, 0.0002)
    p += struct.pack("<i", 1) + struct.pack("<ii", 4, 1) + struct.pack("<i2f", 2, 1.5, 2.5)
    p += struct.pack("<i", 0)
    p += struct.pack("<IIdQQQ", 9, 1, 0.25, 10_000, 10_050, 10_100)
    p += struct.pack("<h", 1)
    return struct.pack("<HH", 7, len(p)) + bytes(p)


def _transcript_frame_object(version) -> nn.FrameOfData:
    sized = version >= (4, 1)
    return nn.FrameOfData(
        77, marker_sets=(nn.MarkerSet("body", ((1.0, 2.0, 3.0),)),),
        rigid_bodies=(nn.RigidBody(3, 0.5, -0.25, 2.0, 0.0, 0.0, 0.0, 1.0, struct.unpack("<f", struct.pack("<f", 0.001))[0], 1),),
        labeled_markers=(nn.LabeledMarker((3 << 16) | 2, 0.5, 0.5, 0.5,
                                          struct.unpack("<f", struct.pack("<f", 0.014))[0], 8,
                                          struct.unpack("<f", struct.pack("<f", 0.0002))[0]),),
        force_plates=(nn.AnalogDevice(4, ((1.5, 2.5),)),),
        timecode=9, timecode_sub=1, timestamp_s=0.25, stamp_camera_mid_exposure=10_000,
        stamp_data_received=10_050, stamp_transmit=10_100,
        precision_timestamp_s=42 if sized else 0, precision_timestamp_frac=7 if sized else 0,
        params=1,
    )


@pytest.mark.parametrize("version, transcript", [((4, 1), _transcript_frame_41()),
                                                 ((3, 1), _transcript_frame_31()),
                                                 ((3, 0), _transcript_frame_31()),
                                                 ((4, 0), _transcript_frame_31())])
def test_frame_matches_transcript(version, transcript):
    expected = _transcript_frame_object(version)
    assert nn.encode(expected, version) == transcript
    got = nn.decode(transcript, version)
    assert got == expected
    lm = got.labeled_markers[0]
    assert (lm.model_id, lm.member_id) == (3, 2)
    assert got.rigid_bodies[0].tracking_valid and got.recording and not got.models_changed


def test_frame_of_one_version_is_rejected_by_another():
    with pytest.raises(ProtocolError, match="version"):
        nn.decode(_transcript_frame_41(), (4, 0))
    with pytest.raises(ProtocolError):
        nn.decode(_transcript_frame_31(), (4, 1))


def test_server_info_transcript():
    payload = (b"Motive".ljust(256, b"\0") + bytes([3, 1, 0, 0]) + bytes([4, 1, 0, 0])
               + struct.pack("<QH?4B", 10_000_000, 1511, True, 239, 255, 42, 99))
    datagram = struct.pack("<HH", 1, len(payload)) + payload
    assert len(datagram) == 283  # what Motive 3.x sends
    info = nn.ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, True,
                         "239.255.42.99")
    assert nn.encode(info) == datagram
    assert nn.decode(datagram) == info
    assert info.version == (4, 1)
    # an old server sends only the sender block
    old = nn.decode(struct.pack("<HH", 1, 264) + payload[:264])
    assert old.app_name == "Motive" and old.clock_frequency_hz is None and old.data_port is None


def test_connect_transcript():
    c = nn.Connect("labrig", (0, 1, 0, 0), (4, 1, 0, 0), False, (3, 1, 0, 0))
    d = nn.encode(c)
    mid, size = struct.unpack_from("<HH", d)
    assert (mid, size) == (0, 270) and len(d) == 274
    assert d[4:10] == b"labrig" and d[4 + 256:4 + 264] == bytes([0, 1, 0, 0, 4, 1, 0, 0])
    assert d[4 + 264] == 0 and d[4 + 265:4 + 269] == bytes([3, 1, 0, 0])
    assert nn.decode(d) == c
    # the SDK sample's 271-byte variant and an old client's bare "Ping"
    sdk = bytearray(271)
    sdk[0:4] = b"Ping"
    sdk[265:269] = bytes([4, 1, 0, 0])
    assert nn.decode(struct.pack("<HH", 0, 271) + bytes(sdk)).requested_version == (4, 1, 0, 0)
    ping = nn.decode(struct.pack("<HH", 0, 5) + b"Ping\0")
    assert ping.app_name == "Ping" and ping.requested_version is None


def test_small_message_transcripts():
    assert nn.encode(nn.EchoRequest(0x0102030405060708)) == struct.pack("<HHQ", 12, 8, 0x0102030405060708)
    assert nn.encode(nn.EchoResponse(5, 99)) == struct.pack("<HHQQ", 13, 16, 5, 99)
    assert nn.encode(nn.KeepAlive()) == b"\x0a\x00\x00\x00"
    assert nn.encode(nn.Disconnect()) == b"\x09\x00\x00\x00"
    assert nn.encode(nn.RequestModelDef()) == b"\x04\x00\x00\x00"
    assert nn.encode(nn.RequestModelDef(3)) == struct.pack("<HHI", 4, 4, 3)
    assert nn.encode(nn.RequestFrameOfData()) == b"\x06\x00\x00\x00"
    assert nn.encode(nn.UnrecognizedRequest()) == b"\x64\x00\x00\x00"
    assert nn.encode(nn.Request("Bitstream,3.1")) == struct.pack("<HH", 2, 14) + b"Bitstream,3.1\0"
    assert nn.encode(nn.Response(0)) == struct.pack("<HHi", 3, 4, 0)
    assert nn.encode(nn.Response("Bitstream,4.1")) == struct.pack("<HH", 3, 14) + b"Bitstream,4.1\0"
    assert nn.encode(nn.MessageString("hi")) == struct.pack("<HH", 8, 3) + b"hi\0"
    for msg in (nn.EchoRequest(1), nn.EchoResponse(2, 3), nn.KeepAlive(), nn.Disconnect(),
                nn.RequestModelDef(), nn.RequestModelDef(7), nn.RequestFrameOfData(),
                nn.UnrecognizedRequest(), nn.Request("TimelinePlay"), nn.Response(-1),
                nn.Response("Bitstream,4.1"), nn.MessageString("hello")):
        assert nn.decode(nn.encode(msg)) == msg


def test_model_definition_transcript_41():
    d = nn.RigidBodyDescription("rb", 4, -1, (0.0, 0.0, 0.0), ((1.0, 0.0, 0.0),), (0,), ("m",))
    body = (b"rb\0" + struct.pack("<ii3f", 4, -1, 0.0, 0.0, 0.0) + struct.pack("<i", 1)
            + struct.pack("<3f", 1.0, 0.0, 0.0) + struct.pack("<i", 0) + b"m\0")
    payload = struct.pack("<i", 1) + struct.pack("<ii", 1, len(body)) + body
    datagram = struct.pack("<HH", 5, len(payload)) + payload
    assert nn.encode(nn.ModelDefinitions((d,)), (4, 1)) == datagram
    assert nn.decode(datagram, (4, 1)).rigid_body_ids() == {"rb": 4}
    # 3.x: no dataset sizes and no marker names
    body3 = body[:-2]
    p3 = struct.pack("<i", 1) + struct.pack("<i", 1) + body3
    d3 = nn.decode(struct.pack("<HH", 5, len(p3)) + p3, (3, 1))
    assert d3.datasets[0] == d._replace(marker_names=())


# =========================================================================== round trips


@pytest.mark.parametrize("version", ALL_VERSIONS, ids=lambda v: f"{v[0]}.{v[1]}")
def test_frame_round_trip_every_section(version):
    f = full_frame(version)
    d = nn.encode(f, version)
    g = nn.decode(d, version)
    assert g.frame_number == f.frame_number
    assert [m.name for m in g.marker_sets] == ["cubesat", "empty", "all"]
    assert g.marker_sets[0].markers == f.marker_sets[0].markers
    assert g.legacy_markers == f.legacy_markers
    assert [rb.id for rb in g.rigid_bodies] == [1, 2, 3, 4, 5]
    assert [rb.tracking_valid for rb in g.rigid_bodies] == [True, True, False, True, True]
    for a, b in zip(g.rigid_bodies, f.rigid_bodies, strict=True):
        assert a.x == pytest.approx(b.x) and a.qz == pytest.approx(b.qz, abs=1e-7)
        assert a.mean_error == pytest.approx(b.mean_error, rel=1e-6)
    assert [(s.id, len(s.rigid_bodies)) for s in g.skeletons] == [(9, 2), (10, 0)]
    if version >= (4, 1):
        assert g.assets[0].id == 7 and len(g.assets[0].rigid_bodies) == 2
        assert g.assets[0].markers[0].params == 4
        assert (g.precision_timestamp_s, g.precision_timestamp_frac) == (1_700_000_000, 123456)
    else:
        assert g.assets == () and g.precision_timestamp_s == 0
    assert [m.id for m in g.labeled_markers] == [m.id for m in f.labeled_markers]
    assert g.labeled_markers[1].model_id == 1000 and g.labeled_markers[1].member_id == 12
    assert g.force_plates == f.force_plates and g.devices == f.devices
    assert (g.timecode, g.timecode_sub, g.timestamp_s) == (f.timecode, f.timecode_sub, f.timestamp_s)
    assert (g.stamp_camera_mid_exposure, g.stamp_data_received, g.stamp_transmit) == (
        f.stamp_camera_mid_exposure, f.stamp_data_received, f.stamp_transmit)
    assert g.models_changed and not g.recording
    # float32 on the wire: encoding the decoded frame again is byte-exact
    assert nn.encode(g, version) == d


@pytest.mark.parametrize("version", ALL_VERSIONS, ids=lambda v: f"{v[0]}.{v[1]}")
def test_model_definitions_round_trip(version):
    m = full_model_defs(version)
    d = nn.encode(m, version)
    g = nn.decode(d, version)
    assert nn.encode(g, version) == d
    assert g.rigid_body_ids() == {"cubesat": 1, "camera_support": 2}
    rb = g.datasets[2]
    assert rb.marker_positions == ((pytest.approx(0.05), 0.0, pytest.approx(0.1)),
                                   (pytest.approx(-0.05), 0.0, pytest.approx(0.1)))
    assert rb.marker_names == (("cubesat_1", "cubesat_2") if version >= (4, 0) else ())
    assert isinstance(g.datasets[5], nn.ForcePlateDescription) and g.datasets[5].channel_names == ("Fx", "Fy", "Fz")
    assert g.datasets[6].name == "nidaq" and g.datasets[7].name == "cam_1"
    assert g.datasets[8].markers[0].name == "m1"
    if version >= (4, 1):
        assert g.datasets[-1] == nn.UnknownDescription(42, b"\x01\x02\x03")


def test_unknown_dataset_needs_sizes():
    with pytest.raises(ProtocolError, match="4.1"):
        nn.encode(nn.ModelDefinitions((nn.UnknownDescription(42, b""),)), (4, 0))
    payload = struct.pack("<ii", 1, 42)
    with pytest.raises(ProtocolError, match="unknown dataset type"):
        nn.decode(struct.pack("<HH", 5, len(payload)) + payload, (3, 1))


def test_encode_refuses_what_the_wire_cannot_carry():
    with pytest.raises(ProtocolError, match="NUL"):
        nn.encode(nn.FrameOfData(1, marker_sets=(nn.MarkerSet("a\0b", ()),)))
    big = nn.FrameOfData(1, legacy_markers=((0.0, 0.0, 0.0),) * 6000)
    with pytest.raises(ProtocolError, match="exceeds"):
        nn.encode(big)
    with pytest.raises(ValueError, match="out of range"):
        nn.encode(nn.FrameOfData(2**40))
    with pytest.raises(ProtocolError, match="active labels"):
        nn.encode(nn.ModelDefinitions((nn.RigidBodyDescription("r", 1, -1, (0, 0, 0), ((0, 0, 0),), (1, 2)),)))
    with pytest.raises(TypeError):
        nn.encode("not a message")


def test_parse_version():
    assert nn.parse_version("4.1") == (4, 1)
    assert nn.parse_version((3, 0)) == (3, 0)
    assert nn.parse_version("3") == (3, 0)
    for bad in ("2.9", "4.2", "x.y", ""):
        with pytest.raises(ProtocolError, match="4.1"):
            nn.parse_version(bad)


# =========================================================================== hostile bytes


def test_hostile_counts_fail_fast_without_allocating():
    # 2^31 - 1 rigid bodies claimed in a 40-byte packet
    p = struct.pack("<i", 1) + struct.pack("<i", 0) + struct.pack("<i", 0) + struct.pack("<i", 2**31 - 1)
    with pytest.raises(ProtocolError, match="does not fit"):
        nn.decode(struct.pack("<HH", 7, len(p)) + p, (3, 1))
    # negative count
    p = struct.pack("<ii", 1, -5)
    with pytest.raises(ProtocolError):
        nn.decode(struct.pack("<HH", 7, len(p)) + p, (3, 1))
    # a 4.1 section size larger than the packet
    p = struct.pack("<iii", 1, 0, 10_000)
    with pytest.raises(ProtocolError, match="byte size"):
        nn.decode(struct.pack("<HH", 7, len(p)) + p, (4, 1))
    # a payload size larger than the datagram
    with pytest.raises(ProtocolError, match="truncated"):
        nn.decode(struct.pack("<HH", 7, 500) + b"\0" * 10)
    with pytest.raises(ProtocolError, match="unknown NatNet message id"):
        nn.decode(struct.pack("<HH", 55, 0))
    with pytest.raises(ProtocolError, match="expected NAT_FRAMEOFDATA"):
        nn.decode_frame(nn.encode(nn.KeepAlive()))


def _valid_datagrams():
    out = []
    for v in ALL_VERSIONS:
        out.append((nn.encode(full_frame(v), v), v))
        out.append((nn.encode(full_model_defs(v), v), v))
    out.append((nn.encode(nn.ServerInfo()), (4, 1)))
    out.append((nn.encode(nn.Connect()), (4, 1)))
    out.append((nn.encode(nn.EchoResponse(1, 2)), (4, 1)))
    return out


VALID = _valid_datagrams()


@pytest.mark.parametrize("datagram, version", VALID)
def test_every_truncation_raises_protocol_error(datagram, version):
    for n in range(len(datagram)):
        cut = datagram[:n]
        with pytest.raises(ProtocolError):
            nn.decode(cut, version)
        # the header still claiming the full size, the payload cut short
        if n > 4:
            hdr = struct.pack("<HH", datagram[0], n - 4)
            try:
                nn.decode(hdr + datagram[4:n], version)
            except ProtocolError:
                pass


def _decode_only_protocol_errors(data: bytes, version) -> None:
    try:
        nn.decode(data, version)
    except ProtocolError:
        pass
    if data[:2] == b"\x07\x00":
        try:
            nn.decode_frame(data, version)
        except ProtocolError:
            pass


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.binary(max_size=600), version=st.sampled_from(ALL_VERSIONS))
def test_arbitrary_bytes_raise_only_protocol_error(data, version):
    _decode_only_protocol_errors(data, version)


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(mid=st.sampled_from([0, 1, 3, 5, 7, 12, 13]), body=st.binary(max_size=400),
       version=st.sampled_from(ALL_VERSIONS))
def test_arbitrary_payloads_with_valid_headers_raise_only_protocol_error(mid, body, version):
    _decode_only_protocol_errors(struct.pack("<HH", mid, len(body)) + body, version)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=st.sampled_from(VALID), data=st.data())
def test_mutated_valid_datagrams_raise_only_protocol_error(case, data):
    datagram, version = case
    b = bytearray(datagram)
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(4, len(b) - 1))
        b[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(b)))
    _decode_only_protocol_errors(bytes(b[:cut]) if data.draw(st.booleans()) else bytes(b), version)
