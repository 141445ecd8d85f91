#!/usr/bin/env python3
"""make_seeds.py: writes the seed corpora of the protocol fuzz targets.

    tests/fuzz/corpus/frame/  FRAME_OF_DATA, BODYDEFS and PATCH payloads (fuzz_frame)
    tests/fuzz/corpus/tkfl/   TKFL streams with a split prefix (fuzz_tkfl)
    tests/fuzz/corpus/dgram/  SDK2 datagrams and bare small payloads (fuzz_dgram)

The bytes come from tests/integration/sdk2wire.py, the project's one Python encoder, which
is written from protocol.md independently of the C codec. Frames carry real marker values
from the TRC files in tests/data (walk_free_01.trc, walk_free_02.trc, and Res16bits.trc with
its blank gaps, which go out as XEMPTY). Standard library only; deterministic output.
Run from anywhere: python3 tests/fuzz/make_seeds.py
"""

from __future__ import annotations

import math
import os
import struct
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
TESTS = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(TESTS, "integration"))

import sdk2wire as w  # noqa: E402

DATA = os.path.join(TESTS, "data")
CORPUS = os.path.join(HERE, "corpus")
MAX_SEED = 20000


def read_trc(path: str) -> tuple[list[str], list[list]]:
    """Marker names and rows of [(x, y, z) or None]; blank or NaN fields are missing."""
    with open(path, encoding="latin-1", newline="") as fh:
        lines = [ln.rstrip("\r\n") for ln in fh]
    keys, vals = lines[1].split("\t"), lines[2].split("\t")
    meta = {k.strip(): v.strip() for k, v in zip(keys, vals)}
    n = int(meta["NumMarkers"])
    names = [c.strip() for c in lines[3].split("\t")[2::3] if c.strip()]
    names += [f"M{i + 1:03d}" for i in range(len(names), n)]
    rows = []
    for line in lines[5:]:
        if not line.strip():
            continue
        f = line.split("\t")
        f += [""] * (2 + 3 * n - len(f))
        row = []
        for m in range(n):
            cells = [c.strip() for c in f[2 + 3 * m:5 + 3 * m]]
            if any(c == "" for c in cells):
                row.append(None)
                continue
            xyz = tuple(float(c) for c in cells)
            row.append(None if any(math.isnan(v) for v in xyz) else xyz)
        rows.append(row)
    return names[:n], rows


class Writer:
    def __init__(self, sub: str):
        self.dir = os.path.join(CORPUS, sub)
        os.makedirs(self.dir, exist_ok=True)
        for old in os.listdir(self.dir):
            if old.endswith(".bin"):
                os.remove(os.path.join(self.dir, old))
        self.count = 0

    def put(self, name: str, data: bytes) -> None:
        if len(data) > MAX_SEED:
            raise SystemExit(f"seed {name} is {len(data)} bytes, over {MAX_SEED}")
        with open(os.path.join(self.dir, name + ".bin"), "wb") as fh:
            fh.write(data)
        self.count += 1


def flags_for(markers) -> list[int]:
    return [w.MF_MISSING if m is None else 0 for m in markers]


def frame_seeds(out: Writer, walk, walk2, res) -> dict:
    wn, wrows = walk
    w2n, w2rows = walk2
    rn, rrows = res
    seeds = {}
    gap_rows = [k for k, r in enumerate(rrows) if any(m is None for m in r)]

    # Plain frames from real data, the trailer with a delay and no tags.
    seeds["walk_k0"] = w.pack_frame(1, [("walk_free_01", wrows[0])], delay=0.004)
    seeds["walk_k40"] = w.pack_frame(41, [("walk_free_01", wrows[40])], delay=0.0035)
    for k in gap_rows[:3]:
        seeds[f"res16_gap_k{k}"] = w.pack_frame(k + 1, [("Res16bits", rrows[k])], delay=0.01)
    # Two bodies (two takes), with takefill's tags.
    bodies = [("walk_free_01", wrows[10]), ("walk_free_02", w2rows[10])]
    seeds["two_bodies_tags"] = w.pack_frame(
        11, bodies, delay=0.004, timecode=(1, 0, 0, 0, 11), host_ts=(123456789, 123999999),
        flags=[flags_for(b[1]) for b in bodies], source=(3, 11))
    k = gap_rows[0] if gap_rows else 0
    seeds["res16_flags_source"] = w.pack_frame(
        k + 1, [("Res16bits", rrows[k])], delay=0.0,
        flags=[[w.MF_MISSING if m is None else w.MF_SOLO for m in rrows[k]]], source=(1, k))
    # Every section and the SDK's own tags.
    segs = [[100.0 * s + 0.1, 0.5, -float(s), 10.5, 20.25, -30.125, 400.0 + s] for s in range(3)]
    body = ("walk_free_01", wrows[5][:12], segs, [12.5, -0.25])
    unident = [m for m in wrows[6][12:16] if m is not None]
    seeds["all_sections_sdk_tags"] = w.pack_frame(
        6, [body, ("Res16bits", rrows[5][:8])], unident=unident,
        analog=(2, 4, [c * 1000 + s * 10 for s in range(4) for c in range(2)]),
        forces=(1, 2, [p * 0.5 for p in range(14)]), delay=0.004, reserved=0,
        encoder=[[0.5, 1.0], [-0.25, -0.5]], recording=(1, 1, 6, "C:\\Captures\\walk.cap"),
        zoomfocus=[(100, 200), (101, 201)], timecode=(1, 1, 2, 3, 4))
    # Old hosts: no trailer at all; and an unknown tag a reader must skip.
    seeds["no_trailer"] = w.pack_frame(2, [("walk_free_01", wrows[1])], trailer=False)
    seeds["unknown_tag"] = w.pack_frame(3, [("walk_free_01", wrows[2][:5])], delay=0.004,
                                        tags=[(199, bytes(12)), (100, struct.pack("<5i", 1, 2, 3, 4, 5))])
    seeds["empty_frame"] = w.pack_frame(0, [], delay=0.0)
    # A few truncated frames: inside a marker, inside the trailer, inside a tag block.
    full = seeds["two_bodies_tags"]
    seeds["trunc_marker"] = full[:200]
    seeds["trunc_tag"] = full[:-7]
    seeds["trunc_trailer"] = seeds["walk_k0"][:-2]
    for name, data in seeds.items():
        out.put("frame_" + name, data)
    # BODYDEFS (the same fuzz target tries every decoder on every input).
    out.put("defs_walk", w.pack_bodydefs([("walk_free_01", wn)]))
    out.put("defs_res16", w.pack_bodydefs([("Res16bits", rn)]))
    out.put("defs_two_bodies_skeleton", w.pack_bodydefs(
        [("walk_free_01", wn[:20], [("Pelvis", -1), ("LThigh", 0), ("RThigh", 0)],
          ["LHipFlex", "RHipFlex"]), ("walk_free_02", w2n)], ["EMG1", "EMG2"], 1))
    out.put("defs_trunc", w.pack_bodydefs([("walk_free_01", wn)])[:150])
    # PATCH: a short gap filled from real values, and one marking points missing.
    pts = [(m, w.MF_SOLO) for m in (r[3] for r in wrows[20:28])]
    out.put("patch_fill", w.pack_patch(0, 3, 21, pts))
    out.put("patch_missing", w.pack_patch(1, 7, 100, [(None, w.MF_MISSING)] * 3))
    return seeds


def tkfl_seeds(out: Writer, frames: dict, walk) -> None:
    wn, _ = walk
    defs = w.pack_bodydefs([("walk_free_01", wn)])
    session = b"".join([
        w.pack_msg(w.HELLO_WORLD, w.pack_me("takefill", (1, 0, 0, 0)), 0),
        w.pack_msg(w.HERE_I_AM, w.pack_me("Cortex", (1, 7, 0, 0)), 0),
        w.pack_msg(w.BODYDEFS, defs, 1),
        w.pack_msg(w.SUBSCRIBE, w.pack_subscribe(1, 0), 1),
        w.pack_msg(w.FRAME_OF_DATA, frames["walk_k0"], 2),
        w.pack_msg(w.FRAME_OF_DATA, frames["walk_k40"], 3),
        w.pack_msg(w.HEARTBEAT, w.pack_heartbeat(987654321), 4),
        w.pack_msg(w.PATCH, w.pack_patch(0, 3, 21, [((1.0, 2.0, 3.0), w.MF_SOLO)]), 5),
        w.pack_msg(w.DEFS_CHANGED, w.pack_defs_changed(2, defs), 6),
        w.pack_msg(w.ERROR, w.pack_error(-1009, "payload larger than the receiver's limit"), 7),
    ])

    def with_cuts(cuts: list[int], stream: bytes) -> bytes:
        return bytes([len(cuts)]) + b"".join(struct.pack("<H", c) for c in cuts) + stream

    out.put("session_whole", with_cuts([], session))
    out.put("session_split_headers", with_cuts([3, 13, 1, 15, 16, 5, 200, 7], session))
    out.put("session_split_many", with_cuts([1] * 15, session))
    out.put("session_split_payloads", with_cuts([150, 300, 401, 999, 2, 640], session))
    out.put("empty_payloads", with_cuts([4, 4], b"".join(
        w.pack_msg(t, b"", s) for s, t in enumerate((w.REQUEST_BODYDEFS, w.REQUEST_FRAME, 0x0107)))))
    bad_magic = bytearray(session)
    bad_magic[len(w.pack_msg(w.HELLO_WORLD, w.pack_me("takefill", (1, 0, 0, 0)))) + 1] = ord("X")
    out.put("bad_magic_second", with_cuts([10, 130], bytes(bad_magic)))
    bad_version = bytearray(session)
    bad_version[4] = 2
    out.put("bad_version", with_cuts([5], bytes(bad_version)))
    out.put("too_large", with_cuts([8], w.pack_header(w.FRAME_OF_DATA, 5000, 1) + bytes(64)))
    out.put("partial_tail", with_cuts([20], session[:600]))
    out.put("http_request", with_cuts([], b"GET / HTTP/1.1\r\nHost: x\r\n\r\n"))


def dgram_seeds(out: Writer, frames: dict, walk) -> None:
    wn, _ = walk
    out.put("hello", w.pack_dgram(w.HELLO_WORLD, w.pack_me("ClientTest", (2, 0, 0, 0))))
    out.put("here_i_am", w.pack_dgram(w.HERE_I_AM, w.pack_me("Cortex", (1, 7, 0, 0))))
    out.put("are_you_there", w.pack_dgram(w.ARE_YOU_THERE, w.pack_me("x", (0, 0, 0, 0))))
    for cmd in ("GetContextFrameRate", "GetContextAnalogSampleRate", "GetUpAxis",
                "GetConversionToMillimeters", "GetFrameOfData=12", "LiveMode", "SetWhatever=1"):
        out.put("req_" + cmd.replace("=", "_"),
                w.pack_dgram(w.GENERAL_REQUEST, w.pack_general_request(cmd)))
    out.put("req_no_nul", w.pack_dgram(w.GENERAL_REQUEST, b"GetUpAxis"))
    out.put("comment", w.pack_dgram(w.COMMENT, b"hello from a test\0"))
    out.put("request_bodydefs", w.pack_dgram(w.REQUEST_BODYDEFS))
    out.put("bodydefs", w.pack_dgram(w.BODYDEFS, w.pack_bodydefs([("walk_free_01", wn)])))
    out.put("frame", w.pack_dgram(w.FRAME_OF_DATA, frames["walk_k0"]))
    out.put("push_base", w.pack_dgram(w.PUSH_BASEPOSITION, struct.pack("<4i", 0, 0, 0, 0)))
    out.put("nbytes_short", w.pack_dgram(w.HELLO_WORLD, w.pack_me("x"))[:-3])
    out.put("nbytes_long", w.pack_dgram(w.HELLO_WORLD, w.pack_me("x")) + b"\0\0")
    out.put("runt", b"\x0d\x00")
    out.put("bare_subscribe", w.pack_subscribe(0, 0))
    out.put("bare_error", w.pack_error(-1002, "count does not fit the bytes that remain"))


def main() -> int:
    walk = read_trc(os.path.join(DATA, "walk_free_01.trc"))
    walk2 = read_trc(os.path.join(DATA, "walk_free_02.trc"))
    res = read_trc(os.path.join(DATA, "Res16bits.trc"))
    if not any(m is None for r in res[1] for m in r):
        raise SystemExit("Res16bits.trc: expected blank gaps, found none")
    fw, tw, dw = Writer("frame"), Writer("tkfl"), Writer("dgram")
    frames = frame_seeds(fw, walk, walk2, res)
    # Every frame seed must decode with the Python decoder (the truncated ones must not).
    for name, data in frames.items():
        try:
            w.unpack_frame(data)
            ok = True
        except w.WireError:
            ok = False
        if ok == name.startswith("trunc"):
            raise SystemExit(f"seed {name}: unexpected decode result {ok}")
    tkfl_seeds(tw, frames, walk)
    dgram_seeds(dw, frames, walk)
    print(f"make_seeds: {fw.count} frame, {tw.count} tkfl, {dw.count} dgram seeds")
    return 0


if __name__ == "__main__":
    sys.exit(main())
