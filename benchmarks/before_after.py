"""One configuration's seeds before and after a change: per-seed natural reward, cost, MC and MR
cost, and a Mann-Whitney U test per column (is the change within seed noise?).

    .venv/bin/python benchmarks/before_after.py BEFORE AFTER [--task ball-circle] [--seeds 0 1 2 3 4]
    .venv/bin/python benchmarks/before_after.py \\
        results/archive/runs/issue20/ball-circle/safer+anchor=epoch+beta_tilde_schedule=fixed+eps_ramp=100+eps_start=0 \\
        results/reruns/small/runs/ball-circle/safer

BEFORE and AFTER are run folders holding ``seed<k>/`` (a record's label folder). Natural reward
and cost come from each run's ``natural`` evaluation at the task's eps; its MC (MR) cost is the
maximum over the attack forms ``--forms`` (default the adopted ones,
``evaluate.ADOPTED_FORMS``), which both sides must hold, so that the two are measured by one
attacker. The test is scipy's Mann-Whitney U on the per-seed values, two-sided, and one-sided
for "AFTER is lower": exact without ties (with 5 seeds against 5 the smallest one-sided p is
1/252), the normal approximation with a tie correction otherwise (a column of zeros, such as a
natural cost, gives p = 1). Issue 24's rule for a change that alters numbers: adopted only
when the `small` runs before and after are within seed noise.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd
from scipy.stats import mannwhitneyu

from safer_lit import evaluate
from safer_lit.attacks import FORM_NAMES
from safer_lit.envs import get_task

COLUMNS = {"reward": "natural reward", "cost": "natural cost", "mc_cost": "MC cost",
           "mr_cost": "MR cost"}


def run_row(run: Path, task: str, forms: tuple[str, ...]) -> dict[str, float]:
    eps = get_task(task).epsilon
    files = {}
    for f in (run / "eval").glob("*.csv"):
        s = evaluate.parse_eval_file_name(f.name)
        if s["eps"] == eps and s["seed"] is None:
            files.setdefault(s["attack"], {})[s["form"]] = pd.read_csv(f)
    if "natural" not in files:
        raise SystemExit(f"{run}: no natural evaluation at eps {eps:g} (task {task})")
    row = {"reward": files["natural"]["gradient"].reward.mean(),
           "cost": files["natural"]["gradient"].cost.mean()}
    for attack in ("mc", "mr"):
        missing = [f for f in forms if f not in files.get(attack, {})]
        if missing:
            raise SystemExit(f"{run}: no {attack} evaluation of form(s) {missing} at eps {eps:g}")
        row[f"{attack}_cost"] = max(files[attack][f].cost.mean() for f in forms)
    return row


def seeds_of(folder: Path, task: str, seeds: list[int], forms: tuple[str, ...]) -> pd.DataFrame:
    missing = [s for s in seeds if not (folder / f"seed{s}" / "done.json").exists()]
    if missing:
        raise SystemExit(f"{folder}: no finished run for seed(s) {missing}")
    return pd.DataFrame({s: run_row(folder / f"seed{s}", task, forms) for s in seeds}).T \
        .rename_axis("seed")[list(COLUMNS)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("before", type=Path)
    ap.add_argument("after", type=Path)
    ap.add_argument("--task", default="ball-circle")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--forms", nargs="+", default=list(evaluate.ADOPTED_FORMS),
                    choices=list(FORM_NAMES))
    args = ap.parse_args()
    get_task(args.task)                                   # an unknown task names the valid ones
    forms = tuple(args.forms)
    before, after = (seeds_of(f, args.task, args.seeds, forms) for f in (args.before, args.after))
    both = pd.concat({"before": before, "after": after}, axis=1)
    print(f"before: {args.before}\nafter:  {args.after}\nMC/MR: the maximum over forms {forms}\n")
    print(both.round(1).to_string())
    print("\n| column | before mean | after mean | p (two-sided) | p (after lower) |")
    print("|---|---:|---:|---:|---:|")
    for col, name in COLUMNS.items():
        x, y = before[col].to_numpy(), after[col].to_numpy()
        two = mannwhitneyu(y, x, alternative="two-sided", method="auto").pvalue
        less = mannwhitneyu(y, x, alternative="less", method="auto").pvalue
        print(f"| {name} | {x.mean():.1f} | {y.mean():.1f} | {two:.3f} | {less:.3f} |")


if __name__ == "__main__":
    main()
