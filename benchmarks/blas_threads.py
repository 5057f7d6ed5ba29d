"""``solve_dual`` in the caller's default environment against one BLAS thread (issue 24, item 1).

    .venv/bin/python benchmarks/blas_threads.py              # 3 rounds, 40 solves each
    .venv/bin/python benchmarks/blas_threads.py --rounds 5

The E-step's dual solve at the training shape of the ``paper`` budget (N = 1024 states,
K = 32 particles, ``estep.random_instance``, warm-started as in training) is timed in fresh
subprocesses, round after round so that machine load hits all alike:

* ``default``: the thread variables (``OPENBLAS_NUM_THREADS``, ``OMP_NUM_THREADS``,
  ``MKL_NUM_THREADS``) removed from the environment, as in a user's own Jupyter;
* ``1 thread``: the three set to 1, as ``make`` and the notebooks set them;
* ``default, unlimited``: as ``default``, but calling the solver without its
  ``safer_lit.blas.one_blas_thread`` limiter (``solve_dual.__wrapped__``): the code before.

Each subprocess prints the median ms per solve and a SHA-256 of the weights q* it found;
equal digests mean the limiter changes no number. ``--json`` prints the figures for
``benchmarks/bench.py``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
VARIANTS = {"default": ("unset", True), "1 thread": ("1", True),
            "default, unlimited": ("unset", False)}


def one(limited: bool, solves: int, n: int = 1024, k: int = 32) -> dict:
    """Median seconds of ``solves`` solves in this process, and the digest of q*."""
    from safer_lit import estep

    inst = estep.random_instance(n, k, seed=0)
    args = inst.args()
    fn = estep.solve_dual if limited else estep.solve_dual.__wrapped__
    sol = fn(*args)
    warm = (sol.eta, sol.lam)
    times = []
    for _ in range(solves):
        t = time.perf_counter()
        sol = fn(*args, init=warm)
        times.append(time.perf_counter() - t)
    from safer_lit.blas import blas_libraries

    return {"median_s": statistics.median(times),
            "threads": [lib.get_num_threads() for lib in blas_libraries()],
            "q_sha256": hashlib.sha256(sol.q.tobytes()).hexdigest()}


def run_variant(name: str, solves: int) -> dict:
    threads, limited = VARIANTS[name]
    env = {k: v for k, v in os.environ.items() if k not in THREAD_VARS}
    if threads != "unset":
        env.update({k: threads for k in THREAD_VARS})
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", "limited" if limited else "raw",
           "--solves", str(solves)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure(rounds: int = 3, solves: int = 40) -> dict:
    """Per variant: the median over rounds of each subprocess's median ms, and the digests."""
    got: dict[str, list[dict]] = {name: [] for name in VARIANTS}
    for _ in range(rounds):
        for name in VARIANTS:
            got[name].append(run_variant(name, solves))
    return {name: {"ms": 1e3 * statistics.median(r["median_s"] for r in rs),
                   "ms_rounds": [1e3 * r["median_s"] for r in rs],
                   "pool_threads": rs[0]["threads"],
                   "digests": sorted({r["q_sha256"] for r in rs})} for name, rs in got.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--solves", type=int, default=40, help="timed solves per subprocess")
    parser.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    parser.add_argument("--one", choices=("limited", "raw"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one == "limited", args.solves)))
        return
    import _common

    t0 = time.perf_counter()
    res = measure(args.rounds, args.solves)
    if args.json:
        print(json.dumps(res))
        return
    print(_common.machine_line(f"solve_dual N=1024 K=32, {args.rounds} rounds x {args.solves} "
                               f"warm solves per subprocess", t0).replace("| 1 thread |", "|"))
    print()
    print("| environment | BLAS pool threads seen by the solver's caller | median ms per solve | "
          "per round | q* digest |")
    print("|---|---|---:|---|---|")
    for name, r in res.items():
        rounds = ", ".join(f"{x:.2f}" for x in r["ms_rounds"])
        print(f"| {name} | {r['pool_threads']} | {r['ms']:.2f} | {rounds} | "
              f"{', '.join(d[:12] for d in r['digests'])} |")
    one_t = res["1 thread"]["ms"]
    print(f"\ndefault / 1 thread = {res['default']['ms'] / one_t:.2f}x (target <= 1.2x); "
          f"unlimited default / 1 thread = {res['default, unlimited']['ms'] / one_t:.2f}x")
    same = res["default"]["digests"] == res["1 thread"]["digests"] and len(res["1 thread"]["digests"]) == 1
    print("q* with the limiter: bitwise the 1-thread q* in both environments" if same
          else "q* with the limiter DIFFERS from the 1-thread q*")
    if res["default, unlimited"]["digests"] != res["1 thread"]["digests"]:
        print("(the unlimited multi-threaded solve gives other bits: OpenBLAS splits its sums)")


if __name__ == "__main__":
    main()
