#!/usr/bin/env python3
"""Integration test of takefilld's control socket and `takefill status`: a real `takefill
replay` on a free loopback port feeds a real `takefilld` whose control socket lives in a
temporary directory; the cases talk to the socket directly (one JSON request per line) and
through `takefill status`. One line per case ("ok CASE" or "FAIL CASE: why"); exit 1 when
any case fails. Every process started is killed at the end of its case."""

from __future__ import annotations

import json
import os
import re
import select
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import time

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
TAKEFILLD = os.environ.get("TAKEFILLD", "")
HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.environ.get("TF_TESTDATA", os.path.join(HERE, "..", "data"))
DAEMON_H = os.path.join(HERE, "..", "..", "daemon", "daemon.h")
# Socket paths must fit sun_path (108 bytes): a short temporary directory.
TMP = tempfile.mkdtemp(prefix="tf-ctl-", dir="/tmp")
# Daemons started by start_daemon: after a case that passed, each must stop cleanly on
# SIGTERM (exit 0, which also covers the sanitizers' leak check) and remove its socket.
DAEMONS: list[tuple[subprocess.Popen, str]] = []
# Res16bits.trc: 100 frames at 100 Hz with 3 interior gaps, so a looping replay closes
# spans every second.
TAKE = "Res16bits.trc"
MAX_REQUEST = 65536  # control.max_request's default

# The keys each status section must have (the list: server version, pid, uptime,
# config file; upstream mode, address, state, frames, rate, last frame age, reconnects,
# decode errors by reason, iFrame gaps; spans open, closed, histogram; clients address,
# channel, frames sent, queued bytes).
SECTION_KEYS = {
    "server": ["version", "pid", "uptime_s", "config_file"],
    "upstream": ["mode", "address", "state", "frames", "rate_hz", "last_frame_age_s",
                 "reconnects", "decode_errors", "iframe_gaps"],
    "ring": ["seconds", "rate_hz", "bodies"],
    "spans": ["open", "closed", "histogram"],
    "fill": ["method", "jobs", "held_frames", "released", "patches_sent", "filled_by",
             "compute_ms", "delay_ms", "bodies"],
    "clients": ["listen", "connected", "clients"],
    "relay": [],  # {"state": "disabled"} unless the relay is on
    "config": ["upstream", "downstream", "relay", "control", "ring", "limits", "fill", "log",
               "solo"],
    "counters": [],
}
RING_BODY_KEYS = ["body", "markers", "capacity", "count"]
CLIENT_KEYS = ["address", "channel", "frames_sent", "queued_bytes"]


Skip = proc.Skip


def counter_names() -> list[str]:
    """The names of TF_DCOUNTER_MAP, read from daemon.h: status must show every one."""
    with open(DAEMON_H, encoding="utf-8") as f:
        text = f.read()
    block = text[text.index("#define TF_DCOUNTER_MAP"):]
    block = block[:block.index("typedef")]
    return re.findall(r"X\((\w+),", block)


# ---------------------------------------------------------------- processes
_P = proc.Procs(TMP)
PROCS = _P.procs
stderr_of = proc.stderr_of
kill_all = _P.kill_all


def spawn(exe: str, args: list[str], name: str, env=None) -> subprocess.Popen:
    return _P.spawn([exe] + args, name, env)


def read_lines(p: subprocess.Popen, n: int, what: str, timeout: float = 10.0) -> list[str]:
    return proc.read_lines(p, n, timeout, what)


def stop_daemons() -> None:
    while DAEMONS:
        p, path = DAEMONS.pop()
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            rc = p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"takefilld did not stop within 10 s of SIGTERM")
        assert rc == 0, f"takefilld exited {rc}: {stderr_of(p)[-2000:]}"
        assert not os.path.exists(path), f"{path} left behind"


def start_replay(name: str = "replay") -> int:
    p = spawn(TAKEFILL, ["replay", os.path.join(DATA, TAKE), "--loop",
                         "--listen", "127.0.0.1:0"], name)
    line = read_lines(p, 1, "replay")[0].split()
    assert line[:2] == ["listening", "tcp"], f"replay printed {line!r}"
    return int(line[2].rsplit(":", 1)[1])


def start_daemon(port: int, sock: str | None, name: str = "takefilld", env=None,
                 extra=()) -> tuple[subprocess.Popen, str]:
    """takefilld on 127.0.0.1:0 with the replay as upstream; returns (proc, control path)
    from its "listening tcp" and "control PATH" lines; proc.port is the downstream port."""
    args = ["--upstream", f"tcp://127.0.0.1:{port}", "--listen", "127.0.0.1:0", *extra]
    if sock is not None:
        args += ["--control", sock]
    p = spawn(TAKEFILLD, args, name, env=env)
    lines = read_lines(p, 2, "takefilld")
    assert lines[0].startswith("listening tcp "), f"first line {lines[0]!r}"
    assert lines[1].startswith("control "), f"second line {lines[1]!r}"
    path = lines[1][len("control "):]
    p.port = int(lines[0].rsplit(":", 1)[1])  # type: ignore[attr-defined]
    DAEMONS.append((p, path))
    if sock is not None:
        assert path == sock, f"control line says {path!r}, --control was {sock!r}"
    return p, path


def start_stack(tag: str) -> tuple[subprocess.Popen, str]:
    port = start_replay("replay-" + tag)
    sock = os.path.join(TMP, tag + ".sock")
    return start_daemon(port, sock, "takefilld-" + tag)


def run_status(args: list[str], env=None, timeout: float = 15.0):
    r = subprocess.run([TAKEFILL, "status", *args], capture_output=True, timeout=timeout,
                       env=env, stdin=subprocess.DEVNULL)
    return r.returncode, r.stdout.decode("utf-8", "replace"), r.stderr.decode("utf-8", "replace")


# ---------------------------------------------------------------- the control protocol
class Ctl:
    """One connection to the control socket: requests out, reply lines in."""

    def __init__(self, path: str, timeout: float = 10.0):
        self.s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.s.settimeout(timeout)
        self.s.connect(path)
        self.buf = b""
        self.timeout = timeout

    def send(self, req) -> None:
        data = req if isinstance(req, bytes) else json.dumps(req).encode() + b"\n"
        self.s.sendall(data)

    def line(self) -> bytes:
        deadline = time.monotonic() + self.timeout
        while b"\n" not in self.buf:
            if time.monotonic() > deadline:
                raise AssertionError(f"no reply within {self.timeout} s")
            chunk = self.s.recv(1 << 20)
            if not chunk:
                raise AssertionError(f"daemon closed the connection (pending {self.buf[:200]!r})")
            self.buf += chunk
        line, self.buf = self.buf.split(b"\n", 1)
        return line

    def recv(self) -> dict:
        line = self.line()
        try:
            obj = json.loads(line)
        except ValueError as e:
            raise AssertionError(f"reply is not JSON ({e}): {line[:300]!r}")
        assert isinstance(obj, dict), f"reply is not an object: {line[:300]!r}"
        assert obj.get("v") == 1, f"reply without \"v\":1: {line[:300]!r}"
        assert obj.get("ok") in (True, False), f"reply without \"ok\": {line[:300]!r}"
        return obj

    def ask(self, req) -> dict:
        self.send(req)
        return self.recv()

    def close(self) -> None:
        self.s.close()


def expect_error(reply: dict, code: str, what: str) -> None:
    assert reply["ok"] is False, f"{what}: accepted: {reply}"
    err = reply.get("error")
    assert isinstance(err, dict) and err.get("code") == code and \
        isinstance(err.get("message"), str) and err["message"], \
        f"{what}: expected error code {code!r} with a message, got {reply}"


def wait_streaming(path: str, timeout: float = 15.0) -> dict:
    """Polls status until frames have arrived from the replay; returns that status."""
    c = Ctl(path)
    try:
        deadline = time.monotonic() + timeout
        while True:
            st = c.ask({"cmd": "status"})
            assert st["ok"], f"status refused: {st}"
            if st.get("counters", {}).get("frames_in", {}).get("value", 0) > 0:
                return st
            if time.monotonic() > deadline:
                raise AssertionError(f"no frame counted within {timeout} s: {st.get('upstream')}")
            time.sleep(0.1)
    finally:
        c.close()


def ctl_counter(path: str, name: str) -> int:
    c = Ctl(path)
    try:
        return c.ask({"cmd": "status", "section": "counters"})["counters"][name]["value"]
    finally:
        c.close()


# ---------------------------------------------------------------- cases
def case_status_sections():
    d, path = start_stack("sections")
    st = wait_streaming(path)
    for sec, keys in SECTION_KEYS.items():
        assert sec in st, f"no section {sec!r} in {sorted(st)}"
        for k in keys:
            assert k in st[sec], f"section {sec!r} has no {k!r}: {st[sec]}"
    assert st["server"]["pid"] == d.pid, f"server pid {st['server']['pid']} != {d.pid}"
    assert st["server"]["config_file"] is None, "started from flags, yet a config file"
    up = st["upstream"]
    assert up["mode"] == "tcp" and up["frames"] > 0 and up["state"] == "streaming", up
    assert isinstance(up["decode_errors"], dict), up
    bodies = st["ring"]["bodies"]
    assert len(bodies) >= 1 and all(k in bodies[0] for k in RING_BODY_KEYS), bodies
    assert st["ring"]["bodies"][0]["markers"] == 44, f"{TAKE} has 44 markers: {bodies}"
    assert isinstance(st["spans"]["histogram"], dict) and st["spans"]["histogram"], st["spans"]
    assert st["config"]["control"]["path"] == path, st["config"]["control"]
    names = counter_names()
    assert names and sorted(st["counters"]) == sorted(names), \
        f"counters {sorted(st['counters'])} != TF_DCOUNTER_MAP {sorted(names)}"
    for k, c in st["counters"].items():
        assert isinstance(c.get("value"), int) and c["value"] >= 0 and c.get("description"), \
            f"counter {k}: {c}"
    assert st["counters"]["ctl_requests"]["value"] >= 1, "status requests are not counted"
    assert st["clients"]["clients"] == [], f"clients before any: {st['clients']}"

    # A recorder on the live channel shows in the clients section with its keys.
    rec = spawn(TAKEFILL, ["record", "--connect", f"127.0.0.1:{d.port}",
                           "--out", os.path.join(TMP, "sections.trc")], "record-sections")
    c = Ctl(path)
    deadline = time.monotonic() + 10
    while True:
        cl = c.ask({"cmd": "clients"})["clients"]["clients"]
        if cl and cl[0].get("frames_sent", 0) > 0:
            break
        assert time.monotonic() < deadline, f"the recorder never showed up: {cl}"
        time.sleep(0.1)
    assert len(cl) == 1 and all(k in cl[0] for k in CLIENT_KEYS), cl
    assert cl[0]["channel"] == "live" and cl[0]["address"].startswith("127.0.0.1:"), cl
    c.close()
    rec.kill()


def case_sections_and_commands():
    _, path = start_stack("commands")
    wait_streaming(path)
    c = Ctl(path)
    for sec in SECTION_KEYS:
        r = c.ask({"cmd": "status", "section": sec, "id": sec})
        assert r["ok"] and sec in r and r.get("id") == sec, f"section {sec}: {r}"
        others = set(r) - {"v", "ok", "cmd", "id", sec}
        assert not others, f"section {sec} reply also has {others}"
    for cmd in ("spans", "fill", "clients", "config"):
        r = c.ask({"cmd": cmd})
        assert r["ok"] and cmd in r, f"{cmd}: {r}"
    r = c.ask({"cmd": "reload"})
    # Started from flags only: no file to reload, and the reply says so in a sentence.
    assert r.get("cmd") == "reload", r
    msg = r["message"] if r["ok"] else r["error"]["message"]
    assert isinstance(msg, str) and msg, f"reload reply without a sentence: {r}"
    expect_error(c.ask({"cmd": "status", "section": "nosuch"}), "bad_request", "bad section")
    c.close()


def case_socket_mode():
    d, path = start_stack("mode")
    st = os.lstat(path)
    assert stat.S_ISSOCK(st.st_mode), f"{path} is not a socket"
    assert stat.S_IMODE(st.st_mode) == 0o660, f"mode {oct(stat.S_IMODE(st.st_mode))}"
    # SIGTERM with a client connected: the daemon closes it, removes its socket and exits 0.
    c = Ctl(path)
    assert c.ask({"cmd": "status", "section": "server"})["ok"]
    c.send(b'{"cmd":"status","section":"server"}')  # half a line, never finished
    d.send_signal(signal.SIGTERM)
    rc = d.wait(timeout=10)
    assert rc == 0, f"takefilld exit {rc}: {stderr_of(d)}"
    assert not os.path.exists(path), "socket file left behind after SIGTERM"
    c.s.settimeout(5)
    assert c.s.recv(100) == b"", "the client's connection was not closed"
    c.close()


def case_bad_requests():
    _, path = start_stack("bad")
    c = Ctl(path)
    expect_error(c.ask(b"{not json\n"), "bad_json", "bad JSON")
    expect_error(c.ask(b'{"cmd":"status"} trailing\n'), "bad_json", "text after the value")
    expect_error(c.ask(b"\xff\xfe\x00\x01\n"), "bad_json", "binary garbage")
    expect_error(c.ask({"cmd": "frobnicate"}), "unknown_command", "unknown command")
    expect_error(c.ask({"command": "status"}), "bad_request", "no cmd")
    expect_error(c.ask({"cmd": 5}), "bad_request", "cmd not a string")
    expect_error(c.ask([1, 2]), "bad_request", "not an object")
    expect_error(c.ask({"cmd": "status", "secton": "upstream"}), "bad_request", "unknown key")
    expect_error(c.ask({"cmd": "spans", "section": "upstream"}), "bad_request",
                 "section on another command")
    # Nesting deeper than cJSON allows is refused, not a crash.
    expect_error(c.ask(b"[" * 5000 + b"]" * 5000 + b"\n"), "bad_json", "deep nesting")
    # After all that, the same connection still answers.
    r = c.ask({"cmd": "status", "section": "server"})
    assert r["ok"] and "server" in r, f"connection unusable after errors: {r}"
    cnt = c.ask({"cmd": "status", "section": "counters"})["counters"]
    c.close()
    assert cnt["ctl_errors"]["value"] == 10, f"ctl_errors counts {cnt['ctl_errors']}, not 10"
    # Answered: the server section and this one, which counts itself.
    assert cnt["ctl_requests"]["value"] == 2, f"ctl_requests counts {cnt['ctl_requests']}"


def case_too_large():
    _, path = start_stack("large")
    c = Ctl(path)
    req = b'{"cmd":"status","section":"server"}'
    # Exactly max_request bytes before the newline: accepted.
    r = c.ask(b" " * (MAX_REQUEST - len(req)) + req + b"\n")
    assert r["ok"], f"a line of exactly max_request bytes was refused: {r}"
    # One byte more: refused, and the connection answers the next line.
    expect_error(c.ask(b" " * (MAX_REQUEST + 1 - len(req)) + req + b"\n"), "too_large",
                 "max_request + 1")
    # A 4 MiB line sent in pieces: one refusal, the rest discarded up to the newline.
    c.send(b'{"cmd":"status","pad":"' + b"x" * (4 << 20))
    c.send(b'"}\n')
    expect_error(c.recv(), "too_large", "4 MiB line")
    r = c.ask({"cmd": "status", "section": "server", "id": 1})
    assert r["ok"] and r.get("id") == 1, f"after a huge line: {r}"
    c.close()


def case_many_clients():
    _, path = start_stack("many")
    wait_streaming(path)
    conns = [Ctl(path) for _ in range(100)]
    for i, c in enumerate(conns):
        c.send({"cmd": "status", "id": i})
    for i, c in enumerate(conns):
        r = c.recv()
        assert r["ok"] and r.get("id") == i and "upstream" in r, f"client {i}: {r}"
    for c in conns:
        c.close()


def case_pipelined():
    _, path = start_stack("pipe")
    c = Ctl(path)
    cmds = [{"cmd": "status", "id": i} if i % 3 == 0 else
            {"cmd": "status", "section": "counters", "id": i} if i % 3 == 1 else
            {"cmd": "clients", "id": i} for i in range(300)]
    c.send(b"".join(json.dumps(x).encode() + b"\n" for x in cmds) + b"{bad\n")
    for i, want in enumerate(cmds):
        r = c.recv()
        assert r["ok"] and r.get("id") == i, f"reply {i} out of order: {r.get('id')}"
        key = want.get("section", "clients" if want["cmd"] == "clients" else "upstream")
        assert key in r, f"reply {i} lacks {key}"
    expect_error(c.recv(), "bad_json", "the last line of the burst")
    c.close()


def case_non_reader_cut_off():
    _, path = start_stack("slow")
    wait_streaming(path)
    c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    c.connect(path)
    c.settimeout(5)
    batch = b'{"cmd":"status"}\n' * 500
    cut = False
    for _ in range(60):  # up to 30,000 requests, a few MB of replies each batch
        try:
            c.sendall(batch)
        except (BrokenPipeError, ConnectionResetError, socket.timeout):
            cut = True
            break
        if ctl_counter(path, "ctl_clients_dropped_slow") > 0:
            cut = True
            break
    assert cut, "a client that never reads was not cut off"
    assert ctl_counter(path, "ctl_clients_dropped_slow") == 1, "cut-off not counted"
    c.close()
    # The daemon keeps serving everyone else.
    r = Ctl(path).ask({"cmd": "status", "section": "server"})
    assert r["ok"], r


def case_reload():
    port = start_replay("replay-reload")
    conf = os.path.join(TMP, "reload.json")
    with open(conf, "w") as f:
        f.write('{"control": {"max_request": 1024}}\n')
    sock = os.path.join(TMP, "reload.sock")
    _, path = start_daemon(port, sock, "takefilld-reload", extra=["--config", conf])
    c = Ctl(path)
    req = b'{"cmd":"status","section":"server"}'
    line = b" " * (2000 - len(req)) + req + b"\n"
    expect_error(c.ask(line), "too_large", "2000 bytes with max_request 1024")
    r = c.ask({"cmd": "status", "section": "server"})
    assert r["server"]["config_file"] == conf, r
    # A bad file: refused with the reason, the old config kept.
    with open(conf, "w") as f:
        f.write('{"control": {"max_request": 1}}\n')
    r = c.ask({"cmd": "reload", "id": "bad"})
    expect_error(r, "reload_failed", "reload of a bad file")
    assert r.get("id") == "bad" and "max_request" in r["error"]["message"], r
    expect_error(c.ask(line), "too_large", "after a refused reload")
    # A good one: max_request is live, the next request sees it.
    with open(conf, "w") as f:
        f.write('{"control": {"max_request": 4096}}\n')
    r = c.ask({"cmd": "reload"})
    assert r["ok"] and "control.max_request" in r.get("message", ""), f"reload: {r}"
    r = c.ask(line)
    assert r["ok"], f"2000 bytes after max_request became 4096: {r}"
    r = c.ask({"cmd": "config"})
    assert r["config"]["control"]["max_request"] == 4096, r["config"]["control"]
    cnt = c.ask({"cmd": "status", "section": "counters"})["counters"]
    assert cnt["reloads"]["value"] == 1 and cnt["reload_failures"]["value"] == 1, \
        (cnt["reloads"], cnt["reload_failures"])
    c.close()


def case_live_socket_kept():
    port = start_replay("replay-live")
    sock = os.path.join(TMP, "live.sock")
    start_daemon(port, sock, "takefilld-live-1")
    # A second daemon on the same path must not take over a socket that answers.
    p = spawn(TAKEFILLD, ["--upstream", f"tcp://127.0.0.1:{port}", "--listen", "127.0.0.1:0",
                          "--control", sock], "takefilld-live-2")
    try:
        rc = p.wait(timeout=10)
    except subprocess.TimeoutExpired:
        raise AssertionError("a second daemon on a live socket kept running")
    assert rc != 0, "second daemon exited 0"
    assert sock in stderr_of(p), f"second daemon's error does not name the socket: {stderr_of(p)}"
    r = Ctl(sock).ask({"cmd": "status", "section": "server"})
    assert r["ok"], f"first daemon lost its socket: {r}"


def case_stale_socket_replaced():
    port = start_replay("replay-stale")
    sock = os.path.join(TMP, "stale.sock")
    # A socket file that nothing listens on: what a killed daemon leaves behind.
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(sock)
    s.close()
    assert os.path.exists(sock)
    d, _ = start_daemon(port, sock, "takefilld-stale")
    r = Ctl(sock).ask({"cmd": "status", "section": "server"})
    assert r["ok"] and r["server"]["pid"] == d.pid, r
    # A path that is not a socket is never deleted.
    plain = os.path.join(TMP, "plain.sock")
    with open(plain, "w") as f:
        f.write("keep me\n")
    p = spawn(TAKEFILLD, ["--upstream", f"tcp://127.0.0.1:{port}", "--listen", "127.0.0.1:0",
                          "--control", plain], "takefilld-plain")
    rc = p.wait(timeout=10)
    assert rc != 0, "daemon started on a regular file"
    with open(plain) as f:
        assert f.read() == "keep me\n", "a regular file at the socket path was changed"


def case_runtime_directory():
    port = start_replay("replay-rt")
    rt = os.path.join(TMP, "rt")
    os.mkdir(rt)
    env = dict(os.environ, RUNTIME_DIRECTORY=rt)
    _, path = start_daemon(port, None, "takefilld-rt", env=env)
    want = os.path.join(rt, "takefilld.sock")
    assert path == want, f"control path {path!r}, expected {want!r}"
    rc, out, err = run_status(["--json"], env=env)
    assert rc == 0, f"takefill status with RUNTIME_DIRECTORY: rc {rc}: {err}"
    assert json.loads(out.splitlines()[0])["v"] == 1


def case_status_cli():
    _, path = start_stack("cli")
    wait_streaming(path)
    rc, out, err = run_status(["--socket", path])
    assert rc == 0, f"rc {rc}: {err}"
    for word in ("server", "upstream", "ring", "spans", "clients", "counters"):
        assert re.search(rf"^{word}\b", out, re.M), f"no {word} heading in:\n{out}"
    assert "frames_in" in out, f"non-zero counter frames_in not shown:\n{out}"

    rc, out, err = run_status(["--socket", path, "--json"])
    assert rc == 0, f"--json rc {rc}: {err}"
    lines = out.splitlines()
    assert len(lines) == 1, f"--json printed {len(lines)} lines"
    st = json.loads(lines[0])
    assert st["v"] == 1 and st["ok"] is True and all(s in st for s in SECTION_KEYS), sorted(st)

    rc, out, err = run_status(["--socket", path, "--json", "--section", "upstream"])
    assert rc == 0 and set(json.loads(out)) <= {"v", "ok", "cmd", "id", "upstream"}, out
    rc, out, err = run_status(["--socket", path, "--section", "nosuch"])
    assert rc == 1 and "nosuch" in err, f"bad section: rc {rc}, stderr {err!r}"


def case_status_no_daemon():
    missing = os.path.join(TMP, "nobody.sock")
    rc, out, err = run_status(["--socket", missing])
    assert rc == 1, f"rc {rc} with no daemon"
    assert f"takefill status: no takefilld at {missing} (connect: " in err, f"stderr {err!r}"
    rc, out, err = run_status(["--socket", missing, "--json"])
    assert rc == 1 and "no takefilld" in err and out == "", (rc, out, err)
    rc, out, err = run_status(["--bogus"])
    assert rc == 2, f"bad usage rc {rc}"


def case_status_watch():
    _, path = start_stack("watch")
    wait_streaming(path)
    # Not a terminal: one line a second, and a line for each span once it is final (the
    # looping take closes spans every second; short ones are splined at once).
    p = subprocess.Popen([TAKEFILL, "status", "--socket", path, "--watch"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL)
    PROCS.append(p)
    buf = b""
    deadline = time.monotonic() + 20
    ticks = spans = 0
    while time.monotonic() < deadline and (ticks < 2 or spans < 1):
        r, _, _ = select.select([p.stdout], [], [], 1.0)
        if r:
            chunk = os.read(p.stdout.fileno(), 65536)
            assert chunk, f"watch exited: rc {p.wait()}, {p.stderr.read()!r}"
            buf += chunk
            text = buf.decode("utf-8", "replace")
            ticks = len(re.findall(r"^\d\d:\d\d:\d\d upstream ", text, re.M))
            spans = len(re.findall(r"^span (filled|released unfilled): .* iFrames \d+\.\.\d+ ",
                                   text, re.M))
    assert ticks >= 2, f"watch printed {ticks} refresh lines:\n{buf.decode()}"
    assert spans >= 1, f"watch printed no final span:\n{buf.decode()}"
    p.kill()
    p.wait()


CASES = [
    ("status_sections", case_status_sections),
    ("sections_and_commands", case_sections_and_commands),
    ("socket_mode", case_socket_mode),
    ("bad_requests", case_bad_requests),
    ("too_large", case_too_large),
    ("many_clients", case_many_clients),
    ("pipelined", case_pipelined),
    ("non_reader_cut_off", case_non_reader_cut_off),
    ("reload", case_reload),
    ("live_socket_kept", case_live_socket_kept),
    ("stale_socket_replaced", case_stale_socket_replaced),
    ("runtime_directory", case_runtime_directory),
    ("status_cli", case_status_cli),
    ("status_no_daemon", case_status_no_daemon),
    ("status_watch", case_status_watch),
]


if __name__ == "__main__":
    # stop_daemons() after a case that passed checks that each daemon stops cleanly on SIGTERM.
    proc.main(CASES, TMP, lambda: (DAEMONS.clear(), kill_all()), {"TAKEFILL": TAKEFILL, "TAKEFILLD": TAKEFILLD}, after=stop_daemons)
