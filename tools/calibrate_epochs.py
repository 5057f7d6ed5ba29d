"""How many epochs a task needs at a budget: train one run in slices and evaluate it after each.

    .venv/bin/python tools/calibrate_epochs.py RUN_DIR TASK METHOD SEED EPOCHS EVERY [FIELD=VALUE ...]
    .venv/bin/python tools/calibrate_epochs.py runs/calibration/car-circle/cvpo-vanilla/seed0 \\
        car-circle cvpo-vanilla 0 400 25 anchor=epoch attack.start=0 attack.ramp=100

Trains ``make_config(METHOD, TASK, SEED, small, epochs=EPOCHS, overrides)`` into ``RUN_DIR``
with ``offpolicy.train(..., stop_after=k)`` for k = EVERY, 2 EVERY, ... (the run checkpoints,
so a killed calibration resumes), and after each slice evaluates the checkpoint's deterministic
policy on 10 natural episodes (evaluation seed = SEED, the sweep's). Each evaluation is
appended to ``RUN_DIR/calibration.csv`` (epoch, env steps, reward, cost) and printed. This is
the instrument behind the per-task epochs of the ``small`` budget (``docs/offpolicy_findings.md``).
"""

import sys
from pathlib import Path

import pandas as pd

from safer_lit import evaluate, offpolicy
from safer_lit.budgets import get_budget
from safer_lit.notebooks import parse_parameter


def main(argv: list[str]) -> None:
    if len(argv) < 6:
        raise SystemExit(__doc__)
    run_dir, task, method, seed, epochs, every = argv[:6]
    overrides = dict(parse_parameter(p) for p in argv[6:])
    seed, epochs, every = int(seed), int(epochs), int(every)
    config = offpolicy.make_config(method, task, seed, get_budget("small"),
                                   overrides={**overrides, "epochs": epochs})
    out = Path(run_dir) / "calibration.csv"
    done = set(pd.read_csv(out).epoch) if out.exists() else set()
    for stop in range(every, epochs + 1, every):
        offpolicy.train(config, run_dir, stop_after=stop)
        if stop in done:
            continue
        agent = offpolicy.load_agent(run_dir)
        ev = evaluate.evaluate(agent, task, "natural", episodes=10, seed=seed)
        row = pd.DataFrame([{"epoch": stop, "env_steps": stop * config.episodes_per_epoch
                             * config.horizon_, "reward": ev.reward.mean(),
                             "reward_std": ev.reward.std(), "cost": ev.cost.mean(),
                             "cost_std": ev.cost.std()}])
        row.to_csv(out, mode="a", header=not out.exists(), index=False)
        print(row.to_string(index=False, header=stop == every), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
