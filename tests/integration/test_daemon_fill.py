#!/usr/bin/env python3
"""Integration test of takefilld's corrected channel (issue 5): real `takefill replay` (a
real take with hidden spans), `takefilld` with a solo take, and `takefill record` on the live
and the corrected channel, plus raw clients decoded with sdk2wire (an independent codec), on
127.0.0.1 with free ports and temp control sockets. The corrected take is checked against
`takefill fill --live` run offline on the recorded live take (the same code path). One line
per case ("ok CASE" or "FAIL CASE: why"; a case lists every check that failed, separated by
"; "); exit 1 when any case fails. Every process started is killed at the end of its case,
whatever happened.

Cases
  fill_end_to_end   walk_free_01 (60 Hz) with 2 short and 3 long hidden spans (two of them
                    overlapping in time), solo take walk_free_02: every frame once and in
                    order on both channels; every hidden span filled; values equal the offline
                    --live fill (<= 0.001 mm); spans history (state, method, delay_ms); tag 102
                    flags on the corrected channel (0x02 solo / 0x04 same take, 0x01 cleared).
  fill_patch        the same with fill.latency_budget_s 0.2 and a 50-frame span: its frames
                    leave before the fill, which arrives as PATCH; the recorded take is still
                    complete and equal to the offline fill.
  fill_bad_solo     a missing solo file and a solo take whose markers do not match: the daemon
                    runs on, frames flow on both channels, status fill.bodies[] says "off" with
                    the reason, long spans are released "no_solo", short ones still filled.
  fill_live_on_time a long paper match (tennis take, 400-frame span, a long solo take) while
                    a raw client on the live channel reads tag 101: the daemon's own
                    receive-to-send time stays far below the job's compute_ms.

Environment: TAKEFILL, TAKEFILLD (the binaries), TF_TESTDATA (tests/data)."""

from __future__ import annotations

import json
import os
import re
import select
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
TMP = tempfile.mkdtemp(prefix="tf-daemon-fill-")

TAKE_A = "walk_free_01.trc"   # 60 Hz, 73 frames, 41 markers, no gaps; body walk_free_01
TAKE_B = "walk_free_02.trc"   # the next trial of the same subject (the solo take)
BODY_A = "walk_free_01"
# The daemon's defaults, passed to the offline fill too.
K, CONTEXT_MAX_S, SHORT_MAX = 2.0, 2.0, 12
TOL_MM = 0.001


def data(name: str) -> str:
    return os.path.join(DATA, name)


def tmp(name: str) -> str:
    return os.path.join(TMP, name)


# ---------------------------------------------------------------- processes
_P = proc.Procs(TMP)
SOCKS = _P.socks
kill_all = _P.kill_all
stderr_of = proc.stderr_of


def spawn(exe: str, args: list[str], name: str) -> subprocess.Popen:
    return _P.spawn([exe] + args, name, proc.clean_env())


wait_exit = proc.wait_exit
wait_until = proc.wait_until


def run_tool(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([TAKEFILL] + args, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


class Checks:
    """Collects the failed checks of a case, so one run tells everything that is wrong."""

    def __init__(self):
        self.fails: list[str] = []

    def __call__(self, cond, why: str) -> bool:
        if not cond:
            self.fails.append(why)
        return bool(cond)

    def done(self) -> None:
        if self.fails:
            more = f" (+{len(self.fails) - 12} more)" if len(self.fails) > 12 else ""
            raise AssertionError("; ".join(self.fails[:12]) + more)


# ---------------------------------------------------------------- daemon and clients
class Daemon(proc.Daemon):
    def __init__(self, args: list[str], name: str):
        super().__init__(_P, TAKEFILLD, args, name)


def counter(st: dict, name: str):
    c = st.get("counters", {}).get(name)
    return c.get("value") if isinstance(c, dict) else c


def start_replay(args: list[str], name: str):
    p = spawn(TAKEFILL, ["replay"] + args + ["--listen", "127.0.0.1:0"], name)
    parts = proc.read_lines(p, 1, 10)[0].split()
    assert parts[:2] == ["listening", "tcp"], f"replay said {parts}"
    return p, int(parts[2].rsplit(":", 1)[1])


def say_hello_tcp(port: int) -> None:
    """A HELLO_WORLD to the replay: counts towards its --wait-clients, then hangs up."""
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me("test starter"), 0))
    t, _, _ = w.Reader(s).read_msg()
    assert t == w.HERE_I_AM, f"replay answered HELLO_WORLD with {t}"
    s.close()


class RawClient(threading.Thread):
    """A client of the daemon subscribed to one channel that keeps every message; it reads
    until the daemon closes the connection (or stop)."""

    def __init__(self, port: int, channel: int, name: str):
        super().__init__(daemon=True)
        self.channel = channel
        self.s = socket.create_connection(("127.0.0.1", port), timeout=10)
        SOCKS.append(self.s)
        self.s.sendall(w.pack_msg(w.HELLO_WORLD, w.pack_me(name), 0))
        rd = w.Reader(self.s)
        t, _, _ = rd.read_msg()
        assert t == w.HERE_I_AM, f"{name}: first reply {t}"
        t, _, p = rd.read_msg()
        assert t == w.BODYDEFS, f"{name}: second reply {t}"
        self.bodies = w.unpack_bodydefs(p)
        self.s.sendall(w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(channel), 1))
        self.buf = bytearray(rd.buf if hasattr(rd, "buf") else b"")
        self.stop = False
        self.eof = False
        self.msgs: list | None = None

    def run(self) -> None:
        self.s.setblocking(False)
        while not self.stop:
            r, _, _ = select.select([self.s], [], [], 0.05)
            if not r:
                continue
            try:
                chunk = self.s.recv(1 << 20)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                chunk = b""
            if not chunk:
                self.eof = True
                return
            self.buf += chunk

    def finish(self, timeout: float = 5.0) -> list:
        """Waits for the daemon's close (then stops reading); the messages, parsed."""
        self.join(timeout)
        self.stop = True
        self.join(1)
        out, off, b = [], 0, bytes(self.buf)
        while off + w.TKFL_HDR <= len(b):
            ptype, length, seq = w.unpack_header(b[off:off + w.TKFL_HDR])
            if off + w.TKFL_HDR + length > len(b):
                break
            out.append((ptype, seq, b[off + w.TKFL_HDR:off + w.TKFL_HDR + length]))
            off += w.TKFL_HDR + length
        self.msgs = out
        return out

    def frames(self) -> list[dict]:
        return [w.unpack_frame(p) for t, _, p in self.msgs if t == w.FRAME_OF_DATA]

    def patches(self) -> list[dict]:
        return [w.unpack_patch(p) for t, _, p in self.msgs if t == w.PATCH]


def recorded(p: subprocess.Popen) -> tuple[int, int, int, str]:
    """(frames, patches, patches not applied in full, the line) from a recorder's stderr."""
    for line in stderr_of(p).splitlines():
        m = re.match(r"recorded (\d+) frames to ", line)
        if m:
            pm = re.search(r"\((\d+) patches, (\d+) not applied in full\)", line)
            return (int(m.group(1)), int(pm.group(1)) if pm else 0,
                    int(pm.group(2)) if pm else 0, line)
    raise AssertionError(f"{p.name}: no 'recorded N frames' line: {stderr_of(p, 1500)}")


# ---------------------------------------------------------------- one pipeline run
class Run:
    pass


def hide_args(hides: list[tuple[str, int, int]]) -> list[str]:
    out = []
    for name, start, length in hides:
        out += ["--hide", f"{name}@{start}+{length}"]
    return out


def settled(d: Daemon, n: int) -> str | None:
    """None once the daemon has released every frame on both channels and every span is
    final (and, where the fields exist, delivered and no job is left); else what it waits
    for."""
    st = d.status()
    if counter(st, "frames_live") != n:
        return f"frames_live {counter(st, 'frames_live')} of {n}"
    fc = counter(st, "frames_corrected")
    if fc is not None and fc != n:
        return f"frames_corrected {fc} of {n}"
    fill = st.get("fill")
    if isinstance(fill, dict):
        jobs = fill.get("jobs") or {}
        if jobs.get("running") or jobs.get("queued"):
            return f"fill jobs {jobs}"
        if fill.get("held_frames"):
            return f"held_frames {fill.get('held_frames')}"
    sp = d.ctl({"cmd": "spans"}).get("spans", {})
    if sp.get("open_spans"):
        return f"{len(sp['open_spans'])} open spans"
    for h in sp.get("history", []):
        if h.get("state") not in ("filled", "released_unfilled"):
            return f"span {h.get('marker')} {h.get('iframe1')}..{h.get('iframe2')} {h.get('state')}"
        if h.get("state") == "filled" and "delay_ms" in h and h["delay_ms"] is None:
            return f"span {h.get('marker')} {h.get('iframe1')}: no delay_ms yet"
    return None


def pipeline(name: str, take: str, hides: list, solo: list[str], fill_cfg: dict | None = None,
             speed: float | None = None, raw_channels=(0, 1), stream_timeout: float = 20):
    """replay take (hides) -> takefilld (--solo solo, config fill_cfg) -> recorders on both
    channels and raw clients; waits for the stream to end and the daemon to settle, reads
    status, stops the daemon (which ends the recorders). Returns a Run."""
    R = Run()
    R.name = name
    cfg = {"upstream": {"reconnect_min_ms": 200, "reconnect_max_ms": 1000},
           "log": {"level": "debug"}}
    if fill_cfg:
        cfg["fill"] = fill_cfg
    cfg_path = tmp(name + ".json")
    with open(cfg_path, "w") as f:
        json.dump(cfg, f)
    rargs = [take, "--wait-clients", "2", *hide_args(hides)]
    if speed:
        rargs += ["--speed", str(speed)]
    rp, rport = start_replay(rargs, name + "-replay")
    sargs = []
    for s in solo:
        sargs += ["--solo", s]
    d = Daemon(["--config", cfg_path, "--upstream", f"tcp://127.0.0.1:{rport}", *sargs], name)
    R.daemon = d
    wait_until(lambda: d.status()["upstream"]["state"] in ("streaming", "stalled"), 10,
               "the daemon to get BODYDEFS")
    R.live_path, R.corr_path = tmp(name + "-live.trc"), tmp(name + "-corrected.trc")
    R.rec_live = spawn(TAKEFILL, ["record", "--connect", f"127.0.0.1:{d.port}", "--channel",
                                  "live", "--out", R.live_path], name + "-rec-live")
    R.rec_corr = spawn(TAKEFILL, ["record", "--connect", f"127.0.0.1:{d.port}", "--channel",
                                  "corrected", "--out", R.corr_path], name + "-rec-corrected")
    R.raw = {ch: RawClient(d.port, ch, f"raw {name} ch{ch}") for ch in raw_channels}
    for c in R.raw.values():
        c.start()

    def streaming():
        cl = d.status()["clients"]["clients"]
        return sum(c["state"] == "streaming" for c in cl) >= 2 + len(R.raw)
    wait_until(streaming, 10, "every client subscribed")
    say_hello_tcp(rport)
    rc = wait_exit(rp, stream_timeout, "replay")
    assert rc == 0, f"replay exit {rc}: {stderr_of(rp, 1000)}"
    R.n_sent = int(re.search(r"sent (\d+) frames", stderr_of(rp)).group(1))
    deadline = time.monotonic() + 15
    R.unsettled = "?"
    while time.monotonic() < deadline:
        R.unsettled = settled(d, R.n_sent)
        if R.unsettled is None:
            break
        time.sleep(0.1)
    time.sleep(0.2)  # the last writes reach the clients' sockets
    R.alive = d.proc.poll() is None
    R.status = d.status()
    R.spans = d.ctl({"cmd": "spans"})
    R.fillsec = d.ctl({"cmd": "fill"})
    d.stop()
    for r in (R.rec_live, R.rec_corr):
        try:
            r.wait(timeout=10)
        except subprocess.TimeoutExpired:
            r.send_signal(signal.SIGTERM)
            r.wait(timeout=5)
    for c in R.raw.values():
        c.finish()
    R.live = tk.read_trc(R.live_path)
    R.corr = tk.read_trc(R.corr_path)
    R.history = R.spans.get("spans", {}).get("history", [])
    return R


def offline_fill(live_path: str, out: str, solo: str, method: str = "auto",
                 k: float = K, context_max: float = CONTEXT_MAX_S, short_max: int = SHORT_MAX):
    """`takefill fill --live` on the recorded live take: (take or None, error text)."""
    p = run_tool(["fill", live_path, "--live", "--solo", solo, "--method", method, "--k",
                  str(k), "--context-max", str(context_max), "--short-max", str(short_max),
                  "--out", out, "--report", out + ".json"])
    if p.returncode != 0:
        first = (p.stderr.strip().splitlines() or [""])[0]
        return None, f"offline `takefill fill --live` exit {p.returncode}: {first[:300]}"
    return tk.read_trc(out), ""


# ---------------------------------------------------------------- shared checks
def check_streams(c: Checks, R, src: tk.Trc, hides: list) -> None:
    """Both recordings have every frame once and in order; the live one is the source with
    the hides applied, bit for bit."""
    c(R.alive, "the daemon died during the run")
    c(R.unsettled is None, f"the daemon did not settle within 15 s: {R.unsettled}")
    n = len(src.rows)
    c(R.n_sent == n, f"replay sent {R.n_sent} frames, the take has {n}")
    for label, p, take in (("live", R.rec_live, R.live), ("corrected", R.rec_corr, R.corr)):
        got, _, _, line = recorded(p)
        c(got == n, f"{label} recorder: {line}")
        c("iFrame gaps" not in line, f"{label} recorder: {line}")
        c(p.returncode == 0, f"{label} recorder exit {p.returncode}")
        c(take.frames == R.live.frames, f"{label} frame numbers differ from the live take")
        c(take.names == src.names, f"{label} labels differ from the source")
        c(len(take.rows) == n, f"{label} take: {len(take.rows)} rows of {n}")
    fn = R.live.frames
    c(fn == list(range(fn[0], fn[0] + len(fn))) if fn else False,
      "live iFrames are not consecutive")
    want = [list(r) for r in src.rows]
    for name, start, length in hides:
        m = src.marker(name)
        for t in range(start, start + length):
            want[t][m] = None
    bad = [t for t in range(min(n, len(R.live.rows))) if R.live.rows[t] != want[t]]
    c(not bad, f"live take differs from the source with the hides at rows {bad[:5]}")
    st = R.status
    drops = {k: v["value"] for k, v in st["counters"].items()
             if k.startswith("drop_") and v["value"]}
    c(not drops, f"frames dropped: {drops}")
    # The raw clients: every frame once and in order on each channel.
    for ch, rc in R.raw.items():
        fr = rc.frames()
        c([f["iframe"] for f in fr] == R.live.frames,
          f"raw client on channel {ch}: {len(fr)} frames, iFrames "
          f"{[f['iframe'] for f in fr][:3]}..., expected {len(R.live.frames)}")


def check_filled(c: Checks, R, off: tk.Trc | None, fill_expected) -> dict:
    """The corrected take keeps every live value; each interior missing run of the live take
    is filled when fill_expected(marker, t1, t2) says so (else stays missing) and equals the
    offline fill; a missing run at either end stays missing. Returns {(m, t1, t2): filled}."""
    live, corr = R.live, R.corr
    n = min(len(live.rows), len(corr.rows))
    changed = [(t, m) for t in range(n) for m in range(len(live.names))
               if live.rows[t][m] is not None and corr.rows[t][m] != live.rows[t][m]]
    c(not changed, f"the corrected take changed live values at (row, marker) {changed[:4]}")
    out = {}
    worst = 0.0
    for m, name in enumerate(live.names):
        for a, b in tk.missing_runs(live.rows[:n], m):
            interior = a > 0 and b < n - 1
            want = interior and fill_expected(name, a, b)
            holes = [t for t in range(a, b + 1) if corr.rows[t][m] is None]
            if want:
                c(not holes, f"{name} rows {a}..{b} ({b - a + 1} frames): corrected take "
                             f"missing at {len(holes)} rows (first {holes[:3]})")
            else:
                c(len(holes) == b - a + 1, f"{name} rows {a}..{b}: expected unfilled, "
                                          f"corrected take has {b - a + 1 - len(holes)} values")
                if off is not None and interior:
                    c(all(off.rows[t][m] is None for t in range(a, b + 1)),
                      f"{name} rows {a}..{b}: the offline --live fill filled it, the daemon "
                      f"did not")
            out[(name, a, b)] = not holes
            if not want or off is None:
                continue
            for t in range(a, b + 1):
                g, e = corr.rows[t][m], off.rows[t][m]
                if g is None:
                    continue
                if e is None:
                    c(False, f"{name} row {t}: offline fill left it missing")
                    break
                d = max(abs(x - y) for x, y in zip(g, e))
                worst = max(worst, d)
                if d > TOL_MM:
                    c(False, f"{name} rows {a}..{b}: row {t} differs from the offline --live "
                             f"fill by {d:.4g} mm")
                    break
    R.worst_mm = worst
    return out


def history_entry(c: Checks, R, name: str, a: int, b: int) -> dict | None:
    i1, i2 = R.live.frames[a], R.live.frames[b]
    hs = [h for h in R.history if h.get("marker") == name and h.get("iframe1") == i1
          and h.get("iframe2") == i2]
    if not c(len(hs) == 1, f"spans history: {len(hs)} entries for {name} {i1}..{i2} "
                           f"(rows {a}..{b}); history has {len(R.history)} entries"):
        return None
    return hs[0]


def check_history_filled(c: Checks, R, name: str, a: int, b: int, solo_ok: bool) -> dict | None:
    h = history_entry(c, R, name, a, b)
    if h is None:
        return None
    what = f"span {name} rows {a}..{b}"
    c(h.get("state") == "filled", f"{what}: state {h.get('state')} reason {h.get('reason')}")
    c(h.get("length") == b - a + 1, f"{what}: length {h.get('length')}")
    method = h.get("method")
    c(isinstance(method, str) and method, f"{what}: method {method!r}")
    if b - a + 1 <= SHORT_MAX:
        c(method == "spline", f"{what}: short span filled by {method!r}, not spline")
    elif solo_ok and method is not None:
        c(method in ("solo", "paper", "rigid", "pca", "linear", "spline"),
          f"{what}: method {method!r}")
    dm = h.get("delay_ms")
    c(isinstance(dm, (int, float)) and dm >= 0, f"{what}: delay_ms {dm!r}")
    cm = h.get("compute_ms")
    c(cm is None or (isinstance(cm, (int, float)) and cm >= 0), f"{what}: compute_ms {cm!r}")
    return h


def check_flags(c: Checks, R, spans: list) -> None:
    """Tag 102 on the corrected raw client: a filled marker has 0x01 cleared and 0x02 (solo
    take) or 0x04 (same take); a patched span's points carry the same flags. On the live
    channel the hidden markers have 0x01."""
    corr = {f["iframe"]: f for f in R.raw[1].frames()} if 1 in R.raw else {}
    live = {f["iframe"]: f for f in R.raw[0].frames()} if 0 in R.raw else {}
    patched: dict[tuple[int, int], int] = {}
    for p in R.raw[1].patches() if 1 in R.raw else []:
        for k, (xyz, fl) in enumerate(p["points"]):
            patched[(p["first_iframe"] + k, p["marker"])] = fl if xyz is not None else 0x01
    for name, a, b, method in spans:
        m = R.live.names.index(name)
        want = w.MF_SOLO if method in ("solo", "paper") else w.MF_INTERP
        bad = []
        for t in range(a, b + 1):
            i = R.live.frames[t]
            fl = patched.get((i, m))
            if fl is None and i in corr:
                f = corr[i]
                fl = f["flags"][0][m] if f.get("flags") else None
            if fl is None or fl & w.MF_MISSING or not fl & want:
                bad.append((i, fl))
            lf = live.get(i)
            if lf is not None and lf.get("flags"):
                c(lf["flags"][0][m] & w.MF_MISSING, f"live frame {i}: {name} flags "
                                                   f"{lf['flags'][0][m]:#x} without 0x01")
        c(not bad, f"tag 102 of {name} rows {a}..{b} ({method}): expected {want:#x} without "
                   f"0x01, got (iFrame, flags) {bad[:3]}")


# ---------------------------------------------------------------- cases
# (marker, first row, frames) in the 73-frame take: three short (<= short_max), five long
# (0.2-0.6 s); R.Wrist.Lat, Top.Head and L.Elbow are hidden at overlapping times. Most
# windows reach the end of the take, so their jobs run when the stream ends (the window
# clamped); L.Shank.Front's context arrives mid-stream. The windows of L.Heel and
# R.Shank.Front start after row 0 (a fill that read the wrong rows of the window shows).
HIDES_A = [("R.Heel", 5, 4), ("L.Toe.Tip", 20, 12), ("L.Heel", 55, 5),
           ("R.Wrist.Lat", 12, 30), ("Top.Head", 25, 33), ("L.Elbow", 35, 34),
           ("L.Shank.Front", 20, 13), ("R.Shank.Front", 40, 14)]


def long_spans(hides):
    return [h for h in hides if h[2] > SHORT_MAX]


def case_end_to_end():
    c = Checks()
    src = tk.read_trc(data(TAKE_A))
    R = pipeline("e2e", data(TAKE_A), HIDES_A, [f"{BODY_A}={data(TAKE_B)}"])
    check_streams(c, R, src, HIDES_A)
    off, err = offline_fill(R.live_path, tmp("e2e-offline.trc"), data(TAKE_B))
    c(off is not None, err)
    check_filled(c, R, off, lambda name, a, b: True)
    report = {}
    if off is not None:
        with open(tmp("e2e-offline.trc.json")) as f:
            report = {(g["marker"].split(":")[-1], g["t1"]): g for g in json.load(f)["gaps"]}
    spans = []
    for name, start, length in HIDES_A:
        h = check_history_filled(c, R, name, start, start + length - 1, True)
        if h:
            spans.append((name, start, start + length - 1, h.get("method")))
            c(h.get("patched") in (False, None),
              f"span {name}: patched {h.get('patched')} under the default 3 s budget")
            c(isinstance(h.get("why"), str) and h["why"], f"span {name}: why {h.get('why')!r}")
            g = report.get((name, start))
            if off is not None and c(g is not None, f"offline report has no gap {name} {start}"):
                c(g.get("method") == h.get("method"),
                  f"span {name}: daemon method {h.get('method')!r}, offline {g.get('method')!r}")
    fr = R.fillsec
    c(fr.get("ok") is True and isinstance(fr.get("fill"), dict), f"cmd fill: {str(fr)[:200]}")
    _, npatch, _, line = recorded(R.rec_corr)
    c(npatch == 0, f"corrected recorder got patches under the default budget: {line}")
    check_flags(c, R, spans)
    fill = R.status.get("fill")
    if c(isinstance(fill, dict), "status has no fill section"):
        bodies = fill.get("bodies") or []
        c(len(bodies) == 1 and bodies[0].get("state") == "solo",
          f"fill.bodies {bodies}")
        fb = fill.get("filled_by") or {}
        want = {}
        for sp in spans:
            want[sp[3]] = want.get(sp[3], 0) + 1
        c(fb == want, f"fill.filled_by {fb}, spans history says {want}")
        c(fill.get("method") == "auto" and fill.get("short_max") == SHORT_MAX
          and fill.get("latency_budget_s") == 3, f"fill settings {str(fill)[:200]}")
    c(counter(R.status, "frames_corrected") == len(src.rows),
      f"counter frames_corrected {counter(R.status, 'frames_corrected')}")
    c.done()
    return f"max |corrected - offline| {R.worst_mm:.2g} mm"


HIDES_B = [("R.Heel", 5, 4), ("R.Wrist.Lat", 10, 50)]


def case_patch():
    c = Checks()
    src = tk.read_trc(data(TAKE_A))
    R = pipeline("patch", data(TAKE_A), HIDES_B, [f"{BODY_A}={data(TAKE_B)}"],
                 {"latency_budget_s": 0.2})
    check_streams(c, R, src, HIDES_B)
    off, err = offline_fill(R.live_path, tmp("patch-offline.trc"), data(TAKE_B))
    c(off is not None, err)
    check_filled(c, R, off, lambda name, a, b: True)
    _, npatch, nbad, line = recorded(R.rec_corr)
    c(npatch >= 1 and nbad == 0, f"corrected recorder: {line}")
    spans = []
    for name, start, length in HIDES_B:
        h = check_history_filled(c, R, name, start, start + length - 1, True)
        if h:
            spans.append((name, start, start + length - 1, h.get("method")))
            if length > 20:
                c(h.get("patched") is True, f"span {name} ({length} frames, budget 0.2 s): "
                                            f"patched {h.get('patched')!r}")
    # The PATCH messages on the raw corrected client lie inside the long span.
    pts = R.raw[1].patches()
    c(len(pts) >= 1, "raw corrected client got no PATCH")
    m = R.live.names.index("R.Wrist.Lat")
    lo, hi = R.live.frames[10], R.live.frames[59]
    for p in pts:
        last = p["first_iframe"] + len(p["points"]) - 1
        c(p["marker"] == m and lo <= p["first_iframe"] and last <= hi,
          f"PATCH marker {p['marker']} iFrames {p['first_iframe']}..{last} outside the span "
          f"(marker {m}, {lo}..{hi})")
    check_flags(c, R, spans)
    fill = R.status.get("fill") or {}
    sent = fill.get("patches_sent", counter(R.status, "patches_sent"))
    c(isinstance(sent, (int, float)) and sent >= 1, f"status patches_sent {sent!r}")
    rel = fill.get("released") or {}
    c(rel.get("budget", 0) >= 1, f"fill.released {rel}: no frame left by the budget")
    c.done()
    return f"{npatch} patches; max |corrected - offline| {R.worst_mm:.2g} mm"


def renamed_take(path: str, src: str) -> None:
    t = tk.read_trc(src)
    tk.write_trc(path, ["X_" + n for n in t.names], t.rows, t.rate, t.frames[0])


HIDES_C = [("R.Heel", 5, 4), ("R.Wrist.Lat", 12, 30)]


def case_bad_solo():
    c = Checks()
    src = tk.read_trc(data(TAKE_A))
    wrong = tmp("renamed_walk_free_02.trc")
    renamed_take(wrong, data(TAKE_B))
    missing = tmp("no_such_dir/walk_free_02.trc")
    for label, solo, words in (("missing", missing, ("no_such_dir", "no such", "not found",
                                                     "cannot", "exist", "open")),
                               ("markers", wrong, ("marker",))):
        R = pipeline(f"bad-{label}", data(TAKE_A), HIDES_C, [f"{BODY_A}={solo}"])
        check_streams(c, R, src, HIDES_C)
        check_filled(c, R, None, lambda name, a, b: b - a + 1 <= SHORT_MAX)
        h = check_history_filled(c, R, "R.Heel", 5, 8, False)
        h = history_entry(c, R, "R.Wrist.Lat", 12, 41)
        if h:
            c(h.get("state") == "released_unfilled" and h.get("reason") == "no_solo",
              f"{label}: long span state {h.get('state')} reason {h.get('reason')}")
        fill = R.status.get("fill")
        if c(isinstance(fill, dict), f"{label}: status has no fill section"):
            bodies = fill.get("bodies") or []
            b = bodies[0] if len(bodies) == 1 else {}
            c(b.get("state") == "off", f"{label}: fill.bodies {bodies}")
            reason = str(b.get("reason") or "")
            c(any(x in reason.lower() for x in words),
              f"{label}: fill.bodies[0].reason {reason!r} does not name the problem")
        log = stderr_of(R.daemon.proc)
        c(os.path.basename(solo) in log, f"{label}: the daemon's log does not name {solo}")
    c.done()


def tennis_takes():
    """tn2.trc: the tennis serve take twice over (2184 frames at 50 Hz); tn6.trc: six times,
    the long solo take that makes the paper match slow."""
    conv = tmp("tennis.trc")
    p = run_tool(["convert", data("kinematics_tennis_serve_nan.c3d"), conv])
    assert p.returncode == 0, f"convert: {p.stderr[:300]}"
    t = tk.read_trc(conv)
    assert t.units == "m", f"tennis take in {t.units}"
    # In millimetres, so the replay sends the very values the test reads back.
    # Only the markers without gaps of their own: the case is about one long match, and the
    # take's own gaps (which the solo take, the same take repeated, cannot fill) would only
    # add slow failing searches.
    keep = [m for m in range(len(t.names)) if all(r[m] is not None for r in t.rows)]
    assert "LELB" in [t.names[m] for m in keep] and len(keep) >= 20, f"{len(keep)} markers"
    rows = [[tuple(tk.f32(x * 1000.0) for x in r[m]) for m in keep] for r in t.rows]
    names = [t.names[m] for m in keep]
    for reps, name in ((2, "tn2.trc"), (6, "tn6.trc")):
        tk.write_trc(tmp(name), names, rows * reps, t.rate, 1, "mm")
    return tmp("tn2.trc"), tmp("tn6.trc")


def case_live_on_time():
    c = Checks()
    take, solo = tennis_takes()
    hides = [("LELB", 200, 400)]
    R = pipeline("ontime", take, hides, [f"tn2={solo}"],
                 {"method": "paper", "jobs_max": 1}, speed=10, stream_timeout=30)
    src = tk.read_trc(take)
    check_streams(c, R, src, hides)
    h = check_history_filled(c, R, "LELB", 200, 599, True)
    cm = h.get("compute_ms") if h else None
    if h:
        c(h.get("method") == "paper", f"LELB span filled by {h.get('method')!r}")
    lat = [f["host_ts"][1] - f["host_ts"][0] for f in R.raw[0].frames() if f.get("host_ts")]
    c(len(lat) == len(src.rows), f"{len(lat)} live frames with tag 101 of {len(src.rows)}")
    worst_ms = max(lat) / 1e6 if lat else float("nan")
    c(isinstance(cm, (int, float)) and cm >= 50,
      f"the match took compute_ms {cm!r}: not slow enough to show the loop is free")
    c(worst_ms < 20 and (not isinstance(cm, (int, float)) or worst_ms < cm / 2.5),
      f"live receive-to-send max {worst_ms:.2f} ms while the match took {cm} ms")
    off, err = offline_fill(R.live_path, tmp("ontime-offline.trc"), solo, method="paper")
    c(off is not None, err)
    check_filled(c, R, off, lambda name, a, b: True)
    c.done()
    return f"compute_ms {cm}, live max {worst_ms:.2f} ms over {len(lat)} frames"


CASES = [("fill_end_to_end", case_end_to_end), ("fill_patch", case_patch),
         ("fill_bad_solo", case_bad_solo), ("fill_live_on_time", case_live_on_time)]


if __name__ == "__main__":
    proc.main(CASES, TMP, kill_all, {"TAKEFILL": TAKEFILL, "TAKEFILLD": TAKEFILLD})
