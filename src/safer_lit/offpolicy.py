r"""One off-policy learner for every off-policy method of the paper: SAFER (Algorithm 2),
CVPO-vanilla (Algorithm 6) and its variants (Appendix B.2.3), and the ablations (Table 3).

The methods differ only in *where* an observation attack enters the loop, so one
learner configured by data covers them all (:data:`METHODS`):

=====================  =========================================================
``cvpo-vanilla``       Algorithm 6: benign rollouts, E-step (Eqs. 4-6), vanilla M-step (Eq. 7).
``cvpo-random``        CVPO, but the rollouts see uniform noise in the epsilon-ball (B.2.3),
                       and the noisy observation is what is stored.
``adv-cvpo``           CVPO, with the MC attacker in the rollouts: Algorithm 6 line 3 becomes
                       D = D u {(nu(s), a, s', r, c)}, a ~ pi(.|nu(s)) (B.2.3, Fig. 3b).
``adv-em-cvpo``        CVPO on benign data, but each sampled minibatch is attacked before
                       the update: line 5 becomes {(nu(s_n), a_n, s_n+1, r_n, c_n)} (Fig. 3c).
``safer``              Algorithm 2: benign rollouts and critics; robust M-step (Eqs. 8, 62-66)
                       with nu_MC(s_n) computed once per update (line 17).
``safer-without-vm``   SAFER without the vanilla M-step (Table 3).
``safer-without-kl``   SAFER without the adversarial KL constraint of Eq. (8).
``safer-without-mle``  SAFER without the adversarial MLE term of Eq. (8).
=====================  =========================================================

One **update** (the body of Algorithm 2's loop, lines 4-22):

1. sample N transitions (line 4); ADV-EM-CVPO attacks their states here;
2. one Adam step on each critic, Eqs. (58)-(60), with one next action a' ~ pi(.|s');
3. E-step: K actions per state from pi_theta_i, the *target* critics at the N x K
   particles (under ``torch.inference_mode``), one :func:`safer_lit.estep.solve_dual`
   warm-started from the previous update's (eta, lam), q* of Eq. (5);
4. M-step: :class:`safer_lit.mstep.MStep` (M iterations), with nu_MC(s_n) for SAFER;
5. Polyak averaging of the target critics, Eq. (61); pi_theta_i <- pi_theta (line 22) when
   ``anchor`` says so (by default at the end of the epoch, below).

One **epoch** collects ``episodes_per_epoch`` episodes (line 3) and then runs
``floor(env_steps * updates_per_step)`` minus the updates done so far.

Decisions (where the paper leaves room)
---------------------------------------
What was measured behind each is in ``docs/offpolicy_findings.md``; the readings of the
public code in ``docs/public_code.md``.

* **Table 4's "batch size"** is the replay capacity; N = 300 (``safer_lit.presets``).
* **Updates per env step** is an explicit field, ``updates_per_step`` (FSRL: 0.2; rsrl's
  off-policy base implies about 0.03). The E-step's particle evaluation and the training
  attack dominate an update, so this ratio sets the wall time; budgets may lower it.
* **pi_theta_i** follows the actor as ``anchor`` says: once per epoch (the default, for every
  method, so the CVPO controls share SAFER's), before every update, or by Polyak averaging.
* **The actor's Adam lives for the whole run** (``actor_optimizer="persistent"``;
  ``"per_update"`` gives each M-step a fresh Adam, which blew the policy's std up when
  trained from scratch).
* **Training-time attack strength** (``attack.steps``) may be lower than the evaluation
  attack's 200 steps: an engineering choice for CPU time, recorded in the config of every
  run. The lr is the paper's 0.2 and the ascent stops early on Algorithm 3's tolerances.
* **Attack schedule**: every training-time perturbation (SAFER's nu_MC, the noise of
  CVPO-random, the MC of ADV-CVPO and ADV-EM-CVPO) uses eps_t of Eq. (67).
* **The M-step fits the raw Gaussian samples** (``mle_on_executed=False``), as Eqs. (5)
  and (7) are written; fitting the clipped particles collapsed the covariance.
* **Critics see executed actions.** The Gaussian's samples are not squashed
  (``safer_lit.networks``) and the env clips them to [-1, 1], so Q(s, a) = Q(s, clip(a))
  exactly. The buffer stores the clipped action, and the critics are evaluated at clipped
  a' (Eqs. 58-59) and clipped E-step particles, while the M-step's likelihood uses the
  unclipped particles. Without it the critics extrapolate to actions the env never runs.
* **gamma** = 0.99 (the off-policy half of Table 4 gives none; 0.99 is CVPO's public
  default and FSRL's). kappa is :func:`safer_lit.envs.cost_threshold`.
* **Seeds**: episode e of a run resets its env with seed ``seed * 1_000_003 + e``, so a
  resumed run needs no env RNG state; evaluation uses disjoint seeds (``safer_lit.evaluate``).
  Actor sampling uses a dedicated ``torch.Generator``, minibatches the buffer's own generator.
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
from safer_lit.attacks import AttackConfig, mc_attack, random_attack
from safer_lit.configs import ADOPTED, check_fields, check_nested
from safer_lit.envs import cost_threshold, get_task, make_env, TASK_NAMES
from safer_lit.estep import solve_dual
from safer_lit.mstep import MStep, MStepConfig
from safer_lit.networks import (GaussianActor, QEnsemble, adam, check_max_std, make_target,
                                polyak_update)
from safer_lit.replay import ReplayBuffer
from safer_lit.runs import rng_state, seed_everything, set_rng_state
from safer_lit.training import Agent, replay_state, run_path, td_steps

__all__ = ["OffPolicyConfig", "METHODS", "METHOD_NAMES", "COLLECT_NOISE", "REPLAY_ATTACK",
           "ACTOR_OPTIMIZERS", "ACTOR_TRUNKS", "ANCHORS",
           "make_config", "OffPolicyLearner", "Agent", "train", "load_agent", "load_learner",
           "run_path", "episode_seed", "PROGRESS_COLUMNS", "WALL_COLUMNS"]

COLLECT_NOISE: tuple[str, ...] = ("none", "random", "mc")
"""What the behaviour policy sees in rollouts: the state, uniform noise, or nu_MC(s)."""
REPLAY_ATTACK: tuple[str, ...] = ("none", "mc")
"""What happens to a sampled minibatch's states before the update (ADV-EM-CVPO: ``mc``)."""
ACTOR_OPTIMIZERS: tuple[str, ...] = ("persistent", "per_update")
"""Lifetime of the actor's Adam: one M-step (M iterations) or the whole run."""
ACTOR_TRUNKS: tuple[str, ...] = ("shared", "separate")
"""Whether the actor's mean and Cholesky heads share one trunk."""
ANCHORS: tuple[str, ...] = ("update", "epoch", "polyak")
r"""When $\pi_{\theta_i}$ (the E-step's sampler and every M-step trust region's reference)
follows the actor: before every update, at the end of every epoch, or by Polyak averaging."""


@dataclass(frozen=True)
class OffPolicyConfig:
    """Everything that defines one off-policy run. Build it with :func:`make_config`.

    The M-step's hyperparameters are the nested ``mstep`` (:class:`~safer_lit.mstep.MStepConfig`),
    the training-time attack the nested ``attack`` (:class:`~safer_lit.attacks.AttackConfig`);
    fields are set by path, ``mstep.xi_adv`` or ``attack.steps`` (:mod:`safer_lit.configs`).
    """

    method: str
    """A key of :data:`METHODS`; recorded for the logs (the behaviour is set by the fields below)."""
    task: str
    """A task of :data:`safer_lit.envs.TASKS`."""
    seed: int
    """Seed of the global RNGs, the env, the replay sampling and the actor's sampling generator."""
    # -- schedule -----------------------------------------------------------------
    epochs: int
    """Training epochs (Table 4 "training epoch")."""
    episodes_per_epoch: int = presets.EPISODES_PER_EPOCH
    """Rollouts B per epoch, Algorithm 2 line 3 (not in Table 4; see ``safer_lit.presets``)."""
    horizon: int | None = None
    """Episode length; ``None`` is the task's (Table 4 "rollout length")."""
    updates_per_step: float = 0.2
    """Gradient updates per env step (FSRL: 0.2; rsrl: ~0.03). Sets the wall time."""
    update_after: int = 1000
    """Env steps collected before the first update (the buffer must hold a few minibatches)."""
    # -- sizes --------------------------------------------------------------------
    buffer_size: int = 50_000
    """Replay capacity |D| (Table 4 "batch size", read as the buffer size)."""
    batch_size: int = presets.MINIBATCH_SIZE
    """Minibatch N, Algorithm 2 line 4."""
    particles: int = 32
    """K actions per state in the E-step (Table 4 "particle size")."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layers of the actor and of every critic (B.3.2: (256, 256))."""
    # -- critics ------------------------------------------------------------------
    gamma: float = 0.99
    """Discount factor of Eqs. (58)-(59) and of the threshold conversion."""
    tau: float = 0.005
    """Polyak rate of Eq. (61), tau = 1 - rho (rho = 0.995)."""
    critic_lr: float = 0.001
    """alpha_c of Eq. (60) (Table 4)."""
    cost_limit: float = 5.0
    """Episodic cost limit kappa_H (Table 4); kappa for Q_c by ``cost_threshold``."""
    # -- E-step -------------------------------------------------------------------
    delta: float = 0.05
    """E-step KL bound delta of Eq. (4) (Table 4)."""
    anchor: str = ADOPTED["anchor"]
    r""":data:`ANCHORS`, the life of $\pi_{\theta_i}$; default ``"epoch"``. ``"epoch"``: copied
    at the end of each epoch, so the E-step samples from the epoch's snapshot and the trust
    regions hold for the epoch (rsrl's ``RobustCVPO``; Algorithm 2's loop, which rolls out and
    advances eps_t, read as one epoch). ``"update"``: copied from the actor before each update
    (line 22 read per update; FSRL). ``"polyak"``: averaged after each update with rate
    ``anchor_tau`` (cvpo-safe-rl). ``docs/public_code.md``. The default is the SAFER
    diagnosis's choice (:data:`safer_lit.configs.ADOPTED`): under a per-update anchor the
    adversarial terms widened SAFER's policy update by update; it applies to every method, so
    each CVPO control shares it."""
    anchor_tau: float = 0.005
    r"""Polyak rate of $\pi_{\theta_i}$ under ``anchor="polyak"`` (the critics' rate, as in the
    public code)."""
    # -- M-step -------------------------------------------------------------------
    mstep: MStepConfig = dataclasses.field(default_factory=MStepConfig)
    """The M-step, Eq. (7) or Eqs. (8), (62)-(66): its switches (CVPO, SAFER or a Table 3
    ablation), iterations M, bounds xi / xi_cov / xi-tilde, multipliers (a dict is converted)."""
    adversarial_before_attack: bool = True
    """Whether the adversarial terms of Eq. (8) run in the epochs before the attack starts
    (t <= T_s of Eq. 67, where eps_t = 0 and nu(s) = s). ``False``: those updates are CVPO's
    Eq. (7), as in the public precursor, which makes no adversarial data before T_s."""
    actor_trunk: str = "shared"
    """:data:`ACTOR_TRUNKS`: one ReLU trunk under the mean and Cholesky heads (``"shared"``)
    or one trunk each (``"separate"``, ``networks.GaussianActor(shared_trunk=False)``)."""
    max_policy_std: float | None = None
    """Bound on the entries of the actor's Cholesky factor (``networks.GaussianActor``,
    ``max_std``); ``None`` (default) leaves the covariance unbounded, as in the paper and the
    public CVPO code. An option, not the paper (``docs/offpolicy_findings.md``)."""
    actor_lr: float = 0.002
    """alpha_theta of Eq. (66) (Table 4)."""
    mle_on_executed: bool = False
    """Fit the M-step to the executed (clipped to [-1, 1]) particles instead of the raw
    Gaussian samples (Eqs. 5, 7 as written fit the samples; the module docstring)."""
    actor_optimizer: str = "persistent"
    """:data:`ACTOR_OPTIMIZERS`: one Adam for the whole run (``persistent``) or a fresh one for
    every M-step (``per_update``); see the module docstring."""
    # -- attacks during training ----------------------------------------------------
    attack: AttackConfig = dataclasses.field(default_factory=AttackConfig)
    """The training-time attack: epsilon and its ramp (Eq. 67), MC steps and lr (a dict is
    converted). Every training-time perturbation uses it: SAFER's nu_MC, the rollouts of
    CVPO-random and ADV-CVPO, ADV-EM-CVPO's minibatches."""
    collect_noise: str = "none"
    """:data:`COLLECT_NOISE`: what the behaviour policy observes during rollouts."""
    replay_attack: str = "none"
    """:data:`REPLAY_ATTACK`: attack on the sampled minibatch states (ADV-EM-CVPO)."""
    # -- engineering ----------------------------------------------------------------
    torch_threads: int = 1
    """torch threads during training (fixed, for determinism and a fair share of the cores)."""
    fused_adam: bool = ADOPTED["fused_adam"]
    """The actor's and critics' Adam as ``fused`` kernels (``networks.adam``) instead of the
    ``foreach`` step; default ``True`` (:data:`safer_lit.configs.ADOPTED`): faster, and it
    rounds differently, so ``False`` is what the runs before it used (``BENCHMARKS.md``)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods are {list(METHOD_NAMES)}")
        get_task(self.task)
        check_nested(self, mstep=MStepConfig, attack=AttackConfig)
        check_fields(
            self, counts=("seed", "update_after"),
            sizes=("epochs", "episodes_per_epoch", "buffer_size", "batch_size", "particles",
                   "torch_threads"), optional_sizes=("horizon",),
            positive=("critic_lr", "actor_lr", "delta", "cost_limit", "updates_per_step"),
            fractions=("tau", "anchor_tau"), discounts=("gamma",),
            choices={"collect_noise": COLLECT_NOISE, "replay_attack": REPLAY_ATTACK,
                     "actor_optimizer": ACTOR_OPTIMIZERS, "actor_trunk": ACTOR_TRUNKS,
                     "anchor": ANCHORS},
            flags=("mle_on_executed", "adversarial_before_attack", "fused_adam"),
            layers=("hidden_sizes",))
        check_max_std(self.max_policy_std, name="max_policy_std")

    @property
    def horizon_(self) -> int:
        return self.horizon if self.horizon is not None else get_task(self.task).horizon

    @property
    def kappa(self) -> float:
        """Q_c threshold of the E-step, Appendix B.1."""
        return cost_threshold(self.cost_limit, self.gamma, self.horizon_)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


_SAFER = {"mstep.adversarial_mle": True, "mstep.adversarial_kl": True}
METHODS: dict[str, dict[str, Any]] = {
    "cvpo-vanilla": {},
    "cvpo-random": {"collect_noise": "random"},
    "adv-cvpo": {"collect_noise": "mc"},
    "adv-em-cvpo": {"replay_attack": "mc"},
    "safer": _SAFER,
    "safer-without-vm": {**_SAFER, "mstep.vanilla_step": False},
    "safer-without-kl": {**_SAFER, "mstep.adversarial_kl": False},
    "safer-without-mle": {**_SAFER, "mstep.adversarial_mle": False},
}
"""Method name -> the :class:`OffPolicyConfig` fields (by path) it changes from CVPO-vanilla."""
METHOD_NAMES: tuple[str, ...] = tuple(METHODS)


def make_config(method: str, task: str, seed: int = 0, budget=None,
                overrides: Mapping[str, Any] | None = None, **fields: Any) -> OffPolicyConfig:
    """The config of ``method`` on ``task``: Table 4 (``safer_lit.presets``), then the
    method's row of :data:`METHODS`, then the budget's off-policy fields
    (``budget.offpolicy_for(task)``), then ``overrides`` and ``fields``.

    ``overrides`` is keyed by field path (``{"mstep.xi_adv": 0.03}``); ``fields`` are keyword
    names, a top-level field or a bare name of one nested field (``xi_adv=0.03``).
    """
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods are {list(METHOD_NAMES)}")
    if not isinstance(task, str) or task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; valid tasks are {list(TASK_NAMES)}")
    if overrides is not None and not isinstance(overrides, Mapping):
        raise TypeError(f"overrides must be a dict of config field paths; got {overrides!r}")
    p, spec = presets.off_policy(task), get_task(task)
    values: dict[str, Any] = {
        "method": method, "task": task, "seed": seed, "epochs": p.epochs,
        "buffer_size": p.buffer_size, "batch_size": p.batch_size, "particles": p.particles,
        "mstep.iterations": p.mstep_iterations, "delta": p.delta, "mstep.xi": p.xi,
        "mstep.xi_adv": p.xi_adv, "actor_lr": p.actor_lr, "critic_lr": p.critic_lr,
        "cost_limit": spec.cost_limit, "attack.epsilon": spec.epsilon}
    budget_fields = budget.offpolicy_for(task) if budget is not None else {}
    return configs.build(OffPolicyConfig, configs.merge(
        OffPolicyConfig, values, METHODS[method], budget_fields, overrides or {}, fields))


def episode_seed(seed: int, episode: int) -> int:
    """Env seed of training episode ``episode`` of a run with ``seed``."""
    return int(seed) * 1_000_003 + int(episode)


PROGRESS_COLUMNS: tuple[str, ...] = (
    "epoch", "env_steps", "updates", "episodes", "ep_reward", "ep_cost", "cum_cost", "epsilon",
    "loss_q_r", "loss_q_c", "q_r", "q_c", "eta", "lam", "estep_infeasible", "estep_cost",
    "mstep_kl", "mstep_kl_adv", "policy_std", "beta_mean", "beta_cov", "beta_tilde", "wall_time",
    "steps_per_s")
"""Columns of ``progress.csv``, one row per epoch."""
WALL_COLUMNS: tuple[str, ...] = ("wall_time", "steps_per_s")
"""The columns that depend on the machine's speed (ignored by the determinism tests)."""


class OffPolicyLearner:
    """The networks, buffer, optimizers and counters of one run, and its epoch loop."""

    def __init__(self, config: OffPolicyConfig):
        if not isinstance(config, OffPolicyConfig):
            raise TypeError(f"config must be an OffPolicyConfig; got {type(config).__name__}")
        self.config = c = config
        spec = get_task(c.task)
        seed_everything(c.seed)
        self.env = make_env(c.task, seed=c.seed, horizon=c.horizon_)
        self.gen = torch.Generator().manual_seed(c.seed)
        self.actor = _make_actor(c)
        self.actor_old = make_target(self.actor)
        self.q_r = QEnsemble(spec.obs_dim, spec.act_dim, c.hidden_sizes, n_members=2)
        self.q_c = QEnsemble(spec.obs_dim, spec.act_dim, c.hidden_sizes, n_members=1)
        self.q_r_target, self.q_c_target = make_target(self.q_r), make_target(self.q_c)
        self.opt_actor = adam(self.actor.parameters(), c.actor_lr, fused=c.fused_adam)
        self.opt_q_r = adam(self.q_r.parameters(), c.critic_lr, fused=c.fused_adam)
        self.opt_q_c = adam(self.q_c.parameters(), c.critic_lr, fused=c.fused_adam)
        self.mstep = MStep(c.mstep)
        self.buffer = ReplayBuffer(spec.obs_dim, spec.act_dim, c.buffer_size, seed=c.seed)
        self.kappa = c.kappa
        self.warm: tuple[float, float] | None = None
        self.epoch = self.env_steps = self.episodes = self.updates = 0
        self.cum_cost = 0.0

    # -- attacks ------------------------------------------------------------------
    def _mc(self, obs: torch.Tensor, epsilon: float) -> torch.Tensor:
        c = self.config
        if epsilon == 0.0 or c.attack.steps == 0:
            return obs.clone()
        return mc_attack(obs, self.actor, self.q_c, epsilon=epsilon, steps=c.attack.steps,
                         lr=c.attack.lr)

    # -- rollouts (Algorithm 2, line 3) -------------------------------------------------
    def collect(self, epsilon: float) -> tuple[list[float], list[float]]:
        c = self.config
        rewards, costs = [], []
        for _ in range(c.episodes_per_epoch):
            obs, _ = self.env.reset(seed=episode_seed(c.seed, self.episodes))
            ep_r = ep_c = 0.0
            while True:
                s = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
                if c.collect_noise == "random" and epsilon > 0:
                    s = random_attack(s, epsilon=epsilon, generator=self.gen)
                elif c.collect_noise == "mc":
                    s = self._mc(s, epsilon)
                a = self.actor.sample_one(s, self.gen).clamp(-1.0, 1.0)
                action = a.numpy().astype(np.float64)
                obs_next, r, terminated, truncated, info = self.env.step(action)
                cost = float(info.get("cost", 0.0))
                stored = s[0].numpy() if c.collect_noise != "none" else obs
                self.buffer.add(stored, action, float(r), cost, obs_next, terminated, truncated)
                ep_r += float(r)
                ep_c += cost
                self.env_steps += 1
                obs = obs_next
                if terminated or truncated:
                    break
            self.episodes += 1
            self.cum_cost += ep_c
            rewards.append(ep_r)
            costs.append(ep_c)
        return rewards, costs

    # -- one update (Algorithm 2, lines 4-22) ------------------------------------------
    # The phases run in this order in :meth:`update` (the order of the actor generator's
    # draws); ``benchmarks/update.py`` times them one by one.
    def sample_batch(self, epsilon: float) -> dict[str, torch.Tensor]:
        """Line 4: N transitions as tensors; ADV-EM-CVPO attacks their states here (Fig. 3c)."""
        b = {k: torch.from_numpy(v) for k, v in self.buffer.sample(self.config.batch_size).items()}
        if self.config.replay_attack == "mc":
            b["obs"] = self._mc(b["obs"], epsilon)
        return b

    def critic_step(self, b: dict[str, torch.Tensor]) -> dict[str, float]:
        """One Adam step on each critic, Eqs. (58)-(60), with one a' ~ pi(.|s') per state."""
        c = self.config
        with torch.no_grad():
            a_next = self.actor.distribution(b["obs_next"]).sample(1, self.gen)[:, 0].clamp(-1.0, 1.0)
        loss_q_r, loss_q_c = td_steps(
            [(self.q_r, self.q_r_target, self.opt_q_r, b["reward"]),
             (self.q_c, self.q_c_target, self.opt_q_c, b["cost"])],
            b["obs"], b["act"], b["done"], b["obs_next"], a_next, c.gamma)
        return {"loss_q_r": loss_q_r, "loss_q_c": loss_q_c}

    def e_step(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, Any, dict[str, float]]:
        """Eqs. (4)-(6) on the target critics, after pi_theta_i <- pi_theta (line 22):
        ``(particles, executed particles, solution, diagnostics)``."""
        c = self.config
        if c.anchor == "update":
            self.actor_old.load_state_dict(self.actor.state_dict())
        with torch.no_grad():       # = actor_old.sample(obs, K, gen), keeping the distribution
            old = self.actor_old.distribution(obs)
            particles = old.sample(c.particles, self.gen)                    # (N, K, d_a)
        executed = particles.clamp(-1.0, 1.0)                                # what the env does
        # marginal std sqrt(diag(L L^T)): the widening that broke SAFER is seen here
        std = float(old.stddev.median())
        with torch.inference_mode():
            q_r = self.q_r_target(obs, executed).double().numpy()
            q_c = self.q_c_target(obs, executed).double().numpy()
        sol = solve_dual(q_r, q_c, self.kappa, c.delta, init=self.warm)
        feasible = sol.status != "infeasible"
        self.warm = (sol.eta, sol.lam) if (feasible and sol.eta > 0 and math.isfinite(sol.lam)) \
            else None
        stats = dict(q_r=float(q_r.mean()), q_c=float(q_c.mean()),
                     eta=sol.eta if feasible else math.nan, lam=sol.lam if feasible else math.nan,
                     estep_infeasible=0.0 if feasible else 1.0, estep_cost=sol.cost,
                     policy_std=std)
        return particles, executed, sol, stats

    def attack(self, obs: torch.Tensor, epsilon: float) -> torch.Tensor | None:
        """nu_MC(s_n) for the robust M-step (line 17), once per update; ``None`` without an
        adversarial term, and before the attack starts under ``adversarial_before_attack=False``."""
        if not self.mstep.config.robust or \
                (epsilon == 0.0 and not self.config.adversarial_before_attack):
            return None
        return self._mc(obs, epsilon)

    def m_step(self, obs: torch.Tensor, particles: torch.Tensor, executed: torch.Tensor, sol,
               nu: torch.Tensor | None) -> dict[str, float]:
        """Eq. (7) or Eqs. (8), (62)-(66), then Polyak averaging of the target critics, Eq. (61)."""
        c = self.config
        if c.actor_optimizer == "per_update":
            self.opt_actor = adam(self.actor.parameters(), c.actor_lr, fused=c.fused_adam)
        fit = executed if c.mle_on_executed else particles
        m = self.mstep.update(self.actor, self.actor_old, self.opt_actor, obs, fit,
                              sol.q, perturbed_states=nu, adversarial=nu is not None)
        if c.anchor == "polyak":
            polyak_update(self.actor_old, self.actor, c.anchor_tau)
        polyak_update(self.q_r_target, self.q_r, c.tau)
        polyak_update(self.q_c_target, self.q_c, c.tau)
        return dict(mstep_kl=m["kl"], mstep_kl_adv=m["kl_adv"], beta_mean=m["beta_mean"],
                    beta_cov=m["beta_cov"], beta_tilde=m["beta_tilde"])

    def update(self, epsilon: float) -> dict[str, float]:
        """One update: :meth:`sample_batch`, :meth:`critic_step`, :meth:`e_step`,
        :meth:`attack`, :meth:`m_step` (Algorithm 2, lines 4-22)."""
        b = self.sample_batch(epsilon)
        out = self.critic_step(b)
        particles, executed, sol, stats = self.e_step(b["obs"])
        out.update(stats)
        nu = self.attack(b["obs"], epsilon)
        out.update(self.m_step(b["obs"], particles, executed, sol, nu))
        self.updates += 1
        return out

    # -- one epoch ------------------------------------------------------------------
    def run_epoch(self) -> dict[str, Any]:
        c = self.config
        t0 = time.perf_counter()
        epsilon = c.attack.epsilon_at(self.epoch + 1)
        self.mstep.schedule_beta_tilde(self.epoch - c.attack.start)   # 0 in the ramp's first epoch
        steps_before = self.env_steps
        rewards, costs = self.collect(epsilon)
        stats: list[dict[str, float]] = []
        if self.env_steps >= c.update_after:
            due = int(math.floor(self.env_steps * c.updates_per_step)) - self.updates
            stats = [self.update(epsilon) for _ in range(max(due, 0))]
        if c.anchor == "epoch":     # pi_theta_i of the next epoch
            self.actor_old.load_state_dict(self.actor.state_dict())
        self.epoch += 1
        wall = time.perf_counter() - t0

        def mean(key):
            vals = [s[key] for s in stats if math.isfinite(s[key])]
            return float(np.mean(vals)) if vals else math.nan

        last = stats[-1] if stats else {}
        row = {"epoch": self.epoch, "env_steps": self.env_steps, "updates": self.updates,
               "episodes": self.episodes, "ep_reward": float(np.mean(rewards)),
               "ep_cost": float(np.mean(costs)), "cum_cost": self.cum_cost, "epsilon": epsilon}
        for key in ("loss_q_r", "loss_q_c", "q_r", "q_c", "eta", "lam", "estep_infeasible",
                    "estep_cost", "mstep_kl", "mstep_kl_adv", "policy_std"):
            row[key] = mean(key)
        for key in ("beta_mean", "beta_cov", "beta_tilde"):
            row[key] = last.get(key, math.nan)
        row["wall_time"] = wall
        row["steps_per_s"] = (self.env_steps - steps_before) / wall
        return row

    # -- checkpoints --------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        replay = replay_state(self.buffer)
        return {
            "actor": self.actor.state_dict(), "actor_old": self.actor_old.state_dict(),
            "q_r": self.q_r.state_dict(), "q_c": self.q_c.state_dict(),
            "q_r_target": self.q_r_target.state_dict(), "q_c_target": self.q_c_target.state_dict(),
            "opt_actor": self.opt_actor.state_dict(), "opt_q_r": self.opt_q_r.state_dict(),
            "opt_q_c": self.opt_q_c.state_dict(), "mstep": self.mstep.state_dict(),
            "warm": list(self.warm) if self.warm is not None else [],
            "replay": replay, "rng": rng_state(), "generator": self.gen.get_state(),
            "counters": {"epoch": self.epoch, "env_steps": self.env_steps,
                         "episodes": self.episodes, "updates": self.updates,
                         "cum_cost": self.cum_cost},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        for name in ("actor", "actor_old", "q_r", "q_c", "q_r_target", "q_c_target",
                     "opt_actor", "opt_q_r", "opt_q_c", "mstep"):
            getattr(self, name).load_state_dict(state[name])
        self.warm = tuple(float(x) for x in state["warm"]) if len(state["warm"]) else None
        self.buffer.load_state_dict(state["replay"])
        set_rng_state(state["rng"])
        self.gen.set_state(state["generator"])
        k = state["counters"]
        self.epoch, self.env_steps = int(k["epoch"]), int(k["env_steps"])
        self.episodes, self.updates = int(k["episodes"]), int(k["updates"])
        self.cum_cost = float(k["cum_cost"])

    def counters(self) -> dict[str, Any]:
        """The numbers ``done.json`` records besides epochs, env steps and wall time."""
        return {"updates": self.updates, "cum_cost": self.cum_cost}

    def agent(self, summary: dict[str, Any] | None = None) -> Agent:
        return Agent(self.actor, self.q_r, self.q_c, self.config, summary or {})

    def close(self) -> None:
        self.env.close()


# -----------------------------------------------------------------------------
# Entry points
# -----------------------------------------------------------------------------

def train(config: OffPolicyConfig, run_dir: str | Path, *, stop_after: int | None = None,
          on_epoch: Callable[[dict[str, Any]], None] | None = None, progress_desc: str | None = None
          ) -> Agent | None:
    """Train (or resume, or just load) the run of ``config`` in ``run_dir``; return its :class:`Agent`.

    * A directory with ``done.json`` is not retrained: the final agent is loaded.
    * A directory with a checkpoint resumes from it (the config must match).
    * ``stop_after``: return ``None`` after that many epochs in total, without
      marking the run done (as if killed after that epoch's checkpoint); a later
      call resumes. For tests and for time-sliced runs.

    Every epoch appends a row to ``progress.csv`` (:data:`PROGRESS_COLUMNS`) and
    writes the checkpoint; torch runs on ``config.torch_threads`` threads (with 1, BLAS too).
    The run machinery is :func:`safer_lit.training.train`, shared with the on-policy learner.
    """
    if not isinstance(config, OffPolicyConfig):
        raise TypeError(f"config must be an OffPolicyConfig; got {type(config).__name__}")
    return training.train(config, run_dir, OffPolicyLearner, load_agent, stop_after=stop_after,
                          on_epoch=on_epoch, progress_desc=progress_desc)


def load_agent(run_dir: str | Path) -> Agent:
    """The agent of the last checkpoint in ``run_dir`` (the final one once the run is done)."""
    return training.load_agent(run_dir, OffPolicyConfig, _make_actor, lambda c: c.hidden_sizes)


def load_learner(run_dir: str | Path) -> OffPolicyLearner:
    """The whole learner of the last checkpoint in ``run_dir``: networks, optimisers,
    multipliers and replay buffer, for probing a run (``tools/``). Call ``close()`` after."""
    values, state, _ = training.read_run(run_dir)
    learner = OffPolicyLearner(training.config_from_dict(OffPolicyConfig, values))
    learner.load_state_dict(state)
    return learner


def _make_actor(config: OffPolicyConfig) -> GaussianActor:
    spec = get_task(config.task)
    return GaussianActor(spec.obs_dim, spec.act_dim, config.hidden_sizes,
                         shared_trunk=config.actor_trunk == "shared", max_std=config.max_policy_std)
