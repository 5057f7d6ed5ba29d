"""An off-policy run's cost critic on its own replay buffer, against the Monte-Carlo cost-to-go.

    .venv/bin/python tools/critic_offline.py runs/small/car-circle/safer/seed0 \\
        runs/small/car-circle/cvpo-vanilla/seed0 [--mode state|continue|fresh] [--updates 6000]
        [--tau 0.02] [--seed 0]

Reads a run's last checkpoint (the final one once the run is done; an ``agent.pt`` has no
replay buffer) and takes no env step. For every replay row (s, a, c, s') it computes the
discounted cost-to-go of the row's episode from that step on, G_t = sum_k gamma^k c_{t+k},
and prints, over the rows:

* ``Q_c``: the cost critic's mean Q_c(s, a); ``Q_c G=0`` over the cost-free rows (G_t = 0);
  ``Q_c G>=10`` over the costly rows (G_t >= 10), with their mean G_t beside (``G G>=10``);
* ``Q_c<0``: the fraction of rows with Q_c(s, a) < 0 (costs are 0 or 1, so no true value is);
* ``Q_c-y``: the mean one-step Bellman residual Q_c(s, a) - y against the *target* critic,
  y = c + gamma (1 - d) mean_k Q_c'(s', a'_k), a'_k ~ pi(.|s') of the run's final actor,
  clipped to [-1, 1], ``NEXT_ACTIONS`` of them per row.

Episode boundaries. Training rolls out whole episodes of the run's horizon H (episodes end
only by truncation), so the row written at global env step k (the buffer holds the last
``size`` of the run's ``env_steps``, oldest first) is step k mod H of episode k // H. Both are
checked: ``env_steps = episodes x H`` (the checkpoint's counters) and, within every episode,
row i's s' is row i+1's s (up to the attack size for runs whose rollouts store perturbed
states, ``collect_noise``); a run that fails either is refused. G_t looks only forward, so the
rows of the oldest episode, whose start the ring buffer has overwritten, have their exact G_t
and are counted. An episode cut by the run's end (its last step not in the buffer) would give
a truncated G_t: such rows are left out of every number (``rows`` counts the rows used); a
checkpoint written after whole episodes has none.

G_t stops at the horizon, while the critic's TD target bootstraps through the time limit
(``done`` is termination only), so G_t is the finite-horizon part of what Q_c estimates: the
true value is at least G_t (costs are >= 0). A costly row's Q_c below its G_t therefore
under-estimates; a cost-free row's true value is >= 0 (cost may follow after the horizon),
never negative.

Modes. ``state`` (default): the checkpoint's numbers. ``continue``: the run's own cost critic,
target critic and Adam state, trained ``--updates`` more TD steps with the run's update
(``safer_lit.training.td_steps`` on a minibatch of the run's ``batch_size`` from the replay,
one a' ~ pi(.|s') per row, then ``safer_lit.networks.polyak_update`` with the run's ``tau``,
or ``--tau``), the final actor held fixed; ``fresh``: the same from a cost critic initialised
afresh (torch seed ``--seed``), its target a copy of it, a new Adam (the run's ``critic_lr``).
The minibatches are drawn from the whole buffer, as in the run. Rows are printed after 0,
N/8, 2N/8, ..., N updates. ``--seed`` seeds the minibatches, the a' of the updates and the
a'_k of y, each its own generator, so a command prints the same numbers every time (torch
runs on one thread).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pandas as pd
import torch

from safer_lit import offpolicy, training
from safer_lit.envs import get_task
from safer_lit.learners import learner
from safer_lit.networks import QEnsemble, adam, make_target, polyak_update, td_target
from safer_lit.offpolicy import OffPolicyConfig, _make_actor
from safer_lit.replay import ReplayBuffer
from safer_lit.runs import RunDir

MODES = ("state", "continue", "fresh")
NEXT_ACTIONS = 16
"""a'_k per row in the Bellman target y of the printed residual (the updates use one)."""
COSTLY = 10.0
"""G_t at and above which a row counts as costly."""
DEFAULT_UPDATES = 6000
"""``--updates`` of the ``continue`` and ``fresh`` modes when it is not given."""
CHUNK = 4096
"""Rows per critic evaluation (bounds the memory of the NEXT_ACTIONS particles)."""


def episodes(total_steps: int, n_rows: int, horizon: int) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
    """``(episode, step in episode, exact)`` of the last ``n_rows`` of ``total_steps`` env steps
    of fixed-length episodes; ``exact``: the episode's last step is among them (its G_t is
    the whole forward sum)."""
    if not 0 <= n_rows <= total_steps:
        raise ValueError(f"{n_rows} rows cannot be the last of {total_steps} env steps")
    step = total_steps - n_rows + np.arange(n_rows)
    episode = step // horizon
    return episode, step % horizon, (episode + 1) * horizon <= total_steps


def cost_to_go(cost: np.ndarray, episode: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = c_t + gamma G_{t+1} within each episode (rows in time order), 0 after its last row."""
    g, out = 0.0, np.empty(len(cost), dtype=np.float64)
    for t in range(len(cost) - 1, -1, -1):
        if t == len(cost) - 1 or episode[t + 1] != episode[t]:
            g = 0.0
        g = float(cost[t]) + gamma * g
        out[t] = g
    return out


class Replay(NamedTuple):
    """One run's final checkpoint, read for this tool."""

    config: OffPolicyConfig
    state: dict
    buffer: ReplayBuffer
    data: dict[str, torch.Tensor]       # the buffer's exact-G rows, oldest first
    g: np.ndarray                       # their G_t


def load(run: str | Path) -> Replay:
    """The run's config, checkpoint state, replay and per-row G_t; ``ValueError`` says why a
    folder cannot be read (no run, on-policy, no checkpoint or replay, episodes not placed)."""
    run = Path(run)
    if not (run / RunDir.CONFIG).is_file():
        raise ValueError(f"{run} is not a run directory: it has no {RunDir.CONFIG}")
    method = json.loads((run / RunDir.CONFIG).read_text()).get("method")
    if learner(method) is not offpolicy:           # an unknown method raises, naming them all
        raise ValueError(f"{run} is an on-policy run (method {method!r}); this tool reads "
                         f"off-policy runs, methods {list(offpolicy.METHOD_NAMES)}")
    if not (run / RunDir.CHECKPOINT).is_file():
        raise ValueError(f"{run} has no {RunDir.CHECKPOINT}: the replay buffer lives only in the "
                         f"checkpoint (a record's {RunDir.AGENT} has the networks alone)")
    values, state, _ = training.read_run(run)
    if "replay" not in state:
        raise ValueError(f"{run}: its checkpoint holds no replay buffer")
    cfg = training.config_from_dict(OffPolicyConfig, values)
    spec = get_task(cfg.task)
    buffer = ReplayBuffer(spec.obs_dim, spec.act_dim, cfg.buffer_size)
    buffer.load_state_dict(state["replay"])
    d = buffer.contents()
    n, horizon = len(buffer), cfg.horizon_
    k = state["counters"]
    total = int(k["env_steps"])
    if "episodes" in k and int(k["episodes"]) * horizon != total:
        raise ValueError(f"{run}: {int(k['episodes'])} episodes of H={horizon} steps are not its "
                         f"{total} env steps; this tool needs episodes of the full horizon")
    episode, _, exact = episodes(total, n, horizon)
    same = episode[1:] == episode[:-1]
    gap = np.abs(d["obs_next"][:-1] - d["obs"][1:]).max(axis=1)[same]
    tol = 1e-6 + (cfg.attack.epsilon if cfg.collect_noise != "none" else 0.0)
    if gap.size and gap.max() > tol:
        raise ValueError(f"{run}: within episodes of H={horizon} steps placed by the env-step "
                         f"counter, {int((gap > tol).sum())} rows' s' are not the next row's s "
                         f"(max gap {gap.max():.3g} > {tol:.3g}); the episodes cannot be placed")
    g = cost_to_go(d["cost"], episode, cfg.gamma)
    data = {key: torch.from_numpy(np.ascontiguousarray(v[exact])) for key, v in d.items()}
    return Replay(cfg, state, buffer, data, g[exact])


def _chunks(n: int):
    return (slice(i, min(i + CHUNK, n)) for i in range(0, n, CHUNK))


@torch.no_grad()
def stats(q_c: QEnsemble, q_c_target: QEnsemble, data: dict[str, torch.Tensor], g: np.ndarray,
          a_next: torch.Tensor, gamma: float) -> dict[str, float]:
    """The printed numbers of a cost critic and its target on the rows ``data`` (with G_t
    ``g`` and the y's next actions ``a_next``, shape (rows, K, d_a))."""
    n = len(g)
    q = np.concatenate([q_c(data["obs"][s], data["act"][s]).numpy() for s in _chunks(n)])
    y = np.concatenate([td_target(q_c_target, data["cost"][s], data["done"][s],
                                  data["obs_next"][s], a_next[s], gamma).numpy()
                        for s in _chunks(n)])
    free, costly = g == 0.0, g >= COSTLY

    def mean(x):
        return float(x.mean()) if x.size else float("nan")

    return {"rows": n, "Q_c": mean(q), "rows G=0": int(free.sum()), "Q_c G=0": mean(q[free]),
            "rows G>=10": int(costly.sum()), "Q_c G>=10": mean(q[costly]),
            "G G>=10": mean(g[costly]), "Q_c<0": float(np.mean(q < 0)),
            "Q_c-y": mean(q.astype(np.float64) - y)}


def offline(run: str | Path, mode: str = "state", updates: int | None = None,
            tau: float | None = None, seed: int = 0) -> list[dict]:
    """The table rows of one run: one for ``state``, nine (after 0, N/8, ..., N updates) for
    ``continue`` and ``fresh`` (the module docstring)."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}; got {mode!r}")
    if mode == "state" and (updates is not None or tau is not None):
        raise ValueError("updates and tau apply to the continue and fresh modes, not to state")
    updates = DEFAULT_UPDATES if updates is None and mode != "state" else updates
    if updates is not None and (isinstance(updates, bool) or not isinstance(updates, int)
                                or updates < 1):
        raise ValueError(f"updates must be an int >= 1; got {updates!r}")
    if tau is not None and not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must lie in [0, 1]; got {tau!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an int >= 0; got {seed!r}")
    r = load(run)
    cfg, state = r.config, r.state
    tau = cfg.tau if tau is None else float(tau)
    spec = get_task(cfg.task)
    actor = _make_actor(cfg)
    actor.load_state_dict(state["actor"])
    actor.eval()
    with torch.random.fork_rng(devices=[]):     # the initialisation: a fresh critic's seed
        torch.manual_seed(seed)
        q = QEnsemble(spec.obs_dim, spec.act_dim, cfg.hidden_sizes, n_members=1)
    q_target = make_target(q)
    if mode != "fresh":
        q.load_state_dict(state["q_c"])
        q_target.load_state_dict(state["q_c_target"])
    with torch.no_grad():           # y's a'_k: fixed for the whole command (the actor is)
        a_eval = actor.distribution(r.data["obs_next"]).sample(
            NEXT_ACTIONS, torch.Generator().manual_seed(2 * seed + 1)).clamp(-1.0, 1.0)

    def row(k: int) -> dict:
        return {"run": str(run), "mode": mode, "tau": f"{tau:g}", "updates": k,
                **stats(q, q_target, r.data, r.g, a_eval, cfg.gamma)}

    rows = [row(0)]
    if mode == "state":
        return rows
    opt = adam(q.parameters(), cfg.critic_lr, fused=cfg.fused_adam)
    if mode == "continue":
        opt.load_state_dict(state["opt_q_c"])
    r.buffer.rng = np.random.default_rng(seed)              # the minibatches
    gen = torch.Generator().manual_seed(2 * seed)           # the updates' a'
    marks = {j * updates // 8 for j in range(1, 9)}
    for k in range(1, updates + 1):
        b = {key: torch.from_numpy(v) for key, v in r.buffer.sample(cfg.batch_size).items()}
        with torch.no_grad():
            a_next = actor.distribution(b["obs_next"]).sample(1, gen)[:, 0].clamp(-1.0, 1.0)
        training.td_steps([(q, q_target, opt, b["cost"])], b["obs"], b["act"], b["done"],
                          b["obs_next"], a_next, cfg.gamma)
        polyak_update(q_target, q, tau)
        if k in marks:
            rows.append(row(k))
    return rows


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="off-policy run directories with a checkpoint")
    ap.add_argument("--mode", choices=MODES, default="state",
                    help="the checkpoint as it is, or N more TD updates of its cost critic or "
                         "of a fresh one")
    ap.add_argument("--updates", type=int, default=None,
                    help=f"TD updates of continue/fresh (default {DEFAULT_UPDATES})")
    ap.add_argument("--tau", type=float, default=None,
                    help="Polyak rate of the updates (default: the run's)")
    ap.add_argument("--seed", type=int, default=0,
                    help="seed of the minibatches, the sampled actions and a fresh critic")
    args = ap.parse_args(argv)
    if args.mode == "state" and (args.updates is not None or args.tau is not None):
        given = " ".join(f"--{k} {v}" for k, v in (("updates", args.updates), ("tau", args.tau))
                         if v is not None)
        ap.error(f"--updates and --tau apply to --mode continue or fresh, not to --mode state; "
                 f"got {given}")
    if args.updates is not None and args.updates < 1:
        ap.error(f"--updates must be >= 1; got {args.updates}")
    if args.tau is not None and not 0.0 <= args.tau <= 1.0:
        ap.error(f"--tau must lie in [0, 1]; got {args.tau}")
    if args.seed < 0:
        ap.error(f"--seed must be >= 0; got {args.seed}")
    torch.set_num_threads(1)
    rows = []
    for run in args.runs:
        try:
            rows += offline(run, args.mode, args.updates, args.tau, args.seed)
        except ValueError as err:
            ap.error(str(err))
    print(pd.DataFrame(rows).to_string(index=False, float_format=lambda v: f"{v:.2f}"))


if __name__ == "__main__":
    main()
