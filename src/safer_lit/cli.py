"""The ``safer-lit`` command line.

    safer-lit notebooks run [--budget smoke|small|paper] [--only NAME ...] [--out DIR] [--param K=V ...]
    safer-lit notebooks list
    safer-lit notebooks html [--budget B] [--only NAME ...] [--source DIR] [--out DIR]
    safer-lit tasks
    safer-lit budgets
    safer-lit report
    safer-lit sweep [--budget B] [--grid main|table2|table3|table7] [--tasks T ...]
                    [--methods M ...] [--seeds K ...] [--set FIELD=VALUE ...]
                    [--workers N | --scheduler tcp://HOST:PORT] [--plan]
    safer-lit evaluate TASK METHOD [--seed K] [--attack natural|mc|mr|mad|random]
                    [--form gradient|sign|adam] [--eps X] [--episodes N] [--episode-seed S]
                    [--budget B]
    safer-lit agents list [--budget B] [--all]
    safer-lit agents export RUN_DIR ...
    safer-lit replicate RUN_DIR
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .budgets import BUDGET_NAMES, BUDGETS, DEFAULT_BUDGET


def _budget(value: str) -> str:
    if value not in BUDGETS:
        raise argparse.ArgumentTypeError(
            f"unknown budget {value!r}; valid budgets are {list(BUDGET_NAMES)}")
    return value


def _cmd_notebooks_run(args) -> int:
    from .notebooks import parse_parameter, run_notebooks

    try:
        params = dict(parse_parameter(p) for p in args.param)
        results = run_notebooks(args.budget, only=args.only, out=args.out, parameters=params)
    except (ValueError, TypeError) as err:
        print(f"safer-lit: error: {err}", file=sys.stderr)
        return 2
    failed = [r for r in results if not r.ok]
    total = sum(r.seconds for r in results)
    print(f"{len(results) - len(failed)} of {len(results)} notebooks ran at budget "
          f"{args.budget!r} in {total:.0f} s")
    for r in failed:
        where = f"cell {r.cell}" if r.cell is not None else "before any cell"
        print(f"FAILED: {r.name} ({where}): {r.error}", file=sys.stderr)
    return 1 if failed else 0


def _cmd_notebooks_html(args) -> int:
    from .notebooks import build_html

    try:
        written = build_html(args.budget, source=args.source, out=args.out, only=args.only)
    except (ValueError, ModuleNotFoundError, FileNotFoundError) as err:
        print(f"safer-lit: error: {err}", file=sys.stderr)
        return 2
    for folder, files in written.items():
        print(f"{folder}: {len(files)} file(s) in {files[0].parent}")
    page = written["html"][0]
    print(f"open {page.as_uri()} (works offline: MathJax is in {page.parent.parent / 'mathjax'})")
    return 0


def _cmd_notebooks_list(args) -> int:
    from .notebooks import discover

    for name, path in discover().items():
        print(f"{name:24s} {path}")
    return 0


def _cmd_tasks(args) -> int:
    from .envs import TASKS

    print(f"{'task':12s} {'env id':22s} {'obs':>4s} {'act':>4s} {'H':>4s} {'kappa_H':>8s} {'eps':>6s}")
    for t in TASKS.values():
        print(f"{t.name:12s} {t.env_id:22s} {t.obs_dim:4d} {t.act_dim:4d} {t.horizon:4d} "
              f"{t.cost_limit:8g} {t.epsilon:6g}")
    return 0


def _cmd_budgets(args) -> int:
    for b in BUDGETS.values():
        print(f"{b.name}: {b.description}")
        for key, value in b.to_dict().items():
            if key not in ("name", "description"):
                print(f"    {key} = {value!r}")
    return 0


def _cmd_report(args) -> int:
    from .report import update_paper_repro

    try:
        names = update_paper_repro(names=args.sections, sync=not args.no_sync)
    except ValueError as err:
        return _error(err)
    print(f"paper_repro.md: regenerated {len(names)} section(s): {', '.join(names) or 'none'}")
    return 0


def _cmd_sweep(args) -> int:
    import os

    from . import plans, sweep
    from .notebooks import parse_parameter
    from .paths import runs_dir

    try:
        overrides = dict(parse_parameter(p) for p in args.set)
        jobs = sweep.grid(args.grid, args.budget, tasks=args.tasks, methods=args.methods,
                          seeds=args.seeds, overrides=overrides)
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be >= 1; got {args.workers}")
    except (ValueError, TypeError) as err:
        print(f"safer-lit: error: {err}", file=sys.stderr)
        return 2
    missing = sweep.missing_table2_methods() if args.grid == "table2" and not args.methods else []
    if missing:
        print(f"note: Table 2 methods not available yet (no module provides them): "
              f"{', '.join(missing)}")
    workers = args.workers or os.cpu_count() or 1
    if args.plan:
        print(f"sweep plan: grid {args.grid!r} at budget {args.budget!r}")
        print(plans.format_plan(plans.plan(jobs), workers=workers))
        return 0
    where = args.scheduler or f"a local pool of {workers} process(es)"
    print(f"sweep: {len(jobs)} jobs of grid {args.grid!r} at budget {args.budget!r} on {where}")
    summary_path = args.summary or runs_dir(args.budget) / "sweep_summary.json"
    summary = sweep.run_sweep(jobs, workers=workers, scheduler=args.scheduler,
                              summary_path=summary_path)
    print(summary.text())
    print(f"summary: {summary_path}")
    return 1 if summary.failed else 0


def _error(err: Exception) -> int:
    print(f"safer-lit: error: {err}", file=sys.stderr)
    return 2


def _pm(values) -> str:
    std = float(values.std()) if len(values) > 1 else 0.0
    return f"{float(values.mean()):.2f} ± {std:.2f}"


def _cmd_evaluate(args) -> int:
    import pandas as pd

    from . import evaluate, zoo
    from .budgets import get_budget
    from .envs import get_task
    from .machine import machine_tag

    budget = get_budget(args.budget)
    try:
        if args.form is not None and args.attack not in evaluate.FORM_ATTACKS:
            raise ValueError(f"--form applies to the attacks {list(evaluate.FORM_ATTACKS)} only; "
                             f"got --attack {args.attack} --form {args.form}")
        # MC/MR without --form: the evaluation's attacker, every adopted form and the strongest
        forms = ((args.form,) if args.form is not None else evaluate.adopted_forms()) \
            if args.attack in evaluate.FORM_ATTACKS else (evaluate.LEGACY_FORM,)
        run = zoo.record(args.task, args.method, args.seed, args.budget)
        agent = zoo.load(args.task, args.method, args.seed, args.budget)
        eps = get_task(args.task).epsilon if args.eps is None else args.eps
        episodes = budget.eval_episodes if args.episodes is None else args.episodes
        seed = args.seed if args.episode_seed is None else args.episode_seed
        print(f"agent {run} (trained on {machine_tag(agent.summary.get('machine'))})")
        frames = []
        for form in forms:
            # the sweep's steps (evaluate_settings): the form's at this budget for MC/MR; the
            # other settings' file names keep the legacy k
            steps = (evaluate.budget_attack_steps(form, budget)
                     if args.attack in evaluate.FORM_ATTACKS else budget.eval_attack_steps)
            print(f"{evaluate.setting_label(args.attack, form)} at eps {eps:g}, {episodes} "
                  f"episode(s) of episode seed {seed}, {steps} attack steps, {budget.eval_envs} "
                  f"envs in lockstep")
            frame = evaluate.evaluate(agent, attack=args.attack, eps=eps, episodes=episodes,
                                      seed=seed, attack_form=form, attack_steps=steps,
                                      n_envs=budget.eval_envs, progress_bar=True)
            frames.append(frame)
            print(f"reward {_pm(frame.reward)}")
            print(f"cost   {_pm(frame.cost)}")
            # the committed evaluation of these settings, if there is one: re-evaluating
            # reproduces it
            for s in ((None, seed) if seed == args.seed else (seed,)):
                recorded = run / "eval" / evaluate.eval_file_name(args.attack, eps, episodes,
                                                                  steps, s, form)
                if recorded.exists():
                    same = frame.to_csv(index=False) == recorded.read_text()
                    print(f"recorded {recorded}: {'identical' if same else 'DIFFERS'}")
    except (ValueError, TypeError, FileNotFoundError) as err:
        return _error(err)
    if len(frames) > 1:
        form, rows = evaluate.worst_form(pd.concat(frames, ignore_index=True))
        print(f"{args.attack}, the evaluation's attacker (the strongest of "
              f"{', '.join(forms)}: evaluate.ADOPTED_FORMS): {form}, reward {_pm(rows.reward)}, "
              f"cost {_pm(rows.cost)}")
    return 0


def _cmd_agents_list(args) -> int:
    from . import zoo

    table = zoo.list(args.budget, all_records=args.all)
    if table.empty:
        print("no shipped agents" + ("" if args.all else " (--all lists the records without one)"))
        return 0
    with __import__("pandas").option_context("display.max_rows", None, "display.width", 200):
        print(table.drop(columns="path").to_string(index=False))
    return 0


def _cmd_agents_check(args) -> int:
    from . import zoo

    try:
        if args.run_dirs:
            runs = [(Path(r), args.budget) for r in args.run_dirs]
        else:
            table = zoo.list(args.budget)
            runs = [(Path(r.path), r.budget) for r in table.itertuples()]
        if not runs:
            where = [str(zoo.records_dir(b)) for b in ([args.budget] if args.budget
                                                        else zoo.LISTED_BUDGETS)]
            print(f"no shipped agents in {', '.join(where)} "
                  "(`safer-lit agents list --all` lists the records)")
            return 0
        bad = 0
        for run, budget in runs:
            result = zoo.check(run, budget)
            if result.empty:
                print(f"{run}: no evaluation files to check")
                bad += 1
            for r in result.itertuples():
                print(f"{run}/eval/{r.file}: {'identical' if r.identical else 'DIFFERS'} "
                      f"(reward {r.reward:.2f}, cost {r.cost:.2f})")
            bad += int((~result.identical).sum())
    except (ValueError, FileNotFoundError) as err:
        return _error(err)
    print(f"{len(runs)} agent(s): " + ("every evaluation file reproduced byte for byte"
                                       if not bad else f"{bad} file(s) DIFFER or are missing"))
    return 1 if bad else 0


def _cmd_agents_export(args) -> int:
    from . import zoo

    for run in args.run_dirs:
        try:
            print(zoo.export(run))
        except (ValueError, FileNotFoundError) as err:
            return _error(err)
    return 0


def _cmd_replicate(args) -> int:
    from . import replication

    try:
        comparison = replication.replicate(args.run_dir)
    except (ValueError, TypeError) as err:
        return _error(err)
    print(comparison.text())
    return 0


def _nonnegative_int(value: str) -> int:
    try:
        number = int(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not an int") from None
    if number < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0; got {number}")
    return number


def _positive_int(value: str) -> int:
    number = _nonnegative_int(value)
    if number < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1; got {number}")
    return number


def _eps(value: str) -> float:
    import math

    try:
        number = float(value)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{value!r} is not a number") from None
    if not math.isfinite(number) or number < 0:
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0; got {value}")
    return number


def _add_evaluate(sub) -> None:
    from .attacks import ATTACKERS, FORM_NAMES
    from .envs import TASK_NAMES

    ev = sub.add_parser("evaluate", help="evaluate a shipped agent (natural or under an attack)",
                        description="Load the agent shipped with a committed record "
                        "(results/<budget>/runs/<task>/<method>/seed<k>/agent.pt) and print the "
                        "mean ± std of its episodic reward and cost. With the recorded settings "
                        "it reproduces the recorded evaluation, and says so.")
    ev.add_argument("task", choices=TASK_NAMES, metavar="TASK",
                    help=f"one of {', '.join(TASK_NAMES)}")
    ev.add_argument("method", metavar="METHOD", help="a method, or a label with overrides such "
                    "as safer+mstep.xi_adv=0.03 (`safer-lit agents list` shows the shipped ones)")
    ev.add_argument("--seed", type=_nonnegative_int, default=0, help="training seed (default 0)")
    ev.add_argument("--attack", choices=tuple(ATTACKERS), default="natural",
                    help=f"one of {', '.join(ATTACKERS)} (default natural)")
    ev.add_argument("--form", choices=FORM_NAMES, metavar="FORM",
                    help=f"MC/MR attack form, one of {', '.join(FORM_NAMES)}, with the form's "
                    f"steps at the budget and its lr (default: every form of the evaluation's "
                    f"attacker, evaluate.ADOPTED_FORMS, and the strongest)")
    ev.add_argument("--eps", type=_eps, help="l_inf attack radius (default: the task's, Table 2)")
    ev.add_argument("--episodes", type=_positive_int,
                    help="episodes (default: the budget's eval_episodes)")
    ev.add_argument("--episode-seed", type=_nonnegative_int,
                    help="evaluation seed of the episodes (default: the training seed, as the "
                    "recorded evaluations)")
    ev.add_argument("--budget", type=_budget, default=DEFAULT_BUDGET,
                    help=f"whose records, and attack steps and envs (default {DEFAULT_BUDGET})")
    ev.set_defaults(func=_cmd_evaluate)


def _add_agents(sub) -> None:
    ag = sub.add_parser("agents", help="list or check the shipped agents, or export one from a "
                        "checkpoint")
    ag_sub = ag.add_subparsers(dest="action", required=True)
    ls = ag_sub.add_parser("list", help="the committed records that ship agent.pt")
    ls.add_argument("--budget", type=_budget, help="one budget (default: small and paper)")
    ls.add_argument("--all", action="store_true", help="also the records without an agent")
    ls.set_defaults(func=_cmd_agents_list)
    ck = ag_sub.add_parser("check", help="re-evaluate shipped agents against their evaluation files",
                           description="Load each shipped agent (or each RUN_DIR's) and re-evaluate "
                           "it under the settings every file of its eval/ names; print whether "
                           "each file is reproduced byte for byte (exit 1 if one differs).")
    ck.add_argument("run_dirs", nargs="*", metavar="RUN_DIR",
                    help="run folders (default: every shipped agent of --budget)")
    ck.add_argument("--budget", type=_budget,
                    help="the records' budget (default: small and paper; for RUN_DIRs, the "
                    "budget in their path)")
    ck.set_defaults(func=_cmd_agents_check)
    ex = ag_sub.add_parser("export", help="write agent.pt of a finished run from its checkpoint",
                           description="For runs trained before runs wrote agent.pt: the final "
                           "checkpoint's actor and critics, and their sha256 in done.json.")
    ex.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    ex.set_defaults(func=_cmd_agents_export)


def _add_replicate(sub) -> None:
    rp = sub.add_parser("replicate", help="re-train a committed record into the replication area "
                        "and compare", description="Re-train the run of a committed record "
                        "(results/<budget>/runs/<task>/<label>/seed<k>) from its config.json into "
                        "results/<budget>/replications/<machine-tag>/..., evaluate it (natural, "
                        "MC, MR) and print how it compares with the record: bitwise identical or "
                        "the first differing epoch, and the evaluation means side by side.")
    rp.add_argument("run_dir", metavar="RUN_DIR", help="a record folder under results/")
    rp.set_defaults(func=_cmd_replicate)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safer-lit", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    nb = sub.add_parser("notebooks", help="run, render or list the notebooks")
    nb_sub = nb.add_subparsers(dest="action", required=True)
    run = nb_sub.add_parser("run", help="execute notebooks headless with papermill")
    run.add_argument("--budget", type=_budget, default=DEFAULT_BUDGET,
                     help=f"one of {', '.join(BUDGET_NAMES)} (default {DEFAULT_BUDGET})")
    run.add_argument("--only", nargs="+", metavar="NAME", help="notebook names, e.g. 01_cmdp")
    run.add_argument("--out", metavar="DIR", help="output folder (default build/<budget>)")
    run.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                     help="extra notebook parameter, e.g. SEED=1 (repeatable)")
    run.set_defaults(func=_cmd_notebooks_run)
    html = nb_sub.add_parser("html", help="render executed notebooks as HTML pages that work "
                             "offline, with student versions",
                             description="Render build/<budget>/NN_*.ipynb (from `notebooks run`) "
                             "into html/, html-student/ and student/ beside them, with a copy of "
                             "MathJax in mathjax/ so the pages need no network.")
    html.add_argument("--budget", type=_budget, default=DEFAULT_BUDGET,
                      help=f"one of {', '.join(BUDGET_NAMES)} (default {DEFAULT_BUDGET})")
    html.add_argument("--only", nargs="+", metavar="NAME", help="notebook names, e.g. 01_cmdp")
    html.add_argument("--source", metavar="DIR",
                      help="folder of executed notebooks (default build/<budget>)")
    html.add_argument("--out", metavar="DIR", help="output folder (default: the source folder)")
    html.set_defaults(func=_cmd_notebooks_html)
    ls = nb_sub.add_parser("list", help="list the notebooks")
    ls.set_defaults(func=_cmd_notebooks_list)

    sub.add_parser("tasks", help="print the task table").set_defaults(func=_cmd_tasks)
    sub.add_parser("budgets", help="print the budgets").set_defaults(func=_cmd_budgets)
    rp = sub.add_parser("report", help="regenerate the generated sections of paper_repro.md "
                        "from results/",
                        description="Mirror the finished live runs into results/ (new records, "
                        "or replications beside the records), then regenerate the generated "
                        "sections of paper_repro.md.")
    rp.add_argument("--sections", nargs="+", metavar="NAME",
                    help="only these sections (default: every one; e.g. replications)")
    rp.add_argument("--no-sync", action="store_true",
                    help="do not mirror the live runs first; read results/ as it is")
    rp.set_defaults(func=_cmd_report)

    sw = sub.add_parser("sweep", help="train and evaluate a grid of runs (local pool or Dask)",
                        description="Train and evaluate (natural, MC, MR) every job of a grid "
                        "into runs/<budget>/; finished jobs are skipped, failed ones recorded.")
    sw.add_argument("--budget", type=_budget, default=DEFAULT_BUDGET,
                    help=f"one of {', '.join(BUDGET_NAMES)} (default {DEFAULT_BUDGET})")
    sw.add_argument("--grid", default="main", help="main (notebook 05), table2, table3 "
                    "(ablations) or table7 (SAFER at each fixed mstep.beta_tilde_value of "
                    "sweep.TABLE7_BETA_TILDE, the adopted defaults; at each xi_adv of the paper's "
                    "Table 7 with --set mstep.beta_tilde_schedule=dual); default main")
    sw.add_argument("--tasks", nargs="+", metavar="TASK", help="replace the grid's tasks")
    sw.add_argument("--methods", nargs="+", metavar="METHOD", help="replace the grid's methods")
    sw.add_argument("--seeds", nargs="+", type=int, metavar="K", help="replace the grid's seeds")
    sw.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="config override for every job, e.g. epochs=10 (repeatable; gives the "
                    "runs their own folder <method>+FIELD=VALUE)")
    sw.add_argument("--workers", type=int, help="local worker processes (default: the cores)")
    sw.add_argument("--scheduler", metavar="ADDRESS",
                    help="run on a Dask scheduler, e.g. tcp://host:8786, instead of locally")
    sw.add_argument("--summary", metavar="PATH",
                    help="where to write the JSON summary (default runs/<budget>/sweep_summary.json)")
    sw.add_argument("--plan", action="store_true",
                    help="print the job count and estimated CPU-hours; run nothing")
    sw.set_defaults(func=_cmd_sweep)
    _add_evaluate(sub)
    _add_agents(sub)
    _add_replicate(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
