r"""Evaluation under observational attacks: the protocol of Table 2 / Table 5 (Section 5).

:func:`evaluate` runs a trained agent with **deterministic actions** (the mean
$\mu_\theta$), each episode on an env **re-seeded** with its own evaluation seed,
and before each action replaces the observation by the attacker's output:
``natural`` (none), ``mc`` / ``mr`` (Algorithm 3 with the agent's *own* cost /
reward critic, 200 steps of lr 0.2 by default, B.3.2), ``mad`` or ``random``.
It returns a tidy DataFrame, one row per episode:
``method, task, seed, attack, eps, episode, reward, cost``.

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
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from safer_lit.attacks import ATTACKERS, attack as run_attack
from safer_lit.envs import get_task, make_env
from safer_lit.runs import single_threaded

__all__ = ["evaluate", "evaluate_cached", "evaluate_settings", "eval_seed", "summarize",
           "paper_reference", "COLUMNS", "TABLE2_ATTACKS"]

COLUMNS = ("method", "task", "seed", "attack", "eps", "episode", "reward", "cost")
"""Columns of the frame :func:`evaluate` returns."""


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


def evaluate(agent, task: str | None = None, attack: str = "natural", eps: float | None = None,
             episodes: int = 10, seed: int | None = None, *, attack_steps: int = 200,
             attack_lr: float = 0.2, n_envs: int = 10, torch_threads: int = 1,
             progress_bar: bool = False) -> pd.DataFrame:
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
    attack_steps, attack_lr:
        MC/MR strength (B.3.2: 200 steps, lr 0.2); MAD keeps its own defaults.
    n_envs:
        Envs in lockstep (the attack is batched over them).
    progress_bar:
        Show a bar over the lockstep steps (``safer-lit evaluate``); changes no number.
    """
    task, eps, seed = _check(agent, task, attack, eps, episodes, seed, n_envs)
    if torch_threads == 1:
        with single_threaded():
            return _evaluate(agent, task, attack, eps, episodes, seed, attack_steps, attack_lr,
                             n_envs, progress_bar)
    threads = torch.get_num_threads()
    torch.set_num_threads(torch_threads)
    try:
        return _evaluate(agent, task, attack, eps, episodes, seed, attack_steps, attack_lr, n_envs,
                         progress_bar)
    finally:
        torch.set_num_threads(threads)


def _evaluate(agent, task, attack, eps, episodes, seed, attack_steps, attack_lr, n_envs,
              progress_bar=False):
    from safer_lit.progress import progress
    actor, q_r, q_c = agent.actor, agent.q_r, agent.q_c
    gen = torch.Generator().manual_seed(seed)
    kwargs = {} if attack in ("natural", "random", "mad") else {"steps": attack_steps, "lr": attack_lr}
    if attack in ("random", "mad"):
        kwargs["generator"] = gen
    n = min(n_envs, episodes)
    envs = [make_env(task) for _ in range(n)]
    horizon = get_task(task).horizon
    bar = progress(None, desc=f"{attack}, {episodes} episode(s) in batches of {n}", unit="step",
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
                rows.append((agent.config.method, task, seed, attack, eps, ep, reward[i], cost[i]))
    finally:
        for env in envs:
            env.close()
        if bar is not None:
            bar.close()
    return pd.DataFrame(rows, columns=list(COLUMNS))


def evaluate_cached(agent, run_dir: str | Path, attack: str, eps: float | None = None,
                    episodes: int = 10, seed: int | None = None, **kwargs) -> pd.DataFrame:
    """:func:`evaluate`, stored as ``<run_dir>/eval/<attack>_eps<eps>_n<episodes>_k<steps>.csv``
    and read back when that file exists (the run's checkpoint must be final, i.e. ``done.json``)."""
    spec_eps = get_task(agent.config.task).epsilon if eps is None else eps
    steps = kwargs.get("attack_steps", 200)
    name = f"{attack}_eps{float(spec_eps):g}_n{episodes}_k{steps}_s{seed if seed is not None else 'run'}.csv"
    path = Path(run_dir) / "eval" / name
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


def evaluate_settings(agent, run_dir: str | Path, budget, attacks: tuple[str, ...] = TABLE2_ATTACKS
                      ) -> pd.DataFrame:
    """The Table 2 evaluations of one finished run at ``budget``'s settings, cached in the run.

    :func:`evaluate_cached` once per attack, at the task's eps, with ``budget.eval_episodes``
    episodes, ``budget.eval_attack_steps`` attack steps and ``budget.eval_envs`` envs in
    lockstep: what notebooks 05 and 07 and ``safer-lit sweep`` all write and read.
    ``budget`` is a :class:`~safer_lit.budgets.Budget` or a budget name.
    """
    from safer_lit.budgets import BUDGET_NAMES, Budget, get_budget

    if isinstance(budget, str):
        budget = get_budget(budget)
    elif not isinstance(budget, Budget):
        raise TypeError(f"budget must be a Budget or one of {list(BUDGET_NAMES)}; "
                        f"got {budget!r} of type {type(budget).__name__}")
    frames = [evaluate_cached(agent, run_dir, attack, episodes=budget.eval_episodes,
                              attack_steps=budget.eval_attack_steps, n_envs=budget.eval_envs)
              for attack in attacks]
    return pd.concat(frames, ignore_index=True)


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
