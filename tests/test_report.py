"""miniapp-report: runs, repeats, slowest rank, median over runs, the files it
writes, bad input, and one real mpiexec run end to end."""

from __future__ import annotations

import csv
import math
import statistics
import subprocess
import sys
from pathlib import Path

import pytest

from miniapp import report as R
from miniapp import timing
from miniapp.registry import FRAME_PHASES, SETUP_PHASES, SHADOW_PHASES
from miniapp.drivers.report import main
from miniapp.timing import append_csv

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent

# Known numbers.  Rank weights make rank 1 the slowest (and not the last);
# the repeats' factors 1, 3, 2 make the median over runs factor 2.
WEIGHT = [1.0, 5.0, 2.0, 3.0]
FACTOR = [1.0, 3.0, 2.0]
BASE = {"load": 0.01, "build": 0.02, "shadow.local": 0.1, "shadow.exchange": 0.003,
        "shadow.global": 0.05, "render": 0.2, "composite": 0.04, "write": 0.001}
FRAME0_RENDER = 10.0          # frame 0's render is 10x: only later frames count
FRAMES = 2


def run_params(res, ranks, exchange):
    return {"dataset": "synth.h5", "dims": "32x32x32", "shadow_resolution": f"{res}x{res}x{res}",
            "ranks": ranks, "blocks": {1: "1x1x1", 2: "2x1x1", 4: "2x2x1"}[ranks], "device": "test device",
            "shading": "shadow", "exchange": exchange if ranks > 1 else "",
            "traversal": "exit-faces" if ranks > 1 else "", "width": 16, "height": 16}


def run_rows(ranks, k, res, frames=FRAMES):
    """The rows of one run, in the pipeline's order (rank by rank)."""
    f = FACTOR[k]
    rows = []
    for r in range(ranks):
        w = WEIGHT[r] * f
        rows.append(dict(rank=r, frame=0, phase="load", seconds=BASE["load"] * w))
        rows.append(dict(rank=r, frame=0, phase="build", seconds=BASE["build"] * w))
        rows.append(dict(rank=r, frame=0, phase="shadow.local", seconds=BASE["shadow.local"] * w * res))
        if ranks > 1:
            rows.append(dict(rank=r, frame=0, phase="shadow.exchange", seconds=BASE["shadow.exchange"] * w,
                             wait_seconds=0.01 * r * f, bytes_sent=1000 * (r + 1) * res,
                             bytes_recv=500 * (r + 1)))
            rows.append(dict(rank=r, frame=0, phase="shadow.global", seconds=BASE["shadow.global"] * w))
        else:
            rows.append(dict(rank=r, frame=0, phase="shadow.exchange", seconds=0.0))
            rows.append(dict(rank=r, frame=0, phase="shadow.global", seconds=0.0))
        for fr in range(frames):
            rw = BASE["render"] * w * (FRAME0_RENDER if fr == 0 else 1.0)
            rows.append(dict(rank=r, frame=fr, phase="render", seconds=rw, wait_seconds=0.003))
            rows.append(dict(rank=r, frame=fr, phase="composite", seconds=BASE["composite"] * w,
                             wait_seconds=0.002, bytes_sent=64, bytes_recv=64))
            rows.append(dict(rank=r, frame=fr, phase="write", seconds=BASE["write"] * w))
            rows.append(dict(rank=r, frame=fr, phase="total", seconds=(1.0 + fr) * w, wait_seconds=0.5))
    for row in rows:
        for c in ("wait_seconds", "bytes_sent", "bytes_recv"):
            row.setdefault(c, 0)
    return rows


CONFIGS = [(res, P, x) for res in (8, 16) for P in (1, 2, 4)
           for x in (("allreduce", "allgather") if P > 1 else ("allreduce",))]
BACK_TO_BACK = (8, 2, "allreduce")    # its three repeats are appended one after another


@pytest.fixture
def synth(tmp_path):
    path = tmp_path / "t.csv"
    for res, P, x in CONFIGS:          # first: the repeats of one configuration back to back
        if (res, P, x) == BACK_TO_BACK:
            for k in range(3):
                append_csv(path, run_params(res, P, x), run_rows(P, k, res))
    for k in range(3):                 # then: as sweep.sh passes, one run per configuration
        for res, P, x in CONFIGS:
            if (res, P, x) != BACK_TO_BACK:
                append_csv(path, run_params(res, P, x), run_rows(P, k, res))
    return path


def find(rows, res, P, x):
    x = x if P > 1 else ""
    (row,) = [r for r in rows if r["resolution"] == f"{res}x{res}x{res}" and r["ranks"] == P
              and r["exchange"] == x]
    return row


def test_runs_and_repeats(synth):
    runs = R.load_timings([synth])
    assert len(runs) == 3 * len(CONFIGS)
    groups = R.group_runs(runs)
    assert len(groups) == len(CONFIGS)
    assert all(len(g) == 3 for g in groups.values())
    assert all(r.frames == [0, 1] and r.steady_frames == [1] for r in runs)
    # the back-to-back repeats are three runs, each with its own ranks' rows
    params = run_params(*BACK_TO_BACK)    # columns it lacks (composite, radix): their defaults
    b2b = [r for r in runs if r.key == tuple(params.get(c, R.timing.COLUMNS[c].default)
                                             for c in R.RUN_COLUMNS)]
    assert [r.slowest("shadow.local") for r in b2b] == pytest.approx(
        [BASE["shadow.local"] * 5 * 8 * f for f in FACTOR])
    # two files: the same configurations again are more repeats of them
    assert len(R.group_runs(R.load_timings([synth, synth]))[b2b[0].config_key]) == 6


def test_runs_of_another_frame_count_are_another_row(tmp_path):
    """Runs of one configuration with --frames 2 and 4 are two rows, each
    with its frame count: as repeats of one row its `frames` was their
    median, 3, a count no run had."""
    path = tmp_path / "t.csv"
    for k, frames in ((0, 2), (1, 4), (2, 4)):
        append_csv(path, run_params(8, 1, "allreduce"), run_rows(1, k, 8, frames))
    rows = R.summarize(R.load_timings([path]))
    assert sorted((r["frames"], r["runs"]) for r in rows) == [(2, 1), (4, 2)]
    md = R.summary_markdown(rows)              # and summary.md tells the two rows apart
    lines = md.splitlines()
    table = [ln for ln in lines if ln.startswith("| synth.h5")]
    assert len(table) == 2 and table[0] != table[1] and "| frames |" in md, md
    composite = [ln for ln in lines[lines.index(next(x for x in lines if "| method |" in x)):]
                 if ln.startswith("| ") and "---" not in ln][1:]
    assert [ln.split(" | ")[0] for ln in composite] == ["| 2", "| 4"], md


@pytest.mark.parametrize("res,P,x", CONFIGS)
def test_summarize_slowest_rank_median_of_runs(synth, res, P, x):
    rows = R.summarize(R.load_timings([synth]))
    assert len(rows) == len(CONFIGS)
    row = find(rows, res, P, x)
    wmax = max(WEIGHT[:P])
    med = 2.0                                           # median of FACTOR
    assert row["runs"] == 3 and row["frames"] == FRAMES
    assert row["shadow.local_s"] == pytest.approx(BASE["shadow.local"] * wmax * med * res)
    assert row["load_s"] == pytest.approx(BASE["load"] * wmax * med)
    assert row["render_s"] == pytest.approx(BASE["render"] * wmax * med)      # frame 1, not frame 0
    assert row["composite_s"] == pytest.approx(BASE["composite"] * wmax * med)
    assert row["frame0_s"] == pytest.approx(1.0 * wmax * med + 0.5)          # elapsed: + wait
    assert row["frame_s"] == pytest.approx(2.0 * wmax * med + 0.5)
    # render and composite, each with its waits (0.003 + 0.002)
    assert row["render_composite_s"] == pytest.approx((BASE["render"] + BASE["composite"]) * wmax * med
                                                      + 0.005)
    if P == 1:
        assert row["shadow.exchange_s"] == 0 and row["shadow.global_s"] == 0
        assert math.isnan(row["exchange_bytes_sent_max"]) and math.isnan(row["paper_N"])
        assert row["shadow_s"] == pytest.approx(row["shadow.local_s"])
    else:
        assert row["shadow.global_s"] == pytest.approx(BASE["shadow.global"] * wmax * med)
        assert row["shadow_s"] == pytest.approx(
            (BASE["shadow.local"] * res + BASE["shadow.exchange"] + BASE["shadow.global"]) * wmax * med)
        sent = [1000 * (r + 1) * res for r in range(P)]
        assert row["exchange_bytes_sent_max"] == max(sent)
        assert row["exchange_bytes_sent_median"] == pytest.approx(sorted(sent)[P // 2] if P % 2
                                                                  else sum(sorted(sent)[P // 2 - 1:P // 2 + 1]) / 2)
        assert row["paper_N"] == 6 * res * res
        assert row["paper_values_bytes"] == 24 * res * res
        assert row["paper_values_positions_bytes"] == 96 * res * res
        assert row["wait_shadow.exchange_s"] == pytest.approx(0.01 * (P - 1) * med)
        w = WEIGHT[:P]
        assert row["imbalance_shadow.local"] == pytest.approx(max(w) / statistics.median(w))
    assert row["imbalance_render"] == pytest.approx(max(WEIGHT[:P]) / statistics.median(WEIGHT[:P]))


def test_summary_order_and_csv_roundtrip(synth, tmp_path):
    rows = R.summarize(R.load_timings([synth]))
    keys = [(r["resolution"], r["ranks"], r["exchange"]) for r in rows]
    assert keys[:5] == [("8x8x8", 1, ""), ("8x8x8", 2, "allreduce"), ("8x8x8", 2, "allgather"),
                        ("8x8x8", 4, "allreduce"), ("8x8x8", 4, "allgather")]
    p = R.write_summary_csv(rows, tmp_path / "s.csv")
    back = R.read_summary_csv(p)
    assert len(back) == len(rows)
    assert list(back[0]) == list(R.SUMMARY_COLUMNS)
    for a, b in zip(rows, back):
        assert b["shadow.local_s"] == pytest.approx(a["shadow.local_s"])
        assert b["ranks"] == a["ranks"] and b["exchange"] == a["exchange"]
    md = R.summary_markdown(rows, "Synthetic")
    assert md.startswith("# Synthetic") and md.count("| synth.h5 |") == len(rows)


def test_paper_N():
    assert R.paper_face_values("64x64x64") == 2 * 3 * 64 * 64
    assert R.paper_face_values((4, 5, 6)) == 2 * (20 + 30 + 24)
    assert R.parse_resolution("16") == (16, 16, 16)
    with pytest.raises(R.ReportError):
        R.parse_resolution("8x8")


def test_driver_writes_files(synth, tmp_path, capsys):
    out = tmp_path / "out"
    assert main([str(synth), "-o", str(out), "--title", "Synthetic", "--resolution", "16"]) == 0
    for name in R.REPORT_FILES:
        f = out / name
        assert f.is_file() and f.stat().st_size > 0, name
        if name.endswith(".png"):
            assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.glob(".*.tmp"))                   # atomic: no temporary left
    with open(out / "summary.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == len(CONFIGS)
    assert capsys.readouterr().out.count("miniapp-report: wrote") == len(R.REPORT_FILES)


def _one_line_error(capsys, argv, *needles):
    assert main(argv) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("miniapp-report: error:")
    for n in needles:
        assert n in err, err
    return err


def test_bad_input(tmp_path, capsys, synth):
    out = str(tmp_path / "o")
    _one_line_error(capsys, [str(tmp_path / "absent.csv"), "-o", out], "absent.csv", "no such file")
    other = tmp_path / "other.csv"
    other.write_text("shading,shadow_resolution,rmse\nshadow,8x8x8,0.1\n")
    _one_line_error(capsys, [str(other), "-o", out], "other.csv", "not a miniapp-render --timings CSV")
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    _one_line_error(capsys, [str(empty), "-o", out], "empty.csv", "empty")
    header = tmp_path / "header.csv"
    header.write_text(synth.read_text().splitlines()[0] + "\n")
    _one_line_error(capsys, [str(header), "-o", out], "header.csv", "no timing rows")
    broken = tmp_path / "broken.csv"
    with open(synth, newline="") as f:
        rows = list(csv.reader(f))
    rows[1][rows[0].index("ranks")] = "one"
    with open(broken, "w", newline="") as f:
        csv.writer(f).writerows(rows[:2])
    _one_line_error(capsys, [str(broken), "-o", out], "broken.csv:2")
    partial = tmp_path / "partial.csv"                   # a 2-rank run without rank 1's rows
    append_csv(partial, run_params(8, 2, "allgather"), [r for r in run_rows(2, 0, 8) if r["rank"] == 0])
    _one_line_error(capsys, [str(partial), "-o", out], "incomplete run")
    _one_line_error(capsys, [str(tmp_path), "-o", out], "directory")
    _one_line_error(capsys, [str(synth), "-o", out, "--resolution", "32"], "no runs at shadow resolution 32x32x32")
    assert not Path(out).exists() or not list(Path(out).glob("*.png"))
    assert main([]) == 1                                  # usage error
    capsys.readouterr()


# ---------------------------------------------------------------------------
# A record that grows: a column added later (here samples per pixel, `spp`,
# default 1) must not make appending to an older file fail, and the report
# reads old, new and merged files.

SPP = timing.Column("run", int, "samples per pixel (a column of the future)", default="1")


def _header_and_rows(path):
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        return r.fieldnames, list(r)


def test_rows_cover_the_registry_phases():
    # The synthetic runs are the pipeline's phases, named as the registry does.
    assert {r["phase"] for r in run_rows(2, 0, 8)} == {*SETUP_PHASES, *FRAME_PHASES}
    assert set(SHADOW_PHASES) <= set(SETUP_PHASES) and timing.PHASES[-1] == "total"


def test_append_new_column_to_old_csv_merges(tmp_path, monkeypatch):
    path = tmp_path / "t.csv"
    append_csv(path, run_params(8, 2, "allreduce"), run_rows(2, 0, 8))       # an old file
    old_header, old_rows = _header_and_rows(path)
    assert old_header == list(timing.COLUMNS)
    monkeypatch.setitem(timing.COLUMNS, "spp", SPP)                   # the code grows
    append_csv(path, {**run_params(8, 2, "allreduce"), "spp": 3}, run_rows(2, 1, 8))
    header, rows = _header_and_rows(path)
    assert header == old_header + ["spp"]                                 # old order, then new
    assert len(rows) == 2 * len(old_rows)
    assert [r["spp"] for r in rows] == [""] * len(old_rows) + ["3"] * len(old_rows)
    assert rows[:len(old_rows)] == [{**r, "spp": ""} for r in old_rows]   # old rows kept
    assert not list(tmp_path.glob(".*.tmp"))                                 # atomic
    # The report reads both: the old rows as spp 1, the new as 3: two configurations.
    runs = R.read_runs(path)
    assert [r.params["spp"] for r in runs] == [1, 3]
    assert len(R.group_runs(runs)) == 2
    assert runs[1].slowest("shadow.local") == pytest.approx(BASE["shadow.local"] * 5 * 3 * 8)
    assert len(R.summarize(runs)) == 2
    # Appending an old-style run (no `spp`) again: no rewrite needed, the cell is empty.
    append_csv(path, run_params(8, 2, "allreduce"), run_rows(2, 2, 8))
    header2, rows2 = _header_and_rows(path)
    assert header2 == header and [r["spp"] for r in rows2[len(rows):]] == [""] * len(old_rows)
    assert [r.params["spp"] for r in R.read_runs(path)] == [1, 3, 1]


def _append_many(path, rank, n):
    for k in range(n):
        append_csv(path, run_params(8, 1, ""), [{"rank": rank, "frame": k, "phase": "render",
                                                 "seconds": 0.001 * k}])


def test_concurrent_appends_keep_every_row(tmp_path):
    """Batch jobs appending to one CSV at once: each append rewrites the file
    and replaces it, so without the lock most rows are lost (131 of 400 kept
    in the review that found it; atomic.locked)."""
    import multiprocessing as mp
    path, n = tmp_path / "t.csv", 60
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_append_many, args=(path, r, n)) for r in range(4)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert all(p.exitcode == 0 for p in procs)
    header, rows = _header_and_rows(path)
    assert header == list(timing.COLUMNS)
    assert sorted((int(r["rank"]), int(r["frame"])) for r in rows) == \
        [(r, k) for r in range(4) for k in range(n)]
    assert not list(tmp_path.glob(".*.tmp"))


def test_appends_keep_the_old_bytes_and_are_all_or_nothing(tmp_path, monkeypatch):
    """A run whose columns the CSV has is added after the old bytes as they
    are (no parse and rewrite of a study's millions of rows); one with a new
    column rewrites it with the header widened; an append that fails half
    way (a writer killed) leaves the file as it was and no temporary file,
    so no reader or done check sees half a run."""
    from miniapp import atomic
    path = tmp_path / "t.csv"
    params = run_params(8, 1, "allreduce")
    n = len(run_rows(1, 0, 8))
    append_csv(path, params, run_rows(1, 0, 8))
    before = path.read_bytes()
    append_csv(path, params, run_rows(1, 1, 8))
    assert path.read_bytes().startswith(before)
    header, rows = _header_and_rows(path)
    assert len(rows) == 2 * n
    append_csv(path, {**params, "site_note": "x"}, run_rows(1, 2, 8))     # a new column
    header, rows = _header_and_rows(path)
    assert header[-1] == "site_note" and [r["site_note"] for r in rows].count("x") == n
    whole = path.read_bytes()
    real = atomic.shutil.copyfileobj

    def dies(src, dst, length=0):
        real(src, dst, length)
        dst.write(b"0,0,lo")
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(atomic.shutil, "copyfileobj", dies)
    with pytest.raises(KeyboardInterrupt):
        append_csv(path, {**params, "site_note": "y"}, run_rows(1, 0, 8))
    assert path.read_bytes() == whole
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.csv", "t.csv.lock"]
    monkeypatch.undo()
    stale = tmp_path / ".t.csv.abc123.tmp"      # a killed writer's copy (SIGKILL: no cleanup)
    stale.write_bytes(whole)
    append_csv(path, {**params, "site_note": "y"}, run_rows(1, 0, 8))
    assert not stale.exists() and len(_header_and_rows(path)[1]) == 4 * n
    bare = tmp_path / "bare.csv"                # a header alone, no line end: ended
    bare.write_text(",".join(header))
    append_csv(bare, {**params, "site_note": "z"}, run_rows(1, 0, 8))
    assert _header_and_rows(bare)[0] == header
    assert len(_header_and_rows(bare)[1]) == n


def test_phase_books_collective_waits_apart(monkeypatch):
    """A phase's time in timing.waiting() (pipeline.agree's allgather, the
    field statistics' allreduces) is its wait_seconds, the rest its seconds;
    a wait the phase sets itself (the composite's) is kept and added to."""
    clock = [100.0]
    monkeypatch.setattr(timing.time, "perf_counter", lambda: clock[0])
    t = timing.PhaseTimer(1)
    with t.phase("build") as rec:
        clock[0] += 0.25                     # own work
        with timing.waiting():
            clock[0] += 1.5                  # the slowest rank's build
        clock[0] += 0.125
    with t.phase("composite") as rec2:
        clock[0] += 0.5
        rec2.wait_seconds = 0.0625           # the compositor's own measure
        with timing.waiting():
            clock[0] += 0.25
    assert (rec.seconds, rec.wait_seconds) == (0.375, 1.5)
    assert (rec2.seconds, rec2.wait_seconds) == (0.4375, 0.3125)


def test_agree_and_field_stats_wait_in_their_collectives(monkeypatch):
    """pipeline.agree's allgather and field_stats' allreduces are where a
    rank waits for the others in `load`, `build` and `write`: booked as
    wait_seconds (a stand-in communicator whose collectives take clock time)."""
    import numpy as np
    from miniapp.decomposition import Block
    from miniapp.pipeline import agree, field_stats
    clock = [0.0]
    monkeypatch.setattr(timing.time, "perf_counter", lambda: clock[0])

    class Comm:
        def allgather(self, x):
            clock[0] += 2.0
            return [x]

        def allreduce(self, x, op=None):
            clock[0] += 0.5
            return x

    def work():
        clock[0] += 0.25
        return 7
    t = timing.PhaseTimer(0)
    with t.phase("build") as rec:
        assert agree(Comm(), work) == 7
    blk = Block.whole((3, 2, 2), (0, 0, 0), (1, 1, 1), np.arange(12, dtype=np.float32).reshape(2, 2, 3))
    with t.phase("load") as rec2:
        assert field_stats(Comm(), blk) == (0, (0.0, 11.0))
    assert (rec.seconds, rec.wait_seconds) == (0.25, 2.0)
    assert (rec2.seconds, rec2.wait_seconds) == (0.0, 1.5)


def test_a_sweeps_repeats_are_one_configuration(tmp_path):
    """miniapp-sweep adds columns that differ between the repeats of one
    configuration (config ends .rep1/.rep2, repeat, the machine's load and
    peak memory after the run): the report takes the median over those
    repeats, one row with runs = 3, not a row per repeat.  A column that
    differs otherwise (here a scene override) still parts configurations."""
    path = tmp_path / "t.csv"
    for over in ("", "render.step=0.25"):
        for k in range(3):
            extra = {"config": f"synth.P2.R8.rep{k + 1}", "repeat": k + 1,
                     "load_average": f"{1.5 + k:.2f}", "host_peak_rss_bytes": 1000 + k,
                     "scene_overrides": over}
            append_csv(path, {**run_params(8, 2, "allreduce"), **extra}, run_rows(2, k, 8))
    rows = R.summarize(R.read_runs(path))
    assert [r["runs"] for r in rows] == [3, 3]
    assert sorted(r["variant"] for r in rows) == ["scene_overrides=", "scene_overrides=render.step=0.25"]
    # the median over the repeats' factors 1, 3, 2 is 2; rank 1 is the slowest
    assert rows[0]["shadow.local_s"] == pytest.approx(BASE["shadow.local"] * 5 * 2 * 8)


def test_summary_rows_alike_in_every_shown_column_are_told_apart(tmp_path):
    """Two configurations that differ only in a parameter the summary has no
    column for (shadow.method) are two rows whose `variant` names it."""
    path = tmp_path / "t.csv"
    for method in ("march", "sweep"):
        for k in range(2):
            append_csv(path, {**run_params(8, 2, "allreduce"), "shadow_method": method},
                       run_rows(2, k, 8))
    rows = R.summarize(R.read_runs(path))
    assert sorted(r["variant"] for r in rows) == ["shadow_method=march", "shadow_method=sweep"]
    assert [r["runs"] for r in rows] == [2, 2]


@pytest.mark.parametrize("ranks", [1, 2])
def test_in_situ_calls_are_runs_of_their_own(tmp_path, ranks):
    """An in situ CSV (README: append_csv(path, viz.run, viz.timings) after
    each call): a call with new data (set-up and frame 0), one that moves
    the camera alone (frame 0's rows only), then new data again, all with
    the same parameters: three runs, each whole.  The third's set-up was
    filed under the second (2 ranks: refused as incomplete)."""
    path = tmp_path / "t.csv"
    full = run_rows(ranks, 0, 8)
    camera = [r for r in full if r["phase"] in FRAME_PHASES and r["frame"] == 0]
    for rows in (full, camera, full):
        append_csv(path, run_params(8, ranks, "allreduce"), rows)
    runs = R.read_runs(path)
    assert len(runs) == 3
    assert [sorted({p for (_, _, p) in r.records}) == sorted({x["phase"] for x in rows})
            for r, rows in zip(runs, (full, camera, full))] == [True] * 3
    assert all(len({k[0] for k in r.records}) == ranks for r in runs)


def test_old_csv_without_new_column_is_read(synth, monkeypatch):
    before = R.summarize(R.load_timings([synth]))
    monkeypatch.setitem(timing.COLUMNS, "spp", SPP)
    runs = R.load_timings([synth])
    assert "spp" not in synth.read_text().splitlines()[0]
    assert len(runs) == 3 * len(CONFIGS) and all(r.params["spp"] == 1 for r in runs)
    after = R.summarize(runs)
    assert [(a["resolution"], a["ranks"], a["exchange"], a["shadow.local_s"]) for a in after] == \
        [(b["resolution"], b["ranks"], b["exchange"], b["shadow.local_s"]) for b in before]
    # A required column is still required.
    monkeypatch.setitem(timing.COLUMNS, "spp", timing.Column("run", int, "spp"))
    with pytest.raises(R.ReportError, match="no column spp"):
        R.load_timings([synth])


def test_unknown_columns_are_kept_and_rows_lacking_a_column_get_it_empty(tmp_path):
    path = tmp_path / "t.csv"
    # A newer file: a column this code does not know, with two values.
    for k, comp in enumerate(("direct-send", "binary-swap")):
        append_csv(path, {**run_params(8, 2, "allgather"), "compositor": comp}, run_rows(2, k, 8))
    header, rows = _header_and_rows(path)
    assert header == list(timing.COLUMNS) + ["compositor"]
    # This code's rows lack it: appended with the cell empty, the header kept.
    append_csv(path, run_params(8, 2, "allgather"), run_rows(2, 2, 8))
    header2, rows2 = _header_and_rows(path)
    assert header2 == header and {r["compositor"] for r in rows2[len(rows):]} == {""}
    runs = R.read_runs(path)
    assert [r.extra for r in runs] == [{"compositor": "direct-send"}, {"compositor": "binary-swap"},
                                       {"compositor": ""}]
    assert len(R.group_runs(runs)) == 3          # an unknown column still tells runs apart
    assert [r.slowest("render", 1) for r in runs] == pytest.approx(
        [BASE["render"] * 5 * f for f in FACTOR])


def test_append_refuses_to_merge_into_a_broken_file(tmp_path, monkeypatch):
    path = tmp_path / "t.csv"
    append_csv(path, run_params(8, 1, ""), run_rows(1, 0, 8))
    text = path.read_bytes() + b"1,2,3\r\n"                  # a short row
    path.write_bytes(text)
    monkeypatch.setitem(timing.COLUMNS, "spp", SPP)
    with pytest.raises(ValueError, match="fields"):
        append_csv(path, {**run_params(8, 1, ""), "spp": 2}, run_rows(1, 1, 8))
    assert path.read_bytes() == text                           # untouched
    assert not list(tmp_path.glob(".*.tmp"))


def test_readme_documents_every_column():
    """The README's table of the timings columns is timing.COLUMNS, rendered."""
    readme = (ROOT / "README.md").read_text()
    assert timing.columns_markdown() in readme
    assert all(c.doc for c in timing.COLUMNS.values())


@pytest.mark.mpi
def test_end_to_end_mpiexec(tmp_path):
    t = tmp_path / "t.csv"
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", str(BIN / "miniapp-render"),
                        str(ROOT / "inputs" / "default.toml"), "--set", "camera.width=32",
                        "--set", "camera.height=32", "--set", "shadow.resolution=[8,8,8]",
                        "--repeat", "2", "--timings", str(t)],
                       capture_output=True, text=True, timeout=240, cwd=tmp_path)
    assert p.returncode == 0, p.stderr + p.stdout
    out = tmp_path / "report"
    q = subprocess.run([str(BIN / "miniapp-report"), str(t), "-o", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert q.returncode == 0, q.stderr + q.stdout
    (row,) = R.read_summary_csv(out / "summary.csv")
    assert row["ranks"] == 2 and row["resolution"] == "8x8x8" and row["runs"] == 1
    assert row["frames"] == 2 and row["shadow.local_s"] > 0 and row["frame0_s"] > row["render_s"]
    assert row["paper_N"] == 384
    # allreduce (the default) reduces all ranks' values and 3N positions: > the paper's 4N per rank
    if row["exchange"] == "allreduce":
        assert row["exchange_bytes_sent_max"] >= 2 * 16 * 384
    for name in R.REPORT_FILES:
        assert (out / name).stat().st_size > 0, name


def test_summary_md_rows_that_differ_only_in_an_unshown_column_are_told_apart(tmp_path):
    """Two configurations differing only in traversal (and two only in the
    image size): summary.md shows those columns, so no two rows look alike;
    summary.csv's columns stay as they are."""
    path = tmp_path / "t.csv"
    for trav, w in (("all-domains", 16), ("block-walk", 16), ("block-walk", 32)):
        for k in range(2):
            p = {**run_params(8, 2, "allreduce"), "traversal": trav, "width": w, "height": w}
            append_csv(path, p, run_rows(2, k, 8))
    rows = R.summarize(R.load_timings([path]))
    assert len(rows) == 3
    md = R.summary_markdown(rows).splitlines()
    head = next(line for line in md if line.startswith("| dataset |"))
    assert "| traversal | image |" in head and "| shading |" not in head
    body = [line for line in md if line.startswith("| synth.h5 |")]
    n = [c.strip() for c in head.split("|")].index("runs")          # the parameters' cells
    assert len(body) == 3 and len({tuple(line.split("|")[:n]) for line in body}) == 3
    assert "| all-domains | 16x16 |" in body[0] and "| block-walk | 32x32 |" in body[2]
    assert all(line.count("|") == head.count("|") for line in body)
    R.write_summary_csv(rows, tmp_path / "s.csv")
    assert list(R.read_summary_csv(tmp_path / "s.csv")[0]) == list(R.SUMMARY_COLUMNS)


def test_an_append_keeps_a_links_target_and_the_files_mode(tmp_path):
    """Appending through a symbolic link writes its target (the link stays a
    link; a rename used to put a plain file in its place, and the target
    stopped getting rows), and the CSV keeps its mode (a group-shared 0640
    file became 0644, or 0600 under umask 077)."""
    import os
    params = run_params(8, 1, "allreduce")
    n = len(run_rows(1, 0, 8))
    (tmp_path / "shared").mkdir()
    target = tmp_path / "shared" / "study.csv"
    append_csv(target, params, run_rows(1, 0, 8))
    os.chmod(target, 0o640)
    link = tmp_path / "link.csv"
    link.symlink_to(target)
    append_csv(link, params, run_rows(1, 1, 8))
    assert link.is_symlink() and len(_header_and_rows(target)[1]) == 2 * n
    assert (target.stat().st_mode & 0o777) == 0o640
    assert not list((tmp_path / "shared").glob(".*.tmp"))


def test_every_figure_of_a_study_readme_has_its_caption(synth, tmp_path):
    """Each figure a report or study writes is headed by what it shows
    (composite.png was headed by its file name)."""
    rows = R.summarize(R.load_timings([synth]))
    files = [f for f in R.REPORT_FILES if f.endswith(".png")] + ["spread.png", "figure9.png",
                                                                 "speed_error.png"]
    path = R.write_study_readme(tmp_path, rows, files, "t", R.machine_stamp())
    heads = [line[3:] for line in path.read_text().splitlines() if line.startswith("## ")]
    assert len(heads) >= len(files) and not any(h.endswith(".png") for h in heads), heads


def test_without_the_report_extra_the_tools_say_how_to_install_it(synth, tmp_path, capsys,
                                                                  monkeypatch):
    """matplotlib or scikit-image absent (the main job's install lacks the
    `report` extra): one line that names the extra (it was a traceback)."""
    import importlib.util
    from miniapp import accuracy as A
    from miniapp.drivers import report as D
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name in ("matplotlib", "skimage") else
                        real(name, *a))
    assert D.main([str(synth), "-o", str(tmp_path / "r")]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "matplotlib is not installed" in err
    assert "pip install -e '.[report]'" in err
    import numpy as np
    img = np.zeros((4, 4, 4))
    with pytest.raises(R.MiniappError, match=r"scikit-image is not installed.*\[report\]"):
        A.image_error(img, img)
