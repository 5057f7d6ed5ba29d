r"""Sweeps: a grid of runs over task x method x seed at a budget, each trained and then
evaluated (``natural``, ``mc``, ``mr``) into its own run directory, on a local process
pool or on a Dask cluster.

A **job** (:class:`Job`) is ``(task, method, seed, budget, overrides)``. ``overrides`` are
config fields set on top of the method's Table 4 preset and the budget, e.g.
``{"mstep.beta_tilde_value": 0.16}`` for a Table 7 run (keys are field paths,
:mod:`safer_lit.configs`; a bare name of one nested field is read as its path). One job does exactly what notebook 05 does for
one run, so the notebooks and reports read the same files:

1. ``cfg = make_config(method, task, seed, budget, overrides)`` of the method's learner
   module (:data:`LEARNERS`: ``safer_lit.offpolicy`` or ``safer_lit.onpolicy``);
2. ``train(cfg, path)``: idempotent (``done.json`` -> load) and resumable (checkpoint);
3. ``evaluate.evaluate_settings(agent, path, budget, SETTINGS)``: ``evaluate_cached`` for
   each setting of :data:`SETTINGS` at the budget's episodes and envs, MC and MR once per
   form of ``evaluate.ADOPTED_FORMS`` (the evaluation's attacker, issue 26), cached as
   ``<path>/eval/<label>_eps..._n..._k..._srun.csv`` (:func:`eval_files`).

Run directories
---------------
A job without overrides lives where the module's ``run_path`` puts it,
``runs/<budget>/<task>/<method>/seed<k>/`` (notebook 05's directory). A job with
overrides gets its own method folder, the method name followed by ``+field=value`` for
each override in field order: SAFER with ``xi_adv=0.03`` is
``runs/<budget>/ball-circle/safer+mstep.xi_adv=0.03/seed0/`` (:attr:`Job.label`). The
``method`` column of its evaluation CSVs still says ``safer``; its ``config.json``
holds ``mstep.xi_adv``. An override equal to the value the preset and budget already give is
dropped (:meth:`Job.canonical`), so Table 7's ``beta_tilde_value=0.64`` (the adopted value)
*is* the main SAFER run and is not trained twice.

Idempotence and failures
------------------------
A job whose directory has ``done.json`` and its evaluation files (:func:`eval_files`) is
finished and skipped without starting a worker (a stale ``failed.json`` there is removed). Anything
else is (re)run: training resumes from its checkpoint and finished evaluations are read
back. A job that raises writes
``<path>/failed.json`` (the job, the error, the traceback, host and pid) and the sweep
goes on; a later successful run of the job deletes it. A worker that dies (a crashed
process of the local pool) fails the jobs it took down the same way. The sweep's
summary (:class:`SweepSummary`, written to ``runs/<budget>/sweep_summary.json`` by
the CLI) counts done, skipped and failed jobs; ``safer-lit sweep`` exits with 1 when
any failed.

Executors
---------
* **Local** (default): a :class:`concurrent.futures.ProcessPoolExecutor` with
  ``workers`` processes (``spawn``, so no torch state is forked).
* **Dask distributed**: ``scheduler="tcp://host:port"`` (or a ``client``). Each job is
  one task; run every worker with one thread (``dask worker --nthreads 1``, or
  ``SLURMCluster(cores=1, processes=1)`` of dask-jobqueue). A worker that dies is
  restarted by its nanny and its job is resubmitted by the scheduler; the job
  resumes from its checkpoint. The run directories must be on a file system the
  workers share; they get the absolute path the client resolved
  (:func:`safer_lit.paths.runs_dir`, so ``SAFER_LIT_RUNS`` is read on the client).

Each job runs with one torch and BLAS thread (:func:`safer_lit.runs.single_threaded`)
and without per-epoch progress bars; the sweep shows one bar over jobs.

Grids
-----
:data:`GRIDS`: ``main`` is notebook 05's grid (the budget's ``train_methods``); ``table2``
every method of the paper's Table 2 that is registered; ``table3`` SAFER and its
ablations (Tables 3 / 8); ``table7`` SAFER along Table 7's knob (:data:`TABLE7_KNOB`): at a
fixed $\tilde\beta$ (the adopted defaults) each ``mstep.beta_tilde_value`` of
:data:`TABLE7_BETA_TILDE`, where $\tilde\xi$ enters no gradient; under
``mstep.beta_tilde_schedule=dual`` each $\tilde\xi$ (``xi_adv``) of the paper's Table 7 for
its task. Tasks and seeds are the budget's ``train_tasks`` and
``train_seeds`` (for ``table3`` / ``table7``: those of them the paper's table has);
any axis can be replaced.

Plans
-----
:mod:`safer_lit.plans` counts a grid's jobs and estimates their CPU-hours without running
anything (``safer-lit sweep --plan``).

Usage::

    safer-lit sweep --budget small --plan
    safer-lit sweep --budget small --workers 2
    safer-lit sweep --budget small --grid table7 --tasks ball-circle car-circle
    safer-lit sweep --budget paper --scheduler tcp://scheduler-host:8786
"""

from __future__ import annotations

import contextlib
import json
import math
import multiprocessing
import os
import re
import socket
import time
import traceback
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from types import ModuleType
from typing import Any, Callable

from safer_lit import configs
from safer_lit.learners import LEARNERS, config_class
from safer_lit.budgets import BUDGET_NAMES, Budget, get_budget
from safer_lit.progress import progress

__all__ = ["Job", "JobResult", "SweepSummary", "LEARNERS", "SETTINGS", "GRIDS", "config_class",
           "TABLE7_BETA_TILDE", "TABLE7_KNOB", "grid", "validate", "job_dir", "eval_files",
           "is_finished", "parse_label",
           "canonical_label", "record_folder", "recorded_dir",
           "finished_dir", "job_agent", "collect", "collect_if_finished", "run_job", "run_sweep"]

SETTINGS: tuple[str, ...] = ("natural", "mc", "mr")
"""Evaluation settings of every job (Table 2)."""
GRIDS: tuple[str, ...] = ("main", "table2", "table3", "table7")
"""Named grids of :func:`grid`."""
TABLE3_METHODS: tuple[str, ...] = ("safer-without-vm", "safer-without-kl", "safer-without-mle",
                                   "safer")
"""SAFER and its ablations, Table 3 / Table 8."""
FAILED = "failed.json"
"""File a failed job leaves in its run directory."""
DONE, SKIPPED = "done", "skipped"
TABLE7_BETA_TILDE: tuple[float, ...] = (0.16, 0.32, 0.64, 1.28, 2.56)
"""Table 7 under a fixed beta-tilde (the adopted defaults): SAFER at these values of
``mstep.beta_tilde_value``, factors of 2 around the adopted 0.64. There xi-tilde enters no
gradient, so beta-tilde is the knob and the xi-tilde a run meets is measured
(:func:`safer_lit.tables.measured_xi_adv`; docs/offpolicy_findings.md, "Table 7 at the adopted
defaults: the reading, decided before its runs")."""
TABLE7_KNOB: dict[str, str] = {"fixed": "mstep.beta_tilde_value", "dual": "mstep.xi_adv"}
"""The field grid ``table7`` varies, by ``mstep.beta_tilde_schedule``: the fixed beta-tilde, or
the xi-tilde of Eq. (8) where beta-tilde follows Eq. (65) and xi-tilde acts."""

# -----------------------------------------------------------------------------
# Jobs
# -----------------------------------------------------------------------------

def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _freeze(value: Any) -> Any:
    return tuple(_freeze(v) for v in value) if isinstance(value, (list, tuple)) else value


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, tuple):
        return "x".join(_fmt(v) for v in value)
    return re.sub(r"[^A-Za-z0-9._-]", "_", str(value))


@dataclass(frozen=True)
class Job:
    """One run of a sweep: train ``method`` on ``task`` with ``seed`` at ``budget``, then evaluate."""

    task: str
    """A task of :data:`safer_lit.envs.TASKS`."""
    method: str
    """A method of :data:`LEARNERS`."""
    seed: int
    """Training seed (non-negative); evaluation uses the same seed."""
    budget: str
    """A budget of :data:`safer_lit.budgets.BUDGETS` (sizes of training and evaluation)."""
    overrides: tuple[tuple[str, Any], ...] = ()
    """Config fields set on top of preset and budget, as sorted ``(path, value)`` pairs
    (a dict is accepted; bare names of one nested field become their paths)."""
    budget_spec: Budget = field(init=False, compare=False, repr=False)
    """The :class:`~safer_lit.budgets.Budget` named by :attr:`budget`, resolved once."""

    def __post_init__(self):
        from safer_lit.envs import TASK_NAMES

        if not isinstance(self.budget, str):
            raise TypeError(f"budget must be a string, one of {list(BUDGET_NAMES)}; "
                            f"got {self.budget!r} of type {type(self.budget).__name__}")
        object.__setattr__(self, "budget_spec", get_budget(self.budget))
        if not isinstance(self.task, str) or self.task not in TASK_NAMES:
            raise ValueError(f"unknown task {self.task!r}; valid tasks are {list(TASK_NAMES)}")
        if not isinstance(self.method, str) or self.method not in LEARNERS:
            raise ValueError(f"unknown method {self.method!r}; valid methods are {list(LEARNERS)}")
        if not _is_int(self.seed):
            raise TypeError(f"seed must be an int; got {self.seed!r} of type "
                            f"{type(self.seed).__name__}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0; got {self.seed}")
        overrides = self.overrides
        if isinstance(overrides, Mapping):
            overrides = overrides.items()
        try:
            pairs = [(k, _freeze(v)) for k, v in overrides]
        except (TypeError, ValueError):
            raise TypeError(f"overrides must be a dict of config fields; got {self.overrides!r}") from None
        for key, _ in pairs:
            if not isinstance(key, str):
                raise TypeError(f"override names must be strings; got {key!r}")
        cls = config_class(self.method)
        pairs = [(configs.resolve(cls, k), v) for k, v in pairs]
        if len({k for k, _ in pairs}) != len(pairs):
            raise ValueError(f"an override is given twice in {pairs}")
        object.__setattr__(self, "overrides", tuple(sorted(pairs)))

    @property
    def module(self) -> ModuleType:
        """The learner module that trains :attr:`method` (:data:`LEARNERS`)."""
        return LEARNERS[self.method]

    @property
    def label(self) -> str:
        """Folder of this job's method: the method, then ``+field=value`` per override."""
        return self.method + "".join(f"+{k}={_fmt(v)}" for k, v in self.overrides)

    @property
    def name(self) -> str:
        """``<budget>/<task>/<label>/seed<k>``: the job's run directory under ``runs/``."""
        return f"{self.budget}/{self.task}/{self.label}/seed{self.seed}"

    def config(self):
        """The run's config: ``make_config(method, task, seed, budget, overrides)``."""
        return self.module.make_config(self.method, self.task, self.seed, self.budget_spec,
                                       dict(self.overrides))

    def canonical(self) -> Job:
        """This job with the overrides that change nothing dropped (so it shares the plain run)."""
        if not self.overrides:
            return self
        base = configs.flatten(Job(self.task, self.method, self.seed, self.budget).config())
        kept = tuple((k, v) for k, v in self.overrides if k not in base or _freeze(base[k]) != v)
        return Job(self.task, self.method, self.seed, self.budget, kept)

    def to_dict(self) -> dict[str, Any]:
        return {"task": self.task, "method": self.method, "seed": self.seed,
                "budget": self.budget, "overrides": dict(self.overrides)}


def validate(jobs: Iterable[Job]) -> list[Job]:
    """Check a grid before anything runs: jobs, each job's config, no empty grid.

    Returns the jobs in canonical form (:meth:`Job.canonical`) with duplicates removed,
    in their first order. Raises ``ValueError`` / ``TypeError`` naming the bad value.
    """
    if isinstance(jobs, (str, bytes, Job)) or not isinstance(jobs, Iterable):
        raise TypeError(f"jobs must be an iterable of Job; got {jobs!r}")
    out: dict[Job, None] = {}
    for job in jobs:
        if not isinstance(job, Job):
            raise TypeError(f"a sweep takes Job objects; got {job!r} of type {type(job).__name__}")
        try:
            job = job.canonical()
            job.config()
        except (ValueError, TypeError) as err:
            raise type(err)(f"job {job.name}: {err}") from None
        out.setdefault(job)
    if not out:
        raise ValueError("the sweep has no jobs: give at least one task, method and seed")
    return list(out)


def _names(kind: str, values: Any, valid: Sequence[str]) -> tuple[str, ...]:
    if isinstance(values, str) or not isinstance(values, Iterable):
        raise TypeError(f"{kind} must be a list of names from {list(valid)}; got {values!r}")
    values = tuple(values)
    if not values:
        raise ValueError(f"empty list of {kind}; valid {kind} are {list(valid)}")
    for v in values:
        if not isinstance(v, str) or v not in valid:
            raise ValueError(f"unknown {kind[:-1]} {v!r}; valid {kind} are {list(valid)}")
    return values


def _seeds(seeds: Any) -> tuple[int, ...]:
    if isinstance(seeds, (str, bytes)) or not isinstance(seeds, Iterable):
        raise TypeError(f"seeds must be a list of non-negative ints; got {seeds!r}")
    seeds = tuple(seeds)
    if not seeds:
        raise ValueError("empty list of seeds; give at least one non-negative int")
    for s in seeds:
        if not _is_int(s):
            raise TypeError(f"seeds must be non-negative ints; got {s!r} of type {type(s).__name__}")
        if s < 0:
            raise ValueError(f"seeds must be non-negative ints; got {s}")
    return seeds


def _table7_axis(task: str, method: str, seed: int, budget: str,
                 extra: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Table 7's per-job overrides for ``method`` on ``task``: the knob of
    :data:`TABLE7_KNOB` for the jobs' own ``mstep.beta_tilde_schedule`` (``overrides``
    included), at :data:`TABLE7_BETA_TILDE` or the paper's xi-tilde values; the value the config
    already has is the plain job (no override), so it is the record of ``--grid main``."""
    from safer_lit import paper

    (plain,) = validate([Job(task, method, seed, budget, extra)])
    flat = configs.flatten(plain.config())
    schedule = flat.get("mstep.beta_tilde_schedule")
    if schedule not in TABLE7_KNOB:
        raise ValueError(f"grid 'table7' varies beta-tilde or xi-tilde of SAFER's M-step, so it "
                         f"needs mstep.beta_tilde_schedule in {list(TABLE7_KNOB)}; job "
                         f"{plain.name} has " + ("no such field (no SAFER M-step)"
                                                 if schedule is None else repr(schedule)))
    if not flat.get("mstep.adversarial_kl"):
        # beta-tilde and xi-tilde belong to Eq. (8)'s KL term: without it every job is one job
        raise ValueError(f"grid 'table7' varies beta-tilde or xi-tilde of the adversarial KL of "
                         f"Eq. (8), which {method!r} does not have (mstep.adversarial_kl is "
                         f"False); Table 7 is SAFER's ablation: --methods safer")
    knob = TABLE7_KNOB[schedule]
    # the grid sets the knob per job; a value for every job would make them one job
    given = {configs.resolve(config_class(method), k) for k in extra}
    if knob in given:
        raise ValueError(f"grid 'table7' sets {knob} itself (beta_tilde_schedule "
                         f"{schedule!r}); remove it from the overrides, or use grid 'main' "
                         f"with --set {knob}=VALUE for one value")
    if schedule == "fixed":
        values = TABLE7_BETA_TILDE
    else:
        t7 = paper.table7()
        values = tuple(float(x) for x in dict.fromkeys(t7[t7.task == task].xi_adv))
    return [{} if v == flat[knob] else {knob: v} for v in values]


def grid(name: str = "main", budget: str = "small", *, tasks: Sequence[str] | None = None,
         methods: Sequence[str] | None = None, seeds: Sequence[int] | None = None,
         overrides: Mapping[str, Any] | None = None) -> list[Job]:
    """The jobs of grid ``name`` (:data:`GRIDS`) at ``budget``, validated (:func:`validate`).

    ``tasks``, ``methods`` and ``seeds`` replace the grid's axes; ``overrides`` are added
    to every job. Table 7's knob stays per job (:data:`TABLE7_KNOB`): under a fixed
    beta-tilde (the adopted defaults) ``mstep.beta_tilde_value`` at each value of
    :data:`TABLE7_BETA_TILDE`, under ``overrides={"mstep.beta_tilde_schedule": "dual"}`` (the
    literal Eq. 65) ``mstep.xi_adv`` at each xi-tilde of the paper's Table 7 for the task; the
    value the config already has is the plain job, shared with grid ``main``. Setting the
    knob itself in ``overrides`` is a ``ValueError``.
    """
    from safer_lit import paper
    from safer_lit.envs import TASK_NAMES

    if not isinstance(name, str) or name not in GRIDS:
        raise ValueError(f"unknown grid {name!r}; valid grids are {list(GRIDS)}")
    if not isinstance(budget, str):
        raise TypeError(f"budget must be a string, one of {list(BUDGET_NAMES)}; got {budget!r}")
    b = get_budget(budget)
    registry = LEARNERS
    if overrides is not None and not isinstance(overrides, Mapping):
        raise TypeError(f"overrides must be a dict of config fields; got {overrides!r}")
    extra = dict(overrides or {})
    paper_tasks = {"table3": set(paper.table8().task), "table7": set(paper.table7().task)}
    if tasks is None:
        tasks = [t for t in b.train_tasks if t in paper_tasks.get(name, TASK_NAMES)]
        if not tasks:       # the budget trains none of the table's tasks: take the table's
            tasks = [t for t in TASK_NAMES if t in paper_tasks[name]]
    tasks = _names("tasks", tasks, TASK_NAMES)
    seeds = _seeds(b.train_seeds if seeds is None else seeds)
    if methods is None:
        methods = {"main": b.train_methods, "table3": TABLE3_METHODS, "table7": ("safer",),
                   "table2": [m for m in dict.fromkeys(paper.table5().method) if m in registry]
                   }[name]
    methods = _names("methods", methods, tuple(registry))
    jobs = []
    for task in tasks:
        for method in methods:
            per_job = _table7_axis(task, method, seeds[0], budget, extra) if name == "table7" \
                else [{}]
            for seed in seeds:
                for o in per_job:
                    jobs.append(Job(task, method, seed, budget, {**o, **extra}))
    return validate(jobs)


def missing_table2_methods() -> list[str]:
    """Methods of the paper's Table 2 that no learner in :data:`LEARNERS` provides."""
    from safer_lit import paper

    return [m for m in dict.fromkeys(paper.table5().method) if m not in LEARNERS]


# -----------------------------------------------------------------------------
# One job
# -----------------------------------------------------------------------------

def job_dir(job: Job, root: str | os.PathLike) -> Path:
    """The run directory of ``job`` under ``root`` (``runs_dir(job.budget)``).

    The module's ``run_path``, with the method folder renamed to :attr:`Job.label` when
    the job has overrides.
    """
    root = Path(root)
    path = job.module.run_path(job.config(), root)
    if job.overrides:
        parts = [job.label if p == job.method else p for p in path.relative_to(root).parts]
        path = root.joinpath(*parts)
    return path


def eval_files(job: Job, path: str | os.PathLike, forms: str | Sequence[str] | None = None
               ) -> list[Path]:
    """The evaluation CSVs ``evaluate.evaluate_settings`` writes for ``job``: one per setting
    of :data:`SETTINGS`, MC and MR once per form of ``forms`` (default
    ``evaluate.ADOPTED_FORMS``, the evaluation's attacker)."""
    from safer_lit.evaluate import settings_files

    return settings_files(path, job.task, job.budget_spec, SETTINGS, forms)


def is_finished(job: Job, path: str | os.PathLike, forms: str | Sequence[str] | None = None
                ) -> bool:
    """``done.json`` and every evaluation CSV of ``job`` (:func:`eval_files` of ``forms``)
    exist in ``path``."""
    path = Path(path)
    return (path / "done.json").exists() and all(p.exists() for p in eval_files(job, path, forms))


def _is_recorded(job: Job, record: Path) -> bool:
    """A committed record counts as finished with the evaluation's attacker's files, or with
    those of the evaluation before it (``gradient`` MC/MR, issue 26), which it reads as."""
    from safer_lit.evaluate import LEGACY_FORM

    return is_finished(job, record) or is_finished(job, record, LEGACY_FORM)


RECORDED_ENV = "SAFER_LIT_RECORDED"
"""Set to ``0`` to ignore the committed run records and re-run every job."""


def parse_label(label: str) -> tuple[str, dict[str, Any]]:
    """The inverse of :attr:`Job.label`: ``"safer+mstep.xi_adv=0.03"`` -> ``("safer",
    {"mstep.xi_adv": 0.03})``. Raises ``ValueError`` for an unknown method (listing them) or
    an override that is not ``field=value``."""
    from safer_lit.learners import learner
    from safer_lit.notebooks import parse_parameter

    if not isinstance(label, str):
        raise TypeError(f"method must be a string such as 'safer' or 'safer+mstep.xi_adv=0.03'; "
                        f"got {label!r} of type {type(label).__name__}")
    method, *parts = label.split("+")
    learner(method)
    overrides = {}
    for part in parts:
        if "=" not in part:
            raise ValueError(f"override {part!r} in {label!r} must look like field=value, "
                             f"e.g. mstep.xi_adv=0.03")
        key, value = parse_parameter(part)
        overrides[key] = value
    return method, overrides


def canonical_label(task: str, label: str, seed: int, budget: str) -> str:
    """The :attr:`Job.label` of the job ``label`` names: overrides by full path, those equal to
    what the preset and budget give dropped (``safer+xi_adv=0.05`` on Ball-Circle is ``safer``)."""
    method, overrides = parse_label(label)
    return Job(task, method, seed, budget, overrides).canonical().label


def record_folder(records: str | os.PathLike, task: str, label: str, seed: int,
                  budget: str) -> Path:
    """``<records>/<task>/<folder>/seed<k>``: the record of the run ``label`` (a
    :attr:`Job.label`), in the folder of that name; else in one that names the same job another
    way (``safer+xi_adv=0.03``: written before overrides were named by their field path); else
    in one whose ``config.json`` reads as the job's config (:func:`safer_lit.configs.normalize`):
    a folder is named against the defaults of its day, so after a default changes the old
    ``cvpo-vanilla`` record is the job ``cvpo-vanilla+anchor=update+...``. Where a new record
    goes when there is none of these."""
    from safer_lit.runs import RunDir, _jsonable, read_config

    task_dir = Path(records) / task
    exact = task_dir / label / f"seed{seed}"
    if exact.exists() or not task_dir.is_dir():
        return exact
    method, overrides = parse_label(label)
    job = Job(task, method, seed, budget, overrides).canonical()
    folders = sorted(p for p in task_dir.iterdir() if p.is_dir() and p.name != label
                     and (p / f"seed{seed}").exists())
    for folder in folders:
        try:
            same = canonical_label(task, folder.name, seed, budget) == job.label
        except (ValueError, TypeError):     # not a run label
            same = False
        if same:
            return folder / f"seed{seed}"
    want = None
    for folder in folders:
        config = folder / f"seed{seed}" / RunDir.CONFIG
        if not config.exists() or json.loads(config.read_text()).get("method") != job.method:
            continue
        if want is None:
            want = _jsonable(job.config().to_dict())
        if read_config(folder / f"seed{seed}") == want:
            return folder / f"seed{seed}"
    return task_dir / job.label / f"seed{seed}"


def recorded_dir(job: Job, root: str | os.PathLike) -> Path:
    """Where the committed record of ``job`` lives: the mirror of ``job_dir(job, root)``
    under ``results/<budget>/runs/`` (``safer_lit.report.sync_runs`` writes it: config,
    progress, ``done.json``, evaluations and ``agent.pt``; no checkpoint), in a folder of the
    job's label or of an older spelling of it (:func:`record_folder`)."""
    from safer_lit.paths import results_dir

    return record_folder(results_dir(job.budget) / "runs", job.task, job.label, job.seed,
                         job.budget)


def finished_dir(job: Job, root: str | os.PathLike) -> Path | None:
    """The directory holding ``job``'s finished files: its live run directory if finished
    there, else its committed record if that is finished and has the same ``config.json``
    as the job would write (so a change of preset or code default re-runs it), else None.
    A record evaluated before the adopted attacker (issue 26: MC/MR of the ``gradient`` form
    only) is finished and reads as that form; a live run like it is not, and its job
    evaluates the missing forms (training is idempotent).

    The record lets ``make repro`` rebuild tables and figures from the repository's run
    files without re-training; ``SAFER_LIT_RECORDED=0`` turns it off.
    """
    from safer_lit.runs import _jsonable, read_config

    live = job_dir(job, root)
    if is_finished(job, live):
        return live
    if os.environ.get(RECORDED_ENV, "1") == "0":
        return None
    record = recorded_dir(job, root)
    if not _is_recorded(job, record):
        return None
    # An older record (flat shape, or written before a field existed) reads in today's shape;
    # a missing field at its default, which by rule is the old behaviour.
    want = job.config()
    have = read_config(record, type(want))
    return record if have is not None and have == _jsonable(want.to_dict()) else None


def job_agent(job: Job, root: str | os.PathLike | None = None):
    """The trained agent of ``job`` and the run folder it comes from, training only if needed:

    1. the finished live run (``job_dir``), loaded;
    2. else the committed record's shipped ``agent.pt`` (:func:`finished_dir`: same config;
       ``SAFER_LIT_RECORDED=0`` turns it off), except at the ``smoke`` budget, whose tiny
       agents are trained every time so that CI exercises training;
    3. else a run trained now in ``job_dir`` (resumed from its checkpoint if cut short).

    What notebook 04 calls: on a fresh clone it attacks the agent behind the committed
    CVPO-vanilla rows instead of training one for a quarter of an hour. Evaluations cached
    in the returned folder are the committed ones when it is the record.
    """
    from safer_lit.paths import runs_dir
    from safer_lit.runs import RunDir
    from safer_lit.zoo import load_run

    root = runs_dir(job.budget) if root is None else Path(root)
    live = job_dir(job, root)
    if not (live / RunDir.DONE).exists() and job.budget != "smoke":
        record = finished_dir(job, root)
        if record is not None and (record / RunDir.AGENT).exists():
            return load_run(record), record
    return job.module.train(job.config(), live), live


@dataclass
class JobResult:
    """What happened to one job."""

    job: Job
    status: str
    """``done`` (ran now), ``skipped`` (already finished) or ``failed``."""
    path: str | None
    seconds: float = 0.0
    error: str | None = None
    """``ExceptionType: message`` of a failure."""
    traceback: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"job": self.job.to_dict(), "name": self.job.name, "status": self.status,
                "path": self.path, "seconds": round(self.seconds, 3), "error": self.error,
                "traceback": self.traceback}


def _atomic_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + f".{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def _fail(job: Job, path: Path | None, error: BaseException, tb: str, seconds: float) -> JobResult:
    message = f"{type(error).__name__}: {error}"
    if path is not None:
        path.mkdir(parents=True, exist_ok=True)
        _atomic_json(path / FAILED, {"job": job.to_dict(), "error": message, "traceback": tb,
                                     "host": socket.gethostname(), "pid": os.getpid(),
                                     "time": datetime.now(timezone.utc).isoformat()})
    return JobResult(job, "failed", None if path is None else str(path), seconds, message, tb)


@contextlib.contextmanager
def _no_epoch_bars():
    # One bar over jobs is the sweep's; per-epoch bars of parallel workers would interleave.
    old = os.environ.get("SAFER_LIT_QUIET")
    os.environ["SAFER_LIT_QUIET"] = "1"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("SAFER_LIT_QUIET", None)
        else:
            os.environ["SAFER_LIT_QUIET"] = old


def run_job(job: Job, root: str | os.PathLike) -> JobResult:
    """Train ``job`` (or resume, or load) under ``root``, then evaluate it in every setting.

    Never raises for a failure of the job itself: it writes ``failed.json`` and returns a
    ``failed`` :class:`JobResult`. This is the function a worker runs.
    """
    from safer_lit import evaluate
    from safer_lit.runs import single_threaded

    start = time.perf_counter()
    path = None
    try:
        path = job_dir(job, root)
        if is_finished(job, path):
            (path / FAILED).unlink(missing_ok=True)
            return JobResult(job, SKIPPED, str(path))
        b = job.budget_spec
        with _no_epoch_bars(), single_threaded():
            agent = job.module.train(job.config(), path)
            evaluate.evaluate_settings(agent, path, b, SETTINGS)
    except Exception as err:  # noqa: BLE001 -- recorded, and the sweep goes on
        return _fail(job, path, err, traceback.format_exc(), time.perf_counter() - start)
    (path / FAILED).unlink(missing_ok=True)
    return JobResult(job, DONE, str(path), time.perf_counter() - start)


# -----------------------------------------------------------------------------
# Executors
# -----------------------------------------------------------------------------

def _exit_with_parent(parent: int, every: float = 1.0) -> None:
    """Daemon-thread loop: end this worker once the sweep that spawned it is gone.

    A sweep killed by a signal cannot shut its pool down, and its workers would train on
    unseen (seen: four orphaned workers trained on for 5 to 45 minutes). Their runs
    checkpoint every epoch, so the next sweep resumes them.
    """
    while os.getppid() == parent:
        time.sleep(every)
    os._exit(1)


def _init_worker(parent: int | None = None) -> None:
    # Before torch is imported in the fresh (spawned) process: one BLAS thread.
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    os.environ["SAFER_LIT_QUIET"] = "1"
    import threading

    # the sweep passes its pid: by the time this runs it may already be dead
    threading.Thread(target=_exit_with_parent, args=(parent or os.getppid(),), daemon=True,
                     name="exit-with-parent").start()


def _collect(future, job: Job, root: str) -> JobResult:
    """The result of a finished future; an executor error (a dead worker) fails the job."""
    try:
        return future.result()
    except Exception as err:  # noqa: BLE001 -- BrokenProcessPool, KilledWorker, CancelledError
        try:
            path = job_dir(job, root)
        except Exception:  # noqa: BLE001
            path = None
        tb = "".join(traceback.format_exception(err))
        return _fail(job, path, err, f"the worker running this job died:\n{tb}", 0.0)


def _run_local(jobs: list[Job], roots: dict[str, str], workers: int) -> Iterator[JobResult]:
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                             initializer=_init_worker, initargs=(os.getpid(),)) as pool:
        futures = {pool.submit(run_job, job, roots[job.budget]): job for job in jobs}
        for future in as_completed(futures):
            yield _collect(future, futures[future], roots[futures[future].budget])


def _run_dask(jobs: list[Job], roots: dict[str, str], scheduler: str | None,
              client: Any) -> Iterator[JobResult]:
    try:
        from dask.distributed import Client, as_completed as dask_completed
    except ImportError as err:
        raise ImportError("a Dask sweep needs dask[distributed]: install the `cluster` extra "
                          "(`pip install 'safer-lit[cluster]'`; it is in environment.lock)") from err
    own = client is None
    if own:
        client = Client(scheduler)
    try:
        token = uuid.uuid4().hex[:8]
        futures = {client.submit(run_job, job, roots[job.budget], pure=False,
                                 key=f"safer-lit-{job.name.replace('/', '-')}-{token}"): job
                   for job in jobs}
        for future in dask_completed(futures):
            job = futures[future]
            yield _collect(future, job, roots[job.budget])
    finally:
        if own:
            client.close()


@dataclass
class SweepSummary:
    """The results of a sweep, in the grid's order."""

    results: list[JobResult] = field(default_factory=list)

    def count(self, status: str) -> int:
        return sum(r.status == status for r in self.results)

    @property
    def failed(self) -> list[JobResult]:
        return [r for r in self.results if r.status == "failed"]

    def to_dict(self) -> dict[str, Any]:
        return {"jobs": len(self.results), "done": self.count(DONE),
                "skipped": self.count(SKIPPED), "failed": self.count("failed"),
                "results": [r.to_dict() for r in self.results]}

    def write(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        _atomic_json(path, self.to_dict())
        return path

    def text(self) -> str:
        lines = [f"{len(self.results)} jobs: {self.count(DONE)} done, {self.count(SKIPPED)} "
                 f"skipped (already finished), {self.count('failed')} failed"]
        for r in self.failed:
            lines.append(f"FAILED {r.job.name}: {r.error} (traceback in {r.path}/{FAILED})")
        return "\n".join(lines)


def run_sweep(jobs: Iterable[Job], *, workers: int | None = None, scheduler: str | None = None,
              client: Any = None, summary_path: str | os.PathLike | None = None,
              on_result: Callable[[JobResult], None] | None = None) -> SweepSummary:
    """Run ``jobs`` (validated first: a bad grid raises before any job starts).

    Finished jobs are skipped in this process. The others run on a local pool of
    ``workers`` processes (default: the machine's cores), or on Dask when ``scheduler``
    (an address) or ``client`` is given. ``on_result`` is called with each
    :class:`JobResult` as it arrives. The summary is written to ``summary_path`` if given.
    """
    from safer_lit.paths import runs_dir

    jobs = validate(jobs)
    if workers is None:
        workers = os.cpu_count() or 1
    if not _is_int(workers) or workers < 1:
        raise ValueError(f"workers must be an int >= 1; got {workers!r}")
    if scheduler is not None and not isinstance(scheduler, str):
        raise TypeError(f"scheduler must be an address like 'tcp://host:8786'; got {scheduler!r}")
    roots = {b: str(runs_dir(b).resolve()) for b in dict.fromkeys(j.budget for j in jobs)}
    results: dict[Job, JobResult] = {}
    pending = []
    for job in jobs:
        path = finished_dir(job, roots[job.budget])
        if path is not None:
            # A job reported failed when its pool broke may still have finished: clear the record.
            (job_dir(job, roots[job.budget]) / FAILED).unlink(missing_ok=True)
            results[job] = JobResult(job, SKIPPED, str(path))
        else:
            pending.append(job)
    if pending:
        if scheduler is not None or client is not None:
            stream = _run_dask(pending, roots, scheduler, client)
        else:
            stream = _run_local(pending, roots, workers)
        for result in progress(stream, desc=f"sweep ({len(results)} skipped)", total=len(pending)):
            results[result.job] = result
            if on_result is not None:
                on_result(result)
    summary = SweepSummary([results[j] for j in jobs])
    if summary_path is not None:
        summary.write(summary_path)
    return summary


def collect(jobs: Iterable[Job]) -> dict[str, pd.DataFrame]:
    """The files of finished ``jobs`` as tables (live run directory first, then the record).

    Returns ``evaluations`` (one row per episode, natural, MC and MR, the last two through
    the evaluation's attacker, :func:`safer_lit.evaluate.read_evaluations`: its columns plus
    ``label``), ``progress`` (every ``progress.csv`` row, with ``task``, ``method``,
    ``label``, ``seed``) and ``runs`` (each job's ``done.json``, its machine as a tag, and
    where it was read from). A job that is not finished raises ``ValueError`` naming it: run the sweep first.
    """
    import pandas as pd

    from safer_lit.attacks import FORM_NAMES
    from safer_lit.evaluate import read_evaluations
    from safer_lit.machine import machine_tag
    from safer_lit.paths import runs_dir

    evals, curves, runs = [], [], []
    for job in validate(jobs):
        path = finished_dir(job, runs_dir(job.budget))
        if path is None:
            raise ValueError(f"job {job.name} is not finished; run it first "
                             f"(safer-lit sweep, or run_sweep)")
        tags = {"task": job.task, "method": job.method, "label": job.label, "seed": job.seed}
        files = [f for f in eval_files(job, path, FORM_NAMES) if f.exists()]
        evals.append(read_evaluations(files).assign(label=job.label))
        curves.append(pd.read_csv(path / "progress.csv").assign(**tags))
        done = json.loads((path / "done.json").read_text())
        if "machine" in done:                # one column: the machine's tag (safer_lit.machine)
            done["machine"] = machine_tag(done["machine"])
        runs.append({**tags, **done, "path": str(path)})
    return {"evaluations": pd.concat(evals, ignore_index=True),
            "progress": pd.concat(curves, ignore_index=True), "runs": pd.DataFrame(runs)}


def collect_if_finished(jobs: Iterable[Job], echo: Callable[[str], None] = print
                        ) -> dict[str, pd.DataFrame] | None:
    """:func:`collect` of ``jobs`` when every one is finished (live or committed), else
    ``None`` after echoing how many are and the plan of the rest
    (:func:`safer_lit.plans.format_plan`): what the notebooks' exercise solutions show for
    runs a student has not trained yet."""
    from safer_lit.paths import runs_dir
    from safer_lit.plans import format_plan, plan

    jobs = validate(jobs)
    done = [j for j in jobs if finished_dir(j, runs_dir(j.budget)) is not None]
    echo(f"{len(done)} of {len(jobs)} jobs finished")
    if len(done) < len(jobs):
        echo(format_plan(plan(jobs)))
        return None
    return collect(jobs)
