#!/usr/bin/env python3
"""Integration test of `takefill replay` and `takefill record`: real processes on 127.0.0.1
with free ports, real takes from $TF_TESTDATA, and an independent wire codec (sdk2wire) and
independent TRC / C3D readers written here for the checks. One line per case ("ok CASE" or
"FAIL CASE: why"); exit 1 when any case fails. Every process started is killed at the end
of its case, whatever happened."""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import tempfile
import time

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402
import sdk2wire as w  # noqa: E402
import takefile as tk  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
DATA = os.environ.get("TF_TESTDATA", os.path.join(os.path.dirname(__file__), "..", "data"))
TMP = tempfile.mkdtemp(prefix="tf-replay-record-")


Skip = proc.Skip


def data(name: str) -> str:
    return os.path.join(DATA, name)


# ---------------------------------------------------------------- processes
_P = proc.Procs(TMP)
PROCS = _P.procs
stderr_of = proc.stderr_of
kill_all = _P.kill_all


def spawn(args: list[str], name: str) -> subprocess.Popen:
    return _P.spawn([TAKEFILL] + args, name)


def read_lines(p: subprocess.Popen, n: int, timeout: float = 10.0) -> list[str]:
    return proc.read_lines(p, n, timeout)


def start_replay(args: list[str], name: str = "replay", sdk2: bool = False):
    """Starts replay on a free loopback port; returns (proc, tcp_port[, sdk2_port])."""
    p = spawn(["replay"] + args + ["--listen", "127.0.0.1:0"], name)
    lines = read_lines(p, 2 if sdk2 else 1)
    parts = lines[0].split()
    assert parts[:2] == ["listening", "tcp"] and len(parts) == 3, f"bad line {lines[0]!r}"
    host, port = parts[2].rsplit(":", 1)
    assert host == "127.0.0.1" and int(port) > 0, f"bad address in {lines[0]!r}"
    if not sdk2:
        return p, int(port)
    s = lines[1].split()
    assert len(s) == 5 and s[:2] == ["listening", "sdk2"] and s[3] == "group", \
        f"bad sdk2 line {lines[1]!r}"
    return p, int(port), int(s[2].rsplit(":", 1)[1]), s[4]


wait_exit = proc.wait_exit


def record(port: int, out: str, name: str, extra=()) -> subprocess.Popen:
    return spawn(["record", "--connect", f"127.0.0.1:{port}", "--out", out, *extra], name)


def recorded_count(p: subprocess.Popen) -> int:
    for line in stderr_of(p).splitlines():
        if line.startswith("recorded "):
            return int(line.split()[1])
    raise AssertionError(f"no 'recorded N frames' line: {stderr_of(p)}")


# ---------------------------------------------------------------- take readers
def _c3d_params(d: bytes, p: int) -> dict:
    """C3D parameter section as {'GROUP': {'PARAM': value}} (Intel byte order)."""
    groups: dict[int, str] = {}
    raw: list[tuple[int, str, object]] = []
    i = p + 4
    end = p + 512 * d[p + 2]
    while i + 2 < end:
        nchar, gid = struct.unpack_from("<bb", d, i)
        if nchar == 0:
            break
        nchar = abs(nchar)
        name = d[i + 2:i + 2 + nchar].decode("latin-1").upper()
        j = i + 2 + nchar
        nxt = struct.unpack_from("<h", d, j)[0]
        if gid < 0:
            groups[-gid] = name
        else:
            typ, nd = struct.unpack_from("<bB", d, j + 2)
            dims = list(d[j + 4:j + 4 + nd])
            k = j + 4 + nd
            n = 1
            for x in dims:
                n *= x
            size = abs(typ)
            blob = d[k:k + n * size]
            if typ == -1:
                if nd <= 1:
                    value: object = blob.decode("latin-1").strip()
                else:
                    L = dims[0]
                    value = [blob[q:q + L].decode("latin-1").strip()
                             for q in range(0, len(blob), L)] if L else []
            elif typ == 2:
                value = list(struct.unpack(f"<{n}h", blob))
            elif typ == 4:
                value = list(struct.unpack(f"<{n}f", blob))
            else:
                value = list(blob)
            raw.append((gid, name, value))
        if nxt == 0:
            break
        i = j + nxt
    out: dict = {}
    for gid, name, value in raw:
        out.setdefault(groups.get(gid, str(gid)), {})[name] = value
    return out


def read_c3d(path: str) -> dict:
    """An Intel float C3D as {'rate', 'first', 'labels', 'rows'}; a residual < 0 or a NaN
    coordinate is missing."""
    with open(path, "rb") as f:
        d = f.read()
    p = (d[0] - 1) * 512
    if d[p + 3] != 84:
        raise Skip(f"{path}: not an Intel C3D")
    npts, nanalog, first, last = struct.unpack_from("<HHHH", d, 2)
    scale = struct.unpack_from("<f", d, 12)[0]
    start = struct.unpack_from("<H", d, 16)[0]
    rate = struct.unpack_from("<f", d, 20)[0]
    if scale >= 0:
        raise Skip(f"{path}: integer C3D")
    params = _c3d_params(d, p)
    labels = params["POINT"]["LABELS"][:npts]
    off = (start - 1) * 512
    per = (4 * npts + nanalog) * 4
    rows = []
    for fr in range(last - first + 1):
        v = struct.unpack_from(f"<{4 * npts}f", d, off + fr * per)
        row = []
        for i in range(npts):
            x, y, z, res = v[4 * i:4 * i + 4]
            row.append(None if res < 0 or any(math.isnan(c) for c in (x, y, z)) else (x, y, z))
        rows.append(row)
    return {"rate": rate, "first": first, "labels": labels, "rows": rows}


def same_rows(got: list, want: list, what: str) -> None:
    assert len(got) == len(want), f"{what}: {len(got)} frames, source has {len(want)}"
    for f, (g, s) in enumerate(zip(got, want)):
        assert len(g) == len(s), f"{what}: frame {f}: {len(g)} markers, source {len(s)}"
        for m, (a, b) in enumerate(zip(g, s)):
            if a != b:
                raise AssertionError(f"{what}: row {f} marker {m}: {a} != source {b}")


# ---------------------------------------------------------------- raw TKFL client
class Client:
    def __init__(self, port: int, timeout: float = 10.0):
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=timeout)
        self.reader = w.Reader(self.sock)
        self.seq = 0

    def send(self, ptype: int, payload: bytes = b"") -> None:
        self.sock.sendall(w.pack_msg(ptype, payload, self.seq))
        self.seq += 1

    def recv(self):
        return self.reader.read_msg()

    def handshake(self):
        self.send(w.HELLO_WORLD, w.pack_me("integration test"))
        t1, s1, p1 = self.recv()
        assert t1 == w.HERE_I_AM, f"first reply is {w.TYPE_NAMES.get(t1, t1)}, not HERE_I_AM"
        name, version = w.unpack_me(p1)
        assert name == "takefill replay" and version[0] == 1, f"HERE_I_AM {name!r} {version}"
        t2, s2, p2 = self.recv()
        assert t2 == w.BODYDEFS, f"second reply is {w.TYPE_NAMES.get(t2, t2)}, not BODYDEFS"
        assert (s1, s2) == (0, 1), f"server seq {s1}, {s2}: not 0, 1"
        return w.unpack_bodydefs(p2)

    def close(self):
        self.sock.close()


# ---------------------------------------------------------------- cases
def case_trc_two_recorders():
    src = tk.read_trc(data("Res16bits.trc"))
    assert sum(m is None for r in src.rows for m in r) > 0, "source has no blanks"
    rp, port = start_replay([data("Res16bits.trc"), "--speed", "10", "--wait-clients", "2"])
    outs = [os.path.join(TMP, f"rec{i}.trc") for i in (1, 2)]
    recs = [record(port, o, f"rec{i}") for i, o in enumerate(outs, 1)]
    for r in recs:
        rc = wait_exit(r, 20, "record")
        assert rc == 0, f"record exit {rc}: {stderr_of(r)}"
        assert recorded_count(r) == 100, stderr_of(r)
    rc = wait_exit(rp, 10, "replay")
    assert rc == 0, f"replay exit {rc}: {stderr_of(rp)}"
    for o in outs:
        got = tk.read_trc(o)
        assert got.names == src.names, f"{o}: labels differ"
        assert got.frames == src.frames, f"{o}: frame numbers differ"
        assert abs(got.rate - src.rate) < 1e-6, f"{o}: rate {got.rate}"
        same_rows(got.rows, src.rows, o)


HIDES = [("RSHO", "60+30", 60, 30), ("LELB", "1.0+0.25", 120, 30),
         ("RWRI", "150f+10f", 150, 10), ("THEA", "1.5s+0.1s", 180, 12)]


def case_hide_c3d():
    take = data("Sample_Jump2.c3d")
    src = read_c3d(take)
    # Usage errors first: they exit 2 before binding anything.
    for bad, why in (("NOPE@1+1", "no marker"), ("RSHO@260+10", "outside"),
                     ("RSHO@1", "MARKER@START")):
        p = spawn(["replay", take, "--listen", "127.0.0.1:0", "--hide", bad], "bad-hide")
        rc = wait_exit(p, 10, "replay with a bad --hide")
        assert rc == 2 and why in stderr_of(p), f"--hide {bad}: exit {rc}, {stderr_of(p)!r}"
    args = [take, "--speed", "10"]
    for name, span, _, _ in HIDES:
        args += ["--hide", f"{name}@{span}"]
    rp, port = start_replay(args)
    out = os.path.join(TMP, "hidden.c3d")
    r = record(port, out, "rec-hide")
    rc = wait_exit(r, 20, "record")
    assert rc == 0, f"record exit {rc}: {stderr_of(r)}"
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    got = read_c3d(out)
    assert got["labels"] == src["labels"], f"labels differ: {got['labels'][:5]}..."
    assert got["first"] == src["first"] and abs(got["rate"] - 120) < 1e-6, \
        f"first {got['first']} rate {got['rate']}"
    want = [list(row) for row in src["rows"]]
    for name, _, start, length in HIDES:
        m = src["labels"].index(name)
        for f in range(start, start + length):
            want[f][m] = None
    same_rows(got["rows"], want, "hidden.c3d")
    # The span is exact: the hidden marker is visible right before and right after it.
    for name, _, start, length in HIDES:
        m = src["labels"].index(name)
        assert got["rows"][start - 1][m] is not None and got["rows"][start + length][m] is not None


def case_raw_client():
    src = tk.read_trc(data("Res16bits.trc"))
    rp, port = start_replay([data("Res16bits.trc"), "--speed", "10"])
    c = Client(port)
    bodies = c.handshake()
    assert len(bodies) == 1 and bodies[0][1] == src.names, f"BODYDEFS {bodies!r:.200}"
    requests = ["GetContextFrameRate", "GetUpAxis", "GetConversionToMillimeters", "NoSuchThing"]
    for q in requests:
        c.send(w.GENERAL_REQUEST, w.pack_general_request(q))
    c.send(w.REQUEST_BODYDEFS)
    c.send(w.SUBSCRIBE, w.pack_subscribe(0))
    c.send(w.HEARTBEAT, w.pack_heartbeat(123))
    frames, replies, seqs = [], [], [0, 1]
    while True:
        m = c.recv()
        if m is None:
            break
        t, seq, p = m
        seqs.append(seq)
        if t == w.FRAME_OF_DATA:
            frames.append((p, w.unpack_frame(p)))
        else:
            replies.append((t, p))
    c.close()
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    assert seqs == list(range(len(seqs))), "server sequence numbers are not consecutive"
    types = [t for t, _ in replies]
    assert types == [w.GENERAL_REPLY] * 3 + [w.UNRECOGNIZED_REQUEST, w.BODYDEFS], \
        f"replies {[w.TYPE_NAMES.get(t, t) for t in types]}"
    assert struct.unpack("<f", replies[0][1]) == (100.0,), f"frame rate {replies[0][1]!r}"
    assert struct.unpack("<i", replies[1][1]) == (2,), f"up axis {replies[1][1]!r}"
    assert struct.unpack("<f", replies[2][1]) == (1.0,), "mm conversion"
    assert [fr["iframe"] for _, fr in frames] == list(range(1, 101)), \
        f"iFrames {[fr['iframe'] for _, fr in frames][:5]}... ({len(frames)} frames)"
    xempty3 = struct.pack("<3f", w.XEMPTY, w.XEMPTY, w.XEMPTY)
    n_missing = 0
    for i, (raw, fr) in enumerate(frames):
        assert len(fr["bodies"]) == 1, "bodies per frame"
        markers = fr["bodies"][0][1]
        missing = sum(m is None for m in markers)
        n_missing += missing
        assert raw.count(xempty3) == missing, f"frame {i}: missing markers not sent as XEMPTY"
        assert markers == src.rows[i], f"frame {i}: values differ from the source"
        assert fr["has_trailer"] and fr["delay"] == 0.0, f"frame {i}: trailer {fr['delay']}"
        ts = fr.get("host_ts")
        assert ts and ts[0] == ts[1] and ts[0] > 0, f"frame {i}: tag 101 {ts}"
    assert n_missing == 5, f"{n_missing} missing samples sent, the source has 5"


def case_garbage_client():
    rp, port = start_replay([data("Res16bits.trc"), "--speed", "10", "--wait-clients", "2"])
    out = os.path.join(TMP, "good.trc")
    good = record(port, out, "rec-good")
    # Bad magic from the first byte: ERROR, then the server closes.
    bad1 = Client(port)
    bad1.sock.sendall(b"GARBAGE!" * 4)
    m = bad1.recv()
    assert m and m[0] == w.ERROR, f"garbage got {m!r:.80}"
    code, text = w.unpack_error(m[2])
    assert code < 0 and text, f"ERROR {code} {text!r}"
    assert bad1.recv() is None, "server kept the garbage client open"
    bad1.close()
    # A client in the middle of the stream that announces a payload over the 1 MiB limit.
    bad2 = Client(port)
    bad2.handshake()  # the second HELLO: playback starts
    got_frames = 0
    for _ in range(3):
        t, _, _ = bad2.recv()
        got_frames += t == w.FRAME_OF_DATA
    bad2.sock.sendall(w.pack_header(w.FRAME_OF_DATA, 2 << 20, bad2.seq))
    err = None
    while True:
        m = bad2.recv()
        if m is None:
            break
        if m[0] == w.ERROR:
            err = w.unpack_error(m[2])
    bad2.close()
    assert got_frames == 3 and err, f"oversized header: frames {got_frames}, ERROR {err}"
    rc = wait_exit(good, 20, "record")
    assert rc == 0 and recorded_count(good) == 100, f"good client: exit {rc}, {stderr_of(good)}"
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)


def case_sdk2():
    group = "225.1.1.1"
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    rx.bind(("0.0.0.0", 0))
    gport = rx.getsockname()[1]
    rx.setsockopt(socket.IPPROTO_IP, socket.IP_ADD_MEMBERSHIP,
                  socket.inet_aton(group) + socket.inet_aton("127.0.0.1"))
    req = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    req.bind(("127.0.0.1", 0))
    req.settimeout(5)
    try:
        rp, port, rport, gline = start_replay(
            [data("Res16bits.trc"), "--speed", "10", "--sdk2", "--request-port", "0",
             "--group", f"{group}:{gport}"], sdk2=True)
        assert gline == f"{group}:{gport}", f"group line {gline}"
        server = ("127.0.0.1", rport)

        def ask(ptype, payload=b""):
            req.sendto(w.pack_dgram(ptype, payload), server)
            d, addr = req.recvfrom(70000)
            assert addr == server, f"reply from {addr}"
            return w.unpack_dgram(d)

        t, p = ask(w.HELLO_WORLD, w.pack_me("sdk2 test"))  # starts playback
        assert t == w.HERE_I_AM and w.unpack_me(p)[1][0] == 1, f"HELLO answered with {t}"
        t, p = ask(w.REQUEST_BODYDEFS)
        assert t == w.BODYDEFS and len(w.unpack_bodydefs(p)[0][1]) == 44, "BODYDEFS"
        t, p = ask(w.GENERAL_REQUEST, w.pack_general_request("GetContextFrameRate"))
        assert t == w.GENERAL_REPLY and struct.unpack("<f", p) == (100.0,), "frame rate"
        t, p = ask(w.REQUEST_FRAME)
        assert t == w.FRAME_OF_DATA and w.unpack_frame(p)["iframe"] >= 1, "REQUEST_FRAME"
        req.sendto(w.pack_dgram(w.PUSH_BASEPOSITION, b"\0" * 8), server)  # no reply
        t, p = ask(0x7777)
        assert t == w.UNRECOGNIZED_COMMAND, f"unknown type answered with {t}"
        req.settimeout(0.3)
        try:
            extra = req.recvfrom(70000)
            raise AssertionError(f"an extra reply: {extra!r:.80}")
        except socket.timeout:
            pass
        rx.settimeout(5)
        iframes = []
        while len(iframes) < 100:
            d, addr = rx.recvfrom(70000)
            assert addr[0] == "127.0.0.1" and addr[1] == rport, f"frame from {addr}"
            t, p = w.unpack_dgram(d)
            assert t == w.FRAME_OF_DATA, f"group got {t}"
            iframes.append(w.unpack_frame(p)["iframe"])
        assert iframes == list(range(1, 101)), f"multicast iFrames {iframes[:5]}..."
        assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    finally:
        rx.close()
        req.close()


def case_pacing():
    rp, port = start_replay([data("Sample_Jump2.c3d"), "--speed", "1"])
    c = Client(port)
    c.handshake()
    arrivals, sent = [], []
    while len(arrivals) < 241:
        m = c.recv()
        assert m is not None, "stream ended early"
        if m[0] == w.FRAME_OF_DATA:
            arrivals.append(time.monotonic())
            sent.append(w.unpack_frame(m[2])["host_ts"][1])
    c.close()
    took = arrivals[240] - arrivals[0]
    server = (sent[240] - sent[0]) / 1e9
    assert 1.8 <= took <= 2.2, f"240 frames took {took:.3f} s at the client, not 2 s"
    assert 1.8 <= server <= 2.2, f"240 frames took {server:.3f} s by the server's clock"
    print(f"   pacing: 240 frames in {took:.4f} s (client), {server:.4f} s (server)")


def case_max():
    take = data("kinematics_tennis_serve_nan.c3d")
    src = read_c3d(take)
    rp, port = start_replay([take, "--max"])
    out = os.path.join(TMP, "max.trc")
    t0 = time.monotonic()
    r = record(port, out, "rec-max")
    rc = wait_exit(r, 30, "record")
    took = time.monotonic() - t0
    assert rc == 0, f"record exit {rc}: {stderr_of(r)}"
    assert recorded_count(r) == 1092, stderr_of(r)
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    got = tk.read_trc(out)
    assert got.frames == list(range(src["first"], src["first"] + 1092)), "frame numbers"
    assert got.units == "mm", f"units {got.units}"
    # The source is in metres; the stream and the recording are millimetres.
    want = [[None if m is None else tuple(tk.f32(c * 1000.0) for c in m) for m in row]
            for row in src["rows"]]
    same_rows(got.rows, want, "max.trc")
    assert took < 20, f"--max took {took:.1f} s for 1092 frames"
    print(f"   --max: 1092 frames recorded in {took:.2f} s")


def _fake_server(ending: str, port_box: list, errors: list) -> None:
    """A TKFL server written here: two bodies, frames 10, 11, 13 (12 lost), two PATCHes,
    then the given ending: 'close', 'mismatch' (a frame with too few markers) or 'error'."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(15)
    port_box.append(srv.getsockname()[1])
    try:
        conn, _ = srv.accept()
        conn.settimeout(10)
        rd = w.Reader(conn)
        seq = iter(range(1000))
        t, _, p = rd.read_msg()
        assert t == w.HELLO_WORLD and w.unpack_me(p)[0] == "takefill record", "record's HELLO"
        conn.sendall(w.pack_msg(w.HERE_I_AM, w.pack_me("fake"), next(seq)))
        conn.sendall(w.pack_msg(w.BODYDEFS, w.pack_bodydefs([("A", ["m1", "m2"]), ("B", ["n1"])]),
                                next(seq)))
        t, _, p = rd.read_msg()
        assert t == w.SUBSCRIBE and w.unpack_subscribe(p) == (1, 0), f"SUBSCRIBE {p!r}"
        t, _, p = rd.read_msg()
        assert t == w.GENERAL_REQUEST and p == b"GetContextFrameRate\0", f"request {p!r}"
        conn.sendall(w.pack_msg(w.GENERAL_REPLY, struct.pack("<f", 50.0), next(seq)))
        for i in (10, 11, 13):
            bodies = [("A", [(i, 1.5, 2.25), None if i == 11 else (i, 3.0, 4.0)]),
                      ("B", [(-i, 0.5, 0.125)])]
            conn.sendall(w.pack_msg(w.FRAME_OF_DATA, w.pack_frame(i, bodies), next(seq)))
        conn.sendall(w.pack_msg(w.PATCH, w.pack_patch(0, 1, 11, [((7.0, 8.0, 9.0), w.MF_SOLO)]),
                                next(seq)))
        conn.sendall(w.pack_msg(w.PATCH, w.pack_patch(1, 0, 13, [(None, w.MF_MISSING)]),
                                next(seq)))
        if ending == "mismatch":
            bad = w.pack_frame(14, [("A", [(1.0, 1.0, 1.0)]), ("B", [(1.0, 1.0, 1.0)])])
            conn.sendall(w.pack_msg(w.FRAME_OF_DATA, bad, next(seq)))
        elif ending == "error":
            conn.sendall(w.pack_msg(w.ERROR, w.pack_error(-1009, "upstream lost"), next(seq)))
        # Wait for the recorder to hang up (mismatch, error) or hang up first (close).
        if ending != "close":
            conn.settimeout(10)
            while conn.recv(4096):
                pass
        conn.close()
    except Exception as e:  # noqa: BLE001 - reported by the case
        errors.append(f"fake server: {e}")
    finally:
        srv.close()


def case_record_fake_server():
    import threading
    for ending, want_rc, want_text in (("close", 0, "recorded 3 frames"),
                                       ("mismatch", 1, "BODYDEFS"),
                                       ("error", 1, "upstream lost")):
        port_box: list = []
        errors: list = []
        th = threading.Thread(target=_fake_server, args=(ending, port_box, errors), daemon=True)
        th.start()
        for _ in range(100):
            if port_box:
                break
            time.sleep(0.01)
        out = os.path.join(TMP, f"fake-{ending}.trc")
        r = record(port_box[0], out, f"rec-fake-{ending}", ["--channel", "corrected"])
        rc = wait_exit(r, 20, "record")
        th.join(15)
        assert not errors, errors[0]
        err = stderr_of(r)
        assert rc == want_rc and want_text in err, f"{ending}: exit {rc}, stderr {err!r}"
        got = tk.read_trc(out)
        assert got.names == ["A:m1", "A:m2", "B:n1"], f"{ending}: labels {got.names}"
        assert got.frames == [10, 11, 12, 13] and got.rate == 50.0, \
            f"{ending}: frames {got.frames} rate {got.rate}"
        rows = got.rows
        assert rows[2] == [None, None, None], f"{ending}: the lost frame 12 is not blank"
        assert rows[1] == [(11.0, 1.5, 2.25), (7.0, 8.0, 9.0), (-11.0, 0.5, 0.125)], \
            f"{ending}: PATCH of frame 11 not applied: {rows[1]}"
        assert rows[3] == [(13.0, 1.5, 2.25), (13.0, 3.0, 4.0), None], \
            f"{ending}: PATCH of frame 13 not applied: {rows[3]}"
        assert "gaps: 1" in err, f"{ending}: the iFrame gap is not reported: {err!r}"


def case_probe():
    """`takefill probe`: N connections from one process get every frame once, in order,
    with latencies that make sense; a server that is not there is exit 1."""
    n = len(tk.read_trc(data("Res16bits.trc")).rows)
    rp, port = start_replay([data("Res16bits.trc"), "--wait-clients", "3"])
    pr = spawn(["probe", "--connect", f"127.0.0.1:{port}", "--clients", "3", "--frames", str(n),
                "--json"], "probe")
    assert wait_exit(pr, 20, "probe") == 0, stderr_of(pr)
    out = json.loads(pr.stdout.read().decode().strip().splitlines()[-1])
    assert out["clients"] == 3 and out["frames"] == [n] * 3 and out["frames_total"] == 3 * n, out
    assert out["lost"] == [0, 0, 0] and out["dup"] == [0, 0, 0], out
    assert 0 < out["p50_us"] <= out["p99_us"] <= out["max_us"], out
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    # Nothing listening on a port just freed: a clear failure, exit 1.
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    dead = s.getsockname()[1]
    s.close()
    bad = spawn(["probe", "--connect", f"127.0.0.1:{dead}", "--seconds", "1"], "probe-dead")
    assert wait_exit(bad, 20, "probe") == 1, f"probe on a dead port: {stderr_of(bad)}"
    assert stderr_of(bad).strip(), "probe on a dead port said nothing"


CASES = [
    ("trc_two_recorders", case_trc_two_recorders),
    ("hide_c3d", case_hide_c3d),
    ("raw_client", case_raw_client),
    ("garbage_client", case_garbage_client),
    ("sdk2_udp", case_sdk2),
    ("pacing", case_pacing),
    ("max", case_max),
    ("record_fake_server", case_record_fake_server),
    ("probe", case_probe),
]


if __name__ == "__main__":
    proc.main(CASES, TMP, kill_all, {"TAKEFILL": TAKEFILL})
