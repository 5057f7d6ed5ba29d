r"""Plans of sweeps: how many jobs a grid has, how many are finished, and their CPU-hours.

:func:`plan` counts the jobs and estimates CPU-hours without running anything:
training env steps over a steps-per-second rate, plus evaluation. The rate is
measured where possible, from the ``done.json`` (``steps_per_s``) of finished runs in
``runs/`` and ``results/*/runs/``: first a run of the same method, task and
speed-relevant fields (:data:`SPEED_FIELDS`), then the same method and fields on
another task, plus the seconds per step that this task's simulator costs beyond the other's,
where another method of the same learner was run on both (the difference of its median seconds
per step), then any run of the method with its seconds per step scaled by the ratio
of ``updates_per_step`` (the module docstring of ``safer_lit.offpolicy``: that ratio
sets the wall time), then any run of the method as it is (on-policy methods have no
``updates_per_step``). Without any run of the method, :data:`DEFAULT_STEPS_PER_S` is
used (scaled the same way). Network size and the training-attack steps are not modelled, so for the
``paper`` budget (256x256 networks, 200-step training attacks) the estimate is a
lower bound. Evaluation uses :data:`EVAL_STEPS_PER_S`.

``safer-lit sweep --plan`` prints :func:`format_plan` of :func:`plan`; nothing is run.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from statistics import median
from typing import Any

from safer_lit import configs
from safer_lit.learners import config_class
from safer_lit.sweep import _freeze, eval_files, finished_dir, validate

__all__ = ["SPEED_FIELDS", "DEFAULT_STEPS_PER_S", "EVAL_STEPS_PER_S", "measured_speeds", "plan",
           "format_plan"]

SPEED_FIELDS: tuple[str, ...] = ("updates_per_step", "hidden_sizes", "batch_size", "particles",
                                 "attack.steps", "mstep.iterations")
"""Config field paths that set the training speed; a measured rate is reused as is only when
they match."""
DEFAULT_STEPS_PER_S: tuple[float, float] = (130.0, 0.1)
"""``(steps_per_s, updates_per_step)``: the training rate (one core) assumed for a method never
run here, scaled by ``updates_per_step`` like a measured one. From the first ``small``
Ball-Circle runs at ``updates_per_step=0.1``: CVPO-vanilla 165-176 steps/s, SAFER 122-140
(their ``done.json``); a guess for other methods, and the plan says so."""
EVAL_STEPS_PER_S: dict[str, float] = {"natural": 5000.0, "mc": 320.0, "mr": 320.0}
"""Evaluation env steps per second with 10 lockstep envs and a 200-step attack, measured on
a small-budget CVPO-vanilla Ball-Circle agent on the 2-core machine with the other core
busy (natural: 10 episodes in 0.9 s; MC: 10 episodes in 15.5 s). MC/MR scale with the steps,
whatever their form (a rough model: ``docs/attacks.md`` times the forms per episode)."""



def _speed_key(config: Mapping[str, Any]) -> tuple:
    """The :data:`SPEED_FIELDS` of a nested ``config.json`` dict."""
    return tuple(_freeze(configs.get(config, f)) for f in SPEED_FIELDS)


def measured_speeds(roots: Iterable[str | os.PathLike] | None = None) -> list[dict[str, Any]]:
    """``steps_per_s`` of every finished run under ``roots`` (default: ``runs/``,
    ``results/*/runs/`` and ``$SAFER_LIT_RUNS``), with its method, task and config."""
    from safer_lit.paths import repo_root

    if roots is None:
        base = repo_root()
        roots = [base / "runs", *sorted((base / "results").glob("*/runs"))]
        if os.environ.get("SAFER_LIT_RUNS"):
            roots.append(Path(os.environ["SAFER_LIT_RUNS"]))
    rows, seen = [], set()
    for root in roots:
        for done in sorted(Path(root).glob("*/*/*/seed*/done.json")) + \
                sorted(Path(root).glob("*/*/seed*/done.json")):
            try:
                summary = json.loads(done.read_text())
                config = json.loads((done.parent / "config.json").read_text())
                config = configs.normalize(config_class(config["method"]), config)
                rate = float(summary["steps_per_s"])
            except (OSError, ValueError, KeyError, TypeError):
                continue
            key = (config.get("method"), config.get("task"), config.get("seed"),
                   _speed_key(config), round(rate, 6))
            if math.isfinite(rate) and rate > 0 and key not in seen:   # results/ mirrors runs/
                seen.add(key)
                rows.append({"method": config.get("method"), "task": config.get("task"),
                             "config": config, "steps_per_s": rate})
    return rows


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _task_extra(config: dict[str, Any], task: str, src: str,
                speeds: list[dict[str, Any]]) -> tuple[float, str] | None:
    """The seconds per env step that ``task``'s simulator costs beyond ``src``'s, measured on
    another method of the same config class and speed fields run on both (the first such
    method by name): its median seconds per step on ``task`` minus on ``src``; None if there
    is none. The env's cost adds to every learner's update cost, so it is added, not scaled.
    Medians, because a run trained beside a busy core logs a rate several times lower."""
    cls, key = config_class(config["method"]), _speed_key(config)
    for ref in sorted({s["method"] for s in speeds if s["method"] != config["method"]}):
        if config_class(ref) is not cls:
            continue
        rates = {t: [s["steps_per_s"] for s in speeds if s["method"] == ref and s["task"] == t
                     and _speed_key(s["config"]) == key] for t in (task, src)}
        if rates[task] and rates[src]:
            return 1.0 / median(rates[task]) - 1.0 / median(rates[src]), ref
    return None


def _rate(config: dict[str, Any], speeds: list[dict[str, Any]]) -> tuple[float, str]:
    """Training env steps per second for ``config`` and where the number comes from."""
    method, task, key = config.get("method"), config.get("task"), _speed_key(config)
    same = [s for s in speeds if s["method"] == method]
    exact = [s["steps_per_s"] for s in same if s["task"] == task and _speed_key(s["config"]) == key]
    if exact:
        return _mean(exact), f"measured ({len(exact)} runs)"
    other = [s for s in same if _speed_key(s["config"]) == key]
    if other:
        src = other[0]["task"]
        base = [s["steps_per_s"] for s in other if s["task"] == src]
        extra = _task_extra(config, task, src, speeds)
        if extra is not None:
            seconds, ref = extra
            return 1.0 / (1.0 / median(base) + seconds), (
                f"measured on {src}, {seconds * 1e3:+.2f} ms/step ({ref} on {task} - on {src})")
        return _mean([s["steps_per_s"] for s in other]), f"measured on {src}"
    u = config.get("updates_per_step")
    scalable = [s for s in same if s["config"].get("updates_per_step") and u]
    if scalable:
        near = [s for s in scalable if s["task"] == task] or scalable
        rates = [s["steps_per_s"] * s["config"]["updates_per_step"] / u for s in near]
        return _mean(rates), f"scaled from {near[0]['task']} (updates_per_step)"
    if same:   # e.g. an on-policy method (no updates_per_step) at other attack steps
        near = [s for s in same if s["task"] == task] or same
        return _mean([s["steps_per_s"] for s in near]), \
            f"measured at other settings ({len(near)} runs, {near[0]['task']})"
    rate, at = DEFAULT_STEPS_PER_S
    return (rate * at / u if u else rate), "default (never run here)"


def _env_steps(config: Any) -> int | None:
    """Training env steps of a run: epochs x steps per epoch (on-policy) or x episodes per
    epoch x horizon (off-policy); ``None`` if the config says neither."""
    try:
        if hasattr(config, "steps_per_epoch"):
            return int(config.epochs * config.steps_per_epoch)
        return int(config.epochs * config.episodes_per_epoch * config.horizon_)
    except (AttributeError, TypeError):
        return None


def plan(jobs: Iterable[Job], speeds: list[dict[str, Any]] | None = None) -> list[dict[str, Any]]:
    """One row per (task, method label): jobs, jobs still to run, env steps per job, the
    training rate and its basis, and the estimated CPU-hours of the jobs still to run."""
    from safer_lit.envs import get_task
    from safer_lit.evaluate import parse_eval_file_name
    from safer_lit.paths import runs_dir

    jobs = validate(jobs)
    speeds = measured_speeds() if speeds is None else speeds
    groups: dict[tuple[str, str, str], dict[str, Any]] = {}
    for job in jobs:
        cfg = job.config()
        b = job.budget_spec
        row = groups.get((job.budget, job.task, job.label))
        if row is None:
            steps = _env_steps(cfg)
            rate, basis = _rate(cfg.to_dict(), speeds)
            horizon = get_task(job.task).horizon
            # one evaluation per file of the job (MC/MR once per adopted form), at its steps
            eval_s = sum(b.eval_episodes * horizon / EVAL_STEPS_PER_S[f["attack"]]
                         * (f["attack_steps"] / 200 if f["attack"] != "natural" else 1.0)
                         for f in map(parse_eval_file_name,
                                      (p.name for p in eval_files(job, runs_dir(job.budget)))))
            row = groups[job.budget, job.task, job.label] = {
                "budget": job.budget, "task": job.task, "method": job.label, "jobs": 0, "to_run": 0,
                "env_steps": steps, "steps_per_s": rate, "basis": basis,
                "train_h_per_job": (steps or 0) / rate / 3600, "eval_h_per_job": eval_s / 3600}
        row["jobs"] += 1
        if finished_dir(job, runs_dir(job.budget)) is None:     # a committed record counts
            row["to_run"] += 1
    rows = list(groups.values())
    for row in rows:
        row["cpu_hours"] = row["to_run"] * (row["train_h_per_job"] + row["eval_h_per_job"])
    return rows


def format_plan(rows: list[dict[str, Any]], workers: int = 1) -> str:
    """The plan as a text table with totals, and the wall time on ``workers`` cores."""
    # as wide as the longest label (safer+mstep.beta_tilde_value=0.16), so columns line up
    width = max([28, *(len(r["method"]) for r in rows)])
    head = (f"{'task':12s} {'method':{width}s} {'jobs':>4s} {'to run':>6s} {'env steps':>10s} "
            f"{'steps/s':>8s} {'CPU-h':>8s}  basis")
    lines = [head, "-" * len(head)]
    for r in rows:
        steps = "?" if r["env_steps"] is None else f"{r['env_steps']:,}"
        lines.append(f"{r['task']:12s} {r['method']:{width}s} {r['jobs']:4d} {r['to_run']:6d} "
                     f"{steps:>10s} {r['steps_per_s']:8.1f} {r['cpu_hours']:8.2f}  {r['basis']}")
    jobs, to_run = sum(r["jobs"] for r in rows), sum(r["to_run"] for r in rows)
    hours = sum(r["cpu_hours"] for r in rows)
    train = sum(r["to_run"] * r["train_h_per_job"] for r in rows)
    budgets = ", ".join(dict.fromkeys(r["budget"] for r in rows))
    lines.append(f"{jobs} jobs at budget {budgets}: {jobs - to_run} finished, {to_run} to run; "
                 f"estimated {hours:.1f} CPU-hours ({train:.1f} training, {hours - train:.2f} "
                 f"evaluation), ~{hours / max(1, workers):.1f} h wall on {workers} worker(s)")
    if any(not r["basis"].startswith("measured") for r in rows):
        lines.append("rates not measured at this config are scaled or default guesses that ignore "
                     "network size and training-attack steps (see safer_lit.plans)")
    return "\n".join(lines)
