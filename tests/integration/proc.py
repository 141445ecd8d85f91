"""Process helpers shared by the integration tests: start a takefill/takefilld process with
its stderr in a file, read the lines it prints once bound, and kill everything a case started,
whatever way the case ended."""

import os
import select
import signal
import socket
import subprocess
import time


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
