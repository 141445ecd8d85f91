#!/usr/bin/env python3
"""Integration test of `takefill fill` and `takefill eval` on real takes from $TF_TESTDATA
(and the tennis truth from $TF_SHARED_DATA when present). Takes are exchanged as TRC, read
back by takefile.read_trc (independent of the C reader). One line per case ("ok CASE (T s)",
"ok CASE # SKIP why" or "FAIL CASE: why"); exit 1 when any case fails."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET

sys.dont_write_bytecode = True  # no __pycache__ in the source tree
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import proc  # noqa: E402
import takefile as tk  # noqa: E402

TAKEFILL = os.environ.get("TAKEFILL", "")
DATA = os.environ.get("TF_TESTDATA", os.path.join(os.path.dirname(__file__), "..", "data"))
SHARED = os.environ.get("TF_SHARED_DATA",
                        os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data"))
TMP = tempfile.mkdtemp(prefix="tf-fill-eval-")


Skip = proc.Skip


def data(name: str) -> str:
    return os.path.join(DATA, name)


def tmp(name: str) -> str:
    return os.path.join(TMP, name)


def run(args: list[str], timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([TAKEFILL] + args, capture_output=True, text=True, timeout=timeout,
                          stdin=subprocess.DEVNULL)


def ok_run(args: list[str], timeout: float = 240) -> subprocess.CompletedProcess:
    p = run(args, timeout)
    assert p.returncode == 0, f"{args[:2]} exit {p.returncode}: {p.stderr.strip()[:400]}"
    return p


# ---------------------------------------------------------------- TRC
def blank_span(src: str, dst: str, marker: str, t1: int, t2: int) -> None:
    """Writes a copy of the TRC src with marker missing on rows t1..t2."""
    t = tk.read_trc(src)
    m = t.names.index(marker)
    for r in range(t1, t2 + 1):
        t.rows[r][m] = None
    tk.write_trc(dst, t.names, t.rows, t.rate, t.frames[0], t.units)


def dist(a, b) -> float:
    return math.sqrt(sum((x - y) ** 2 for x, y in zip(a, b)))


# ---------------------------------------------------------------- cases
def case_fill_real_gaps_tennis() -> None:
    """The tennis take with real NaN gaps: every interior gap filled, the rest unchanged,
    the report lists each gap; against the truth (shared data) the fill is close."""
    src = data("kinematics_tennis_serve_nan.c3d")
    ok_run(["convert", src, tmp("tennis_nan.trc")])
    ok_run(["fill", src, "--out", tmp("tennis_filled.trc"), "--method", "linear",
            "--report", tmp("tennis.json")])
    a, f = tk.read_trc(tmp("tennis_nan.trc")), tk.read_trc(tmp("tennis_filled.trc"))
    assert a.names == f.names and len(a.rows) == len(f.rows)
    want = []
    for m in range(len(a.names)):
        for t1, t2 in tk.interior_runs(a.rows, m):
            want.append((a.names[m], t1, t2))
    assert len(want) == 10, f"expected the 10 gaps of the data README, found {len(want)}"
    rep = json.load(open(tmp("tennis.json")))
    got = [(g["marker"], g["t1"], g["t2"]) for g in rep["gaps"]]
    assert got == want, f"report gaps {got} != {want}"
    for g in rep["gaps"]:
        assert g["status"] == "filled" and g["method"] == "linear", g
        assert g["frames"] == g["t2"] - g["t1"] + 1
        assert abs(g["seconds"] - g["frames"] / 50.0) < 1e-9
        for key in ("refs", "sigma", "axis", "tier", "delta_t", "corr_rate", "seam_jump",
                    "residual", "proxy_rmse", "why", "ms"):
            assert key in g, f"report gap lacks {key}"
    assert rep["filled"] == 10 and rep["failed"] == 0 and rep["skipped"] == 0
    gapset = {(a.names.index(n), r) for n, t1, t2 in want for r in range(t1, t2 + 1)}
    for r in range(len(a.rows)):
        for m in range(len(a.names)):
            if (m, r) in gapset:
                assert f.rows[r][m] is not None, f"row {r} marker {a.names[m]} still missing"
            elif a.rows[r][m] is None:
                assert f.rows[r][m] is None
            else:
                assert f.rows[r][m] == a.rows[r][m], f"row {r} marker {a.names[m]} changed"
    # A straight line between the end rows: the midpoint of a gap is the mean of its ends.
    n, t1, t2 = want[0]
    m = a.names.index(n)
    ends = [(x + y) / 2 for x, y in zip(a.rows[t1 - 1][m], a.rows[t2 + 1][m])]
    if (t2 - t1) % 2 == 0:
        mid = f.at((t1 + t2) // 2, m)
        assert dist(mid, ends) < 1e-5, (mid, ends)
    truth_path = os.path.join(SHARED, "kineticstoolkit", "kinematics_tennis_serve.c3d")
    if os.path.exists(truth_path):
        ok_run(["convert", truth_path, tmp("tennis_truth.trc")])
        t = tk.read_trc(tmp("tennis_truth.trc"))
        errs = [dist(f.rows[r][m], t.rows[r][m]) for (m, r) in gapset]
        rmse_mm = 1000 * math.sqrt(sum(e * e for e in errs) / len(errs))
        # The gaps are 0.08 .. 0.84 s of a serve: a line is crude but within 20 cm.
        assert 0 < rmse_mm < 200, f"linear fill RMSE {rmse_mm:.1f} mm against the truth"


def case_fill_auto_tennis_no_solo() -> None:
    """The default method (auto) without a solo take on the tennis gaps: every gap filled
    from the take itself, and against the truth far better than a straight line (measured:
    about 13 mm against 75 mm pooled over the 10 gaps)."""
    src = data("kinematics_tennis_serve_nan.c3d")
    ok_run(["fill", src, "--out", tmp("tennis_auto.trc"), "--report", tmp("tennis_auto.json")])
    rep = json.load(open(tmp("tennis_auto.json")))
    assert rep["method"] == "auto" and rep["solo"] is None
    assert len(rep["gaps"]) == 10 and rep["filled"] == 10, rep["failed"]
    for g in rep["gaps"]:
        assert g["requested"] == "auto" and g["method"] in ("linear", "spline", "rigid", "pca")
        assert g["why"], g
    truth_path = os.path.join(SHARED, "kineticstoolkit", "kinematics_tennis_serve.c3d")
    if not os.path.exists(truth_path):
        raise Skip("no truth in the shared data for the accuracy part")
    ok_run(["convert", truth_path, tmp("tennis_truth.trc")])
    ok_run(["fill", src, "--out", tmp("tennis_lin.trc"), "--method", "linear"])
    t = tk.read_trc(tmp("tennis_truth.trc"))
    f, lin = tk.read_trc(tmp("tennis_auto.trc")), tk.read_trc(tmp("tennis_lin.trc"))
    ea, el = [], []
    for g in rep["gaps"]:
        m = t.names.index(g["marker"])
        for r in range(g["t1"], g["t2"] + 1):
            ea.append(dist(f.rows[r][m], t.rows[r][m]))
            el.append(dist(lin.rows[r][m], t.rows[r][m]))
    ra = 1000 * math.sqrt(sum(e * e for e in ea) / len(ea))
    rl = 1000 * math.sqrt(sum(e * e for e in el) / len(el))
    assert ra < 40 and ra < 0.5 * rl, f"auto {ra:.1f} mm, linear {rl:.1f} mm"


def case_fill_solo_walk() -> None:
    """walk_free_01 with R.Acromium blanked over 0.5 s, filled from walk_free_02 by solo
    and by auto: close to the truth (reference median 4 mm; bound 30 mm)."""
    blank_span(data("walk_free_01.trc"), tmp("walk_gap.trc"), "R.Acromium", 20, 49)
    truth = tk.read_trc(data("walk_free_01.trc"))
    m = truth.names.index("R.Acromium")
    for method in ("solo", "auto"):
        out = tmp(f"walk_{method}.trc")
        ok_run(["fill", tmp("walk_gap.trc"), "--solo", data("walk_free_02.trc"), "--out", out,
                "--method", method, "--report", tmp(f"walk_{method}.json")])
        rep = json.load(open(tmp(f"walk_{method}.json")))
        gaps = rep["gaps"]
        assert len(gaps) == 1 and gaps[0]["marker"] == "R.Acromium", gaps
        assert (gaps[0]["t1"], gaps[0]["t2"], gaps[0]["frames"]) == (20, 49, 30)
        if gaps[0]["status"] != "filled":
            raise AssertionError(f"{method}: gap not filled: {gaps[0].get('why')}")
        f = tk.read_trc(out)
        errs = [dist(f.rows[r][m], truth.rows[r][m]) for r in range(20, 50)]
        rmse = math.sqrt(sum(e * e for e in errs) / len(errs))
        assert rmse < 30, f"{method}: RMSE {rmse:.1f} mm"
        if method == "solo":
            assert gaps[0]["method"] == "solo" and len(gaps[0]["refs"]) >= 1, gaps[0]
        else:
            assert gaps[0]["method"] in ("linear", "spline", "rigid", "pca", "paper", "solo")


def case_fill_options() -> None:
    """--max-gap skips longer gaps (reported), --markers limits the markers."""
    src = data("kinematics_tennis_serve_nan.c3d")
    ok_run(["fill", src, "--out", tmp("t2.trc"), "--method", "spline", "--max-gap", "0.3",
            "--report", tmp("t2.json")])
    rep = json.load(open(tmp("t2.json")))
    for g in rep["gaps"]:
        assert (g["status"] == "skipped") == (g["seconds"] > 0.3), g
    assert rep["skipped"] > 0 and rep["filled"] > 0
    f = tk.read_trc(tmp("t2.trc"))
    for g in rep["gaps"]:
        m = f.names.index(g["marker"])
        assert (f.rows[g["t1"]][m] is None) == (g["status"] == "skipped")
    ok_run(["fill", src, "--out", tmp("t3.trc"), "--method", "linear", "--markers", "RFHD",
            "--report", tmp("t3.json")])
    rep = json.load(open(tmp("t3.json")))
    assert rep["gaps"] == [] or all(g["marker"] == "RFHD" for g in rep["gaps"])


def case_eval_table_json_plot() -> None:
    """eval on walk_free_01 vs walk_free_02: a table, valid JSON with the keys, an SVG."""
    base = ["eval", data("walk_free_01.trc"), "--solo", data("walk_free_02.trc"),
            "--marker", "R.Acromium", "--gap", "0.25,0.5", "--trials", "4"]
    p = ok_run(base + ["--methods", "linear,spline,solo", "--plot", tmp("fig12.svg")])
    out = p.stdout
    assert "gap 0.25 s (15 frames)" in out and "gap 0.5 s (30 frames)" in out, out
    for meth in ("linear", "spline", "solo"):
        rows = [ln for ln in out.splitlines() if ln.strip().startswith(meth + " ")]
        assert len(rows) == 2, f"{meth}: {rows}"
        assert int(rows[0].split()[1]) == 4, rows[0]
    p = ok_run(base + ["--methods", "linear,spline,solo", "--json"])
    doc = json.loads(p.stdout)
    res = doc["results"]
    assert len(res) == 6
    for r in res:
        for key in ("method", "gap_s", "trials", "failed", "rmse_mm", "max_mm", "ms"):
            assert key in r, f"result lacks {key}"
        assert r["trials"] == 4 and r["failed"] <= r["trials"]
    lin = {r["gap_s"]: r for r in res if r["method"] == "linear"}
    assert lin[0.25]["failed"] == 0 and 0 < lin[0.25]["rmse_mm"] <= lin[0.25]["max_mm"]
    # Longer gaps are harder for a straight line on the same spans' marker.
    assert lin[0.5]["rmse_mm"] > lin[0.25]["rmse_mm"] * 0.8
    root = ET.parse(tmp("fig12.svg")).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    assert root.tag == ns + "svg"
    lines = root.findall(".//" + ns + "polyline")
    texts = " ".join(t.text or "" for t in root.iter(ns + "text"))
    assert len(lines) >= 3, f"{len(lines)} polylines"
    for word in ("truth", "paper", "auto", "x (mm)", "y (mm)", "z (mm)", "time (s)"):
        assert word in texts, f"plot lacks '{word}'"
    # Same seed, same spans, same numbers (ms aside).
    p2 = ok_run(base + ["--methods", "linear,spline,solo", "--json"])
    res2 = json.loads(p2.stdout)["results"]
    assert [r["rmse_mm"] for r in res] == [r["rmse_mm"] for r in res2]


def case_eval_cluster_and_tables() -> None:
    """--cluster hides neighbours too (fewer spans never more); --paper-tables prints both."""
    p = ok_run(["eval", data("walk_free_01.trc"), "--solo", data("walk_free_03.trc"),
                "--marker", "Top.Head", "--gap", "0.5", "--trials", "3", "--cluster", "3",
                "--methods", "linear,rigid", "--paper-tables"])
    assert "cluster" in p.stdout
    assert "Table 1" in p.stdout and "Table 2" in p.stdout, p.stdout
    for b in ("201-300", "301-500", "high", "low"):
        assert b in p.stdout, b


def case_bad_arguments() -> None:
    """Bad usage exits 2 with a message on stderr."""
    w1, w2 = data("walk_free_01.trc"), data("walk_free_02.trc")
    bad = [
        ["eval", w1, "--solo", w2, "--gap", "1"],                          # no --marker
        ["eval", w1, "--solo", w2, "--marker", "R.Acromium"],               # no --gap
        ["eval", w1, "--solo", w2, "--marker", "R.Acromium", "--gap", "x"],
        ["eval", w1, "--solo", w2, "--marker", "R.Acromium", "--gap", "1,,2"],
        ["eval", w1, "--solo", w2, "--marker", "Nope", "--gap", "1"],
        ["eval", w1, "--marker", "R.Acromium", "--gap", "1", "--methods", "paper"],
        ["eval", w1, "--solo", w2, "--marker", "R.Acromium", "--gap", "1", "--methods", "magic"],
        ["eval", w1, "--solo", w2, "--marker", "R.Acromium", "--gap", "1", "--trials", "0"],
        ["eval", w1, "--solo", w2, "--marker", "R.Acromium", "--gap", "1", "--bogus"],
        ["fill", w1, "--solo", w2],                                         # no --out
        ["fill", w1, "--out", tmp("x.trc"), "--method", "solo"],            # needs --solo
        ["fill", w1, "--out", tmp("x.trc"), "--method", "nosuch"],
        ["fill", w1, "--out", tmp("x.trc"), "--max-gap", "-1"],
        ["fill", w1, "--out", tmp("x.trc"), "--markers", "Nope"],
        ["fill", "--out", tmp("x.trc")],
        ["bench", "match", "--runs", "0"],
    ]
    for args in bad:
        p = run(args)
        assert p.returncode == 2, f"{args}: exit {p.returncode}, stderr {p.stderr[:200]}"
        assert p.stderr.strip(), f"{args}: no message"
    p = run(["fill", "/nonexistent.trc", "--out", tmp("x.trc")])
    assert p.returncode == 1 and "nonexistent" in p.stderr
    for args in (["fill", "--help"], ["eval", "--help"], ["bench", "match", "--help"]):
        p = run(args)
        assert p.returncode == 0 and "usage" in p.stdout, args


CASES = [(fn.__name__[5:], fn) for fn in (
    case_fill_real_gaps_tennis, case_fill_auto_tennis_no_solo, case_fill_solo_walk,
    case_fill_options, case_eval_table_json_plot, case_eval_cluster_and_tables,
    case_bad_arguments)]


if __name__ == "__main__":
    proc.main(CASES, TMP, lambda: None, {"TAKEFILL": TAKEFILL})
