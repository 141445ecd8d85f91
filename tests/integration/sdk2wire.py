"""sdk2wire: an independent Python encoder/decoder for takefill's wire formats (protocol.md).

Written from protocol.md, not generated from the C code, so integration tests and the fuzz
seed generator check the C codec against a second implementation. Standard library only.
Everything is little-endian. A missing marker is None here and x = y = z = XEMPTY on the wire.

Constants
    packet types HELLO_WORLD ... UNRECOGNIZED_COMMAND (SDK2), SUBSCRIBE, HEARTBEAT, ERROR,
    DEFS_CHANGED, PATCH (takefill); TYPE_NAMES; tags TAG_ENCODER, TAG_RECORDING,
    TAG_ZOOMFOCUS, TAG_TIMECODE, TAG_HOST_TS, TAG_MARKER_FLAGS, TAG_SOURCE; marker flags
    MF_MISSING, MF_SOLO, MF_INTERP, MF_PREDICTED; XEMPTY, TKFL_MAGIC, TKFL_VERSION,
    TKFL_HDR, TKFL_DEFAULT_MAX, SDK2_MAX_PAYLOAD, MAX_BODIES, MAX_MARKERS, NAME_MAX.

TKFL framing (framing 1)
    pack_header(type, length, seq) -> 16 bytes
    unpack_header(data) -> (type, length, seq)          WireError on bad magic/version
    pack_msg(type, payload=b"", seq=0) -> header + payload
    Reader(sock, max_payload=TKFL_DEFAULT_MAX).read_msg() -> (type, seq, payload) or None at
        a clean EOF (WireError on EOF inside a message or on a bad header)
    split_msgs(data) -> list of (type, seq, payload) from a byte string of whole messages

SDK2 datagrams (framing 2)
    pack_dgram(type, payload=b"") -> bytes;  unpack_dgram(data) -> (type, payload)

Payloads
    pack_me(name, version=(1, 0, 0, 0)) -> 132 bytes;  unpack_me(payload) -> (name, version)
    pack_bodydefs(bodies, analog=(), n_forceplates=0) where bodies = [(name, [marker names])]
        or [(name, markers, segments, dofs)] with segments = [(name, parent)], dofs = [names]
    unpack_bodydefs(payload) -> [(name, [marker names])]
    unpack_bodydefs_full(payload) -> {'bodies': [{'name', 'markers', 'segments', 'dofs'}],
        'analog': [names], 'n_forceplates': int}
    pack_frame(iframe, bodies, ...) -> FRAME_OF_DATA payload; bodies = [(name, [xyz|None])]
        (optionally (name, markers, segments, dofs)); keyword arguments listed on the function
    unpack_frame(payload) -> dict with 'iframe', 'bodies' [(name, [xyz|None])], 'segments',
        'dofs', 'unident', 'analog', 'forces', 'has_trailer', 'reserved', 'delay' (None if
        absent), 'tags' {tag: bytes}, 'tag_order', and decoded 'encoder', 'recording',
        'zoomfocus', 'timecode', 'host_ts', 'flags' (tag 102: per body list of ints), 'source'
    encode_tag(tag, value, n_bodies=None) / the pack_tag_* helpers: one tag's payload bytes
    pack_subscribe(channel, flags=0) / unpack_subscribe(payload) -> (channel, flags)
    pack_heartbeat(ns) / unpack_heartbeat(payload) -> ns
    pack_error(code, text) / unpack_error(payload) -> (code, text)
    pack_defs_changed(generation, bodydefs_payload) / unpack_defs_changed -> (gen, bodydefs)
    pack_patch(body, marker, first_iframe, points) with points = [((x,y,z)|None, flags)]
    unpack_patch(payload) -> {'body', 'marker', 'first_iframe', 'points': [(xyz|None, flags)]}
    pack_general_request(text) -> NUL-terminated ASCII

Every unpack_* raises WireError(message, offset) on malformed input, with the byte offset of
the offending field, the way the C decoders report it.
"""

from __future__ import annotations

import math
import socket
import struct

# ---------------------------------------------------------------- constants
HELLO_WORLD = 0
ARE_YOU_THERE = 1
HERE_I_AM = 2
COMMENT = 3
REQUEST_BODYDEFS = 10
BODYDEFS = 11
REQUEST_FRAME = 12
FRAME_OF_DATA = 13
GENERAL_REQUEST = 14
GENERAL_REPLY = 15
UNRECOGNIZED_REQUEST = 16
PUSH_BASEPOSITION = 17
UNRECOGNIZED_COMMAND = 0x5678
SUBSCRIBE = 0x0100
HEARTBEAT = 0x0102
ERROR = 0x0103
DEFS_CHANGED = 0x0104
PATCH = 0x0105

TYPE_NAMES = {
    HELLO_WORLD: "HELLO_WORLD", ARE_YOU_THERE: "ARE_YOU_THERE", HERE_I_AM: "HERE_I_AM",
    COMMENT: "COMMENT", REQUEST_BODYDEFS: "REQUEST_BODYDEFS", BODYDEFS: "BODYDEFS",
    REQUEST_FRAME: "REQUEST_FRAME", FRAME_OF_DATA: "FRAME_OF_DATA",
    GENERAL_REQUEST: "GENERAL_REQUEST", GENERAL_REPLY: "GENERAL_REPLY",
    UNRECOGNIZED_REQUEST: "UNRECOGNIZED_REQUEST", PUSH_BASEPOSITION: "PUSH_BASEPOSITION",
    UNRECOGNIZED_COMMAND: "UNRECOGNIZED_COMMAND", SUBSCRIBE: "SUBSCRIBE",
    HEARTBEAT: "HEARTBEAT", ERROR: "ERROR", DEFS_CHANGED: "DEFS_CHANGED", PATCH: "PATCH",
}

TAG_ENCODER = 11
TAG_RECORDING = 12
TAG_ZOOMFOCUS = 13
TAG_TIMECODE = 100
TAG_HOST_TS = 101
TAG_MARKER_FLAGS = 102
TAG_SOURCE = 103

MF_MISSING = 0x01
MF_SOLO = 0x02
MF_INTERP = 0x04
MF_PREDICTED = 0x08

XEMPTY = 9999999.0
TKFL_MAGIC = b"TKFL"
TKFL_VERSION = 1
TKFL_HDR = 16
TKFL_DEFAULT_MAX = 1 << 20
SDK2_HDR = 4
SDK2_MAX_PAYLOAD = 65503
MAX_BODIES = 100
MAX_MARKERS = 1000
NAME_MAX = 127          # bytes before the NUL in body, marker and sMe names
FILENAME_MAX = 255      # tag 12 file name

_HDR = struct.Struct("<4sHHII")
_I32 = struct.Struct("<i")
_U32 = struct.Struct("<I")
_XYZ = struct.Struct("<3f")
_XEMPTY3 = _XYZ.pack(XEMPTY, XEMPTY, XEMPTY)


class WireError(ValueError):
    """Malformed input; .offset is the byte offset of the offending field."""

    def __init__(self, message: str, offset: int = 0):
        super().__init__(f"{message} (offset {offset})")
        self.offset = offset


# ---------------------------------------------------------------- small helpers
def cstr(text: str | bytes, limit: int | None = None, what: str = "string") -> bytes:
    """NUL-terminated latin-1 string; limit = most bytes before the NUL."""
    raw = text if isinstance(text, bytes) else text.encode("latin-1")
    if b"\0" in raw:
        raise ValueError(f"{what} {text!r} contains a NUL byte")
    if limit is not None and len(raw) > limit:
        raise ValueError(f"{what} {text!r} is {len(raw)} bytes; the limit is {limit}")
    return raw + b"\0"


def f32(v: float) -> float:
    """Round to the nearest float32 (what the wire carries)."""
    return struct.unpack("<f", struct.pack("<f", v))[0]


def _pack_xyz(m) -> bytes:
    if m is None or any(math.isnan(c) for c in m):
        return _XEMPTY3
    return _XYZ.pack(*m)


def _unpack_xyz(buf: bytes, off: int):
    x, y, z = _XYZ.unpack_from(buf, off)
    if x == XEMPTY or math.isnan(x) or math.isnan(y) or math.isnan(z):
        return None
    return (x, y, z)


class _Cursor:
    """Bounds-checked reads over a payload; every failure names the field's offset."""

    def __init__(self, buf: bytes, off: int = 0, end: int | None = None):
        self.buf = buf
        self.off = off
        self.end = len(buf) if end is None else end

    def left(self) -> int:
        return self.end - self.off

    def take(self, n: int, what: str) -> bytes:
        if n > self.left():
            raise WireError(f"{what}: needs {n} bytes, {self.left()} left", self.off)
        b = self.buf[self.off:self.off + n]
        self.off += n
        return b

    def unpack(self, st: struct.Struct, what: str):
        if st.size > self.left():
            raise WireError(f"{what}: truncated", self.off)
        v = st.unpack_from(self.buf, self.off)
        self.off += st.size
        return v

    def i32(self, what: str) -> int:
        return self.unpack(_I32, what)[0]

    def count(self, what: str, unit: int, limit: int | None = None) -> int:
        """An int32 count of items of at least `unit` bytes each, checked before use."""
        at = self.off
        n = self.i32(what)
        if n < 0:
            raise WireError(f"{what} {n} is negative", at)
        if limit is not None and n > limit:
            raise WireError(f"{what} {n} is over the limit {limit}", at)
        if unit and n > self.left() // unit:
            raise WireError(f"{what} {n} does not fit the {self.left()} bytes left", at)
        return n

    def cstr(self, what: str, limit: int | None = NAME_MAX) -> str:
        at = self.off
        nul = self.buf.find(b"\0", self.off, self.end)
        if nul < 0:
            if limit is not None and self.left() > limit:
                raise WireError(f"{what} longer than {limit} bytes", at)
            raise WireError(f"{what} not terminated inside the payload", at)
        if limit is not None and nul - at > limit:
            raise WireError(f"{what} is {nul - at} bytes; the limit is {limit}", at)
        self.off = nul + 1
        return self.buf[at:nul].decode("latin-1")


# ---------------------------------------------------------------- TKFL framing
def pack_header(ptype: int, length: int, seq: int = 0) -> bytes:
    """The 16-byte TKFL header: magic, version 1, type, payload length, sequence."""
    return _HDR.pack(TKFL_MAGIC, TKFL_VERSION, ptype, length, seq & 0xFFFFFFFF)


def unpack_header(data: bytes) -> tuple[int, int, int]:
    """(type, length, seq) from the first 16 bytes; WireError on bad magic or version."""
    if len(data) < TKFL_HDR:
        raise WireError("TKFL header truncated", len(data))
    magic, version, ptype, length, seq = _HDR.unpack_from(data)
    if magic != TKFL_MAGIC:
        raise WireError(f"bad magic {magic!r}", 0)
    if version != TKFL_VERSION:
        raise WireError(f"unsupported version {version}", 4)
    return ptype, length, seq


def pack_msg(ptype: int, payload: bytes = b"", seq: int = 0) -> bytes:
    """One TKFL message: header + payload."""
    return pack_header(ptype, len(payload), seq) + bytes(payload)


def split_msgs(data: bytes) -> list[tuple[int, int, bytes]]:
    """Every whole message in data as (type, seq, payload); WireError on a partial one."""
    out, off = [], 0
    while off < len(data):
        try:
            ptype, length, seq = unpack_header(data[off:off + TKFL_HDR])
        except WireError as e:
            raise WireError(str(e), off + e.offset) from None
        if off + TKFL_HDR + length > len(data):
            raise WireError("message truncated", off + 8)
        out.append((ptype, seq, data[off + TKFL_HDR:off + TKFL_HDR + length]))
        off += TKFL_HDR + length
    return out


class Reader:
    """Reads TKFL messages from a connected stream socket (blocking, or with a timeout)."""

    def __init__(self, sock: socket.socket, max_payload: int = TKFL_DEFAULT_MAX):
        self.sock = sock
        self.max_payload = max_payload
        self.buf = bytearray()
        self.offset = 0          # stream offset of self.buf[0]

    def _fill(self, n: int) -> bool:
        """Read until n bytes are buffered; False at EOF."""
        while len(self.buf) < n:
            chunk = self.sock.recv(max(65536, n - len(self.buf)))
            if not chunk:
                return False
            self.buf += chunk
        return True

    def read_msg(self) -> tuple[int, int, bytes] | None:
        """(type, seq, payload), or None when the peer closed between messages."""
        if not self._fill(TKFL_HDR):
            if self.buf:
                raise WireError("EOF inside a TKFL header", self.offset + len(self.buf))
            return None
        try:
            ptype, length, seq = unpack_header(bytes(self.buf[:TKFL_HDR]))
        except WireError as e:
            raise WireError(str(e), self.offset + e.offset) from None
        if length > self.max_payload:
            raise WireError(f"payload length {length} over {self.max_payload}", self.offset + 8)
        if not self._fill(TKFL_HDR + length):
            raise WireError("EOF inside a TKFL payload", self.offset + len(self.buf))
        payload = bytes(self.buf[TKFL_HDR:TKFL_HDR + length])
        del self.buf[:TKFL_HDR + length]
        self.offset += TKFL_HDR + length
        return ptype, seq, payload


# ---------------------------------------------------------------- SDK2 datagrams
def pack_dgram(ptype: int, payload: bytes = b"") -> bytes:
    """One SDK2 datagram: uint16 type, uint16 nBytes, payload."""
    if len(payload) > SDK2_MAX_PAYLOAD:
        raise ValueError(f"payload of {len(payload)} bytes is over {SDK2_MAX_PAYLOAD}")
    return struct.pack("<HH", ptype, len(payload)) + bytes(payload)


def unpack_dgram(data: bytes) -> tuple[int, bytes]:
    """(type, payload); nBytes must equal the datagram length minus 4."""
    if len(data) < SDK2_HDR:
        raise WireError("datagram shorter than its header", 0)
    ptype, n = struct.unpack_from("<HH", data)
    if n > len(data) - SDK2_HDR:
        raise WireError(f"nBytes {n} but {len(data) - SDK2_HDR} bytes follow", 2)
    if n < len(data) - SDK2_HDR:
        raise WireError(f"{len(data) - SDK2_HDR - n} bytes after the payload", SDK2_HDR + n)
    return ptype, bytes(data[SDK2_HDR:])


# ---------------------------------------------------------------- sMe and small payloads
def pack_me(name: str, version=(1, 0, 0, 0)) -> bytes:
    """sMe: char name[128] (NUL-padded) + uint8 version[4] = 132 bytes."""
    return cstr(name, NAME_MAX, "program name").ljust(128, b"\0") + bytes(version)


def unpack_me(payload: bytes) -> tuple[str, tuple[int, int, int, int]]:
    if len(payload) < 132:
        raise WireError("sMe truncated", len(payload))
    nul = payload.find(b"\0", 0, 128)
    if nul < 0:
        raise WireError("sMe name not terminated", 0)
    return payload[:nul].decode("latin-1"), tuple(payload[128:132])


def pack_general_request(text: str) -> bytes:
    """GENERAL_REQUEST payload: the command, NUL-terminated (nBytes = strlen + 1)."""
    return cstr(text, what="command")


def pack_subscribe(channel: int, flags: int = 0) -> bytes:
    return struct.pack("<II", channel, flags)


def unpack_subscribe(payload: bytes) -> tuple[int, int]:
    if len(payload) < 8:
        raise WireError("SUBSCRIBE truncated", len(payload) & ~3)
    if len(payload) > 8:
        raise WireError("bytes after SUBSCRIBE", 8)
    return struct.unpack("<II", payload)


def pack_heartbeat(ns: int) -> bytes:
    return struct.pack("<Q", ns)


def unpack_heartbeat(payload: bytes) -> int:
    if len(payload) != 8:
        raise WireError("HEARTBEAT is not 8 bytes", min(len(payload), 8))
    return struct.unpack("<Q", payload)[0]


def pack_error(code: int, text: str) -> bytes:
    return _I32.pack(code) + cstr(text, what="error text")


def unpack_error(payload: bytes) -> tuple[int, str]:
    c = _Cursor(payload)
    code = c.i32("code")
    text = c.cstr("text", None)
    if c.left():
        raise WireError("bytes after the ERROR text", c.off)
    return code, text


def pack_defs_changed(generation: int, bodydefs: bytes) -> bytes:
    return _U32.pack(generation) + bytes(bodydefs)


def unpack_defs_changed(payload: bytes) -> tuple[int, bytes]:
    if len(payload) < 4:
        raise WireError("DEFS_CHANGED truncated", 0)
    return _U32.unpack_from(payload)[0], bytes(payload[4:])


def pack_patch(body: int, marker: int, first_iframe: int, points) -> bytes:
    """PATCH: int32 body, marker, first iFrame, count, then count x (3 float32 + uint8 flags).
    A point is ((x, y, z) or None, flags); None is written as XEMPTY."""
    out = [struct.pack("<4i", body, marker, first_iframe, len(points))]
    for xyz, flags in points:
        out.append(_pack_xyz(xyz) + bytes([flags]))
    return b"".join(out)


def unpack_patch(payload: bytes) -> dict:
    c = _Cursor(payload)
    body = c.i32("body")
    marker = c.i32("marker")
    first = c.i32("first iFrame")
    n = c.count("count", 13)
    points = []
    for _ in range(n):
        xyz = _unpack_xyz(payload, c.off)
        points.append((xyz, payload[c.off + 12]))
        c.off += 13
    if c.left():
        raise WireError("bytes after the PATCH points", c.off)
    return {"body": body, "marker": marker, "first_iframe": first, "points": points}


# ---------------------------------------------------------------- BODYDEFS
def _body_parts(b):
    if len(b) == 2:
        return b[0], list(b[1]), [], []
    name, markers, segments, dofs = b
    return name, list(markers), list(segments or []), list(dofs or [])


def pack_bodydefs(bodies, analog=(), n_forceplates: int = 0) -> bytes:
    """BODYDEFS: nBodies; per body name, nMarkers + names, nSegments + {name, int32 parent},
    nDofs + names; then nAnalogChannels + names, nForcePlates."""
    if len(bodies) > MAX_BODIES:
        raise ValueError(f"{len(bodies)} bodies; the limit is {MAX_BODIES}")
    out = [_I32.pack(len(bodies))]
    for b in bodies:
        name, markers, segments, dofs = _body_parts(b)
        out.append(cstr(name, NAME_MAX, "body name"))
        out.append(_I32.pack(len(markers)))
        out += [cstr(m, NAME_MAX, "marker name") for m in markers]
        out.append(_I32.pack(len(segments)))
        for sname, parent in segments:
            out.append(cstr(sname, NAME_MAX, "segment name") + _I32.pack(parent))
        out.append(_I32.pack(len(dofs)))
        out += [cstr(d, NAME_MAX, "dof name") for d in dofs]
    out.append(_I32.pack(len(analog)))
    out += [cstr(a, NAME_MAX, "channel name") for a in analog]
    out.append(_I32.pack(n_forceplates))
    return b"".join(out)


def unpack_bodydefs_full(payload: bytes) -> dict:
    c = _Cursor(payload)
    nb = c.count("nBodies", 13, MAX_BODIES)   # a body takes at least 13 bytes
    bodies = []
    for _ in range(nb):
        name = c.cstr("body name")
        nm = c.count("nMarkers", 1, MAX_MARKERS)
        markers = [c.cstr("marker name") for _ in range(nm)]
        ns = c.count("nSegments", 5)
        segments = []
        for _ in range(ns):
            sname = c.cstr("segment name")
            segments.append((sname, c.i32("parent")))
        nd = c.count("nDofs", 1)
        dofs = [c.cstr("dof name") for _ in range(nd)]
        bodies.append({"name": name, "markers": markers, "segments": segments, "dofs": dofs})
    na = c.count("nAnalogChannels", 1)
    analog = [c.cstr("channel name") for _ in range(na)]
    nfp = c.count("nForcePlates", 0)
    return {"bodies": bodies, "analog": analog, "n_forceplates": nfp}


def unpack_bodydefs(payload: bytes) -> list[tuple[str, list[str]]]:
    """[(body name, [marker names])]; unpack_bodydefs_full has segments, DOFs and analog."""
    return [(b["name"], b["markers"]) for b in unpack_bodydefs_full(payload)["bodies"]]


# ---------------------------------------------------------------- tags
def pack_tag_encoder(values: list[list[float]]) -> bytes:
    """Tag 11: values[counter][sample]; nCounters <= 2; written counter-major."""
    nc = len(values)
    ns = len(values[0]) if nc else 0
    if nc > 2 or any(len(v) != ns for v in values):
        raise ValueError("encoder tag needs <= 2 counters of equal length")
    return struct.pack("<ii", nc, ns) + b"".join(struct.pack(f"<{ns}d", *v) for v in values)


def pack_tag_recording(recording: int, first: int, last: int, filename: str) -> bytes:
    return struct.pack("<3i", recording, first, last) + cstr(filename, FILENAME_MAX, "file name")


def pack_tag_zoomfocus(pairs) -> bytes:
    """Tag 13: one (zoom, focus) int32 pair per body (stock readers read 8 x nBodies)."""
    return b"".join(struct.pack("<ii", z, f) for z, f in pairs)


def pack_tag_timecode(standard: int, hours: int, minutes: int, seconds: int, frames: int) -> bytes:
    return struct.pack("<5i", standard, hours, minutes, seconds, frames)


def pack_tag_host_ts(recv_ns: int, sent_ns: int) -> bytes:
    return struct.pack("<QQ", recv_ns, sent_ns)


def pack_tag_flags(flags) -> bytes:
    """Tag 102: per body int32 n then n uint8 flags."""
    return b"".join(_I32.pack(len(f)) + bytes(f) for f in flags)


def pack_tag_source(generation: int, upstream_iframe: int) -> bytes:
    return struct.pack("<Ii", generation, upstream_iframe)


def encode_tag(tag: int, value) -> bytes:
    """One known tag's payload from its decoded form (as unpack_frame returns it)."""
    if tag == TAG_ENCODER:
        return pack_tag_encoder(value)
    if tag == TAG_RECORDING:
        return pack_tag_recording(*value)
    if tag == TAG_ZOOMFOCUS:
        return pack_tag_zoomfocus(value)
    if tag == TAG_TIMECODE:
        return pack_tag_timecode(*value)
    if tag == TAG_HOST_TS:
        return pack_tag_host_ts(*value)
    if tag == TAG_MARKER_FLAGS:
        return pack_tag_flags(value)
    if tag == TAG_SOURCE:
        return pack_tag_source(*value)
    raise ValueError(f"no encoder for tag {tag}")


# ---------------------------------------------------------------- FRAME_OF_DATA
def pack_frame(iframe: int, bodies, *, unident=(), analog=None, forces=None, delay: float = 0.0,
               reserved: int = 0, trailer: bool = True, tags=(), encoder=None, recording=None,
               zoomfocus=None, timecode=None, host_ts=None, flags=None, source=None) -> bytes:
    """FRAME_OF_DATA payload.

    bodies: [(name, [(x, y, z) or None])] or [(name, markers, segments, dofs)] with
        segments = [7 floats] and dofs = [floats]. None (or any NaN) is written as XEMPTY.
    unident: [(x, y, z)]; analog: (n_channels, n_samples, [int16 in wire order]);
    forces: (n_plates, n_samples, [float32 in wire order, 7 per plate sample]).
    trailer=False ends the payload after section 5 (no reserved, fDelay or tags).
    delay: seconds; None writes 0 (the C encoder's rule for an unknown delay).
    Known tags from decoded values, written in this order: encoder ([[float]] per counter),
    recording ((rec, first, last, filename)), zoomfocus ([(zoom, focus)] per body),
    timecode ((std, h, m, s, f)), host_ts ((recv_ns, sent_ns)), flags ([[int]] per body),
    source ((generation, upstream iframe)); then tags = [(tag, raw bytes)] as given.
    """
    if len(bodies) > MAX_BODIES:
        raise ValueError(f"{len(bodies)} bodies; the limit is {MAX_BODIES}")
    out = [struct.pack("<ii", iframe, len(bodies))]
    for b in bodies:
        name, markers, segments, dofs = _body_parts(b)
        out.append(cstr(name, NAME_MAX, "body name"))
        out.append(_I32.pack(len(markers)))
        out += [_pack_xyz(m) for m in markers]
        out.append(_I32.pack(len(segments)))
        out += [struct.pack("<7d", *s) for s in segments]
        out.append(_I32.pack(len(dofs)))
        out += [struct.pack("<d", d) for d in dofs]
    out.append(_I32.pack(len(unident)))
    out += [_XYZ.pack(*u) for u in unident]
    nc, ns, samples = analog if analog else (0, 0, [])
    if len(samples) != nc * ns:
        raise ValueError("analog samples do not match n_channels x n_samples")
    out.append(struct.pack(f"<ii{len(samples)}h", nc, ns, *samples))
    npl, nfs, values = forces if forces else (0, 0, [])
    if len(values) != npl * nfs * 7:
        raise ValueError("force values do not match plates x samples x 7")
    out.append(struct.pack(f"<ii{len(values)}f", npl, nfs, *values))
    if trailer:
        d = 0.0 if delay is None or math.isnan(delay) else delay
        out.append(struct.pack("<if", reserved, d))
        blocks = []
        for tag, value in ((TAG_ENCODER, encoder), (TAG_RECORDING, recording),
                           (TAG_ZOOMFOCUS, zoomfocus), (TAG_TIMECODE, timecode),
                           (TAG_HOST_TS, host_ts), (TAG_MARKER_FLAGS, flags),
                           (TAG_SOURCE, source)):
            if value is not None:
                blocks.append((tag, encode_tag(tag, value)))
        blocks += list(tags)
        for tag, data in blocks:
            out.append(struct.pack("<ii", tag, len(data)) + bytes(data))
    elif tags or any(v is not None for v in (encoder, recording, zoomfocus, timecode,
                                             host_ts, flags, source)):
        raise ValueError("tags need the trailer")
    return b"".join(out)


def _decode_tag(fr: dict, tag: int, c: _Cursor, n: int) -> None:
    """Checks and decodes a known tag whose n payload bytes start at c.off."""
    start = c.off
    end = start + n
    sub = _Cursor(c.buf, start, end)
    if tag == TAG_ENCODER:
        if n < 8:
            raise WireError("encoder tag shorter than 8 bytes", start - 4)
        nc, ns = struct.unpack_from("<ii", c.buf, start)
        if not 0 <= nc <= 2 or ns < 0 or n != 8 + 8 * nc * ns:
            raise WireError(f"encoder tag: {nc} counters x {ns} samples in {n} bytes", start - 4)
        vals = struct.unpack_from(f"<{nc * ns}d", c.buf, start + 8)
        fr["encoder"] = [list(vals[i * ns:(i + 1) * ns]) for i in range(nc)]
    elif tag == TAG_RECORDING:
        if n < 13:
            raise WireError("recording tag shorter than 13 bytes", start - 4)
        rec, first, last = struct.unpack_from("<3i", c.buf, start)
        sub.off = start + 12
        name = sub.cstr("recording file name", FILENAME_MAX)
        fr["recording"] = (rec, first, last, name)
    elif tag == TAG_ZOOMFOCUS:
        nb = len(fr["bodies"])
        if n != 8 * nb:
            raise WireError(f"zoom/focus tag of {n} bytes for {nb} bodies", start - 4)
        fr["zoomfocus"] = [struct.unpack_from("<ii", c.buf, start + 8 * i) for i in range(nb)]
    elif tag == TAG_TIMECODE:
        if n != 20:
            raise WireError(f"timecode tag of {n} bytes", start - 4)
        fr["timecode"] = struct.unpack_from("<5i", c.buf, start)
    elif tag == TAG_HOST_TS:
        if n != 16:
            raise WireError(f"host timestamp tag of {n} bytes", start - 4)
        fr["host_ts"] = struct.unpack_from("<QQ", c.buf, start)
    elif tag == TAG_MARKER_FLAGS:
        flags = []
        for name, markers in fr["bodies"]:
            at = sub.off
            k = sub.i32("flag count")
            if k != len(markers):
                raise WireError(f"{k} flags for body {name!r} with {len(markers)} markers", at)
            flags.append(list(sub.take(k, "flags")))
        if sub.left():
            raise WireError("bytes after the marker flags", sub.off)
        fr["flags"] = flags
    elif tag == TAG_SOURCE:
        if n != 8:
            raise WireError(f"source tag of {n} bytes", start - 4)
        fr["source"] = struct.unpack_from("<Ii", c.buf, start)


def _pair(c: _Cursor, unit: int, what: str) -> tuple[int, int]:
    """Two int32 counts whose product of unit-byte items must fit what follows."""
    at = c.off
    a = c.i32(f"{what} count")
    b = c.i32(f"{what} samples")
    if a < 0:
        raise WireError(f"{what} count {a} is negative", at)
    if b < 0:
        raise WireError(f"{what} samples {b} is negative", at + 4)
    if a * b * unit > c.left():
        raise WireError(f"{what} {a} x {b} does not fit the {c.left()} bytes left", at)
    return a, b


def unpack_frame(payload: bytes) -> dict:
    """Decodes FRAME_OF_DATA with the limits of protocol.md; see the module docstring."""
    c = _Cursor(payload)
    fr: dict = {"iframe": c.i32("iFrame")}
    nb = c.count("nBodies", 13, MAX_BODIES)   # name NUL + three counts at least
    bodies, segs, dofs = [], [], []
    for _ in range(nb):
        name = c.cstr("body name")
        nm = c.count("nMarkers", 12, MAX_MARKERS)
        markers = [_unpack_xyz(payload, c.off + 12 * i) for i in range(nm)]
        c.off += 12 * nm
        ns = c.count("nSegments", 56)
        segs.append([struct.unpack_from("<7d", payload, c.off + 56 * i) for i in range(ns)])
        c.off += 56 * ns
        nd = c.count("nDofs", 8)
        dofs.append(list(struct.unpack_from(f"<{nd}d", payload, c.off)))
        c.off += 8 * nd
        bodies.append((name, markers))
    fr["bodies"], fr["segments"], fr["dofs"] = bodies, segs, dofs
    nu = c.count("nUnidentifiedMarkers", 12)
    fr["unident"] = [_XYZ.unpack_from(payload, c.off + 12 * i) for i in range(nu)]
    c.off += 12 * nu
    nc, ns = _pair(c, 2, "analog")
    fr["analog"] = (nc, ns, list(struct.unpack_from(f"<{nc * ns}h", payload, c.off)))
    c.off += 2 * nc * ns
    npl, nfs = _pair(c, 28, "force")
    fr["forces"] = (npl, nfs, list(struct.unpack_from(f"<{npl * nfs * 7}f", payload, c.off)))
    c.off += 28 * npl * nfs
    fr["tags"], fr["tag_order"] = {}, []
    if c.left() <= 4:
        fr["has_trailer"], fr["reserved"], fr["delay"] = False, 0, None
        return fr
    if c.left() < 8:
        raise WireError(f"{c.left()} bytes after section 5: a partial trailer", c.off + 4)
    fr["has_trailer"] = True
    fr["reserved"], fr["delay"] = c.unpack(struct.Struct("<if"), "trailer")
    while c.left() > 4:
        if c.left() < 8:
            raise WireError(f"{c.left()} stray bytes where a tag block would start", c.off)
        tag, n = c.unpack(struct.Struct("<ii"), "tag header")
        if n < 0 or n > c.left():
            raise WireError(f"tag {tag}: nBytes {n} with {c.left()} bytes left", c.off - 4)
        _decode_tag(fr, tag, c, n)
        fr["tags"][tag] = bytes(payload[c.off:c.off + n])
        fr["tag_order"].append(tag)
        c.off += n
    return fr
