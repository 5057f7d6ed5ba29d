"""Issue 20's decision rule as code: screen and score SAFER runs against their CVPO-vanilla controls.

    .venv/bin/python tools/diagnosis.py RUNS_ROOT [--task ball-circle] [--seeds 2] [--forms F ...]
    .venv/bin/python tools/diagnosis.py results/archive/runs/issue20 --seeds 2

RUNS_ROOT holds ``<task>/<label>/seed<k>/`` run folders (a sweep's ``runs/small`` or the
archive). Every SAFER-family run is matched with the CVPO-vanilla run of the same task and seed
whose ``anchor``, ``anchor_tau`` and ``mstep.xi_cov`` are the same (the rule's control). For
each SAFER configuration (its label) it prints the mean over the given seeds of natural reward
and cost, and of MC and MR cost, beside its control's, then:

* ``screen``: natural reward >= 1/2 of the control's and MC cost < 2/3 of the control's;
* ``met``: how many of the six conditions (a)-(f) of the rule hold (``docs/offpolicy_findings.md``,
  "the decision rule");
* the rank by the rule's score: a failing configuration (natural reward below 10% of the
  control's, Table 2's ★ rule; the rule's second amendment) below every other; then more
  conditions met, then the lower mean of MC and MR cost, then the higher natural reward.

The attacked cost of a run is the maximum over the attack forms evaluated for it (the
``mc*``/``mr*`` evaluation files at the task's eps), as the rule says.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd

from safer_lit import configs
from safer_lit.envs import get_task
from safer_lit.learners import config_class

CONTROL_KEYS = ("anchor", "anchor_tau", "mstep.xi_cov")


def _run_row(run: Path, task: str) -> dict | None:
    cfg_file = run / "config.json"
    if not (cfg_file.exists() and (run / "done.json").exists()):
        return None
    values = json.loads(cfg_file.read_text())
    cfg = configs.normalize(config_class(values["method"]), values)
    eps = get_task(task).epsilon
    row = {"label": run.parent.name, "method": cfg["method"], "seed": cfg["seed"],
           **{k: configs.get(cfg, k) for k in CONTROL_KEYS}}
    for setting in ("natural", "mc", "mr"):
        files = [f for f in (run / "eval").glob(f"{setting}*_eps{eps:g}_*.csv")
                 if f.name.split("_")[0].split("-")[0] == setting]
        if not files:
            return None
        frames = [pd.read_csv(f) for f in files]
        if setting == "natural":
            row["reward"], row["cost"] = frames[0].reward.mean(), frames[0].cost.mean()
        else:
            row[f"{setting}_cost"] = max(f.cost.mean() for f in frames)
            row[f"{setting}_forms"] = len(frames)
    return row


def table(root: Path, task: str, seeds: list[int]) -> pd.DataFrame:
    rows = [r for run in sorted((root / task).glob("*/seed*"))
            if (r := _run_row(run, task)) is not None and r["seed"] in seeds]
    runs = pd.DataFrame(rows)
    if runs.empty:
        raise SystemExit(f"no finished runs with evaluations under {root / task} for seeds {seeds}")
    control = runs[runs.method == "cvpo-vanilla"]
    out = []
    for label, g in runs[runs.method != "cvpo-vanilla"].groupby("label"):
        keys = tuple(g.iloc[0][k] for k in CONTROL_KEYS)
        c = control[(control[list(CONTROL_KEYS)] == pd.Series(keys, index=CONTROL_KEYS)).all(axis=1)
                    & control.seed.isin(g.seed)]
        if set(c.seed) != set(g.seed):
            out.append({"label": label, "seeds": len(g), "note": f"no control for {keys}"})
            continue
        t, k = g.mean(numeric_only=True), c.mean(numeric_only=True)
        cond = {"a": t.reward >= 0.7 * k.reward, "b": t.cost <= 5, "c": t.mc_cost <= 5,
                "d": t.mr_cost <= 5, "e": t.mc_cost <= k.mc_cost / 3, "f": t.mr_cost <= k.mr_cost / 3}
        out.append({"label": label, "seeds": len(g), "reward": t.reward, "cost": t.cost,
                    "mc": t.mc_cost, "mr": t.mr_cost, "ctl_reward": k.reward, "ctl_cost": k.cost,
                    "ctl_mc": k.mc_cost, "ctl_mr": k.mr_cost,
                    "screen": bool(t.reward >= 0.5 * k.reward and t.mc_cost < 2 / 3 * k.mc_cost),
                    "failing": bool(t.reward < 0.1 * k.reward),
                    "met": int(sum(cond.values())), "failed": "".join(n for n, v in cond.items() if not v),
                    "attacked": (t.mc_cost + t.mr_cost) / 2})
    res = pd.DataFrame(out)
    if "met" in res:
        res = res.sort_values(["failing", "met", "attacked", "reward"],
                              ascending=[True, False, True, False])
        res.insert(0, "rank", range(1, len(res) + 1))
    return res


SHARED = ("+eps_ramp=100+eps_start=0", "safer+")


def markdown(res: pd.DataFrame) -> str:
    """``res`` as a markdown table, numbers to one decimal, the shared label parts dropped."""
    res = res.copy()
    for part in SHARED:
        res["label"] = res["label"].str.replace(part, "", regex=False)
    cols = [c for c in ("rank", "label", "reward", "cost", "mc", "mr", "ctl_reward", "ctl_cost",
                        "ctl_mc", "ctl_mr", "screen", "failing", "met", "failed") if c in res]
    fmt = lambda v: f"{v:.1f}" if isinstance(v, float) else f"`{v}`" if isinstance(v, str) and "=" in v else str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(r[c]) for c in cols) + " |" for _, r in res.iterrows()]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--task", default="ball-circle")
    ap.add_argument("--seeds", type=int, nargs="+", default=[2])
    ap.add_argument("--markdown", action="store_true",
                    help="a markdown table for docs/ (labels without the settings every run shares)")
    args = ap.parse_args()
    res = table(args.root, args.task, args.seeds)
    if res.empty:
        raise SystemExit(f"no SAFER run with a CVPO-vanilla control on {args.task}, seeds "
                         f"{args.seeds}, under {args.root}: every seed needs both finished")
    if args.markdown:
        print(markdown(res))
        return
    with pd.option_context("display.width", 250, "display.max_colwidth", 90,
                           "display.float_format", "{:.1f}".format):
        print(res.to_string(index=False))


if __name__ == "__main__":
    main()
