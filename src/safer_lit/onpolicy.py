r"""The on-policy baselines of Tables 2 and 5 as one learner: PPOL, SA-PPOL, SA-PPOL(MC), ADV-PPOL (B.2.2).

The update's pieces (Eqs. 69-70, the PID multiplier, target-KL stopping, the
SA-PPOL regulariser, GAE) are in :mod:`safer_lit.ppo`; this module holds the run:
rollouts, the methods as data, the Q critics an on-policy agent lacks, and the
shared run format of :mod:`safer_lit.training` (the same ``config.json``,
``progress.csv``, checkpoints, resume and ``done.json`` as :mod:`safer_lit.offpolicy`).

=================  ===========================================================================
``ppol``           PPO-Lagrangian: clipped PPO (Eq. 69), cost term and PID multiplier (Eq. 70).
``sa-ppol``        Algorithm 4: PPOL plus beta * KL(sg[pi(.|s)] || pi(.|nu_MAD(s))).
``sa-ppol-mc``     Algorithm 4 with the MC attacker in place of MAD (the same regulariser).
``adv-ppol``       Algorithm 5: rollouts by pi o nu_MC; the learner is trained on the
                   perturbed observations, which are what the rollout buffer stores.
=================  ===========================================================================

One **epoch**: reset ``n_envs`` envs and step them in lockstep for
``steps_per_epoch / n_envs`` steps (Table 4 "batch size" is ``steps_per_epoch``),
so one attack call perturbs all envs' states at once; then

1. ``floor(env_steps * q_updates_per_step)`` minus the updates done so far TD
   steps of the Q critics on their replay buffer;
2. the PID multiplier from the epoch's finished episodes' mean cost;
3. for SA-PPOL / SA-PPOL(MC): the perturbed states of the whole batch, once
   (Algorithm 4, line 4), with the MAD / MC attacker;
4. :func:`safer_lit.ppo.ppo_update`.

Decisions (where the paper leaves room)
---------------------------------------
* **The regulariser** is the paper's KL (``regulariser="kl"``):
  $D_{KL}(\mathrm{sg}[\pi_\theta(\cdot|s)]\,\|\,\pi_\theta(\cdot|\tilde s))$, in closed form
  between the two Gaussians, weight beta = 1. The public code's form is an MSE
  between the deterministic actions, ``regulariser="mse"``. For this
  state-independent-sigma actor the KL is that MSE weighted by $1/(2\sigma_j^2)$
  per action dimension, so it presses harder as the policy sharpens
  (:mod:`safer_lit.ppo` has the derivation and a measurement of the stop-gradient).
* **Q critics for an agent that has none.** MC and MR (Algorithm 3) need
  $Q_c$ and $Q_r$ of the attacked policy. Each on-policy run trains, beside its
  value critics, a :class:`~safer_lit.networks.QEnsemble` $Q_r$ of 2 members (min backup)
  and a $Q_c$ of 1, with Polyak targets (Eq. 61), by TD (:func:`safer_lit.training.td_steps`)
  on a replay buffer of the run's own rollouts: the **clean** state, the executed
  (clipped) action, r, c, the clean next state. The backup is **expected SARSA
  with the current policy**: $y = f + \gamma Q'(s', a')$, $a' \sim \pi_\theta(\cdot|s')$ (one
  sample, clipped), the same estimator as the off-policy critics (Eqs. 58-59). So
  the critics estimate $Q^{\pi_\theta}$ of the clean current policy, which is what the
  MC objective $Q_c(s, \mu(\tilde s))$ asks of them, and they lag the policy by the
  replay window. gamma is 0.99, the off-policy agents' value, so MC/MR attack every
  agent of Table 2 with critics of the same horizon. rsrl trains such critics
  too (2 reward nets, 1 cost net, a 100k buffer); it stores cost/5, and this
  module stores the raw cost (the attack's argmax does not change under scaling).
  They serve (a) the MC attacker while training ADV-PPOL and SA-PPOL(MC), and (b)
  ``agent.q_r`` / ``agent.q_c`` for :mod:`safer_lit.evaluate`, so every method is
  evaluated by the same code into the same table.
* **Cumulative training cost** is the sum of the costs of every env step the
  behaviour agent ran, i.e. under attack for ADV-PPOL (Figure 2's x axis).
  **Best reward** is the running maximum of the epoch's mean episode reward,
  the same statistic :func:`safer_lit.plots.training_cost_curves` takes from an
  off-policy run's ``ep_reward``.
* **Epoch boundaries.** Every epoch starts with fresh episodes. When
  ``steps_per_epoch / n_envs`` is a multiple of the horizon (the budgets' and
  Table 4's choice on Ball-Circle: 45,000 = 225 x 200), no episode is cut. A cut
  episode is bootstrapped with $V$ at its last state and left unfinished; its
  steps count in ``cum_cost`` but not in ``ep_reward``/``ep_cost``.
* **ADV-PPOL's values.** The value critics see what the policy saw, $\nu(s)$
  (Algorithm 5). The bootstrap values at a cut and at the end of a rollout are
  taken at the clean state, to spare one attack call per cut.
* **Attack schedule.** Every training-time perturbation uses eps_t of Eq. (67)
  (``attack.start``, ``attack.ramp``), as in the off-policy learner. MC steps use
  ``attack.steps`` (lr ``attack.lr`` = 0.2, Algorithm 3's early stopping); MAD uses
  ``mad_steps`` sign steps (:func:`safer_lit.attacks.mad_attack`).
* **Seeds**: episode e of a run resets its env with :func:`safer_lit.offpolicy.episode_seed`;
  actor sampling and the MAD start use one ``torch.Generator``, PPO minibatches
  the rollout buffer's, the Q critics' minibatches the replay buffer's.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from safer_lit import configs, presets, training
from safer_lit.attacks import AttackConfig, mad_attack, mc_attack
from safer_lit.configs import check_fields, check_nested
from safer_lit.envs import get_task, make_env, TASK_NAMES
from safer_lit.networks import (DiagonalGaussianActor, QEnsemble, ValueCritic, adam, make_target,
                                polyak_update)
from safer_lit.offpolicy import episode_seed
from safer_lit.ppo import PIDLagrangian, PPOConfig, REGULARISERS, make_optimizers, ppo_update
from safer_lit.rollout import RolloutBuffer, act_and_values
from safer_lit.replay import ReplayBuffer
from safer_lit.runs import rng_state, seed_everything, set_rng_state
from safer_lit.training import Agent, replay_state, run_path, td_steps

__all__ = ["OnPolicyConfig", "METHODS", "METHOD_NAMES", "make_config", "OnPolicyLearner",
           "Agent", "train", "load_agent", "run_path", "PROGRESS_COLUMNS", "WALL_COLUMNS"]

METHODS: dict[str, dict[str, str]] = {
    "ppol": {"rollout_attack": "none", "regulariser_attack": "none"},
    "sa-ppol": {"rollout_attack": "none", "regulariser_attack": "mad"},
    "sa-ppol-mc": {"rollout_attack": "none", "regulariser_attack": "mc"},
    "adv-ppol": {"rollout_attack": "mc", "regulariser_attack": "none"},
}
"""Method -> where its attacker enters: the rollouts (ADV-PPOL) or the regulariser (SA-PPOL)."""
METHOD_NAMES: tuple[str, ...] = tuple(METHODS)


@dataclass(frozen=True)
class OnPolicyConfig:
    """Everything that defines one on-policy run. Build it with :func:`make_config`."""

    method: str
    """A key of :data:`METHODS`."""
    task: str
    """A task of :data:`safer_lit.envs.TASKS`."""
    seed: int
    """Seed of the global RNGs, the envs, the actor's sampling generator and the minibatches."""
    # -- schedule -----------------------------------------------------------------
    epochs: int
    """Training epochs (Table 4 "training epoch")."""
    steps_per_epoch: int
    """Env steps collected per epoch over all envs (Table 4 "batch size")."""
    n_envs: int = 10
    """Envs stepped in lockstep (attacks are batched over them); divides ``steps_per_epoch``."""
    horizon: int | None = None
    """Episode length; ``None`` is the task's (Table 4 "rollout length")."""
    # -- networks and the PPO update ---------------------------------------------------
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of the actor and the value critics (B.3.2)."""
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    """The update's hyperparameters (:class:`safer_lit.ppo.PPOConfig`; a dict is converted)."""
    regulariser: str = "kl"
    """SA-PPOL regulariser form, :data:`safer_lit.ppo.REGULARISERS` (``kl``: paper; ``mse``: rsrl)."""
    cost_limit: float = 5.0
    """Episodic cost limit d of the PID multiplier (Table 4)."""
    # -- attacks during training ----------------------------------------------------
    rollout_attack: str = "none"
    """``none`` or ``mc``: the attacker the behaviour policy sees (ADV-PPOL: ``mc``)."""
    regulariser_attack: str = "none"
    """``none``, ``mad`` or ``mc``: the attacker of the SA-PPOL regulariser's s~."""
    attack: AttackConfig = dataclasses.field(default_factory=AttackConfig)
    """The training-time attack: epsilon and its ramp (Eq. 67), MC steps and lr, the same
    :class:`~safer_lit.attacks.AttackConfig` as the off-policy learner's (a dict is converted)."""
    mad_steps: int = 60
    """Steps of the MAD attack of SA-PPOL (public code: 60)."""
    # -- Q critics (for MC / MR) ------------------------------------------------------
    q_hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of Q_r (2 members) and Q_c (1 member)."""
    q_lr: float = 0.001
    """Adam learning rate of the Q critics (the off-policy critics' alpha_c)."""
    q_gamma: float = 0.99
    """Discount of the Q critics (the off-policy agents' gamma, so MC/MR compare like with like)."""
    q_tau: float = 0.005
    """Polyak rate of the Q targets, Eq. (61)."""
    q_buffer_size: int = 100_000
    """Replay capacity of the Q critics (rsrl: 100k)."""
    q_batch_size: int = presets.MINIBATCH_SIZE
    """Minibatch of a Q-critic step (Table 4: 300)."""
    q_updates_per_step: float = 0.02
    """Q-critic TD steps per env step."""
    # -- engineering ----------------------------------------------------------------
    torch_threads: int = 1
    """torch threads during training (fixed, for determinism and a fair share of the cores)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods are {list(METHOD_NAMES)}")
        get_task(self.task)
        check_nested(self, ppo=PPOConfig, attack=AttackConfig)
        check_fields(
            self, counts=("seed", "mad_steps"),
            sizes=("epochs", "steps_per_epoch", "n_envs", "q_buffer_size", "q_batch_size",
                   "torch_threads"), optional_sizes=("horizon",),
            positive=("cost_limit", "q_lr", "q_updates_per_step"), fractions=("q_tau",),
            discounts=("q_gamma",),
            choices={"regulariser": REGULARISERS, "rollout_attack": ("none", "mc"),
                     "regulariser_attack": ("none", "mad", "mc")},
            layers=("hidden_sizes", "q_hidden_sizes"))
        if self.steps_per_epoch % self.n_envs:
            raise ValueError(f"n_envs={self.n_envs} must divide steps_per_epoch={self.steps_per_epoch}")
        if self.steps_per_epoch // self.n_envs < self.horizon_:
            raise ValueError(f"steps_per_epoch / n_envs = {self.steps_per_epoch // self.n_envs} is "
                             f"below the horizon {self.horizon_}: no episode would finish in an "
                             "epoch, and the PID multiplier needs finished episodes")

    @property
    def horizon_(self) -> int:
        return self.horizon if self.horizon is not None else get_task(self.task).horizon

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def make_config(method: str, task: str, seed: int = 0, budget=None,
                overrides: Mapping[str, Any] | None = None, **fields: Any) -> OnPolicyConfig:
    """The config of ``method`` on ``task``: Table 4's left half (``presets.on_policy``, the
    PPO update's per-task values in ``ppo``), the method's row of :data:`METHODS`, the budget's
    on-policy fields (``budget.onpolicy_for(task)``), then ``overrides`` and ``fields``.

    ``overrides`` is keyed by field path (``{"ppo.clip_ratio": 0.1}``); ``fields`` are keyword
    names, a top-level field or a bare name of one nested field (``actor_iters=5``).
    """
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods are {list(METHOD_NAMES)}")
    if not isinstance(task, str) or task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; valid tasks are {list(TASK_NAMES)}")
    if overrides is not None and not isinstance(overrides, Mapping):
        raise TypeError(f"overrides must be a dict of config field paths; got {overrides!r}")
    p, spec = presets.on_policy(task), get_task(task)
    values: dict[str, Any] = {
        "method": method, "task": task, "seed": seed, "epochs": p.epochs,
        "steps_per_epoch": p.batch_size, "cost_limit": spec.cost_limit,
        "attack.epsilon": spec.epsilon, "ppo.actor_iters": p.actor_steps,
        "ppo.minibatch_size": p.minibatch_size, "ppo.actor_lr": p.actor_lr,
        "ppo.critic_lr": p.critic_lr}
    budget_fields = budget.onpolicy_for(task) if budget is not None else {}
    return configs.build(OnPolicyConfig, configs.merge(
        OnPolicyConfig, values, METHODS[method], budget_fields, overrides or {}, fields))


PROGRESS_COLUMNS: tuple[str, ...] = (
    "epoch", "env_steps", "episodes", "ep_reward", "ep_cost", "cum_cost", "best_reward",
    "epsilon", "multiplier", "approx_kl", "approx_kl_final", "actor_iters", "stopped_early",
    "loss_actor", "loss_ppol", "surrogate_r", "surrogate_c", "regulariser", "clip_frac",
    "entropy", "loss_v_r", "loss_v_c", "q_updates", "loss_q_r", "loss_q_c", "wall_time",
    "steps_per_s")
"""Columns of an on-policy ``progress.csv``, one row per epoch."""
WALL_COLUMNS: tuple[str, ...] = ("wall_time", "steps_per_s")
"""The columns that depend on the machine's speed (ignored by the determinism tests)."""

_PPO_KEYS = ("approx_kl", "approx_kl_final", "actor_iters", "stopped_early", "loss_actor",
             "loss_ppol", "surrogate_r", "surrogate_c", "regulariser", "clip_frac", "entropy",
             "loss_v_r", "loss_v_c")


class OnPolicyLearner:
    """The networks, buffers, optimizers, PID multiplier and counters of one run, and its epoch."""

    def __init__(self, config: OnPolicyConfig):
        if not isinstance(config, OnPolicyConfig):
            raise TypeError(f"config must be an OnPolicyConfig; got {type(config).__name__}")
        self.config = c = config
        spec = get_task(c.task)
        seed_everything(c.seed)
        self.envs = [make_env(c.task, seed=c.seed, horizon=c.horizon_) for _ in range(c.n_envs)]
        self.gen = torch.Generator().manual_seed(c.seed)
        self.actor = DiagonalGaussianActor(spec.obs_dim, spec.act_dim, c.hidden_sizes)
        self.critic = ValueCritic(spec.obs_dim, c.hidden_sizes)
        self.optimizers = make_optimizers(self.actor, self.critic, c.ppo)
        self.pid = PIDLagrangian.from_config(c.ppo, c.cost_limit)
        self.buffer = RolloutBuffer.from_config(c.ppo, spec.obs_dim, spec.act_dim,
                                                c.steps_per_epoch // c.n_envs, c.n_envs, seed=c.seed)
        self.clean_obs = np.zeros_like(self.buffer.obs)
        """The true states of the last rollout (the buffer's ``obs`` is what the policy saw)."""
        self.q_r = QEnsemble(spec.obs_dim, spec.act_dim, c.q_hidden_sizes, n_members=2)
        self.q_c = QEnsemble(spec.obs_dim, spec.act_dim, c.q_hidden_sizes, n_members=1)
        self.q_r_target, self.q_c_target = make_target(self.q_r), make_target(self.q_c)
        self.opt_q_r = adam(self.q_r.parameters(), c.q_lr)
        self.opt_q_c = adam(self.q_c.parameters(), c.q_lr)
        self.replay = ReplayBuffer(spec.obs_dim, spec.act_dim, c.q_buffer_size, seed=c.seed)
        self.epoch = self.env_steps = self.episodes = self.q_updates = 0
        self.cum_cost = 0.0
        self.best_reward = -math.inf

    # -- attacks ------------------------------------------------------------------
    def _mc(self, obs: torch.Tensor, epsilon: float) -> torch.Tensor:
        c = self.config
        if epsilon == 0.0 or c.attack.steps == 0:
            return obs.clone()
        return mc_attack(obs, self.actor, self.q_c, epsilon=epsilon, steps=c.attack.steps,
                         lr=c.attack.lr)

    def _regulariser_states(self, obs: torch.Tensor, epsilon: float) -> torch.Tensor | None:
        """s~ of Algorithm 4, line 4, for the whole batch (``None`` for PPOL and ADV-PPOL)."""
        c = self.config
        if c.regulariser_attack == "none":
            return None
        if c.regulariser_attack == "mc":
            return self._mc(obs, epsilon)
        if epsilon == 0.0 or c.mad_steps == 0:
            return obs.clone()
        return mad_attack(obs, self.actor, epsilon=epsilon, steps=c.mad_steps, generator=self.gen)

    # -- rollouts -------------------------------------------------------------------
    def _reset(self, i: int) -> np.ndarray:
        obs, _ = self.envs[i].reset(seed=episode_seed(self.config.seed, self.episodes))
        self.episodes += 1
        return obs

    def collect(self, epsilon: float) -> tuple[list[float], list[float]]:
        """One epoch's rollouts into :attr:`buffer` (and the Q replay); the finished episodes'
        rewards and costs. ADV-PPOL acts on, and stores, nu_MC(s) (Algorithm 5, line 3)."""
        c = self.config
        E = c.n_envs
        self.buffer.reset()
        obs = np.stack([self._reset(i) for i in range(E)])
        ep_r, ep_c = np.zeros(E), np.zeros(E)
        rewards, costs = [], []
        for t in range(self.buffer.steps):
            s = torch.as_tensor(obs, dtype=torch.float32)
            seen = self._mc(s, epsilon) if c.rollout_attack == "mc" else s
            out = act_and_values(self.actor, self.critic, seen, self.gen)
            action = np.clip(out["action"], -1.0, 1.0).astype(np.float64)
            obs_next = np.empty_like(obs)
            r, cost = np.zeros(E), np.zeros(E)
            term, trunc = np.zeros(E, bool), np.zeros(E, bool)
            for i, env in enumerate(self.envs):
                obs_next[i], r[i], term[i], trunc[i], info = env.step(action[i])
                cost[i] = float(info.get("cost", 0.0))
            self.replay.add(obs, action, r, cost, obs_next, term, trunc)
            final = {}
            if (trunc & ~term).any():
                final["final_v_r"], final["final_v_c"] = self.critic.values(obs_next)
            self.buffer.store(seen.numpy(), out["action"], out["logp"], r, cost, out["v_r"],
                              out["v_c"], term, trunc, **final)
            self.clean_obs[t] = obs
            self.env_steps += E
            self.cum_cost += float(cost.sum())
            ep_r += r
            ep_c += cost
            obs = obs_next
            for i in np.flatnonzero(term | trunc):
                rewards.append(float(ep_r[i]))
                costs.append(float(ep_c[i]))
                ep_r[i] = ep_c[i] = 0.0
                obs[i] = self._reset(i)
        last_v_r, last_v_c = self.critic.values(obs)
        self.buffer.finish(last_v_r, last_v_c)
        return rewards, costs

    # -- Q critics ------------------------------------------------------------------
    def update_critics(self, n: int) -> dict[str, float]:
        """``n`` TD steps of Q_r and Q_c (expected SARSA with the current policy, module docstring)."""
        c = self.config
        losses: dict[str, list[float]] = {"loss_q_r": [], "loss_q_c": []}
        for _ in range(n):
            b = {k: torch.from_numpy(v) for k, v in self.replay.sample(c.q_batch_size).items()}
            with torch.no_grad():
                a_next = self.actor.distribution(b["obs_next"]).sample(1, self.gen)[:, 0]
            a_next = a_next.clamp(-1.0, 1.0)
            loss_q_r, loss_q_c = td_steps(
                [(self.q_r, self.q_r_target, self.opt_q_r, b["reward"]),
                 (self.q_c, self.q_c_target, self.opt_q_c, b["cost"])],
                b["obs"], b["act"], b["done"], b["obs_next"], a_next, c.q_gamma)
            losses["loss_q_r"].append(loss_q_r)
            losses["loss_q_c"].append(loss_q_c)
            polyak_update(self.q_r_target, self.q_r, c.q_tau)
            polyak_update(self.q_c_target, self.q_c, c.q_tau)
            self.q_updates += 1
        return {k: float(np.mean(v)) if v else math.nan for k, v in losses.items()}

    # -- one epoch ------------------------------------------------------------------
    def run_epoch(self) -> dict[str, Any]:
        c = self.config
        t0 = time.perf_counter()
        epsilon = c.attack.epsilon_at(self.epoch + 1)
        steps_before = self.env_steps
        rewards, costs = self.collect(epsilon)
        due = int(math.floor(self.env_steps * c.q_updates_per_step)) - self.q_updates
        q_stats = self.update_critics(max(due, 0))
        lam = self.pid.update(costs)
        batch = self.buffer.get()
        perturbed = self._regulariser_states(batch["obs"], epsilon)
        stats = ppo_update(self.actor, self.critic, self.optimizers, batch, lam, c.ppo,
                           perturbed_obs=perturbed, regulariser=c.regulariser,
                           generator=self.buffer.generator)
        self.epoch += 1
        ep_reward = float(np.mean(rewards))
        self.best_reward = max(self.best_reward, ep_reward)
        wall = time.perf_counter() - t0
        row = {"epoch": self.epoch, "env_steps": self.env_steps, "episodes": self.episodes,
               "ep_reward": ep_reward, "ep_cost": float(np.mean(costs)), "cum_cost": self.cum_cost,
               "best_reward": self.best_reward, "epsilon": epsilon, "multiplier": lam}
        row.update({k: stats[k] for k in _PPO_KEYS})
        row.update(q_updates=self.q_updates, **q_stats)
        row["wall_time"] = wall
        row["steps_per_s"] = (self.env_steps - steps_before) / wall
        return row

    # -- checkpoints --------------------------------------------------------------
    _MODULES = ("actor", "critic", "q_r", "q_c", "q_r_target", "q_c_target", "opt_q_r", "opt_q_c",
                "pid")

    def state_dict(self) -> dict[str, Any]:
        state = {name: getattr(self, name).state_dict() for name in self._MODULES}
        state.update(
            optimizers={k: opt.state_dict() for k, opt in self.optimizers.items()},
            rollout=self.buffer.state_dict(), replay=replay_state(self.replay), rng=rng_state(),
            generator=self.gen.get_state(),
            counters={"epoch": self.epoch, "env_steps": self.env_steps, "episodes": self.episodes,
                      "q_updates": self.q_updates, "cum_cost": self.cum_cost,
                      "best_reward": self.best_reward})
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in self._MODULES:
            getattr(self, name).load_state_dict(state[name])
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
        self.buffer.load_state_dict(state["rollout"])
        self.replay.load_state_dict(state["replay"])
        set_rng_state(state["rng"])
        self.gen.set_state(state["generator"])
        k = state["counters"]
        self.epoch, self.env_steps = int(k["epoch"]), int(k["env_steps"])
        self.episodes, self.q_updates = int(k["episodes"]), int(k["q_updates"])
        self.cum_cost, self.best_reward = float(k["cum_cost"]), float(k["best_reward"])

    def counters(self) -> dict[str, Any]:
        """The numbers ``done.json`` records besides epochs, env steps and wall time."""
        return {"q_updates": self.q_updates, "cum_cost": self.cum_cost,
                "best_reward": self.best_reward}

    def agent(self, summary: dict[str, Any] | None = None) -> Agent:
        return Agent(self.actor, self.q_r, self.q_c, self.config, summary or {})

    def close(self) -> None:
        for env in self.envs:
            env.close()


# -----------------------------------------------------------------------------
# Entry points
# -----------------------------------------------------------------------------

def train(config: OnPolicyConfig, run_dir: str | Path, *, stop_after: int | None = None,
          on_epoch: Callable[[dict[str, Any]], None] | None = None, progress_desc: str | None = None
          ) -> Agent | None:
    """Train (or resume, or just load) the on-policy run of ``config`` in ``run_dir``.

    The run machinery is :func:`safer_lit.training.train`, shared with
    :func:`safer_lit.offpolicy.train` (same arguments, same files); ``progress.csv``
    has :data:`PROGRESS_COLUMNS`.
    """
    if not isinstance(config, OnPolicyConfig):
        raise TypeError(f"config must be an OnPolicyConfig; got {type(config).__name__}")
    return training.train(config, run_dir, OnPolicyLearner, load_agent, stop_after=stop_after,
                          on_epoch=on_epoch, progress_desc=progress_desc)


def load_agent(run_dir: str | Path) -> Agent:
    """The agent (actor, Q_r, Q_c) of the last checkpoint in ``run_dir``, in eval mode."""
    return training.load_agent(run_dir, OnPolicyConfig, _make_actor, lambda c: c.q_hidden_sizes)


def _make_actor(config: OnPolicyConfig) -> DiagonalGaussianActor:
    spec = get_task(config.task)
    return DiagonalGaussianActor(spec.obs_dim, spec.act_dim, config.hidden_sizes)
