"""NatNet codec: pack and parse OptiTrack NatNet messages (protocol 3.0, 3.1, 4.0, 4.1).

Pure functions over bytes, no sockets. Every datagram is a 4-byte header
(``uint16`` message id, ``uint16`` payload byte count, little endian) followed by
the payload. :func:`decode` turns one datagram into a message object,
:func:`encode` does the reverse; :func:`decode_frame` is the fast path for
``NAT_FRAMEOFDATA``.

Wire layout of a frame of data (all little endian; ``[4.1]`` marks what 4.1 adds)::

    int32 frame_number
    int32 n_marker_sets [4.1: int32 bytes]   {cstring name, int32 n, n * float32[3]}
    int32 n_legacy      [4.1: int32 bytes]   n * float32[3]
    int32 n_rigid       [4.1: int32 bytes]   n * {int32 id, float32[3] pos, float32[4] quat
                                                   xyzw, float32 mean_error, int16 params}
    int32 n_skeletons   [4.1: int32 bytes]   {int32 id, int32 n, n * rigid body}
    [4.1: int32 n_assets, int32 bytes        {int32 id, int32 n, n * rigid body,
                                              int32 m, m * asset marker}]
    int32 n_labeled     [4.1: int32 bytes]   n * {int32 id, float32[3], float32 size,
                                                   int16 params, float32 residual}
    int32 n_plates      [4.1: int32 bytes]   {int32 id, int32 n_ch, n_ch * {int32 n, n * f32}}
    int32 n_devices     [4.1: int32 bytes]   same layout as force plates
    uint32 timecode, uint32 timecode_sub, float64 timestamp_s,
    uint64 camera_mid_exposure, uint64 data_received, uint64 transmit   (ticks)
    [4.1: uint32 precision_timestamp_s, uint32 precision_timestamp_frac]
    int16 params (0x01 recording, 0x02 tracked models changed)

Rigid body ``params`` bit 0 is "tracking valid". Labeled marker ids encode
``model_id << 16 | member_id``. The 4.1 byte counts cover the items that follow
them; the parser bounds each section by its count and uses the size to check it.

A model-definition message (``NAT_MODELDEF``) is ``int32 n`` datasets, each
``int32 type`` [4.1: ``int32 bytes``] then the description (marker set 0, rigid
body 1, skeleton 2, force plate 3, device 4, camera 5, asset 6). Rigid-body
descriptions carry marker offsets and active labels (3.0+) and marker names (4.0+).

``NAT_SERVERINFO`` is ``char[256]`` app name, ``uint8[4]`` app version,
``uint8[4]`` NatNet version, then ``uint64`` high-resolution clock frequency,
``uint16`` data port, ``bool`` multicast and ``uint8[4]`` multicast group.
``NAT_CONNECT`` carries the client's sender block and the connection options
(``bool`` subscribed-only, ``uint8[4]`` requested bitstream version).
``NAT_ECHOREQUEST`` carries a ``uint64`` token; ``NAT_ECHORESPONSE`` the token and
the server's high-resolution clock (ticks) when it received the request.

Parsers trust no count or length field: every count is checked against the bytes
actually present before anything is allocated, and any malformed, truncated or
inconsistent input raises :class:`~rigcore.errors.ProtocolError` (never another
exception type).

References
----------
OptiTrack NatNet SDK 4.1: ``NatNetTypes.h`` (message ids, structures),
``PacketClient.cpp`` (direct depacketization, per-version conditions) and the
Python sample ``NatNetClient.py``. Where the two samples disagree (the Python
sample reads the precision timestamp from 4.0 on), this codec follows
``PacketClient.cpp``: precision timestamps from 4.1 on.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import NamedTuple

from rigcore.errors import ProtocolError

# =========================================================================== ids and versions

NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_DISCONNECTBYTIMEOUT = 11
NAT_ECHOREQUEST = 12
NAT_ECHORESPONSE = 13
NAT_DISCOVERY = 14
NAT_UNRECOGNIZED_REQUEST = 100

MESSAGE_NAMES = {
    NAT_CONNECT: "NAT_CONNECT",
    NAT_SERVERINFO: "NAT_SERVERINFO",
    NAT_REQUEST: "NAT_REQUEST",
    NAT_RESPONSE: "NAT_RESPONSE",
    NAT_REQUEST_MODELDEF: "NAT_REQUEST_MODELDEF",
    NAT_MODELDEF: "NAT_MODELDEF",
    NAT_REQUEST_FRAMEOFDATA: "NAT_REQUEST_FRAMEOFDATA",
    NAT_FRAMEOFDATA: "NAT_FRAMEOFDATA",
    NAT_MESSAGESTRING: "NAT_MESSAGESTRING",
    NAT_DISCONNECT: "NAT_DISCONNECT",
    NAT_KEEPALIVE: "NAT_KEEPALIVE",
    NAT_DISCONNECTBYTIMEOUT: "NAT_DISCONNECTBYTIMEOUT",
    NAT_ECHOREQUEST: "NAT_ECHOREQUEST",
    NAT_ECHORESPONSE: "NAT_ECHORESPONSE",
    NAT_DISCOVERY: "NAT_DISCOVERY",
    NAT_UNRECOGNIZED_REQUEST: "NAT_UNRECOGNIZED_REQUEST",
}

Version = tuple[int, int]
SUPPORTED_VERSIONS: tuple[Version, ...] = ((3, 0), (3, 1), (4, 0), (4, 1))
MAX_NAME_LENGTH = 256
MAX_PAYLOAD = 0xFFFF  # the header's payload count is a uint16

# dataset types of NAT_MODELDEF
DATASET_MARKER_SET = 0
DATASET_RIGID_BODY = 1
DATASET_SKELETON = 2
DATASET_FORCE_PLATE = 3
DATASET_DEVICE = 4
DATASET_CAMERA = 5
DATASET_ASSET = 6

# flag bits
RIGID_BODY_TRACKING_VALID = 0x01
FRAME_RECORDING = 0x01
FRAME_MODELS_CHANGED = 0x02
MARKER_OCCLUDED = 0x01
MARKER_POINT_CLOUD_SOLVED = 0x02
MARKER_MODEL_SOLVED = 0x04
MARKER_HAS_MODEL = 0x08
MARKER_UNLABELED = 0x10
MARKER_ACTIVE = 0x20


def parse_version(text: str | Version) -> Version:
    """``"4.1"`` (or ``(4, 1)``) -> ``(4, 1)``; raises ProtocolError for an unsupported version."""
    if isinstance(text, tuple):
        v = (int(text[0]), int(text[1]))
    else:
        parts = str(text).strip().split(".")
        try:
            v = (int(parts[0]), int(parts[1]) if len(parts) > 1 else 0)
        except ValueError:
            raise ProtocolError(
                f"NatNet version {text!r} is not of the form MAJOR.MINOR; "
                f"use one of {format_versions()}"
            ) from None
    if v not in SUPPORTED_VERSIONS:
        raise ProtocolError(
            f"NatNet version {v[0]}.{v[1]} is not supported; use one of {format_versions()}"
        )
    return v


def format_versions() -> str:
    return ", ".join(f"{a}.{b}" for a, b in SUPPORTED_VERSIONS)


# =========================================================================== messages


class RigidBody(NamedTuple):
    """One rigid body of a frame: position in metres, quaternion (x, y, z, w)."""

    id: int
    x: float
    y: float
    z: float
    qx: float
    qy: float
    qz: float
    qw: float
    mean_error: float  # mean marker error, metres
    params: int

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & RIGID_BODY_TRACKING_VALID)


class MarkerSet(NamedTuple):
    name: str
    markers: tuple[tuple[float, float, float], ...]


class Skeleton(NamedTuple):
    id: int
    rigid_bodies: tuple[RigidBody, ...]


class LabeledMarker(NamedTuple):
    """A labeled marker: ``id = model_id << 16 | member_id``; metres."""

    id: int
    x: float
    y: float
    z: float
    size: float
    params: int
    residual: float

    @property
    def model_id(self) -> int:
        return (self.id >> 16) & 0xFFFF

    @property
    def member_id(self) -> int:
        return self.id & 0xFFFF

    @property
    def occluded(self) -> bool:
        return bool(self.params & MARKER_OCCLUDED)


AssetMarker = LabeledMarker  # an asset's markers have the labeled-marker layout


class Asset(NamedTuple):
    id: int
    rigid_bodies: tuple[RigidBody, ...]
    markers: tuple[LabeledMarker, ...]


class AnalogDevice(NamedTuple):
    """A force plate or a peripheral device: per channel, the sub-frame samples."""

    id: int
    channels: tuple[tuple[float, ...], ...]


def marker_id(model_id: int, member_id: int) -> int:
    """The labeled-marker id of member ``member_id`` of model ``model_id``."""
    v = ((int(model_id) & 0xFFFF) << 16) | (int(member_id) & 0xFFFF)
    return v - (1 << 32) if v >= (1 << 31) else v


@dataclass(slots=True)
class FrameOfData:
    """One ``NAT_FRAMEOFDATA``. Positions in metres; stamps in server clock ticks."""

    frame_number: int
    marker_sets: tuple[MarkerSet, ...] = ()
    legacy_markers: tuple[tuple[float, float, float], ...] = ()
    rigid_bodies: tuple[RigidBody, ...] = ()
    skeletons: tuple[Skeleton, ...] = ()
    assets: tuple[Asset, ...] = ()  # sent from 4.1 on
    labeled_markers: tuple[LabeledMarker, ...] = ()
    force_plates: tuple[AnalogDevice, ...] = ()
    devices: tuple[AnalogDevice, ...] = ()
    timecode: int = 0
    timecode_sub: int = 0
    timestamp_s: float = 0.0  # server software time since it started, s
    stamp_camera_mid_exposure: int = 0
    stamp_data_received: int = 0
    stamp_transmit: int = 0
    precision_timestamp_s: int = 0  # sent from 4.1 on (PTP seconds)
    precision_timestamp_frac: int = 0
    params: int = 0

    @property
    def recording(self) -> bool:
        return bool(self.params & FRAME_RECORDING)

    @property
    def models_changed(self) -> bool:
        return bool(self.params & FRAME_MODELS_CHANGED)


class MarkerSetDescription(NamedTuple):
    name: str
    marker_names: tuple[str, ...] = ()


class RigidBodyDescription(NamedTuple):
    """A rigid body's name, id, parent, pivot offset (m) and its markers (body frame, m)."""

    name: str
    id: int
    parent_id: int = -1
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    marker_positions: tuple[tuple[float, float, float], ...] = ()  # 3.0+
    marker_active_labels: tuple[int, ...] = ()  # 3.0+, one per marker
    marker_names: tuple[str, ...] = ()  # 4.0+, one per marker


class SkeletonDescription(NamedTuple):
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...] = ()


class ForcePlateDescription(NamedTuple):
    id: int
    serial: str
    width: float
    length: float
    origin: tuple[float, float, float]
    cal_matrix: tuple[float, ...]  # 12 x 12, row major
    corners: tuple[float, ...]  # 4 x 3
    plate_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


class DeviceDescription(NamedTuple):
    id: int
    name: str
    serial: str
    device_type: int
    channel_data_type: int
    channel_names: tuple[str, ...]


class CameraDescription(NamedTuple):
    name: str
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]  # x, y, z, w


class MarkerDescription(NamedTuple):
    name: str
    id: int
    position: tuple[float, float, float]
    size: float
    params: int


class AssetDescription(NamedTuple):
    name: str
    asset_type: int
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]
    markers: tuple[MarkerDescription, ...]


class UnknownDescription(NamedTuple):
    """A dataset of a type this codec does not know (4.1 only: skipped by its byte count)."""

    dataset_type: int
    raw: bytes


Description = (
    MarkerSetDescription | RigidBodyDescription | SkeletonDescription | ForcePlateDescription
    | DeviceDescription | CameraDescription | AssetDescription | UnknownDescription
)


@dataclass(frozen=True)
class ModelDefinitions:
    """``NAT_MODELDEF``: the datasets the server describes."""

    datasets: tuple[Description, ...] = ()

    def rigid_body_ids(self) -> dict[str, int]:
        """Name -> id of every described rigid body."""
        return {d.name: d.id for d in self.datasets if isinstance(d, RigidBodyDescription)}


@dataclass(frozen=True)
class ServerInfo:
    """``NAT_SERVERINFO``. The connection fields are absent (None) from old servers."""

    app_name: str = "Motive"
    app_version: tuple[int, int, int, int] = (3, 1, 0, 0)
    natnet_version: tuple[int, int, int, int] = (4, 1, 0, 0)
    clock_frequency_hz: int | None = 10_000_000
    data_port: int | None = 1511
    multicast: bool | None = False
    multicast_group: str | None = "239.255.42.99"

    @property
    def version(self) -> Version:
        return (self.natnet_version[0], self.natnet_version[1])


@dataclass(frozen=True)
class Connect:
    """``NAT_CONNECT``: the client's sender block and connection options."""

    app_name: str = "labrig"
    app_version: tuple[int, int, int, int] = (0, 0, 0, 0)
    natnet_version: tuple[int, int, int, int] = (4, 1, 0, 0)
    subscribed_only: bool = False
    requested_version: tuple[int, int, int, int] | None = None  # None: server's choice


@dataclass(frozen=True)
class Request:
    """``NAT_REQUEST``: a command string (``"Bitstream,4.1"``, ``"TimelinePlay"``...)."""

    command: str


@dataclass(frozen=True)
class Response:
    """``NAT_RESPONSE``: an int32 result code, or a string."""

    value: int | str


@dataclass(frozen=True)
class MessageString:
    text: str


@dataclass(frozen=True)
class RequestModelDef:
    type_mask: int | None = None  # newer clients may send a uint32 mask of dataset types


@dataclass(frozen=True)
class RequestFrameOfData:
    pass


@dataclass(frozen=True)
class KeepAlive:
    pass


@dataclass(frozen=True)
class Disconnect:
    pass


@dataclass(frozen=True)
class UnrecognizedRequest:
    pass


@dataclass(frozen=True)
class EchoRequest:
    token: int  # uint64, echoed back (the client's send time, for instance)


@dataclass(frozen=True)
class EchoResponse:
    token: int
    server_ticks: int  # server high-resolution clock when it received the request


Message = (
    FrameOfData | ModelDefinitions | ServerInfo | Connect | Request | Response | MessageString
    | RequestModelDef | RequestFrameOfData | KeepAlive | Disconnect | UnrecognizedRequest
    | EchoRequest | EchoResponse
)

# =========================================================================== structs

_HDR = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_I16 = struct.Struct("<h")
_F32 = struct.Struct("<f")
_2I32 = struct.Struct("<ii")
_V3 = struct.Struct("<fff")
_V4 = struct.Struct("<ffff")
_RB = struct.Struct("<i8fh")  # id, pos, quat, mean error, params: 38 bytes
_LM = struct.Struct("<iffffhf")  # id, pos, size, params, residual: 26 bytes
_AM = _LM  # asset markers share the labeled-marker layout
_SUFFIX_3 = struct.Struct("<IIdQQQ")
_SUFFIX_41 = struct.Struct("<IIdQQQII")
_ECHO_RESP = struct.Struct("<QQ")
_RB_DESC = struct.Struct("<iifff")  # id, parent, offset
_FP_FIXED = struct.Struct("<ff3f")
_SRV_TAIL = struct.Struct("<QH?4B")


# =========================================================================== parsing helpers


def _fail(what: str, off: int, end: int) -> ProtocolError:
    return ProtocolError(
        f"malformed NatNet message: {what} (at byte {off} of {end}); the packet is corrupt, "
        "truncated or of another protocol version: check the configured NatNet version"
    )


def _count(buf: bytes, off: int, end: int, item_min: int, what: str) -> tuple[int, int]:
    """A non-negative int32 count whose items (each >= ``item_min`` bytes) fit in the bytes left."""
    if off + 4 > end:
        raise _fail(f"{what} count truncated", off, end)
    (n,) = _I32.unpack_from(buf, off)
    off += 4
    if n < 0 or n * item_min > end - off:
        raise _fail(f"{what} count {n} does not fit in the {end - off} bytes left", off, end)
    return n, off


def _section(buf: bytes, off: int, end: int, sized: bool, item_min: int,
             what: str) -> tuple[int, int, int]:
    """(count, offset of first item, end of section) of a frame section (4.1: with byte size)."""
    n, off = _count(buf, off, end, item_min, what)
    if not sized:
        return n, off, end
    if off + 4 > end:
        raise _fail(f"{what} byte size truncated", off, end)
    (size,) = _I32.unpack_from(buf, off)
    off += 4
    if size < 0 or size > end - off or n * item_min > size:
        raise _fail(f"{what} byte size {size} inconsistent with {n} items and {end - off} "
                    "bytes left", off, end)
    return n, off, off + size


def _end_section(off: int, sec_end: int, sized: bool, what: str) -> int:
    if sized and off != sec_end:
        raise _fail(f"{what} declared {sec_end - off} more bytes than its items use", off, sec_end)
    return off


def _cstring(buf: bytes, off: int, end: int, what: str) -> tuple[str, int]:
    z = buf.find(b"\0", off, end)
    if z < 0:
        raise _fail(f"{what}: string without terminator", off, end)
    return buf[off:z].decode("utf-8", "replace"), z + 1


def _need(off: int, n: int, end: int, what: str) -> None:
    if off + n > end:
        raise _fail(f"{what} truncated", off, end)


def _rigid_bodies(buf: bytes, off: int, n: int, end: int, what: str) -> tuple[tuple, int]:
    size = n * 38
    _need(off, size, end, what)
    rbs = tuple(map(RigidBody._make, _RB.iter_unpack(buf[off:off + size])))
    return rbs, off + size


def _analog(buf: bytes, off: int, end: int, sized: bool, what: str) -> tuple[tuple, int]:
    n, off, sec_end = _section(buf, off, end, sized, 8, what)
    out = []
    for _ in range(n):
        _need(off, 8, sec_end, what)
        dev_id, n_ch = _2I32.unpack_from(buf, off)
        off += 8
        if n_ch < 0 or n_ch * 4 > sec_end - off:
            raise _fail(f"{what} channel count {n_ch}", off, sec_end)
        chans = []
        for _c in range(n_ch):
            n_fr, off = _count(buf, off, sec_end, 4, f"{what} channel frame")
            chans.append(struct.unpack_from(f"<{n_fr}f", buf, off))
            off += 4 * n_fr
        out.append(AnalogDevice(dev_id, tuple(chans)))
    return tuple(out), _end_section(off, sec_end, sized, what)


def _frame(buf: bytes, off: int, end: int, v: Version) -> FrameOfData:
    sized = v >= (4, 1)
    _need(off, 4, end, "frame number")
    (frame_number,) = _I32.unpack_from(buf, off)
    off += 4

    # marker sets
    n, off, sec = _section(buf, off, end, sized, 5, "marker set")
    msets = []
    for _ in range(n):
        name, off = _cstring(buf, off, sec, "marker set name")
        m, off = _count(buf, off, sec, 12, "marker set marker")
        msets.append(MarkerSet(name, tuple(_V3.iter_unpack(buf[off:off + 12 * m]))))
        off += 12 * m
    off = _end_section(off, sec, sized, "marker sets")

    # legacy (unlabeled "other") markers
    n, off, sec = _section(buf, off, end, sized, 12, "legacy marker")
    legacy = tuple(_V3.iter_unpack(buf[off:off + 12 * n]))
    off = _end_section(off + 12 * n, sec, sized, "legacy markers")

    # rigid bodies
    n, off, sec = _section(buf, off, end, sized, 38, "rigid body")
    rbs, off = _rigid_bodies(buf, off, n, sec, "rigid bodies")
    off = _end_section(off, sec, sized, "rigid bodies")

    # skeletons
    n, off, sec = _section(buf, off, end, sized, 8, "skeleton")
    skels = []
    for _ in range(n):
        _need(off, 4, sec, "skeleton id")
        (sk_id,) = _I32.unpack_from(buf, off)
        m, off = _count(buf, off + 4, sec, 38, "skeleton rigid body")
        sk_rbs, off = _rigid_bodies(buf, off, m, sec, "skeleton rigid bodies")
        skels.append(Skeleton(sk_id, sk_rbs))
    off = _end_section(off, sec, sized, "skeletons")

    # assets (4.1)
    assets = []
    if sized:
        n, off, sec = _section(buf, off, end, sized, 12, "asset")
        for _ in range(n):
            _need(off, 4, sec, "asset id")
            (a_id,) = _I32.unpack_from(buf, off)
            m, off = _count(buf, off + 4, sec, 38, "asset rigid body")
            a_rbs, off = _rigid_bodies(buf, off, m, sec, "asset rigid bodies")
            k, off = _count(buf, off, sec, 26, "asset marker")
            a_mk = tuple(map(AssetMarker._make, _AM.iter_unpack(buf[off:off + 26 * k])))
            off += 26 * k
            assets.append(Asset(a_id, a_rbs, a_mk))
        off = _end_section(off, sec, sized, "assets")

    # labeled markers
    n, off, sec = _section(buf, off, end, sized, 26, "labeled marker")
    lms = tuple(map(LabeledMarker._make, _LM.iter_unpack(buf[off:off + 26 * n])))
    off = _end_section(off + 26 * n, sec, sized, "labeled markers")

    plates, off = _analog(buf, off, end, sized, "force plate")
    devices, off = _analog(buf, off, end, sized, "device")

    suffix = _SUFFIX_41 if sized else _SUFFIX_3
    _need(off, suffix.size + 2, end, "frame suffix")
    vals = suffix.unpack_from(buf, off)
    off += suffix.size
    (params,) = _I16.unpack_from(buf, off)
    off += 2
    if off != end:
        raise _fail(f"{end - off} bytes after the frame suffix", off, end)
    prec_s, prec_frac = (vals[6], vals[7]) if sized else (0, 0)
    return FrameOfData(
        frame_number, tuple(msets), legacy, rbs, tuple(skels), tuple(assets), lms, plates,
        devices, vals[0], vals[1], vals[2], vals[3], vals[4], vals[5], prec_s, prec_frac, params,
    )


def _rb_desc(buf: bytes, off: int, end: int, v: Version) -> tuple[RigidBodyDescription, int]:
    name, off = _cstring(buf, off, end, "rigid body name")
    _need(off, 20, end, "rigid body description")
    rb_id, parent, ox, oy, oz = _RB_DESC.unpack_from(buf, off)
    off += 20
    m, off = _count(buf, off, end, 16, "rigid body description marker")
    pos = tuple(_V3.iter_unpack(buf[off:off + 12 * m]))
    off += 12 * m
    labels = struct.unpack_from(f"<{m}i", buf, off)
    off += 4 * m
    names: tuple[str, ...] = ()
    if v >= (4, 0):
        nl = []
        for _ in range(m):
            s, off = _cstring(buf, off, end, "rigid body marker name")
            nl.append(s)
        names = tuple(nl)
    return RigidBodyDescription(name, rb_id, parent, (ox, oy, oz), pos, labels, names), off


def _names(buf: bytes, off: int, end: int, what: str) -> tuple[tuple[str, ...], int]:
    n, off = _count(buf, off, end, 1, what)
    out = []
    for _ in range(n):
        s, off = _cstring(buf, off, end, what)
        out.append(s)
    return tuple(out), off


def _description(buf: bytes, off: int, end: int, kind: int,
                 v: Version) -> tuple[Description | None, int]:
    if kind == DATASET_MARKER_SET:
        name, off = _cstring(buf, off, end, "marker set name")
        names, off = _names(buf, off, end, "marker set marker name")
        return MarkerSetDescription(name, names), off
    if kind == DATASET_RIGID_BODY:
        return _rb_desc(buf, off, end, v)
    if kind == DATASET_SKELETON:
        name, off = _cstring(buf, off, end, "skeleton name")
        _need(off, 4, end, "skeleton id")
        (sk_id,) = _I32.unpack_from(buf, off)
        n, off = _count(buf, off + 4, end, 25, "skeleton bone")
        bones = []
        for _ in range(n):
            b, off = _rb_desc(buf, off, end, v)
            bones.append(b)
        return SkeletonDescription(name, sk_id, tuple(bones)), off
    if kind == DATASET_FORCE_PLATE:
        _need(off, 4, end, "force plate id")
        (fp_id,) = _I32.unpack_from(buf, off)
        serial, off = _cstring(buf, off + 4, end, "force plate serial")
        _need(off, 20 + 4 * 144 + 4 * 12 + 8, end, "force plate description")
        w, ln, x, y, z = _FP_FIXED.unpack_from(buf, off)
        off += 20
        cal = struct.unpack_from("<144f", buf, off)
        off += 4 * 144
        corners = struct.unpack_from("<12f", buf, off)
        off += 4 * 12
        ptype, ctype = _2I32.unpack_from(buf, off)
        names, off = _names(buf, off + 8, end, "force plate channel name")
        return ForcePlateDescription(fp_id, serial, w, ln, (x, y, z), cal, corners, ptype,
                                     ctype, names), off
    if kind == DATASET_DEVICE:
        _need(off, 4, end, "device id")
        (d_id,) = _I32.unpack_from(buf, off)
        name, off = _cstring(buf, off + 4, end, "device name")
        serial, off = _cstring(buf, off, end, "device serial")
        _need(off, 8, end, "device description")
        dtype, ctype = _2I32.unpack_from(buf, off)
        names, off = _names(buf, off + 8, end, "device channel name")
        return DeviceDescription(d_id, name, serial, dtype, ctype, names), off
    if kind == DATASET_CAMERA:
        name, off = _cstring(buf, off, end, "camera name")
        _need(off, 28, end, "camera description")
        pos = _V3.unpack_from(buf, off)
        ori = _V4.unpack_from(buf, off + 12)
        return CameraDescription(name, pos, ori), off + 28
    if kind == DATASET_ASSET:
        name, off = _cstring(buf, off, end, "asset name")
        _need(off, 8, end, "asset description")
        a_type, a_id = _2I32.unpack_from(buf, off)
        n, off = _count(buf, off + 8, end, 25, "asset rigid body")
        rbs = []
        for _ in range(n):
            b, off = _rb_desc(buf, off, end, v)
            rbs.append(b)
        m, off = _count(buf, off, end, 23, "asset marker")
        mks = []
        for _ in range(m):
            mname, off = _cstring(buf, off, end, "asset marker name")
            _need(off, 22, end, "asset marker description")
            mk_id, px, py, pz, size = struct.unpack_from("<iffff", buf, off)
            (mparams,) = _I16.unpack_from(buf, off + 20)
            off += 22
            mks.append(MarkerDescription(mname, mk_id, (px, py, pz), size, mparams))
        return AssetDescription(name, a_type, a_id, tuple(rbs), tuple(mks)), off
    return None, off


def _model_defs(buf: bytes, off: int, end: int, v: Version) -> ModelDefinitions:
    sized = v >= (4, 1)
    n, off = _count(buf, off, end, 8 if sized else 4, "dataset")
    out: list[Description] = []
    for _ in range(n):
        _need(off, 4, end, "dataset type")
        (kind,) = _I32.unpack_from(buf, off)
        off += 4
        ds_end = end
        if sized:
            _need(off, 4, end, "dataset byte size")
            (size,) = _I32.unpack_from(buf, off)
            off += 4
            if size < 0 or size > end - off:
                raise _fail(f"dataset byte size {size}", off, end)
            ds_end = off + size
        d, new_off = _description(buf, off, ds_end, kind, v)
        if d is None:
            if not sized:
                raise _fail(f"unknown dataset type {kind} (cannot be skipped before 4.1)",
                            off, end)
            d, new_off = UnknownDescription(kind, bytes(buf[off:ds_end])), ds_end
        if sized and new_off != ds_end:
            raise _fail(f"dataset of type {kind} declared {ds_end - off} bytes, used "
                        f"{new_off - off}", new_off, ds_end)
        out.append(d)
        off = new_off
    if off != end:
        raise _fail(f"{end - off} bytes after the last dataset", off, end)
    return ModelDefinitions(tuple(out))


def _fixed_name(buf: bytes, off: int, n: int) -> str:
    raw = bytes(buf[off:off + n])
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def _server_info(buf: bytes, off: int, end: int) -> ServerInfo:
    _need(off, 264, end, "server info")
    name = _fixed_name(buf, off, 256)
    app_v = tuple(buf[off + 256:off + 260])
    nn_v = tuple(buf[off + 260:off + 264])
    off += 264
    if end - off >= _SRV_TAIL.size:
        freq, port, mc, a, b, c, d = _SRV_TAIL.unpack_from(buf, off)
        return ServerInfo(name, app_v, nn_v, freq, port, mc, f"{a}.{b}.{c}.{d}")
    return ServerInfo(name, app_v, nn_v, None, None, None, None)


def _connect(buf: bytes, off: int, end: int) -> Connect:
    n = end - off
    if n < 264:
        # old clients send just a NUL-terminated "Ping"
        name = bytes(buf[off:end]).split(b"\0", 1)[0].decode("utf-8", "replace")
        return Connect(name, (0, 0, 0, 0), (0, 0, 0, 0), False, None)
    name = _fixed_name(buf, off, 256)
    app_v = tuple(buf[off + 256:off + 260])
    nn_v = tuple(buf[off + 260:off + 264])
    sub = False
    req = None
    if n >= 269:
        sub = buf[off + 264] != 0
        rv = tuple(buf[off + 265:off + 269])
        req = rv if any(rv) else None
    return Connect(name, app_v, nn_v, sub, req)


def _text(buf: bytes, off: int, end: int) -> str:
    return bytes(buf[off:end]).split(b"\0", 1)[0].decode("utf-8", "replace")


def decode_header(datagram: bytes) -> tuple[int, int]:
    """(message id, payload byte count) of a datagram, checked against its length."""
    if len(datagram) < 4:
        raise ProtocolError(
            f"NatNet datagram of {len(datagram)} bytes is shorter than its 4-byte header; "
            "the packet is truncated"
        )
    mid, size = _HDR.unpack_from(datagram, 0)
    if size > len(datagram) - 4:
        raise ProtocolError(
            f"NatNet {MESSAGE_NAMES.get(mid, f'message {mid}')} declares {size} payload bytes "
            f"but the datagram holds {len(datagram) - 4}: the packet is truncated"
        )
    return mid, size


def decode_frame(datagram: bytes, version: Version = (4, 1)) -> FrameOfData:
    """Parse a ``NAT_FRAMEOFDATA`` datagram (fast path). Raises ProtocolError only."""
    if not isinstance(datagram, bytes):
        datagram = bytes(datagram)
    mid, size = decode_header(datagram)
    if mid != NAT_FRAMEOFDATA:
        raise ProtocolError(f"expected NAT_FRAMEOFDATA, got message id {mid}")
    try:
        return _frame(datagram, 4, 4 + size, version)
    except ProtocolError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError, MemoryError) as e:
        raise ProtocolError(f"malformed NatNet frame of data: {e}") from None


def decode(datagram: bytes, version: Version = (4, 1)) -> Message:
    """Parse one NatNet datagram into a message object.

    Parameters
    ----------
    datagram : the bytes of one UDP datagram (header included).
    version : the NatNet (major, minor) the stream uses (frames and model
        definitions depend on it).

    Raises
    ------
    ProtocolError : on anything malformed, truncated, inconsistent or unknown.
    """
    if not isinstance(datagram, bytes):
        datagram = bytes(datagram)
    mid, size = decode_header(datagram)
    end = 4 + size
    try:
        if mid == NAT_FRAMEOFDATA:
            return _frame(datagram, 4, end, version)
        if mid == NAT_MODELDEF:
            return _model_defs(datagram, 4, end, version)
        if mid == NAT_SERVERINFO:
            return _server_info(datagram, 4, end)
        if mid == NAT_ECHORESPONSE:
            _need(4, 16, end, "echo response")
            return EchoResponse(*_ECHO_RESP.unpack_from(datagram, 4))
        if mid == NAT_ECHOREQUEST:
            _need(4, 8, end, "echo request")
            return EchoRequest(_U64.unpack_from(datagram, 4)[0])
        if mid == NAT_RESPONSE:
            if size == 4:
                return Response(_I32.unpack_from(datagram, 4)[0])
            return Response(_text(datagram, 4, end))
        if mid == NAT_REQUEST:
            return Request(_text(datagram, 4, end))
        if mid == NAT_MESSAGESTRING:
            return MessageString(_text(datagram, 4, end))
        if mid == NAT_CONNECT:
            return _connect(datagram, 4, end)
        if mid == NAT_REQUEST_MODELDEF:
            return RequestModelDef(_U32.unpack_from(datagram, 4)[0] if size >= 4 else None)
        if mid == NAT_REQUEST_FRAMEOFDATA:
            return RequestFrameOfData()
        if mid == NAT_KEEPALIVE:
            return KeepAlive()
        if mid == NAT_DISCONNECT:
            return Disconnect()
        if mid == NAT_UNRECOGNIZED_REQUEST:
            return UnrecognizedRequest()
    except ProtocolError:
        raise
    except (struct.error, ValueError, IndexError, OverflowError, MemoryError) as e:
        raise ProtocolError(f"malformed NatNet {MESSAGE_NAMES.get(mid, mid)}: {e}") from None
    raise ProtocolError(f"unknown NatNet message id {mid} ({size} payload bytes)")


# =========================================================================== building


def _pack(mid: int, payload: bytes | bytearray) -> bytes:
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError(
            f"NatNet {MESSAGE_NAMES.get(mid, mid)} payload of {len(payload)} bytes exceeds the "
            f"{MAX_PAYLOAD}-byte limit of the header; send fewer bodies or markers"
        )
    return _HDR.pack(mid, len(payload)) + bytes(payload)


def _put_section(out: bytearray, n: int, items: bytes | bytearray, sized: bool) -> None:
    out += _I32.pack(n)
    if sized:
        out += _I32.pack(len(items))
    out += items


def _cstr(s: str) -> bytes:
    b = s.encode("utf-8")
    if b"\0" in b:
        raise ProtocolError(f"name {s!r} contains a NUL byte, which NatNet cannot carry")
    return b + b"\0"


def _rb_bytes(rbs: tuple[RigidBody, ...] | list) -> bytes:
    return b"".join(_RB.pack(*rb) for rb in rbs)


def _v3_bytes(pts) -> bytes:
    return b"".join(_V3.pack(*p) for p in pts)


def _analog_bytes(devs) -> bytes:
    out = bytearray()
    for d in devs:
        out += _2I32.pack(d.id, len(d.channels))
        for ch in d.channels:
            out += _I32.pack(len(ch)) + struct.pack(f"<{len(ch)}f", *ch)
    return bytes(out)


def _frame_payload(f: FrameOfData, v: Version) -> bytearray:
    sized = v >= (4, 1)
    out = bytearray(_I32.pack(f.frame_number))
    ms = b"".join(_cstr(m.name) + _I32.pack(len(m.markers)) + _v3_bytes(m.markers)
                  for m in f.marker_sets)
    _put_section(out, len(f.marker_sets), ms, sized)
    _put_section(out, len(f.legacy_markers), _v3_bytes(f.legacy_markers), sized)
    _put_section(out, len(f.rigid_bodies), _rb_bytes(f.rigid_bodies), sized)
    sk = b"".join(_2I32.pack(s.id, len(s.rigid_bodies)) + _rb_bytes(s.rigid_bodies)
                  for s in f.skeletons)
    _put_section(out, len(f.skeletons), sk, sized)
    if sized:
        a = b"".join(
            _2I32.pack(x.id, len(x.rigid_bodies)) + _rb_bytes(x.rigid_bodies)
            + _I32.pack(len(x.markers)) + b"".join(_AM.pack(*m) for m in x.markers)
            for x in f.assets
        )
        _put_section(out, len(f.assets), a, sized)
    _put_section(out, len(f.labeled_markers),
                 b"".join(_LM.pack(*m) for m in f.labeled_markers), sized)
    _put_section(out, len(f.force_plates), _analog_bytes(f.force_plates), sized)
    _put_section(out, len(f.devices), _analog_bytes(f.devices), sized)
    if sized:
        out += _SUFFIX_41.pack(f.timecode, f.timecode_sub, f.timestamp_s,
                               f.stamp_camera_mid_exposure, f.stamp_data_received,
                               f.stamp_transmit, f.precision_timestamp_s,
                               f.precision_timestamp_frac)
    else:
        out += _SUFFIX_3.pack(f.timecode, f.timecode_sub, f.timestamp_s,
                              f.stamp_camera_mid_exposure, f.stamp_data_received,
                              f.stamp_transmit)
    out += _I16.pack(f.params)
    return out


def _rb_desc_bytes(d: RigidBodyDescription, v: Version) -> bytes:
    m = len(d.marker_positions)
    labels = tuple(d.marker_active_labels) or (0,) * m
    if len(labels) != m:
        raise ProtocolError(f"rigid body {d.name!r}: {m} markers but {len(labels)} active labels")
    out = bytearray(_cstr(d.name))
    out += _RB_DESC.pack(d.id, d.parent_id, *d.offset)
    out += _I32.pack(m) + _v3_bytes(d.marker_positions) + struct.pack(f"<{m}i", *labels)
    if v >= (4, 0):
        names = tuple(d.marker_names) or ("",) * m
        if len(names) != m:
            raise ProtocolError(f"rigid body {d.name!r}: {m} markers but {len(names)} names")
        out += b"".join(_cstr(s) for s in names)
    return bytes(out)


def _names_bytes(names) -> bytes:
    return _I32.pack(len(names)) + b"".join(_cstr(s) for s in names)


def _desc_bytes(d: Description, v: Version) -> tuple[int, bytes]:
    if isinstance(d, MarkerSetDescription):
        return DATASET_MARKER_SET, _cstr(d.name) + _names_bytes(d.marker_names)
    if isinstance(d, RigidBodyDescription):
        return DATASET_RIGID_BODY, _rb_desc_bytes(d, v)
    if isinstance(d, SkeletonDescription):
        return DATASET_SKELETON, (_cstr(d.name) + _2I32.pack(d.id, len(d.rigid_bodies))
                                  + b"".join(_rb_desc_bytes(b, v) for b in d.rigid_bodies))
    if isinstance(d, ForcePlateDescription):
        if len(d.cal_matrix) != 144 or len(d.corners) != 12:
            raise ProtocolError("force plate description needs 144 calibration and 12 corner values")
        return DATASET_FORCE_PLATE, (
            _I32.pack(d.id) + _cstr(d.serial) + _FP_FIXED.pack(d.width, d.length, *d.origin)
            + struct.pack("<144f", *d.cal_matrix) + struct.pack("<12f", *d.corners)
            + _2I32.pack(d.plate_type, d.channel_data_type) + _names_bytes(d.channel_names)
        )
    if isinstance(d, DeviceDescription):
        return DATASET_DEVICE, (
            _I32.pack(d.id) + _cstr(d.name) + _cstr(d.serial)
            + _2I32.pack(d.device_type, d.channel_data_type) + _names_bytes(d.channel_names)
        )
    if isinstance(d, CameraDescription):
        return DATASET_CAMERA, _cstr(d.name) + _V3.pack(*d.position) + _V4.pack(*d.orientation)
    if isinstance(d, AssetDescription):
        out = bytearray(_cstr(d.name) + _2I32.pack(d.asset_type, d.id))
        out += _I32.pack(len(d.rigid_bodies)) + b"".join(_rb_desc_bytes(b, v)
                                                         for b in d.rigid_bodies)
        out += _I32.pack(len(d.markers))
        for m in d.markers:
            out += _cstr(m.name) + struct.pack("<iffff", m.id, *m.position, m.size)
            out += _I16.pack(m.params)
        return DATASET_ASSET, bytes(out)
    if isinstance(d, UnknownDescription):
        if v < (4, 1):
            raise ProtocolError(f"unknown dataset type {d.dataset_type} needs NatNet 4.1")
        return d.dataset_type, bytes(d.raw)
    raise TypeError(f"not a NatNet description: {type(d).__name__}")


def _version4(v) -> bytes:
    t = tuple(int(x) for x in v)
    if len(t) != 4 or not all(0 <= x <= 255 for x in t):
        raise ProtocolError(f"a NatNet version is 4 bytes, got {v!r}")
    return bytes(t)


def _fixed(s: str, n: int = MAX_NAME_LENGTH) -> bytes:
    b = s.encode("utf-8")[: n - 1]
    return b + b"\0" * (n - len(b))


def encode(msg: Message, version: Version = (4, 1)) -> bytes:
    """The datagram of a message (header included) in NatNet ``version``.

    Raises ProtocolError when the message cannot be represented (payload over
    64 KiB, a name with a NUL, inconsistent marker lists), ValueError for a
    field out of its wire range, TypeError for a non-message.
    """
    try:
        return _encode(msg, version)
    except struct.error as e:
        raise ValueError(f"cannot encode {type(msg).__name__}: a field is out of range ({e})") from None


def _encode(msg: Message, version: Version) -> bytes:
    if isinstance(msg, FrameOfData):
        return _pack(NAT_FRAMEOFDATA, _frame_payload(msg, version))
    if isinstance(msg, ModelDefinitions):
        out = bytearray(_I32.pack(len(msg.datasets)))
        for d in msg.datasets:
            kind, body = _desc_bytes(d, version)
            out += _I32.pack(kind)
            if version >= (4, 1):
                out += _I32.pack(len(body))
            out += body
        return _pack(NAT_MODELDEF, out)
    if isinstance(msg, ServerInfo):
        body = _fixed(msg.app_name) + _version4(msg.app_version) + _version4(msg.natnet_version)
        if msg.clock_frequency_hz is not None:
            grp = [int(x) for x in (msg.multicast_group or "0.0.0.0").split(".")]
            body += _SRV_TAIL.pack(int(msg.clock_frequency_hz), int(msg.data_port or 0),
                                   bool(msg.multicast), *grp)
        return _pack(NAT_SERVERINFO, body)
    if isinstance(msg, Connect):
        body = _fixed(msg.app_name) + _version4(msg.app_version) + _version4(msg.natnet_version)
        body += bytes([1 if msg.subscribed_only else 0])
        body += _version4(msg.requested_version or (0, 0, 0, 0)) + b"\0"
        return _pack(NAT_CONNECT, body)
    if isinstance(msg, Request):
        return _pack(NAT_REQUEST, _cstr(msg.command))
    if isinstance(msg, Response):
        if isinstance(msg.value, int):
            return _pack(NAT_RESPONSE, _I32.pack(msg.value))
        return _pack(NAT_RESPONSE, _cstr(msg.value))
    if isinstance(msg, MessageString):
        return _pack(NAT_MESSAGESTRING, _cstr(msg.text))
    if isinstance(msg, EchoRequest):
        return _pack(NAT_ECHOREQUEST, _U64.pack(msg.token))
    if isinstance(msg, EchoResponse):
        return _pack(NAT_ECHORESPONSE, _ECHO_RESP.pack(msg.token, msg.server_ticks))
    if isinstance(msg, RequestModelDef):
        return _pack(NAT_REQUEST_MODELDEF,
                     b"" if msg.type_mask is None else _U32.pack(msg.type_mask))
    simple = {RequestFrameOfData: NAT_REQUEST_FRAMEOFDATA, KeepAlive: NAT_KEEPALIVE,
              Disconnect: NAT_DISCONNECT, UnrecognizedRequest: NAT_UNRECOGNIZED_REQUEST}
    for cls, mid in simple.items():
        if isinstance(msg, cls):
            return _pack(mid, b"")
    raise TypeError(f"not a NatNet message: {type(msg).__name__}")

