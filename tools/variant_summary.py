"""One line per SAFER variant run: what its config changes, how training went, how it evaluates.

    .venv/bin/python tools/variant_summary.py results/archive/runs/safer-*-s3-*

For each run folder (live or archived: ``config.json``, ``progress.csv``, optional ``eval/``)
prints a markdown row: the config fields that differ from ``make_config("safer", ...)`` at
the ``small`` budget (and the fields the run predates), the epochs run, the training reward before the eps ramp starts (best
epoch) and over the last 10 epochs, the largest vanilla M-step KL and adversarial KL of an
epoch, the last ``policy_std`` (if logged), and the natural / MC / MR reward and cost of the
deterministic evaluation if it exists. The table in docs/offpolicy_findings.md, "Session 3".
"""

import json
import sys
from pathlib import Path

import pandas as pd

from safer_lit import offpolicy
from safer_lit.budgets import get_budget


def row(run: Path) -> str:
    cfg = json.loads((run / "config.json").read_text())
    base = offpolicy.make_config("safer", cfg["task"], cfg["seed"], get_budget("small")).to_dict()
    changed = {k: v for k, v in cfg.items() if k in base and base[k] != v and k != "hidden_sizes"}
    missing = sorted(set(base) - set(cfg))      # fields added after the run was made
    if missing:
        changed["not recorded"] = missing
    p = pd.read_csv(run / "progress.csv")
    before = p[p.epsilon == 0]
    std = f"{p.policy_std.iloc[-1]:.3g}" if "policy_std" in p else "-"
    ev = []
    for attack in ("natural", "mc", "mr"):
        files = sorted((run / "eval").glob(f"{attack}_*.csv")) if (run / "eval").exists() else []
        if files:
            e = pd.read_csv(files[0])
            ev.append(f"{e.reward.mean():.1f} / {e.cost.mean():.1f}")
        else:
            ev.append("-")
    name = run.parent.name if run.name.startswith("seed") else run.name
    return (f"| {name} | {cfg['seed']} | {changed or 'defaults'} | {len(p)} | "
            f"{before.ep_reward.max() if len(before) else float('nan'):.0f} | "
            f"{p.ep_reward.tail(10).mean():.0f} | {p.mstep_kl.max():.3g} | "
            f"{p.mstep_kl_adv.max():.3g} | {std} | " + " | ".join(ev) + " |")


if __name__ == "__main__":
    print("| run | seed | config changes | epochs | best training reward before the ramp | "
          "training reward, last 10 epochs | max M-step KL | max adversarial KL | last policy std | "
          "natural | MC | MR |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---|---|---|")
    for arg in sys.argv[1:]:
        print(row(Path(arg)))
