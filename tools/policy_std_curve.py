"""The policy's std over training, from the ``policy_std`` column of runs' ``progress.csv``.

    .venv/bin/python tools/policy_std_curve.py results/small/runs/ball-circle/safer/seed* \\
        results/small/runs/ball-circle/cvpo-random/seed0

``policy_std`` is the mean over the E-step's minibatch states of the actor's per-dimension
std (``offpolicy.OffPolicyLearner.e_step``), averaged over the epoch's updates. Prints
one column per run, at the epochs given by ``--epochs`` (default: every tenth and the
last), and the epoch's eps_t, so that the std can be read against the eps schedule
(Eq. 67). Runs that predate the column are listed as such.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--epochs", type=int, nargs="*", default=None)
    args = parser.parse_args()
    columns, eps = {}, None
    for run in args.runs:
        d = pd.read_csv(run / "progress.csv").set_index("epoch")
        name = f"{run.parent.name} {run.name}"
        if "policy_std" not in d:
            print(f"{name}: no policy_std column (the run predates it)")
            continue
        columns[name] = d["policy_std"]
        if eps is None:
            eps = d["epsilon"]
    if not columns:
        return
    table = pd.DataFrame(columns)
    table.insert(0, "eps_t (first run)", eps)
    epochs = args.epochs or sorted({*range(1, int(table.index.max()) + 1, 10), int(table.index.max())})
    print(table.loc[[e for e in epochs if e in table.index]].round(3).to_string())


if __name__ == "__main__":
    main()
