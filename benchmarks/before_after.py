"""One configuration's seeds before and after a change: per-seed natural reward, cost, MC and MR
cost, and a Mann-Whitney U test per column (is the change within seed noise?).

    .venv/bin/python benchmarks/before_after.py BEFORE AFTER [--task ball-circle] [--seeds 0 1 2 3 4]
    .venv/bin/python benchmarks/before_after.py \\
        results/archive/runs/issue20/ball-circle/safer+anchor=epoch+beta_tilde_schedule=fixed+eps_ramp=100+eps_start=0 \\
        results/reruns/small/runs/ball-circle/safer

BEFORE and AFTER are run folders holding ``seed<k>/`` (a record's label folder). Each run is read
as ``tools/diagnosis.py`` reads it: natural reward and cost from its ``natural`` evaluation, the
attacked cost the maximum over the attack forms evaluated (``mc*``/``mr*`` files at the task's
eps). The test is scipy's exact two-sided Mann-Whitney U on the per-seed values, and the
one-sided one for "AFTER is lower" (with 5 seeds against 5, the smallest one-sided p is 1/252).
Issue 24's rule for a change that alters numbers: adopted only when the `small` runs before and
after are within seed noise.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pandas as pd
from scipy.stats import mannwhitneyu

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
from diagnosis import _run_row  # noqa: E402

COLUMNS = {"reward": "natural reward", "cost": "natural cost", "mc_cost": "MC cost",
           "mr_cost": "MR cost"}


def seeds_of(folder: Path, task: str, seeds: list[int]) -> pd.DataFrame:
    rows = [r for s in seeds if (r := _run_row(folder / f"seed{s}", task)) is not None]
    missing = sorted(set(seeds) - {r["seed"] for r in rows})
    if missing:
        raise SystemExit(f"{folder}: no finished, evaluated run for seed(s) {missing}")
    return pd.DataFrame(rows).set_index("seed")[list(COLUMNS)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--task", default="ball-circle")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    args = ap.parse_args()
    before, after = (seeds_of(f, args.task, args.seeds) for f in (args.before, args.after))
    both = pd.concat({"before": before, "after": after}, axis=1)
    print(f"before: {args.before}\nafter:  {args.after}\n")
    print(both.round(1).to_string())
    print("\n| column | before mean | after mean | p (two-sided) | p (after lower) |")
    print("|---|---:|---:|---:|---:|")
    for col, name in COLUMNS.items():
        x, y = before[col].to_numpy(), after[col].to_numpy()
        two = mannwhitneyu(y, x, alternative="two-sided", method="exact").pvalue
        less = mannwhitneyu(y, x, alternative="less", method="exact").pvalue
        print(f"| {name} | {x.mean():.1f} | {y.mean():.1f} | {two:.3f} | {less:.3f} |")


if __name__ == "__main__":
    main()
