"""soaklib: the soak run of issue 6 (item 2), shared by tests/integration/test_soak.py (the
10-minute minimum) and tools/soak (longer runs with a summary for docs/RELIABILITY.md).

One run: a 2-body 120 Hz take played by `takefill replay --speed X --loop` (hidden spans every
loop) into a real takefilld (a solo take for one body, a 10 s ring, a small queue limit), with
`takefill record` on both channels and raw clients (sdk2wire framing, all in one selector
loop) that keep up on both channels from before the first frame to the end ("keepers"). At
random points of stream time (fixed seed), with the live keeper's frame count as the clock:
upstream disconnects (the replay is killed with SIGKILL, mid-packet, and started again on the
same port; the daemon reconnects), client churn (clients that come and go mid-stream on
either channel, leaving cleanly or abruptly, or leave before they subscribe), slow clients
(one that stops reading and one that reads slowly: both cut off; latest-only ones that read
slowly: thinned). At the end every client's stream is checked against the keepers' and
against the daemon's per-client accounting, the daemon's totals are checked, and VmRSS is
compared between the moment the ring is full and the end.

    run(opts, log) -> Result: .fails (list of failed checks; empty = pass), .summary (dict),
        .lines (the printable summary); see Opts for the knobs.

Standard library only."""

from __future__ import annotations

import json
import os
import random
import selectors
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from array import array

sys.dont_write_bytecode = True
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402
import sdk2wire as w  # noqa: E402
import takefile as tk  # noqa: E402

RATE = 120.0
FIRST_FRAME = 1
# Jumper: markers of Sample_Jump2.c3d (Cortex 8, 120 Hz, no gaps), only names that occur
# once there. Walker: markers of Walking_Hybrid_1_2.c3d (240 Hz, taken every second row),
# real gaps of their own at the start of the take (so spans across every loop boundary) and
# two inside it.
JUMPER = ["THEA", "FHEA", "RHEA", "RSHO", "ROFF", "RELB", "RWRI", "LSHO", "LELB", "LWRI",
          "RASI", "LASI", "VSAC", "RTHI", "RSHA", "RHEE", "LTHI", "LSHA", "LHEE", "VPEL"]
WALKER = ["L_SHANK_4", "L_SHANK_3", "L_MT_1", "L_SHANK_1", "L_HEEL", "L_SHANK_2", "R_MT_5",
          "L_MT_5"]
# Rows of the 264-row take hidden on every loop (replay --hide): long spans the solo take
# fills on the thread pool (two of them overlapping), and a short one the spline fills.
HIDES = [("Jumper:RSHO", 30, 40), ("Jumper:RTHI", 110, 60),
         ("Jumper:THEA", 140, 24), ("Jumper:LELB", 200, 8)]
QUEUE_LIMIT = 256 * 1024
HDR = struct.Struct("<4sHHII")


class Opts:
    def __init__(self, takefill: str, takefilld: str, data: str, tmp: str, minutes: float = 10,
                 seed: int | None = None, speed: float = 36.0, verbose: bool = False):
        self.takefill, self.takefilld, self.data, self.tmp = takefill, takefilld, data, tmp
        self.minutes = minutes
        self.seed = seed if seed is not None else random.SystemRandom().randrange(1, 1 << 31)
        self.speed = speed
        self.verbose = verbose


class Result:
    def __init__(self):
        self.fails: list[str] = []
        self.summary: dict = {}
        self.lines: list[str] = []

    def check(self, cond, why: str) -> bool:
        if not cond:
            self.fails.append(why)
        return bool(cond)


# ---------------------------------------------------------------- the takes
def _convert(opts: Opts, src: str, out: str, extra=()) -> tk.Trc:
    subprocess.run([opts.takefill, "convert", os.path.join(opts.data, src), out, *extra],
                   check=True, capture_output=True, timeout=60)
    return tk.read_trc(out)


def make_takes(opts: Opts) -> tuple[str, str]:
    """The 2-body stream take (264 rows at 120 Hz) and Jumper's solo take (the same jump
    played at 0.9 of its speed, linearly resampled), both TRC in opts.tmp."""
    sj = _convert(opts, "Sample_Jump2.c3d", os.path.join(opts.tmp, "sj.trc"))
    wh = _convert(opts, "Walking_Hybrid_1_2.c3d", os.path.join(opts.tmp, "wh.trc"),
                  ["--every", "2"])
    n = len(sj.rows)
    assert len(wh.rows) >= n, f"Walking_Hybrid_1_2 every 2nd row: {len(wh.rows)} rows < {n}"
    ji = [sj.names.index(m) for m in JUMPER]
    wi = [wh.names.index(m) for m in WALKER]
    names = [f"Jumper:{m}" for m in JUMPER] + [f"Walker:{m}" for m in WALKER]
    rows = [[sj.rows[t][i] for i in ji] + [wh.rows[t][i] for i in wi] for t in range(n)]
    take = os.path.join(opts.tmp, "soak-take.trc")
    tk.write_trc(take, names, rows, RATE, FIRST_FRAME)
    solo_rows = []
    t = 0.0
    while t <= n - 1:
        a = int(t)
        b = min(a + 1, n - 1)
        u = t - a
        row = []
        for i in ji:
            p, q = sj.rows[a][i], sj.rows[b][i]
            row.append(None if p is None or q is None else
                       tuple(p[k] + (q[k] - p[k]) * u for k in range(3)))
        solo_rows.append(row)
        t += 0.9
    solo = os.path.join(opts.tmp, "soak-solo-jumper.trc")
    tk.write_trc(solo, JUMPER, solo_rows, RATE, 1)
    return take, solo


# ---------------------------------------------------------------- raw clients
KINDS = {
    # kind: (kept up, description)
    "keeper": (True, "on from before the first frame to the end, reads everything"),
    "visitor": (True, "joins mid-stream, reads everything, leaves cleanly (half-close, "
                      "reads to EOF)"),
    "abrupt": (False, "joins mid-stream, reads, stops reading, closes with data unread "
                      "(a reset while the daemon writes)"),
    "hello_only": (False, "HELLO_WORLD, never subscribes, leaves"),
    "bare": (False, "connects and leaves without a word"),
    "stopper": (False, "subscribes, reads a while, stops reading: cut off"),
    "slowpoke": (False, "reads at 32 KB/s: cut off"),
    "thin": (False, "latest only (SUBSCRIBE flag bit 0), reads at 32 KB/s: thinned"),
}
SLOW_BPS = 32 * 1024
# A latest-only slow reader stays at least this long (wall time), so the backlog outgrows the
# kernel's socket buffers and the daemon's queue limit and it gets thinned.
THIN_MIN_S = 5.0
# After the last planned frame the stream goes on, for at most this long, until every slow
# client has been cut off or thinned.
SLOW_GRACE_S = 20.0
# VmRSS tolerances (kB), see check_all.
RSS_TOL_FULL = 4096
RSS_TOL_HALF = 2048


class Client:
    """One raw client in the main selector loop: every message is parsed (header seq
    checked), every FRAME_OF_DATA kept as (iFrame, hash of its payload)."""

    def __init__(self, idx: int, kind: str, channel: int | None, start: int, stay: int,
                 latest: bool = False):
        self.idx, self.kind, self.channel, self.latest = idx, kind, channel, latest
        self.start, self.stay = start, stay   # in live keeper frames
        self.sock: socket.socket | None = None
        self.addr = ""
        self.buf = bytearray()
        self.iframes = array("i")
        self.keys = array("q")
        self.types: dict[int, int] = {}
        self.next_seq = 0
        self.seq_errors: list[str] = []
        self.errors: list[str] = []      # ERROR messages received
        self.proto: list[str] = []       # protocol surprises
        self.patches = 0
        self.state = "new"               # new, reading, paused, closing, done
        self.reading = False
        self.tokens = 0.0
        self.t_tok = 0.0
        self.leave_at: int | None = None   # live keeper frame count to leave at
        self.pause_after: int | None = None
        self.connected_at = self.left_at = None   # live keeper counts
        self.t_connect = 0.0
        self.eof = False
        self.departed: dict | None = None
        self.live_entry: dict | None = None

    @property
    def frames(self) -> int:
        return len(self.iframes)

    def connect(self, port: int, now_count: int) -> None:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if self.kind in ("stopper", "slowpoke", "thin"):
            # A small receive buffer: the backlog builds up in the daemon, not in our kernel.
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16384)
        s.settimeout(5)
        s.connect(("127.0.0.1", port))
        h, p = s.getsockname()
        self.addr = f"{h}:{p}"
        self.sock = s
        self.connected_at = now_count
        self.t_connect = time.monotonic()
        if self.kind == "bare":
            return
        out = w.pack_msg(w.HELLO_WORLD, w.pack_me(f"soak {self.kind} {self.idx}"), 0)
        if self.kind != "hello_only":
            out += w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(self.channel,
                                                            1 if self.latest else 0), 1)
        s.sendall(out)
        s.setblocking(False)

    def feed(self, data: bytes) -> None:
        buf = self.buf
        buf += data
        off, n = 0, len(buf)
        while n - off >= 16:
            magic, ver, ptype, length, seq = HDR.unpack_from(buf, off)
            if magic != b"TKFL" or ver != 1:
                self.proto.append(f"bad header at message {self.next_seq}")
                buf.clear()
                return
            end = off + 16 + length
            if end > n:
                break
            if seq != self.next_seq and len(self.seq_errors) < 5:
                self.seq_errors.append(f"seq {seq}, expected {self.next_seq}")
            self.next_seq = seq + 1
            self.types[ptype] = self.types.get(ptype, 0) + 1
            if ptype == w.FRAME_OF_DATA:
                if not self.types.get(w.BODYDEFS):
                    self.proto.append("FRAME_OF_DATA before BODYDEFS")
                self.iframes.append(int.from_bytes(buf[off + 16:off + 20], "little", signed=True))
                self.keys.append(hash(bytes(buf[off + 16:end])))
            elif ptype == w.PATCH:
                self.patches += 1
            elif ptype == w.ERROR:
                try:
                    self.errors.append(w.unpack_error(bytes(buf[off + 16:end]))[1])
                except w.WireError as e:
                    self.proto.append(f"bad ERROR: {e}")
            off = end
        del buf[:off]


class StatusPoller(threading.Thread):
    """Asks the daemon for its status every `period` s: keeps the newest, every departed
    client (by its index in departed_total order, so none is missed while fewer than 64 leave
    between two polls) and VmRSS samples with the ring state."""

    def __init__(self, d: proc.Daemon, period: float = 0.2):
        super().__init__(daemon=True)
        self.d, self.period = d, period
        self.lock = threading.Lock()
        self.latest: dict | None = None
        self.departed: dict[int, dict] = {}
        self.missed_departed = 0
        self.rss: list[tuple[float, int, bool]] = []   # (time, kB, ring full)
        self.ring_full_at: float | None = None
        self.stop = False
        self.error: str | None = None
        self.polls = 0

    def poll_once(self) -> dict:
        st = self.d.status()
        rss = read_rss(self.d.proc.pid)
        ring = st.get("ring", {}).get("bodies", [])
        full = bool(ring) and all(b.get("count") == b.get("capacity") for b in ring)
        cl = st.get("clients", {})
        gone = cl.get("departed", [])
        total = int(cl.get("departed_total", 0))
        with self.lock:
            self.latest = st
            self.polls += 1
            first = total - len(gone)
            for i, e in enumerate(gone):
                self.departed.setdefault(first + i, e)
            seen_before = [k for k in self.departed if k < first]
            # Indices below `first` that we never saw were overwritten between two polls.
            self.missed_departed = first - len(seen_before) if first > 0 else 0
            if rss is not None:
                self.rss.append((time.monotonic(), rss, full))
                if full and self.ring_full_at is None:
                    self.ring_full_at = time.monotonic()
        return st

    def run(self) -> None:
        while not self.stop:
            try:
                self.poll_once()
            except Exception as e:  # noqa: BLE001 - reported by the main loop
                if self.d.proc.poll() is not None:
                    self.error = f"takefilld exited (rc {self.d.proc.returncode})"
                    return
                self.error = f"status: {e}"
            time.sleep(self.period)

    def snapshot(self):
        with self.lock:
            return self.latest, dict(self.departed)


def read_rss(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def under_asan(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/maps") as f:
            return "libasan" in f.read()
    except OSError:
        return False


def counter(st: dict, name: str) -> int:
    c = st.get("counters", {}).get(name)
    return int(c.get("value") if isinstance(c, dict) else (c or 0))


# ---------------------------------------------------------------- the run
class Soak:
    def __init__(self, opts: Opts, log):
        self.o = opts
        self.log = log
        self.rng = random.Random(opts.seed)
        self.P = proc.Procs(opts.tmp)
        self.R = Result()
        self.F = int(round(opts.minutes * 60 * RATE))
        self.sel = selectors.DefaultSelector()
        self.clients: list[Client] = []
        self.active: list[Client] = []
        self.replay: subprocess.Popen | None = None
        self.rport = 0
        self.disconnects = 0
        self.restart_pending = False
        self.events: list[tuple[int, str, dict]] = []
        self.timeline: list[str] = []

    def say(self, text: str) -> None:
        if self.o.verbose:
            self.log(text)

    # ---- processes
    def start_replay(self, wait_clients: int, port: int) -> None:
        args = [self.o.takefill, "replay", self.take, "--loop", "--speed", str(self.o.speed),
                "--wait-clients", str(wait_clients), "--listen", f"127.0.0.1:{port}"]
        for name, start, length in HIDES:
            args += ["--hide", f"{name}@{start}+{length}"]
        p = self.P.spawn(args, f"replay{self.disconnects}", proc.clean_env())
        parts = proc.read_lines(p, 1, 15)[0].split()
        assert parts[:2] == ["listening", "tcp"], f"replay said {parts}"
        self.replay = p
        self.rport = int(parts[2].rsplit(":", 1)[1])

    def kill_replay(self, sig=signal.SIGKILL) -> None:
        p = self.replay
        if p and p.poll() is None:
            p.send_signal(sig)
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)

    # ---- the schedule
    def plan(self) -> None:
        F, rng = self.F, self.rng
        m = self.o.minutes
        # Upstream disconnects: about 1.2 per stream minute, at least 2, 5 s of stream apart.
        nd = max(2, int(round(1.2 * m)))
        pos: list[int] = []
        while len(pos) < nd:
            p = rng.randrange(int(0.04 * F), int(0.92 * F))
            if all(abs(p - q) > 600 for q in pos):
                pos.append(p)
        for p in pos:
            self.events.append((p, "disconnect", {}))

        def spawn(kind, n, lo, hi, stay_lo, stay_hi, **kw):
            for _ in range(n):
                at = rng.randrange(int(lo * F), int(hi * F))
                ch = kw.get("channel", rng.randrange(2))
                stay = rng.randrange(stay_lo, stay_hi)
                self.events.append((at, "client", dict(kind=kind, channel=ch, stay=stay,
                                                       latest=kw.get("latest", False))))
        per = max(1, int(round(m)))
        spawn("visitor", 8 * per, 0.0, 0.97, 1, 60 * 120)
        spawn("abrupt", 2 * per, 0.0, 0.97, 1, 20 * 120)
        spawn("hello_only", 1 * per, 0.0, 0.97, 0, 1)
        spawn("bare", 1 * per, 0.0, 0.97, 0, 1)
        # Slow ones early enough that the stream goes on long enough to cut them off.
        spawn("stopper", max(2, int(0.4 * m)), 0.02, 0.65, 120, 10 * 120)
        spawn("slowpoke", max(1, int(0.3 * m)), 0.02, 0.65, 0, 1)
        spawn("thin", max(2, int(0.4 * m)), 0.02, 0.80, 10 * 120, 40 * 120, latest=True)
        self.events.sort(key=lambda e: e[0])

    # ---- clients
    def add_client(self, kind: str, channel, stay: int, latest: bool, now: int) -> Client:
        c = Client(len(self.clients), kind, channel, now, stay, latest)
        c.connect(self.d.port, now)
        self.clients.append(c)
        if kind in ("bare", "hello_only"):
            # Leaves at once (hello_only after the daemon's answer has had a moment).
            c.leave_at = now if kind == "bare" else now + 12
        elif kind in ("visitor", "abrupt", "thin"):
            c.leave_at = now + stay
            if kind == "abrupt":
                # It stops reading a little before it closes, so the close finds data unread
                # and resets the connection while the daemon is writing to it.
                c.pause_after = max(1, stay - 60)
        elif kind == "stopper":
            c.pause_after = stay
        c.t_tok = time.monotonic()
        if kind != "bare":
            self.sel.register(c.sock, selectors.EVENT_READ, c)
            c.reading = True
        c.state = "reading"
        self.active.append(c)
        self.say(f"  [{now}] client {c.idx} {kind} ch{channel}{' latest' if latest else ''} "
                 f"{c.addr}")
        return c

    def set_reading(self, c: Client, on: bool) -> None:
        if on and not c.reading:
            self.sel.register(c.sock, selectors.EVENT_READ, c)
        elif not on and c.reading:
            self.sel.unregister(c.sock)
        c.reading = on

    def finish_client(self, c: Client, now: int) -> None:
        if c.reading:
            self.sel.unregister(c.sock)
            c.reading = False
        try:
            c.sock.close()
        except OSError:
            pass
        c.state = "done"
        c.left_at = now
        if c in self.active:
            self.active.remove(c)

    def leave(self, c: Client, now: int) -> None:
        """Clean leave: half-close, then read until the daemon closes."""
        if c.kind in ("abrupt", "bare", "hello_only"):
            self.say(f"  [{now}] client {c.idx} {c.kind} closes")
            self.finish_client(c, now)
            return
        try:
            c.sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        c.state = "closing"
        c.left_at = now
        self.set_reading(c, True)

    @staticmethod
    def throttled(c: Client) -> bool:
        return c.kind in ("slowpoke", "thin") and c.state == "reading"

    def on_readable(self, c: Client) -> None:
        n = int(c.tokens) if self.throttled(c) else 1 << 20
        try:
            data = c.sock.recv(n)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            if c.kind != "abrupt":
                c.proto.append(f"recv: {e}")
            data = b""
        if self.throttled(c):
            c.tokens -= len(data)
        if not data:
            c.eof = True
            self.finish_client(c, self.keeper0.frames)
            return
        c.feed(data)

    def pump(self, timeout: float) -> None:
        """One select over the clients that may read now. A slow reader earns SLOW_BPS of
        reading per second and is left out of the select while it has less than 4 KB."""
        now_t = time.monotonic()
        for c in self.active:
            if self.throttled(c):
                c.tokens = min(c.tokens + (now_t - c.t_tok) * SLOW_BPS, SLOW_BPS / 10)
                c.t_tok = now_t
                self.set_reading(c, c.tokens >= 4096)
        if not self.sel.get_map():
            time.sleep(timeout)
            return
        for key, _ in self.sel.select(timeout):
            self.on_readable(key.data)

    # ---- main
    def run(self) -> Result:
        R, o = self.R, self.o
        t_begin = time.monotonic()
        self.take, self.solo = make_takes(o)
        self.plan()
        cfg = {"ring": {"seconds": 10},
               "upstream": {"reconnect_min_ms": 20, "reconnect_max_ms": 200,
                            "stall_ms": 2000},
               "downstream": {"queue_limit": QUEUE_LIMIT, "max_clients": 64,
                              "heartbeat_ms": 500},
               "fill": {"latency_budget_s": 1.0},
               "log": {"level": "info"}}
        cfg_path = os.path.join(o.tmp, "soak.json")
        with open(cfg_path, "w") as f:
            json.dump(cfg, f)
        try:
            return self._run(cfg_path, t_begin)
        finally:
            self.cleanup()

    def cleanup(self) -> None:
        for c in self.clients:
            try:
                if c.sock:
                    c.sock.close()
            except OSError:
                pass
        self.P.kill_all()

    def _run(self, cfg_path: str, t_begin: float) -> Result:
        R, o = self.R, self.o
        self.start_replay(2, 0)
        port = self.rport
        self.d = d = proc.Daemon(self.P, o.takefilld,
                                 ["--config", cfg_path, "--upstream", f"tcp://127.0.0.1:{port}",
                                  "--solo", f"Jumper={self.solo}"], "takefilld")
        proc.wait_until(lambda: d.status()["upstream"]["state"] in ("streaming", "stalled"), 15,
                        "the daemon to get BODYDEFS")
        asan = under_asan(d.proc.pid)
        self.rec = {}
        for ch, name in ((0, "live"), (1, "corrected")):
            out = os.path.join(o.tmp, f"rec-{name}.c3d")
            self.rec[ch] = (self.P.spawn([o.takefill, "record", "--connect",
                                          f"127.0.0.1:{d.port}", "--channel", name, "--out",
                                          out], f"rec-{name}", proc.clean_env()), out)
        self.keeper0 = self.add_client("keeper", 0, 0, False, 0)
        self.keeper1 = self.add_client("keeper", 1, 0, False, 0)

        def all_streaming():
            cl = d.status()["clients"]["clients"]
            return sum(c["state"] == "streaming" for c in cl) >= 4
        proc.wait_until(all_streaming, 15, "recorders and keepers subscribed")
        poller = StatusPoller(d)
        poller.start()
        # The replay's second HELLO_WORLD: it starts playing.
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me("soak starter"), 0))
        t, _, _ = w.Reader(s).read_msg()
        s.close()
        assert t == w.HERE_I_AM, f"replay answered HELLO_WORLD with {t}"
        self.log(f"soak: seed {o.seed}, {o.minutes:g} min of stream ({self.F} frames at "
                 f"{RATE:g} Hz) at --speed {o.speed:g}; {sum(e[1] == 'disconnect' for e in self.events)} "
                 f"disconnects and {sum(e[1] == 'client' for e in self.events)} clients planned"
                 f"{' (takefilld under ASan)' if asan else ''}")
        t_stream = self.t_stream = time.monotonic()
        # Generous: the run is ~F / (120 * speed) s of wall time plus the restarts.
        wall_cap = 60 + 4 * self.F / (RATE * o.speed)
        ev = 0
        last_count, last_progress = 0, time.monotonic()
        t_cut, cut = 0.0, set()
        t_done = None   # when the live keeper reached F frames
        while True:
            self.pump(0.005)
            now = self.keeper0.frames
            tn = time.monotonic()
            if now >= self.F and t_done is None:
                t_done = tn
            slow = [c for c in self.active if c.state in ("reading", "paused")
                    and c.kind in ("stopper", "slowpoke", "thin")]
            if t_done is not None and (not slow or tn - t_done > SLOW_GRACE_S):
                break
            if now != last_count:
                last_count, last_progress = now, tn
            if tn - last_progress > 15:
                raise AssertionError(f"no live frame for 15 s at frame {now}; daemon "
                                     f"{'alive' if d.alive() else 'dead'}; replay rc "
                                     f"{self.replay.poll()}; poller {poller.error}")
            if tn - t_stream > wall_cap:
                raise AssertionError(f"stream not done after {wall_cap:.0f} s ({now} of "
                                     f"{self.F} frames)")
            if not d.alive():
                raise AssertionError(f"takefilld died: {proc.stderr_of(d.proc, 3000)}")
            latest, _ = poller.snapshot()
            if self.restart_pending and latest is not None and \
                    counter(latest, "upstream_reconnects") >= self.disconnects:
                self.restart_pending = False
            while t_done is None and ev < len(self.events) and self.events[ev][0] <= now:
                at, what, kw = self.events[ev]
                if what == "disconnect":
                    if self.restart_pending:
                        break  # the previous reconnect first
                    self.disconnects += 1
                    self.say(f"  [{now}] upstream disconnect {self.disconnects}")
                    self.kill_replay(signal.SIGKILL)
                    time.sleep(self.rng.uniform(0, 0.15))
                    self.start_replay(1, port)
                    self.restart_pending = True
                else:
                    self.add_client(kw["kind"], kw["channel"], kw["stay"], kw["latest"], now)
                ev += 1
            # Per-client decisions; the slow ones look for their cut in the departed list.
            if tn - t_cut > 0.05:
                t_cut = tn
                _, gone = poller.snapshot()
                cut = {e["address"] for e in gone.values()
                       if e.get("why", "").startswith("cut off")}
            for c in list(self.active):
                if c.state == "reading":
                    if c.kind == "thin":
                        if (now >= c.leave_at or t_done is not None) and \
                                tn - c.t_connect >= THIN_MIN_S:
                            self.leave(c, now)
                    elif c.leave_at is not None and now >= c.leave_at:
                        self.leave(c, now)
                    elif c.pause_after is not None and (c.frames >= c.pause_after or
                                                        t_done is not None):
                        c.state = "paused"
                        self.set_reading(c, False)
                        self.say(f"  [{now}] client {c.idx} {c.kind} stops reading")
                    elif c.kind == "slowpoke" and c.addr in cut:
                        c.state = "drain"
                        self.set_reading(c, True)
                        self.say(f"  [{now}] client {c.idx} slowpoke was cut off; drains")
                elif c.state == "paused" and c.kind == "abrupt":
                    if now >= c.leave_at or t_done is not None:
                        self.leave(c, now)
                elif c.state == "paused" and c.addr in cut:
                    c.state = "drain"
                    self.set_reading(c, True)
                    self.say(f"  [{now}] client {c.idx} stopper was cut off; drains")
        t_stream_end = self.t_stream_end = time.monotonic()
        # ---- the end: upstream stops, the corrected channel drains, everyone leaves.
        self.kill_replay(signal.SIGTERM)
        replay_err = proc.stderr_of(self.replay)

        def settled():
            st = d.status()
            fill = st.get("fill", {})
            jobs = fill.get("jobs", {})
            ok = (counter(st, "frames_corrected") == counter(st, "frames_live") and
                  not fill.get("held_frames") and not jobs.get("running") and
                  not jobs.get("queued"))
            return st if ok else None
        end_deadline = time.monotonic() + 20
        st = None
        while time.monotonic() < end_deadline:
            self.pump(0.01)
            st = settled()
            if st:
                break
        R.check(st is not None, "the corrected channel did not drain within 20 s of the end")
        # Slow clients not cut off by now never will be (no more frames): a failed check.
        for c in self.active:
            if c.state in ("paused",) or (c.kind == "slowpoke" and c.state == "reading"):
                R.check(False, f"client {c.idx} ({c.kind}, {c.addr}) was not cut off by the "
                               f"end of the stream")
                c.state = "drain"
                self.set_reading(c, True)
        # Kept-up clients read what is on its way (the daemon's queue for them empty).
        live = {e["address"]: e for e in d.status()["clients"]["clients"]}
        drain_deadline = time.monotonic() + 10
        while time.monotonic() < drain_deadline:
            self.pump(0.01)
            live = {e["address"]: e for e in d.status()["clients"]["clients"]}
            pend = [c for c in self.active if c.kind in ("keeper", "visitor")
                    and c.state == "reading"
                    and (c.addr not in live or live[c.addr]["queued_bytes"]
                         or live[c.addr]["frames_written"] != c.frames)]
            if not pend:
                break
        for c in self.active:
            if c.addr in live:
                c.live_entry = live[c.addr]
        # The recorders' entries: the two streaming clients that are not ours.
        ours = {c.addr for c in self.clients}
        recs = [e for e in live.values() if e["address"] not in ours and e["state"] == "streaming"]
        final_status = d.status()
        rss_end = read_rss(d.proc.pid)
        for c in list(self.active):
            if c.state in ("reading", "drain"):
                if c.kind in ("abrupt", "bare", "hello_only"):
                    self.finish_client(c, self.keeper0.frames)
                else:
                    self.leave(c, self.keeper0.frames)
        leave_deadline = time.monotonic() + 10
        while self.active and time.monotonic() < leave_deadline:
            self.pump(0.01)
        R.check(not self.active, f"{len(self.active)} clients not closed by the daemon after "
                                 f"their half-close: {[c.idx for c in self.active]}")
        n_ours = len(self.clients)

        def all_departed():
            poller.poll_once()
            _, g = poller.snapshot()
            addrs = [e["address"] for e in g.values()]
            return all(c.addr in addrs for c in self.clients) or None
        try:
            proc.wait_until(all_departed, 10, "every client in status departed")
        except AssertionError as e:
            R.check(False, str(e))
        poller.stop = True
        poller.join(2)
        last, gone = poller.snapshot()
        # ---- the daemon stops; the recorders end with it.
        d.stop()
        rec_lines = {}
        for ch, (p, out) in self.rec.items():
            try:
                rc = p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                rc = None
            line = [ln for ln in proc.stderr_of(p).splitlines() if ln.startswith("recorded ")]
            rec_lines[ch] = (rc, line[0] if line else proc.stderr_of(p, 300))
            try:
                os.remove(out)
            except OSError:
                pass
        wall = time.monotonic() - t_begin
        self.check_all(final_status, last, gone, recs, rec_lines, poller, rss_end, asan,
                       n_ours, replay_err)
        s = self.R.summary
        s.update(seed=o.seed, speed=o.speed, wall_s=round(wall, 1),
                 stream_wall_s=round(t_stream_end - t_stream, 1), asan=asan)
        self.R.lines = summary_lines(s)
        return self.R

    # ---- checks
    def check_all(self, st, last, gone, recs, rec_lines, poller, rss_end, asan, n_ours,
                  replay_err) -> None:
        R = self.R
        k0, k1 = self.keeper0, self.keeper1
        live, corr = counter(st, "frames_live"), counter(st, "frames_corrected")
        fin = counter(st, "frames_in")
        drops = {k: v["value"] for k, v in st["counters"].items() if k.startswith("drop_")}
        R.check(fin == live + sum(drops.values()),
                f"frames_in {fin} != frames_live {live} + drops {drops}")
        R.check(not any(drops.values()), f"frames dropped at the daemon: {drops}")
        R.check(corr == live, f"frames_corrected {corr} != frames_live {live}")
        R.check(st.get("fill", {}).get("held_frames") == 0,
                f"fill.held_frames {st.get('fill', {}).get('held_frames')} at the end")
        R.check(live >= self.F, f"frames_live {live} < {self.F} (10 min of stream)")
        rec = counter(st, "upstream_reconnects")
        R.check(rec == self.disconnects,
                f"upstream_reconnects {rec} != the {self.disconnects} disconnects caused")
        R.check(counter(st, "defs_changes") == 0,
                f"defs_changes {counter(st, 'defs_changes')}: the same BODYDEFS after every "
                f"reconnect must not count as a change")
        R.check(counter(st, "upstream_decode_errors") == 0,
                f"upstream_decode_errors {counter(st, 'upstream_decode_errors')}")
        # The keepers: every frame the daemon released, once and in order.
        R.check(k0.frames == live, f"live keeper got {k0.frames} frames, frames_live {live}")
        R.check(k1.frames == corr, f"corrected keeper got {k1.frames} frames, "
                                   f"frames_corrected {corr}")
        R.check(k0.iframes == k1.iframes, "the corrected keeper's iFrames differ from the live "
                                          f"keeper's (first difference at "
                                          f"{first_diff(k0.iframes, k1.iframes)})")
        runs = sessions(k0.iframes)
        R.check(len(runs) == self.disconnects + 1,
                f"live keeper: {len(runs)} upstream sessions in its iFrames, expected "
                f"{self.disconnects + 1}")
        bad = [(a, b) for a, b in runs[1:] if k0.iframes[a] != FIRST_FRAME]
        R.check(not bad, f"sessions after a restart not starting at iFrame {FIRST_FRAME}: "
                         f"{bad[:3]}")
        R.check(k1.patches == counter(st, "patches_sent"),
                f"corrected keeper got {k1.patches} PATCHes, patches_sent "
                f"{counter(st, 'patches_sent')}")
        # Every client: its departed entry (why, accounting) against what it received.
        entries: dict[str, list[dict]] = {}
        for i in sorted(gone):
            entries.setdefault(gone[i]["address"], []).append(gone[i])
        R.check(poller.missed_departed == 0,
                f"{poller.missed_departed} departed entries overwritten between two polls")
        total = int(last["clients"]["departed_total"]) if last else -1
        R.check(total == len(gone), f"departed_total {total}, {len(gone)} departed entries "
                                    f"collected")
        pos = {0: {k: i for i, k in enumerate(k0.keys)}, 1: {k: i for i, k in enumerate(k1.keys)}}
        keep = {0: k0, 1: k1}
        by_why: dict[str, int] = {}
        kinds: dict[str, int] = {}
        slow_cut, dropped_latest, thinned = 0, 0, 0
        for c in self.clients:
            kinds[c.kind] = kinds.get(c.kind, 0) + 1
            lst = entries.get(c.addr, [])
            e = lst.pop(0) if lst else None
            name = f"client {c.idx} ({c.kind}, ch{c.channel}, {c.addr})"
            if not R.check(e is not None, f"{name}: no departed entry"):
                continue
            c.departed = e
            why = e["why"]
            self.say(f"  {name}: received {c.frames}, {entry_counts(e)}, "
                     f"{e['connected_s']} s, {why}")
            wkey = "cut off: client too slow" if why.startswith("cut off: client too slow") \
                else why
            by_why[wkey] = by_why.get(wkey, 0) + 1
            # Every client left while the daemon ran: its why must say why it left.
            R.check(why != "daemon stopping",
                    f"{name}: departed while the daemon ran, but why is {why!r} "
                    f"({entry_counts(e)})")
            off, sent, drp, ref = (e["frames_offered"], e["frames_sent"], e["frames_dropped"],
                                   e["frames_refused"])
            wr, uns = e["frames_written"], e["frames_unsent"]
            R.check(sent + drp + ref == off, f"{name}: sent {sent} + dropped {drp} + refused "
                                             f"{ref} != offered {off}")
            R.check(wr + uns == sent, f"{name}: written {wr} + unsent {uns} != sent {sent}")
            R.check(c.frames <= wr, f"{name}: received {c.frames} > written {wr}")
            R.check(not c.seq_errors, f"{name}: TKFL seq gaps {c.seq_errors}")
            R.check(not c.proto, f"{name}: {c.proto[:3]}")
            if c.kind in ("bare", "hello_only"):
                R.check(e["channel"] is None and off == 0,
                        f"{name}: never subscribed, but channel {e['channel']}, offered {off}")
                continue
            chname = "live" if c.channel == 0 else "corrected"
            R.check(e["channel"] == chname and e["latest_only"] == c.latest,
                    f"{name}: departed says channel {e['channel']}, latest_only "
                    f"{e['latest_only']}")
            R.check(wr <= off, f"{name}: written {wr} > offered {off}")
            p = pos[c.channel]
            idx = [p.get(k, -1) for k in c.keys]
            missing = sum(i < 0 for i in idx)
            R.check(missing == 0, f"{name}: {missing} of {c.frames} frames are not in the "
                                  f"keeper's stream of its channel")
            R.check(all(a < b for a, b in zip(idx, idx[1:])),
                    f"{name}: frames out of order against the keeper's stream")
            kept_up = KINDS[c.kind][0]
            if kept_up:
                # Complete: a contiguous run of the channel's stream, every frame it was
                # offered except those the daemon had not handed to the kernel when the
                # connection closed (unsent, counted).
                R.check(drp == 0 and ref == 0, f"{name}: kept up, but dropped {drp}, "
                                               f"refused {ref}")
                R.check(c.frames == wr, f"{name}: received {c.frames}, written {wr}")
                R.check(c.frames == off - uns, f"{name}: received {c.frames} != offered {off} "
                                               f"- unsent {uns}")
                R.check(why == "closed by the client", f"{name}: left because {why!r}")
                if c.frames and missing == 0:
                    i0 = idx[0]
                    R.check(idx == list(range(i0, i0 + c.frames)),
                            f"{name}: not a contiguous run of the channel's stream")
                if c.kind == "keeper":
                    R.check(off == (live if c.channel == 0 else corr) and uns == 0,
                            f"{name}: offered {off}, unsent {uns}; the channel released "
                            f"{live if c.channel == 0 else corr}")
            else:
                if c.frames and missing == 0 and c.kind != "thin":
                    # Everything it read is a contiguous run too (nothing is skipped for a
                    # client that is not latest-only).
                    i0 = idx[0]
                    R.check(idx == list(range(i0, i0 + c.frames)),
                            f"{name}: not a contiguous run of the channel's stream")
                if c.kind in ("stopper", "slowpoke"):
                    R.check(why.startswith("cut off: client too slow"),
                            f"{name}: left because {why!r}, expected cut off as too slow")
                    R.check(drp == 0, f"{name}: not latest-only, but {drp} frames dropped")
                    slow_cut += 1
                elif c.kind == "thin":
                    R.check(why == "closed by the client",
                            f"{name}: latest-only, left because {why!r}")
                    dropped_latest += drp
                    thinned += drp > 0
                elif c.kind == "abrupt":
                    R.check(drp == 0, f"{name}: not latest-only, but {drp} frames dropped")
                    # A reset seen by the daemon's read or by its write.
                    R.check(why == "daemon stopping" or  # reported above
                            why in ("closed by the client", "connection reset by peer",
                                    "broken pipe", "write failed: connection reset by peer",
                                    "write failed: broken pipe"),
                            f"{name}: left because {why!r}")
            # The offered frames of a client cover at least the run of the keeper's stream
            # from its first to its last received frame.
            if c.frames and missing == 0:
                R.check(off >= idx[-1] - idx[0] + 1,
                        f"{name}: offered {off} < the {idx[-1] - idx[0] + 1} frames the "
                        f"channel released between its first and last frame")
        R.check(counter(st, "clients_dropped_slow") == slow_cut == by_why.get(
            "cut off: client too slow", 0),
            f"clients_dropped_slow {counter(st, 'clients_dropped_slow')}, slow clients cut "
            f"off {slow_cut}, departed 'cut off: client too slow' "
            f"{by_why.get('cut off: client too slow', 0)}")
        R.check(counter(st, "client_frames_dropped_latest") == dropped_latest,
                f"client_frames_dropped_latest {counter(st, 'client_frames_dropped_latest')} "
                f"!= the latest-only clients' frames_dropped {dropped_latest}")
        R.check(thinned > 0, "no latest-only client was thinned (frames_dropped 0 for all)")
        R.check(counter(st, "clients_dropped_error") == 0,
                f"clients_dropped_error {counter(st, 'clients_dropped_error')}")
        # The recorders (keep up from the start on both channels).
        for ch, want in ((0, live), (1, corr)):
            rc, line = rec_lines[ch]
            n = parse_recorded(line)
            R.check(rc == 0 and n == want,
                    f"recorder ch{ch}: exit {rc}, '{line}', expected {want} frames")
            R.check("missing frames written as blank" not in line or
                    " 0 missing frames" in line, f"recorder ch{ch}: {line}")
        chans = sorted(e.get("channel") for e in recs)
        R.check(chans == ["corrected", "live"], f"recorders in status: {chans}")
        for e in recs:
            want = live if e["channel"] == "live" else corr
            R.check(e["frames_offered"] == want == e["frames_sent"] == e["frames_written"]
                    and e["frames_dropped"] == e["frames_refused"] == 0,
                    f"recorder on {e['channel']}: {entry_counts(e)}, channel released {want}")
        # Fills ran.
        fill = st.get("fill", {})
        jobs = fill.get("jobs", {})
        R.check(jobs.get("done", 0) > 0 and fill.get("filled_by"),
                f"no fill jobs done ({jobs})")
        bodies = {b["body"]: b["state"] for b in fill.get("bodies", [])}
        R.check(bodies.get("Jumper") == "solo", f"fill bodies {bodies}: Jumper is not 'solo'")
        # RSS after the ring is full: at the end no more than RSS_TOL_FULL over the first
        # sample with the ring full (what the slow clients' queues and the fill threads take
        # at their high-water mark), and no more than RSS_TOL_HALF over the sample half-way
        # through the stream (the second half brings as many disconnects, clients, cuts and
        # fills as the first: anything kept per event would show there).
        full = [r for r in poller.rss if r[2]]
        base = full[0][1] if full else None
        half = None
        if full:
            mid = self.t_stream + (self.t_stream_end - self.t_stream) / 2
            half = next((r[1] for r in full if r[0] >= mid), None)
        peak = max((r[1] for r in poller.rss), default=None)
        tol = RSS_TOL_FULL
        if base is None or half is None or rss_end is None:
            R.check(False, "no VmRSS samples with the ring full")
        elif not asan:
            R.check(rss_end <= base + RSS_TOL_FULL,
                    f"VmRSS grew from {base} kB (ring full) to {rss_end} kB at the end "
                    f"(tolerance {RSS_TOL_FULL} kB)")
            R.check(rss_end <= half + RSS_TOL_HALF,
                    f"VmRSS grew from {half} kB (half-way) to {rss_end} kB at the end "
                    f"(tolerance {RSS_TOL_HALF} kB)")
        s = R.summary
        s.update(stream_frames=live, stream_minutes=round(live / RATE / 60, 2),
                 frames_in=fin, frames_corrected=corr, drops=drops,
                 disconnects=self.disconnects, upstream_reconnects=rec,
                 clients=len(self.clients), clients_by_kind=kinds, departed_by_why=by_why,
                 clients_dropped_slow=counter(st, "clients_dropped_slow"),
                 client_frames_dropped_latest=counter(st, "client_frames_dropped_latest"),
                 unsent_total=sum(c.departed["frames_unsent"] for c in self.clients
                                  if c.departed),
                 patches=counter(st, "patches_sent"),
                 fill_jobs=jobs.get("done"), fill_failed=jobs.get("failed"),
                 filled_by=fill.get("filled_by"), released=fill.get("released"),
                 spans_closed=st.get("spans", {}).get("closed"),
                 ring_capacity=[b.get("capacity") for b in st.get("ring", {}).get("bodies", [])],
                 rss_ring_full_kb=base, rss_half_kb=half, rss_end_kb=rss_end,
                 rss_peak_kb=peak, rss_tolerance_kb=tol, rss_tolerance_half_kb=RSS_TOL_HALF,
                 rss_checked=not asan,
                 rss_series=rss_series(poller.rss))


def rss_series(samples, n: int = 12) -> list[tuple[float, int]]:
    """About n (seconds since the first sample, kB) points of the VmRSS samples."""
    if not samples:
        return []
    t0 = samples[0][0]
    step = max(1, len(samples) // n)
    pick = samples[::step] + ([samples[-1]] if (len(samples) - 1) % step else [])
    return [(round(t - t0, 1), kb) for t, kb, _ in pick]


def parse_recorded(line: str) -> int | None:
    parts = line.split()
    if len(parts) >= 2 and parts[0] == "recorded" and parts[1].isdigit():
        return int(parts[1])
    return None


def entry_counts(e: dict) -> str:
    return ", ".join(f"{k[7:]} {e[k]}" for k in ("frames_offered", "frames_sent",
                                                 "frames_dropped", "frames_refused",
                                                 "frames_written", "frames_unsent"))


def first_diff(a, b) -> int | None:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return i
    return None if len(a) == len(b) else min(len(a), len(b))


def sessions(iframes) -> list[tuple[int, int]]:
    """[(first index, end index)] of the runs of consecutive iFrames (each +1)."""
    out, start = [], 0
    for i in range(1, len(iframes)):
        if iframes[i] != iframes[i - 1] + 1:
            out.append((start, i))
            start = i
    if len(iframes):
        out.append((start, len(iframes)))
    return out


def summary_lines(s: dict) -> list[str]:
    def kb(v):
        return "?" if v is None else f"{v / 1024:.1f} MB"
    lines = [
        f"seed {s.get('seed')}, --speed {s.get('speed')}: {s.get('stream_minutes')} min of "
        f"stream ({s.get('stream_frames')} frames) in {s.get('stream_wall_s')} s "
        f"(whole run {s.get('wall_s')} s{', takefilld under ASan' if s.get('asan') else ''})",
        f"upstream: {s.get('disconnects')} disconnects (SIGKILL, restart on the same port), "
        f"upstream_reconnects {s.get('upstream_reconnects')}",
        f"frames: in {s.get('frames_in')}, live {s.get('stream_frames')}, corrected "
        f"{s.get('frames_corrected')}, drops {s.get('drops')}",
        f"clients: {s.get('clients')} raw ({s.get('clients_by_kind')}) + 2 recorders",
        f"departed by why: {s.get('departed_by_why')}",
        f"drops by reason: clients_dropped_slow {s.get('clients_dropped_slow')}, "
        f"client_frames_dropped_latest {s.get('client_frames_dropped_latest')}; frames "
        f"unsent at departure {s.get('unsent_total')}",
        f"fill: {s.get('spans_closed')} spans closed, {s.get('fill_jobs')} jobs "
        f"({s.get('fill_failed')} failed), filled by {s.get('filled_by')}, frames released "
        f"{s.get('released')}, {s.get('patches')} PATCHes",
        f"VmRSS: ring full ({s.get('ring_capacity')} frames) {kb(s.get('rss_ring_full_kb'))}, "
        f"half-way {kb(s.get('rss_half_kb'))}, end {kb(s.get('rss_end_kb'))}, peak "
        f"{kb(s.get('rss_peak_kb'))} (end <= ring full + {kb(s.get('rss_tolerance_kb'))} "
        f"and <= half-way + {kb(s.get('rss_tolerance_half_kb'))}"
        f"{'' if s.get('rss_checked') else '; not checked under ASan'})",
        "VmRSS over the run (s, MB): " + ", ".join(f"{t:g} {kb / 1024:.1f}"
                                                  for t, kb in s.get("rss_series", [])),
    ]
    return lines


def run(opts: Opts, log=print) -> Result:
    return Soak(opts, log).run()
