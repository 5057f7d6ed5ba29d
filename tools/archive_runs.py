"""Archive finished runs that are not kept as records: their files, without checkpoints.

    .venv/bin/python tools/archive_runs.py RUNS_ROOT DEST --what "one line: what the runs tested" \
        [--task ball-circle] [--labels LABEL ...] [--seeds 2 ...]

Copies each finished ``RUNS_ROOT/<task>/<label>/seed<k>/`` (``done.json`` present) to
``DEST/<task>/<label>/seed<k>/``: ``config.json``, ``progress.csv``, ``done.json``, the agent
file ``agent.pt`` when the run wrote one, and the evaluation CSVs under ``eval/`` (the
checkpoint and the replay stay on the machine that ran them). Appends one line per run to ``results/archive/README.md``: its folder and ``--what``.
A run archived before only gains its new evaluation files. Unfinished runs are skipped and listed.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

KEEP = ("config.json", "progress.csv", "done.json", "agent.pt")
README = Path(__file__).resolve().parents[1] / "results" / "archive" / "README.md"


def archive(run: Path, dest: Path) -> bool:
    """Copy one finished run's record files into ``dest``; False when it was archived before
    (then only evaluation files written since, e.g. by ``tools/eval_forms.py``, are added)."""
    new = not (dest / "done.json").exists()
    (dest / "eval").mkdir(parents=True, exist_ok=True)
    for name in KEEP if new else ():
        if (run / name).exists():
            shutil.copy2(run / name, dest / name)
    for f in sorted((run / "eval").glob("*.csv")):
        if not (dest / "eval" / f.name).exists():
            shutil.copy2(f, dest / "eval" / f.name)
    return new


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("root", type=Path)
    ap.add_argument("dest", type=Path)
    ap.add_argument("--what", required=True, help="one line: what the runs tested")
    ap.add_argument("--task", default="ball-circle")
    ap.add_argument("--labels", nargs="*", help="run folders' labels (default: every label)")
    ap.add_argument("--seeds", type=int, nargs="*")
    args = ap.parse_args(argv)
    task_dir = args.root / args.task
    if not task_dir.is_dir():
        raise SystemExit(f"no task folder {task_dir}")
    lines, skipped = [], []
    for run in sorted(task_dir.glob("*/seed*")):
        if args.labels and run.parent.name not in args.labels:
            continue
        seed = int(run.name.removeprefix("seed"))
        if args.seeds and seed not in args.seeds:
            continue
        if not (run / "done.json").exists():
            skipped.append(str(run))
            continue
        dest = args.dest / args.task / run.parent.name / run.name
        if archive(run, dest):
            rel = dest.resolve().relative_to(README.parents[2])
            lines.append(f"* `{rel}`: {args.what}\n")
    if lines:
        README.parent.mkdir(parents=True, exist_ok=True)
        with README.open("a") as f:
            f.writelines(lines)
    print(f"archived {len(lines)} run(s) under {args.dest}; skipped {len(skipped)} unfinished"
          + "".join(f"\n  {s}" for s in skipped))


if __name__ == "__main__":
    main()
