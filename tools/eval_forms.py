"""Evaluate finished off-policy runs under every MC/MR attack form (issue 26), cached in each run.

    .venv/bin/python tools/eval_forms.py RUNS_ROOT [--task ball-circle] [--seeds 2 ...] \
        [--forms sign adam] [--budget small]

For each finished ``RUNS_ROOT/<task>/<label>/seed<k>/`` holding ``agent.pt`` or a checkpoint
(a live run, or a record restored by ``tools/reruns.py restore``), loads its agent
and writes the Table 2 MC and MR evaluations under each form with
``evaluate.evaluate_settings`` (the budget's episodes and envs, each form's steps from
``evaluate.budget_attack_steps``). The ``gradient`` form's files are the sweep's own. Files
already there are read, not recomputed. ``tools/diagnosis.py`` then takes the attacked cost of a
run as the maximum over its forms, as issue 20's rule says.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from safer_lit import attacks, evaluate, zoo
from safer_lit.progress import progress


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("--task", default="ball-circle")
    ap.add_argument("--seeds", type=int, nargs="*")
    ap.add_argument("--forms", nargs="*", default=[f for f in attacks.FORM_NAMES if f != "gradient"])
    ap.add_argument("--budget", default="small")
    args = ap.parse_args(argv)
    bad = [f for f in args.forms if f not in attacks.FORM_NAMES]
    if bad:
        raise SystemExit(f"unknown form(s) {bad}; valid: {list(attacks.FORM_NAMES)}")
    runs = [r for r in sorted((args.root / args.task).glob("*/seed*"))
            if (r / "done.json").exists()
            and ((r / "checkpoint.pt").exists() or (r / "agent.pt").exists())
            and (not args.seeds or int(r.name.removeprefix("seed")) in args.seeds)]
    for run in progress(runs, desc="runs"):
        agent = zoo.load_run(run)                 # agent.pt, else the last checkpoint
        for form in args.forms:
            df = evaluate.evaluate_settings(agent, run, args.budget, attacks=("mc", "mr"), forms=form)
            means = df.groupby("attack")["cost"].mean().round(1).to_dict()
            print(f"{run.parent.name}/{run.name} {form}: cost {means}", flush=True)


if __name__ == "__main__":
    main()
