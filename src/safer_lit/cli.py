"""The ``safer-lit`` command line.

    safer-lit notebooks run [--budget smoke|small|paper] [--only NAME ...] [--out DIR] [--param K=V ...]
    safer-lit notebooks list
    safer-lit tasks
    safer-lit budgets
    safer-lit report
"""

from __future__ import annotations

import argparse
import sys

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

    names = update_paper_repro()
    print(f"paper_repro.md: regenerated {len(names)} section(s): {', '.join(names) or 'none'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="safer-lit", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    nb = sub.add_parser("notebooks", help="run or list the notebooks")
    nb_sub = nb.add_subparsers(dest="action", required=True)
    run = nb_sub.add_parser("run", help="execute notebooks headless with papermill")
    run.add_argument("--budget", type=_budget, default=DEFAULT_BUDGET,
                     help=f"one of {', '.join(BUDGET_NAMES)} (default {DEFAULT_BUDGET})")
    run.add_argument("--only", nargs="+", metavar="NAME", help="notebook names, e.g. 01_cmdp")
    run.add_argument("--out", metavar="DIR", help="output folder (default build/<budget>)")
    run.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                     help="extra notebook parameter, e.g. SEED=1 (repeatable)")
    run.set_defaults(func=_cmd_notebooks_run)
    ls = nb_sub.add_parser("list", help="list the notebooks")
    ls.set_defaults(func=_cmd_notebooks_list)

    sub.add_parser("tasks", help="print the task table").set_defaults(func=_cmd_tasks)
    sub.add_parser("budgets", help="print the budgets").set_defaults(func=_cmd_budgets)
    sub.add_parser("report", help="regenerate the generated sections of paper_repro.md "
                   "from results/").set_defaults(func=_cmd_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
