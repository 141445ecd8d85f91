#!/usr/bin/env python3
"""Integration test of takefilld's live path: real `takefill replay`, `takefilld` and
`takefill record` processes on 127.0.0.1 (free ports, temp control sockets), fake upstream
servers written here with sdk2wire (an independent encoder), and a raw AF_UNIX client of the
control socket. One line per case ("ok CASE" or "FAIL CASE: why"); exit 1 when any case
fails. Every process started is killed at the end of its case, whatever happened."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402
import sdk2wire as w  # noqa: E402
import takefile as tk  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
TAKEFILLD = os.environ.get("TAKEFILLD", "")
DATA = os.environ.get("TF_TESTDATA", os.path.join(os.path.dirname(__file__), "..", "data"))
TMP = tempfile.mkdtemp(prefix="tf-daemon-ingest-")


Skip = proc.Skip


def data(name: str) -> str:
    return os.path.join(DATA, name)


def tmp(name: str) -> str:
    return os.path.join(TMP, name)


# ---------------------------------------------------------------- processes
_P = proc.Procs(TMP)
PROCS = _P.procs
SOCKS = _P.socks
stderr_of = proc.stderr_of
kill_all = _P.kill_all


def spawn(exe: str, args: list[str], name: str, env: dict | None = None) -> subprocess.Popen:
    # Only the notify case passes systemd's variables, in env.
    return _P.spawn([exe] + args, name, proc.clean_env(env))


def read_lines(p: subprocess.Popen, n: int, timeout: float = 10.0) -> list[str]:
    return proc.read_lines(p, n, timeout)


wait_exit = proc.wait_exit
wait_until = proc.wait_until


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def start_replay(args: list[str], name: str = "replay", listen: str = "127.0.0.1:0",
                 sdk2: bool = False):
    p = spawn(TAKEFILL, ["replay"] + args + ["--listen", listen], name)
    lines = read_lines(p, 2 if sdk2 else 1)
    parts = lines[0].split()
    assert parts[:2] == ["listening", "tcp"], f"replay printed {lines[0]!r}"
    port = int(parts[2].rsplit(":", 1)[1])
    if not sdk2:
        return p, port
    s = lines[1].split()
    assert s[:2] == ["listening", "sdk2"], f"replay printed {lines[1]!r}"
    return p, port, int(s[2].rsplit(":", 1)[1])


class Daemon(proc.Daemon):
    def __init__(self, args: list[str], name: str = "takefilld", env: dict | None = None):
        super().__init__(_P, TAKEFILLD, args, name, env)


def record(port: int, out: str, name: str, extra=()) -> subprocess.Popen:
    return spawn(TAKEFILL, ["record", "--connect", f"127.0.0.1:{port}", "--out", out, *extra],
                 name)


def recorded_count(p: subprocess.Popen) -> int:
    for line in stderr_of(p).splitlines():
        if line.startswith("recorded "):
            return int(line.split()[1])
    raise AssertionError(f"no 'recorded N frames' line: {stderr_of(p)}")


def clients_streaming(d: Daemon, n: int) -> bool:
    cl = d.status()["clients"]["clients"]
    return sum(c["state"] == "streaming" for c in cl) >= n


def say_hello_tcp(port: int) -> None:
    """A HELLO_WORLD to a replay: counts towards its --wait-clients, then hangs up."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me("test starter"), 0))
    t, _, _ = w.Reader(s).read_msg()
    assert t == w.HERE_I_AM, f"replay answered HELLO_WORLD with {t}"
    s.close()


# ---------------------------------------------------------------- take reader
def same_rows(got: list, want: list, what: str) -> None:
    assert len(got) == len(want), f"{what}: {len(got)} frames, expected {len(want)}"
    for f, (g, s) in enumerate(zip(got, want)):
        if g != s:
            for m, (a, b) in enumerate(zip(g, s)):
                if a != b:
                    raise AssertionError(f"{what}: row {f} marker {m}: {a} != source {b}")
            raise AssertionError(f"{what}: row {f} has {len(g)} markers, source {len(s)}")


# ---------------------------------------------------------------- cases
def case_three_recorders():
    """replay -> takefilld -> three recorders and a raw client: every take equals the
    source bit for bit; the raw client sees the daemon's tags on every frame."""
    src = tk.read_trc(data("Res16bits.trc"))
    n = len(src.rows)
    assert n == 100 and sum(m is None for r in src.rows for m in r) == 5
    # Two hellos start the replay: the daemon's, then ours once every client is ready,
    # so no client can miss the first frame.
    rp, rport = start_replay([data("Res16bits.trc"), "--speed", "10", "--wait-clients", "2"])
    d = Daemon(["--upstream", f"tcp://127.0.0.1:{rport}"])
    wait_until(lambda: d.status()["upstream"]["state"] in ("streaming", "stalled"), 10,
               "the daemon to get BODYDEFS")
    outs = [tmp(f"three{i}.trc") for i in range(3)]
    recs = [record(d.port, o, f"three-rec{i}", ["--frames", str(n)]) for i, o in enumerate(outs)]
    raw = socket.create_connection(("127.0.0.1", d.port), timeout=10)
    SOCKS.append(raw)
    raw.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me("raw test client"), 0))
    rd = w.Reader(raw)
    t, s0, p = rd.read_msg()
    assert t == w.HERE_I_AM and s0 == 0, f"first reply {t} seq {s0}"
    t, s1, p = rd.read_msg()
    assert t == w.BODYDEFS and s1 == 1, f"second reply {t} seq {s1}"
    bodies = w.unpack_bodydefs(p)
    assert bodies == [("Res16bits", src.names)], f"BODYDEFS {bodies!r:.200}"
    raw.sendall(w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(0), 1))
    wait_until(lambda: clients_streaming(d, 4), 10, "four subscribed clients")
    say_hello_tcp(rport)
    frames, seqs = [], [s0, s1]
    deadline = time.monotonic() + 20  # heartbeats keep the socket busy: bound it here
    while len(frames) < n:
        assert time.monotonic() < deadline, f"raw client: {len(frames)} of {n} frames in 20 s"
        m = rd.read_msg()
        assert m is not None, f"daemon closed the raw client after {len(frames)} frames"
        seqs.append(m[1])
        if m[0] == w.FRAME_OF_DATA:
            frames.append(w.unpack_frame(m[2]))
    for i, r in enumerate(recs):
        rc = wait_exit(r, 20, f"record {i}")
        assert rc == 0, f"record {i} exit {rc}: {stderr_of(r)}"
        assert recorded_count(r) == n, stderr_of(r)
    for o in outs:
        got = tk.read_trc(o)
        assert got.names == src.names, f"{o}: labels differ"
        assert got.frames == src.frames, f"{o}: frame numbers {got.frames[:5]}..."
        same_rows(got.rows, src.rows, o)
    # The raw client: consecutive sequence numbers, iFrames 1..100 in order, values equal to
    # the source, and the daemon's own tags (101 times, 102 missing flags, 103 source).
    assert seqs == list(range(len(seqs))), "daemon sequence numbers are not consecutive"
    assert [f["iframe"] for f in frames] == src.frames, "raw client iFrames"
    for i, f in enumerate(frames):
        markers = f["bodies"][0][1]
        assert markers == src.rows[i], f"raw frame {i}: values differ"
        assert f["source"] == (1, f["iframe"]), f"raw frame {i}: tag 103 {f.get('source')}"
        recv, sent = f["host_ts"]
        assert 0 < recv <= sent, f"raw frame {i}: tag 101 {f['host_ts']}"
        want_flags = [w.MF_MISSING if m is None else 0 for m in markers]
        assert f["flags"] == [want_flags], f"raw frame {i}: tag 102 {f['flags']}"
    st = d.status()
    c = st["counters"]
    assert c["frames_in"]["value"] == n and c["frames_live"]["value"] == n, \
        f"counters in {c['frames_in']} live {c['frames_live']}"
    drops = {k: v["value"] for k, v in c.items() if k.startswith("drop_") and v["value"]}
    assert not drops, f"frames dropped: {drops}"
    ring = st["ring"]["bodies"]
    assert len(ring) == 1 and ring[0]["count"] == n and ring[0]["iframe_gaps"] == 0, \
        f"ring {ring}"
    # Res16bits has 3 interior gaps (5 samples, at most 3 frames): the detector closed them
    # all and, being short, each got its spline at once (no solo take needed).
    sp = d.ctl({"cmd": "spans"})
    assert sp["ok"] and sp["spans"]["closed"] == 3, f"spans {sp['spans']}"
    hist = sp["spans"]["history"]
    assert sum(h["length"] for h in hist) == 5 and \
        all(h["state"] == "filled" and h["method"] == "spline" for h in hist), \
        f"span history {hist}"
    assert st["upstream"]["frames"] == n and st["upstream"]["iframe_gaps"] == 0, st["upstream"]
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    d.stop()


def case_reconnect():
    """The replay is killed mid-stream and a new one starts on the same port: the daemon
    reconnects, status shows it, and the recorders keep their connections."""
    src = tk.read_trc(data("Res16bits.trc"))
    n = len(src.rows)
    cfg = tmp("reconnect.json")
    with open(cfg, "w") as f:
        json.dump({"upstream": {"reconnect_min_ms": 20, "reconnect_max_ms": 200}}, f)
    rp, rport = start_replay([data("Res16bits.trc"), "--wait-clients", "2"], "replay1")
    d = Daemon(["--config", cfg, "--upstream", f"tcp://127.0.0.1:{rport}"])
    wait_until(lambda: d.status()["upstream"]["state"] in ("streaming", "stalled"), 10,
               "BODYDEFS")
    outs = [tmp(f"reconnect{i}.trc") for i in range(3)]
    recs = [record(d.port, o, f"reconnect-rec{i}") for i, o in enumerate(outs)]
    wait_until(lambda: clients_streaming(d, 3), 10, "three subscribed recorders")
    say_hello_tcp(rport)
    wait_until(lambda: d.status()["upstream"]["frames"] >= 30, 10, "30 frames")
    rp.kill()
    rp.wait(5)
    first = wait_until(lambda: (lambda s: s["upstream"]["frames"]
                                if s["upstream"]["state"] in ("backoff", "connecting")
                                else None)(d.status()), 10, "the daemon to notice the loss")
    assert first < n, f"the whole take ({first} frames) went through before the kill"
    st = d.status()
    assert st["upstream"]["reconnects"] == 0, st["upstream"]
    rp2, _ = start_replay([data("Res16bits.trc"), "--speed", "10"], "replay2",
                          listen=f"127.0.0.1:{rport}")
    assert wait_exit(rp2, 20, "replay2") == 0, stderr_of(rp2)
    st = wait_until(lambda: (lambda s: s if s["counters"]["frames_live"]["value"] == first + n
                             else None)(d.status()), 10, "the second take through the daemon")
    assert st["upstream"]["reconnects"] >= 1, f"no reconnect in status: {st['upstream']}"
    assert st["counters"]["upstream_reconnects"]["value"] >= 1, st["counters"]
    cl = st["clients"]["clients"]
    assert len(cl) == 3 and all(c["state"] == "streaming" for c in cl), f"clients {cl}"
    assert all(c["frames_sent"] == first + n for c in cl), f"clients {cl}"
    for r in recs:
        assert r.poll() is None, f"a recorder ended: {stderr_of(r)}"
        r.send_signal(signal.SIGINT)
    for i, r in enumerate(recs):
        assert wait_exit(r, 10, f"record {i}") == 0, stderr_of(r)
        assert recorded_count(r) == first + n, stderr_of(r)
        got = tk.read_trc(outs[i])
        same_rows(got.rows, src.rows[:first] + src.rows, outs[i])
    d.stop()


def _fake_upstream(plan: list[str], port_box: list, log: list, go: threading.Event,
                   stop: threading.Event) -> None:
    """A TKFL server written here: per connection, HERE_I_AM, BODYDEFS and 5 good frames,
    then the next ending of plan; after the plan, a good connection held open. The first
    frame waits for go."""
    srv = socket.socket()
    srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    srv.bind(("127.0.0.1", 0))
    srv.listen(4)
    srv.settimeout(0.2)
    port_box.append(srv.getsockname()[1])
    defs = w.pack_bodydefs([("A", ["m1", "m2"])])
    iframe = 1
    try:
        for ending in plan + ["good"]:
            while not stop.is_set():
                try:
                    conn, _ = srv.accept()
                    break
                except socket.timeout:
                    continue
            else:
                return
            conn.settimeout(10)
            rd = w.Reader(conn)
            t, _, p = rd.read_msg()
            assert t == w.HELLO_WORLD, f"first message {t}"
            seq = 0

            def send(ptype, payload=b""):
                nonlocal seq
                conn.sendall(w.pack_msg(ptype, payload, seq))
                seq += 1
            send(w.HERE_I_AM, w.pack_me("fake upstream"))
            send(w.BODYDEFS, defs)
            if not go.wait(15):
                raise AssertionError("never told to go")
            for _ in range(5):
                send(w.FRAME_OF_DATA, w.pack_frame(iframe, [("A", [(iframe, 1.0, 2.0), None])]))
                iframe += 1
            good = w.pack_frame(iframe, [("A", [(1.0, 1.0, 1.0), (2.0, 2.0, 2.0)])])
            if ending == "garbage":
                conn.sendall(b"GARBAGE!" * 8)
            elif ending == "bad_frame":
                # A whole message whose payload stops inside the marker array.
                send(w.FRAME_OF_DATA, good[:20])
            elif ending == "cut":
                # A header that announces more than is sent, then the connection ends.
                conn.sendall(w.pack_header(w.FRAME_OF_DATA, len(good), seq) + good[:10])
                conn.shutdown(socket.SHUT_WR)
            elif ending == "oversized":
                conn.sendall(w.pack_header(w.FRAME_OF_DATA, 2 << 20, seq))
            elif ending == "good":
                while not stop.is_set():
                    time.sleep(0.05)
                conn.close()
                return
            # The daemon must hang up on its own.
            conn.settimeout(10)
            try:
                while conn.recv(4096):
                    pass
            except OSError:
                pass
            conn.close()
            log.append(ending)
    except Exception as e:  # noqa: BLE001 - reported by the case
        log.append(f"fake upstream: {e}")
    finally:
        srv.close()


def case_bad_upstream():
    """Garbage, a bad frame, a message cut off and an oversized header: each time the daemon
    closes the connection, counts the error by reason and reconnects; a client stays."""
    plan = ["garbage", "bad_frame", "cut", "oversized"]
    cfg = tmp("bad.json")
    with open(cfg, "w") as f:
        json.dump({"upstream": {"reconnect_min_ms": 10, "reconnect_max_ms": 100}}, f)
    port_box: list = []
    log: list = []
    stop, go = threading.Event(), threading.Event()
    th = threading.Thread(target=_fake_upstream, args=(plan, port_box, log, go, stop),
                          daemon=True)
    th.start()
    try:
        wait_until(lambda: port_box, 5, "the fake upstream")
        d = Daemon(["--config", cfg, "--upstream", f"tcp://127.0.0.1:{port_box[0]}"])
        out = tmp("bad-upstream.trc")
        r = record(d.port, out, "bad-rec")
        wait_until(lambda: clients_streaming(d, 1), 10, "the recorder")
        go.set()
        want = {"TF_E_MAGIC", "TF_E_TOO_LARGE", "TF_E_TRUNCATED"}

        def done():
            s = d.status()
            errs = s["upstream"]["decode_errors"]
            return s if (len(log) == len(plan) and s["upstream"]["state"] == "streaming"
                         and s["counters"]["frames_live"]["value"] == 25
                         and want <= set(errs)) else None
        st = wait_until(done, 20, f"the plan to run (log {log})")
        assert log == plan, f"fake upstream: {log}"
        errs = st["upstream"]["decode_errors"]
        assert sum(errs.values()) == 4 and st["upstream"]["decode_errors_total"] == 4, errs
        # The bad frame stops inside its markers: a count that does not fit, or truncated.
        assert errs.get("TF_E_TRUNCATED", 0) + errs.get("TF_E_COUNT", 0) == 2, errs
        assert st["counters"]["upstream_decode_errors"]["value"] == 4, st["counters"]
        assert st["upstream"]["reconnects"] == 4, st["upstream"]
        assert st["counters"]["frames_live"]["value"] == 25, st["counters"]["frames_live"]
        assert d.alive(), "the daemon died"
        cl = st["clients"]["clients"]
        assert len(cl) == 1 and cl[0]["frames_sent"] == 25, f"clients {cl}"
        r.send_signal(signal.SIGINT)
        assert wait_exit(r, 10, "record") == 0 and recorded_count(r) == 25, stderr_of(r)
        got = tk.read_trc(out)
        assert got.frames == list(range(1, 26)), f"recorded iFrames {got.frames}"
        assert all(row[1] is None and row[0][0] == i + 1 for i, row in enumerate(got.rows))
        err = stderr_of(d.proc)
        assert "bad TKFL stream" in err and "inside a message" in err, err[-1500:]
        d.stop()
    finally:
        stop.set()
        th.join(5)


def case_sdk2():
    """replay --sdk2 -> takefilld in SDK2 mode (HELLO_WORLD, BODYDEFS, the group joined on
    127.0.0.1) -> two recorders: complete and bit for bit."""
    src = tk.read_trc(data("Res16bits.trc"))
    n = len(src.rows)
    group = "225.1.1.7"
    gport = free_port(socket.SOCK_DGRAM)
    rp, _, rport = start_replay([data("Res16bits.trc"), "--speed", "10", "--wait-clients", "2",
                                 "--sdk2", "--request-port", "0", "--group",
                                 f"{group}:{gport}"], sdk2=True)
    cfg = tmp("sdk2.json")
    with open(cfg, "w") as f:
        json.dump({"upstream": {"url": f"sdk2://127.0.0.1:{rport}", "interface": "127.0.0.1",
                                "group": f"{group}:{gport}"}}, f)
    d = Daemon(["--config", cfg])
    st = wait_until(lambda: (lambda s: s if s["upstream"]["state"] in ("streaming", "stalled")
                             else None)(d.status()), 10, "SDK2 BODYDEFS")
    up = st["upstream"]
    assert up["mode"] == "sdk2" and up["host_known"] and up["bodydefs_requests"] >= 1, up
    outs = [tmp(f"sdk2-{i}.trc") for i in range(2)]
    recs = [record(d.port, o, f"sdk2-rec{i}", ["--frames", str(n)]) for i, o in enumerate(outs)]
    wait_until(lambda: clients_streaming(d, 2), 10, "two subscribed recorders")
    # Our own SDK2 HELLO_WORLD is the replay's second hello: playback starts.
    u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    SOCKS.append(u)
    u.bind(("127.0.0.1", 0))
    u.settimeout(5)
    u.sendto(w.pack_dgram(w.HELLO_WORLD, w.pack_me("sdk2 starter")), ("127.0.0.1", rport))
    t, _ = w.unpack_dgram(u.recvfrom(70000)[0])
    assert t == w.HERE_I_AM, f"replay answered {t}"
    for i, r in enumerate(recs):
        rc = wait_exit(r, 20, f"record {i}")
        assert rc == 0 and recorded_count(r) == n, f"record {i}: {rc} {stderr_of(r)}"
        got = tk.read_trc(outs[i])
        assert got.names == src.names and got.frames == src.frames, outs[i]
        same_rows(got.rows, src.rows, outs[i])
    st = d.status()
    assert st["upstream"]["frames"] == n and st["upstream"]["iframe_gaps"] == 0, st["upstream"]
    assert st["upstream"]["host_rate_hz"] == 100, st["upstream"]
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    # The host is gone: a stall is a state, not an exit.
    wait_until(lambda: d.status()["upstream"]["state"] == "stalled", 5, "the stall")
    d.stop()


def case_config_errors():
    """--check-config names the file, line, column and JSON path; a bad config at start
    exits 1; --print-config shows the flags over the file."""
    cases = [
        ('{\n  "upstream": {\n    "stall_ms": 5\n  }\n}\n', ["line 3", "$.upstream.stall_ms"]),
        ('{\n  "downstream": {"nope": 1}\n}\n', ["line 2", "$.downstream.nope"]),
        ('{\n  "log": {"level": "loud"}\n}\n', ["$.log.level"]),
        ('{\n  "upstream": {\n', ["line"]),
    ]
    for i, (text, wants) in enumerate(cases):
        path = tmp(f"bad{i}.json")
        with open(path, "w") as f:
            f.write(text)
        p = spawn(TAKEFILLD, ["--check-config", path], f"check{i}")
        rc = wait_exit(p, 10, "--check-config")
        err = stderr_of(p)
        assert rc == 1, f"bad{i}: exit {rc}, {err!r}"
        for want in [path] + wants:
            assert want in err, f"bad{i}: {want!r} not in {err!r}"
        p = spawn(TAKEFILLD, ["--config", path, "--listen", "127.0.0.1:0", "--control",
                              tmp("never.sock")], f"start-bad{i}")
        assert wait_exit(p, 10, "takefilld with a bad config") == 1, stderr_of(p)
        assert path in stderr_of(p) and not os.path.exists(tmp("never.sock"))
    p = spawn(TAKEFILLD, ["--check-config", tmp("missing.json")], "check-missing")
    assert wait_exit(p, 10, "--check-config") == 1 and "missing.json" in stderr_of(p)
    good = tmp("good.json")
    with open(good, "w") as f:
        f.write('// a comment\n{"upstream": {"stall_ms": 250}, "ring": {"seconds": 30}}\n')
    p = spawn(TAKEFILLD, ["--check-config", good], "check-good")
    assert wait_exit(p, 10, "--check-config") == 0, stderr_of(p)
    p = spawn(TAKEFILLD, ["--config", good, "--upstream", "sdk2://127.0.0.1:1600",
                          "--solo", "Alice=/data/alice.trc", "--print-config"], "print")
    assert wait_exit(p, 10, "--print-config") == 0, stderr_of(p)
    c = json.loads(p.stdout.read())
    assert c["upstream"]["url"] == "sdk2://127.0.0.1:1600" and c["upstream"]["stall_ms"] == 250
    assert c["ring"]["seconds"] == 30 and "Alice" in c["solo"], c
    p = spawn(TAKEFILLD, ["--upstream", "ftp://x"], "bad-flag")
    assert wait_exit(p, 10, "takefilld with a bad flag") == 1
    assert "$.upstream.url" in stderr_of(p), stderr_of(p)
    p = spawn(TAKEFILLD, ["--no-such-flag"], "bad-usage")
    assert wait_exit(p, 10, "takefilld with a bad flag") == 2


def case_reload():
    """SIGHUP with a good config applies the live keys and keeps the others until a
    restart; with a broken one the old config stays; the control "reload" does the same."""
    path = tmp("reload.json")
    with open(path, "w") as f:
        json.dump({"upstream": {"stall_ms": 1000}, "downstream": {"max_clients": 8}}, f)
    d = Daemon(["--config", path, "--upstream", f"tcp://127.0.0.1:{free_port()}"])
    st = d.status()
    assert st["config"]["downstream"]["max_clients"] == 8 and st["server"]["config_file"] == path
    with open(path, "w") as f:
        json.dump({"upstream": {"stall_ms": 2000}, "downstream": {"max_clients": 9},
                   "ring": {"seconds": 60}, "log": {"level": "debug"}}, f)
    d.proc.send_signal(signal.SIGHUP)
    st = wait_until(lambda: (lambda s: s if s["counters"]["reloads"]["value"] == 1 else None)(
        d.status()), 10, "the reload")
    c = st["config"]
    assert c["upstream"]["stall_ms"] == 2000 and c["downstream"]["max_clients"] == 9, c
    assert c["ring"]["seconds"] == 120, f"ring.seconds changed live: {c['ring']}"
    # The --upstream flag still overrides the file after the reload.
    assert c["upstream"]["url"].startswith("tcp://127.0.0.1:"), c["upstream"]
    assert st["server"]["log_level"] == "debug"
    err = stderr_of(d.proc)
    assert "ring.seconds" in err and "restart" in err, err[-1500:]
    with open(path, "w") as f:
        f.write('{"upstream": {"stall_ms": 3000,}}\n')
    d.proc.send_signal(signal.SIGHUP)
    st = wait_until(lambda: (lambda s: s if s["counters"]["reload_failures"]["value"] == 1
                             else None)(d.status()), 10, "the refused reload")
    assert st["config"]["upstream"]["stall_ms"] == 2000, "the old config was not kept"
    assert st["counters"]["reloads"]["value"] == 1
    assert "old config kept" in stderr_of(d.proc)
    r = d.ctl({"cmd": "reload"})
    assert r["ok"] is False and path in r["error"]["message"], r
    with open(path, "w") as f:
        json.dump({"upstream": {"stall_ms": 500}}, f)
    r = d.ctl({"cmd": "reload"})
    assert r["ok"] is True, r
    st = d.status()
    assert st["config"]["upstream"]["stall_ms"] == 500 and st["config"]["downstream"][
        "max_clients"] == 64
    assert st["counters"]["reloads"]["value"] == 2
    assert st["counters"]["reload_failures"]["value"] == 2
    d.stop()
    assert not os.path.exists(d.sock_path), "the control socket was left behind"


def case_reload_upstream():
    """A reload that changes upstream.url (no --upstream flag this time) drops the old
    target and connects to the new one at once."""
    rp, rport = start_replay([data("Res16bits.trc"), "--speed", "10"])
    path = tmp("reload-up.json")
    dead = free_port()
    with open(path, "w") as f:
        json.dump({"upstream": {"url": f"tcp://127.0.0.1:{dead}", "reconnect_min_ms": 5000,
                                "reconnect_max_ms": 60000}}, f)
    d = Daemon(["--config", path])
    wait_until(lambda: d.status()["upstream"]["attempts"] >= 1, 5, "a first attempt")
    assert d.status()["upstream"]["state"] in ("backoff", "connecting")
    with open(path, "w") as f:
        json.dump({"upstream": {"url": f"tcp://127.0.0.1:{rport}", "reconnect_min_ms": 5000,
                                "reconnect_max_ms": 60000}}, f)
    d.proc.send_signal(signal.SIGHUP)
    # Well inside the 5 s backoff: the reload itself made the daemon connect.
    st = wait_until(lambda: (lambda s: s if s["counters"]["frames_live"]["value"] == 100
                             else None)(d.status()), 3, "the take from the new upstream")
    assert st["upstream"]["url"] == f"tcp://127.0.0.1:{rport}", st["upstream"]
    assert "upstream.url" in stderr_of(d.proc)
    assert wait_exit(rp, 10, "replay") == 0, stderr_of(rp)
    d.stop()


def _notify_case(abstract: bool):
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    SOCKS.append(ns)
    if abstract:
        name = f"takefill-test-{os.getpid()}-{time.monotonic_ns()}"
        ns.bind("\0" + name)
        env_path = "@" + name
    else:
        env_path = tmp("notify.sock")
        ns.bind(env_path)
    ns.setblocking(False)
    msgs: list[str] = []

    def drain():
        """Everything received so far (the pings keep coming, so never wait for quiet)."""
        while True:
            try:
                msgs.append(ns.recv(4096).decode())
            except BlockingIOError:
                return

    def seen(prefix):
        drain()
        return any(line.startswith(prefix) for m in msgs for line in m.split("\n"))
    rp, rport = start_replay([data("Res16bits.trc"), "--speed", "10", "--wait-clients", "2"])
    d = Daemon(["--upstream", f"tcp://127.0.0.1:{rport}"], "notified",
               env={"NOTIFY_SOCKET": env_path, "WATCHDOG_USEC": "200000"})
    wait_until(lambda: seen("READY=1"), 5, "READY=1")
    wait_until(lambda: seen("STATUS=upstream streaming"), 5, "STATUS=upstream streaming")
    n_ready = sum("READY=1" in m for m in msgs)
    wait_until(lambda: sum(m == "WATCHDOG=1" for m in (drain() or msgs)) >= 3, 5,
               "three watchdog pings")
    d.proc.send_signal(signal.SIGHUP)
    wait_until(lambda: seen("RELOADING=1"), 5, "RELOADING=1")
    wait_until(lambda: seen("STATUS=nothing to reload"), 5, "the reload's STATUS")
    d.proc.send_signal(signal.SIGTERM)
    assert wait_exit(d.proc, 10, "takefilld") == 0, stderr_of(d.proc)
    drain()
    assert msgs[0].startswith("READY=1"), f"first message {msgs[0]!r}"
    assert n_ready == 1
    assert msgs[-1] == "STOPPING=1", f"last message {msgs[-1]!r}"
    rp.kill()
    # A WATCHDOG_PID that is not the daemon's: no pings at all.
    msgs.clear()
    d = Daemon(["--upstream", f"tcp://127.0.0.1:{rport}"], "notified2",
               env={"NOTIFY_SOCKET": env_path, "WATCHDOG_USEC": "100000", "WATCHDOG_PID": "1"})
    wait_until(lambda: seen("READY=1"), 5, "READY=1")
    time.sleep(0.4)
    drain()
    assert not any(m == "WATCHDOG=1" for m in msgs), f"pinged for another pid: {msgs}"
    d.proc.send_signal(signal.SIGINT)
    assert wait_exit(d.proc, 10, "takefilld") == 0, stderr_of(d.proc)


def case_notify():
    """READY=1 once the listeners are bound, STATUS= on upstream changes, WATCHDOG=1 at half
    of WATCHDOG_USEC, RELOADING=1 on SIGHUP, STOPPING=1 last; a path socket and an
    abstract one."""
    _notify_case(False)
    _notify_case(True)


CASES = [
    ("three_recorders", case_three_recorders),
    ("reconnect", case_reconnect),
    ("bad_upstream", case_bad_upstream),
    ("sdk2", case_sdk2),
    ("config_errors", case_config_errors),
    ("reload", case_reload),
    ("reload_upstream", case_reload_upstream),
    ("notify", case_notify),
]


if __name__ == "__main__":
    proc.main(CASES, TMP, kill_all, {"TAKEFILL": TAKEFILL, "TAKEFILLD": TAKEFILLD})
