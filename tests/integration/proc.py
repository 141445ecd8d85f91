"""Process helpers shared by the integration tests: start a takefill/takefilld process with
its stderr in a file, read the lines it prints once bound, kill everything a case started,
whatever way the case ended, and run a test file's cases with one report format.

    run_cases(cases, tmp, cleanup, binaries, after=None) -> exit status: runs the cases named
        on the command line (or all) and prints "ok NAME (T s[; note])", "ok NAME # SKIP why"
        or "FAIL NAME: why" (traceback on stderr) for each
    main(cases, tmp, cleanup, binaries, after=None): the `if __name__ == "__main__"` body
    guarded(run, cleanup): sys.exit(run()) that still runs cleanup on a SIGTERM"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
import traceback
from typing import Callable, NoReturn


class Procs:
    """The processes and sockets of one test file; kill_all() after every case."""

    def __init__(self, tmp: str):
        self.tmp = tmp
        self.procs: list[subprocess.Popen] = []
        self.socks: list[socket.socket] = []

    def spawn(self, cmd: list[str], name: str, env: dict | None = None) -> subprocess.Popen:
        """cmd with stdout piped and stderr in TMP/name.err; env replaces the environment."""
        err = open(os.path.join(self.tmp, name + ".err"), "wb")
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err,
                             stdin=subprocess.DEVNULL, env=env)
        p.err_path = err.name  # type: ignore[attr-defined]
        p.name = name  # type: ignore[attr-defined]
        err.close()
        self.procs.append(p)
        return p

    def kill_all(self) -> None:
        while self.socks:
            try:
                self.socks.pop().close()
            except OSError:
                pass
        while self.procs:
            kill(self.procs.pop())


def kill(p: subprocess.Popen) -> None:
    """Kills p (a stopped one too) and reaps it."""
    if p.poll() is None:
        try:
            p.send_signal(signal.SIGCONT)  # a stopped process would not be reaped
        except ProcessLookupError:
            pass
        p.kill()
    try:
        p.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass
    if p.stdout:
        p.stdout.close()


def stderr_of(p: subprocess.Popen, tail: int | None = None) -> str:
    with open(p.err_path, "rb") as f:  # type: ignore[attr-defined]
        text = f.read().decode("utf-8", "replace")
    return text[-tail:] if tail else text


def read_lines(p: subprocess.Popen, n: int, timeout: float = 10.0, what: str | None = None,
               exc: type = AssertionError) -> list[str]:
    """The first n lines the process prints on stdout, within timeout; exc when it does not."""
    what = what or getattr(p, "name", "process")
    buf = b""
    deadline = time.monotonic() + timeout
    fd = p.stdout.fileno()
    while buf.count(b"\n") < n:
        left = deadline - time.monotonic()
        if left <= 0:
            raise exc(f"{what}: {n} stdout lines not printed within {timeout} s (got {buf!r}); "
                      f"stderr: {stderr_of(p, 2000)}")
        r, _, _ = select.select([fd], [], [], left)
        if r:
            chunk = os.read(fd, 4096)
            if not chunk:
                raise exc(f"{what} exited (rc {p.wait()}) after {buf!r}: {stderr_of(p, 2000)}")
            buf += chunk
    return buf.decode().split("\n")[:n]



def clean_env(env: dict | None = None) -> dict:
    """os.environ without systemd's variables (a test must never talk to a real systemd),
    then the entries of env."""
    out = dict(os.environ)
    for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "RUNTIME_DIRECTORY"):
        out.pop(key, None)
    out.update(env or {})
    return out


def wait_exit(p: subprocess.Popen, timeout: float, what: str) -> int:
    """p's exit status; AssertionError with its stderr when it does not exit within timeout."""
    try:
        return p.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"{what} did not exit within {timeout} s; "
                             f"stderr: {stderr_of(p, 2000)}") from None


def wait_until(pred, timeout: float, what: str, interval: float = 0.02,
               exc: type = AssertionError):
    """Polls pred() until it returns a true value, and returns that value; exc when none
    comes within timeout."""
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise exc(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


class Daemon:
    """A takefilld started by procs on a free loopback port, its control socket in procs.tmp."""

    def __init__(self, procs: Procs, exe: str, args: list[str], name: str,
                 env: dict | None = None):
        self.sock_path = os.path.join(procs.tmp, name + ".sock")
        self.proc = procs.spawn([exe] + args + ["--listen", "127.0.0.1:0", "--control",
                                                self.sock_path], name, clean_env(env))
        lines = read_lines(self.proc, 2)
        a = lines[0].split()
        assert a[:2] == ["listening", "tcp"] and len(a) == 3, f"daemon said {lines[0]!r}"
        host, port = a[2].rsplit(":", 1)
        assert host == "127.0.0.1" and int(port) > 0, f"bad address in {lines[0]!r}"
        self.port = int(port)
        assert lines[1] == f"control {self.sock_path}", f"daemon said {lines[1]!r}"

    def ctl(self, req: dict, timeout: float = 5.0) -> dict:
        """One request on a fresh connection of the control socket; the reply object."""
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(timeout)
        try:
            s.connect(self.sock_path)
            s.sendall(json.dumps(req).encode() + b"\n")
            buf = b""
            while not buf.endswith(b"\n"):
                chunk = s.recv(1 << 20)
                if not chunk:
                    raise AssertionError(f"control socket closed after {buf[:200]!r}")
                buf += chunk
        finally:
            s.close()
        reply = json.loads(buf)
        assert reply.get("v") == 1, f"reply without v:1: {buf[:200]!r}"
        return reply

    def status(self) -> dict:
        r = self.ctl({"cmd": "status"})
        assert r.get("ok") is True, f"status refused: {r}"
        return r

    def counter(self, name: str) -> int:
        return int(self.status()["counters"][name]["value"])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self) -> None:
        """SIGTERM: an orderly stop, exit 0, and nothing from the sanitizers."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        rc = wait_exit(self.proc, 10, "takefilld after SIGTERM")
        err = stderr_of(self.proc)
        assert rc == 0, f"takefilld exit {rc}: {err[-2000:]}"
        for bad in ("runtime error", "AddressSanitizer", "LeakSanitizer"):
            assert bad not in err, f"takefilld: {bad}: {err[-3000:]}"

# ---------------------------------------------------------------- the case runner
class Skip(Exception):
    """Raised by a case that cannot run here (a tool or data file missing): reported as
    "ok NAME # SKIP why", not as a failure."""


def check_binaries(binaries: dict[str, str]) -> bool:
    """True when every value is an executable; otherwise prints "FAIL setup: ..." for the
    first variable that is not."""
    for var, exe in binaries.items():
        if not exe or not os.access(exe, os.X_OK):
            print(f"FAIL setup: {var}={exe!r} is not an executable")
            return False
    return True


def run_case(name: str, fn: Callable[[], str | None],
             after: Callable[[], None] | None = None) -> bool:
    """Runs fn (then after, as part of the case) and prints one line: "ok NAME (T s)", with
    "; note" when fn returns a string note, "ok NAME # SKIP why", or "FAIL NAME: why" with the
    traceback on stderr. False only when the case failed."""
    t0 = time.monotonic()
    try:
        note = fn()
        if after:
            after()
    except Skip as e:
        print(f"ok {name} # SKIP {e}")
    except Exception as e:  # noqa: BLE001 - every failure is reported, then the next case
        detail = str(e) or type(e).__name__
        print(f"FAIL {name}: {detail[:2000]}")
        traceback.print_exc(file=sys.stderr)
        return False
    else:
        note = f"; {note}" if isinstance(note, str) and note else ""
        print(f"ok {name} ({time.monotonic() - t0:.1f} s{note})")
    finally:
        sys.stdout.flush()
    return True


def finish(tmp: str, failed: int) -> int:
    """Removes tmp after a clean run, keeps it (and says where) after a failure; the exit
    status."""
    if not failed:
        shutil.rmtree(tmp, ignore_errors=True)
        return 0
    print(f"(files of the failed run kept in {tmp})")
    return 1


def run_cases(cases: list[tuple[str, Callable[[], str | None]]], tmp: str,
              cleanup: Callable[[], None], binaries: dict[str, str],
              after: Callable[[], None] | None = None) -> int:
    """Runs the (name, fn) cases named in sys.argv[1:], or all of them, with run_case;
    cleanup (kill the children) after each, whatever way it ended. binaries maps the
    environment variables that must name executables to their values. 1 if any failed."""
    if not check_binaries(binaries):
        return 1
    only = set(sys.argv[1:])
    failed = 0
    for name, fn in cases:
        if only and name not in only:
            continue
        try:
            if not run_case(name, fn, after):
                failed += 1
        finally:
            cleanup()
    return finish(tmp, failed)


def guarded(run: Callable[[], int], cleanup: Callable[[], None]) -> NoReturn:
    """sys.exit(run()), with cleanup on every way out."""
    # A timeout kill from meson must still reach the finally below and kill the children.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    try:
        sys.exit(run())
    finally:
        cleanup()


def main(cases: list[tuple[str, Callable[[], str | None]]], tmp: str,
         cleanup: Callable[[], None], binaries: dict[str, str],
         after: Callable[[], None] | None = None) -> NoReturn:
    """The body of a test file's `if __name__ == "__main__"` block."""
    guarded(lambda: run_cases(cases, tmp, cleanup, binaries, after), cleanup)
