"""Issue 20's re-runs between sessions: keep each finished run in git until its table is complete.

    .venv/bin/python tools/reruns.py keep RUNS_ROOT      # finished live runs -> results/reruns/
    .venv/bin/python tools/reruns.py restore RUNS_ROOT   # results/reruns/ -> live runs (finished)
    .venv/bin/python tools/reruns.py list

The re-runs at the adopted defaults (``safer_lit.configs.ADOPTED``) take many sessions, and a
machine restart loses ``runs/``. Each run is committed the minute it finishes, under
``results/reruns/<budget>/runs/<task>/<label>/seed<k>/``: the files ``safer-lit report`` would
mirror (``safer_lit.replication.run_files``: config, progress, ``done.json``, evaluations,
``agent.pt``). They are not in ``results/<budget>/runs/`` yet, so no table mixes re-run seeds
with the archived records (``results/archive/runs/before-adoption/``). ``restore`` puts them
back in a live ``runs/`` root as finished runs, so a sweep skips them; when every seed of a
table is done, ``safer-lit report`` (its sync) moves them all into ``results/<budget>/runs/`` at
once, and this folder is emptied.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from safer_lit.paths import repo_root
from safer_lit.replication import copy_run

KEPT = repo_root() / "results" / "reruns"


def _finished(root: Path) -> list[Path]:
    return sorted(d.parent for d in root.glob("*/runs/*/*/seed*/done.json")) if root.exists() \
        else []


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("action", choices=["keep", "restore", "list"])
    ap.add_argument("runs_root", type=Path, nargs="?", help="a live runs root (holds <budget>/)")
    args = ap.parse_args(argv)
    if args.action == "list":
        for run in _finished(KEPT):
            print(run.relative_to(KEPT))
        return
    if args.runs_root is None:
        ap.error(f"{args.action} needs RUNS_ROOT (the live runs folder, e.g. runs or /work/runs)")
    live = args.runs_root
    if args.action == "keep":
        runs = sorted(d.parent for d in live.glob("*/*/*/seed*/done.json"))
        for run in runs:
            rel = run.relative_to(live)
            dst = KEPT / rel.parts[0] / "runs" / Path(*rel.parts[1:])
            n = copy_run(run, dst, changed_only=True)
            print(f"kept {rel}: {n} file(s)")
    else:
        for run in _finished(KEPT):
            rel = run.relative_to(KEPT)
            n = copy_run(run, live / rel.parts[0] / Path(*rel.parts[2:]), changed_only=True)
            print(f"restored {rel}: {n} file(s)")


if __name__ == "__main__":
    main()
