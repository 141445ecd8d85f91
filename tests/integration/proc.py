"""Process helpers shared by the integration tests: start a takefill/takefilld process with
its stderr in a file, read the lines it prints once bound, kill everything a case started,
whatever way the case ended, and run a test file's cases with one report format.

    run_cases(cases, tmp, cleanup, binaries, after=None) -> exit status: runs the cases named
        on the command line (or all) and prints "ok NAME (T s[; note])", "ok NAME # SKIP why"
        or "FAIL NAME: why" (traceback on stderr) for each
    main(cases, tmp, cleanup, binaries, after=None): the `if __name__ == "__main__"` body
    guarded(run, cleanup): sys.exit(run()) that still runs cleanup on a SIGTERM

TF_DAEMON_WRAPPER: when set (for example "valgrind --error-exitcode=99 --leak-check=full
--log-file=DIR/vg.%p"), every takefilld that Procs.spawn starts runs under that command, and
each case ends by checking the wrapper's log of every daemon it started (see
check_wrapped)."""

from __future__ import annotations

import json
import os
import re
import select
import shlex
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
        """cmd with stdout piped and stderr in TMP/name.err; env replaces the environment.
        A takefilld runs under TF_DAEMON_WRAPPER when that is set."""
        wrapper = shlex.split(os.environ.get("TF_DAEMON_WRAPPER", ""))
        wrap = bool(wrapper) and is_daemon(cmd[0])
        err = open(os.path.join(self.tmp, name + ".err"), "wb")
        p = subprocess.Popen(wrapper + cmd if wrap else cmd, stdout=subprocess.PIPE,
                             stderr=err, stdin=subprocess.DEVNULL, env=env)
        p.err_path = err.name  # type: ignore[attr-defined]
        p.name = name  # type: ignore[attr-defined]
        err.close()
        if wrap:
            # The wrapper execs nothing else, so its %p is the pid Popen knows.
            p.wrap_log = wrapper_log(wrapper, p)  # type: ignore[attr-defined]
            WRAPPED.append(p)
        self.procs.append(p)
        return p

    def kill_all(self) -> None:
        while self.socks:
            try:
                self.socks.pop().close()
            except OSError:
                pass
        for p in self.procs:
            if p in WRAPPED:
                # SIGKILL would cut valgrind off before its leak report.
                stop_wrapped(p)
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
        wrapped = self.proc in WRAPPED
        rc = wait_exit(self.proc, 60 if wrapped else 10, "takefilld after SIGTERM")
        err = stderr_of(self.proc)
        if wrapped:
            WRAPPED.remove(self.proc)
            why = wrapped_problems(self.proc)
            assert why is None, why
        assert rc == 0, f"takefilld exit {rc}: {err[-2000:]}"
        for bad in ("runtime error", "AddressSanitizer", "LeakSanitizer"):
            assert bad not in err, f"takefilld: {bad}: {err[-3000:]}"

# ---------------------------------------------------------------- the daemon wrapper
# The takefilld processes started under TF_DAEMON_WRAPPER whose report is not checked yet:
# check_wrapped forgets each one once it exited and its report was read.
WRAPPED: list[subprocess.Popen] = []
# Starts of a valgrind error report (the first line after "==PID== " of each kind valgrind
# prints), used when the process was killed before it could print its ERROR SUMMARY.
_VG_ERROR = re.compile(r"^==\d+== (Invalid (read|write|free)|Mismatched free|Conditional jump"
                       r"|Use of uninitialised|Syscall param|Source and destination overlap"
                       r"|Argument '[^']*' of function|Process terminating with default action"
                       r"|\d[\d,]* bytes in [\d,]+ blocks are (definitely|indirectly) lost)",
                       re.M)


def is_daemon(exe: str) -> bool:
    """True when exe is the takefilld of $TAKEFILLD (or, without it, named takefilld)."""
    want = os.environ.get("TAKEFILLD", "")
    if want:
        return os.path.realpath(exe) == os.path.realpath(want)
    return os.path.basename(exe) == "takefilld"


def wrapper_log(wrapper: list[str], p: subprocess.Popen) -> str:
    """Where the wrapper writes its report for p: its --log-file with %p replaced by p's pid,
    or p's stderr file when the wrapper has no --log-file."""
    for a in wrapper:
        if a.startswith("--log-file="):
            return a[len("--log-file="):].replace("%p", str(p.pid))
    return p.err_path  # type: ignore[attr-defined]


def wrapped_problems(p: subprocess.Popen, partial: bool = False) -> str | None:
    """None when p's valgrind report is clean: ERROR SUMMARY 0 and nothing definitely or
    indirectly lost; otherwise why not, with an excerpt of the report. partial: p is still
    running, so only the error reports written so far are looked at."""
    path = p.wrap_log  # type: ignore[attr-defined]
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8", "replace")
    except OSError as e:
        return f"{p.name}: no valgrind log {path}: {e}"  # type: ignore[attr-defined]
    why = []
    m = re.search(r"ERROR SUMMARY: ([\d,]+) errors", text)
    if m and m.group(1) != "0":
        why.append(f"{m.group(1)} errors")
    for kind in ("definitely", "indirectly"):
        lost = re.search(kind + r" lost: ([\d,]+) bytes", text)
        if lost and lost.group(1) != "0":
            why.append(f"{lost.group(1)} bytes {kind} lost")
    first = _VG_ERROR.search(text)
    if not m and first:
        # Still running, or killed before its summary: the reports so far still count.
        why.append("errors reported while it was running" if partial else
                   "errors reported before it was killed")
    if not why:
        return None
    start = first.start() if first else max(0, len(text) - 4000)
    excerpt = text[start:start + 6000]
    return f"{p.name} (pid {p.pid}) under valgrind: {', '.join(why)}; " \
           f"log {path}:\n{excerpt}"  # type: ignore[attr-defined]


def stop_wrapped(p: subprocess.Popen, timeout: float = 60.0) -> str | None:
    """SIGTERM to a wrapped daemon still running, so that valgrind writes its leak report
    as the daemon exits; None once it exited, why not when it did not within timeout (it
    is then killed and its report so far is all there is)."""
    if p.poll() is not None:
        return None
    try:
        p.send_signal(signal.SIGCONT)  # a stopped process would not see the SIGTERM
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=timeout)
    except ProcessLookupError:
        pass
    except subprocess.TimeoutExpired:
        kill(p)
        return f"{p.name} (pid {p.pid}) under valgrind did not stop within {timeout:.0f} s " \
               f"of SIGTERM"  # type: ignore[attr-defined]
    return None


def check_wrapped(final: bool) -> tuple[list[str], bool]:
    """The problems in the wrapper logs of the daemons started since the last check, and
    whether any is new (not already reported while its daemon ran). One that exited is
    checked in full (errors and leaks) and forgotten. One still running is checked for the
    errors reported so far and kept for the next check, since a test file may share a daemon
    between cases; with final (after the case's cleanup) it is stopped first, then checked
    in full."""
    out = []
    new = False
    for p in list(WRAPPED):
        if final:
            why = stop_wrapped(p)
            if why:
                out.append(why)
                new = True
        if p.poll() is None:
            why = wrapped_problems(p, partial=True)
        else:
            WRAPPED.remove(p)
            why = wrapped_problems(p)
        if why:
            out.append(why)
            # A daemon whose errors already failed a case fails no other one.
            new = new or not getattr(p, "wrap_told", False)
            p.wrap_told = True  # type: ignore[attr-defined]
    return out, new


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
        # A case that failed for another reason still shows what valgrind saw.
        wrapped, _ = check_wrapped(final=False)
        limit = 2000
        if wrapped:
            detail += "\n" + "\n".join(wrapped)
            limit = 12000
        print(f"FAIL {name}: {detail[:limit]}")
        traceback.print_exc(file=sys.stderr)
        return False
    else:
        wrapped, new = check_wrapped(final=False)
        if wrapped:
            print(f"FAIL {name} (valgrind): " + "\n".join(wrapped)[:12000])
            if new:
                return False
        note = f"; {note}" if isinstance(note, str) and note else ""
        print(f"ok {name} ({time.monotonic() - t0:.1f} s{note})")
    finally:
        sys.stdout.flush()
    return True


def report_wrapped(name: str) -> bool:
    """Stops and checks the wrapped daemons left (see check_wrapped); prints "FAIL NAME
    (valgrind): ..." and returns False when any report is not clean."""
    wrapped, new = check_wrapped(final=True)
    if wrapped:
        print(f"FAIL {name} (valgrind): " + "\n".join(wrapped)[:12000])
        sys.stdout.flush()
    return not new


def finish(tmp: str, failed: int) -> int:
    """Removes tmp after a clean run, keeps it (and says where) after a failure; the exit
    status. A daemon still under the wrapper is stopped and its report checked first."""
    if not report_wrapped("daemons left at the end"):
        failed += 1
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
        # The daemons the cleanup stopped have their leak reports now.
        if not report_wrapped(name):
            failed += 1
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
