#!/usr/bin/env python3
"""Integration test of takefilld's downstream fan-out and SDK2 relay: real processes on
127.0.0.1 (`takefill replay` -> `takefilld` -> raw Python clients), free ports, a temp control
socket, and the independent wire codec sdk2wire. One line per case ("ok CASE" or
"FAIL CASE: why"); exit 1 when any case fails. Every process started is killed on every exit
path.

One daemon serves the whole run, in two phases:
  A. `replay Gait.trc --loop --speed 20 --wait-clients 2`: the daemon is the replay's first
     client, so the replay waits (an idle upstream) until this script says HELLO_WORLD to it
     directly. Before that, 8 reading clients, a client that stops reading and a slow
     latest-only viewer connect; then an 11th client is refused (max_clients 10), a
     garbage-sending client is cut off, and the idle clients hear HEARTBEATs. Mid-stream the
     replay is paused with SIGSTOP (HEARTBEATs again), then it is stopped.
  B. A second replay of another take on the same port: the daemon reconnects and the clients
     still connected get DEFS_CHANGED; the SDK2 relay is exercised with a Python SDK2 client
     (requests, replies, multicast frames on 127.0.0.1); a reload (control socket) lowers
     max_clients and moves the relay's group while everyone stays connected.
  C. A third take of 6 x 1000 markers: its 72 kB frames reach the TCP clients whole, while
     the relay, which cannot fit them in a datagram, drops and counts them.

Environment: TAKEFILL, TAKEFILLD (the binaries), TF_TESTDATA (tests/data). About 6 s."""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402
import sdk2wire as w  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
TAKEFILLD = os.environ.get("TAKEFILLD", "")
DATA = os.environ.get("TF_TESTDATA", os.path.join(os.path.dirname(__file__), "..", "data"))
TMP = tempfile.mkdtemp(prefix="tf-daemon-fanout-")

TAKE_A = "Gait.trc"          # 1 body, 66 markers, 487 frames at 100 Hz
TAKE_B = "walk_free_01.trc"  # 1 body, 41 markers, 73 frames at 60 Hz
N_GOOD = 8
MAX_CLIENTS = N_GOOD + 2     # the good ones, the one that stops reading, the viewer
QUEUE_LIMIT = 65536          # the smallest the config accepts: a stalled reader passes it soon
HEARTBEAT_MS = 300
FRAMES_WANTED = 1500         # phase A runs until every good client has this many frames
RELAY_GROUP_ADDR = "225.1.1.2"

# The cases run in sequence on one daemon and build on each other's state, so they are not
# proc.run_cases cases (runnable alone, children killed after each); each is reported by
# proc.run_case, and the names of the failed ones are kept here.
FAILED: list[str] = []


class Fail(Exception):
    pass


def check(name: str, fn) -> bool:
    """Runs one case and prints "ok" or the reason it failed."""
    if proc.run_case(name, fn):
        return True
    FAILED.append(name)
    return False


def expect(cond: bool, why: str) -> None:
    if not cond:
        raise Fail(why)


def wait_for(pred, timeout: float, what: str, step: float = 0.02):
    return proc.wait_until(pred, timeout, what, step, Fail)


# ---------------------------------------------------------------- processes
_P = proc.Procs(TMP)
PROCS = _P.procs
SOCKS = _P.socks
kill_all = _P.kill_all


def stderr_of(p: subprocess.Popen) -> str:
    return proc.stderr_of(p, 4000)


def spawn(exe: str, args: list[str], name: str) -> subprocess.Popen:
    return _P.spawn([exe] + args, name)


kill = proc.kill


def read_lines(p: subprocess.Popen, n: int, timeout: float = 10.0) -> list[str]:
    return proc.read_lines(p, n, timeout, exc=Fail)


def start_replay(take: str, port: int, extra: list[str], name: str):
    p = spawn(TAKEFILL, ["replay", os.path.join(DATA, take), "--listen", f"127.0.0.1:{port}",
                         *extra], name)
    parts = read_lines(p, 1)[0].split()
    expect(parts[:2] == ["listening", "tcp"] and len(parts) == 3, f"replay said {parts}")
    return p, int(parts[2].rsplit(":", 1)[1])


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


CONFIG = os.path.join(TMP, "takefill.json")


def write_config(group_port: int, max_clients: int = MAX_CLIENTS) -> None:
    cfg = {
        "upstream": {"reconnect_min_ms": 20, "reconnect_max_ms": 200},
        "downstream": {"max_clients": max_clients, "queue_limit": QUEUE_LIMIT,
                       "heartbeat_ms": HEARTBEAT_MS},
        "relay": {"enabled": True, "interface": "127.0.0.1", "request_port": 0,
                  "group": f"{RELAY_GROUP_ADDR}:{group_port}"},
    }
    with open(CONFIG, "w") as f:
        json.dump(cfg, f)


def start_daemon(up_port: int, group_port: int):
    write_config(group_port)
    path = CONFIG
    ctl = os.path.join(TMP, "ctl.sock")
    p = spawn(TAKEFILLD, ["--config", path, "--upstream", f"tcp://127.0.0.1:{up_port}",
                          "--listen", "127.0.0.1:0", "--control", ctl], "takefilld")
    lines = read_lines(p, 3)
    a = lines[0].split()
    expect(a[:2] == ["listening", "tcp"] and len(a) == 3, f"daemon said {lines[0]!r}")
    c = lines[1].split(" ", 1)
    expect(c[0] == "control" and len(c) == 2, f"daemon said {lines[1]!r}")
    r = lines[2].split()
    expect(len(r) == 4 and r[0] == "relay" and r[2] == "group", f"daemon said {lines[2]!r}")
    expect(r[3] == f"{RELAY_GROUP_ADDR}:{group_port}", f"relay group {r[3]}")
    host, port = r[1].rsplit(":", 1)
    return p, int(a[2].rsplit(":", 1)[1]), c[1], (host, int(port))


def ctl_request(ctl_path: str, req: dict) -> dict:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    try:
        s.connect(ctl_path)
        s.sendall(json.dumps(req).encode() + b"\n")
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    finally:
        s.close()
    return json.loads(buf.split(b"\n", 1)[0])


def status(ctl_path: str) -> dict:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(5)
    try:
        s.connect(ctl_path)
        s.sendall(b'{"cmd":"status"}\n')
        buf = b""
        while b"\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    finally:
        s.close()
    reply = json.loads(buf.split(b"\n", 1)[0])
    expect(reply.get("v") == 1 and reply.get("ok") is True, f"status reply {reply}")
    return reply


def flat_counters(reply: dict) -> dict:
    """The counters section as {name: value} (each counter may be {"value", "description"})."""
    return {k: (v["value"] if isinstance(v, dict) else v) for k, v in reply["counters"].items()}


def counters(ctl_path: str) -> dict:
    return flat_counters(status(ctl_path))


def wait_slot(ctl_path: str) -> None:
    """Waits until the daemon has room for one more client (a cut-off client holds its slot
    until its connection is closed)."""
    wait_for(lambda: len(status_clients(status(ctl_path))) < MAX_CLIENTS, 5, "a free client slot")


def status_clients(reply: dict) -> list:
    c = reply.get("clients")
    if isinstance(c, dict):
        c = c.get("clients")
    expect(isinstance(c, list), f"no clients list in status: {reply.get('clients')}")
    return c


# ---------------------------------------------------------------- clients
def parse_stream(buf: bytes):
    """Whole TKFL messages at the start of buf as [(type, seq, payload)]; a partial one at the
    end is left out."""
    out, off = [], 0
    while off + w.TKFL_HDR <= len(buf):
        ptype, length, seq = w.unpack_header(buf[off:off + w.TKFL_HDR])
        if off + w.TKFL_HDR + length > len(buf):
            break
        out.append((ptype, seq, buf[off + w.TKFL_HDR:off + w.TKFL_HDR + length]))
        off += w.TKFL_HDR + length
    return out


def connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    SOCKS.append(s)
    if rcvbuf:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    s.settimeout(10)
    s.connect(("127.0.0.1", port))
    return s


def hello(s: socket.socket, name: str, seq: int = 0) -> None:
    s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me(name), seq))


def subscribe(s: socket.socket, channel: int, flags: int, seq: int = 1) -> None:
    s.sendall(w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(channel, flags), seq))


class Drain(threading.Thread):
    """Reads every byte of a set of connections as fast as it can, without parsing (so that
    a Python client is never the slow one); msgs() parses what has arrived since the last
    call."""

    def __init__(self, socks: list[socket.socket]):
        super().__init__(daemon=True)
        self.socks = socks
        self.bufs = [bytearray() for _ in socks]
        self.parsed: list[list] = [[] for _ in socks]
        self.eof = [False] * len(socks)
        self.lock = threading.Lock()
        self.stop = False

    def run(self) -> None:
        try:
            self._run()
        except (OSError, ValueError, KeyError):
            pass  # the sockets were closed under it at the end of the run

    def _run(self) -> None:
        for s in self.socks:
            s.setblocking(False)
        fds = {s.fileno(): i for i, s in enumerate(self.socks)}
        while not self.stop:
            live = [s for i, s in enumerate(self.socks) if not self.eof[i]]
            if not live:
                return
            r, _, _ = select.select(live, [], [], 0.05)
            for s in r:
                i = fds[s.fileno()]
                try:
                    data = s.recv(1 << 20)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                with self.lock:
                    if data:
                        self.bufs[i] += data
                    else:
                        self.eof[i] = True

    def msgs(self, i: int) -> list:
        with self.lock:
            b = bytes(self.bufs[i])
            got = parse_stream(b)
            used = sum(w.TKFL_HDR + len(m[2]) for m in got)
            del self.bufs[i][:used]
            self.parsed[i] += got
            return self.parsed[i]

    def frames(self, i: int) -> int:
        return sum(1 for m in self.msgs(i) if m[0] == w.FRAME_OF_DATA)


class Trickle(threading.Thread):
    """A slow viewer: reads 2 KiB every 20 ms (about a tenth of the stream's rate)."""

    def __init__(self, s: socket.socket):
        super().__init__(daemon=True)
        self.s = s
        self.buf = bytearray()
        self.eof = False
        self.stop = False
        self.lock = threading.Lock()

    def run(self) -> None:
        self.s.settimeout(0.5)
        while not self.stop and not self.eof:
            try:
                data = self.s.recv(2048)
            except socket.timeout:
                continue
            except OSError:
                data = b""
            with self.lock:
                if data:
                    self.buf += data
                else:
                    self.eof = True
            time.sleep(0.02)


def types_of(msgs) -> list[int]:
    return [m[0] for m in msgs]


def frames_of(msgs):
    return [m for m in msgs if m[0] == w.FRAME_OF_DATA]


def iframe_of(payload: bytes) -> int:
    return struct.unpack_from("<i", payload)[0]


def big_take(path: str, bodies: int, markers: int, frames: int) -> None:
    """A TRC of bodies x markers ("B0:M0000" labels), every marker present, 60 Hz."""
    labels = [f"B{b}:M{m:04d}" for b in range(bodies) for m in range(markers)]
    n = len(labels)
    with open(path, "w") as f:
        f.write("PathFileType\t4\t(X/Y/Z)\tbig.trc\n")
        f.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
                "OrigDataStartFrame\tOrigNumFrames\n")
        f.write(f"60.00\t60.00\t{frames}\t{n}\tmm\t60.00\t1\t{frames}\n")
        f.write("Frame#\tTime\t" + "\t\t\t".join(labels) + "\n")
        f.write("\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, n + 1)) + "\n\n")
        for i in range(frames):
            vals = "\t".join(f"{j}.5\t{i}.25\t{j % 7}.125" for j in range(n))
            f.write(f"{i + 1}\t{i / 60:.4f}\t{vals}\n")


# ---------------------------------------------------------------- the run
class Run:
    pass


def run() -> None:
    R = Run()
    group_port = free_udp_port()
    # The replay's port is kept so that phase B can serve the next take at the same address.
    R.replay, R.rport = start_replay(TAKE_A, 0, ["--loop", "--speed", "20", "--wait-clients",
                                                 "2"], "replay_a")
    R.daemon, R.dport, R.ctl, R.relay = start_daemon(R.rport, group_port)

    def setup():
        # The daemon must hold the definitions before the clients say hello (the replay sends
        # BODYDEFS on the daemon's HELLO_WORLD).
        def have_defs():
            st = status(R.ctl)
            server = st.get("server", {})
            if "have_defs" in server:
                return server["have_defs"] is True
            return flat_counters(st)["defs_changes"] >= 1
        wait_for(have_defs, 10, "the first BODYDEFS")
        R.good = []
        for i in range(N_GOOD):
            s = connect(R.dport)
            hello(s, f"good{i}")
            subscribe(s, 0, 0)
            R.good.append(s)
        # The client that stops reading: a small receive buffer and no recv() after the
        # handshake, so the daemon's queue for it grows.
        R.stalled = connect(R.dport, rcvbuf=4096)
        hello(R.stalled, "stalled")
        subscribe(R.stalled, 0, 0)
        R.viewer = connect(R.dport, rcvbuf=4096)
        hello(R.viewer, "viewer")
        subscribe(R.viewer, 0, 1)
        R.drain = Drain(R.good)
        R.drain.start()
        R.trickle = Trickle(R.viewer)
        R.trickle.start()
        wait_for(lambda: len(status_clients(status(R.ctl))) == MAX_CLIENTS, 10,
                 f"{MAX_CLIENTS} clients in status")

    if not check("setup", setup):
        return

    def heartbeat_idle():
        # The upstream is connected but idle (the replay waits for a second client): each
        # client gets HERE_I_AM, BODYDEFS, then HEARTBEATs carrying the daemon's monotonic
        # clock, which is this machine's CLOCK_MONOTONIC.
        def all_beat():
            return all(w.HEARTBEAT in types_of(R.drain.msgs(i)) for i in range(N_GOOD))
        wait_for(all_beat, 5 * HEARTBEAT_MS / 1000 + 3, "a HEARTBEAT on every client")
        for i in range(N_GOOD):
            msgs = R.drain.msgs(i)
            t = types_of(msgs)
            expect(t[:2] == [w.HERE_I_AM, w.BODYDEFS], f"client {i} began with {t[:3]}")
            expect(w.FRAME_OF_DATA not in t, f"client {i} got a frame before the stream")
            expect(set(t[2:]) == {w.HEARTBEAT}, f"client {i}: {t}")
            hb = w.unpack_heartbeat(msgs[2][2])
            now = time.monotonic_ns()
            expect(abs(now - hb) < 5_000_000_000, f"heartbeat clock {hb} vs ours {now}")
            name, version = w.unpack_me(msgs[0][2])
            expect(name.startswith("takefilld") and version[0] == 1, f"HERE_I_AM {name} {version}")

    check("heartbeat_idle", heartbeat_idle)

    def max_clients():
        s = connect(R.dport)
        hello(s, "one too many")
        rd = w.Reader(s)
        m = rd.read_msg()
        expect(m is not None and m[0] == w.ERROR, f"11th client got {m and w.TYPE_NAMES.get(m[0])}")
        code, text = w.unpack_error(m[2])
        expect(code < 0 and "max_clients" in text, f"ERROR {code} {text!r}")
        expect(rd.read_msg() is None, "the refused client's connection stayed open")
        c = counters(R.ctl)
        expect(c["clients_rejected_full"] == 1, f"clients_rejected_full {c['clients_rejected_full']}")
        expect(len(status_clients(status(R.ctl))) == MAX_CLIENTS, "status lists the refused client")

    check("max_clients", max_clients)

    def start_stream():
        # The second HELLO_WORLD the replay waits for; this connection then leaves.
        s = socket.create_connection(("127.0.0.1", R.rport), timeout=5)
        s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me("starter")))
        rd = w.Reader(s)
        expect(rd.read_msg()[0] == w.HERE_I_AM, "replay did not answer the starter")
        s.close()
        wait_for(lambda: R.drain.frames(0) >= 300, 10, "300 frames")
        # A paused upstream: no frames for 3 heartbeat periods, then the stream goes on.
        R.replay.send_signal(signal.SIGSTOP)
        R.pause_at = R.drain.frames(0)
        time.sleep(3 * HEARTBEAT_MS / 1000)
        R.replay.send_signal(signal.SIGCONT)

        def enough():
            return all(R.drain.frames(i) >= FRAMES_WANTED for i in range(N_GOOD))
        try:
            wait_for(enough, 30, f"{FRAMES_WANTED} frames on every reading client", 0.1)
        except Fail as e:
            got = [R.drain.frames(i) for i in range(N_GOOD)]
            raise Fail(f"{e}: frames {got}, eof {R.drain.eof}") from None
        # The kernel buffers a few MiB for a client that stops reading before the daemon's
        # own queue grows: the stream goes on until both slow clients have been dealt with.
        def slow_seen():
            c = counters(R.ctl)
            return c["clients_dropped_slow"] >= 1 and c["client_frames_dropped_latest"] > 0
        wait_for(slow_seen, 30, "the stalled client cut off and the viewer's frames dropped",
                 0.2)
        # The upstream ends: the daemon keeps its clients and reconnects on its own.
        R.replay.send_signal(signal.SIGTERM)
        R.replay.wait(timeout=10)
        live = counters(R.ctl)["frames_live"]
        # Done when nothing more can come: every client has every frame the daemon released.
        try:
            wait_for(lambda: all(R.drain.frames(i) >= live for i in range(N_GOOD)), 10,
                     "the last frames")
        except Fail as e:
            got = [R.drain.frames(i) for i in range(N_GOOD)]
            raise Fail(f"{e}: the daemon released {live} frames (frames_live), the clients "
                       f"got {got}") from None
        time.sleep(2 * HEARTBEAT_MS / 1000)
        R.frames_live = counters(R.ctl)["frames_live"]

    if not check("stream_a", start_stream):
        return

    def fanout_8():
        ref = None
        for i in range(N_GOOD):
            msgs = R.drain.msgs(i)
            expect(not R.drain.eof[i], f"client {i} was disconnected")
            seqs = [m[1] for m in msgs]
            expect(seqs == list(range(len(msgs))), f"client {i}: TKFL seq not 0, 1, 2, ...")
            fr = frames_of(msgs)
            expect(len(fr) == R.frames_live,
                   f"client {i} got {len(fr)} frames, the daemon released {R.frames_live}")
            iframes = [iframe_of(m[2]) for m in fr]
            expect(iframes == list(range(iframes[0], iframes[0] + len(iframes))),
                   f"client {i}: frames missing, repeated or out of order")
            payloads = [m[2] for m in fr]
            if ref is None:
                ref = payloads
                f0 = w.unpack_frame(payloads[0])
                expect(len(f0["bodies"]) == 1 and len(f0["bodies"][0][1]) == 66,
                       f"frame shape {[(n, len(m)) for n, m in f0['bodies']]}")
                expect(f0["host_ts"] is not None and f0["host_ts"][0] > 0, "no tag 101")
            else:
                expect(payloads == ref, f"client {i} got other bytes than client 0")

    check("fanout_8", fanout_8)

    def heartbeat_paused():
        msgs = R.drain.msgs(0)
        t = types_of(msgs)
        first = t.index(w.FRAME_OF_DATA)
        last = len(t) - 1 - t[::-1].index(w.FRAME_OF_DATA)
        inner = [k for k in range(first, last) if t[k] == w.HEARTBEAT]
        expect(inner, "no HEARTBEAT while the upstream was paused")
        before = sum(1 for x in t[:inner[0]] if x == w.FRAME_OF_DATA)
        # Frames already on their way when the replay stopped still arrive; only the pause
        # leaves a gap of a heartbeat period.
        expect(abs(before - R.pause_at) < 500, f"heartbeat after frame {before}, paused near "
               f"{R.pause_at}")
        expect(t[last + 1:] and set(t[last + 1:]) == {w.HEARTBEAT},
               f"after the stream ended: {t[last + 1:last + 5]}")

    check("heartbeat_paused", heartbeat_paused)

    def slow_dropped():
        c = counters(R.ctl)
        expect(c["clients_dropped_slow"] == 1, f"clients_dropped_slow {c['clients_dropped_slow']}")
        s = R.stalled
        s.settimeout(5)
        buf = bytearray()
        closed = False
        try:
            while True:
                d = s.recv(1 << 20)
                if not d:
                    closed = True
                    break
                buf += d
        except ConnectionResetError:
            closed = True
        except socket.timeout:
            pass
        expect(closed, "the stalled client's connection is still open")
        msgs = parse_stream(bytes(buf))
        t = types_of(msgs)
        expect(t[:2] == [w.HERE_I_AM, w.BODYDEFS], f"stalled client began with {t[:3]}")
        nf = t.count(w.FRAME_OF_DATA)
        expect(nf < R.frames_live, f"the stalled client got all {nf} frames")
        # What reached it is a prefix of its stream, the ERROR (if it came) right after the
        # last frame sent: no sequence number skipped.
        expect([m[1] for m in msgs] == list(range(len(msgs))), "stalled client: seq gap")
        if w.ERROR in t:
            code, text = w.unpack_error(msgs[t.index(w.ERROR)][2])
            expect("slow" in text, f"ERROR {code} {text!r}")
        addrs = [x.get("address") for x in status_clients(status(R.ctl))]
        me = "%s:%d" % s.getsockname()
        expect(me not in addrs, f"status still lists the stalled client {me}")

    check("slow_dropped", slow_dropped)

    def latest_only():
        expect(not R.trickle.eof, "the latest-only viewer was disconnected")
        st = status(R.ctl)
        me = "%s:%d" % R.viewer.getsockname()
        mine = [x for x in status_clients(st) if x.get("address") == me]
        expect(len(mine) == 1, f"viewer {me} not in status")
        v = mine[0]
        expect(v.get("latest_only") is True or (v.get("flags", 0) & 1),
               f"viewer flags in status: {v}")
        dropped = flat_counters(st)["client_frames_dropped_latest"]
        expect(dropped > 0, "no frames dropped for the latest-only viewer")
        expect(v.get("frames_dropped") == dropped, f"per-client drops {v.get('frames_dropped')} "
               f"vs counter {dropped}")
        expect(v.get("frames_sent", 0) + dropped == R.frames_live,
               f"viewer sent {v.get('frames_sent')} + dropped {dropped} != {R.frames_live}")
        with R.trickle.lock:
            got = parse_stream(bytes(R.trickle.buf))
        expect(types_of(got)[:2] == [w.HERE_I_AM, w.BODYDEFS], "viewer handshake")
        fr = [iframe_of(m[2]) for m in frames_of(got)]
        expect(fr == sorted(set(fr)), "viewer frames out of order or repeated")

    check("latest_only", latest_only)

    def garbage():
        wait_slot(R.ctl)
        s = connect(R.dport)
        s.sendall(b"GARBAGE!" * 4)
        rd = w.Reader(s)
        m = rd.read_msg()
        expect(m is not None and m[0] == w.ERROR, f"garbage got {m and w.TYPE_NAMES.get(m[0])}")
        try:
            expect(rd.read_msg() is None, "the garbage client was not closed")
        except ConnectionResetError:
            pass
        wait_for(lambda: counters(R.ctl)["clients_dropped_error"] == 1, 5,
                 "clients_dropped_error = 1")
        # An oversized header is garbage too.
        wait_slot(R.ctl)
        s = connect(R.dport)
        s.sendall(w.pack_header(w.COMMENT, 1 << 30, 0))
        m = w.Reader(s).read_msg()
        expect(m is not None and m[0] == w.ERROR, "oversized header not refused")
        wait_for(lambda: counters(R.ctl)["clients_dropped_error"] == 2, 5,
                 "clients_dropped_error = 2")

    check("garbage", garbage)

    def requests_tkfl():
        wait_slot(R.ctl)
        s = connect(R.dport)
        rd = w.Reader(s)
        hello(s, "asker")
        expect(types_of([rd.read_msg(), rd.read_msg()]) == [w.HERE_I_AM, w.BODYDEFS], "handshake")
        s.sendall(w.pack_msg(w.GENERAL_REQUEST, w.pack_general_request("GetContextFrameRate"), 1)
                  + w.pack_msg(w.GENERAL_REQUEST, w.pack_general_request("NoSuchThing"), 2)
                  + w.pack_msg(w.REQUEST_FRAME, b"", 3)
                  + w.pack_msg(w.REQUEST_BODYDEFS, b"", 4))
        got = []
        while len(got) < 4:
            m = rd.read_msg()
            expect(m is not None, "connection closed")
            if m[0] != w.HEARTBEAT:
                got.append(m)
        expect(types_of(got) == [w.GENERAL_REPLY, w.UNRECOGNIZED_REQUEST, w.FRAME_OF_DATA,
                                 w.BODYDEFS], f"replies {[w.TYPE_NAMES.get(t) for t in types_of(got)]}")
        rate = struct.unpack("<f", got[0][2])[0]
        expect(rate > 0, f"GetContextFrameRate {rate}")
        last = R.drain.msgs(0)
        expect(got[2][2] == frames_of(last)[-1][2], "REQUEST_FRAME is not the newest frame")
        s.close()

    check("requests_tkfl", requests_tkfl)

    # ---------------- phase B: another take on the same upstream address
    def defs_changed():
        R.replay_b, _ = start_replay(TAKE_B, R.rport, ["--loop", "--wait-clients", "1"],
                                     "replay_b")

        def got_change():
            return w.DEFS_CHANGED in types_of(R.drain.msgs(0))
        wait_for(got_change, 15, "DEFS_CHANGED")
        wait_for(lambda: R.drain.frames(0) > R.frames_live + 5, 10,
                 "frames of the new take")
        for i in range(N_GOOD):
            msgs = R.drain.msgs(i)
            t = types_of(msgs)
            expect(t.count(w.DEFS_CHANGED) == 1, f"client {i}: {t.count(w.DEFS_CHANGED)} DEFS_CHANGED")
            k = t.index(w.DEFS_CHANGED)
            gen, defs = w.unpack_defs_changed(msgs[k][2])
            bodies = w.unpack_bodydefs(defs)
            expect(gen >= 2, f"generation {gen}")
            expect(len(bodies) == 1 and len(bodies[0][1]) == 41, f"new bodies {bodies[:1]}")
            expect(t[:k].count(w.FRAME_OF_DATA) == R.frames_live, "frames of the old take after "
                   "DEFS_CHANGED")
            after = frames_of(msgs[k:])
            expect(after, f"client {i}: no frames after DEFS_CHANGED")
            f = w.unpack_frame(after[0][2])
            expect(len(f["bodies"][0][1]) == 41, "a frame after DEFS_CHANGED has the old shape")
        expect(not any(R.drain.eof), "a client lost its connection over the upstream change")

    check("defs_changed", defs_changed)

    def relay():
        host, port = R.relay
        expect(host == "127.0.0.1" and port > 0, f"relay address {R.relay}")
        grp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        SOCKS.append(grp)
        grp.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        grp.bind((RELAY_GROUP_ADDR, group_port))
        mreq = socket.inet_aton(RELAY_GROUP_ADDR) + socket.inet_aton("127.0.0.1")
        grp.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        grp.settimeout(5)
        req = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        SOCKS.append(req)
        req.bind(("127.0.0.1", 0))
        req.settimeout(2)

        def replies(sock, quiet=0.5):
            out = []
            sock.settimeout(quiet)
            while True:
                try:
                    data, src = sock.recvfrom(65536)
                except socket.timeout:
                    return out
                expect(src == (host, port), f"reply from {src}, not the relay {R.relay}")
                out.append(w.unpack_dgram(data))

        req.sendto(w.pack_dgram(w.HELLO_WORLD, w.pack_me("sdk2 test")), (host, port))
        req.sendto(w.pack_dgram(w.REQUEST_BODYDEFS), (host, port))
        got = replies(req)
        expect([t for t, _ in got] == [w.HERE_I_AM, w.BODYDEFS],
               f"replies {[w.TYPE_NAMES.get(t) for t, _ in got]}")
        expect(w.unpack_me(got[0][1])[1][0] == 1, "HERE_I_AM version[0] is not 1")
        bodies = w.unpack_bodydefs(got[1][1])
        expect(len(bodies) == 1 and len(bodies[0][1]) == 41, f"relay BODYDEFS {bodies[:1]}")
        # Multicast frames, from the address that answers requests.
        frames = []
        deadline = time.monotonic() + 5
        while len(frames) < 20 and time.monotonic() < deadline:
            data, src = grp.recvfrom(65536)
            expect(src == (host, port), f"frame from {src}, not the relay {R.relay}")
            t, p = w.unpack_dgram(data)
            expect(t == w.FRAME_OF_DATA, f"group got {w.TYPE_NAMES.get(t)}")
            frames.append(w.unpack_frame(p))
        expect(len(frames) == 20, f"{len(frames)} multicast frames in 5 s")
        expect(all(len(f["bodies"][0][1]) == 41 for f in frames), "multicast frame shape")
        ifr = [f["iframe"] for f in frames]
        expect(ifr == sorted(ifr), "multicast frames out of order")
        # Exactly one reply per request, none to PUSH_BASEPOSITION, in request order.
        asks = [(w.REQUEST_FRAME, b""),
                (w.GENERAL_REQUEST, w.pack_general_request("GetContextFrameRate")),
                (w.PUSH_BASEPOSITION, b"\x00" * 16),
                (w.GENERAL_REQUEST, w.pack_general_request("NoSuchRequest")),
                (w.REQUEST_BODYDEFS, b""),
                (w.GENERAL_REQUEST, w.pack_general_request("GetUpAxis"))]
        for t, p in asks:
            req.sendto(w.pack_dgram(t, p), (host, port))
        got = replies(req, 1.0)
        want = [w.FRAME_OF_DATA, w.GENERAL_REPLY, w.UNRECOGNIZED_REQUEST, w.BODYDEFS,
                w.GENERAL_REPLY]
        expect([t for t, _ in got] == want,
               f"replies {[w.TYPE_NAMES.get(t) for t, _ in got]}, want 5 in request order")
        expect(struct.unpack("<f", got[1][1])[0] > 0, "GetContextFrameRate")
        expect(struct.unpack("<i", got[4][1])[0] == 2, "GetUpAxis is not Z (2)")
        # A client that never said HELLO_WORLD gets HERE_I_AM before its first answer, once.
        fresh = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        SOCKS.append(fresh)
        fresh.bind(("127.0.0.1", 0))
        fresh.sendto(w.pack_dgram(w.REQUEST_BODYDEFS), (host, port))
        fresh.sendto(w.pack_dgram(w.REQUEST_FRAME), (host, port))
        got = replies(fresh)
        expect([t for t, _ in got] == [w.HERE_I_AM, w.BODYDEFS, w.FRAME_OF_DATA],
               f"fresh client got {[w.TYPE_NAMES.get(t) for t, _ in got]}")
        c = counters(R.ctl)
        expect(c["relay_frames"] > 0 and c["relay_requests"] >= 9,
               f"relay counters frames {c['relay_frames']} requests {c['relay_requests']}")
        # Phase A ran at 2000 frames/s on a busy machine: a multicast frame the kernel cannot
        # take at once may be dropped (and counted); none may vanish or be trimmed.
        expect(c["relay_trimmed"] == 0, f"{c['relay_trimmed']} relay frames trimmed")
        expect(c["relay_frames"] + c["relay_dropped"] == c["frames_live"],
               f"relay frames {c['relay_frames']} + dropped {c['relay_dropped']} != "
               f"{c['frames_live']} frames released")

    check("relay", relay)

    def join(port: int) -> socket.socket:
        g = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        SOCKS.append(g)
        g.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        g.bind((RELAY_GROUP_ADDR, port))
        mreq = socket.inet_aton(RELAY_GROUP_ADDR) + socket.inet_aton("127.0.0.1")
        g.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP, mreq)
        g.settimeout(5)
        return g

    def reload_live():
        # A reload lowers max_clients below what is connected and moves the relay's group:
        # the clients connected keep their connections, a new one is refused, and frames go
        # to the new group.
        before = counters(R.ctl)
        connected = len(status_clients(status(R.ctl)))
        port2 = free_udp_port()
        g2 = join(port2)
        write_config(port2, max_clients=connected)
        rep = ctl_request(R.ctl, {"cmd": "reload"})
        expect(rep.get("ok") is True, f"reload: {rep}")
        s = connect(R.dport)
        hello(s, "after reload")
        m = w.Reader(s).read_msg()
        expect(m is not None and m[0] == w.ERROR, "a client over the new max_clients was let in")
        after = counters(R.ctl)
        expect(after["clients_rejected_full"] == before["clients_rejected_full"] + 1,
               "clients_rejected_full did not count the refusal")
        expect(len(status_clients(status(R.ctl))) == connected, "clients lost over the reload")
        data, src = g2.recvfrom(65536)
        expect(src == R.relay, f"frame on the new group from {src}")
        expect(w.unpack_dgram(data)[0] == w.FRAME_OF_DATA, "not a frame on the new group")
        st = status(R.ctl).get("relay", {})
        expect(st.get("group") == f"{RELAY_GROUP_ADDR}:{port2}", f"relay status group {st}")
        expect(not any(R.drain.eof), "a client lost its connection over the reload")

    check("reload_live", reload_live)

    def relay_oversized():
        # Frames of 6 bodies x 1000 markers (72 kB) cannot travel as one SDK2 datagram: the
        # relay drops them and counts it, TCP clients still get them whole.
        path = os.path.join(TMP, "big.trc")
        big_take(path, bodies=6, markers=1000, frames=20)
        before = counters(R.ctl)
        kill(R.replay_b)
        R.replay_c, _ = start_replay(path, R.rport, ["--loop", "--wait-clients", "1"],
                                     "replay_c")
        wait_for(lambda: types_of(R.drain.msgs(0)).count(w.DEFS_CHANGED) == 2, 15,
                 "DEFS_CHANGED of the big take")

        def big_frames():
            t = R.drain.msgs(0)
            k = len(t) - 1 - types_of(t)[::-1].index(w.DEFS_CHANGED)
            return [m for m in t[k:] if m[0] == w.FRAME_OF_DATA]
        fr = wait_for(lambda: len(big_frames()) >= 10 and big_frames(), 15, "big frames")
        expect(len(fr[0][2]) > w.SDK2_MAX_PAYLOAD, f"big frame of {len(fr[0][2])} bytes")
        f = w.unpack_frame(fr[0][2])
        expect([len(b[1]) for b in f["bodies"]] == [1000] * 6, "big frame shape")
        c = counters(R.ctl)
        expect(c["relay_dropped"] - before["relay_dropped"] >= 10,
               f"relay_dropped went from {before['relay_dropped']} to {c['relay_dropped']}")
        expect(c["relay_trimmed"] == 0, "a frame with nothing to trim was counted as trimmed")
        req = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        SOCKS.append(req)
        req.bind(("127.0.0.1", 0))
        req.settimeout(2)
        req.sendto(w.pack_dgram(w.HELLO_WORLD, w.pack_me("big")), R.relay)
        req.sendto(w.pack_dgram(w.REQUEST_FRAME), R.relay)
        req.sendto(w.pack_dgram(w.REQUEST_BODYDEFS), R.relay)
        got = [w.unpack_dgram(req.recvfrom(65536)[0]) for _ in range(3)]
        expect([t for t, _ in got] == [w.HERE_I_AM, w.FRAME_OF_DATA, w.BODYDEFS],
               f"replies {[w.TYPE_NAMES.get(t) for t, _ in got]}")
        expect(w.unpack_frame(got[1][1])["bodies"] == [],
               "REQUEST_FRAME got a frame that is not the newest (it could not be relayed)")
        expect(len(w.unpack_bodydefs(got[2][1])) == 6, "relay BODYDEFS of the big take")

    check("relay_oversized", relay_oversized)

    def daemon_alive():
        expect(R.daemon.poll() is None, f"takefilld exited: {stderr_of(R.daemon)}")

    check("daemon_alive", daemon_alive)
    R.drain.stop = True
    R.trickle.stop = True


def main() -> int:
    if not proc.check_binaries({"TAKEFILL": TAKEFILL, "TAKEFILLD": TAKEFILLD}):
        return 1
    try:
        run()
    except Exception as e:  # noqa: BLE001 - a failure outside the cases fails the run
        print(f"FAIL run: {e}")
        traceback.print_exc(file=sys.stderr)
        FAILED.append("run")
    finally:
        kill_all()
    return proc.finish(TMP, len(FAILED))


if __name__ == "__main__":
    proc.guarded(main, kill_all)
