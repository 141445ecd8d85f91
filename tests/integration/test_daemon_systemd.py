#!/usr/bin/env python3
"""Checks systemd/takefilld.service.in: substituted the way the unit's header says (sed
@sbindir@), it passes `systemd-analyze verify`, `systemd-analyze security --offline=true`
rates it 2.0 or lower, it carries the settings the daemon relies on, and its ExecStart line
works with the example config. Cases that need systemd-analyze are skipped cleanly where it
is not installed. One line per case ("ok CASE (T s)", "ok CASE # SKIP why" or "FAIL CASE: why")."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
UNIT_IN = os.path.join(ROOT, "systemd", "takefilld.service.in")
EXAMPLE = os.path.join(ROOT, "config", "takefill.example.json")
TAKEFILLD = os.environ.get("TAKEFILLD", "")
TMP = tempfile.mkdtemp(prefix="tf-daemon-systemd-")
MAX_EXPOSURE = 2.0


Skip = proc.Skip


def analyze() -> str:
    exe = shutil.which("systemd-analyze")
    if not exe:
        raise Skip("systemd-analyze is not installed")
    return exe


def substituted(sbindir: str) -> str:
    """The unit with @sbindir@ replaced, as `sed 's|@sbindir@|DIR|g'` would, in TMP."""
    with open(UNIT_IN, encoding="utf-8") as f:
        text = f.read()
    path = os.path.join(TMP, "takefilld.service")
    with open(path, "w", encoding="utf-8") as f:
        f.write(text.replace("@sbindir@", sbindir))
    return path


def settings() -> dict[str, list[str]]:
    """Every Key=value of the unit, by key (repeated keys keep every value)."""
    out: dict[str, list[str]] = {}
    with open(UNIT_IN, encoding="utf-8") as f:
        for line in f:
            line = line.strip()
            if not line or line[0] in "#;[" or "=" not in line:
                continue
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


def case_directives():
    s = settings()
    want = {
        "Type": "notify", "NotifyAccess": "main", "WatchdogSec": "10s",
        "Restart": "on-failure", "DynamicUser": "yes", "RuntimeDirectory": "takefill",
        "ConfigurationDirectory": "takefill", "ProtectSystem": "strict", "ProtectHome": "yes",
        "PrivateTmp": "yes", "PrivateDevices": "yes", "NoNewPrivileges": "yes",
        "RestrictAddressFamilies": "AF_UNIX AF_INET AF_INET6",
        "SystemCallArchitectures": "native", "CapabilityBoundingSet": "",
        "ProtectKernelTunables": "yes", "ProtectKernelModules": "yes",
        "ProtectKernelLogs": "yes", "ProtectControlGroups": "yes", "ProtectClock": "yes",
        "ProtectHostname": "yes", "RestrictNamespaces": "yes", "LockPersonality": "yes",
        "MemoryDenyWriteExecute": "yes", "RestrictRealtime": "yes", "RestrictSUIDSGID": "yes",
        "UMask": "0007",
    }
    for k, v in want.items():
        assert s.get(k) == [v], f"{k}={s.get(k)}, expected [{v!r}]"
    assert "@system-service" in s.get("SystemCallFilter", []), s.get("SystemCallFilter")
    assert s["ExecStart"] == [
        "@sbindir@/takefilld --config ${CONFIGURATION_DIRECTORY}/takefill.json"], s["ExecStart"]
    # Multicast from the LAN must keep working: no IP address filter in the shipped unit.
    assert "IPAddressDeny" not in s and "IPAddressAllow" not in s
    assert "PrivateNetwork" not in s, "PrivateNetwork would cut the daemon off the LAN"


def case_verify():
    exe = analyze()
    if not TAKEFILLD or not os.access(TAKEFILLD, os.X_OK):
        raise Skip("TAKEFILLD is not set")
    # The built binary stands in for the installed one, so verify can check ExecStart too.
    unit = substituted(os.path.dirname(os.path.abspath(TAKEFILLD)))
    p = subprocess.run([exe, "verify", unit], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, f"verify exit {p.returncode}: {p.stderr}{p.stdout}"
    noise = [ln for ln in (p.stderr + p.stdout).splitlines() if "takefilld.service" in ln]
    assert not noise, f"verify complains: {noise}"


def case_security():
    exe = analyze()
    unit = substituted("/usr/sbin")
    p = subprocess.run([exe, "security", "--offline=true", unit], capture_output=True,
                       text=True, timeout=60)
    out = p.stdout + p.stderr
    m = re.search(r"Overall exposure level for takefilld\.service:\s*([0-9.]+)", out)
    assert m, f"no overall exposure in the output (exit {p.returncode}): {out[-1500:]}"
    score = float(m.group(1))
    assert score <= MAX_EXPOSURE, f"exposure {score} is above {MAX_EXPOSURE}:\n{out}"
    # The same bound through systemd-analyze's own threshold (tenths of a point).
    p = subprocess.run([exe, "security", "--offline=true", f"--threshold={int(MAX_EXPOSURE * 10)}",
                        unit], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, f"--threshold={int(MAX_EXPOSURE * 10)} exit {p.returncode}"
    print(f"   exposure {score}")


def case_execstart_config():
    """ExecStart's arguments with the example config copied where systemd would put it."""
    if not TAKEFILLD or not os.access(TAKEFILLD, os.X_OK):
        raise Skip("TAKEFILLD is not set")
    confdir = os.path.join(TMP, "etc-takefill")
    os.makedirs(confdir, exist_ok=True)
    shutil.copy(EXAMPLE, os.path.join(confdir, "takefill.json"))
    line = settings()["ExecStart"][0]
    args = line.replace("${CONFIGURATION_DIRECTORY}", confdir).split()[1:]
    p = subprocess.run([TAKEFILLD, *args, "--print-config"], capture_output=True, text=True,
                       timeout=30)
    assert p.returncode == 0 and '"upstream"' in p.stdout, f"exit {p.returncode}: {p.stderr}"
    p = subprocess.run([TAKEFILLD, "--check-config", os.path.join(confdir, "takefill.json")],
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0, f"the example config does not check: {p.stderr}"


CASES = [
    ("directives", case_directives),
    ("verify", case_verify),
    ("security", case_security),
    ("execstart_config", case_execstart_config),
]


if __name__ == "__main__":
    # No binaries are required up front: the cases that need TAKEFILLD skip without it.
    proc.main(CASES, TMP, lambda: None, {})
