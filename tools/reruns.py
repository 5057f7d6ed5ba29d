"""Issue 20's re-runs between sessions: keep each finished run in git until its table is complete.

    .venv/bin/python tools/reruns.py keep RUNS_ROOT      # finished live runs -> results/reruns/
    .venv/bin/python tools/reruns.py restore RUNS_ROOT   # results/reruns/ -> live runs (finished)
    .venv/bin/python tools/reruns.py list
    .venv/bin/python tools/reruns.py promote TASK METHOD [METHOD ...]   # a table's seeds are done
    .venv/bin/python tools/reruns.py promote-replications --archive NAME REPLICATION [...]

The re-runs at the adopted defaults (``safer_lit.configs.ADOPTED``) take many sessions, and a
machine restart loses ``runs/``. Each run is committed the minute it finishes, under
``results/reruns/<budget>/runs/<task>/<label>/seed<k>/``: the files ``safer-lit report`` would
mirror (``safer_lit.replication.run_files``: config, progress, ``done.json``, evaluations,
``agent.pt``). They are not in ``results/<budget>/runs/`` yet, so no table mixes re-run seeds
with the archived records (``results/archive/runs/before-adoption/``). ``restore`` puts them
back in a live ``runs/`` root as finished runs, so a sweep skips them; when every seed of a
table is done, ``safer-lit report`` (its sync) moves them all into ``results/<budget>/runs/`` at
once, and this folder is emptied. ``promote`` does that for one task's methods by hand
(``replication.mirror``: each re-run replaces the record of the other config in its place), and
refuses while a record it would replace has no copy in ``results/archive/runs/``; the
replications of the records it replaced follow them into the archive
(``replication.archive_superseded``).

``promote-replications`` is for records that ship no agent and cannot be re-trained bit for bit
here (trained on another CPU before runs wrote agents): each finished replication given
(``.../<budget>/replications/<tag>/<task>/<label>/seed<k>``, in this repository's ``results/``
or in a worktree's, which is copied in first) replaces its record, the record archived under
``results/archive/runs/NAME/`` with the replication beside it
(``replication.promote_replication``).
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

from safer_lit.budgets import BUDGET_NAMES
from safer_lit.paths import repo_root
from safer_lit.replication import (archive_superseded, copy_run, mirror, promote_replication,
                                   promotion_places, record_of, replica_parts, same_config,
                                   same_run)

KEPT = repo_root() / "results" / "reruns"


def _finished(root: Path) -> list[Path]:
    return sorted(d.parent for d in root.glob("*/runs/*/*/seed*/done.json")) if root.exists() \
        else []


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("action", choices=["keep", "restore", "list", "promote", "promote-replications"])
    ap.add_argument("runs_root", nargs="?", help="a live runs root (holds <budget>/); for "
                    "promote, the task; for promote-replications, a replication folder")
    ap.add_argument("methods", nargs="*", help="promote: the method folders to move; "
                    "promote-replications: more replication folders")
    ap.add_argument("--archive", help="promote-replications: the archive folder name of the "
                    "replaced records (results/archive/runs/NAME/)")
    args = ap.parse_intermixed_args(argv)
    if args.archive is not None and args.action != "promote-replications":
        ap.error(f"--archive is an option of promote-replications, not of {args.action}")
    if args.action == "promote-replications":
        if args.runs_root is None or not args.archive:
            ap.error("promote-replications needs --archive NAME and at least one REPLICATION")
        for record, moved in promote_replications([Path(r) for r in [args.runs_root, *args.methods]],
                                                  args.archive):
            print(f"promoted {record.relative_to(repo_root())}; replication beside its archived "
                  f"record: {moved.relative_to(repo_root())}")
        return
    if args.action == "promote":
        if args.runs_root is None or not args.methods:
            ap.error("promote needs TASK and at least one METHOD")
        promote(args.runs_root, args.methods)
        return
    if args.action == "list":
        for run in _finished(KEPT):
            print(run.relative_to(KEPT))
        return
    if args.runs_root is None:
        ap.error(f"{args.action} needs RUNS_ROOT (the live runs folder, e.g. runs or /work/runs)")
    live = Path(args.runs_root)
    if args.action == "keep":
        # a live root also holds folders that are no budget (calibration runs): not re-runs
        runs = sorted(d.parent for d in live.glob("*/*/*/seed*/done.json")
                      if d.parts[-5] in BUDGET_NAMES)
        records = repo_root() / "results"
        for run in runs:
            rel = run.relative_to(live)
            budget, inner = rel.parts[0], Path(*rel.parts[1:])
            if same_run(run, record_of(records / budget / "runs", inner, budget)):
                continue                   # promoted already: the run is its record
            dst = KEPT / budget / "runs" / inner
            n = copy_run(run, dst, changed_only=True)
            print(f"kept {rel}: {n} file(s)")
    else:
        for run in _finished(KEPT):
            rel = run.relative_to(KEPT)
            n = copy_run(run, live / rel.parts[0] / Path(*rel.parts[2:]), changed_only=True)
            print(f"restored {rel}: {n} file(s)")


def promote_replications(replicas: list[Path], archive: str) -> list[tuple[Path, Path]]:
    """Promote each of ``replicas`` (:func:`~safer_lit.replication.promote_replication`), all
    checked before any is changed; one that lies outside this repository's replication area (a
    pinned worktree's ``results/``) is copied in first."""
    results = repo_root() / "results"
    plan = []
    for replica in replicas:
        try:
            tag, rel = replica_parts(replica)
            budget = replica.parents[4].name
            if budget not in BUDGET_NAMES:
                raise ValueError(f"{replica}: {budget!r} is not a budget ({list(BUDGET_NAMES)})")
            here = results / budget / "replications" / tag / rel
            if (here / "done.json").exists() and not same_run(replica, here):
                raise ValueError(f"{here} already holds another replication; {replica} not copied")
            promotion_places(replica, archive, record=results / budget / "runs" / rel)
        except ValueError as err:
            raise SystemExit(str(err)) from err
        plan.append((replica, here))
    done = []
    for replica, here in plan:
        if replica.resolve() != here.resolve():
            copy_run(replica, here, changed_only=True)
        done.append(promote_replication(here, archive))
    return done


def promote(task: str, methods: list[str]) -> None:
    """Move every kept re-run of ``methods`` on ``task`` into ``results/<budget>/runs/``: each
    to its record's folder (``replication.record_of``, so a label spelt the old way,
    ``safer+xi_adv=0.03``, is found), replacing a record of another config only when that
    record has a copy under ``results/archive/runs/*/<budget>/``."""
    results = repo_root() / "results"
    runs = [r for r in _finished(KEPT) if r.parts[-3] == task and r.parts[-2] in methods]
    if not runs:
        raise SystemExit(f"no kept re-runs of {methods} on {task!r}; kept: "
                         f"{sorted({'/'.join(r.parts[-3:-1]) for r in _finished(KEPT)})}")
    targets = {}
    for run in runs:
        rel = run.relative_to(KEPT)
        budget, inner = rel.parts[0], Path(*rel.parts[2:])
        record = record_of(results / budget / "runs", inner, budget)
        targets[run] = record
        if not (record / "done.json").exists() or same_config(run, record):
            continue                       # nothing is replaced (a new record, or a replication)
        old = record.relative_to(results / budget / "runs").as_posix()
        if not any(same_run(record, a) for a in (results / "archive" / "runs").glob(f"*/{budget}/{old}")):
            raise SystemExit(f"{record} has no copy under results/archive/runs/*/{budget}/{old}; "
                             f"archive it before a re-run replaces it")
    for run, record in targets.items():
        action, folder, n = mirror(run, record)
        print(f"{action} {folder.relative_to(results)}: {n} file(s)")
        if action != "kept":               # "kept" copied nothing: the re-run stays here
            shutil.rmtree(run)
    # every replication of a replaced, archived record follows it into the archive (those of
    # the records just replaced, and any left from before)
    for budget in sorted({run.relative_to(KEPT).parts[0] for run in runs}):
        for moved in archive_superseded(results / budget):
            print(f"archived replication {moved.relative_to(results)}")


if __name__ == "__main__":
    main()
