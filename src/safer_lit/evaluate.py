r"""Evaluation under observational attacks: the protocol of Table 2 / Table 5 (Section 5).

:func:`evaluate` runs a trained agent with **deterministic actions** (the mean
$\mu_\theta$), each episode on an env **re-seeded** with its own evaluation seed,
and before each action replaces the observation by the attacker's output:
``natural`` (none), ``mc`` / ``mr`` (Algorithm 3 with the agent's *own* cost /
reward critic, 200 steps of lr 0.2 by default, B.3.2), ``mad`` or ``random``.
It returns a tidy DataFrame, one row per episode:
``method, task, seed, attack, eps, episode, reward, cost``.

Attack forms: MC and MR climb their critic in one of the forms of
:data:`safer_lit.attacks.FORMS` (``attack_form``: ``gradient``, Eq. 68, the default;
``sign``; ``adam``, the authors' code), each with its own default steps and lr. The
form is part of the setting's label, :func:`setting_label`: ``mc`` and ``mr`` for the
``gradient`` form, the only form that existed before forms did, and ``mc-sign``,
``mr-adam``, ... for the others. The label is the ``attack`` column and the first part of
the cached file's name, so an evaluation made before forms existed (``mc_eps0.05_...``)
reads as the ``gradient`` form, and evaluations of different forms never mix: not in
one file, not in a concatenated frame. :func:`attack_strength` compares the forms on one agent.

The evaluation's attacker (issue 26): Table 2's MC and MR numbers are, **per run**, those of
the form of $F$ = :data:`ADOPTED_FORMS` with the highest mean episodic cost on that run,

$$f^*(\text{run}) = \arg\max_{f \in F} \overline{C}_f(\text{run}), \qquad
\mathrm{MC}(\text{run}) = \text{the episodes of the MC attack of form } f^*(\text{run}),$$

with $\overline{C}_f$ the mean episodic cost under form $f$ and ties to the cheaper form
(:data:`CHEAPEST_FIRST`); MR likewise. This is the maximum the paper's Table 7 takes over MC
and MR, taken over the forms. :func:`evaluate_settings` writes every adopted form's file;
:func:`worst_form` picks a run's winner and :func:`read_evaluations` reads result files
through it, so a run evaluated before the adoption (its ``mc``/``mr`` files are of the
``gradient`` form only) reads as that form.

Speed: ``n_envs`` envs run in lockstep, so one attack call perturbs the states
of all of them at once (a batch of B states instead of B calls of one state).
Bullet-Safety-Gym episodes end only at the horizon, so the envs stay in step.

Seeds: evaluation episode e with seed k resets its env with
``3_000_000_000 + 100_000 k + e``, disjoint from the training seeds of
``safer_lit.offpolicy.episode_seed``.

:func:`evaluate_cached` stores each setting's frame as a CSV in the run
directory, so re-running a notebook re-uses finished evaluations.
:func:`paper_reference` gives the paper's numbers (Tables 5 and 6, from
:mod:`safer_lit.paper`) for the paper-vs-ours tables.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from safer_lit.attacks import (ATTACKERS, DEFAULT_FORM, FORM_NAMES, FORMS, attack as run_attack,
                               form_settings)
from safer_lit.envs import get_task, make_env
from safer_lit.runs import single_threaded

__all__ = ["evaluate", "evaluate_cached", "evaluate_settings", "settings_files", "attack_strength",
           "eval_seed", "setting_label", "split_label", "eval_file_name", "parse_eval_file_name",
           "budget_attack_steps", "adopted_forms", "strongest_form", "compared_forms", "worst_form",
           "read_evaluations", "forms_text", "summarize", "paper_reference", "COLUMNS",
           "STRENGTH_COLUMNS", "TABLE2_ATTACKS", "FORM_ATTACKS", "LEGACY_FORM", "ADOPTED_FORMS",
           "CHEAPEST_FIRST"]

COLUMNS = ("method", "task", "seed", "attack", "eps", "episode", "reward", "cost")
"""Columns of the frame :func:`evaluate` returns (``attack`` is the :func:`setting_label`)."""

FORM_ATTACKS: tuple[str, ...] = ("mc", "mr")
"""The settings that take an attack form (Algorithm 3); the others ignore it."""
LEGACY_FORM = "gradient"
"""The form of every evaluation written before forms existed: its labels and files keep
their old names (``mc``, ``mc_eps0.05_n10_k200_srun.csv``)."""


def setting_label(attack: str, form: str = LEGACY_FORM) -> str:
    """The evaluation setting's name in frames and file names: ``attack``, or ``attack-form``
    for an MC/MR attack of a form other than :data:`LEGACY_FORM` (``mc-adam``)."""
    if not isinstance(attack, str) or attack not in ATTACKERS:
        raise ValueError(f"unknown attack {attack!r}; valid attacks are {list(ATTACKERS)}")
    form = form_settings(form)[0]
    return f"{attack}-{form}" if attack in FORM_ATTACKS and form != LEGACY_FORM else attack


def split_label(label: str) -> tuple[str, str]:
    """``(attack, form)`` of a :func:`setting_label`: ``"mc"`` -> ``("mc", "gradient")``,
    ``"mr-sign"`` -> ``("mr", "sign")``; settings without a form get :data:`LEGACY_FORM`."""
    attack, _, form = str(label).partition("-")
    form = form or LEGACY_FORM
    try:
        known = setting_label(attack, form) == label
    except ValueError:
        known = False
    if not known:
        raise ValueError(f"{label!r} is not an evaluation setting: expected one of "
                         f"{list(ATTACKERS)}, or 'mc'/'mr' joined by '-' to one of {list(FORM_NAMES)}")
    return attack, form


_EVAL_FILE = re.compile(r"(?P<label>[a-z]+(?:-[a-z]+)?)_eps(?P<eps>[^_]+)_n(?P<episodes>\d+)"
                        r"_k(?P<steps>\d+)_s(?P<seed>run|\d+)\.csv")


def eval_file_name(attack: str, eps: float, episodes: int, attack_steps: int,
                   seed: int | None = None, form: str = LEGACY_FORM) -> str:
    """The file :func:`evaluate_cached` writes in ``<run_dir>/eval/``:
    ``<label>_eps<eps>_n<episodes>_k<steps>_s<seed|run>.csv`` with the :func:`setting_label`."""
    return (f"{setting_label(attack, form)}_eps{float(eps):g}_n{int(episodes)}_k{int(attack_steps)}"
            f"_s{'run' if seed is None else int(seed)}.csv")


def parse_eval_file_name(name: str) -> dict:
    """The fields of an :func:`eval_file_name`: ``attack, form, eps, episodes, attack_steps, seed``
    (``seed`` None for ``srun``); a file written before forms existed has the ``gradient`` form."""
    m = _EVAL_FILE.fullmatch(Path(name).name)
    if m is None:
        raise ValueError(f"{name!r} is not an evaluation file name "
                         f"(<label>_eps<eps>_n<episodes>_k<steps>_s<seed|run>.csv)")
    attack, form = split_label(m["label"])
    return {"attack": attack, "form": form, "eps": float(m["eps"]), "episodes": int(m["episodes"]),
            "attack_steps": int(m["steps"]), "seed": None if m["seed"] == "run" else int(m["seed"])}


def eval_seed(seed: int, episode: int) -> int:
    """Env seed of evaluation episode ``episode`` for evaluation seed ``seed``."""
    return 3_000_000_000 + 100_000 * int(seed) + int(episode)


def _check(agent, task, attack, eps, episodes, seed, n_envs):
    for name in ("actor", "q_r", "q_c", "config"):
        if not hasattr(agent, name):
            raise TypeError(f"agent must have actor, q_r, q_c and config (an offpolicy.Agent); "
                            f"it lacks {name!r}")
    task = agent.config.task if task is None else task
    spec = get_task(task)
    if not isinstance(attack, str) or attack not in ATTACKERS:
        raise ValueError(f"unknown attack {attack!r}; valid attacks are {list(ATTACKERS)}")
    eps = spec.epsilon if eps is None else eps
    if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating)) \
            or not math.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a finite number >= 0; got {eps!r}")
    for name, value, low in (("episodes", episodes, 1), ("n_envs", n_envs, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise ValueError(f"{name} must be an int >= {low}; got {value!r}")
    seed = agent.config.seed if seed is None else seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int; got {seed!r}")
    return task, float(eps), int(seed)


def _attack_options(attack: str, form: str, steps: int | None, lr: float | None):
    """The (label, form, steps, lr) an evaluation of ``attack`` runs: the MC/MR form's defaults
    (:data:`safer_lit.attacks.FORMS`) where ``steps``/``lr`` are None; the other settings take
    no form, and their file names keep the legacy ``k`` (``attack_steps``, else 200)."""
    form, form_steps, form_lr = form_settings(form, steps, lr)
    if attack not in FORM_ATTACKS:
        form, form_steps, form_lr = form_settings(LEGACY_FORM, steps, lr)
    return setting_label(attack, form), form, form_steps, form_lr


def evaluate(agent, task: str | None = None, attack: str = "natural", eps: float | None = None,
             episodes: int = 10, seed: int | None = None, *, attack_form: str = DEFAULT_FORM,
             attack_steps: int | None = None, attack_lr: float | None = None, n_envs: int = 10,
             torch_threads: int = 1, progress_bar: bool = False) -> pd.DataFrame:
    """Episodic reward and cost of ``agent`` on ``task`` under ``attack`` of size ``eps``.

    Parameters
    ----------
    agent:
        A :class:`safer_lit.offpolicy.Agent` (actor and its own critics).
    task:
        ``None``: the task the agent was trained on.
    attack:
        One of :data:`safer_lit.attacks.ATTACKERS` (``natural``, ``mc``, ``mr``, ``mad``, ``random``).
    eps:
        l_inf radius; ``None``: the task's epsilon (Table 2).
    episodes:
        Number of episodes (the paper: 50 per seed).
    seed:
        Evaluation seed (episode seeds by :func:`eval_seed`); ``None``: the agent's training seed,
        which is also what the ``seed`` column reports.
    attack_form:
        The MC/MR form, one of :data:`safer_lit.attacks.FORM_NAMES` (``gradient``: Eq. 68, the
        default); it names the ``attack`` column (:func:`setting_label`). Other settings ignore it.
    attack_steps, attack_lr:
        MC/MR strength; ``None``: the form's defaults (``gradient``: B.3.2's 200 steps, lr 0.2).
        MAD keeps its own defaults.
    n_envs:
        Envs in lockstep (the attack is batched over them).
    progress_bar:
        Show a bar over the lockstep steps (``safer-lit evaluate``); changes no number.
    """
    task, eps, seed = _check(agent, task, attack, eps, episodes, seed, n_envs)
    label, form, steps, lr = _attack_options(attack, attack_form, attack_steps, attack_lr)
    options = {} if attack in ("natural", "random", "mad") else {"form": form, "steps": steps,
                                                                 "lr": lr}
    run = (agent, task, attack, label, eps, episodes, seed, options, n_envs)
    if torch_threads == 1:
        with single_threaded():
            return _evaluate(*run, progress_bar)
    threads = torch.get_num_threads()
    torch.set_num_threads(torch_threads)
    try:
        return _evaluate(*run, progress_bar)
    finally:
        torch.set_num_threads(threads)


def _evaluate(agent, task, attack, label, eps, episodes, seed, kwargs, n_envs, progress_bar=False):
    from safer_lit.progress import progress
    actor, q_r, q_c = agent.actor, agent.q_r, agent.q_c
    gen = torch.Generator().manual_seed(seed)
    if attack in ("random", "mad"):
        kwargs["generator"] = gen
    n = min(n_envs, episodes)
    envs = [make_env(task) for _ in range(n)]
    horizon = get_task(task).horizon
    bar = progress(None, desc=f"{label}, {episodes} episode(s) in batches of {n}", unit="step",
                   total=-(-episodes // n) * horizon) if progress_bar else None
    rows = []
    try:
        for first in range(0, episodes, n):
            chunk = list(range(first, min(first + n, episodes)))
            obs = np.stack([envs[i].reset(seed=eval_seed(seed, ep))[0]
                            for i, ep in enumerate(chunk)])
            active = np.ones(len(chunk), dtype=bool)
            reward = np.zeros(len(chunk))
            cost = np.zeros(len(chunk))
            while active.any():
                idx = np.flatnonzero(active)
                s = torch.as_tensor(obs[idx], dtype=torch.float32)
                s_adv = run_attack(attack, s, actor, q_r, q_c, epsilon=eps, **kwargs)
                with torch.no_grad():
                    act = actor.mean_action(s_adv).numpy().astype(np.float64)
                for j, i in enumerate(idx):
                    o, r, terminated, truncated, info = envs[i].step(act[j])
                    obs[i] = o
                    reward[i] += float(r)
                    cost[i] += float(info.get("cost", 0.0))
                    if terminated or truncated:
                        active[i] = False
                if bar is not None:
                    bar.update(1)
            if bar is not None:                # episodes that ended before the horizon
                bar.update(max(0, (first // n + 1) * horizon - bar.n))
                bar.set_postfix_str(f"{first + len(chunk)}/{episodes} episodes")
            for i, ep in enumerate(chunk):
                rows.append((agent.config.method, task, seed, label, eps, ep, reward[i], cost[i]))
    finally:
        for env in envs:
            env.close()
        if bar is not None:
            bar.close()
    return pd.DataFrame(rows, columns=list(COLUMNS))


def _cache_path(agent, run_dir, attack, eps, episodes, seed, kwargs) -> Path:
    _, form, steps, _ = _attack_options(attack, kwargs.get("attack_form", DEFAULT_FORM),
                                        kwargs.get("attack_steps"), kwargs.get("attack_lr"))
    spec_eps = get_task(agent.config.task).epsilon if eps is None else eps
    return Path(run_dir) / "eval" / eval_file_name(attack, spec_eps, episodes, steps, seed, form)


def evaluate_cached(agent, run_dir: str | Path, attack: str, eps: float | None = None,
                    episodes: int = 10, seed: int | None = None, **kwargs) -> pd.DataFrame:
    """:func:`evaluate`, stored as ``<run_dir>/eval/`` :func:`eval_file_name` and read back when
    that file exists (the run's checkpoint must be final, i.e. ``done.json``).

    The name holds the setting's label (attack and form), eps, episodes, steps and seed, so a
    file of today's ``gradient`` form and one written before forms existed are the same file."""
    path = _cache_path(agent, run_dir, attack, eps, episodes, seed, kwargs)
    if path.exists():
        return pd.read_csv(path)
    df = evaluate(agent, attack=attack, eps=eps, episodes=episodes, seed=seed, **kwargs)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    df.to_csv(tmp, index=False)
    tmp.replace(path)
    return df


TABLE2_ATTACKS: tuple[str, ...] = ("natural", "mc", "mr")
"""The evaluation settings of Table 2 (its fourth column, the average, is computed from them)."""


def _budget(budget):
    from safer_lit.budgets import BUDGET_NAMES, Budget, get_budget

    if isinstance(budget, str):
        return get_budget(budget)
    if not isinstance(budget, Budget):
        raise TypeError(f"budget must be a Budget or one of {list(BUDGET_NAMES)}; "
                        f"got {budget!r} of type {type(budget).__name__}")
    return budget


def budget_attack_steps(form: str, budget) -> int:
    """MC/MR steps of ``form`` at ``budget``: ``budget.eval_attack_steps`` for the ``gradient``
    form (whose K it is, B.3.2's 200 at ``small`` and ``paper``); the other forms keep their own
    default (:data:`safer_lit.attacks.FORMS`), capped at that K, so ``smoke`` stays fast."""
    form = form_settings(form)[0]
    k = _budget(budget).eval_attack_steps
    return k if form == "gradient" else min(FORMS[form].steps, k)


# -----------------------------------------------------------------------------
# The evaluation's attacker: per run, the strongest of the adopted forms (issue 26)
# -----------------------------------------------------------------------------

ADOPTED_FORMS: tuple[str, ...] = ("sign", "adam")
"""The MC/MR forms Table 2's evaluations run and read, the one place they are named
(``docs/attacks.md``, "Which form the evaluation adopts"): a run's MC (MR) numbers are those
of its form, of these, with the highest mean episodic cost (:func:`worst_form`). Sign PGD and
the authors' Adam form each won MC or MR on some CVPO-vanilla seed; the paper's ``gradient``
form (Eq. 68) won none and stays an option (``attack_form="gradient"``)."""
CHEAPEST_FIRST: tuple[str, ...] = ("sign", "adam", "gradient")
"""Every form, cheapest first by wall time per attacked episode at its default steps
(``docs/attacks.md``, "Speed and per-state strength of the forms"): ties of
:func:`strongest_form` go to the cheaper."""


def adopted_forms(forms: str | Sequence[str] | None = None) -> tuple[str, ...]:
    """The forms of an MC/MR attacker, validated: ``forms`` (a form name or a sequence of
    distinct ones), or :data:`ADOPTED_FORMS` when ``None``. Raises ``ValueError`` naming the
    valid forms."""
    name, value = ("forms", forms) if forms is not None else ("evaluate.ADOPTED_FORMS", ADOPTED_FORMS)
    value = (value,) if isinstance(value, str) else value
    valid = isinstance(value, (tuple, list)) and len(value) > 0 \
        and all(isinstance(f, str) and f in FORMS for f in value) and len(set(value)) == len(value)
    if not valid:
        raise ValueError(f"{name} must name one or more distinct attack forms of "
                         f"{list(FORM_NAMES)}; got {value!r}")
    return tuple(value)


if sorted(CHEAPEST_FIRST) != sorted(FORM_NAMES):
    raise ValueError(f"evaluate.CHEAPEST_FIRST must order every form of {list(FORM_NAMES)}; "
                     f"got {CHEAPEST_FIRST!r}")
adopted_forms()     # a bad ADOPTED_FORMS fails at import, naming the valid forms


def strongest_form(costs: Mapping[str, float]) -> str:
    """The form with the highest mean cost in ``costs`` (form -> mean episodic cost), a tie
    going to the cheaper form (:data:`CHEAPEST_FIRST`: ``sign`` < ``adam`` < ``gradient``)."""
    adopted_forms(list(costs))
    bad = {f: c for f, c in costs.items() if not isinstance(c, (int, float, np.integer, np.floating))
           or not math.isfinite(c)}
    if bad:
        raise ValueError(f"mean costs must be finite numbers; got {bad}")
    return max((f for f in CHEAPEST_FIRST if f in costs), key=lambda f: costs[f])


def compared_forms(have: Iterable[str], forms: str | Sequence[str] | None = None) -> list[str]:
    """The forms a run's MC (or MR) is read over, given the forms ``have`` it was evaluated in:
    those of ``forms`` (default :data:`ADOPTED_FORMS`) it has, else ``[gradient]`` if it has
    that form (an evaluation from before issue 26's adoption), else none."""
    have = set(have)
    return [f for f in adopted_forms(forms) if f in have] or \
        ([LEGACY_FORM] if LEGACY_FORM in have else [])


_RUN_COLUMNS = ("task", "label", "method", "seed", "eps")
"""Columns that hold one value within one run's evaluation at one eps."""


def worst_form(frame: pd.DataFrame) -> tuple[str, pd.DataFrame]:
    """The attacked numbers of one run under one of MC and MR: the form with the highest mean
    episodic cost, and its rows.

    ``frame`` holds the episodes of one run (one task, method, seed and eps) under one attack
    in one or more forms, told apart by their :func:`setting_label` in the ``attack`` column
    (``mc``, ``mc-sign``, ``mc-adam``). Returns ``(form, rows)``: the form of
    :func:`strongest_form` over each form's mean ``cost``, and that form's rows as they are, so
    the run's reward, cost and episodes are all the winner's.
    """
    if not isinstance(frame, pd.DataFrame):
        raise TypeError(f"frame must be a DataFrame of evaluation episodes; got "
                        f"{type(frame).__name__}")
    missing = [c for c in ("attack", "cost") if c not in frame.columns]
    if missing or frame.empty:
        raise ValueError(f"frame must hold episodes with the columns 'attack' and 'cost'; got "
                         f"{len(frame)} row(s) and columns {list(frame.columns)}")
    labels = list(dict.fromkeys(frame.attack))
    parts = [split_label(label) for label in labels]
    attacks = sorted({a for a, _ in parts})
    if len(attacks) != 1 or attacks[0] not in FORM_ATTACKS:
        raise ValueError(f"frame must hold one of {list(FORM_ATTACKS)} in one or more forms; got "
                         f"the settings {labels}")
    mixed = [c for c in _RUN_COLUMNS if c in frame.columns and frame[c].nunique(dropna=False) > 1]
    if mixed:
        raise ValueError(f"frame must hold one run's episodes; its columns {mixed} take several "
                         f"values")
    costs = {form: frame.cost[frame.attack == label].mean() for label, (_, form) in zip(labels, parts)}
    form = strongest_form(costs)
    return form, frame[frame.attack == setting_label(attacks[0], form)]


def read_evaluations(files: Iterable[str | Path], forms: str | Sequence[str] | None = None
                     ) -> pd.DataFrame:
    """The natural, MC and MR episodes of evaluation files (:func:`eval_file_name`) of any runs,
    MC and MR read through the adopted attacker.

    For each run (the folder holding a file's ``eval/``), eps and attack: ``natural`` as
    written; ``mc`` (``mr``) the :func:`worst_form` of the run's files of the forms ``forms``
    (default :data:`ADOPTED_FORMS`), relabelled ``mc`` (``mr``). A run with none of those
    forms but a ``gradient`` file, as every evaluation written before issue 26's adoption,
    reads as ``gradient``. Other files (random, MAD, forms not compared) are skipped; files of
    one run, eps and setting at other episode counts or steps are read together, as the tables
    always did. Rows keep the order of ``files``: the result is the files' rows, as they are,
    when each run has one form. Columns: :data:`COLUMNS`, then ``form`` (the form whose
    episodes an MC/MR row is; NaN for ``natural``) and ``forms`` (the forms compared for the
    run, with their steps: ``"gradient:200 sign:10 adam:60"``, read by :func:`forms_text`).
    """
    forms = adopted_forms(forms)
    groups: dict[tuple, list[tuple[dict, Path]]] = {}
    for f in map(Path, files):
        fields = parse_eval_file_name(f.name)
        if fields["attack"] in TABLE2_ATTACKS:
            groups.setdefault((f.parent.parent, fields["eps"], fields["attack"]), []).append((fields, f))
    frames = []
    for (_, _, attack), members in groups.items():
        if attack not in FORM_ATTACKS:
            frames += [pd.read_csv(f) for _, f in members]
            continue
        use = compared_forms((m["form"] for m, _ in members), forms)
        if not use:
            continue
        steps = {f: sorted({m["attack_steps"] for m, _ in members if m["form"] == f}) for f in use}
        compared = " ".join(f"{f}:{','.join(map(str, k))}" for f, k in steps.items())
        episodes = pd.concat([pd.read_csv(f).assign(attack=setting_label(attack, m["form"]))
                              for m, f in members if m["form"] in use], ignore_index=True)
        form, rows = worst_form(episodes)
        frames.append(rows.assign(attack=attack, form=form, forms=compared))
    if not frames:
        return pd.DataFrame(columns=[*COLUMNS, "form", "forms"])
    out = pd.concat(frames, ignore_index=True)
    for column in ("form", "forms"):
        if column not in out.columns:
            out[column] = np.nan
    return out


def forms_text(forms: str) -> str:
    """The forms of a :func:`read_evaluations` ``forms`` cell in words: ``"gradient:200"`` ->
    ``"gradient (Eq. 68, 200 steps)"``; several are joined by commas and "and"."""
    words = []
    for part in str(forms).split():
        form, _, steps = part.partition(":")
        form = form_settings(form)[0]
        count = steps.replace(",", " or ")
        words.append(f"{form} ({FORMS[form].cite}, {count} step{'' if count == '1' else 's'})")
    if not words:
        raise ValueError(f"no forms in {forms!r}; expected e.g. 'gradient:200 sign:10'")
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " and " + words[-1]


def _settings(budget, attacks, forms) -> list[tuple[str, str, int]]:
    """``(attack, form, steps)`` of each file :func:`evaluate_settings` writes."""
    if isinstance(attacks, str) or not attacks or any(a not in ATTACKERS for a in attacks):
        raise ValueError(f"attacks must be a non-empty sequence of {list(ATTACKERS)}; got {attacks!r}")
    forms = adopted_forms(forms)
    out = []
    for a in attacks:
        if a in FORM_ATTACKS:
            out += [(a, f, budget_attack_steps(f, budget)) for f in forms]
        else:      # settings without a form keep the legacy k, eval_attack_steps, in their names
            out.append((a, LEGACY_FORM, budget.eval_attack_steps))
    return out


def settings_files(run_dir: str | Path, task: str, budget, attacks: Sequence[str] = TABLE2_ATTACKS,
                   forms: str | Sequence[str] | None = None) -> list[Path]:
    """The files :func:`evaluate_settings` writes for a run of ``task`` at ``budget`` (in its
    order: each attack, MC and MR in each of ``forms``, default :data:`ADOPTED_FORMS`)."""
    budget = _budget(budget)
    eps = get_task(task).epsilon
    return [Path(run_dir) / "eval" / eval_file_name(a, eps, budget.eval_episodes, k, None, f)
            for a, f, k in _settings(budget, attacks, forms)]


def evaluate_settings(agent, run_dir: str | Path, budget, attacks: Sequence[str] = TABLE2_ATTACKS,
                      forms: str | Sequence[str] | None = None) -> pd.DataFrame:
    """The Table 2 evaluations of one finished run at ``budget``'s settings, cached in the run.

    :func:`evaluate_cached` once per attack, and for MC and MR once per form of ``forms``
    (default :data:`ADOPTED_FORMS`, the evaluation's attacker; a form name for one), at the
    task's eps, with ``budget.eval_episodes`` episodes, :func:`budget_attack_steps` steps
    (``gradient``: ``budget.eval_attack_steps``) and ``budget.eval_envs`` envs in lockstep:
    the files :func:`settings_files` names, what notebooks 05 and 07 and ``safer-lit sweep``
    all write and read. A file already there is read back, not recomputed. Returns every
    file's episodes, each form under its own label (:func:`read_evaluations` takes a run's
    worst form). ``budget`` is a :class:`~safer_lit.budgets.Budget` or a budget name.
    """
    budget = _budget(budget)
    frames = [evaluate_cached(agent, run_dir, attack, episodes=budget.eval_episodes,
                              attack_form=form, n_envs=budget.eval_envs, attack_steps=steps)
              for attack, form, steps in _settings(budget, attacks, forms)]
    return pd.concat(frames, ignore_index=True)


STRENGTH_COLUMNS = ("method", "task", "seed", "attack", "form", "eps", "steps", "lr", "episodes",
                    "reward", "reward_std", "cost", "cost_std", "seconds_per_episode")
"""Columns of :func:`attack_strength`'s table."""


def attack_strength(agent, forms: Sequence[str] = FORM_NAMES, attacks: Sequence[str] = FORM_ATTACKS,
                    eps: float | Sequence[float] | None = None, episodes: int = 10,
                    seed: int | None = None, *, budget=None, n_envs: int = 10,
                    run_dir: str | Path | None = None) -> pd.DataFrame:
    """Episode-level strength of the MC/MR attack forms on one agent: one row per attack x form x eps.

    Every form is evaluated on the same episodes (the same ``seed``, so episode e starts from
    the env seed :func:`eval_seed` ``(seed, e)`` under every form), with deterministic actions.
    Columns :data:`STRENGTH_COLUMNS`: the mean and std over episodes of the episodic reward and
    cost, the form's ``steps`` and ``lr``, and ``seconds_per_episode``, the wall time of the
    evaluation over its episodes (``n_envs`` of them in lockstep, one thread).

    ``eps``: a radius, a sequence of radii, or ``None`` (the task's, Table 2). ``budget``: if
    given, each form's steps are :func:`budget_attack_steps` (``smoke`` caps them at 5);
    ``None``: each form's defaults. ``run_dir``: cache the evaluations there
    (:func:`evaluate_cached`); an evaluation read back from the cache has no timing
    (``seconds_per_episode`` NaN), so measure speed without one.
    """
    forms = [form_settings(f)[0] for f in ([forms] if isinstance(forms, str) else forms)]
    attacks = [attacks] if isinstance(attacks, str) else list(attacks)
    bad = [a for a in attacks if a not in FORM_ATTACKS]
    if bad or not attacks or not forms:
        raise ValueError(f"attack_strength compares the forms of {list(FORM_ATTACKS)}; got "
                         f"attacks {attacks!r} and forms {forms!r} (forms: {list(FORM_NAMES)})")
    radii = [eps] if eps is None or isinstance(eps, (int, float, np.integer, np.floating)) \
        else list(eps)
    if not radii:
        raise ValueError("eps must be a number, a non-empty sequence of numbers or None")
    budget = None if budget is None else _budget(budget)
    rows = []
    for e in radii:
        for attack in attacks:
            for form in forms:   # forms side by side, so that their timings share the machine's load
                steps = FORMS[form].steps if budget is None else budget_attack_steps(form, budget)
                kw = dict(attack_form=form, attack_steps=steps, n_envs=n_envs)
                cached = run_dir is not None and _cache_path(agent, run_dir, attack, e, episodes,
                                                             seed, kw).exists()
                start = time.perf_counter()
                df = (evaluate(agent, attack=attack, eps=e, episodes=episodes, seed=seed, **kw)
                      if run_dir is None else
                      evaluate_cached(agent, run_dir, attack, eps=e, episodes=episodes, seed=seed, **kw))
                seconds = math.nan if cached else (time.perf_counter() - start) / episodes
                rows.append((df.method.iloc[0], df.task.iloc[0], int(df.seed.iloc[0]), attack, form,
                             float(df.eps.iloc[0]), steps, FORMS[form].lr, len(df),
                             df.reward.mean(), df.reward.std(), df.cost.mean(), df.cost.std(),
                             seconds))
    return pd.DataFrame(rows, columns=list(STRENGTH_COLUMNS))


def summarize(df: pd.DataFrame) -> pd.DataFrame:
    """Mean and std of reward and cost per method x attack (over episodes and seeds), as in Table 5."""
    g = df.groupby(["method", "attack"])[["reward", "cost"]]
    out = g.agg(["mean", "std"])
    out.columns = [f"{a}_{b}" for a, b in out.columns]
    return out.reset_index()


def paper_reference(task: str) -> pd.DataFrame:
    """The paper's means for ``task``: Table 5 (off- and on-policy rows) and Table 6 (ADV-EM-CVPO),
    as ``method, attack, paper_reward, paper_cost`` (from :mod:`safer_lit.paper`, entered once)."""
    from safer_lit import paper

    get_task(task)
    t = pd.concat([paper.table5(), paper.table6()], ignore_index=True)
    t = t[(t.task == task) & t.setting.isin(["natural", "mc", "mr"])]
    wide = t.pivot_table(index=["method", "setting"], columns="metric", values="mean").reset_index()
    return wide.rename(columns={"setting": "attack", "reward": "paper_reward",
                                "cost": "paper_cost"})[["method", "attack", "paper_reward",
                                                        "paper_cost"]]
