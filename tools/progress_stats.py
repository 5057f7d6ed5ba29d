"""Min, median and max of ``progress.csv`` columns over an epoch range of each run.

    .venv/bin/python tools/progress_stats.py results/archive/runs/safer-max-policy-std-0.6-seed2 \\
        --from-epoch 40 --columns beta_tilde mstep_kl_adv ep_reward

For each run and column: the epochs counted, min, median, mean, max, and the fraction of those
epochs at the column's maximum (how often a capped multiplier sits at its cap). Used to
read a run's phase after the eps ramp (Eq. 67) without plotting it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--columns", nargs="+", required=True, help="progress.csv columns")
    parser.add_argument("--from-epoch", type=int, default=1, help="first epoch counted")
    parser.add_argument("--to-epoch", type=int, default=None, help="last epoch counted")
    args = parser.parse_args()
    rows = []
    for run in args.runs:
        d = pd.read_csv(run / "progress.csv")
        unknown = sorted(set(args.columns) - set(d.columns))
        if unknown:
            raise SystemExit(f"{run}: no column(s) {unknown}; columns are {list(d.columns)}")
        last = d.epoch.max() if args.to_epoch is None else args.to_epoch
        d = d[(d.epoch >= args.from_epoch) & (d.epoch <= last)]
        for c in args.columns:
            x = d[c].dropna()
            rows.append({"run": run.name, "column": c, "epochs": f"{args.from_epoch}-{last}",
                         "n": len(x), "min": x.min(), "median": x.median(), "mean": x.mean(),
                         "max": x.max(),
                         "at max": (x == x.max()).mean() if len(x) else float("nan")})
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.4g}"))


if __name__ == "__main__":
    main()
