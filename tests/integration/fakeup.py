"""fakeup: a scriptable fake TKFL upstream and a raw downstream client for the fault tests.

The test drives the upstream step by step: FakeUpstream listens on 127.0.0.1 (a free port);
accept() takes the daemon's next connection, answers its HELLO_WORLD with HERE_I_AM and
(unless told not to) BODYDEFS, and starts a thread that answers what the daemon asks later
(REQUEST_BODYDEFS with the current definitions, GENERAL_REQUEST with the frame rate). Then
the test sends whole frames, raw bytes, half messages, or cuts the connection.

    FakeUpstream(bodies, rate=120.0): .port, .accept(timeout) -> Conn, .set_defs(bodies),
        .close()
    Conn: .send(type, payload), .frame(iframe, bodies), .frames(payloads) (many at once),
        .header(type, length) (a header that takes the next sequence number), .raw(bytes),
        .cut(bytes=b"", rst=False) (send the bytes, then close; nothing else goes out after),
        .wait_hangup(timeout) (the daemon closed its side), .close()
    raw_frame(iframe, bodies) -> FRAME_OF_DATA payload with the float32 values exactly as
        given (NaN and Inf kept; sdk2wire.pack_frame turns NaN into XEMPTY)
    Client(port, name, channel=0, flags=0, rcvbuf=None, read=True): a downstream client that
        says HELLO_WORLD and SUBSCRIBE and (read=True) reads everything in a thread;
        .msgs() the whole messages so far, .frame_iframes(), .types(), .eof, .close(rst)

Standard library only; written for these tests from protocol.md."""

from __future__ import annotations

import socket
import struct
import threading

import sdk2wire as w


def raw_frame(iframe: int, bodies, trailer: bool = True) -> bytes:
    """FRAME_OF_DATA: bodies = [(name, [(x, y, z), ...])], each value packed as float32 as
    it is (NaN, +-Inf, XEMPTY in any coordinate); no segments, DOFs, analog or forces."""
    out = [struct.pack("<ii", iframe, len(bodies))]
    for name, markers in bodies:
        out.append(w.cstr(name, w.NAME_MAX, "body name"))
        out.append(struct.pack("<i", len(markers)))
        for m in markers:
            out.append(struct.pack("<3f", *m))
        out.append(struct.pack("<ii", 0, 0))       # nSegments, nDofs
    out.append(struct.pack("<i", 0))               # unidentified markers
    out.append(struct.pack("<iiii", 0, 0, 0, 0))   # analog, forces
    if trailer:
        out.append(struct.pack("<if", 0, 0.0))
    return b"".join(out)


class Conn:
    """One connection from the daemon, after the handshake."""

    def __init__(self, up: "FakeUpstream", s: socket.socket):
        self.up = up
        self.s = s
        self.seq = 0
        self.wlock = threading.Lock()
        self.dead = False            # nothing more is sent once the test cut the connection
        self.hangup = threading.Event()
        self.requests: list[int] = []
        self.error: str | None = None
        self.rd = w.Reader(s, max_payload=64 << 20)
        self.thread: threading.Thread | None = None

    def handshake(self, send_defs: bool = True, timeout: float = 10.0) -> None:
        self.s.settimeout(timeout)
        m = self.rd.read_msg()
        if m is None or m[0] != w.HELLO_WORLD:
            raise AssertionError(f"fake upstream: the daemon began with {m and m[0]}, "
                                 "not HELLO_WORLD")
        self.s.settimeout(None)
        self.send(w.HERE_I_AM, w.pack_me("fake upstream", (1, 0, 0, 0)))
        if send_defs:
            self.send(w.BODYDEFS, self.up.defs)
        self.thread = threading.Thread(target=self._answer, daemon=True)
        self.thread.start()

    def _answer(self) -> None:
        try:
            while True:
                m = self.rd.read_msg()
                if m is None:
                    break
                t = m[0]
                self.requests.append(t)
                if t == w.REQUEST_BODYDEFS:
                    # The definitions are read under the write lock, so an answer never
                    # overtakes a newer BODYDEFS the test sent.
                    self.send(w.BODYDEFS, lambda: self.up.defs, quiet=True)
                elif t == w.GENERAL_REQUEST:
                    self.send(w.GENERAL_REPLY, struct.pack("<f", self.up.rate), quiet=True)
        except (OSError, w.WireError) as e:
            self.error = str(e)
        finally:
            self.hangup.set()

    # ---- sending
    def send(self, ptype: int, payload=b"", quiet: bool = False) -> None:
        """One message; payload may be a function, called under the write lock."""
        with self.wlock:
            if self.dead:
                return
            if callable(payload):
                payload = payload()
            try:
                self.s.sendall(w.pack_msg(ptype, payload, self.seq))
            except OSError:
                if not quiet:
                    raise
            self.seq += 1

    def frame(self, iframe: int, bodies) -> None:
        self.send(w.FRAME_OF_DATA, raw_frame(iframe, bodies))

    def frames(self, payloads, ptype: int = w.FRAME_OF_DATA, chunk: int = 1 << 20) -> None:
        """Many messages as fast as the socket takes them (batched writes)."""
        with self.wlock:
            buf = bytearray()
            for p in payloads:
                buf += w.pack_msg(ptype, p, self.seq)
                self.seq += 1
                if len(buf) >= chunk:
                    self.s.sendall(buf)
                    buf = bytearray()
            if buf:
                self.s.sendall(buf)

    def header(self, ptype: int, length: int) -> bytes:
        """A header for a message of `length` bytes; it takes the next sequence number."""
        with self.wlock:
            h = w.pack_header(ptype, length, self.seq)
            self.seq += 1
            return h

    def raw(self, data: bytes) -> None:
        with self.wlock:
            self.s.sendall(data)

    def cut(self, data: bytes = b"", rst: bool = False) -> None:
        """Sends data (half a message, say), then ends the connection: a FIN, or a RST when
        rst (SO_LINGER 0: what a killed host's kernel may send)."""
        with self.wlock:
            self.dead = True
            if data:
                self.s.sendall(data)
            if not rst:
                self.s.shutdown(socket.SHUT_WR)
                return
            self.s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            # close() alone would not end a socket another thread is reading (the answer
            # thread): SHUT_RD wakes that thread (and sends nothing); then the close, with
            # a zero linger, sends the RST.
            self.s.shutdown(socket.SHUT_RD)
        self.hangup.wait(5)
        self.s.close()

    def wait_hangup(self, timeout: float) -> bool:
        return self.hangup.wait(timeout)

    def close(self) -> None:
        with self.wlock:
            self.dead = True
        try:
            self.s.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        try:
            self.s.close()
        except OSError:
            pass


class FakeUpstream:
    def __init__(self, bodies, rate: float = 120.0):
        self.srv = socket.socket()
        self.srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.srv.bind(("127.0.0.1", 0))
        self.srv.listen(8)
        self.port = self.srv.getsockname()[1]
        self.rate = rate
        self.defs = w.pack_bodydefs(bodies)
        self.conns: list[Conn] = []

    def set_defs(self, bodies) -> bytes:
        """New definitions: what REQUEST_BODYDEFS gets from now on (the payload)."""
        self.defs = w.pack_bodydefs(bodies)
        return self.defs

    def accept(self, timeout: float = 10.0, send_defs: bool = True) -> Conn:
        self.srv.settimeout(timeout)
        try:
            s, _ = self.srv.accept()
        except socket.timeout:
            raise AssertionError(f"the daemon did not connect to the fake upstream within "
                                 f"{timeout} s") from None
        c = Conn(self, s)
        self.conns.append(c)
        c.handshake(send_defs)
        return c

    def close(self) -> None:
        for c in self.conns:
            c.close()
        try:
            self.srv.close()
        except OSError:
            pass


class Client:
    """A downstream client of takefilld (native framing)."""

    def __init__(self, port: int, name: str, channel: int = 0, flags: int = 0,
                 rcvbuf: int | None = None, read: bool = True, subscribe: bool = True):
        self.s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            self.s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.s.settimeout(10)
        self.s.connect(("127.0.0.1", port))
        self.port = self.s.getsockname()[1]
        self.name = name
        self.buf = bytearray()
        self.eof = threading.Event()
        self.error: str | None = None
        self.lock = threading.Lock()
        self.s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me(name), 0))
        if subscribe:
            self.s.sendall(w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(channel, flags), 1))
        self.thread = None
        if read:
            self.start()

    def start(self) -> None:
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        self.s.settimeout(None)
        try:
            while True:
                d = self.s.recv(1 << 20)
                if not d:
                    break
                with self.lock:
                    self.buf += d
        except OSError as e:
            self.error = str(e)
        finally:
            self.eof.set()

    def drain_now(self, timeout: float = 2.0) -> None:
        """For a client that did not read: everything the kernel holds, until EOF or quiet."""
        self.s.settimeout(timeout)
        try:
            while True:
                d = self.s.recv(1 << 20)
                if not d:
                    self.eof.set()
                    break
                self.buf += d
        except socket.timeout:
            pass
        except OSError as e:
            self.error = str(e)
            self.eof.set()

    def msgs(self) -> list[tuple[int, int, bytes]]:
        """The whole messages received so far (a partial last one is left out)."""
        with self.lock:
            data = bytes(self.buf)
        out, off = [], 0
        while off + w.TKFL_HDR <= len(data):
            t, n, seq = w.unpack_header(data[off:off + w.TKFL_HDR])
            if off + w.TKFL_HDR + n > len(data):
                break
            out.append((t, seq, data[off + w.TKFL_HDR:off + w.TKFL_HDR + n]))
            off += w.TKFL_HDR + n
        return out

    def types(self) -> list[int]:
        return [m[0] for m in self.msgs()]

    def frame_iframes(self) -> list[int]:
        return [struct.unpack_from("<i", m[2])[0] for m in self.msgs()
                if m[0] == w.FRAME_OF_DATA]

    def count_frames(self) -> int:
        return sum(1 for m in self.msgs() if m[0] == w.FRAME_OF_DATA)

    def close(self, rst: bool = False) -> None:
        try:
            if rst:
                self.s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            self.s.close()
        except OSError:
            pass
