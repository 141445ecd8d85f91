"""takefile: a small TRC reader and writer for the integration tests and tools/demo, written
here independently of core/trc.c so the tests check the C writer against a second reader.

    read_trc(path) -> Trc with .names (marker labels), .frames (frame numbers), .rate,
        .units, .rows ([frame][marker] -> (x, y, z) as float32 values, or None if missing)
    write_trc(path, names, rows, rate, first_frame=1, units="mm") writes a TRC (tab separated,
        blank fields for a missing marker) that `takefill` reads
    interior_runs(rows, m) -> [(t1, t2)] the missing runs of marker m with a visible row on
        each side (the gaps a fill must fill)
    missing_runs(rows, m) -> [(t1, t2)] every missing run of marker m

Standard library only."""

from __future__ import annotations

import struct


def f32(v: float) -> float:
    """v rounded to the nearest float32, the way the C reader stores it."""
    return struct.unpack("<f", struct.pack("<f", v))[0]


class Trc:
    def __init__(self, names, frames, rows, rate, units):
        self.names: list[str] = names
        self.frames: list[int] = frames
        self.rows: list[list] = rows
        self.rate: float = rate
        self.units: str = units

    def marker(self, name: str) -> int:
        """The index of the marker labelled name (or ending in ":name")."""
        for i, n in enumerate(self.names):
            if n == name or n.endswith(":" + name):
                return i
        raise KeyError(f"no marker {name!r} in the take ({len(self.names)} markers)")


def read_trc(path: str) -> Trc:
    with open(path, encoding="latin-1") as f:
        lines = f.read().replace("\r", "").split("\n")
    if len(lines) < 5:
        raise ValueError(f"{path}: {len(lines)} lines, not a TRC")
    keys = [k.strip() for k in lines[1].split("\t")]
    vals = [v.strip() for v in lines[2].split("\t")]
    hdr = dict(zip(keys, vals))
    nm = int(hdr["NumMarkers"])
    rate = float(hdr.get("DataRate") or hdr.get("CameraRate") or 0)
    labels = [x.strip() for x in lines[3].split("\t")[2::3]][:nm]
    frames, rows = [], []
    for ln, line in enumerate(lines[5:], start=6):
        if not line.strip():
            continue
        fields = line.split("\t")
        try:
            frames.append(int(fields[0]))
        except ValueError:
            raise ValueError(f"{path}:{ln}: frame number {fields[0]!r}") from None
        v = fields[2:2 + 3 * nm] + [""] * (3 * nm)
        row = []
        for i in range(nm):
            t = [x.strip() for x in v[3 * i:3 * i + 3]]
            row.append(None if any(x == "" or x.lower() == "nan" for x in t)
                       else tuple(f32(float(x)) for x in t))
        rows.append(row)
    return Trc(labels, frames, rows, rate, hdr.get("Units", "mm"))


def _num(v: float) -> str:
    # repr of the float32 value as a double: enough digits to read back the same float32.
    return repr(float(v))


def write_trc(path: str, names: list[str], rows: list[list], rate: float, first_frame: int = 1,
              units: str = "mm") -> None:
    n = len(names)
    with open(path, "w", encoding="latin-1", newline="") as f:
        f.write(f"PathFileType\t4\t(X/Y/Z)\t{path.rsplit('/', 1)[-1]}\r\n")
        f.write("DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\t"
                "OrigDataStartFrame\tOrigNumFrames\r\n")
        f.write(f"{rate:.2f}\t{rate:.2f}\t{len(rows)}\t{n}\t{units}\t{rate:.2f}\t{first_frame}\t"
                f"{len(rows)}\r\n")
        f.write("Frame#\tTime\t" + "\t\t\t".join(names) + "\t\t\r\n")
        f.write("\t\t" + "\t".join(f"X{i}\tY{i}\tZ{i}" for i in range(1, n + 1)) + "\r\n\r\n")
        for i, row in enumerate(rows):
            out = [str(first_frame + i), f"{i / rate:.6f}"]
            for m in row:
                out += ["", "", ""] if m is None else [_num(c) for c in m]
            f.write("\t".join(out) + "\r\n")


def missing_runs(rows: list[list], m: int) -> list[tuple[int, int]]:
    runs, start = [], None
    for t, row in enumerate(rows):
        if row[m] is None:
            if start is None:
                start = t
        elif start is not None:
            runs.append((start, t - 1))
            start = None
    if start is not None:
        runs.append((start, len(rows) - 1))
    return runs


def interior_runs(rows: list[list], m: int) -> list[tuple[int, int]]:
    return [(a, b) for a, b in missing_runs(rows, m) if a > 0 and b < len(rows) - 1]
