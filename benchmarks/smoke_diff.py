"""How much each M-step/optimizer lever changes a run's numbers, next to seed noise.

    .venv/bin/python benchmarks/smoke_diff.py                        # smoke budget, 2 epochs
    .venv/bin/python benchmarks/smoke_diff.py --budget matched --epochs 2

Trains CVPO-vanilla and SAFER on Ball-Circle, each in a fresh subprocess, without issue 24's
levers (``mstep.loss_impl="terms"``, ``foreach`` Adam: the path before they became the
defaults) and with each lever of ``benchmarks/mstep_levers.py`` that changes numbers
(``mstep.loss_impl="fused"``, ``fused_adam``, both, which is today's default,
``mstep.loss_impl="compiled"``; ``--levers`` picks some), and once more with seed 1 and no
levers (the scale of seed noise). Every other field is the default. ``smoke`` is the smoke
budget; ``matched`` the peer's matched settings at the ``small`` budget (``_common.MATCHED``).
For each run it prints the largest relative difference from the run without levers over the
progress columns (timing columns left out), ``|x - x_base| / max(|x_base|, 1e-8)``, and the
column where it occurs.
Not a timing benchmark (``make bench`` skips it).
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

BASE = "no levers"
LEVERS = {BASE: {"mstep.loss_impl": "terms", "fused_adam": False},
          "fused loss": {"mstep.loss_impl": "fused", "fused_adam": False},
          "fused Adam": {"mstep.loss_impl": "terms", "fused_adam": True},
          "fused loss + Adam (the default)": {"mstep.loss_impl": "fused", "fused_adam": True},
          "compiled loss": {"mstep.loss_impl": "compiled", "fused_adam": False}}
"""Run name -> the overrides it sets; :data:`BASE` is the reference of the differences."""
TIMING = {"wall_time", "steps_per_s"}


def one(method: str, budget: str, epochs: int, seed: int, overrides: dict, out: Path) -> list[dict]:
    from safer_lit import offpolicy
    from safer_lit.budgets import get_budget

    if budget == "smoke":
        config = offpolicy.make_config(method, _common.TASK, seed, get_budget("smoke"),
                                       overrides=overrides, epochs=epochs)
    else:
        config = offpolicy.make_config(method, _common.TASK, seed, get_budget("small"),
                                       overrides=overrides, epochs=epochs, **_common.MATCHED)
    offpolicy.train(config, out)
    with open(out / "progress.csv", newline="") as f:
        return [{k: float(v) for k, v in row.items() if k not in TIMING} for row in csv.DictReader(f)]


def run(method: str, budget: str, epochs: int, seed: int, overrides: dict, tmp: Path) -> list[dict]:
    out = tmp / f"{method}-{seed}-{abs(hash(json.dumps(overrides, sort_keys=True)))}"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", method, "--budget", budget,
           "--epochs", str(epochs), "--seed", str(seed), "--overrides", json.dumps(overrides),
           "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{method} {overrides} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def max_rel_diff(rows: list[dict], base: list[dict]) -> tuple[float, str]:
    worst, where = 0.0, "-"
    for i, (r, b) in enumerate(zip(rows, base)):
        for k, x0 in b.items():
            x = r[k]
            if math.isnan(x0) and math.isnan(x):
                continue
            d = math.inf if math.isnan(x0) != math.isnan(x) else abs(x - x0) / max(abs(x0), 1e-8)
            if d > worst:
                worst, where = d, f"{k} (epoch {i + 1})"
    return worst, where


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", choices=("smoke", "matched"), default="smoke")
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--methods", default="cvpo-vanilla,safer")
    parser.add_argument("--levers", help="comma-separated subset of "
                        + ",".join(k for k in LEVERS if k != BASE) + " (default: all)")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.budget, args.epochs, args.seed,
                             json.loads(args.overrides), Path(args.out))))
        return
    levers = {k: o for k, o in LEVERS.items() if k != BASE}
    if args.levers is not None:
        unknown = [k for k in args.levers.split(",") if k not in levers]
        if unknown:
            parser.error(f"unknown levers {unknown}; valid levers are {list(levers)}")
        levers = {k: levers[k] for k in args.levers.split(",")}
    t0 = time.perf_counter()
    lines = []
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for method in args.methods.split(","):
            base = run(method, args.budget, args.epochs, 0, LEVERS[BASE], tmp)
            rows = {name: run(method, args.budget, args.epochs, 0, o, tmp)
                    for name, o in levers.items()}
            rows[f"seed 1 ({BASE})"] = run(method, args.budget, args.epochs, 1, LEVERS[BASE], tmp)
            for name, r in rows.items():
                worst, where = max_rel_diff(r, base)
                bitwise = all(a == b or (math.isnan(a) and math.isnan(b))
                              for ra, rb in zip(r, base) for a, b in zip(ra.values(), rb.values()))
                lines.append(f"| {method} | {name} | {worst:.1e} | {where} | "
                             f"{'yes' if bitwise else 'no'} |")
    print(_common.machine_line(f"{args.budget} budget, {args.epochs} epochs, Ball-Circle", t0))
    print()
    print(f"| method | run vs seed 0 with {BASE} | max relative difference | where | bitwise same |")
    print("|---|---|---:|---|---|")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
