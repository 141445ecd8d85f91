#!/usr/bin/env python3
"""The fault catalogue of takefilld (issue 6 item 1; docs/RELIABILITY.md cites it): each case
runs the real takefilld (and the real `takefill record` / `takefill replay` where they fit)
on 127.0.0.1, injects one fault, and asserts that the daemon still runs and answers status,
and that every frame is accounted for: frames_in = frames_live + drop_no_defs + drop_shape +
drop_limits + drop_encode; each client that kept up got every live frame once and in order;
each drop or cut is in status with its reason (counters, upstream.decode_errors by reason,
clients.departed[].why). Per client, offered = sent + dropped + refused, and for a client that
left, sent = written + unsent.

Cases (run a few by naming them on the command line):
  up_killed_mid_packet   the upstream ends inside a payload, inside a header, and with a RST
  up_stall               no frames for longer than upstream.stall_ms, then frames again
  up_flood               20,000 frames as fast as the socket takes them
  up_iframes             iFrames skipped, repeated and going backward
  up_defs_change         frames before BODYDEFS, a marker added, a body added, frames of the
                         wrong shape
  up_nan_inf_xempty      NaN, +-Inf and XEMPTY in every coordinate, on both channels
  up_billion_count       counts of a billion (bodies, markers, unidentified, forces) and an
                         analog channels x samples product of 2^32
  up_unterminated        a body name with no NUL, a BODYDEFS marker name with no NUL, a name
                         over 127 bytes
  up_oversized           a payload of exactly upstream.max_payload, one byte over, 4 GiB
  down_stops_reading     a client that never reads is cut off; the others get everything
  down_disconnect_mid_write  clients that close (FIN and RST) with frames queued for them
  down_garbage           clients that send garbage, a 1 GiB header, a bad SUBSCRIBE
  down_churn_200         200 clients connecting and leaving while frames flow; no fd leak
  ctl_malformed          malformed control requests: structured errors, the line still usable
  ctl_huge               lines over control.max_request (5 kB and 4 MiB) and exactly at it
  ctl_pipelined_100      100 requests in one write on one connection: 100 replies in order
  ctl_100_connections    100 control connections at once
  sighup_broken_config   SIGHUP with a syntax error, a value out of bounds, an unknown key,
                         a missing file: the old config runs on, the log says why
  solo_truncated         a solo take cut mid-row (and one cut in its header)
  solo_wrong_markers     a solo take whose markers are not the stream's
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import fakeup as fu  # noqa: E402
import proc  # noqa: E402
import sdk2wire as w  # noqa: E402
import takefile as tk  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
TAKEFILLD = os.environ.get("TAKEFILLD", "")
DATA = os.environ.get("TF_TESTDATA", os.path.join(os.path.dirname(__file__), "..", "data"))
TMP = tempfile.mkdtemp(prefix="tf-faults-")

_P = proc.Procs(TMP)
UPS: list[fu.FakeUpstream] = []
CLIENTS: list[fu.Client] = []
stderr_of = proc.stderr_of
wait_until = proc.wait_until
wait_exit = proc.wait_exit
NAN = float("nan")
INF = float("inf")
XE = w.XEMPTY


def cleanup() -> None:
    while CLIENTS:
        CLIENTS.pop().close()
    while UPS:
        UPS.pop().close()
    _P.kill_all()


def tmp(name: str) -> str:
    return os.path.join(TMP, name)


def data(name: str) -> str:
    return os.path.join(DATA, name)


# ---------------------------------------------------------------- set-up helpers
def merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def write_config(name: str, cfg: dict) -> str:
    path = tmp(name + ".json")
    with open(path, "w") as f:
        json.dump(cfg, f)
    return path


class Daemon(proc.Daemon):
    def __init__(self, args: list[str], name: str = "takefilld"):
        super().__init__(_P, TAKEFILLD, args, name)


def fake(bodies, rate: float = 120.0) -> fu.FakeUpstream:
    up = fu.FakeUpstream(bodies, rate)
    UPS.append(up)
    return up


def daemon_on(up_port: int, name: str, cfg: dict | None = None,
              extra: list[str] | None = None) -> Daemon:
    """takefilld with a config file: the upstream at up_port, fast reconnects, merged with cfg."""
    base = {"upstream": {"url": f"tcp://127.0.0.1:{up_port}", "reconnect_min_ms": 10,
                         "reconnect_max_ms": 50}}
    path = write_config(name, merge(base, cfg or {}))
    return Daemon(["--config", path] + (extra or []), name)


def client(port: int, name: str, **kw) -> fu.Client:
    c = fu.Client(port, name, **kw)
    CLIENTS.append(c)
    return c


def record(port: int, out: str, name: str, extra=()) -> subprocess.Popen:
    return _P.spawn([TAKEFILL, "record", "--connect", f"127.0.0.1:{port}", "--out", out,
                     *extra], name, proc.clean_env())


def recorded_count(p: subprocess.Popen) -> int:
    for line in stderr_of(p).splitlines():
        if line.startswith("recorded "):
            return int(line.split()[1])
    raise AssertionError(f"no 'recorded N frames' line from record: {stderr_of(p)[-1000:]}")


def stop_record(p: subprocess.Popen, want: int, what: str) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    rc = wait_exit(p, 10, what)
    assert rc == 0, f"{what}: exit {rc}: {stderr_of(p)[-1500:]}"
    got = recorded_count(p)
    assert got == want, f"{what}: recorded {got} frames, the daemon released {want}"


def counters(st: dict) -> dict:
    return {k: v["value"] for k, v in st["counters"].items()}


def have_defs(d: Daemon) -> dict | None:
    st = d.status()
    return st if st["server"]["have_defs"] else None


def streaming_clients(d: Daemon, n: int) -> bool:
    return sum(c["state"] == "streaming" for c in d.status()["clients"]["clients"]) >= n


def frames_in_is(d: Daemon, n: int, timeout: float = 15.0) -> dict:
    """Waits until the daemon has decoded n frames in all; the status then."""
    last = {}

    def pred():
        st = d.status()
        last["v"] = counters(st)["frames_in"]
        return st if last["v"] >= n else None
    try:
        return wait_until(pred, timeout, f"{n} frames in")
    except AssertionError:
        raise AssertionError(f"the daemon decoded {last.get('v')} frames, expected {n}") from None


def accounting(d: Daemon, what: str = "") -> dict:
    """The checks every case ends with: the daemon runs and answers; every frame that came in
    went out or was dropped with its reason; every client's frames add up. The status."""
    assert d.alive(), f"{what}: takefilld died: {stderr_of(d.proc, 3000)}"
    st = d.status()
    c = counters(st)
    out = (c["frames_live"] + c["drop_no_defs"] + c["drop_shape"] + c["drop_limits"]
           + c["drop_encode"])
    assert c["frames_in"] == out, (
        f"{what}: frames_in {c['frames_in']} != frames_live {c['frames_live']} + drop_no_defs "
        f"{c['drop_no_defs']} + drop_shape {c['drop_shape']} + drop_limits {c['drop_limits']} "
        f"+ drop_encode {c['drop_encode']}")
    # The corrected channel releases every live frame once nothing is held for a fill.
    if st["fill"]["held_frames"] == 0:
        assert c["frames_corrected"] == c["frames_live"], \
            f"{what}: frames_corrected {c['frames_corrected']} != frames_live " \
            f"{c['frames_live']} with no frame held"
    cl = st["clients"]
    for e in cl["clients"] + cl["departed"]:
        assert e["frames_offered"] == e["frames_sent"] + e["frames_dropped"] + \
            e["frames_refused"], f"{what}: client {e['address']}: offered != sent + dropped + " \
            f"refused: {e}"
    for e in cl["departed"]:
        assert e["frames_sent"] == e["frames_written"] + e["frames_unsent"], \
            f"{what}: departed client {e['address']}: sent != written + unsent: {e}"
        assert e["why"], f"{what}: departed client without a why: {e}"
    return st


def client_entry(st: dict, c: fu.Client, departed: bool = False) -> dict:
    port = c.port
    lst = st["clients"]["departed" if departed else "clients"]
    for e in lst:
        if e["address"].endswith(f":{port}"):
            return e
    raise AssertionError(f"client {c.name} (port {port}) not in status clients."
                         f"{'departed' if departed else 'clients'}: {lst}")


def got_all(c: fu.Client, want: list[int], what: str, timeout: float = 15.0) -> list:
    """c received exactly the frames with iFrames want, in order, each once; the TKFL
    sequence numbers count up from 0 without a gap; its connection is still open."""
    try:
        wait_until(lambda: c.count_frames() >= len(want), timeout, f"{what}: {len(want)} frames")
    except AssertionError:
        raise AssertionError(f"{what}: {c.count_frames()} frames of {len(want)} arrived "
                             f"(eof {c.eof.is_set()}, {c.error})") from None
    time.sleep(0.05)
    msgs = c.msgs()
    seqs = [m[1] for m in msgs]
    assert seqs == list(range(len(msgs))), f"{what}: TKFL sequence numbers not 0, 1, 2, ..."
    got = [struct.unpack_from("<i", m[2])[0] for m in msgs if m[0] == w.FRAME_OF_DATA]
    if got != want:
        for i, (a, b) in enumerate(zip(got, want)):
            if a != b:
                raise AssertionError(f"{what}: frame {i} has iFrame {a}, expected {b} "
                                     f"({len(got)} frames, {len(want)} expected)")
        raise AssertionError(f"{what}: {len(got)} frames, expected {len(want)}")
    assert not c.eof.is_set(), f"{what}: the daemon closed the client ({c.error})"
    return msgs


def markers(i: int, n: int) -> list:
    return [(float(i), float(m), 1000.0 + m) for m in range(n)]


def frames_of(body: str, n_markers: int, iframes) -> list[bytes]:
    return [fu.raw_frame(i, [(body, markers(i, n_markers))]) for i in iframes]


def fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def mem_kb(pid: int, key: str = "VmHWM") -> int:
    """VmHWM (peak resident set) or VmRSS of pid, in kB."""
    with open(f"/proc/{pid}/status") as f:
        return next(int(x.split()[1]) for x in f if x.startswith(key + ":"))


def settled_fds(pid: int) -> int:
    """The daemon's fd count once it has held still for 0.2 s (a control connection the
    test just closed may still be open in the daemon for a moment)."""
    last, since = fds(pid), time.monotonic()
    deadline = since + 5
    while time.monotonic() - since < 0.2 and time.monotonic() < deadline:
        time.sleep(0.02)
        n = fds(pid)
        if n != last:
            last, since = n, time.monotonic()
    return last


def log_of(d: Daemon) -> str:
    return stderr_of(d.proc)


def start(up: fu.FakeUpstream, name: str, cfg: dict | None = None, n_clients: int = 1,
          extra: list[str] | None = None):
    """A daemon on up, the first upstream connection, and n raw clients subscribed to live."""
    d = daemon_on(up.port, name, cfg, extra)
    conn = up.accept()
    wait_until(lambda: have_defs(d), 10, "the daemon to take BODYDEFS")
    cls = [client(d.port, f"{name}-c{i}") for i in range(n_clients)]
    wait_until(lambda: streaming_clients(d, n_clients), 10, f"{n_clients} subscribed clients")
    return d, conn, cls


# ---------------------------------------------------------------- upstream faults
def case_up_killed_mid_packet():
    """The upstream dies inside a payload, inside a header and with a RST (each after 50
    frames): the daemon counts each cut, reconnects, and its clients (a raw one and a real
    `takefill record`) keep their connections and get the 200 frames that arrived whole."""
    body = [("A", ["m1", "m2", "m3"])]
    up = fake(body)
    d, conn, (raw,) = start(up, "killed")
    out = tmp("killed.trc")
    rec = record(d.port, out, "killed-rec")
    wait_until(lambda: streaming_clients(d, 2), 10, "the recorder")
    sent: list[int] = []
    nxt = 1
    cuts = [("inside a payload", False, lambda h, p: h + p[:len(p) // 2]),
            ("inside a header", False, lambda h, p: h[:8]),
            ("RST inside a payload", True, lambda h, p: h + p[:10])]
    reasons = []
    for label, rst, part in cuts:
        conn.frames(frames_of("A", 3, range(nxt, nxt + 50)))
        sent += list(range(nxt, nxt + 50))
        nxt += 50
        frames_in_is(d, len(sent))
        before = d.status()["upstream"]
        p = frames_of("A", 3, [nxt])[0]
        nxt += 1  # that frame is lost with the connection
        conn.cut(part(conn.header(w.FRAME_OF_DATA, len(p)), p), rst=rst)
        conn = up.accept()
        st = wait_until(lambda: (lambda s: s if s["upstream"]["state"] == "streaming" else None)(
            d.status()), 10, f"streaming again after the cut {label}")
        u = st["upstream"]
        assert u["reconnects"] == before["reconnects"] + 1, f"{label}: reconnects {u}"
        reasons.append((label, u["decode_errors_total"] - before["decode_errors_total"],
                        u["last_error"]))
    conn.frames(frames_of("A", 3, range(nxt, nxt + 50)))
    sent += list(range(nxt, nxt + 50))
    st = frames_in_is(d, len(sent))
    got_all(raw, sent, "raw client")
    st = accounting(d, "killed")
    c = counters(st)
    assert c["frames_live"] == 200 and c["upstream_reconnects"] == 3, c
    u = st["upstream"]
    # Each lost frame is a one-frame iFrame gap in the ring (upstream.iframe_gaps counts
    # within one connection only).
    ring = st["ring"]["bodies"][0]
    assert ring["iframe_gaps"] == 3 and ring["iframe_skipped"] == 3, ring
    # A message cut by the end of the connection is a decode error (TF_E_TRUNCATED) and
    # the last error names it. After a RST the kernel throws away what the daemon had not
    # read yet, so the half message may never reach it: then the reset is what it reports.
    for label, n_err, last in reasons:
        reset_seen = label.startswith("RST") and n_err == 0 and "reset" in (last or "")
        assert n_err == 1 or reset_seen, \
            f"cut {label}: {n_err} decode errors counted (last_error {last!r}); " \
            f"decode_errors {u['decode_errors']}"
    assert u["decode_errors"].get("TF_E_TRUNCATED", 0) >= 2, u["decode_errors"]
    e = client_entry(st, raw)
    assert e["frames_offered"] == 200 and e["frames_written"] == 200, e
    assert len(st["clients"]["clients"]) == 2 and st["clients"]["departed_total"] == 0, \
        f"a client lost its connection: {st['clients']}"
    assert rec.poll() is None, f"the recorder ended: {stderr_of(rec)[-500:]}"
    stop_record(rec, 200, "record")
    # The recorder writes each lost frame as a blank row (its log says so): frames 1..203,
    # the three lost ones empty, the others as sent.
    got = tk.read_trc(out)
    assert got.frames == list(range(1, 204)), f"recorded iFrames {got.frames[:5]}..."
    for i, row in zip(got.frames, got.rows):
        if i in sent:
            assert row[2] == (float(i), 2.0, 1002.0), f"recorded frame {i}: {row}"
        else:
            assert all(m is None for m in row), f"lost frame {i} recorded as {row}"
    assert "iFrame gaps: 3" in stderr_of(rec), stderr_of(rec)[-500:]
    d.stop()


def case_up_stall():
    """No frame for 3 x upstream.stall_ms: state "stalled" (no reconnect, clients kept, a
    HEARTBEAT meanwhile), then frames again: "streaming"; all 40 frames arrive in order."""
    up = fake([("A", ["m1", "m2"])])
    d, conn, (c,) = start(up, "stall", {"upstream": {"stall_ms": 200},
                                        "downstream": {"heartbeat_ms": 50}})
    conn.frames(frames_of("A", 2, range(1, 21)))
    frames_in_is(d, 20)
    t0 = time.monotonic()
    st = wait_until(lambda: (lambda s: s if s["upstream"]["state"] == "stalled" else None)(
        d.status()), 5, "state stalled")
    waited = time.monotonic() - t0
    assert st["upstream"]["reconnects"] == 0, st["upstream"]
    time.sleep(0.3)
    n_before = len(c.msgs())
    conn.frames(frames_of("A", 2, range(21, 41)))
    st = frames_in_is(d, 40)
    st = wait_until(lambda: (lambda s: s if s["upstream"]["state"] == "streaming" else None)(
        d.status()), 5, "streaming again")
    msgs = got_all(c, list(range(1, 41)), "client")
    types = [m[0] for m in msgs[:n_before]]
    first = types.index(w.FRAME_OF_DATA)
    assert w.HEARTBEAT in types[first:], "no HEARTBEAT while the upstream stalled"
    st = accounting(d, "stall")
    assert st["upstream"]["reconnects"] == 0 and counters(st)["frames_live"] == 40, st["upstream"]
    assert "stalled" in log_of(d), log_of(d)[-1500:]
    d.stop()
    return f"stalled after {waited:.2f} s"


def case_up_flood():
    """20,000 frames written as fast as the socket takes them: all counted, every one
    forwarded, a raw client and a real recorder get all of them in order."""
    n = 20000
    up = fake([("A", ["m1", "m2", "m3", "m4"])])
    d, conn, (c,) = start(up, "flood")
    out = tmp("flood.trc")
    rec = record(d.port, out, "flood-rec", ["--frames", str(n)])
    wait_until(lambda: streaming_clients(d, 2), 10, "the recorder")
    payloads = frames_of("A", 4, range(1, n + 1))
    t0 = time.monotonic()
    conn.frames(payloads)
    frames_in_is(d, n, 30)
    secs = time.monotonic() - t0
    got_all(c, list(range(1, n + 1)), "raw client", 30)
    st = accounting(d, "flood")
    cn = counters(st)
    assert cn["frames_live"] == n and cn["clients_dropped_slow"] == 0, cn
    assert client_entry(st, c)["frames_offered"] == n
    rc = wait_exit(rec, 30, "record --frames")
    assert rc == 0 and recorded_count(rec) == n, stderr_of(rec)[-1000:]
    got = tk.read_trc(out)
    assert got.frames == list(range(1, n + 1)), "recorded iFrames differ"
    assert got.rows[n - 1][3] == (float(n), 3.0, 1003.0), got.rows[n - 1]
    d.stop()
    return f"{n} frames in {secs:.2f} s ({n / secs:.0f} frames/s)"


def expected_iframe_counts(seq: list[int]) -> dict:
    out = {"iframe_gaps": 0, "iframe_skipped": 0, "iframe_repeats": 0, "iframe_backward": 0}
    for a, b in zip(seq, seq[1:]):
        if b - a > 1:
            out["iframe_gaps"] += 1
            out["iframe_skipped"] += b - a - 1
        elif b == a:
            out["iframe_repeats"] += 1
        elif b < a:
            out["iframe_backward"] += 1
    return out


def case_up_iframes():
    """iFrames that skip, repeat and go backward: every frame is forwarded as it came, and
    status counts each irregularity (ring and upstream)."""
    seq = list(range(1, 11)) + [15, 15, 16, 12, 13, 14, 14, 100, -5, -4]
    up = fake([("A", ["m1", "m2"])])
    d, conn, (c,) = start(up, "iframes")
    conn.frames(frames_of("A", 2, seq))
    frames_in_is(d, len(seq))
    got_all(c, seq, "client")
    st = accounting(d, "iframes")
    want = expected_iframe_counts(seq)
    ring = st["ring"]["bodies"]
    assert len(ring) == 1, ring
    for k, v in want.items():
        assert ring[0][k] == v, f"ring.{k} {ring[0][k]}, expected {v} for iFrames {seq}"
    u = st["upstream"]
    assert u["iframe_gaps"] == want["iframe_gaps"] and \
        u["iframe_skipped"] == want["iframe_skipped"], f"upstream {u}, expected {want}"
    assert counters(st)["frames_live"] == len(seq)
    d.stop()


def case_up_defs_change():
    """Frames before any BODYDEFS (drop_no_defs); a marker added and a body added mid-stream
    (defs_changes, DEFS_CHANGED to the client before the first frame of the new shape);
    frames of the old shape and a renamed body after a change (drop_shape, the daemon asks
    for BODYDEFS again)."""
    a3 = [("A", ["m1", "m2", "m3"])]
    a4 = [("A", ["m1", "m2", "m3", "m4"])]
    a4b2 = a4 + [("B", ["b1", "b2"])]
    up = fake(a3)
    d = daemon_on(up.port, "defs", {"upstream": {"bodydefs_retry_ms": 5000}})
    conn = up.accept(send_defs=False)
    conn.frames(frames_of("A", 3, [1, 2, 3]))
    frames_in_is(d, 3)
    conn.send(w.BODYDEFS, up.defs)
    wait_until(lambda: have_defs(d), 10, "BODYDEFS")
    c = client(d.port, "defs-c")
    wait_until(lambda: streaming_clients(d, 1), 10, "the client")
    live = []

    def two(i):
        return fu.raw_frame(i, [("A", markers(i, 4)), ("B", markers(i, 2))])
    conn.frames(frames_of("A", 3, range(10, 20)))
    live += list(range(10, 20))
    frames_in_is(d, 13)
    conn.send(w.BODYDEFS, up.set_defs(a4))
    conn.frames(frames_of("A", 4, range(20, 30)))
    live += list(range(20, 30))
    frames_in_is(d, 23)
    conn.frames(frames_of("A", 3, range(30, 35)))      # the old shape: dropped
    frames_in_is(d, 28)
    wait_until(lambda: w.REQUEST_BODYDEFS in conn.requests, 5,
               "REQUEST_BODYDEFS after frames of the wrong shape")
    time.sleep(0.1)  # the answer (the same definitions) reaches the daemon
    conn.send(w.BODYDEFS, up.set_defs(a4b2))
    conn.frames([two(i) for i in range(35, 45)])
    live += list(range(35, 45))
    frames_in_is(d, 38)
    conn.frames([fu.raw_frame(45, [("A", markers(45, 4)), ("Z", markers(45, 2))])])
    conn.frames([two(i) for i in range(46, 51)])
    live += list(range(46, 51))
    frames_in_is(d, 44)
    msgs = got_all(c, live, "client")
    st = accounting(d, "defs")
    cn = counters(st)
    assert cn["drop_no_defs"] == 3, f"drop_no_defs {cn['drop_no_defs']}"
    assert cn["drop_shape"] == 6, f"drop_shape {cn['drop_shape']}"
    assert cn["defs_changes"] == 2, f"defs_changes {cn['defs_changes']}"
    assert cn["frames_live"] == len(live)
    assert st["upstream"]["shape_mismatches"] >= 6, st["upstream"]
    assert st["server"]["generation"] == 3, st["server"]
    # The client: BODYDEFS (3 markers), 10 frames, DEFS_CHANGED (4), 10 frames,
    # DEFS_CHANGED (4 + 2), 15 frames; every frame of the shape announced before it.
    shape = None
    changes = []
    for t, _, p in msgs:
        if t == w.BODYDEFS:
            shape = w.unpack_bodydefs(p)
        elif t == w.DEFS_CHANGED:
            gen, defs = w.unpack_defs_changed(p)
            shape = w.unpack_bodydefs(defs)
            changes.append((gen, shape))
        elif t == w.FRAME_OF_DATA:
            f = w.unpack_frame(p)
            got = [(n, len(m)) for n, m in f["bodies"]]
            assert got == [(n, len(m)) for n, m in shape], \
                f"frame {f['iframe']} of shape {got} after definitions {shape}"
    assert changes == [(2, a4), (3, a4b2)], f"DEFS_CHANGED {changes}"
    log = log_of(d)
    assert "no BODYDEFS yet" in log and "BODYDEFS 'A' with 4" in log, log[-2000:]
    d.stop()


def case_up_nan_inf_xempty():
    """A storm of NaN, +-Inf and XEMPTY in every coordinate: each frame is forwarded; a
    marker is missing (flag 0x01, XEMPTY x 3 on the wire) exactly when x is XEMPTY or any
    coordinate is NaN, and other values (Inf, a lone XEMPTY in y) go out as they came; the
    corrected channel releases every frame too; nothing crashes."""
    pats = [(NAN, NAN, NAN), (NAN, 1, 2), (1, NAN, 2), (1, 2, NAN), (INF, 1, 2), (-INF, 1, 2),
            (1, INF, -INF), (XE, XE, XE), (XE, 1, 2), (1, XE, 2), (1, 2, 3), (INF, INF, INF),
            (-XE, 0, 0), (NAN, INF, XE)]
    nm = 8
    up = fake([("A", [f"m{k}" for k in range(nm)])])
    d, conn, (c,) = start(up, "nan", {"fill": {"latency_budget_s": 0.2}})
    cor = client(d.port, "nan-corrected", channel=1)
    wait_until(lambda: streaming_clients(d, 2), 10, "the corrected client")
    n = 600
    want = []
    payloads = []
    for i in range(1, n + 1):
        ms = []
        for k in range(nm):
            # Runs of several frames per pattern, so spans open, close and get filled next
            # to Inf values too.
            p = pats[(i // (k + 2) + k) % len(pats)] if k < nm - 1 else (float(i), 0.0, 0.0)
            ms.append(tuple(float(v) for v in p))
        want.append(ms)
        payloads.append(fu.raw_frame(i, [("A", ms)]))
    for k in range(0, n, 100):
        conn.frames(payloads[k:k + 100])
        time.sleep(0.02)
    frames_in_is(d, n)
    msgs = got_all(c, list(range(1, n + 1)), "live client")
    frames = [w.unpack_frame(m[2]) for m in msgs if m[0] == w.FRAME_OF_DATA]
    n_missing = 0
    for i, f in enumerate(frames):
        for k, (sent, got, flag) in enumerate(zip(want[i], f["bodies"][0][1], f["flags"][0])):
            missing = sent[0] == XE or any(math.isnan(v) for v in sent)
            n_missing += missing
            if missing:
                assert got is None and flag & w.MF_MISSING, \
                    f"frame {i + 1} marker {k}: sent {sent}, got {got} flags {flag}"
            else:
                assert got == tuple(w.f32(v) for v in sent) and not flag & w.MF_MISSING, \
                    f"frame {i + 1} marker {k}: sent {sent}, got {got} flags {flag}"
    wait_until(lambda: d.status()["fill"]["held_frames"] == 0, 10,
               "the corrected channel to release everything")
    st = accounting(d, "nan")
    cn = counters(st)
    assert cn["frames_live"] == n and cn["frames_corrected"] == n, \
        f"frames_live {cn['frames_live']} frames_corrected {cn['frames_corrected']}"
    got_all(cor, list(range(1, n + 1)), "corrected client")
    d.stop()
    return f"{n_missing} missing markers, {st['spans']['closed']} spans closed"


def case_up_billion_count():
    """Counts of a billion (nBodies, nMarkers, nUnidentifiedMarkers, force plates) and an
    analog count pair whose product is 2^32: each is a decode error by reason with the byte
    offset in upstream.last_error, the connection is closed, the daemon reconnects, nothing
    is allocated for them, and the good frames around them all arrive."""
    B = 1_000_000_000
    head = struct.pack("<i", 7)

    def tail(unident=0, analog=(0, 0), forces=(0, 0)):
        return struct.pack("<iiiii", unident, *analog, *forces) + struct.pack("<if", 0, 0.0)
    body = b"A\0" + struct.pack("<i", 2) + struct.pack("<6f", 1, 2, 3, 4, 5, 6) + \
        struct.pack("<ii", 0, 0)
    bad = [("nBodies", head + struct.pack("<i", B) + body + tail(), 4),
           ("nMarkers", head + struct.pack("<i", 1) + b"A\0" + struct.pack("<i", B) +
            b"\0" * 64, 10),
           ("nUnidentifiedMarkers", head + struct.pack("<i", 1) + body + tail(unident=B), 46),
           ("analog 65536 x 65536", head + struct.pack("<i", 1) + body +
            tail(analog=(65536, 65536)), 50),
           ("force plates", head + struct.pack("<i", 1) + body + tail(forces=(B, 1)), 58)]
    up = fake([("A", ["m1", "m2"])])
    d, conn, (c,) = start(up, "billion")
    sent: list[int] = []
    nxt = 1
    seen = []
    for label, payload, offset in bad:
        conn.frames(frames_of("A", 2, range(nxt, nxt + 5)))
        sent += list(range(nxt, nxt + 5))
        nxt += 5
        frames_in_is(d, len(sent))
        before = d.status()["upstream"]
        conn.send(w.FRAME_OF_DATA, payload)
        assert conn.wait_hangup(10), f"{label}: the daemon kept the connection"
        st = wait_until(lambda: (lambda s: s if s["upstream"]["decode_errors_total"] >
                                 before["decode_errors_total"] else None)(d.status()), 5,
                        f"{label}: the decode error counted")
        u = st["upstream"]
        new = {k: v - before["decode_errors"].get(k, 0) for k, v in u["decode_errors"].items()
               if v != before["decode_errors"].get(k, 0)}
        assert sum(new.values()) == 1, f"{label}: decode errors {new}"
        seen.append((label, next(iter(new)), u["last_error"]))
        assert f"at byte {offset}:" in u["last_error"], \
            f"{label}: last_error {u['last_error']!r} does not give byte {offset}"
        conn = up.accept()
    conn.frames(frames_of("A", 2, range(nxt, nxt + 5)))
    sent += list(range(nxt, nxt + 5))
    frames_in_is(d, len(sent))
    got_all(c, sent, "client")
    st = accounting(d, "billion")
    peak = mem_kb(d.proc.pid)
    assert peak < 256 * 1024, f"peak RSS {peak} kB: something was allocated for a count"
    cn = counters(st)
    assert cn["upstream_decode_errors"] == len(bad) and cn["upstream_reconnects"] == len(bad), cn
    assert cn["frames_live"] == len(sent) and cn["frames_in"] == len(sent), cn
    d.stop()
    return "; ".join(f"{label}: {why}" for label, why, _ in seen)


def case_up_unterminated():
    """A body name that runs to the end of the payload with no NUL, a BODYDEFS whose marker
    name has no NUL, and a body name over 127 bytes: each a decode error by reason, the
    connection closed and reconnected; good frames before and after arrive."""
    up = fake([("A", ["m1", "m2"])])
    d, conn, (c,) = start(up, "unterm")
    sent: list[int] = []
    nxt = 1
    bad = [("frame body name", w.FRAME_OF_DATA, struct.pack("<ii", 9, 1) + b"A" * 60,
            {"TF_E_STRING"}),
           ("BODYDEFS marker name", w.BODYDEFS, struct.pack("<i", 1) + b"A\0" +
            struct.pack("<i", 1) + b"m" * 100, {"TF_E_STRING"}),
           ("frame body name of 200 bytes", w.FRAME_OF_DATA, struct.pack("<ii", 9, 1) +
            b"A" * 200 + b"\0" + b"\0" * 40, {"TF_E_NAME_LONG"})]
    seen = []
    for label, ptype, payload, reasons in bad:
        conn.frames(frames_of("A", 2, range(nxt, nxt + 5)))
        sent += list(range(nxt, nxt + 5))
        nxt += 5
        frames_in_is(d, len(sent))
        before = d.status()["upstream"]
        conn.send(ptype, payload)
        assert conn.wait_hangup(10), f"{label}: the daemon kept the connection"
        st = wait_until(lambda: (lambda s: s if s["upstream"]["decode_errors_total"] >
                                 before["decode_errors_total"] else None)(d.status()), 5,
                        f"{label}: the decode error counted")
        new = {k for k, v in st["upstream"]["decode_errors"].items()
               if v != before["decode_errors"].get(k, 0)}
        assert new <= reasons and new, f"{label}: decode errors {new}, expected {reasons}"
        seen.append(f"{label}: {st['upstream']['last_error']}")
        conn = up.accept()
    conn.frames(frames_of("A", 2, range(nxt, nxt + 5)))
    sent += list(range(nxt, nxt + 5))
    frames_in_is(d, len(sent))
    got_all(c, sent, "client")
    st = accounting(d, "unterm")
    cn = counters(st)
    assert cn["upstream_decode_errors"] == 3 and cn["upstream_reconnects"] == 3, cn
    assert st["server"]["generation"] == 1, "the bad BODYDEFS changed the definitions"
    d.stop()
    return "; ".join(seen)


def case_up_oversized():
    """upstream.max_payload 4096: a frame of exactly 4096 bytes passes; 4097 bytes, and a
    header announcing 4 GiB, close the connection with TF_E_TOO_LARGE; the daemon
    reconnects and the good frames all arrive."""
    mp = 4096
    up = fake([("A", ["m1", "m2"])])
    d, conn, (c,) = start(up, "oversized", {"upstream": {"max_payload": mp}})

    def padded(i, size):
        p = fu.raw_frame(i, [("A", markers(i, 2))])
        k = size - len(p) - 8
        return p + struct.pack("<ii", 999, k) + b"\0" * k   # an unknown tag, skipped
    sent: list[int] = []
    conn.frames(frames_of("A", 2, range(1, 6)) + [padded(6, mp)])
    sent += list(range(1, 7))
    frames_in_is(d, 6)
    big = padded(7, mp + 1)
    bad = [("one byte over", conn.header(w.FRAME_OF_DATA, len(big)) + big),
           ("4 GiB header", None)]
    nxt = 8
    for label, blob in bad:
        before = d.status()["upstream"]
        conn.raw(blob if blob else conn.header(w.FRAME_OF_DATA, 0xFFFFFFFF))
        assert conn.wait_hangup(10), f"{label}: the daemon kept the connection"
        st = wait_until(lambda: (lambda s: s if s["upstream"]["decode_errors_total"] >
                                 before["decode_errors_total"] else None)(d.status()), 5,
                        f"{label}: the error counted")
        errs = st["upstream"]["decode_errors"]
        assert errs.get("TF_E_TOO_LARGE", 0) == before["decode_errors"].get(
            "TF_E_TOO_LARGE", 0) + 1, f"{label}: decode errors {errs}"
        conn = up.accept()
        conn.frames(frames_of("A", 2, range(nxt, nxt + 5)))
        sent += list(range(nxt, nxt + 5))
        nxt += 6
        frames_in_is(d, len(sent))
    got_all(c, sent, "client")
    st = accounting(d, "oversized")
    cn = counters(st)
    assert cn["upstream_decode_errors"] == 2 and cn["upstream_reconnects"] == 2, cn
    d.stop()


# ---------------------------------------------------------------- downstream faults
def paced(conn: fu.Conn, payloads: list[bytes], per: int = 200, pause: float = 0.01) -> None:
    for k in range(0, len(payloads), per):
        conn.frames(payloads[k:k + per])
        time.sleep(pause)


def case_down_stops_reading():
    """downstream.queue_limit 256 KiB: a client that subscribes and never reads is cut off
    ("cut off: client too slow"), counted, and got exactly the frames its accounting says
    were written, in order; a raw client and a real recorder get every frame."""
    nm = 30
    n = 12000
    up = fake([("A", [f"m{k}" for k in range(nm)])])
    d, conn, (good,) = start(up, "slow", {"downstream": {"queue_limit": 262144}})
    slow = client(d.port, "slow-stalled", rcvbuf=4096, read=False)
    out = tmp("slow.trc")
    rec = record(d.port, out, "slow-rec")
    wait_until(lambda: streaming_clients(d, 3), 10, "three clients")
    paced(conn, frames_of("A", nm, range(1, n + 1)))
    frames_in_is(d, n, 30)
    got_all(good, list(range(1, n + 1)), "reading client", 30)
    st = wait_until(lambda: (lambda s: s if s["clients"]["departed_total"] >= 1 else None)(
        d.status()), 10, "the stalled client to be cut off")
    st = accounting(d, "slow")
    e = client_entry(st, slow, departed=True)
    assert e["why"].startswith("cut off: client too slow"), f"why {e['why']!r}"
    cn = counters(st)
    assert cn["clients_dropped_slow"] == 1 and cn["frames_live"] == n, cn
    assert e["frames_offered"] < n, f"the stalled client was offered every frame: {e}"
    slow.drain_now(3)
    assert slow.eof.is_set(), "the stalled client's connection is still open"
    got = slow.frame_iframes()
    assert got == list(range(1, len(got) + 1)), "the stalled client's frames are not 1, 2, ..."
    assert len(got) == e["frames_written"], \
        f"the stalled client read {len(got)} whole frames, status says written " \
        f"{e['frames_written']} (sent {e['frames_sent']}, unsent {e['frames_unsent']})"
    t = [m[0] for m in slow.msgs()]
    if w.ERROR in t:
        code, text = w.unpack_error(slow.msgs()[t.index(w.ERROR)][2])
        assert "too slow" in text, f"ERROR {code} {text!r}"
    stop_record(rec, n, "record")
    assert len(st["clients"]["clients"]) == 2, st["clients"]["clients"]
    d.stop()
    return f"stalled client cut after {e['frames_written']} frames written, " \
           f"{e['frames_unsent']} unsent"


def case_down_disconnect_mid_write():
    """Two clients stop reading until frames are queued for them in the daemon, then one
    closes (FIN) and one resets (RST): both are listed as departed with why and counts that
    add up (sent = written + unsent); the daemon runs on and a reading client gets all."""
    nm = 30
    up = fake([("A", [f"m{k}" for k in range(nm)])])
    d, conn, (good,) = start(up, "midwrite")
    fin = client(d.port, "midwrite-fin", rcvbuf=4096, read=False)
    rst = client(d.port, "midwrite-rst", rcvbuf=4096, read=False)
    wait_until(lambda: streaming_clients(d, 3), 10, "three clients")
    # Frames until the daemon holds some for both (the kernel buffers take the first MiB).
    nxt = 1

    def queued():
        st = d.status()
        try:
            return st if all(client_entry(st, x)["queued_bytes"] > 0 for x in (fin, rst)) \
                else None
        except AssertionError:
            return None
    while not queued():
        assert nxt < 60000, "60,000 frames and nothing queued for the stalled clients"
        paced(conn, frames_of("A", nm, range(nxt, nxt + 1000)))
        nxt += 1000
    # A FIN: the client half-closes (a close() with unread data would send a RST).
    fin.s.shutdown(socket.SHUT_WR)
    rst.close(rst=True)
    paced(conn, frames_of("A", nm, range(nxt, nxt + 3000)))
    n = nxt + 2999
    frames_in_is(d, n, 30)
    got_all(good, list(range(1, n + 1)), "reading client", 30)
    st = wait_until(lambda: (lambda s: s if s["clients"]["departed_total"] >= 2 else None)(
        d.status()), 10, "both to be departed")
    st = accounting(d, "midwrite")
    notes = []
    # The reset reaches the daemon through its read or through a write, whichever first.
    for x, whys in ((fin, ("closed by the client",)),
                    (rst, ("connection reset by peer", "write failed: connection reset by peer",
                           "write failed: broken pipe"))):
        e = client_entry(st, x, departed=True)
        assert e["why"] in whys, f"{x.name}: why {e['why']!r}, expected one of {whys}: {e}"
        assert e["frames_unsent"] > 0, f"{x.name}: nothing was left unsent: {e}"
        notes.append(f"{x.name}: {e['why']!r} written {e['frames_written']} unsent "
                     f"{e['frames_unsent']}")
    assert st["clients"]["connected"] == 1, st["clients"]
    assert counters(st)["frames_live"] == n
    d.stop()
    return "; ".join(notes)


def case_down_garbage():
    """Clients that send garbage instead of HELLO_WORLD, garbage after it, a header
    announcing 1 GiB, a SUBSCRIBE to channel 9, or half a header before closing: each is cut
    off (or leaves) with the reason in clients.departed[].why and counted; a reading client
    and a recorder get every frame."""
    up = fake([("A", ["m1", "m2"])])
    d, conn, (good,) = start(up, "garbage")
    out = tmp("garbage.trc")
    rec = record(d.port, out, "garbage-rec")
    wait_until(lambda: streaming_clients(d, 2), 10, "the recorder")
    conn.frames(frames_of("A", 2, range(1, 101)))
    frames_in_is(d, 100)
    hello = w.pack_msg(w.HELLO_WORLD, w.pack_me("bad client"), 0)
    cases = [("garbage first", b"GARBAGE!" * 8, ("cut off: bad TKFL stream", "bad magic")),
             ("garbage after HELLO", hello + b"\xde\xad\xbe\xef" * 8,
              ("cut off: bad TKFL stream at stream offset 148", "bad magic")),
             ("1 GiB header", hello + w.pack_header(w.COMMENT, 1 << 30, 1),
              ("cut off: bad TKFL stream", "payload larg")),
             ("SUBSCRIBE channel 9", hello + w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(9), 1),
              ("cut off: bad SUBSCRIBE",)),
             ("half a header, then FIN", hello + w.pack_header(w.SUBSCRIBE, 8, 1)[:7],
              ("closed by the client",))]
    socks = []
    for label, blob, _ in cases:
        s = socket.create_connection(("127.0.0.1", d.port), timeout=5)
        s.sendall(blob)
        socks.append((s, s.getsockname()[1]))
    # The half-header client closes; the others must be closed by the daemon.
    socks[-1][0].shutdown(socket.SHUT_WR)
    for (label, _, _), (s, _) in zip(cases, socks):
        s.settimeout(5)
        try:
            while s.recv(65536):
                pass
        except socket.timeout:
            raise AssertionError(f"{label}: the daemon kept the connection open") from None
        except OSError:
            pass
        s.close()
    conn.frames(frames_of("A", 2, range(101, 201)))
    frames_in_is(d, 200)
    got_all(good, list(range(1, 201)), "reading client")
    st = wait_until(lambda: (lambda s: s if s["clients"]["departed_total"] >= len(cases)
                             else None)(d.status()), 5, "every bad client departed")
    st = accounting(d, "garbage")
    gone = st["clients"]["departed"]
    assert len(gone) == len(cases), f"departed {gone}"
    for (label, _, words), (_, port) in zip(cases, socks):
        e = next((g for g in gone if g["address"].endswith(f":{port}")), None)
        assert e is not None, f"{label}: not in clients.departed: {gone}"
        assert all(x in e["why"] for x in words), f"{label}: why {e['why']!r}, wanted {words}"
        assert e["frames_offered"] == 0, f"{label}: offered frames: {e}"
    cn = counters(st)
    assert cn["clients_dropped_error"] == len(cases) - 1, \
        f"clients_dropped_error {cn['clients_dropped_error']}, {len(cases) - 1} were cut off: " \
        f"{[e['why'] for e in gone]}"
    stop_record(rec, 200, "record")
    d.stop()
    return "; ".join(e["why"][:60] for e in gone)


def case_down_churn_200():
    """200 clients connect and leave (close at once, after HELLO, after reading a little,
    with a RST) while frames flow: connected returns to its baseline, accepted and departed
    both grow by 200, every departed entry adds up, the daemon's fds return to their count
    before, and a steady client gets every frame."""
    up = fake([("A", ["m1", "m2", "m3"])])
    d, conn, (steady,) = start(up, "churn")
    stop = threading.Event()
    sent = [0]
    err: list[str] = []

    def pump():
        i = 1
        try:
            while not stop.is_set():
                conn.frames(frames_of("A", 3, range(i, i + 10)))
                i += 10
                sent[0] = i - 1
                time.sleep(0.01)
        except OSError as e:
            err.append(str(e))
    th = threading.Thread(target=pump, daemon=True)
    th.start()
    try:
        wait_until(lambda: steady.count_frames() > 50, 10, "frames to flow")
        st0 = d.status()
        fd0 = settled_fds(d.proc.pid)
        acc0 = counters(st0)["clients_accepted"]
        dep0 = st0["clients"]["departed_total"]
        conn0 = st0["clients"]["connected"]
        for batch in range(20):
            socks = []
            for k in range(10):
                i = batch * 10 + k
                s = socket.create_connection(("127.0.0.1", d.port), timeout=5)
                mode = i % 4
                if mode >= 1:
                    s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me(f"churn{i}"), 0))
                if mode >= 2:
                    s.sendall(w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(i % 2), 1))
                socks.append((mode, s))
            for mode, s in socks:
                if mode == 2:
                    s.recv(4096)
                if mode == 3:
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                s.close()

        def settled():
            st = d.status()
            return st if (st["clients"]["connected"] == conn0 and
                          st["clients"]["departed_total"] == dep0 + 200 and
                          fds(d.proc.pid) == fd0) else None
        try:
            st = wait_until(settled, 10, "the churn to settle")
        except AssertionError:
            st = d.status()
            raise AssertionError(
                f"after 200 clients: connected {st['clients']['connected']} (baseline "
                f"{conn0}), departed_total {st['clients']['departed_total']} (expected "
                f"{dep0 + 200}), fds {fds(d.proc.pid)} (before {fd0})") from None
        assert counters(st)["clients_accepted"] == acc0 + 200, \
            f"clients_accepted {counters(st)['clients_accepted']}, expected {acc0 + 200}"
    finally:
        stop.set()
        th.join(5)
    assert not err, f"fake upstream: {err}"
    frames_in_is(d, sent[0])
    got_all(steady, list(range(1, sent[0] + 1)), "steady client")
    st = accounting(d, "churn")
    assert len(st["clients"]["departed"]) == 64, len(st["clients"]["departed"])
    cn = counters(st)
    assert cn["clients_rejected_full"] == 0, cn
    d.stop()
    return f"{sent[0]} frames during the churn, fds {fd0} before and after"


# ---------------------------------------------------------------- control socket faults
class Ctl:
    """One connection to the control socket, line by line."""

    def __init__(self, path: str):
        self.s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.s.settimeout(10)
        self.s.connect(path)
        self.buf = b""

    def send(self, line: bytes) -> None:
        self.s.sendall(line + b"\n")

    def recv(self) -> dict:
        while b"\n" not in self.buf:
            chunk = self.s.recv(1 << 20)
            if not chunk:
                raise AssertionError(f"control connection closed after {self.buf[:200]!r}")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        r = json.loads(line)
        assert r.get("v") == 1, f"reply without v:1: {line[:200]!r}"
        return r

    def ask(self, line: bytes) -> dict:
        self.send(line)
        return self.recv()

    def close(self) -> None:
        self.s.close()


def structured_error(r: dict, what: str) -> str:
    assert r.get("ok") is False, f"{what}: accepted: {r}"
    e = r.get("error")
    assert isinstance(e, dict) and isinstance(e.get("code"), str) and e["code"] and \
        isinstance(e.get("message"), str) and e["message"], f"{what}: unstructured error {r}"
    return e["code"]


def quiet_daemon(name: str, cfg: dict | None = None) -> tuple[Daemon, fu.FakeUpstream]:
    up = fake([("A", ["m1"])])
    d = daemon_on(up.port, name, cfg)
    up.accept()
    wait_until(lambda: have_defs(d), 10, "BODYDEFS")
    return d, up


def case_ctl_malformed():
    """Malformed control requests on one connection: each gets a structured error
    ({"ok": false, "error": {"code", "message"}}), ctl_errors counts them, and the
    connection answers a status request after each."""
    d, _ = quiet_daemon("ctlbad")
    bad = [b"not json", b"[1,2,3]", b'{"cmd": 5}', b'{"cmd": "no_such_command"}', b"{}",
           b'{"cmd": "status", "section": "no_such_section"}', b'{"cmd": "status"',
           b"\xff\xfe garbage \x01\x02", b"a\0b", b"[" * 50000, b'"a string"', b"null",
           b"123", b'{"cmd": "status", "id": {"deep": [1, 2, {"x": null}]}, "extra": 1}',
           b'{"cmd": null}', b"{" + b'"a": {' * 2000 + b"}" * 2001]
    c = Ctl(d.sock_path)
    before = counters(d.status())["ctl_errors"]
    codes = []
    n_err = 0
    for line in bad:
        r = c.ask(line)
        if r.get("ok") is True:
            # Extra members (and any id) may be allowed; they must not break the reply.
            assert line.startswith(b'{"cmd": "status"'), f"{line[:40]!r} accepted: {r}"
        else:
            codes.append(structured_error(r, repr(line[:40])))
            n_err += 1
        ok = c.ask(b'{"cmd": "status", "section": "upstream"}')
        assert ok.get("ok") is True, f"status after {line[:40]!r}: {ok}"
    c.close()
    st = accounting(d, "ctlbad")
    got = counters(st)["ctl_errors"] - before
    assert got == n_err, f"ctl_errors grew by {got}, {n_err} requests were refused"
    assert n_err >= len(bad) - 1, f"only {n_err} of {len(bad)} refused"
    d.stop()
    return f"{n_err} refused: codes {sorted(set(codes))}"


def case_ctl_huge():
    """control.max_request 1024: a 5 kB line and a 4 MiB line (sent in pieces) are refused
    with too_large and the connection stays usable; a line of exactly 1024 bytes is served;
    the daemon's memory does not keep the 4 MiB."""
    d, _ = quiet_daemon("ctlhuge", {"control": {"max_request": 1024}})
    peak0 = mem_kb(d.proc.pid)
    c = Ctl(d.sock_path)
    assert structured_error(c.ask(b'{"cmd": "status", "pad": "' + b"x" * 5000 + b'"}'),
                            "5 kB") == "too_large"
    assert c.ask(b'{"cmd": "status"}')["ok"] is True
    chunk = b"y" * 65536
    for _ in range(64):
        c.s.sendall(chunk)
    assert structured_error(c.ask(b""), "4 MiB") == "too_large"
    r = c.ask(b'{"cmd": "clients"}')
    assert r["ok"] is True, r
    exact = b'{"cmd": "status"}'
    exact = exact[:-1] + b" " * (1024 - len(exact)) + b"}"
    assert len(exact) == 1024
    r = c.ask(exact)
    assert r["ok"] is True, f"a line of exactly max_request: {r}"
    peak = mem_kb(d.proc.pid)
    c.close()
    assert peak - peak0 < 2048, f"the peak RSS grew by {peak - peak0} kB over the 4 MiB line"
    accounting(d, "ctlhuge")
    assert counters(d.status())["ctl_errors"] == 2
    d.stop()
    return f"peak RSS {peak0} kB before, {peak} kB after the 4 MiB line"


def case_ctl_pipelined_100():
    """100 requests in one write on one connection (status, sections, clients, spans,
    config, unknown commands, bad JSON): 100 replies, in order, each with its id."""
    d, _ = quiet_daemon("ctlpipe")
    cmds = ["status", "clients", "spans", "config", "fill", "nope"]
    lines, want = [], []
    for i in range(100):
        if i % 10 == 9:
            lines.append(b"{bad json")
            want.append((None, False))
        else:
            cmd = cmds[i % len(cmds)]
            req = {"cmd": cmd, "id": f"r{i}"}
            if cmd == "status" and i % 4 == 0:
                req["section"] = "counters"
            lines.append(json.dumps(req).encode())
            want.append((f"r{i}", cmd != "nope"))
    c = Ctl(d.sock_path)
    c.s.sendall(b"\n".join(lines) + b"\n")
    for i, (rid, ok) in enumerate(want):
        r = c.recv()
        assert r.get("id") == rid, f"reply {i}: id {r.get('id')!r}, expected {rid!r}: " \
                                   f"{str(r)[:200]}"
        assert r["ok"] is ok, f"reply {i}: {str(r)[:300]}"
        if not ok:
            structured_error(r, f"request {i}")
    c.s.settimeout(0.3)
    try:
        extra = c.s.recv(100)
    except socket.timeout:
        extra = b""
    assert c.buf == b"" and extra == b"", f"more replies than requests: {c.buf[:100]!r}"
    c.close()
    accounting(d, "ctlpipe")
    d.stop()


def case_ctl_100_connections():
    """100 control connections open at once, each asking for status: 100 replies, none
    refused, and the daemon's fds return to their count before."""
    d, _ = quiet_daemon("ctlmany")
    fd0 = settled_fds(d.proc.pid)
    conns = [Ctl(d.sock_path) for _ in range(100)]
    for i, c in enumerate(conns):
        c.send(json.dumps({"cmd": "status", "id": i}).encode())
    for i, c in enumerate(conns):
        r = c.recv()
        assert r["ok"] is True and r.get("id") == i, f"connection {i}: {str(r)[:200]}"
    for c in conns:
        c.close()
    try:
        wait_until(lambda: fds(d.proc.pid) == fd0, 5, "the fds")
    except AssertionError:
        links = sorted(os.readlink(f"/proc/{d.proc.pid}/fd/{x}")
                       for x in os.listdir(f"/proc/{d.proc.pid}/fd"))
        raise AssertionError(f"100 control connections closed: the daemon holds "
                             f"{fds(d.proc.pid)} fds, {fd0} before: {links[:20]}") from None
    st = accounting(d, "ctlmany")
    cn = counters(st)
    assert cn["ctl_clients_refused"] == 0 and cn["ctl_errors"] == 0, cn
    d.stop()


# ---------------------------------------------------------------- reload and solo takes
def case_sighup_broken_config():
    """SIGHUP with a syntax error, a value out of bounds, an unknown key and a missing
    file: reload_failures counts each, the old config runs on, the log names the file and
    the problem; frames flow before, between and after; a good reload still works."""
    up = fake([("A", ["m1", "m2"])])
    d, conn, (c,) = start(up, "hup", {"upstream": {"stall_ms": 300}})
    path = tmp("hup.json")
    good = open(path).read()
    nxt = 1
    broken = [("syntax", '{"upstream": {"stall_ms": 400,}}\n', ["line 1"]),
              ("bounds", '{"upstream": {"stall_ms": 5}}\n', ["$.upstream.stall_ms"]),
              ("unknown key", '{"upstream": {"no_such_key": 1}}\n', ["$.upstream.no_such_key"]),
              ("missing file", None, [])]
    for i, (label, text, words) in enumerate(broken):
        conn.frames(frames_of("A", 2, range(nxt, nxt + 10)))
        nxt += 10
        if text is None:
            os.unlink(path)
        else:
            with open(path, "w") as f:
                f.write(text)
        d.proc.send_signal(signal.SIGHUP)
        st = wait_until(lambda: (lambda s: s if counters(s)["reload_failures"] == i + 1
                                 else None)(d.status()), 10, f"{label}: the refused reload")
        assert st["config"]["upstream"]["stall_ms"] == 300, f"{label}: the old config is gone"
        log = log_of(d)
        tail = log[log.rfind("old config kept") - 600:]
        assert "old config kept" in log and path in tail, f"{label}: log {tail}"
        for wd in words:
            assert wd in tail, f"{label}: {wd!r} not in the log: {tail}"
    conn.frames(frames_of("A", 2, range(nxt, nxt + 10)))
    nxt += 10
    with open(path, "w") as f:
        f.write(good.replace('"stall_ms": 300', '"stall_ms": 350'))
    d.proc.send_signal(signal.SIGHUP)
    st = wait_until(lambda: (lambda s: s if counters(s)["reloads"] == 1 else None)(d.status()),
                    10, "the good reload")
    assert st["config"]["upstream"]["stall_ms"] == 350, st["config"]["upstream"]
    conn.frames(frames_of("A", 2, range(nxt, nxt + 10)))
    nxt += 10
    frames_in_is(d, nxt - 1)
    got_all(c, list(range(1, nxt)), "client")
    st = accounting(d, "hup")
    cn = counters(st)
    assert cn["reload_failures"] == 4 and cn["upstream_reconnects"] == 0, cn
    d.stop()


def solo_case(name: str, solo_path: str, words: tuple) -> str:
    """replay walk_free_01 -> takefilld --solo walk_free_01=solo_path -> record: the daemon
    runs, the recorder gets the whole take, and fill.bodies shows state "off" with a reason
    naming the problem."""
    take = data("walk_free_01.trc")
    src = tk.read_trc(take)
    rp = _P.spawn([TAKEFILL, "replay", take, "--speed", "5", "--wait-clients", "2",
                   "--listen", "127.0.0.1:0"], name + "-replay", proc.clean_env())
    rport = int(proc.read_lines(rp, 1)[0].split()[2].rsplit(":", 1)[1])
    d = Daemon(["--upstream", f"tcp://127.0.0.1:{rport}", "--solo",
                f"walk_free_01={solo_path}"], name)
    wait_until(lambda: have_defs(d), 10, "BODYDEFS")
    out = tmp(name + ".trc")
    rec = record(d.port, out, name + "-rec", ["--frames", str(len(src.rows))])
    wait_until(lambda: streaming_clients(d, 1), 10, "the recorder")
    s = socket.create_connection(("127.0.0.1", rport), timeout=5)
    s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me("starter"), 0))
    assert w.Reader(s).read_msg()[0] == w.HERE_I_AM
    s.close()
    rc = wait_exit(rec, 30, "record")
    assert rc == 0 and recorded_count(rec) == len(src.rows), stderr_of(rec)[-1000:]
    st = accounting(d, name)
    bodies = st["fill"]["bodies"]
    assert len(bodies) == 1, f"fill.bodies {bodies}"
    b = bodies[0]
    reason = str(b.get("reason") or "")
    assert b.get("state") == "off", \
        f"fill.bodies[0] state {b.get('state')!r} (reason {reason!r}) for solo take " \
        f"{os.path.basename(solo_path)}: expected \"off\""
    assert any(x in reason.lower() for x in words), \
        f"fill.bodies[0].reason {reason!r} names none of {words}"
    assert counters(st)["frames_live"] == len(src.rows)
    d.stop()
    return reason


def case_solo_truncated():
    """A solo take cut in the middle of a data row, and one cut inside its header: the daemon
    runs, fill is off for the body, and the reason names the problem (the line, or that the
    file ends early)."""
    text = open(data("walk_free_02.trc"), encoding="latin-1").read()
    lines = text.split("\n")
    mid_row = "\n".join(lines[:40]) + "\n" + lines[40][:len(lines[40]) // 2]
    p1 = tmp("walk_free_02_cut_row.trc")
    with open(p1, "w", encoding="latin-1") as f:
        f.write(mid_row)
    p2 = tmp("walk_free_02_cut_header.trc")
    with open(p2, "w", encoding="latin-1") as f:
        f.write("\n".join(lines[:3])[:len("\n".join(lines[:3])) - 5])
    out, bad = [], []
    for label, p, words in (("mid-row", p1, ("line 41", "truncat", "row 36", "short", "ends",
                                              "columns", "fields", "incomplete")),
                            ("header", p2, ("line", "truncat", "header", "ends", "short"))):
        try:
            out.append(f"{label}: {solo_case('solo-' + label, p, words)!r}")
        except AssertionError as e:
            msg = f"cut {label}: {e}"
            if label == "mid-row":
                last = mid_row.split("\n")[-1].split("\t")
                full = len(lines[39].split("\t"))
                msg += (f" [daemon bug: the TRC reader takes a last row cut after field "
                        f"{len(last)} of {full}, with no final newline, as a whole row: its "
                        f"trailing markers become missing samples, the cut number "
                        f"{last[-1]!r} a value, and the truncated file is used as the solo "
                        f"take]")
            bad.append(msg)
        cleanup()
    assert not bad, "; ".join(bad + out)
    return "; ".join(out)


def case_solo_wrong_markers():
    """A solo take whose markers carry other names: the daemon runs, fill is off for the
    body with a reason naming the markers."""
    text = open(data("walk_free_02.trc"), encoding="latin-1").read()
    lines = text.split("\n")
    labels = lines[3].split("\t")
    lines[3] = "\t".join(("Other" + x if x.strip() and i >= 2 else x)
                         for i, x in enumerate(labels))
    p = tmp("walk_free_02_renamed.trc")
    with open(p, "w", encoding="latin-1") as f:
        f.write("\n".join(lines))
    return solo_case("solo-renamed", p, ("marker",))


CASES = [
    ("up_killed_mid_packet", case_up_killed_mid_packet),
    ("up_stall", case_up_stall),
    ("up_flood", case_up_flood),
    ("up_iframes", case_up_iframes),
    ("up_defs_change", case_up_defs_change),
    ("up_nan_inf_xempty", case_up_nan_inf_xempty),
    ("up_billion_count", case_up_billion_count),
    ("up_unterminated", case_up_unterminated),
    ("up_oversized", case_up_oversized),
    ("down_stops_reading", case_down_stops_reading),
    ("down_disconnect_mid_write", case_down_disconnect_mid_write),
    ("down_garbage", case_down_garbage),
    ("down_churn_200", case_down_churn_200),
    ("ctl_malformed", case_ctl_malformed),
    ("ctl_huge", case_ctl_huge),
    ("ctl_pipelined_100", case_ctl_pipelined_100),
    ("ctl_100_connections", case_ctl_100_connections),
    ("sighup_broken_config", case_sighup_broken_config),
    ("solo_truncated", case_solo_truncated),
    ("solo_wrong_markers", case_solo_wrong_markers),
]


if __name__ == "__main__":
    proc.main(CASES, TMP, cleanup, {"TAKEFILL": TAKEFILL, "TAKEFILLD": TAKEFILLD})
