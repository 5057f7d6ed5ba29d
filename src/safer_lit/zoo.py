"""Shipped agents: the trained policy behind each committed record, loaded by name.

Every finished run writes ``agent.pt`` beside its ``done.json`` (:mod:`safer_lit.training`:
the actor, Q_r and Q_c in float32, sizes, task, method, seed, config and machine), and
``safer-lit report`` mirrors it with the run's CSV/JSON files into git::

    results/<budget>/runs/<task>/<label>/seed<k>/agent.pt

so a reader who doubts a number of Table 2 can load the agent behind it and attack it
again (``safer-lit evaluate``), as agent zoos (rl-baselines3-zoo, the Hugging Face hub's
SB3 agents) do. ``<label>`` is the method, followed by ``+path=value`` for each config
override of the run (``safer+mstep.xi_adv=0.03``, :attr:`safer_lit.sweep.Job.label`).

* :func:`load` ``(task, method, seed, budget)``: a shipped agent, by name; ``method`` may be
  a label with overrides. Records whose folder spells an override by its bare name
  (``safer+xi_adv=0.03``, written before field paths) are found under either spelling
  (:func:`safer_lit.sweep.record_folder`); :func:`record` is the folder.
* :func:`list`: a table of the committed records and which of them ship an agent.
* :func:`load_run`: the agent of any run directory, live (``runs/``) or committed.
* :func:`check`: re-evaluates a record's shipped agent under the settings of each of its
  evaluation files and says whether each file is reproduced byte for byte.
* :func:`export`: writes ``agent.pt`` for a finished run that has a checkpoint but no agent
  file (a run trained before runs shipped their agents).

Every load checks ``agent.pt`` against the sha256 in ``done.json``
(:func:`safer_lit.training.read_agent`) and uses ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import builtins
import io
import json
import os
from pathlib import Path
from typing import Any

import pandas as pd

from safer_lit.budgets import BUDGET_NAMES, get_budget
from safer_lit.learners import learner
from safer_lit.machine import machine_tag
from safer_lit.runs import RunDir
from safer_lit.training import AGENT, Agent, read_agent, save_agent

__all__ = ["load", "find", "record", "list", "load_run", "export", "check", "records_dir",
           "NoAgent", "NotRecorded"]

LISTED_BUDGETS: tuple[str, ...] = ("small", "paper")
"""Budgets whose records are committed (``smoke`` writes under ``build/``)."""


class NoAgent(FileNotFoundError):
    """A record exists but ships no ``agent.pt``."""


class NotRecorded(ValueError):
    """No committed record has these names; the message lists what is recorded."""


def records_dir(budget: str) -> Path:
    """``results/<budget>/runs/``, where the committed records of ``budget`` live."""
    from safer_lit.paths import results_dir

    get_budget(budget)
    return results_dir(budget) / "runs"


def _check(task: str, seed: int, budget: str) -> None:
    from safer_lit.envs import TASK_NAMES

    get_budget(budget)
    if not isinstance(task, str) or task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; valid tasks are {builtins.list(TASK_NAMES)}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise TypeError(f"seed must be an int; got {seed!r} of type {type(seed).__name__}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0; got {seed}")


def record(task: str, method: str, seed: int = 0, budget: str = "small") -> Path:
    """The record folder of ``(task, method, seed)`` at ``budget``
    (:func:`safer_lit.sweep.record_folder`); :class:`NotRecorded`, naming what is recorded,
    when there is none."""
    from safer_lit.sweep import canonical_label, record_folder

    _check(task, seed, budget)
    canonical_label(task, method, seed, budget)       # unknown methods and fields raise here
    task_dir = records_dir(budget) / task
    path = record_folder(records_dir(budget), task, method, seed, budget)
    if (path / RunDir.DONE).exists():
        return path
    if path.parent.is_dir():
        seeds = sorted(int(p.name[4:]) for p in path.parent.glob("seed*")
                       if p.name[4:].isdigit() and (p / RunDir.DONE).exists())
        raise NotRecorded(f"no {budget!r} record of {method} on {task} with seed {seed}; "
                          f"recorded seeds are {seeds} ({path.parent})")
    labels = sorted(p.name for p in task_dir.iterdir() if p.is_dir()) if task_dir.is_dir() else []
    raise NotRecorded(f"no {budget!r} record of {method!r} on {task!r}; recorded methods "
                      f"(labels) are {labels or 'none'} in {task_dir}")


def find(task: str, method: str, seed: int = 0, budget: str = "small") -> Path | None:
    """The record folder that ships the agent of ``(task, method, seed)`` at ``budget``, or
    ``None`` when there is no such record or it has no ``agent.pt``. Unknown task, method or
    budget names raise ``ValueError`` listing the valid ones."""
    try:
        path = record(task, method, seed, budget)
    except NotRecorded:
        return None
    return path if (path / AGENT).exists() else None


def load(task: str, method: str, seed: int = 0, budget: str = "small") -> Agent:
    """The shipped agent of ``method`` (a label such as ``safer+mstep.xi_adv=0.03`` works) on
    ``task`` with training seed ``seed``, from ``results/<budget>/runs/``.

    Raises ``ValueError`` naming the valid choices for an unknown name and
    :class:`NotRecorded` (a ``ValueError``) listing what is recorded when nothing is, :class:`NoAgent` when the record ships no ``agent.pt`` (it predates agent files),
    and :class:`~safer_lit.training.AgentFileError` when ``agent.pt`` fails its sha256 check.
    """
    path = record(task, method, seed, budget)
    if not (path / AGENT).exists():
        raise NoAgent(f"the record {path} ships no {AGENT}: it was trained before runs shipped "
                      f"their agents; `safer-lit replicate {path}` re-trains it (into the "
                      f"replication area)")
    return load_run(path)


def load_run(path: str | os.PathLike) -> Agent:
    """The agent of the run directory ``path`` (live or committed): its ``agent.pt`` (checked),
    or, for a live run without one, its last checkpoint."""
    path = Path(path)
    if not path.is_dir():
        raise ValueError(f"{path} is not a run directory (no such folder)")
    config = path / RunDir.CONFIG
    if config.exists():
        method = json.loads(config.read_text()).get("method")
    elif (path / AGENT).exists():
        method = read_agent(path / AGENT)["method"]
    else:
        raise ValueError(f"{path} is not a run directory: it has no {RunDir.CONFIG}")
    return learner(method).load_agent(path)


def export(run_dir: str | os.PathLike) -> Path:
    """Write ``agent.pt`` for the finished run ``run_dir`` from its final checkpoint, and its
    sha256 into ``done.json``; return the file's path.

    For runs trained before runs wrote their agents. The agent's machine is the one
    ``done.json`` names, ``{}`` when it names none (the machine is not guessed). A run that
    already has a valid ``agent.pt`` is left as it is.
    """
    run_dir = Path(run_dir)
    done_path = run_dir / RunDir.DONE
    if not done_path.exists():
        raise ValueError(f"{run_dir} is not a finished run (no {RunDir.DONE}); only a finished "
                         f"run's final weights are an agent")
    if (run_dir / AGENT).exists():
        read_agent(run_dir / AGENT)                     # raises when it is not valid
        return run_dir / AGENT
    if not (run_dir / RunDir.CHECKPOINT).exists():
        raise NoAgent(f"{run_dir} has no {RunDir.CHECKPOINT} to export an agent from")
    agent = load_run(run_dir)
    done = json.loads(done_path.read_text())
    done["agent_sha256"] = save_agent(agent, run_dir / AGENT, done.get("machine"))
    tmp = done_path.with_name(done_path.name + ".tmp")
    tmp.write_text(json.dumps(done, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, done_path)
    return run_dir / AGENT


def list(budget: str | None = None, *, all_records: bool = False) -> pd.DataFrame:  # noqa: A001
    """The shipped agents: one row per committed record that has ``agent.pt`` (every record
    with ``all_records=True``), of ``budget`` or of :data:`LISTED_BUDGETS`.

    Columns: ``budget, task, label, seed, agent`` (whether ``agent.pt`` is shipped),
    ``machine`` (the tag of the machine it was trained on, :func:`safer_lit.machine.machine_tag`),
    ``kb`` (the agent file's size) and ``path``.
    """
    if budget is not None and (not isinstance(budget, str) or budget not in BUDGET_NAMES):
        raise ValueError(f"unknown budget {budget!r}; valid budgets are "
                         f"{builtins.list(BUDGET_NAMES)}")
    rows = []
    for b in (budget,) if budget is not None else LISTED_BUDGETS:
        root = records_dir(b)
        for done in sorted(root.glob(f"*/*/seed*/{RunDir.DONE}")):
            run = done.parent
            shipped = (run / AGENT).exists()
            if not (shipped or all_records):
                continue
            summary = json.loads(done.read_text())
            rows.append({"budget": b, "task": run.parent.parent.name, "label": run.parent.name,
                         "seed": int(run.name[4:]), "agent": shipped,
                         "machine": machine_tag(summary.get("machine")),
                         "kb": round((run / AGENT).stat().st_size / 1024, 1) if shipped else None,
                         "path": str(run)})
    return pd.DataFrame(rows, columns=["budget", "task", "label", "seed", "agent", "machine",
                                       "kb", "path"])


def check(run: str | os.PathLike, budget: str | None = None) -> pd.DataFrame:
    """Re-evaluate the agent of the run folder ``run`` under the settings each of its
    evaluation files names (:func:`safer_lit.evaluate.parse_eval_file_name`: attack, form,
    episodes, attack steps, episode seed; eps from the file's own ``eps`` column, which the
    name rounds), with the budget's envs in lockstep as the sweep evaluates, and compare the
    new rows with the file's text. ``budget``: by default the ``<budget>`` of the path
    (``results/<budget>/runs/...`` or ``runs/<budget>/...``).

    One row per file: ``file``, ``attack``, ``form``, ``reward`` and ``cost`` (the new means) and
    ``identical`` (the new CSV equals the recorded one, byte for byte). A CSV in ``eval/`` that
    is not an evaluation file is a ``ValueError`` naming the run. A bar over the files unless
    ``SAFER_LIT_QUIET``."""
    from safer_lit import evaluate
    from safer_lit.progress import progress

    run = Path(run)
    agent = load_run(run)
    if budget is None:
        budget = next((p for p in reversed(run.resolve().parts) if p in BUDGET_NAMES), None)
        if budget is None:
            raise ValueError(f"{run}: no budget in its path ({builtins.list(BUDGET_NAMES)}); "
                             f"pass one")
    n_envs = get_budget(budget).eval_envs
    files = sorted((run / "eval").glob("*.csv"))
    rows = []
    for f in progress(files, desc=f"check {run.parent.name}/{run.name}", unit="file"):
        try:
            s = evaluate.parse_eval_file_name(f.name)
        except ValueError as err:
            raise ValueError(f"{run}: {err}") from None
        recorded = f.read_text()
        eps = float(pd.read_csv(io.StringIO(recorded), usecols=["eps"]).eps.iloc[0])
        frame = evaluate.evaluate(agent, attack=s["attack"], eps=eps,
                                  episodes=s["episodes"], seed=s["seed"],
                                  attack_form=s["form"], attack_steps=s["attack_steps"],
                                  n_envs=n_envs)
        rows.append({"file": f.name, "attack": s["attack"], "form": s["form"],
                     "reward": float(frame.reward.mean()), "cost": float(frame.cost.mean()),
                     "identical": frame.to_csv(index=False) == recorded})
    return pd.DataFrame(rows, columns=["file", "attack", "form", "reward", "cost", "identical"])
