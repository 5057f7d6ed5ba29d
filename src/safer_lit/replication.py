"""Replications: a re-run of a committed record is set beside the record, never written over it.

A committed record (``results/<budget>/runs/<task>/<label>/seed<k>/``) is evidence: its
numbers are what ``paper_repro.md`` reports. The same seed on the same machine gives the
same numbers bit for bit; on another CPU (another ``torch.backends.cpu.get_cpu_capability()``,
another BLAS core type) the float kernels differ in their last bits and a training run
drifts from its record from the first epoch on (:mod:`safer_lit.machine`). Such a re-run is a
**replication**, and it is kept as one::

    results/<budget>/replications/<machine-tag>/<task>/<label>/seed<k>/

:func:`mirror` is the rule by which ``safer-lit report`` (``report.sync_runs``) copies a
finished live run from ``runs/`` into ``results/``:

* no record yet: the run becomes the record (``new``);
* the record *is* this run (its ``progress.csv`` is byte for byte the live one, wall times
  included, so it was mirrored from it): the record is refreshed (``updated``);
* a record with the same config from another run: the run goes to the replication area of
  its machine (``replication``); the record is not touched;
* a record with another config (a preset or default changed since): the record is superseded,
  and replaced by the run (``replaced``).

:func:`compare` sets a replication beside its record: bitwise identical or not (the progress
rows without their timing columns, every evaluation file both have, the agents' weights),
the first epoch whose progress row differs, and the evaluation means side by side.
When a record is replaced and archived (``results/archive/runs/<name>/<budget>/<task>/...``),
its replications follow it into ``results/archive/runs/<name>/<budget>/replications/<machine-tag>/``
(:func:`archive_superseded`), so that its machine's slot is free for a replication of the
record now in its place, and the pair is still compared where it lies.
``safer-lit replicate RUN_DIR`` re-trains a record from its ``config.json`` straight into
the replication area (:func:`replicate`) and prints the comparison.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from safer_lit.machine import machine_info, machine_tag, same_kernels
from safer_lit.runs import RunDir, read_config

__all__ = ["REPLICATIONS", "TIMING_COLUMNS", "record_parts", "replication_dir", "record_of",
           "run_files", "copy_run",
           "same_config", "same_run", "mirror", "tables_dir", "Comparison", "compare",
           "replications", "archived_record", "superseded_replications", "paired_replications",
           "replica_parts", "archive_replication", "archive_superseded", "promotion_places",
           "promote_replication",
           "replicate"]

REPLICATIONS = "replications"
"""Folder of ``results/<budget>/`` that holds the replications, one folder per machine tag."""
TIMING_COLUMNS: tuple[str, ...] = ("wall_time", "steps_per_s")
"""Progress columns that measure time, not the run: left out of every comparison."""
COUNTERS_IGNORED: tuple[str, ...] = ("train_seconds", "steps_per_s", "machine", "agent_sha256")
"""``done.json`` keys that are not the run's numbers (time, machine, the agent file's hash,
which covers the machine record inside it)."""


def record_parts(path: str | os.PathLike) -> tuple[Path, str, Path]:
    """``(budget folder, budget, run path)`` of a record ``<root>/<budget>/runs/<task>/<label>/seed<k>``:
    e.g. ``(results/small, "small", ball-circle/safer/seed0)``. Raises ``ValueError`` for a
    path of another shape."""
    from safer_lit.budgets import BUDGET_NAMES

    path = Path(path).resolve()
    parts = path.parts
    if len(parts) < 6 or parts[-4] != "runs" or not parts[-1].startswith("seed") \
            or not parts[-1][4:].isdigit() or parts[-5] not in BUDGET_NAMES:
        raise ValueError(f"{path} is not a run record: expected "
                         f"<results>/<budget>/runs/<task>/<label>/seed<k> with a budget of "
                         f"{list(BUDGET_NAMES)}")
    return path.parents[3], parts[-5], Path(*parts[-3:])


def replication_dir(record: str | os.PathLike, tag: str) -> Path:
    """Where the replication on machine ``tag`` of ``record`` lives:
    ``<results>/<budget>/replications/<tag>/<task>/<label>/seed<k>``."""
    root, _, rel = record_parts(record)
    return root / REPLICATIONS / tag / rel


def record_of(records: str | os.PathLike, rel: str | os.PathLike, budget: str) -> Path:
    """The record folder under ``records`` (``results/<budget>/runs``) of the live run at
    ``rel`` (``<task>/<label>/seed<k>``): ``sweep.record_folder``, so a record whose folder
    spells the same job another way is found; ``records / rel`` for a folder that is no job."""
    from safer_lit.sweep import record_folder

    rel = Path(rel)
    if len(rel.parts) == 3 and rel.parts[2].startswith("seed") and rel.parts[2][4:].isdigit():
        try:
            return record_folder(records, rel.parts[0], rel.parts[1], int(rel.parts[2][4:]),
                                 budget)
        except (ValueError, TypeError):
            pass
    return Path(records) / rel


def run_files(run: Path) -> list[Path]:
    """The files of a run that are mirrored into git: its CSV and JSON files (``eval/``
    included) and ``agent.pt``; never a checkpoint, lock or temporary file."""
    return [f for f in sorted(run.rglob("*")) if f.is_file()
            and (f.suffix in (".csv", ".json") or f.name == RunDir.AGENT)]


def same_config(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two runs have the same config, both read in today's shape
    (:func:`safer_lit.configs.normalize`, as ``sweep.finished_dir`` compares them)."""
    have_a, have_b = read_config(a), read_config(b)
    return have_a is not None and have_a == have_b


def same_run(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether two folders hold one run: byte-identical ``progress.csv``, wall times included
    (two trainings never log the same wall times, so only a copy matches)."""
    pa, pb = Path(a) / RunDir.PROGRESS, Path(b) / RunDir.PROGRESS
    return pa.exists() and pb.exists() and pa.read_bytes() == pb.read_bytes()


def copy_run(live: str | os.PathLike, target: str | os.PathLike, changed_only: bool = False
             ) -> int:
    """Copy the mirrored files of ``live`` (:func:`run_files`) into ``target``; return how many
    were written. ``changed_only`` skips a file whose bytes ``target`` already holds: its mtime
    stays, and the count is of the files that changed."""
    live, target = Path(live), Path(target)
    n = 0
    for f in run_files(live):
        dst = target / f.relative_to(live)
        if changed_only and dst.exists() and dst.read_bytes() == f.read_bytes():
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(f, dst)
        n += 1
    return n


def mirror(live: str | os.PathLike, record: str | os.PathLike) -> tuple[str, Path, int]:
    """Copy the finished live run ``live`` to its record folder ``record``, or beside it
    (the rule in the module docstring); return ``(action, folder written, files copied)``,
    action ``new``, ``updated``, ``replaced``, ``replication`` or ``kept`` (the replication
    area of this machine already holds another run of this record: nothing is written, and
    a warning says so)."""
    live, record = Path(live), Path(record)
    if not (live / RunDir.DONE).exists():
        raise ValueError(f"{live} is not finished (no {RunDir.DONE}); only finished runs are "
                         f"mirrored")
    if not (record / RunDir.DONE).exists():
        return "new", record, copy_run(live, record)
    if same_run(live, record):
        return "updated", record, copy_run(live, record)
    if not same_config(live, record):
        shutil.rmtree(record)
        return "replaced", record, copy_run(live, record)
    tag = machine_tag(json.loads((live / RunDir.DONE).read_text()).get("machine"))
    target = replication_dir(record, tag)
    why = "another replication of it on this machine"
    if (target / RunDir.DONE).exists() and not same_config(target, record):
        # the slot holds a replication of the record this one replaced: it goes to that
        # record's archive, when there is one, and frees the slot
        budget_dir, _, rel = record_parts(record)
        archived = archived_record(budget_dir, rel, target)
        why = ("a replication of the record of another config this one replaced, with no "
               "archived copy of that record to go beside (replication.archive_replication)")
        if archived is not None:
            try:
                archive_replication(target, archived)
            except ValueError as err:
                why = f"a replication of the record this one replaced, which cannot move: {err}"
    if (target / RunDir.DONE).exists() and not same_run(live, target):
        warnings.warn(f"{live} re-runs the record {record}, and {target} already holds {why}; "
                      f"nothing was copied (move that folder away to write this one)",
                      stacklevel=2)
        return "kept", target, 0
    return "replication", target, copy_run(live, target)


def tables_dir(budget: str, run: str | os.PathLike) -> Path:
    """Where a notebook writes the tables it computes from the agent of ``run``:
    ``results/<budget>/`` when ``run`` is a committed record, or a live run no record has
    (yet); ``results/<budget>/replications/<machine-tag>/`` when ``run`` re-runs a committed
    record (another run of the same job), so that the record's tables are not overwritten by
    a replication's."""
    from safer_lit.paths import results_dir, runs_dir

    run = Path(run).resolve()
    root = results_dir(budget)
    live_root = runs_dir(budget).resolve()
    if live_root not in run.parents:
        return root                                   # the record itself (or elsewhere)
    record = record_of(root / "runs", run.relative_to(live_root), budget)
    if not (record / RunDir.DONE).exists() or same_run(run, record):
        return root
    tag = machine_tag(_done(run).get("machine")) if (run / RunDir.DONE).exists() \
        else machine_info()["tag"]
    path = root / REPLICATIONS / tag
    path.mkdir(parents=True, exist_ok=True)
    return path


# -----------------------------------------------------------------------------
# Comparison
# -----------------------------------------------------------------------------

def _rows(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    header, body = (rows[0], rows[1:]) if rows else ([], [])
    keep = [i for i, c in enumerate(header) if c not in TIMING_COLUMNS]
    return [header[i] for i in keep], [[r[i] for i in keep] for r in body]


def _weights_equal(a: Path, b: Path) -> bool | None:
    import torch

    from safer_lit.training import read_agent

    if not ((a / RunDir.AGENT).exists() and (b / RunDir.AGENT).exists()):
        return None
    wa, wb = read_agent(a / RunDir.AGENT), read_agent(b / RunDir.AGENT)
    for net in ("actor", "q_r", "q_c"):
        if wa[net].keys() != wb[net].keys() or not all(
                torch.equal(wa[net][k], wb[net][k]) for k in wa[net]):
            return False
    return True


@dataclass
class Comparison:
    """A replication set beside its record."""

    record: Path
    replication: Path
    progress_identical: bool
    """The progress rows, timing columns left out, are equal as text (repr-exact floats)."""
    first_epoch: int | None
    """The first epoch whose progress row differs (``None``: none differs)."""
    columns: tuple[str, ...]
    """The columns that differ in that row (of those both runs log)."""
    counters_identical: bool
    """``done.json``'s counters (env steps, updates, cumulative cost, ...) are equal."""
    weights_identical: bool | None
    """The agents' weights are equal bit for bit (``None``: one of them ships no agent)."""
    evaluations: pd.DataFrame
    """One row per evaluation file both have: ``file``, ``identical`` and the reward and
    cost means of record and replication."""
    machines: tuple[str, str]
    """Machine tags of the record and the replication."""
    same_kernels: bool | None
    """Whether both ran the same float kernels (``safer_lit.machine.same_kernels``)."""
    record_machine: dict[str, Any] = field(default_factory=dict, repr=False)
    replication_machine: dict[str, Any] = field(default_factory=dict, repr=False)
    unshared_columns: tuple[str, ...] = ()
    """Progress columns only one of the two logs (a record written before a column existed);
    the progress is then not identical, and the first differing epoch is read on the rest."""

    @property
    def identical(self) -> bool:
        """Bitwise identical: progress, counters, every shared evaluation and the weights."""
        return (self.progress_identical and self.counters_identical
                and bool(self.evaluations.identical.all()) and self.weights_identical is not False)

    def text(self) -> str:
        """A few lines for the terminal."""
        lines = [f"record      {self.record} ({self.machines[0]})",
                 f"replication {self.replication} ({self.machines[1]})",
                 f"bitwise identical: {'yes' if self.identical else 'no'}"]
        if self.unshared_columns:
            lines.append(f"columns only one run logs: {', '.join(self.unshared_columns)}")
        if self.first_epoch is not None:
            lines.append(f"first differing epoch: {self.first_epoch} "
                         f"(columns {', '.join(self.columns)})")
        if self.weights_identical is not None:
            lines.append(f"agent weights identical: {'yes' if self.weights_identical else 'no'}")
        if self.same_kernels is not None:
            lines.append(f"same float kernels (CPU capability, BLAS core type, versions): "
                         f"{'yes' if self.same_kernels else 'no'}")
        for r in self.evaluations.itertuples():
            lines.append(f"  {r.file}: reward {r.record_reward:.2f} vs {r.replication_reward:.2f}, "
                         f"cost {r.record_cost:.2f} vs {r.replication_cost:.2f}"
                         f"{'' if r.identical else ' (differs)'}")
        return "\n".join(lines)


def _done(run: Path) -> dict[str, Any]:
    path = run / RunDir.DONE
    return json.loads(path.read_text()) if path.exists() else {}


def compare(record: str | os.PathLike, replication: str | os.PathLike) -> Comparison:
    """Set the finished run ``replication`` beside the finished run ``record``."""
    record, replication = Path(record), Path(replication)
    for run in (record, replication):
        if not (run / RunDir.PROGRESS).exists():
            raise ValueError(f"{run} is not a run: it has no {RunDir.PROGRESS}")
    (ha, ra), (hb, rb) = _rows(record / RunDir.PROGRESS), _rows(replication / RunDir.PROGRESS)
    # A column one of them lacks (a record from before it was logged) is named; the first
    # differing epoch is read on the columns both have.
    shared = [c for c in ha if c in hb]
    ia, ib = [ha.index(c) for c in shared], [hb.index(c) for c in shared]
    only = tuple(sorted(set(ha) ^ set(hb)))
    first, columns = None, ()
    for i in range(max(len(ra), len(rb))):
        a, b = (ra[i] if i < len(ra) else None), (rb[i] if i < len(rb) else None)
        if a is None or b is None:
            first, columns = i + 1, ("(missing row)",)
            break
        x, y = [a[j] for j in ia], [b[j] for j in ib]
        if x != y:
            first = int(a[ha.index("epoch")]) if "epoch" in ha else i + 1
            columns = tuple(c for c, u, v in zip(shared, x, y) if u != v)
            break
    da, db = _done(record), _done(replication)
    counters = {k: v for k, v in da.items() if k not in COUNTERS_IGNORED}
    rows = []
    for f in sorted((record / "eval").glob("*.csv")):
        g = replication / "eval" / f.name
        if not g.exists():
            continue
        a, b = pd.read_csv(f), pd.read_csv(g)
        rows.append({"file": f.name, "identical": f.read_bytes() == g.read_bytes(),
                     "record_reward": a.reward.mean(), "replication_reward": b.reward.mean(),
                     "record_cost": a.cost.mean(), "replication_cost": b.cost.mean()})
    evaluations = pd.DataFrame(rows, columns=["file", "identical", "record_reward",
                                              "replication_reward", "record_cost",
                                              "replication_cost"])
    ma, mb = da.get("machine") or {}, db.get("machine") or {}
    return Comparison(record, replication, first is None and not only, first, columns,
                      counters == {k: v for k, v in db.items() if k not in COUNTERS_IGNORED},
                      _weights_equal(record, replication), evaluations,
                      (machine_tag(ma), machine_tag(mb)), same_kernels(ma, mb), ma, mb,
                      unshared_columns=only)


def replications(budget_dir: str | os.PathLike) -> list[tuple[Path, Path]]:
    """``(record, replication)`` of every finished replication under
    ``<budget_dir>/replications/`` whose record exists, in path order.

    The record is ``<budget_dir>/runs/<task>/<label>/seed<k>`` when that folder holds the
    replication's config. When a record of another config has since taken its place (a re-run
    at new defaults), the one replicated is looked up where the records it replaced were
    archived, ``results/archive/runs/<name>/<budget>/<task>/<label>/seed<k>``
    (:func:`archived_record`)."""
    return [(record, replica) for record, replica in paired_replications(budget_dir)
            if record is not None]


def superseded_replications(budget_dir: str | os.PathLike) -> list[Path]:
    """The finished replications under ``<budget_dir>/replications/`` whose record was replaced
    by a run of another config and has no archived copy (:func:`replications` leaves them out:
    there is nothing of their config to compare them with)."""
    return [replica for record, replica in paired_replications(budget_dir) if record is None]


def paired_replications(budget_dir: str | os.PathLike) -> list[tuple[Path | None, Path]]:
    """``(record, replication)`` of every finished replication of ``budget_dir``'s records:
    those under ``<budget_dir>/replications/`` whose record folder exists, with the record as
    :func:`replications` finds it (None where it was replaced and not archived), then those
    archived beside their records (``<results>/archive/runs/<name>/<budget>/replications/``,
    :func:`archive_superseded`), each with its archived record."""
    budget_dir = Path(budget_dir)
    out: list[tuple[Path | None, Path]] = []
    for done in sorted((budget_dir / REPLICATIONS).glob(f"*/*/*/seed*/{RunDir.DONE}")):
        _, rel = replica_parts(done.parent)
        record: Path | None = budget_dir / "runs" / rel
        if not (record / RunDir.DONE).exists():
            continue
        # mirror writes a replication only beside a record of its config, so another config
        # in the record's place means the record was replaced since
        mine, theirs = read_config(done.parent), read_config(record)
        if mine is not None and theirs is not None and mine != theirs:
            record = archived_record(budget_dir, rel, done.parent)
        out.append((record, done.parent))
    archive = budget_dir.parent / "archive" / "runs"
    for done in sorted(archive.glob(f"*/{budget_dir.name}/{REPLICATIONS}/*/*/*/seed*/"
                                    f"{RunDir.DONE}")):
        _, rel = replica_parts(done.parent)
        record = done.parents[5] / rel
        if (record / RunDir.DONE).exists():
            out.append((record, done.parent))
    return out


def replica_parts(replica: str | os.PathLike) -> tuple[str, Path]:
    """``(machine tag, <task>/<label>/seed<k>)`` of a replication folder
    ``.../replications/<tag>/<task>/<label>/seed<k>``, in the results or in the archive."""
    parts = Path(replica).parts
    if len(parts) < 5 or parts[-5] != REPLICATIONS:
        raise ValueError(f"{replica} is not a replication: expected "
                         f".../{REPLICATIONS}/<machine-tag>/<task>/<label>/seed<k>")
    return parts[-4], Path(*parts[-3:])


def archive_replication(replica: str | os.PathLike, archived: str | os.PathLike) -> Path:
    """Move the replication ``replica`` of a record since replaced to the archived copy of that
    record, ``archived`` (``<results>/archive/runs/<name>/<budget>/<task>/<label>/seed<k>``):
    into ``<results>/archive/runs/<name>/<budget>/replications/<tag>/<task>/<label>/seed<k>``.
    Return the new folder. Raises ``ValueError`` when ``archived`` is not an archived record,
    has another config than ``replica``, or when the archive already holds another run in that
    place (then nothing is moved)."""
    from safer_lit.budgets import BUDGET_NAMES

    replica, archived = Path(replica), Path(archived)
    tag, rel = replica_parts(replica)
    parts = archived.parts
    if len(parts) < 7 or parts[-7:-5] != ("archive", "runs") or parts[-4] not in BUDGET_NAMES \
            or parts[-3:] != rel.parts:
        raise ValueError(f"{archived} is not the archived record of {replica}: expected "
                         f"<results>/archive/runs/<name>/<budget>/{rel.as_posix()}")
    if not same_config(replica, archived):
        raise ValueError(f"{replica} is not a replication of {archived}: their configs differ")
    target = archived.parents[2] / REPLICATIONS / tag / rel
    if target.exists():
        if not same_run(replica, target):
            raise ValueError(f"{target} already holds another run; {replica} was not moved")
        copy_run(replica, target, changed_only=True)     # a partial copy is completed first
        shutil.rmtree(replica)
    else:
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.move(str(replica), str(target))
    # the emptied <tag>/<task>/<label> folders go too, up to replications/
    for parent in replica.parents:
        if parent.name == REPLICATIONS or not parent.exists() or any(parent.iterdir()):
            break
        parent.rmdir()
    return target


def archive_superseded(budget_dir: str | os.PathLike) -> list[Path]:
    """Move every replication under ``<budget_dir>/replications/`` whose record was replaced
    and archived (:func:`paired_replications`) beside that archived record
    (:func:`archive_replication`); return the folders it moved them to. Replications of
    current records, and those of a replaced record with no archived copy, stay; so does one
    whose place in the archive holds another run (a warning names it)."""
    budget_dir = Path(budget_dir)
    moved = []
    for record, replica in paired_replications(budget_dir):
        if record is not None and replica.is_relative_to(budget_dir / REPLICATIONS) \
                and not record.is_relative_to(budget_dir / "runs"):
            try:
                moved.append(archive_replication(replica, record))
            except ValueError as err:
                warnings.warn(f"{replica} stays where it is: {err}", stacklevel=2)
    return moved


def archived_record(budget_dir: str | os.PathLike, rel: str | os.PathLike,
                    replica: str | os.PathLike) -> Path | None:
    """The archived record at ``rel`` (``<task>/<label>/seed<k>``) with ``replica``'s config:
    ``<results>/archive/runs/<name>/<budget>/<rel>``, the first in path order; None if none."""
    budget_dir = Path(budget_dir)
    archive = budget_dir.parent / "archive" / "runs"
    for run in sorted(archive.glob(f"*/{budget_dir.name}/{Path(rel).as_posix()}")):
        if (run / RunDir.DONE).exists() and same_config(run, replica):
            return run
    return None


PROMOTING = ".promoting"
"""Suffix of the folder :func:`promote_replication` builds the new record in, beside the old."""


def promotion_places(replica: str | os.PathLike, name: str,
                     record: str | os.PathLike | None = None) -> tuple[Path, Path, Path]:
    """``(record, archived record, archived replication)`` of :func:`promote_replication`,
    after its checks (nothing is changed here). ``record`` defaults to the one beside
    ``replica`` (``<budget>/runs/<task>/<label>/seed<k>``); give it for a replication that lies
    in another tree (a worktree's). Raises ``ValueError`` naming the problem."""
    replica = Path(replica)
    tag, rel = replica_parts(replica)
    if not isinstance(name, str) or not name or "/" in name or name in (".", "..", REPLICATIONS):
        raise ValueError(f"archive name must be one folder name; got {name!r}")
    for f in (RunDir.DONE, RunDir.AGENT):
        if not (replica / f).exists():
            raise ValueError(f"{replica} has no {f}: only a finished replication that ships its "
                             f"agent can become a record")
    record = replica.parents[4] / "runs" / rel if record is None else Path(record)
    budget_dir = record.parents[3]
    archived = budget_dir.parent / "archive" / "runs" / name / budget_dir.name / rel
    place = archived.parents[2] / REPLICATIONS / tag / rel
    staged = record.with_name(record.name + PROMOTING)
    swapped = same_run(record, replica) or (not record.exists() and same_run(staged, replica))
    # a promotion cut short after the swap needs no checks of the record: it only finishes
    if not (swapped and (archived / RunDir.DONE).exists()):
        if not (record / RunDir.DONE).exists():
            raise ValueError(f"{replica} has no record at {record}")
        if not same_config(replica, record):
            raise ValueError(f"{replica} is not a replication of {record}: their configs differ")
        if (record / RunDir.AGENT).exists():
            raise ValueError(f"{record} already ships {RunDir.AGENT}; it is kept, and {replica} "
                             f"stays a replication")
        # the archive keeps the record's mirrored files; anything else would be lost
        extra = sorted(set(f for f in record.rglob("*") if f.is_file()) - set(run_files(record)))
        if extra:
            raise ValueError(f"{record} holds files a record does not ({extra[0].name}, ...); "
                             f"move them away first")
        if archived.exists() and not same_run(record, archived):
            raise ValueError(f"{archived} already holds another run; nothing was changed")
    if place.exists() and not same_run(replica, place):
        raise ValueError(f"{place} already holds another run; nothing was changed")
    return record, archived, place


def promote_replication(replica: str | os.PathLike, name: str) -> tuple[Path, Path]:
    """Make the finished replication ``replica`` its record: for a record that ships no agent
    and cannot be re-trained bit for bit here (trained on another CPU before runs wrote their
    agents), so that its row ships one (issue 22). Return ``(record, moved replication)``.

    The record is copied to ``<results>/archive/runs/<name>/<budget>/<task>/<label>/seed<k>``
    as it is; the replication's files, copied beside it first, then take its place in
    ``<results>/<budget>/runs/``; last, the replication moves beside the archived record
    (:func:`archive_replication`), where ``paired_replications`` still sets the two side by
    side. A promotion cut short is finished by calling again. Raises ``ValueError`` with
    nothing changed (:func:`promotion_places`): not a finished replication shipping an agent,
    no record of its config, a record that ships its own agent or holds other files, or an
    archive place that holds another run.
    """
    replica = Path(replica)
    record, archived, _ = promotion_places(replica, name)
    staged = record.with_name(record.name + PROMOTING)
    if not same_run(record, replica):
        if record.exists():
            if staged.exists():
                shutil.rmtree(staged)
            copy_run(replica, staged)                    # the new record, whole, beside the old
            copy_run(record, archived, changed_only=True)
            shutil.rmtree(record)
        os.replace(staged, record)
    return record, archive_replication(replica, archived)


def replicate(record: str | os.PathLike, *, settings: tuple[str, ...] | None = None
              ) -> Comparison:
    """Re-train the record ``record`` from its ``config.json`` into the replication area of
    this machine (:func:`replication_dir`), evaluate it in the sweep's settings at the
    record's budget, and compare the two (:func:`compare`).

    Idempotent: a replication already finished on this machine is compared again, one cut
    short resumes from its checkpoint (the checkpoint stays out of git, ``.gitignore``).
    """
    from safer_lit import evaluate, sweep
    from safer_lit.learners import config_class, learner
    from safer_lit.training import config_from_dict

    record = Path(record)
    if not record.is_dir():
        raise ValueError(f"{record} is not a run record: no such folder")
    _, budget, _ = record_parts(record)
    for name in (RunDir.CONFIG, RunDir.DONE, RunDir.PROGRESS):
        if not (record / name).exists():
            raise ValueError(f"{record} is not a finished record: it has no {name}")
    values = json.loads((record / RunDir.CONFIG).read_text())
    config = config_from_dict(config_class(values.get("method")), values)
    target = replication_dir(record, machine_info()["tag"])
    agent = learner(config.method).train(config, target)
    evaluate.evaluate_settings(agent, target, budget, settings or sweep.SETTINGS)
    return compare(record, target)
