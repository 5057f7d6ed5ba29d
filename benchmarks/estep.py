"""Benchmark of the E-step dual solvers (Eq. 6): Newton vs cvxpy vs SLSQP.

    .venv/bin/python benchmarks/estep.py            # full grid, a few minutes
    .venv/bin/python benchmarks/estep.py --quick    # N in {256, 1024}, K = 32, ~30 s

Grid: N in {256, 1024, 4096} states, K in {32, 64} particles, random instances
with an active cost bound (``safer_lit.estep.random_instance``, delta = 0.1).
Prints two markdown tables (times and accuracy; ratios) and the issue's targets
at N = 1024, K = 32, which BENCHMARKS.md records. Everything runs on one
thread: the thread variables are set before numpy is imported. The harness,
:func:`benchmark_solvers` and :func:`speedup_rows`, is defined here; the solvers
it times are :mod:`safer_lit.estep`'s and :mod:`safer_lit.estep_reference`'s.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import datetime  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from typing import Any, Callable  # noqa: E402

import numpy as np  # noqa: E402

from safer_lit.estep import (CVXPY_TIGHT, DualSolution, dual, dual_cvxpy,  # noqa: E402
                             primal_cvxpy, random_instance, solve_dual, solve_dual_slsqp)

SOLVERS = ("newton", "newton-warm", "slsqp-cvpo", "slsqp-cvpo-warm", "slsqp-cvpo-fast",
           "slsqp-tight", "cvxpy", "cvxpy-tight")
"""Solvers timed by :func:`benchmark_solvers`."""


def _solver_calls(args: tuple, warm: tuple[float, float]) -> dict[str, Callable[[], DualSolution]]:
    return {
        "newton": lambda: solve_dual(*args),
        "newton-warm": lambda: solve_dual(*args, init=warm),
        "slsqp-cvpo": lambda: solve_dual_slsqp(*args),
        "slsqp-cvpo-warm": lambda: solve_dual_slsqp(*args, x0=warm),
        "slsqp-cvpo-fast": lambda: solve_dual_slsqp(*args, evaluator="fast"),
        "slsqp-tight": lambda: solve_dual_slsqp(*args, ftol=1e-12, maxiter=200, evaluator="fast"),
        "cvxpy": lambda: dual_cvxpy(*args),
        "cvxpy-tight": lambda: dual_cvxpy(*args, **CVXPY_TIGHT),
    }


def benchmark_solvers(n_states: int, n_particles: int, *, instances: int = 2, repeats: int = 5,
                      reference_repeats: int = 1, seed: int = 0, delta: float = 0.1,
                      regime: str = "active", solvers: tuple[str, ...] = SOLVERS,
                      progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Median solve time and accuracy of each solver on random instances of one size.

    Solvers (:data:`SOLVERS`):

    - ``newton``: :func:`solve_dual`, cold start;
    - ``slsqp-cvpo``: SLSQP with the public CVPO code's settings, cold start
      (0.1, 0.1), and the natural evaluator;
    - ``newton-warm``, ``slsqp-cvpo-warm``: both started from the solution of a
      sibling instance of the same distribution, as training starts from the
      previous batch's solution (CVPO warm-starts SLSQP so);
    - ``slsqp-cvpo-fast``: CVPO's settings on the package's one-pass evaluator,
      which separates the algorithm from the array layout;
    - ``slsqp-tight``: ``ftol`` 1e-12, up to 200 iterations, fast evaluator;
    - ``cvxpy``: :func:`dual_cvxpy` with Clarabel's default tolerances;
    - ``cvxpy-tight``: tolerances :data:`CVXPY_TIGHT`; its solution is the
      accuracy reference.

    cvxpy times are wall times including cvxpy's compilation; ``clarabel_s``
    is Clarabel's own share.

    On each of ``instances`` instances (seeds ``seed, seed + 1, ...``) the
    fast solvers run ``repeats`` times in turn (interleaved, so machine noise
    hits all alike) and the cvxpy ones ``reference_repeats`` times. A row per
    solver gives the median time over all runs, the median iterations, and the
    worst accuracy over instances: ``rel_gap = (g(solver) - g(ref)) / |g(ref)|``
    with both points evaluated by :func:`dual` (negative: better than the
    reference), ``kl_violation = max(KL - delta, 0)`` and ``cost_violation =
    max(E_q[Q_c] - kappa, 0) / spread(Q_c)``. numpy runs on one thread when the
    caller set ``OMP_NUM_THREADS=1`` before importing it (this script does).
    """
    unknown = set(solvers) - set(SOLVERS)
    if unknown:
        raise ValueError(f"unknown solvers {sorted(unknown)}; choose from {SOLVERS}")
    if "cvxpy-tight" not in solvers:
        solvers = (*solvers, "cvxpy-tight")
    times: dict[str, list[float]] = {name: [] for name in solvers}
    stats: dict[str, list[dict[str, float]]] = {name: [] for name in solvers}
    for i in range(instances):
        inst = random_instance(n_states, n_particles, seed=seed + i, regime=regime, delta=delta)
        args = inst.args()
        # warm start as in training: the solution for the previous batch, here a
        # sibling instance of the same distribution
        sibling = random_instance(n_states, n_particles, seed=seed + i + 10_000, regime=regime,
                                  delta=delta)
        prev = solve_dual(*sibling.args())
        calls = _solver_calls(args, (prev.eta, prev.lam))
        last: dict[str, DualSolution] = {}
        order = [(name, repeats) for name in solvers if not name.startswith("cvxpy")]
        order += [(name, reference_repeats) for name in solvers if name.startswith("cvxpy")]
        for rep in range(max(repeats, reference_repeats)):
            for name, reps in order:
                if rep >= reps:
                    continue
                if progress is not None and rep == 0:
                    progress(f"N={n_states} K={n_particles} instance {i}: {name}")
                t0 = time.perf_counter()
                last[name] = calls[name]()
                times[name].append(time.perf_counter() - t0)
        ref = last["cvxpy-tight"]
        if ref.status != "optimal":              # (Clarabel can fail; then the primal)
            ref = primal_cvxpy(*args, **CVXPY_TIGHT)
        g_ref = dual(ref.eta, ref.lam, *args).value
        spread_c = float(np.ptp(inst.q_c, axis=1).max())
        for name, sol in last.items():
            finite = math.isfinite(sol.eta) and math.isfinite(sol.lam)
            g = dual(max(sol.eta, 0.0), sol.lam, *args).value if finite else math.nan
            stats[name].append({
                "rel_gap": (g - g_ref) / abs(g_ref),
                "kl_violation": max(sol.kl - inst.delta, 0.0),
                "cost_violation": max(sol.cost - inst.kappa, 0.0) / spread_c,
                "iterations": sol.iterations,
                "clarabel_s": sol.solver_time if sol.solver_time is not None else math.nan,
                "ok": float(sol.status == "optimal"),
            })
    rows = []
    for name in solvers:
        st = stats[name]
        worst = max(st, key=lambda d: abs(d["rel_gap"]) if math.isfinite(d["rel_gap"]) else math.inf)
        rows.append({
            "N": n_states, "K": n_particles, "solver": name,
            "median_s": statistics.median(times[name]), "runs": len(times[name]),
            "rel_gap": worst["rel_gap"],
            "kl_violation": max(d["kl_violation"] for d in st),
            "cost_violation": max(d["cost_violation"] for d in st),
            "iterations": statistics.median(d["iterations"] for d in st),
            "clarabel_s": statistics.median(d["clarabel_s"] for d in st),
            "all_optimal": all(d["ok"] for d in st),
        })
    return rows


def speedup_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (N, K): each solver's median time divided by the Newton solver's."""
    out = []
    for key in sorted({(r["N"], r["K"]) for r in rows}):
        group = {r["solver"]: r for r in rows if (r["N"], r["K"]) == key}
        base = group["newton"]["median_s"]
        entry: dict[str, Any] = {"N": key[0], "K": key[1], "newton_ms": 1e3 * base}
        for name, r in group.items():
            if name != "newton":
                entry[f"{name} / newton"] = r["median_s"] / base
        out.append(entry)
    return out


FULL_GRID = [(n, k) for n in (256, 1024, 4096) for k in (32, 64)]
QUICK_GRID = [(256, 32), (1024, 32)]
TARGET = (1024, 32)


def _fmt(x: float, digits: int = 3) -> str:
    return f"{x:.{digits}g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


def _tables(rows) -> str:
    lines = ["| N | K | solver | median time | runs | iterations | rel. dual gap | "
             "KL violation | cost violation |",
             "|---:|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        t = r["median_s"]
        t_txt = f"{1e3 * t:.3g} ms" if t < 1 else f"{t:.3g} s"
        if r["solver"].startswith("cvxpy") and r["clarabel_s"] == r["clarabel_s"]:
            t_txt += f" (Clarabel {r['clarabel_s']:.3g} s)"
        lines.append(f"| {r['N']} | {r['K']} | {r['solver']} | {t_txt} | {r['runs']} | "
                     f"{_fmt(r['iterations'])} | {r['rel_gap']:.1e} | {r['kl_violation']:.1e} | "
                     f"{r['cost_violation']:.1e} |")
    ratios = speedup_rows(rows)
    names = [key for key in ratios[0] if key.endswith("/ newton")]
    lines += ["", "| N | K | newton | " + " | ".join(names) + " |",
              "|---:|---:|---:|" + "---:|" * len(names)]
    for r in ratios:
        lines.append(f"| {r['N']} | {r['K']} | {r['newton_ms']:.3g} ms | "
                     + " | ".join(f"{r[n]:.1f}x" for n in names) + " |")
    return "\n".join(lines)


def _targets(rows) -> str:
    group = {r["solver"]: r for r in rows if (r["N"], r["K"]) == TARGET}
    if not group:
        return ""
    base = group["newton"]["median_s"]
    checks = [
        ("newton >= 100x faster than cvxpy (wall)", group["cvxpy"]["median_s"] / base, 100),
        ("newton >= 10x faster than SLSQP (CVPO settings)",
         group["slsqp-cvpo"]["median_s"] / base, 10),
    ]
    out = [f"Targets at N={TARGET[0]}, K={TARGET[1]}:"]
    for text, ratio, need in checks:
        out.append(f"  {'PASS' if ratio >= need else 'FAIL'}  {text}: {ratio:.1f}x")
    gap = abs(group["newton"]["rel_gap"])
    out.append(f"  {'PASS' if gap < 1e-6 else 'FAIL'}  newton relative dual gap < 1e-6: {gap:.1e}")
    warm = group["slsqp-cvpo-warm"]["median_s"] / group["newton-warm"]["median_s"]
    out.append(f"  (not a target) warm-started SLSQP / warm-started newton: {warm:.1f}x; SLSQP "
               f"stops after {group['slsqp-cvpo-warm']['iterations']:.0f} iteration(s), gap "
               f"{group['slsqp-cvpo-warm']['rel_gap']:.1e}")
    out.append(f"  (for reference: SLSQP on the same fast evaluator "
               f"{group['slsqp-cvpo-fast']['median_s'] / base:.1f}x, converged SLSQP "
               f"{group['slsqp-tight']['median_s'] / base:.1f}x, cvxpy solver time alone "
               f"{group['cvxpy']['clarabel_s'] / base:.0f}x)")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small grid (N in {256, 1024}, K = 32)")
    parser.add_argument("--instances", type=int, default=None,
                        help="random instances per grid point (default 3, quick 2)")
    parser.add_argument("--repeats", type=int, default=None,
                        help="runs of each fast solver per instance (default 7, quick 5)")
    parser.add_argument("--cvxpy-repeats", type=int, default=1, help="runs of each cvxpy solve")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--csv", default=None, help="also write the rows to this CSV file")
    args = parser.parse_args(argv)
    grid = QUICK_GRID if args.quick else FULL_GRID
    instances = args.instances or (2 if args.quick else 3)
    repeats = args.repeats or (5 if args.quick else 7)

    started = time.perf_counter()
    rows = []
    for n, k in grid:
        rows += benchmark_solvers(n, k, instances=instances, repeats=repeats,
                                  reference_repeats=args.cvxpy_repeats, seed=args.seed,
                                  progress=lambda msg: print(f"  {msg}", file=sys.stderr, flush=True))
    elapsed = time.perf_counter() - started

    import numpy
    import scipy
    import cvxpy
    print(f"# E-step benchmark, {datetime.date.today().isoformat()}")
    print(f"command: {' '.join(['python', 'benchmarks/estep.py', *(argv or sys.argv[1:])])}")
    print(f"machine: {platform.processor() or platform.machine()}, nproc {os.cpu_count()}, "
          f"1 thread; python {platform.python_version()}, numpy {numpy.__version__}, "
          f"scipy {scipy.__version__}, cvxpy {cvxpy.__version__}")
    print(f"{instances} instances per size, fast solvers {repeats} runs each, cvxpy "
          f"{args.cvxpy_repeats}; total {elapsed:.0f} s\n")
    print(_tables(rows))
    print()
    print(_targets(rows))
    if args.csv:
        with open(args.csv, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
