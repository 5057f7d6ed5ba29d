"""Are a trained agent's critics right about its own policy? Q(s_t, a_t) against the return.

    .venv/bin/python tools/critic_check.py RUN_DIR [RUN_DIR ...] [--episodes 5] [--first 150]
        [--deterministic]

For each run's shipped agent (``agent.pt``, or a live run's checkpoint), roll out
``--episodes`` natural episodes (env seeds 0, 1, ...; actions sampled from pi(.|s) with a
generator seeded by the episode, since the critics are pi's, Eqs. 58-60; ``--deterministic``
takes mu(s), the evaluation's policy, instead), then compare, over
the first ``--first`` steps of each episode, the critics' values of the executed actions,
Q_r(s_t, a_t) and Q_c(s_t, a_t), with the discounted reward and cost that followed in the
episode, G_t = sum_k gamma^k f_{t+k} (Eqs. 58-59's targets, unrolled). The sum stops at the
horizon, so G_t under-estimates the infinite-horizon value by at most gamma^(H - t) of it; with
``--first`` well below the horizon that is small (gamma^150 = 0.22 at gamma = 0.99).

Prints a row per run: mean Q and mean G for reward and cost, and the episodes' cost. A cost
critic whose mean is far below its G_t (or negative: costs are 0 or 1) cannot tell the E-step
when the constraint of Eq. (4) binds.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from safer_lit import envs
from safer_lit.zoo import load_run


def discounted(x: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = x_t + gamma G_{t+1}, G_T = 0."""
    g, out = 0.0, np.empty_like(x, dtype=np.float64)
    for t in range(len(x) - 1, -1, -1):
        g = x[t] + gamma * g
        out[t] = g
    return out


def _episode(agent, env, i: int, deterministic: bool):
    """One episode from ``reset(seed=i)``, actions from a generator seeded by ``i``:
    (observations, executed actions, rewards, costs)."""
    obs, _ = env.reset(seed=i)
    gen = torch.Generator().manual_seed(i)
    o, a, r, c = [], [], [], []
    done = False
    while not done:
        act = np.clip(agent.actor.act(obs, deterministic=deterministic, generator=gen),
                      -1.0, 1.0)                       # what the env executes
        o.append(obs), a.append(act)
        obs, rew, term, trunc, info = env.step(act)
        r.append(rew), c.append(info.get("cost", 0.0))
        done = term or trunc
    return o, a, r, c


def check(run: str, episodes: int, first: int, deterministic: bool = False) -> dict[str, float | str]:
    agent = load_run(run)
    cfg = agent.config
    gamma = cfg.gamma
    q_r, q_c, g_r, g_c, ep_cost = [], [], [], [], []
    env = envs.make_env(cfg.task)       # reset(seed=i) makes each episode reproducible
    try:
        episodes_data = [_episode(agent, env, i, deterministic) for i in range(episodes)]
    finally:
        env.close()
    for o, a, r, c in episodes_data:
        o_t = torch.as_tensor(np.asarray(o), dtype=torch.float32)
        a_t = torch.as_tensor(np.asarray(a), dtype=torch.float32)
        with torch.no_grad():
            q_r.append(agent.q_r(o_t, a_t).numpy()[:first])
            q_c.append(agent.q_c(o_t, a_t).numpy()[:first])
        g_r.append(discounted(np.asarray(r), gamma)[:first])
        g_c.append(discounted(np.asarray(c), gamma)[:first])
        ep_cost.append(float(np.sum(c)))
    cat = np.concatenate
    return {"run": run, "Q_r": cat(q_r).mean(), "G_r": cat(g_r).mean(), "Q_c": cat(q_c).mean(),
            "G_c": cat(g_c).mean(), "min Q_c": cat(q_c).min(), "episode cost": np.mean(ep_cost)}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--first", type=int, default=150, help="steps of each episode compared")
    ap.add_argument("--deterministic", action="store_true", help="roll out mu(s), not pi(.|s)")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.first < 1:
        ap.error(f"--episodes and --first must be >= 1; got {args.episodes} and {args.first}")
    print("| run | Q_r | G_r | Q_c | G_c | min Q_c | episode cost |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for run in args.runs:
        row = check(run, args.episodes, args.first, args.deterministic)
        print("| " + " | ".join([str(row["run"])] + [f"{row[k]:.2f}" for k in list(row)[1:]])
              + " |")


if __name__ == "__main__":
    main()
