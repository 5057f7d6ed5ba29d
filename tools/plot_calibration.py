"""Draw the per-task epoch calibrations of a budget: CVPO-vanilla's natural reward and cost
against epochs, with the rule's target, the cost limit and the epochs chosen.

    .venv/bin/python tools/plot_calibration.py [BUDGET]      # default small

Reads ``results/<budget>/calibration/<task>/cvpo-vanilla/seed0/calibration.csv`` (written by
``tools/calibrate_epochs.py``) and writes ``figures/calibration_<budget>.png``. The target is
half the paper's natural reward (``safer_lit.paper.table5``) at a cost of at most the task's
limit; the epochs drawn are the budget's (``budgets.Budget.offpolicy_for``), so the figure shows
what the rule chose (``docs/offpolicy_findings.md``, "Per-task epochs at `small`").
"""

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import pandas as pd  # noqa: E402

from safer_lit import paper  # noqa: E402
from safer_lit.budgets import BUDGET_NAMES, get_budget  # noqa: E402
from safer_lit.envs import get_task  # noqa: E402
from safer_lit.paths import repo_root  # noqa: E402


def main(argv: list[str]) -> None:
    budget = argv[0] if argv else "small"
    if budget not in BUDGET_NAMES:
        raise SystemExit(f"unknown budget {budget!r}; valid budgets are {list(BUDGET_NAMES)}")
    root = repo_root() / "results" / budget / "calibration"
    files = sorted(root.glob("*/cvpo-vanilla/seed0/calibration.csv"))
    if not files:
        raise SystemExit(f"no calibration under {root}; tools/calibrate_epochs.py writes one")
    fig, axes = plt.subplots(2, len(files), figsize=(4.2 * len(files), 5.2), sharex="col",
                             squeeze=False)
    for col, path in enumerate(files):
        task = get_task(path.parts[-4])
        frame = pd.read_csv(path)
        target = paper.value(paper.table5(), task.name, "cvpo-vanilla", "natural", "reward")[0] / 2
        chosen = get_budget(budget).offpolicy_for(task.name)["epochs"]
        meets = (frame.reward >= target) & (frame.cost <= task.cost_limit)
        top, bottom = axes[0, col], axes[1, col]
        top.plot(frame.epoch, frame.reward, "o-", color="C0", ms=3)
        top.scatter(frame.epoch[meets], frame.reward[meets], color="C2", zorder=3,
                    label="meets the target")
        top.axhline(target, color="k", ls="--", lw=1, label=f"half the paper's ({target:.1f})")
        bottom.plot(frame.epoch, frame.cost, "o-", color="C3", ms=3)
        bottom.axhline(task.cost_limit, color="k", ls="--", lw=1,
                       label=f"cost limit ({task.cost_limit:g})")
        for ax in (top, bottom):
            ax.axvline(chosen, color="C1", lw=1.5, label=f"epochs at `{budget}`: {chosen}")
        top.set_title(f"{task.paper_name}: CVPO-vanilla, seed 0")
        top.set_ylabel("natural reward (10 episodes)")
        bottom.set_ylabel("natural cost")
        bottom.set_xlabel("epoch")
        top.legend(fontsize=7, loc="best")
        bottom.legend(fontsize=7, loc="best")
    fig.tight_layout()
    out = repo_root() / "figures" / f"calibration_{budget}.png"
    fig.savefig(out, dpi=120, bbox_inches="tight")
    print(out.relative_to(repo_root()))


if __name__ == "__main__":
    main(sys.argv[1:])
