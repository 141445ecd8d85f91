#!/usr/bin/env python3
"""Soak test with accounting (issue 6, item 2): 10 minutes of stream time (72,000 frames of a
2-body 120 Hz take, `takefill replay --loop --speed 36` with hidden spans every loop) through
a real takefilld with a solo take, with upstream disconnects (the replay SIGKILLed and
restarted on the same port), client churn, clients that stop reading or read slowly (cut
off) and latest-only ones that read slowly (thinned), at random points chosen by a fixed
seed (printed). The run itself is tests/integration/soaklib.py; this file asserts that every
check it makes passes:

  - keepers (raw clients and `takefill record` on both channels, from before the first frame
    to the end) got every frame the daemon released on their channel, once and in order
    (live == corrected iFrames; one run of consecutive iFrames per upstream session, each
    restart from the take's first frame), and the daemon's entry for each says offered ==
    sent == written == what they got;
  - clients that joined mid-stream and left cleanly got a contiguous run of the channel's
    stream: received == written == offered - unsent, nothing dropped;
  - every other client: sent + dropped + refused == offered, written + unsent == sent,
    received <= written, what it got is in order and in the channel's stream, why it left
    (cut off as too slow, closed, reset) and the counters clients_dropped_slow and
    client_frames_dropped_latest add up;
  - daemon totals: frames_in == frames_live + drop_*, frames_corrected == frames_live with
    fill.held_frames 0, upstream_reconnects == the disconnects caused (exactly: the counter
    counts reconnections that reached the handshake, and the test waits for each before the
    next disconnect; the final stop has no reconnection after it);
  - every departed entry says why the client left (never "daemon stopping" while the daemon
    runs);
  - VmRSS at the end <= VmRSS once the ring (ring.seconds 10) is full + 4 MB (the high-water
    mark of the slow clients' queues, about 2x downstream.queue_limit each, and of the fill
    threads) and <= VmRSS half-way through the stream + 2 MB (the second half has as many
    disconnects, clients, cuts and fills as the first). Not checked when takefilld runs
    under ASan, whose quarantine holds freed memory.

Case: soak_10min. Environment: TAKEFILL, TAKEFILLD, TF_TESTDATA; SOAK_SEED overrides the
fixed seed, SOAK_SPEED the speed (default 36)."""

from __future__ import annotations

import os
import sys
import tempfile

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402
import soaklib  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
TAKEFILLD = os.environ.get("TAKEFILLD", "")
DATA = os.environ.get("TF_TESTDATA", os.path.join(os.path.dirname(__file__), "..", "data"))
TMP = tempfile.mkdtemp(prefix="tf-soak-")
SEED = int(os.environ.get("SOAK_SEED", "20240606"))
SPEED = float(os.environ.get("SOAK_SPEED", "36"))


def case_soak_10min() -> str:
    for f in ("Sample_Jump2.c3d", "Walking_Hybrid_1_2.c3d"):
        if not os.path.exists(os.path.join(DATA, f)):
            raise proc.Skip(f"{f} not in {DATA}")
    opts = soaklib.Opts(TAKEFILL, TAKEFILLD, DATA, TMP, minutes=10, seed=SEED, speed=SPEED)
    r = soaklib.run(opts, log=lambda s: print(s, flush=True))
    for line in r.lines:
        print("  " + line)
    if r.fails:
        more = f" (+{len(r.fails) - 15} more)" if len(r.fails) > 15 else ""
        raise AssertionError("; ".join(r.fails[:15]) + more)
    s = r.summary
    return (f"{s['stream_minutes']} min, {s['stream_frames']} frames, {s['disconnects']} "
            f"disconnects, {s['clients']} clients")


CASES = [("soak_10min", case_soak_10min)]

if __name__ == "__main__":
    proc.main(CASES, TMP, lambda: None, {"TAKEFILL": TAKEFILL, "TAKEFILLD": TAKEFILLD})
