"""Benchmark of the E-step dual solvers (Eq. 6): Newton vs cvxpy vs SLSQP.

    .venv/bin/python benchmarks/estep.py            # full grid, a few minutes
    .venv/bin/python benchmarks/estep.py --quick    # N in {256, 1024}, K = 32, ~30 s

Grid: N in {256, 1024, 4096} states, K in {32, 64} particles, random instances
with an active cost bound (``safer_lit.estep.random_instance``, delta = 0.1).
Prints two markdown tables (times and accuracy; ratios) and the issue's targets
at N = 1024, K = 32, which BENCHMARKS.md records. Everything runs on one
thread: the thread variables are set before numpy is imported.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "RAYON_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import csv  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from safer_lit.estep import benchmark_solvers, speedup_rows  # noqa: E402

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
