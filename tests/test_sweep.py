"""miniapp-sweep: sweep files, overrides, data sets written block by block in
parallel, the resumable local runner, and the emitted batch scripts (issue 9)."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from miniapp import datasets as D
from miniapp import inputs
from miniapp import sweep as S

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
LAPTOP = ROOT / "scaling" / "laptop.toml"
PAPER = ROOT / "scaling" / "paper.toml"

# A sweep small enough for a test: one 40^3 data set, 1 and 2 ranks, 48^2 image.
TINY = ["sweep.ranks=[1,2]", "sweep.resolutions=[8]", "sweep.repeats=1", "sweep.frames=2",
        'sweep.datasets=["perlin"]', "datasets.perlin.dims=[40,40,40]",
        "sweep.width=48", "sweep.height=48"]


def tiny(tmp_path, *more):
    return TINY + [f"sweep.data_dir={json.dumps(str(tmp_path / 'data'))}", *more]


def test_sweep_files_and_overrides():
    sw = S.load_sweep(PAPER)
    assert sw.ranks == [8, 16, 32, 64, 128, 256]
    assert sw.resolutions == [32, 64, 128, 256]
    assert list(sw.datasets) == ["rayleigh-taylor", "richtmyer-meshkov", "perlin", "turbulence"]
    assert sw.datasets["richtmyer-meshkov"].dims == (2048, 2048, 1920)
    assert sw.datasets["turbulence"].dims == (4096, 4096, 4096)
    # 4 data sets x 6 rank counts x 4 resolutions x 3 repeats
    assert len(sw.configs()) == 4 * 6 * 4 * 3
    sw = S.load_sweep(LAPTOP, ["sweep.ranks=[1,2]", "sweep.exchange=[\"allreduce\",\"exit-faces\"]",
                               "sweep.repeats=2", "batch.queue=debug", "scene.render.step=0.25"])
    cs = sw.configs()
    # one rank exchanges nothing: run once, not once per exchange
    nres = len(sw.resolutions)
    assert sum(c.ranks == 1 for c in cs) == 4 * nres * 2
    assert sum(c.ranks == 2 for c in cs) == 4 * nres * 2 * 2
    assert len({c.key for c in cs}) == len(cs)
    assert sw.batch["queue"] == "debug"
    assert "render.step=0.25" in sw.scene_sets()
    with pytest.raises(S.SweepError, match="unknown field"):
        S.load_sweep(LAPTOP, ["sweep.rank=[1]"])
    with pytest.raises(S.SweepError, match="no \\[datasets.nope\\]"):
        S.load_sweep(LAPTOP, ['sweep.datasets=["nope"]'])


@pytest.mark.parametrize("override,field", [
    ('sweep.exchange=["allreduce", "bogus"]', "shadow.exchange"),
    ('sweep.traversal="bogus"', "shadow.traversal"),
    ('sweep.shading="bogus"', "render.shading"),
    ("scene.render.step=-1", "render.step"),
    ("scene.render.bogus=1", "render.bogus"),
])
def test_run_settings_are_checked_before_any_job(tmp_path, override, field):
    """A configuration whose run would refuse its scene is one error when the
    sweep is read, before data is made or a job script written (it used to
    emit every script and exit 0; every run job then failed in the queue)."""
    with pytest.raises(S.SweepError, match=re.escape(field)):
        S.load_sweep(LAPTOP, [override])
    p = subprocess.run([str(BIN / "miniapp-sweep"), str(LAPTOP), "--emit", "slurm",
                        "-o", str(tmp_path / "jobs"), "--set", override],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and field in p.stderr and "Traceback" not in p.stderr
    assert not (tmp_path / "jobs").exists()


def test_fields_are_split_invariant_and_perlin_is_the_papers():
    spec = D.DatasetSpec.from_table("p", {"kind": "perlin", "dims": [21, 19, 17], "seed": 3})
    whole = D.field_values(spec, (0, 0, 0), (20, 18, 16))
    assert np.array_equal(whole, inputs.perlin((21, 19, 17), 3))
    for kind in D.KINDS:
        spec = D.DatasetSpec.from_table(kind, {"kind": kind, "dims": [21, 19, 17]})
        whole = D.field_values(spec, (0, 0, 0), (20, 18, 16))
        part = D.field_values(spec, (5, 7, 9), (12, 18, 16))
        assert np.array_equal(part, whole[9:17, 7:19, 5:13])
        assert whole.min() >= 0 and whole.max() <= 1 and whole.std() > 0.05


def test_stand_ins_differ_in_opacity():
    """Perlin's transfer function is opaque where RM's is transparent (the paper's
    97 ms against 753 ms): mean per-sample opacity, from the data and the TF."""
    def mean_alpha(kind, dims):
        spec = D.DatasetSpec.from_table(kind, {"kind": kind, "dims": dims})
        v = D.field_values(spec, (0, 0, 0), tuple(d - 1 for d in dims))
        tf = np.array(D.TRANSFER_FUNCTIONS[kind])
        return float(np.interp(v, tf[:, 0], tf[:, 4]).mean())
    assert mean_alpha("perlin", [32, 32, 32]) > 5 * mean_alpha("richtmyer-meshkov", [32, 32, 30])


@pytest.mark.mpi
def test_generate_in_parallel_one_file_per_block(tmp_path):
    sets = tiny(tmp_path, "datasets.perlin.blocks=[2,2,1]")
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", str(BIN / "miniapp-sweep"), str(LAPTOP),
                        "--generate", "perlin", *sum((["--set", s] for s in sets), [])],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "4 block files written by 2 rank(s)" in p.stdout
    sw = S.load_sweep(LAPTOP, sets)
    spec = sw.datasets["perlin"]
    assert D.is_complete(sw.data_dir, spec)
    files = sorted((tmp_path / "data" / "perlin").glob("perlin-b*.h5"))
    assert len(files) == 4
    whole = inputs.perlin((40, 40, 40), 1).astype(np.float32)
    seen = np.zeros((40, 40, 40), dtype=int)
    for f in files:
        with h5py.File(f) as h:
            d = h["data"]
            x0, x1, y0, y1, z0, z1 = d.attrs["extent"]
            assert list(d.attrs["dims"]) == [40, 40, 40]
            assert np.array_equal(d[...], whole[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1])
            seen[z0:z1 + 1, y0:y1 + 1, x0:x1 + 1] += 1
    assert seen.min() >= 1                       # every vertex in a block
    # the renderer's reader takes the pattern (the layout of miniapp.volume)
    from miniapp import volume as io
    info = io.volume_info(D.pattern(sw.data_dir, spec), "/data")
    assert info.dims == (40, 40, 40) and info.layout == "blocks"
    # a second generation finds it complete and writes nothing
    assert D.generate(sw.data_dir, spec)["skipped"]


@pytest.mark.mpi
def test_local_sweep_runs_then_resumes_with_nothing_to_do(tmp_path):
    out = tmp_path / "out.csv"
    args = [str(BIN / "miniapp-sweep"), str(LAPTOP), "--local", "-o", str(out),
            *sum((["--set", s] for s in tiny(tmp_path)), [])]
    p = subprocess.run(args, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert re.search(r"\] 2/2 perlin\.P2\.R8\.", p.stderr), p.stderr      # progress line
    assert "elapsed" in p.stderr
    rows = list(csv.DictReader(open(out)))
    assert not list(Path(str(out) + ".runs").glob("*.csv*"))     # no raw file or its lock left
    keys = {r["config"] for r in rows}
    assert keys == {"perlin.P1.R8.allreduce.all-domains.shadow.48x48.f2.rep1",
                    "perlin.P2.R8.allreduce.all-domains.shadow.48x48.f2.rep1"}
    for r in rows:                                   # every row carries its configuration
        assert r["sweep"] == "laptop" and r["dataset"] == "perlin" and r["resolution"] == "8"
        assert r["shadow_resolution"] == "8x8x8" and r["kind"] == "perlin"
        assert r["pin_threads"] == "1" and int(r["host_peak_rss_bytes"]) > 10 << 20
    by = {(r["config"], r["rank"], r["frame"], r["phase"]) for r in rows}
    for P in (1, 2):
        k = f"perlin.P{P}.R8.allreduce.all-domains.shadow.48x48.f2.rep1"
        for rank in range(P):
            for ph in ("shadow.local", "render", "composite", "total"):
                assert (k, str(rank), "0", ph) in by
    # the report reads the sweep CSV as it is
    from miniapp.report import load_timings, summarize
    summ = summarize(load_timings([out]))
    assert sorted(r["ranks"] for r in summ) == [1, 2]
    assert all(r["shadow.local_s"] > 0 for r in summ)
    n = len(rows)
    p = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "nothing to run: all 2 configurations" in p.stdout
    assert len(list(csv.DictReader(open(out)))) == n
    # one more rank count: only the new configuration runs
    p = subprocess.run(args + ["--set", "sweep.ranks=[1,2,3]"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "1 configuration(s) run" in p.stdout and "(2 were there)" in p.stdout


def test_append_widens_for_new_columns(tmp_path):
    out = tmp_path / "o.csv"
    S.append_rows(out, [{"a": 1, "config": "x"}])
    S.append_rows(out, [{"a": 2, "config": "y", "host_peak_bytes": 7}])
    rows = list(csv.DictReader(open(out)))
    assert [r["host_peak_bytes"] for r in rows] == ["", "7"]
    assert S.done_configs(out) == {"x", "y"}


# ----------------------------------------------------------------------------- batch scripts

def _emit(tmp_path, sched, path=PAPER, sets=()):
    sw = S.load_sweep(path, list(sets), data_dir=str(tmp_path / "data"))
    return sw, S.emit(sw, sched, tmp_path / sched)


@pytest.mark.parametrize("sched", S.SCHEDULERS)
def test_emitted_scripts_for_the_paper_matrix(tmp_path, sched):
    sw, written = _emit(tmp_path, sched)
    for p in written:
        r = subprocess.run(["bash", "-n", str(p)], capture_output=True, text=True)
        assert r.returncode == 0, (p, r.stderr)
    runs = {p.name: p.read_text() for p in written if re.search(r"-P\d+\.sh$", p.name)}
    assert len(runs) == 4 * 6
    # 256 ranks on 6-GPU Summit nodes: 43 nodes; 8 ranks: 2 nodes
    want = {8: 2, 16: 3, 32: 6, 64: 11, 128: 22, 256: 43}
    for P, nodes in want.items():
        text = runs[f"miniapp-paper-perlin-P{P}.sh"]
        head = {"slurm": [f"#SBATCH --nodes={nodes}", f"#SBATCH --ntasks={P}",
                          "#SBATCH --gpus-per-task=1", "#SBATCH --time=01:00:00",
                          "#SBATCH --partition=batch", "#SBATCH --account=CSC000"],
                "lsf": [f"#BSUB -nnodes {nodes}", "#BSUB -W 60", "#BSUB -q batch", "#BSUB -P CSC000"],
                "pbs": [f"#PBS -l select={nodes}:ncpus=42:mpiprocs=6:ngpus=6",
                        "#PBS -l walltime=01:00:00", "#PBS -q batch", "#PBS -A CSC000"],
                "flux": [f"# flux: -N {nodes}", f"# flux: -n {P}", "# flux: -t 60m", "# flux: -g 1"],
                }[sched]
        for line in head:
            assert line in text.splitlines(), (sched, P, line)
        launch = {"slurm": f"srun -N {nodes} -n {P} ", "lsf": f"jsrun -n {P} -a 1 -c 7 -g 1",
                  "pbs": f"mpiexec -n {P} --ppn 6", "flux": f"flux run -N {nodes} -n {P} -g 1"}[sched]
        assert launch in text
        assert text.count("if ! is_done ") == 4 * 3      # resolutions x repeats
        assert "module load gcc cuda python" in text
    sub = (tmp_path / sched / "submit_all.sh").read_text()
    assert sub.count("\n") >= 4 + 24
    dep = {"slurm": "--dependency=afterok:", "lsf": "-w \"done(", "pbs": "depend=afterok:",
           "flux": "--dependency=afterok:"}[sched]
    assert sub.count(dep) == 24
    cfg = json.loads((tmp_path / sched / "configs.json").read_text())
    assert len(cfg) == 4 * 6 * 4 * 3


def test_nodes_from_ranks_and_gpus():
    sw = S.load_sweep(PAPER)
    assert S.nodes_for(sw, 256) == (43, 6)
    sw = S.load_sweep(PAPER, ["batch.gpus_per_node=4"])          # Polaris
    assert S.nodes_for(sw, 256) == (64, 4)
    sw = S.load_sweep(PAPER, ["batch.n_gpus=2"])
    assert S.nodes_for(sw, 30) == (10, 3)
    sw = S.load_sweep(PAPER, ["batch.n_nodes=5"])
    assert S.nodes_for(sw, 20) == (5, 4)
    sw = S.load_sweep(LAPTOP)
    assert S.nodes_for(sw, 4) == (1, 4)


@pytest.mark.mpi
@pytest.mark.parametrize("sched", ["lsf", "pbs", "flux"])
def test_emitted_script_runs_here_with_local_mpiexec(tmp_path, sched):
    """The LSF (jsrun), PBS (mpiexec --ppn) and Flux (flux run) scripts run here
    with MINIAPP_LAUNCH mapped to mpiexec; a second run skips its configurations."""
    sw, written = _emit(tmp_path, sched, LAPTOP, tiny(tmp_path, "sweep.ranks=[2]"))
    gen = next(p for p in written if "-gen-" in p.name)
    run = next(p for p in written if p.name.endswith("-perlin-P2.sh"))
    env = dict(os.environ, MINIAPP_LAUNCH=str(BIN / "mpiexec"))
    for p in (gen, run):
        r = subprocess.run(["bash", str(p)], capture_output=True, text=True, env=env, timeout=300)
        assert r.returncode == 0, (p.name, r.stdout, r.stderr)
    out = tmp_path / sched / "laptop.csv"
    rows = list(csv.DictReader(open(out)))
    assert {r["config"] for r in rows} == {"perlin.P2.R8.allreduce.all-domains.shadow.48x48.f2.rep1"}
    assert {r["rank"] for r in rows} == {"0", "1"}
    assert rows[0]["launcher"].startswith({"lsf": "jsrun -n 2 -a 1", "pbs": "mpiexec -n 2 --ppn",
                                           "flux": "flux run -N 1 -n 2"}[sched])
    r = subprocess.run(["bash", str(run)], capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0 and len(list(csv.DictReader(open(out)))) == len(rows)


def _slurm_reason() -> str | None:
    """None when a Slurm with an idle node answers here, else why not."""
    import shutil
    if not shutil.which("sbatch") or not shutil.which("sinfo"):
        return "no Slurm here (sbatch/sinfo not on PATH; scaling/slurm/start.sh starts one as root)"
    try:
        r = subprocess.run(["sinfo", "-h", "-o", "%T"], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"sinfo failed: {e}"
    if r.returncode != 0:
        return f"Slurm does not answer (sinfo: {r.stderr.strip()[:200]}); run scaling/slurm/start.sh"
    if not re.search(r"^(idle|mixed)", r.stdout, re.M):
        return f"no idle Slurm node (sinfo says {r.stdout.strip()!r})"
    return None


@pytest.mark.mpi
def test_emitted_slurm_script_runs_under_slurm(tmp_path):
    """sbatch --wait an emitted laptop-sized script on the one-node Slurm of
    scaling/slurm/start.sh (srun --mpi=pmi2), then check the CSV it wrote."""
    why = _slurm_reason()
    if why:
        pytest.skip(why)
    sw, written = _emit(tmp_path, "slurm", LAPTOP, tiny(tmp_path, "sweep.ranks=[2]"))
    D.generate(sw.data_dir, sw.datasets["perlin"])          # the generation job's work, here
    run = next(p for p in written if p.name.endswith("-perlin-P2.sh"))
    r = subprocess.run(["sbatch", "--wait", str(run)], capture_output=True, text=True,
                       timeout=240, cwd=tmp_path)
    logs = "\n".join(p.read_text() for p in (tmp_path / "slurm" / "logs").glob("*.out"))
    assert r.returncode == 0, (r.stdout, r.stderr, logs)
    rows = list(csv.DictReader(open(tmp_path / "slurm" / "laptop.csv")))
    assert {r["config"] for r in rows} == {"perlin.P2.R8.allreduce.all-domains.shadow.48x48.f2.rep1"}
    assert {r["rank"] for r in rows} == {"0", "1"} and {r["ranks"] for r in rows} == {"2"}
    assert rows[0]["launcher"].startswith("srun -N 1 -n 2")
    tot = [float(r["seconds"]) for r in rows if r["phase"] == "total"]
    assert len(tot) == 2 * 2 and min(tot) > 0


# ----------------------------------------------------------------------------- the model

def test_exchange_bytes_model_matches_the_measured_csv():
    """The model's bytes per exchange mode against what the renderer counted
    (reports/scaling/perlin-128.csv: three modes, 2..8 ranks, 16^3..64^3)."""
    from miniapp import model as M
    seen = 0
    for r in csv.DictReader(open(ROOT / "reports" / "scaling" / "perlin-128.csv")):
        if r["phase"] != "shadow.exchange" or int(r["ranks"]) < 2:
            continue
        R, P, sent = int(r["shadow_resolution"].split("x")[0]), int(r["ranks"]), int(r["bytes_sent"])
        want = M.exchange_bytes(r["exchange"], R, P)
        if r["exchange"] == "exit-faces":
            assert sent <= want          # the model is the most-loaded rank's
        else:
            assert abs(sent - want) <= 0.01 * want, (r["exchange"], R, P, sent, want)
        seen += 1
    assert seen > 50


def _synthetic_sweep_csv(path, model, kinds=("perlin", "richtmyer-meshkov")):
    rows = []
    for kind in kinds:
        for P in (1, 2, 4):
            for R in (16, 32, 64):
                p = model.predict(kind, (128, 128, 128), P, R, 192, 192)
                for rank in range(P):
                    for ph in ("shadow.local", "shadow.exchange", "shadow.global"):
                        rows.append(dict(config=f"{kind}.P{P}.R{R}.rep1", repeat=1, kind=kind,
                                         dataset=kind, dims="128x128x128", ranks=P,
                                         shadow_resolution=f"{R}x{R}x{R}", width=192, height=192,
                                         traversal="all-domains", exchange="allreduce", frame=0,
                                         phase=ph, seconds=p[ph], rank=rank))
                    for f in (0, 1, 2):
                        for ph in ("render", "composite"):
                            rows.append(dict(rows[-1], frame=f, phase=ph, seconds=p[ph]))
    S.append_rows(path, rows)


def test_model_fit_recovers_known_costs_and_predicts(tmp_path):
    from miniapp import model as M
    net = {"alpha": 2e-6, "beta": 5e9}
    truth = M.Model(network=net, consts={
        "shadow.local": {"perlin": [0.01, 2e-9], "richtmyer-meshkov": [0.01, 9e-9]},
        "shadow.global": {"*": [0.002, 3e-9]}, "render": {"perlin": [0.004, 4e-9],
                                                           "richtmyer-meshkov": [0.004, 8e-9]},
        "composite": {"*": [0.001, 1e-8]}, "shadow.exchange": {"*": [0.0005, 1e-10]}})
    _synthetic_sweep_csv(tmp_path / "s.csv", truth)
    m = M.fit([tmp_path / "s.csv"], net, max_ranks=2)
    for ph in ("shadow.local", "render"):
        for k in ("perlin", "richtmyer-meshkov"):
            assert m.consts[ph][k] == pytest.approx(truth.consts[ph][k], rel=1e-3)
    val = M.validate(m, [tmp_path / "s.csv"])
    assert max(abs(v["error"]) for v in val) < 1e-3          # P=4 held out, predicted exactly
    paper = S.load_sweep(PAPER)
    pred = M.paper_predictions(m, paper)
    check = {c["dataset"]: c for c in pred["checks"]}
    assert check["perlin"]["model_s"][8] == pytest.approx(0.097, rel=1e-6)    # calibrated
    assert check["richtmyer-meshkov"]["model_s"][8] > 2 * check["perlin"]["model_s"][8]
    # allreduce's bytes grow with P: its exchange stops scaling before exit-faces'
    stops = {(s["exchange"], s["phase"]): s["stops_at"] for s in pred["stops"]
             if s["dataset"] == "perlin" and s["resolution"] == 256 and s["traversal"] == "block-walk"}
    assert stops[("allreduce", "shadow.exchange")] == 16


@pytest.mark.mpi
def test_mpi_benchmark_and_network_fit(tmp_path):
    from miniapp import model as M
    out = tmp_path / "bench.csv"
    p = subprocess.run([str(BIN / "mpiexec"), "-n", "2", str(BIN / "miniapp-sweep"), str(LAPTOP),
                        "--bench-mpi", str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    rows = list(csv.DictReader(open(out)))
    assert {r["op"] for r in rows} == {"sendrecv", "allreduce", "allgather", "alltoall"}
    t = {(r["op"], int(r["bytes"])): float(r["seconds"]) for r in rows}
    assert t[("allreduce", 1048576)] > t[("allreduce", 8)] > 0
    net = M.fit_network(out)
    assert 1e-8 <= net["alpha"] < 1e-3 and 1e7 < net["beta"] < 1e12


# ----------------------------------------------------------------------------- reports

def test_pareto_front():
    from miniapp.report import pareto_front
    pts = [(1.0, 5.0), (2.0, 3.0), (2.5, 4.0), (3.0, 1.0), (4.0, 1.0), (0.5, 9.0)]
    assert pareto_front(pts) == [5, 0, 1, 3]


@pytest.mark.mpi
def test_study_report_with_figure9_and_thicket_export(tmp_path):
    sets = tiny(tmp_path, "figure9.resolutions=[4,16]", "figure9.ranks=1",
                "figure9.width=40", "figure9.height=40")
    p = subprocess.run([str(BIN / "miniapp-sweep"), str(LAPTOP), "--figure9", str(tmp_path / "f9"),
                        *sum((["--set", s] for s in sets), [])],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    from miniapp import report as Rp
    m = {x["resolution"]: x for x in Rp.figure9_metrics(tmp_path / "f9")}
    assert set(m) == {4, 16, "exact"}
    assert m[16]["rmse"] < m[4]["rmse"] and m[16]["ssim"] > m[4]["ssim"]
    assert 0 < m[4]["ssim"] <= 1 and m[4]["shadow_s"] > 0
    # a sweep CSV to report on: the figure9 runs' own timings will do
    csvs = [tmp_path / "f9" / "shadow-4.timings.csv", tmp_path / "f9" / "shadow-16.timings.csv"]
    out = tmp_path / "rep"
    written = Rp.write_study(csvs, out, "test", figure9_dir=tmp_path / "f9")
    names = {w.name for w in written}
    assert {"figure9.png", "speed_error.png", "spread.png", "timings.hatchet.json",
            "README.md", "summary.csv"} <= names
    readme = (out / "README.md").read_text()
    assert "![figure9.png](figure9.png)" in readme and "Machine:" in readme and "numpy" in readme
    assert f"{m[16]['psnr']:.2f}" in readme
    doc = json.loads((out / "timings.hatchet.json").read_text())
    assert len(doc["profiles"]) == 2
    local = [c for c in doc["profiles"][1]["literal"][0]["children"] if c["frame"]["name"] == "shadow"][0]
    runs = Rp.load_timings(csvs)
    assert local["children"][0]["metrics"]["time"] == pytest.approx(runs[1].slowest("shadow.local"))
    # read back by Thicket (the `thicket` extra, which the `test` extra installs)
    tk = Rp.read_thicket(out / "timings.hatchet.json")
    assert len(tk.profile) == 2
    assert sorted(tk.metadata["shadow_resolution"]) == ["16x16x16", "4x4x4"]
    df = tk.dataframe.reset_index()
    assert len(df[df["name"] == "shadow.local"]) == 2


def test_resume_refuses_a_csv_of_other_dims(tmp_path):
    out = tmp_path / "o.csv"
    key = "perlin.P1.R8.allreduce.all-domains.shadow.48x48.f2.rep1"
    S.append_rows(out, [{"config": key, "dims": "40x40x40"}])
    sw = S.load_sweep(LAPTOP, tiny(tmp_path))
    assert S.run_local(sw, out, dry_run=True)["skipped"] == 1
    sw = S.load_sweep(LAPTOP, tiny(tmp_path, "datasets.perlin.dims=[32,32,32]"))
    with pytest.raises(S.SweepError, match="for a 40x40x40 volume"):
        S.run_local(sw, out, dry_run=True)


# ----------------------------------------------------------------------------- concurrent job copies

_FAKE_RENDER = """#!/usr/bin/env bash
# miniapp-render's stand-in: one run's rows (2 ranks, 1 frame) appended to --timings
while [ $# -gt 0 ]; do [ "$1" = --timings ] && t=$2; shift; done
sleep 1
[ -s "$t" ] || echo rank,frame,phase,seconds,dims >> "$t"
for r in 0 1; do echo $r,0,total,0.5,40x40x40 >> "$t"; done
touch "$t.lock"                 # as the renderer's append_csv leaves one
"""


def _fake_tools(tmp_path) -> dict:
    render, launch = tmp_path / "fake-render", tmp_path / "fake-launch"
    render.write_text(_FAKE_RENDER)
    launch.write_text('#!/usr/bin/env bash\nshift 2\nexec "$@"\n')      # drops "-n N"
    for p in (render, launch):
        p.chmod(0o755)
    return dict(os.environ, RENDER=str(render), MINIAPP_LAUNCH=str(launch),
                PYTHONPATH=str(ROOT))


def test_two_copies_of_a_run_job_at_once_add_one_run(tmp_path):
    """submit_all.sh run twice (or a resubmission while the first runs): the
    copies render into their own raw files, and the CSV gets one run's rows."""
    sw, written = _emit(tmp_path, "slurm", LAPTOP, tiny(tmp_path, "sweep.ranks=[2]"))
    run = next(p for p in written if p.name.endswith("-perlin-P2.sh"))
    env = _fake_tools(tmp_path)
    ps = [subprocess.Popen(["bash", str(run)], env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    logs = [p.communicate(timeout=120)[0] for p in ps]
    assert [p.returncode for p in ps] == [0, 0], logs
    rows = list(csv.DictReader(open(tmp_path / "slurm" / "laptop.csv")))
    assert sorted(r["rank"] for r in rows) == ["0", "1"], logs     # one run, not two merged
    assert not list((tmp_path / "slurm" / "raw").iterdir())         # each copy cleans up its own


def test_collect_refuses_a_raw_file_of_two_runs_and_adds_a_done_config_once(tmp_path):
    sw = S.load_sweep(LAPTOP, tiny(tmp_path, "sweep.ranks=[2]"))
    key = sw.configs()[0].key
    raw, out = tmp_path / "raw.csv", tmp_path / "out.csv"
    raw.write_text("rank,frame,phase,seconds\n0,0,total,1\n1,0,total,1\n0,0,total,2\n1,0,total,2\n")
    with pytest.raises(S.SweepError, match="more than one run"):
        S.collect(sw, key, raw, out)
    raw.write_text("rank,frame,phase,seconds\n0,0,total,1\n1,0,total,1\n")
    assert S.collect(sw, key, raw, out) == 2
    assert S.collect(sw, key, raw, out) == 0
    assert len(list(csv.DictReader(open(out)))) == 2


def test_resume_key_holds_dims_scene_and_pin_threads_on_the_batch_path_too(tmp_path, capsys):
    """--is-done, --list and --collect (the emitted jobs' path) refuse a CSV
    measured at other dims, and both paths refuse one of other [scene]
    overrides or pin_threads, rather than count its rows as done."""
    from miniapp.drivers import sweep as DS
    sw = S.load_sweep(LAPTOP, tiny(tmp_path))
    key = sw.configs()[0].key
    out = tmp_path / "o.csv"
    S.append_rows(out, [{"config": key, "dims": "40x40x40", "pin_threads": "1",
                         "scene_overrides": "render.step=0.5"}])
    assert key in S.done_configs(out, sw)
    base = [str(LAPTOP), *sum((["--set", s] for s in tiny(tmp_path)), []), "-o", str(out)]
    assert DS.main(base + ["--is-done", key]) == 0
    for more, what in (("datasets.perlin.dims=[32,32,32]", "for a 40x40x40 volume"),
                       ("scene.render.step=2.0", "overrides 'render.step=0.5'"),
                       ("sweep.pin_threads=2", "pin_threads '1'")):
        changed = S.load_sweep(LAPTOP, tiny(tmp_path, more))
        with pytest.raises(S.SweepError, match=re.escape(what)):
            S.run_local(changed, out, dry_run=True)
        capsys.readouterr()
        assert DS.main(base + ["--set", more, "--is-done", key]) != 0
        assert DS.main(base + ["--set", more, "--list"]) != 0
        assert what in capsys.readouterr().err
        raw = tmp_path / "raw.csv"
        raw.write_text("rank,frame,phase,seconds\n0,0,total,1\n")
        with pytest.raises(S.SweepError, match=re.escape(what)):
            S.collect(changed, key, raw, out)


_FAKE_FIG9 = """#!{py}
# mpiexec and miniapp-render's stand-in: drops "-n N RENDER", writes a blank
# image of the asked size to --output and notes the call
import sys, numpy as np
a = sys.argv[4:]
w = int(next(s for s in a if s.startswith("camera.width=")).split("=")[1])
h = int(next(s for s in a if s.startswith("camera.height=")).split("=")[1])
np.save(a[a.index("--output") + 1], np.zeros((h, w, 4), np.float32))
open({log!r}, "a").write(a[a.index("--output") + 1] + "\\n")
"""


def test_figure9_reuses_an_image_only_for_the_same_settings(tmp_path):
    log = tmp_path / "calls"
    launch = tmp_path / "fake-launch"
    launch.write_text(_FAKE_FIG9.format(py=sys.executable, log=str(log)))
    launch.chmod(0o755)
    sets = tiny(tmp_path, "datasets.perlin.dims=[8,8,8]", "figure9.resolutions=[4]",
                "figure9.ranks=1", "figure9.width=16", "figure9.height=16")
    sw = S.load_sweep(LAPTOP, sets)
    D.generate(sw.data_dir, sw.datasets["perlin"])
    out = tmp_path / "f9"

    def renders(*more):
        log.unlink(missing_ok=True)
        S.run_figure9(S.load_sweep(LAPTOP, sets + list(more)), out, launcher=str(launch))
        return sorted(Path(p).name for p in log.read_text().split()) if log.exists() else []
    assert renders() == ["exact.npy", "shadow-4.npy"]
    assert renders() == []                                        # the same settings: reused
    assert renders("figure9.width=24") == ["exact.npy", "shadow-4.npy"]
    assert np.load(out / "exact.npy").shape == (16, 24, 4)
    assert renders("figure9.width=24", "scene.render.step=2.0") == ["exact.npy", "shadow-4.npy"]
    assert renders("figure9.width=24", "scene.render.step=2.0", "figure9.resolutions=[4,8]") \
        == ["shadow-8.npy"]


@pytest.mark.parametrize("how", ["scontrol", "submit-dir"])
def test_sweep_sh_finds_the_repository_from_slurms_spool_copy(tmp_path, how):
    """Under sbatch, $0 is Slurm's copy in its spool folder: sweep.sh finds the
    repository's .venv from the submitted script (scontrol) or SLURM_SUBMIT_DIR."""
    repo, spool, tools = tmp_path / "repo", tmp_path / "spool" / "job7", tmp_path / "bin"
    for d in (repo / "scaling", repo / ".venv" / "bin", spool, tools):
        d.mkdir(parents=True)
    text = (ROOT / "scaling" / "sweep.sh").read_text()
    (repo / "scaling" / "sweep.sh").write_text(text)
    (spool / "slurm_script").write_text(text)
    render = repo / ".venv" / "bin" / "miniapp-render"
    render.write_text(f'#!/usr/bin/env bash\necho "$@" >> {tmp_path}/calls\n')
    launch = tools / "srun"
    launch.write_text('#!/usr/bin/env bash\nshift 2\nexec "$@"\n')
    for p in (render, launch):
        p.chmod(0o755)
    env = dict(os.environ, SLURM_JOB_ID="7", RANKS="1", RESOLUTIONS="8", EXCHANGES="allreduce",
               PATH=f"{tools}:{os.environ['PATH']}")
    if how == "scontrol":
        sc = tools / "scontrol"
        sc.write_text(f'#!/usr/bin/env bash\necho "   Command={repo}/scaling/sweep.sh"\n')
        sc.chmod(0o755)
        env["SLURM_SUBMIT_DIR"] = str(tmp_path)
    else:
        env["SLURM_SUBMIT_DIR"] = str(repo)
    r = subprocess.run(["bash", str(spool / "slurm_script"), "scene.toml", "out.csv"],
                       capture_output=True, text=True, env=env, cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "calls").read_text().startswith("scene.toml --set shadow.resolution=[8,8,8]")


def test_a_timeout_under_sweep_is_refused_naming_batch_timeout(tmp_path):
    with pytest.raises(S.SweepError, match=re.escape("[batch] timeout")):
        S.load_sweep(LAPTOP, tiny(tmp_path, 'sweep.timeout="04:00:00"'))
    sw, written = _emit(tmp_path, "slurm", LAPTOP, tiny(tmp_path, 'batch.timeout="04:00:00"'))
    assert all("#SBATCH --time=04:00:00" in p.read_text() for p in written if "-P" in p.name)


def test_the_pbs_launchers_flags_are_a_batch_setting(tmp_path):
    sw = S.load_sweep(PAPER)
    assert S.launch_line("pbs", sw, 2, 8, 6) == "mpiexec -n 8 --ppn 6 --depth 7 --cpu-bind depth"
    sw = S.load_sweep(PAPER, ['batch.mpiexec_flags="-ppn {ppn} -bind-to core"'])   # MPICH Hydra
    assert S.launch_line("pbs", sw, 2, 8, 6) == "mpiexec -n 8 -ppn 6 -bind-to core"
    assert "'mpiexec -n 8 -ppn 6 -bind-to core'" in (
        S.emit(sw, "pbs", tmp_path / "pbs")[0].parent / "miniapp-paper-perlin-P8.sh").read_text()
    with pytest.raises(S.SweepError, match="mpiexec_flags"):
        S.load_sweep(PAPER, ['batch.mpiexec_flags="--ppn {nodes}"'])


def test_is_done_errors_have_their_own_exit_status_and_stop_the_job(tmp_path, capsys):
    from miniapp.drivers import sweep as DS
    sets = tiny(tmp_path, "sweep.ranks=[2]")
    sw = S.load_sweep(LAPTOP, sets)
    key = sw.configs()[0].key
    timings_only = tmp_path / "render-only.csv"          # a renderer's CSV, not a sweep's
    timings_only.write_text("rank,frame,phase,seconds\n0,0,total,1\n")
    base = [str(LAPTOP), *sum((["--set", s] for s in sets), [])]
    assert DS.main(base + ["--is-done", key, "-o", str(tmp_path / "none.csv")]) == 1
    assert DS.main(base + ["--is-done", key, "-o", str(timings_only)]) == 2      # error, not "no"
    assert "not a sweep CSV" in capsys.readouterr().err
    binary = tmp_path / "binary.csv"                     # not text: an error too, no traceback
    binary.write_bytes(b"config,\xff\xfe\x00\n")
    assert DS.main(base + ["--is-done", key, "-o", str(binary)]) == 2
    assert "UnicodeDecodeError" in capsys.readouterr().err
    with pytest.raises(S.SweepError, match="not a sweep CSV"):       # --emit checks --csv first
        S.emit(sw, "slurm", tmp_path / "jobs", csv_out=timings_only)
    with pytest.raises(S.SweepError, match="does not exist"):
        S.emit(sw, "slurm", tmp_path / "jobs", csv_out=tmp_path / "no" / "o.csv")
    written = S.emit(sw, "slurm", tmp_path / "slurm")
    run = next(p for p in written if p.name.endswith("-perlin-P2.sh"))
    (tmp_path / "slurm" / "laptop.csv").write_text(timings_only.read_text())   # spoilt later
    r = subprocess.run(["bash", str(run)], capture_output=True, text=True, env=_fake_tools(tmp_path),
                       timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "--is-done failed (exit 2); stopping" in r.stderr
    assert not list((tmp_path / "slurm" / "raw").iterdir())          # nothing rendered


def test_several_lights_in_a_sweeps_scene_reach_every_run_and_the_emitted_sweep(tmp_path):
    from miniapp.scene import apply_overrides, scene_from_table
    table = S.load_sweep(LAPTOP, tiny(tmp_path)).table
    table["scene"]["light"] = [{"position": [0.0, 60.0, 0.0]}, {"direction": [0.0, -1.0, 0.0]}]
    sw = S.sweep_from_table(table, str(LAPTOP))
    assert "light=[{position = [0.0, 60.0, 0.0]}, {direction = [0.0, -1.0, 0.0]}]" in sw.scene_sets()
    c = sw.configs()[0]
    base = D.scene_table(sw.datasets["perlin"], "volume.h5", c.width, c.height)
    scene = scene_from_table(apply_overrides(base, S.config_sets(sw, c)), tmp_path / "s.toml")
    assert len(scene.lights) == 2
    S.emit(sw, "slurm", tmp_path / "jobs")
    again = S.load_sweep(tmp_path / "jobs" / "sweep.toml")
    assert again.table["scene"]["light"] == table["scene"]["light"]


def test_an_emit_folder_with_a_space_runs_and_its_directives_are_quoted(tmp_path):
    import shlex
    d = tmp_path / "my jobs"
    sw = S.load_sweep(LAPTOP, tiny(tmp_path, "sweep.ranks=[2]"))
    written = S.emit(sw, "slurm", d)
    run = next(p for p in written if p.name.endswith("-perlin-P2.sh"))
    r = subprocess.run(["bash", str(run)], capture_output=True, text=True, env=_fake_tools(tmp_path),
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert sorted(x["rank"] for x in csv.DictReader(open(d / "laptop.csv"))) == ["0", "1"]
    for p in written[:-1]:                                          # submit_all.sh last
        out = next(line for line in p.read_text().splitlines() if line.startswith("#SBATCH --output"))
        assert shlex.split(out)[1] == f"--output={d}/logs/{p.stem}.%j.out"


def test_a_data_set_name_with_a_dot_survives_the_emitted_sweep_and_the_overrides(tmp_path):
    table = S.load_sweep(LAPTOP, tiny(tmp_path)).table
    table["datasets"] = {"perlin.v2": {**table["datasets"]["perlin"], "dims": [8, 8, 8]}}
    table["sweep"]["datasets"] = ["perlin.v2"]
    del table["figure9"]
    sw = S.sweep_from_table(table, str(LAPTOP))
    S.emit(sw, "slurm", tmp_path / "jobs")
    assert '[datasets."perlin.v2"]' in (tmp_path / "jobs" / "sweep.toml").read_text()
    again = S.load_sweep(tmp_path / "jobs" / "sweep.toml")
    assert again.datasets == sw.datasets and list(again.table["datasets"]) == ["perlin.v2"]
    # what a --local run hands its generation child: the same data set back
    assert S.parse_override('datasets."perlin.v2".dims=[8,8,8]') == (["datasets", "perlin.v2", "dims"],
                                                                      [8, 8, 8])
    child = S.sweep_from_table(S.apply_overrides(table, S._overrides_of(sw)), str(LAPTOP))
    assert child.datasets == sw.datasets


def test_each_scheduler_log_is_one_per_job_id(tmp_path):
    """A resubmitted job writes a log of its own: Slurm %j, LSF %J, Flux {{id}},
    PBS a folder (its JOBNAME.oSEQ files)."""
    for sched, want in (("slurm", "%j"), ("lsf", "%J"), ("flux", "{{id}}"), ("pbs", "logs/")):
        sw, written = _emit(tmp_path, sched, LAPTOP, tiny(tmp_path, "sweep.ranks=[1]"))
        head = [line for line in written[0].read_text().splitlines()
                if re.match(r"#SBATCH --output|#BSUB -o|#PBS -o|# flux: --output", line)]
        assert len(head) == 1 and want in head[0], (sched, head)
        if sched == "pbs":
            assert head[0] == f"#PBS -o {tmp_path / sched / 'logs'}/"


def test_append_rows_finds_a_held_key_that_the_csv_quotes(tmp_path):
    """unless_config looks for the key in the CSV's bytes before it parses
    them: a key with a double quote is written doubled ("my""set"), and was
    missed, so the configuration was appended twice."""
    out = tmp_path / "s.csv"
    key = 'my"set.P1.R8.rep1'
    row = {"config": key, "rank": 0, "seconds": 1.0}
    assert S.append_rows(out, [row], unless_config=key) == 1
    assert '"my""set' in out.read_text()
    assert S.append_rows(out, [row], unless_config=key) == 0
    assert S.append_rows(out, [{**row, "config": "other.P1"}], unless_config="other.P1") == 1


@pytest.mark.parametrize("sched", ["slurm", "lsf", "pbs", "flux"])
def test_a_job_name_with_a_blank_is_one_word_in_every_directive(tmp_path, sched):
    """batch.job_name = "my study" (#BSUB -J my study-perlin-P2 was cut at
    the blank, #PBS -N refused it): the directives' names have none."""
    sw = S.load_sweep(LAPTOP, tiny(tmp_path, "sweep.ranks=[2]", 'batch.job_name="my study"'))
    written = S.emit(sw, sched, tmp_path / "jobs")
    flag = {"slurm": "#SBATCH --job-name=", "lsf": "#BSUB -J ", "pbs": "#PBS -N ",
            "flux": "# flux: --job-name="}[sched]
    names = [line[len(flag):] for p in written for line in p.read_text().splitlines()
             if line.startswith(flag)]
    assert names and all(n.startswith("my_study-") and " " not in n for n in names), names
