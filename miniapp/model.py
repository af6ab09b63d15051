"""A performance model that predicts past this machine (issue 9, item 6).

Per-rank costs of each phase (the slowest rank's own seconds), as functions of
the block, the per-rank shadow grid R^3 and the image share, fitted by least
squares from a sweep CSV measured here; MPI latency and bandwidth fitted from a
micro-benchmark of the collectives the exchange and the compositing use. Then
the paper's matrix is predicted phase by phase.

The work terms (n = the volume's longest axis in vertices, P ranks, step in
voxels, W x H image; each rank holds one near-cubic block of n / P^(1/3)):

  shadow.local   a + c_local[kind]  * R^3 * n / P^(1/3) / step    (a march per
                 grid vertex through its own block; early termination lives in
                 the data set's constant)
  shadow.global  a + c_global       * R^3 * D(P)                  (D = P for
                 all-domains, P^(1/3) for block-walk: the domains a vertex's
                 light ray is tested against)
  render         a + c_render[kind] * W * H * n / P / step        (the rank's
                 pixels, ~ W H / P^(2/3), times its samples, ~ n / P^(1/3))
  shadow.exchange  the collective's alpha-beta time, plus (for runs here only)
                 a + c * bytes, this miniapp's host-side packing, fitted for the bytes the mode
                 sends (allreduce: 16 N P per rank, the paper's values and
                 positions in a P-slot array; allgather: 4 N per rank, P-fold
                 received; exit-faces: at most 3 faces of 4 R^2 to neighbours),
                 N = 2 (LW + WH + HL) = 6 R^2
  composite      a + c_composite * W * H / P + the direct send's messages:
                 (P - 1) * alpha + bytes / beta, bytes ~ 16 W H P^-(2/3)

alpha/beta: Hockney's model from the benchmark (t = alpha + m / beta for one
message; allreduce 2 log2(P) alpha + 2 m (P-1)/P / beta, Rabenseifner;
allgather log2(P) alpha + m (P-1) / beta).

Past this machine two things are assumed, and said so wherever they are used:
the network (NETWORKS, published figures, not measured) and one device speed-up
factor S (the paper's GPU against one PoCL thread here) that divides the compute
terms; S is calibrated on ONE of the paper's numbers (Perlin 2048^3, 8 ranks,
256^3 grid: 97 ms), and the others (Richtmyer-Meshkov's 753 ms, 4096^3's ~3 s)
are then predictions.

No printing here.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .errors import MiniappError, report_extra

# Published interconnect figures (assumptions, not measurements).
NETWORKS = {
    "summit": {"alpha": 1.5e-6, "beta": 12.5e9,
               "what": "Summit, dual-rail EDR InfiniBand: ~1.5 us latency, ~12.5 GB/s per rank pair (published)"},
}
PAPER_FIGURES = [   # the paper's section 5 numbers the model is held against
    {"dataset": "perlin", "dims": (2048, 2048, 2048), "ranks": 8, "resolution": 256,
     "phase": "shadow", "seconds": 0.097, "text": "97 ms, Perlin 2048^3, 8 ranks, 256^3 (calibrates S)"},
    {"dataset": "richtmyer-meshkov", "dims": (2048, 2048, 1920), "ranks": 8, "resolution": 256,
     "phase": "shadow", "seconds": 0.753, "text": "753 ms, Richtmyer-Meshkov 2048^2x1920, 8 ranks, 256^3"},
    {"dataset": "turbulence", "dims": (4096, 4096, 4096), "ranks": None, "resolution": 256,
     "phase": "shadow", "seconds": 3.0, "text": "almost 3 s, turbulence 4096^3, 256^3 (ranks not given)"},
]


class ModelError(MiniappError):
    pass


# ----------------------------------------------------------------------------- benchmark

def bench_collectives(comm, sizes=(8, 1024, 16384, 131072, 1048576), reps: int = 20) -> list[dict]:
    """Times (min over reps, max over ranks) of Sendrecv (ring neighbour),
    Allreduce (float32 sum), Allgather and Alltoall for per-rank message sizes
    in bytes. Returns rows on rank 0 ([] elsewhere)."""
    from mpi4py import MPI
    P, rank = comm.size, comm.rank
    rows = []
    for m in sizes:
        n = max(1, m // 4)
        a = np.ones(n, dtype=np.float32)
        out = np.empty_like(a)
        big = np.empty(n * P, dtype=np.float32)
        per = max(1, n // P)
        a2a = np.ones(per * P, dtype=np.float32)
        a2b = np.empty_like(a2a)
        ops = {
            "sendrecv": lambda: comm.Sendrecv(a, dest=(rank + 1) % P, recvbuf=out,
                                              source=(rank - 1) % P),
            "allreduce": lambda: comm.Allreduce(a, out, op=MPI.SUM),
            "allgather": lambda: comm.Allgather(a, big),
            "alltoall": lambda: comm.Alltoall(a2a, a2b),
        }
        for name, op in ops.items():
            op()
            best = math.inf
            for _ in range(reps):
                comm.Barrier()
                t0 = time.perf_counter()
                op()
                best = min(best, time.perf_counter() - t0)
            worst = comm.allreduce(best, op=MPI.MAX)
            rows.append({"op": name, "ranks": P, "bytes": 4 * n, "seconds": worst})
    return rows if rank == 0 else []


def write_bench(rows, path) -> Path:
    path = Path(path)
    old = list(csv.DictReader(open(path))) if path.exists() else []
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["op", "ranks", "bytes", "seconds"], lineterminator="\n")
        w.writeheader()
        w.writerows(old + rows)
    return path


def fit_network(bench_csv) -> dict:
    """alpha (s) and beta (B/s) of Hockney's model from the benchmark's rows,
    each collective's measured time against the model's, and the error."""
    rows = [dict(r, ranks=int(r["ranks"]), bytes=int(r["bytes"]), seconds=float(r["seconds"]))
            for r in csv.DictReader(open(bench_csv))]
    if not rows:
        raise ModelError(f"{bench_csv}: no benchmark rows")

    def basis(op, P, m):          # (alpha coefficient, bytes/beta coefficient)
        lg = math.log2(P) if P > 1 else 0.0
        if op == "sendrecv":
            return 1.0, m
        if op == "allreduce":
            return 2 * lg, 2 * m * (P - 1) / P
        if op == "allgather":
            return lg, m * (P - 1)
        if op == "alltoall":
            return P - 1, m * (P - 1) / P
        raise ModelError(op)
    A = np.array([basis(r["op"], r["ranks"], r["bytes"]) for r in rows])
    t = np.array([r["seconds"] for r in rows])
    w = 1.0 / t                              # relative error, not absolute
    coef, *_ = np.linalg.lstsq(A * w[:, None], t * w, rcond=None)
    alpha = max(float(coef[0]), 1e-8)
    inv_beta = max(float(coef[1]), 1e-12)
    pred = A @ np.array([alpha, inv_beta])
    err = [{"op": r["op"], "ranks": r["ranks"], "bytes": r["bytes"], "measured_s": r["seconds"],
            "model_s": float(p), "error": float(p / r["seconds"] - 1)} for r, p in zip(rows, pred)]
    return {"alpha": alpha, "beta": 1.0 / inv_beta, "points": err,
            "median_abs_error": statistics.median(abs(e["error"]) for e in err)}


def t_collective(op: str, P: int, m: float, net: dict) -> float:
    a, b = net["alpha"], net["beta"]
    lg = math.log2(P) if P > 1 else 0.0
    if P == 1:
        return 0.0
    if op == "allreduce":
        return 2 * lg * a + 2 * m * (P - 1) / P / b
    if op == "allgather":
        return lg * a + m * (P - 1) / b
    if op == "exit-faces":
        return 3 * a + m / b
    if op == "direct-send":
        return (P - 1) * a + m / b
    raise ModelError(f"unknown collective {op!r}")


# ----------------------------------------------------------------------------- terms

def exchange_bytes(mode: str, R: int, P: int) -> float:
    """Bytes one rank sends in shadow.exchange (as the CSV counts them; checked
    against it in the tests)."""
    N = 6 * R * R
    if P == 1:
        return 0.0
    if mode == "allreduce":
        return 16.0 * N * P
    if mode == "allgather":
        return 4.0 * N
    if mode == "exit-faces":
        return 4.0 * R * R * min(3, max(1, round(math.log2(P))))
    raise ModelError(f"unknown exchange {mode!r}")


def composite_bytes(W: int, H: int, P: int) -> float:
    # 16 B per RGBA float pixel; the share a rank sends, P^-0.54, fitted to the
    # bytes reports/scaling measured at 2, 4 and 8 ranks (0.69, 0.56, 0.33 of W H)
    return 0.0 if P == 1 else 16.0 * W * H * P ** -0.54


def _domains(traversal: str, P: int) -> float:
    return float(P) if traversal == "all-domains" else P ** (1.0 / 3.0)


def work_terms(phase: str, n: int, P: int, R: int, W: int, H: int, step: float,
               traversal: str) -> float:
    if phase == "shadow.local":
        return R ** 3 * n / P ** (1 / 3) / step
    if phase == "shadow.global":
        return R ** 3 * _domains(traversal, P) if P > 1 else 0.0
    if phase == "render":
        return W * H * n / P / step
    if phase == "composite":
        return W * H / P
    raise ModelError(phase)


COMPUTE_PHASES = ("shadow.local", "shadow.global", "render", "composite")
PER_KIND = ("shadow.local", "render")


@dataclass
class Model:
    """Fitted constants: per phase an intercept (s) and a per-work-unit cost (s),
    per data set kind for the phases in PER_KIND."""
    consts: dict = field(default_factory=dict)      # phase -> {kind or "*": [a, c]}
    network: dict = field(default_factory=dict)     # alpha, beta (local, fitted)
    step: float = 0.5
    fitted_on: list = field(default_factory=list)

    def phase(self, phase, kind, n, P, R, W, H, traversal="all-domains", speedup=1.0,
              net=None, exchange="allreduce") -> float:
        """One phase's seconds. With a `net` given (a machine other than this one)
        the exchange is the network's time alone: the fitted host-side packing of
        this Python miniapp is not the paper's VTK-m code's."""
        here = net is None
        net = net or self.network
        if phase == "shadow.exchange":
            if P == 1:
                return 0.0
            m = exchange_bytes(exchange, R, P)
            a, c = self.consts.get("shadow.exchange", {}).get("*", [0.0, 0.0])
            return t_collective(exchange, P, m, net) + ((a + c * m) if here else 0.0)
        key = kind if phase in PER_KIND and kind in self.consts.get(phase, {}) else "*"
        a, c = self.consts[phase][key]
        t = (a + c * work_terms(phase, n, P, R, W, H, self.step, traversal)) / speedup
        if phase == "composite":
            t += t_collective("direct-send", P, composite_bytes(W, H, P), net)
        if phase == "shadow.global" and P == 1:
            return 0.0
        return t

    def predict(self, kind, dims, P, R, W, H, traversal="all-domains", exchange="allreduce",
                speedup=1.0, net=None) -> dict:
        n = max(dims)
        out = {p: self.phase(p, kind, n, P, R, W, H, traversal, speedup, net, exchange)
               for p in ("shadow.local", "shadow.exchange", "shadow.global", "render", "composite")}
        out["shadow"] = out["shadow.local"] + out["shadow.exchange"] + out["shadow.global"]
        out["render_composite"] = out["render"] + out["composite"]
        return out

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=1)


def _configs_from_csv(paths) -> list[dict]:
    """Per configuration (sweep `config` without the repeat): medians over repeats
    of the slowest rank's seconds per phase (set-up phases from frame 0, per-frame
    phases the median over frames after the first)."""
    runs: dict[tuple, dict] = {}
    for path in paths:
        for r in csv.DictReader(open(path)):
            key = (r["config"], r.get("repeat", "1"))
            run = runs.setdefault(key, {"row": r, "vals": {}})
            ph, fr = r["phase"], int(r["frame"])
            run["vals"].setdefault((ph, fr), []).append(float(r["seconds"]))
    per: dict[str, dict] = {}
    for (cfg, rep), run in runs.items():
        r = run["row"]
        base = cfg.rsplit(".rep", 1)[0]
        frames = sorted({f for (_, f) in run["vals"]})
        later = frames[1:] or frames
        m = {}
        for ph in ("shadow.local", "shadow.exchange", "shadow.global"):
            if (ph, 0) in run["vals"]:
                m[ph] = max(run["vals"][(ph, 0)])
        for ph in ("render", "composite"):
            m[ph] = statistics.median(max(run["vals"][(ph, f)]) for f in later if (ph, f) in run["vals"])
        d = per.setdefault(base, {"kind": r.get("kind") or r["dataset"], "dataset": r["dataset"],
                                  "dims": tuple(int(x) for x in r["dims"].split("x")),
                                  "ranks": int(r["ranks"]), "R": int(r["shadow_resolution"].split("x")[0]),
                                  "W": int(r["width"]), "H": int(r["height"]),
                                  "traversal": r["traversal"] or "all-domains",
                                  "exchange": r["exchange"] or "allreduce", "reps": []})
        d["reps"].append(m)
    out = []
    for base, d in per.items():
        med = {ph: statistics.median(m[ph] for m in d["reps"] if ph in m)
               for ph in d["reps"][0]}
        out.append({**{k: v for k, v in d.items() if k != "reps"}, "config": base, "measured": med,
                    "repeats": len(d["reps"])})
    return out


def fit(paths, network: dict, step: float = 0.5, max_ranks: int | None = None) -> Model:
    """Least squares (relative error) per phase, from the configurations with
    at most max_ranks ranks."""
    cfgs = [c for c in _configs_from_csv(paths) if max_ranks is None or c["ranks"] <= max_ranks]
    if not cfgs:
        raise ModelError("no configurations to fit")
    m = Model(network=network, step=step, fitted_on=sorted({c["config"] for c in cfgs}))
    for ph in COMPUTE_PHASES:
        groups = {}
        for c in cfgs:
            if ph not in c["measured"] or (ph == "shadow.global" and c["ranks"] == 1):
                continue
            k = c["kind"] if ph in PER_KIND else "*"
            groups.setdefault(k, []).append(c)
        m.consts[ph] = {}
        allpts = []
        for k, cs in groups.items():
            X = np.array([work_terms(ph, max(c["dims"]), c["ranks"], c["R"], c["W"], c["H"], step,
                                     c["traversal"]) for c in cs])
            t = np.array([c["measured"][ph] for c in cs])
            if ph == "composite":   # the message part is the network's
                t = np.maximum(t - np.array([t_collective("direct-send", c["ranks"],
                               composite_bytes(c["W"], c["H"], c["ranks"]), network) for c in cs]), 0)
            m.consts[ph][k] = _fit_line(X, t)
            allpts += list(zip(X, t))
        if ph in PER_KIND and allpts and "*" not in m.consts[ph]:
            X, t = map(np.array, zip(*allpts))
            m.consts[ph]["*"] = _fit_line(X, t)
    # the exchange's host-side cost (packing, Python) beyond the network's alpha-beta time
    xs = [(exchange_bytes(c["exchange"], c["R"], c["ranks"]),
           max(c["measured"]["shadow.exchange"] - t_collective(
               c["exchange"], c["ranks"], exchange_bytes(c["exchange"], c["R"], c["ranks"]), network), 0.0))
          for c in cfgs if c["ranks"] > 1 and "shadow.exchange" in c["measured"]]
    if xs:
        X, t = map(np.array, zip(*xs))
        m.consts["shadow.exchange"] = {"*": _fit_line(X, t)}
    return m


def _fit_line(X, t) -> list[float]:
    """t ~ a + c X, a, c >= 0, relative least squares."""
    t = np.maximum(np.asarray(t, float), 1e-6)
    X = np.asarray(X, float)
    w = 1.0 / t
    A = np.stack([np.ones_like(X), X], axis=1) * w[:, None]
    (a, c), *_ = np.linalg.lstsq(A, t * w, rcond=None)
    if c < 0:
        a, c = float(np.median(t)), 0.0
    if a < 0:
        a, c = 0.0, float(np.sum(X * t * w * w) / np.sum(X * X * w * w))
    return [float(a), float(c)]


def validate(model: Model, paths, min_ranks: int | None = None) -> list[dict]:
    """Measured against predicted per configuration and phase (those with at
    least min_ranks ranks: the held-out ones when the fit stopped below)."""
    out = []
    for c in _configs_from_csv(paths):
        if min_ranks is not None and c["ranks"] < min_ranks:
            continue
        pred = model.predict(c["kind"], c["dims"], c["ranks"], c["R"], c["W"], c["H"],
                             c["traversal"], c["exchange"])
        for ph, v in c["measured"].items():
            if ph == "shadow.global" and c["ranks"] == 1:
                continue
            out.append({"config": c["config"], "kind": c["kind"], "ranks": c["ranks"], "R": c["R"],
                        "phase": ph, "measured_s": v, "model_s": pred[ph],
                        "error": pred[ph] / v - 1 if v > 0 else math.nan})
    return out


def calibrate_speedup(model: Model, net: dict) -> float:
    """S such that the model gives the paper's 97 ms for Perlin 2048^3 on 8 ranks
    at 256^3 (the shadow phases; the exchange is the network's, not divided)."""
    f = PAPER_FIGURES[0]
    comp = sum(model.phase(p, "perlin", max(f["dims"]), f["ranks"], f["resolution"], 1024, 1024,
                           "all-domains", 1.0, net) for p in ("shadow.local", "shadow.global"))
    ex = model.phase("shadow.exchange", "perlin", max(f["dims"]), f["ranks"], f["resolution"],
                     1024, 1024, "all-domains", 1.0, net)
    if f["seconds"] <= ex:
        raise ModelError("the exchange alone exceeds the paper's 97 ms: cannot calibrate")
    return comp / (f["seconds"] - ex)


def paper_predictions(model: Model, sweep, net_name: str = "summit", speedup: float | None = None,
                      exchanges=("allreduce", "allgather", "exit-faces"),
                      traversals=("all-domains", "block-walk")) -> dict:
    """The paper's matrix, phase by phase, on the assumed network with the
    device speed-up S; the first P at which each phase stops scaling."""
    net = NETWORKS[net_name]
    S = speedup if speedup is not None else calibrate_speedup(model, net)
    rows = []
    for name, spec in sweep.datasets.items():
        for R in sweep.resolutions:
            for ex in exchanges:
                for tr in traversals:
                    for P in sweep.ranks:
                        p = model.predict(spec.kind, spec.dims, P, R, sweep.width, sweep.height,
                                          tr, ex, S, net)
                        rows.append({"dataset": name, "kind": spec.kind,
                                     "dims": "x".join(map(str, spec.dims)), "resolution": R,
                                     "exchange": ex, "traversal": tr, "ranks": P, **p})
    stops = []
    for name in sweep.datasets:
        for R in sweep.resolutions:
            for ex in exchanges:
                for tr in traversals:
                    sel = sorted((r for r in rows if (r["dataset"], r["resolution"], r["exchange"],
                                                       r["traversal"]) == (name, R, ex, tr)),
                                 key=lambda r: r["ranks"])
                    for ph in ("shadow.local", "shadow.exchange", "shadow.global", "render",
                               "composite", "shadow"):
                        first = next((b["ranks"] for a, b in zip(sel, sel[1:]) if b[ph] > a[ph] * 0.98),
                                     None)
                        stops.append({"dataset": name, "resolution": R, "exchange": ex,
                                      "traversal": tr, "phase": ph, "stops_at": first})
    checks = []
    for f in PAPER_FIGURES:
        spec = next((s for s in sweep.datasets.values() if s.kind == f["dataset"]), None)
        if spec is None:
            continue
        Ps = [f["ranks"]] if f["ranks"] else list(sweep.ranks)
        preds = {P: model.predict(spec.kind, f["dims"], P, f["resolution"], sweep.width,
                                  sweep.height, "all-domains", "allreduce", S, net)["shadow"] for P in Ps}
        checks.append({**{k: v for k, v in f.items() if k != "dims"},
                       "dims": "x".join(map(str, f["dims"])), "model_s": preds})
    return {"network": net, "speedup": S, "rows": rows, "stops": stops, "checks": checks}


# ----------------------------------------------------------------------------- report

def _ms(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{1e3 * v:.1f}"


def write_model_report(sweep_csvs, bench_csv, paper_sweep, out_dir, fit_max_ranks: int = 2,
                       step: float = 0.5) -> list[Path]:
    """Fit (configurations with <= fit_max_ranks ranks), validate on every
    configuration (those above are held out), predict the paper's matrix; write
    model.json, validation.csv, paper_predictions.csv, model.md and model.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    netfit = fit_network(bench_csv)
    local_net = {"alpha": netfit["alpha"], "beta": netfit["beta"]}
    model = fit(sweep_csvs, local_net, step, max_ranks=fit_max_ranks)
    val = validate(model, sweep_csvs)
    pred = paper_predictions(model, paper_sweep)
    p = out / "model.json"
    p.write_text(json.dumps({"model": asdict(model), "network_fit": netfit,
                             "speedup": pred["speedup"], "network": pred["network"]}, indent=1))
    written = [p, _write_rows(out / "validation.csv", val),
               _write_rows(out / "paper_predictions.csv", pred["rows"])]
    L = (_validation_lines(netfit, val, fit_max_ranks) + _paper_lines(pred, paper_sweep)
         + _stops_lines(pred, paper_sweep))
    p = out / "model.md"
    p.write_text("\n".join(L))
    written.append(p)
    written.append(_plot_model(val, pred, paper_sweep, out / "model.png", fit_max_ranks))
    return written


def _write_rows(path: Path, rows) -> Path:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return path


def _err_stats(sel):
    e = [abs(v["error"]) for v in sel if not math.isnan(v["error"])]
    return (statistics.median(e), max(e), len(e)) if e else (math.nan, math.nan, 0)


def _validation_lines(netfit, val, fit_max_ranks) -> list[str]:
    held = [v for v in val if v["ranks"] > fit_max_ranks]
    inside = [v for v in val if v["ranks"] <= fit_max_ranks]
    L = ["# Performance model: fitted here, predicting the paper's matrix", "",
         "The terms and their assumptions are in `miniapp/model.py`'s docstring. Fitted by "
         f"relative least squares on the configurations with at most {fit_max_ranks} ranks "
         "(one single-threaded PoCL device per rank, one rank per core); the ones with more "
         "ranks are held out (oversubscribed on this 2-core machine, so the model, which "
         "assumes a core per rank, is expected to under-predict them).", "",
         f"MPI (Hockney) from the collectives micro-benchmark here: alpha = "
         f"{netfit['alpha'] * 1e6:.2f} us, beta = {netfit['beta'] / 1e9:.2f} GB/s; median "
         f"|error| of the benchmark's own points {100 * netfit['median_abs_error']:.0f}% "
         f"({len(netfit['points'])} points).", "",
         "## Validation on the runs measured here", "",
         "| phase | fitted configs: median / max abs error | held out (more ranks): median / max |",
         "|---|---|---|"]
    for ph in ("shadow.local", "shadow.exchange", "shadow.global", "render", "composite"):
        a = _err_stats([v for v in inside if v["phase"] == ph])
        b = _err_stats([v for v in held if v["phase"] == ph])
        L.append(f"| {ph} | {100 * a[0]:.0f}% / {100 * a[1]:.0f}% (n={a[2]}) "
                 f"| {100 * b[0]:.0f}% / {100 * b[1]:.0f}% (n={b[2]}) |")
    return L


def _paper_lines(pred, paper_sweep) -> list[str]:
    L = ["", "## The paper's matrix", "",
         f"Network assumed: {pred['network']['what']}. Device speed-up S = "
         f"{pred['speedup']:.0f} (a V100 against one PoCL thread of this machine), calibrated "
         "on the paper's Perlin 97 ms alone; every other number below is a prediction.", "",
         "| paper's figure | paper | model (shadow phases) |", "|---|---|---|"]
    for c in pred["checks"]:
        ms = ", ".join(f"{P} ranks: {_ms(v)} ms" for P, v in c["model_s"].items())
        L.append(f"| {c['text']} | {_ms(c['seconds'])} ms | {ms} |")
    L += ["", "Predicted shadow phases (ms) at the paper's 256^3 grid, allreduce and all-domains "
          "(the paper's), against ranks:", "",
          "| data set | " + " | ".join(f"P={P}" for P in paper_sweep.ranks) + " |",
          "|---|" + "---|" * len(paper_sweep.ranks)]
    for name in paper_sweep.datasets:
        vals = [next(r for r in pred["rows"] if (r["dataset"], r["resolution"], r["exchange"],
                                                 r["traversal"], r["ranks"]) ==
                     (name, max(paper_sweep.resolutions), "allreduce", "all-domains", P))
                for P in paper_sweep.ranks]
        L.append(f"| {name} | " + " | ".join(
            f"{_ms(v['shadow'])} (x {_ms(v['shadow.exchange'])}, g {_ms(v['shadow.global'])})"
            for v in vals) + " |")
    return L


def _stops_lines(pred, paper_sweep) -> list[str]:
    L = ["", "(x: the exchange, g: the global phase, both inside the total.)", "",
         "Where each phase stops scaling (the first P in the matrix at which it no longer "
         "falls), 256^3 grid, Perlin:", "",
         "| exchange | traversal | shadow.local | shadow.exchange | shadow.global | render | composite | shadow total |",
         "|---|---|---|---|---|---|---|---|"]
    name0 = next((n for n, s in paper_sweep.datasets.items() if s.kind == "perlin"),
                 next(iter(paper_sweep.datasets)))
    for ex in ("allreduce", "allgather", "exit-faces"):
        for tr in ("all-domains", "block-walk"):
            st = {s["phase"]: s["stops_at"] for s in pred["stops"]
                  if (s["dataset"], s["resolution"], s["exchange"], s["traversal"]) ==
                  (name0, max(paper_sweep.resolutions), ex, tr)}
            L.append(f"| {ex} | {tr} | " + " | ".join(
                str(st.get(ph) or "scales") for ph in ("shadow.local", "shadow.exchange",
                                                       "shadow.global", "render", "composite",
                                                       "shadow")) + " |")
    L.append("")
    return L


def _plot_model(val, pred, paper_sweep, path, fit_max_ranks) -> Path:
    report_extra("matplotlib")
    import matplotlib
    matplotlib.use("Agg")
    from matplotlib.figure import Figure
    fig = Figure(figsize=(12, 4.6), layout="constrained")
    a1, a2 = fig.subplots(1, 2)
    cols = {"shadow.local": "#4c72b0", "shadow.exchange": "#dd8452", "shadow.global": "#55a868",
            "render": "#8c8c8c", "composite": "#c44e52"}
    for ph, col in cols.items():
        sel = [v for v in val if v["phase"] == ph and v["measured_s"] > 0]
        for held, mk in ((False, "o"), (True, "x")):
            s = [v for v in sel if (v["ranks"] > fit_max_ranks) == held]
            if s:
                a1.scatter([1e3 * v["measured_s"] for v in s], [1e3 * v["model_s"] for v in s],
                           color=col, marker=mk, s=18,
                           label=f"{ph}{' (held out)' if held else ''}")
    lo = max(1e-3, min(1e3 * v["measured_s"] for v in val if v["measured_s"] > 0))
    hi = max(1e3 * v["measured_s"] for v in val)
    a1.plot([lo, hi], [lo, hi], color="black", linewidth=0.8)
    a1.set_xscale("log"); a1.set_yscale("log")
    a1.set_xlabel("measured here (ms, slowest rank, median of repeats)")
    a1.set_ylabel("model (ms)")
    a1.set_title(f"validation: fitted on <= {fit_max_ranks} ranks", fontsize=10)
    a1.legend(fontsize=6, ncols=2)
    a1.grid(alpha=0.3, which="both")
    R = max(paper_sweep.resolutions)
    for name, spec in paper_sweep.datasets.items():
        for ex, ls in (("allreduce", "-"), ("exit-faces", ":")):
            pts = sorted((r for r in pred["rows"] if (r["dataset"], r["resolution"], r["exchange"],
                                                     r["traversal"]) == (name, R, ex, "all-domains")),
                         key=lambda r: r["ranks"])
            a2.plot([r["ranks"] for r in pts], [1e3 * r["shadow"] for r in pts], linestyle=ls,
                    marker="o", markersize=3, label=f"{name}, {ex}")
    for c in pred["checks"]:
        if c["ranks"]:
            a2.scatter([c["ranks"]], [1e3 * c["seconds"]], marker="*", s=90, color="black", zorder=5)
            a2.annotate(f"paper {_ms(c['seconds'])} ms", (c["ranks"], 1e3 * c["seconds"]),
                        fontsize=7, xytext=(4, 4), textcoords="offset points")
        else:
            a2.axhline(1e3 * c["seconds"], color="black", linewidth=0.6, linestyle="--")
            a2.annotate("paper: ~3 s, 4096^3", (paper_sweep.ranks[0], 1e3 * c["seconds"]),
                        fontsize=7, xytext=(2, 3), textcoords="offset points")
    a2.set_xscale("log", base=2); a2.set_yscale("log")
    a2.set_xticks(paper_sweep.ranks, [str(p) for p in paper_sweep.ranks])
    a2.set_xlabel("MPI ranks (the paper's matrix)")
    a2.set_ylabel("predicted shadow phases (ms)")
    a2.set_title(f"prediction at {R}^3, S = {pred['speedup']:.0f}, {pred['network']['what'][:40]}...",
                 fontsize=9)
    a2.legend(fontsize=6)
    a2.grid(alpha=0.3, which="both")
    fig.savefig(path, dpi=110)
    return Path(path)
