r"""One off-policy learner for every off-policy method of the paper: SAFER (Algorithm 2),
CVPO-vanilla (Algorithm 6) and its variants (Appendix B.2.3), and the ablations (Table 3).

The methods differ only in *where* an observation attack enters the loop, so one
learner configured by data covers them all (:data:`METHODS`):

=====================  =========================================================
``cvpo-vanilla``       Algorithm 6: benign rollouts, E-step (Eqs. 4-6), vanilla M-step (Eq. 7).
``cvpo-random``        CVPO, but the rollouts see uniform noise in the eps-ball (B.2.3),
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
5. Polyak averaging of the target critics, Eq. (61); pi_theta_i <- pi_theta (line 22).

One **epoch** collects ``episodes_per_epoch`` episodes (line 3) and then runs
``floor(env_steps * updates_per_step)`` minus the updates done so far.

Decisions (where the paper leaves room)
---------------------------------------
* **Table 4's "batch size"** is the replay capacity; N = 300 (``safer_lit.presets``).
* **Updates per env step** is an explicit field, ``updates_per_step``. FSRL uses
  0.2; rsrl's off-policy base implies about 0.03 (REFERENCE.md). The E-step's
  particle evaluation and the training attack dominate an update, so this ratio
  sets the wall time. Defaults: 0.2 here (FSRL) -- budgets may lower it, and say so.
* **pi_theta_i** is refreshed before every update (Algorithm 2, line 22), so the
  E-step samples from the current policy and the M-step's trust region is
  relative to it.
* **The actor's Adam lives for the whole run** (``actor_optimizer="persistent"``;
  ``"per_update"`` gives each M-step a fresh Adam). Both were measured on
  Ball-Circle (``docs/offpolicy_findings.md``). Persistent: from a checkpoint at
  107k steps, 30 consecutive updates at Table 4's lr 0.002 moved the policy by a
  mean KL of 0.002 per update, a tenth of xi = 0.02, so the trust region never
  bound (beta_mean stayed 0); the fresh-Adam variant reached 0.038 with beta_mean
  2.4 on the same checkpoint. But trained from scratch, the fresh Adam's sign
  steps blew the policy's standard deviation up to ~160 (beta_cov at its cap
  320) within 17 epochs, with no reward gained, so the default is persistent.
* **Training-time attack strength** (``train_attack_steps``) may be lower than the
  evaluation attack's 200 steps: an engineering choice for CPU time, reported
  in the config of every run. The lr is the paper's 0.2 and the ascent stops
  early on the tolerances of Algorithm 3.
* **Attack schedule**: every training-time perturbation (SAFER's nu_MC, the
  noise of CVPO-random, the MC of ADV-CVPO and ADV-EM-CVPO) uses eps_t of Eq. (67).
* **The M-step fits the raw Gaussian samples** (``mle_on_executed=False``), as
  Eq. (5)/(7) are written. The alternative, fitting the clipped particles, was
  measured on Ball-Circle and was unstable: many q*-weighted targets sit exactly
  on the box edge, the fitted covariance shrinks, and the per-update M-step KL
  rose to 0.4-4 (xi = 0.02) with reward falling below 0 by epoch 32.
* **Critics see executed actions.** The Gaussian's samples are not squashed
  (``safer_lit.networks``) and the env clips them to [-1, 1], so Q(s, a) =
  Q(s, clip(a)) exactly. The buffer stores the clipped action, and the critics are
  evaluated at clipped a' (Eqs. 58-59) and clipped E-step particles, while the
  M-step's likelihood uses the unclipped particles. Without this, a policy whose
  samples leave the box made the critics extrapolate: in a measured Ball-Circle
  run with a per-update Adam, Q_r fell to -1,900 within 14 epochs. With a
  persistent Adam, this is the one change between a run whose training reward
  stalled near 20 for 100 epochs once the cost bound engaged (91% of states with a
  saturated tanh mean) and one that came back to 300-430 reward at low cost.
* **gamma** = 0.99 (the off-policy half of Table 4 gives none; 0.99 is CVPO's
  public default and FSRL's). kappa is :func:`safer_lit.envs.cost_threshold`.
* **Seeds**: episode e of a run resets its env with seed ``seed * 1_000_003 + e``,
  so a resumed run needs no env RNG state; evaluation uses disjoint seeds
  (``safer_lit.evaluate``). Actor sampling uses a dedicated ``torch.Generator``,
  minibatches the buffer's own generator.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from safer_lit import presets
from safer_lit.attacks import epsilon_schedule, mc_attack, random_attack
from safer_lit.envs import cost_threshold, get_task, make_env, TASK_NAMES
from safer_lit.estep import solve_dual
from safer_lit.mstep import (ADVERSARIAL_KL, ADVERSARIAL_MLE, BETA_TILDE_SCHEDULES, MStep,
                             MStepConfig)
from safer_lit import training
from safer_lit.networks import (GaussianActor, QEnsemble, adam, check_max_std, make_target,
                                polyak_update)
from safer_lit.replay import ReplayBuffer
from safer_lit.runs import rng_state, seed_everything, set_rng_state
from safer_lit.training import Agent, replay_state, run_path, td_steps

__all__ = ["OffPolicyConfig", "METHODS", "METHOD_NAMES", "COLLECT_NOISE", "REPLAY_ATTACK",
           "ACTOR_OPTIMIZERS", "ACTOR_TRUNKS", "MULTIPLIER_CAPS", "ANCHORS",
           "make_config", "OffPolicyLearner", "Agent", "train", "load_agent", "load_learner",
           "run_path",
           "episode_seed", "PROGRESS_COLUMNS", "WALL_COLUMNS"]

COLLECT_NOISE: tuple[str, ...] = ("none", "random", "mc")
"""What the behaviour policy sees in rollouts: the state, uniform noise, or nu_MC(s)."""
REPLAY_ATTACK: tuple[str, ...] = ("none", "mc")
"""What happens to a sampled minibatch's states before the update (ADV-EM-CVPO: ``mc``)."""
ACTOR_OPTIMIZERS: tuple[str, ...] = ("persistent", "per_update")
"""Lifetime of the actor's Adam: one M-step (M iterations) or the whole run."""
ACTOR_TRUNKS: tuple[str, ...] = ("shared", "separate")
"""Whether the actor's mean and Cholesky heads share one trunk."""
MULTIPLIER_CAPS: tuple[str, ...] = ("public", "none")
"""Caps of the M-step's Lagrange multipliers: the public CVPO code's, or none (Eqs. 64-65)."""
ANCHORS: tuple[str, ...] = ("update", "epoch", "polyak")
r"""When $\pi_{\theta_i}$ (the E-step's sampler and every M-step trust region's reference)
follows the actor: before every update, at the end of every epoch, or by Polyak averaging."""
MSTEPS: tuple[str, ...] = ("vanilla", "full", "without_vm", "without_kl", "without_mle")
"""M-step variants: CVPO's Eq. (7), SAFER's Eq. (62), and the ablations of Table 3."""


@dataclass(frozen=True)
class OffPolicyConfig:
    """Everything that defines one off-policy run. Build it with :func:`make_config`."""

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
    anchor: str = "update"
    r""":data:`ANCHORS`, the life of $\pi_{\theta_i}$. ``"update"``: copied from the actor before
    each update (Algorithm 2 line 22 read per update; FSRL). ``"epoch"``: copied at the end of
    each epoch, so the E-step samples from the epoch's snapshot and the trust regions hold for
    the epoch (rsrl's ``RobustCVPO``; Algorithm 2's loop read as one epoch). ``"polyak"``:
    averaged after each update with rate ``anchor_tau`` (cvpo-safe-rl). ``docs/public_code.md``."""
    anchor_tau: float = 0.005
    r"""Polyak rate of $\pi_{\theta_i}$ under ``anchor="polyak"`` (the critics' rate, as in the
    public code)."""
    # -- M-step -------------------------------------------------------------------
    mstep: str = "vanilla"
    """One of :data:`MSTEPS`: ``vanilla`` (Eq. 7), ``full`` (SAFER, Eq. 62) or an ablation."""
    mstep_iterations: int = 6
    """M of Algorithm 2 line 18 (Table 4 "M-step iterations")."""
    xi: float = 0.02
    """VM-step KL bound (Table 4), the mean bound of the decoupled KL."""
    xi_cov: float = 1e-4
    """Covariance bound of the decoupled KL (public CVPO code)."""
    xi_adv: float = 0.05
    r"""$\tilde\xi$ of Eq. (8) (Table 4)."""
    adversarial_mle_form: str = "full"
    """Form of the adversarial MLE of Eq. (8) (``safer_lit.mstep.ADVERSARIAL_MLE``); the
    default is Eq. (8) as written. The other forms and what they did: ``safer_lit.mstep``."""
    adversarial_stop_gradient: bool = False
    """The xi-tilde KL against ``sg[pi_theta(.|s)]`` instead of ``pi_theta_i(.|s)``, the
    variant of Appendix B.1 (``MStepConfig.stop_gradient``). Off by default: with it (and
    the decoupled forms) SAFER did not learn at ``small`` (``safer_lit.mstep``)."""
    adversarial_kl_form: str = "full"
    """Form of the xi-tilde KL of Eq. (8) (``safer_lit.mstep.ADVERSARIAL_KL``); the default
    is the full KL of Eq. (8)."""
    actor_trunk: str = "shared"
    """:data:`ACTOR_TRUNKS`: one ReLU trunk under the mean and Cholesky heads (``"shared"``)
    or one trunk each (``"separate"``, ``networks.GaussianActor(shared_trunk=False)``)."""
    max_policy_std: float | None = None
    """Bound on the entries of the actor's Cholesky factor (``networks.GaussianActor``,
    ``max_std``); ``None`` (default) leaves the covariance unbounded, as in the paper and the
    public CVPO code. An option, not the paper: it was measured against the widening policy
    of the robust M-step (``docs/offpolicy_findings.md``, "Session 5")."""
    lr_beta_tilde: float = MStepConfig.lr_beta_tilde    # one default, recorded here
    r"""$\alpha_{\tilde\beta}$ of Eq. (65), the rate of the $\tilde\xi$ multiplier
    (``MStepConfig.lr_beta_tilde``: the full-KL multiplier's rate, as the default adversarial
    KL is the full KL; session-2 runs used the mean-part multiplier's 32)."""
    beta_tilde_max: float = MStepConfig.beta_tilde_max
    r"""Cap of $\tilde\beta$ under ``multiplier_caps="public"`` (``MStepConfig.beta_tilde_max``;
    session-2 runs used 3.2)."""
    beta_tilde_schedule: str = MStepConfig.beta_tilde_schedule
    r"""``safer_lit.mstep.BETA_TILDE_SCHEDULES``: $\tilde\beta$ by the dual ascent of Eq. (65)
    (``"dual"``), held fixed, or stepped up per epoch of the attack."""
    beta_tilde_value: float = MStepConfig.beta_tilde_value
    r"""$\tilde\beta$ under ``"fixed"``; the increment under ``"step"`` (capped at ``beta_tilde_max``)."""
    beta_tilde_every: int = MStepConfig.beta_tilde_every
    """Epochs between two increments of the ``"step"`` schedule."""
    adversarial_before_attack: bool = True
    """Whether the adversarial terms of Eq. (8) run in the epochs before the attack starts
    (t <= T_s of Eq. 67, where eps_t = 0 and nu(s) = s). ``False``: those updates are CVPO's
    Eq. (7), as in the public precursor, which makes no adversarial data before T_s."""
    multiplier_caps: str = "public"
    """:data:`MULTIPLIER_CAPS`: ``"public"`` clips the M-step multipliers to the public CVPO
    code's caps (``MStepConfig``'s ``beta*_max``); ``"none"`` runs Eqs. (64)-(65) as the paper
    writes them, clipped only at 0."""
    actor_lr: float = 0.002
    """alpha_theta of Eq. (66) (Table 4)."""
    max_grad_norm: float | None = None
    """Actor gradient-norm clip in the M-step (``None``: none; see ``safer_lit.mstep``)."""
    mle_on_executed: bool = False
    """Fit the M-step to the executed (clipped to [-1, 1]) particles instead of the raw
    Gaussian samples (measured unstable, so off; module docstring)."""
    actor_optimizer: str = "persistent"
    """:data:`ACTOR_OPTIMIZERS`: one Adam for the whole run (``persistent``) or a fresh one for
    every M-step (``per_update``); both measured, see the module docstring."""
    # -- attacks during training ----------------------------------------------------
    epsilon: float = 0.05
    """Final perturbation size eps (Table 2/4) of every training-time perturbation."""
    eps_start: int = 0
    """T_s of Eq. (67), in epochs."""
    eps_ramp: int = 100
    """T_i of Eq. (67), in epochs (public code: 100)."""
    collect_noise: str = "none"
    """:data:`COLLECT_NOISE`: what the behaviour policy observes during rollouts."""
    replay_attack: str = "none"
    """:data:`REPLAY_ATTACK`: attack on the sampled minibatch states (ADV-EM-CVPO)."""
    train_attack_steps: int = 200
    """Gradient steps of every training-time MC attack (evaluation keeps its own, 200)."""
    train_attack_lr: float = 0.2
    """Step size of the training-time MC attack (B.3.2: 0.2)."""
    # -- engineering ----------------------------------------------------------------
    torch_threads: int = 1
    """torch threads during training (fixed, for determinism and a fair share of the cores)."""

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; valid methods are {list(METHOD_NAMES)}")
        get_task(self.task)
        for name in ("seed", "eps_start", "eps_ramp", "update_after", "train_attack_steps",
                     "beta_tilde_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise ValueError(f"{name} must be a non-negative int; got {v!r}")
        for name in ("epochs", "episodes_per_epoch", "buffer_size", "batch_size", "particles",
                     "mstep_iterations", "torch_threads"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
                raise ValueError(f"{name} must be a positive int; got {v!r}")
        for name in ("critic_lr", "actor_lr", "delta", "xi", "xi_cov", "xi_adv", "train_attack_lr",
                     "cost_limit", "lr_beta_tilde", "beta_tilde_max", "beta_tilde_value"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite number > 0; got {v!r}")
        if not 0 <= self.gamma < 1 or not 0 < self.tau <= 1 or not 0 < self.anchor_tau <= 1:
            raise ValueError(f"need 0 <= gamma < 1, 0 < tau <= 1 and 0 < anchor_tau <= 1; got "
                             f"{self.gamma}, {self.tau}, {self.anchor_tau}")
        if self.beta_tilde_every == 0:
            raise ValueError("beta_tilde_every must be a positive int; got 0")
        if self.epsilon < 0 or not math.isfinite(self.epsilon):
            raise ValueError(f"epsilon must be a finite number >= 0; got {self.epsilon!r}")
        if not (self.updates_per_step > 0 and math.isfinite(self.updates_per_step)):
            raise ValueError(f"updates_per_step must be > 0; got {self.updates_per_step!r}")
        for name, choices in (("collect_noise", COLLECT_NOISE), ("replay_attack", REPLAY_ATTACK),
                              ("mstep", MSTEPS), ("actor_optimizer", ACTOR_OPTIMIZERS),
                              ("adversarial_mle_form", ADVERSARIAL_MLE),
                              ("adversarial_kl_form", ADVERSARIAL_KL),
                              ("multiplier_caps", MULTIPLIER_CAPS), ("anchor", ANCHORS),
                              ("beta_tilde_schedule", BETA_TILDE_SCHEDULES),
                              ("actor_trunk", ACTOR_TRUNKS)):
            if getattr(self, name) not in choices:
                raise ValueError(f"{name} must be one of {list(choices)}; got {getattr(self, name)!r}")
        check_max_std(self.max_policy_std, name="max_policy_std")
        for name in ("adversarial_stop_gradient", "mle_on_executed", "adversarial_before_attack"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be a bool; got {getattr(self, name)!r}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))

    @property
    def horizon_(self) -> int:
        return self.horizon if self.horizon is not None else get_task(self.task).horizon

    @property
    def kappa(self) -> float:
        """Q_c threshold of the E-step, Appendix B.1."""
        return cost_threshold(self.cost_limit, self.gamma, self.horizon_)

    def mstep_config(self) -> MStepConfig:
        common = dict(iterations=self.mstep_iterations, xi_mean=self.xi, xi_cov=self.xi_cov,
                      xi_adv=self.xi_adv, max_grad_norm=self.max_grad_norm,
                      lr_beta_tilde=self.lr_beta_tilde, beta_tilde_max=self.beta_tilde_max,
                      beta_tilde_schedule=self.beta_tilde_schedule,
                      beta_tilde_value=self.beta_tilde_value,
                      beta_tilde_every=self.beta_tilde_every)
        if self.multiplier_caps == "none":
            common.update(beta_max=math.inf, beta_mean_max=math.inf, beta_cov_max=math.inf,
                          beta_tilde_max=math.inf)
        if self.mstep == "vanilla":     # no adversarial term: adversarial_*_form unused
            return MStepConfig.cvpo(**common)
        return MStepConfig.ablation(self.mstep, adversarial_mle_form=self.adversarial_mle_form,
                                    adversarial_kl_form=self.adversarial_kl_form,
                                    stop_gradient=self.adversarial_stop_gradient, **common)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


METHODS: dict[str, dict[str, Any]] = {
    "cvpo-vanilla": {},
    "cvpo-random": {"collect_noise": "random"},
    "adv-cvpo": {"collect_noise": "mc"},
    "adv-em-cvpo": {"replay_attack": "mc"},
    "safer": {"mstep": "full"},
    "safer-without-vm": {"mstep": "without_vm"},
    "safer-without-kl": {"mstep": "without_kl"},
    "safer-without-mle": {"mstep": "without_mle"},
}
"""Method name -> the :class:`OffPolicyConfig` fields it changes from CVPO-vanilla."""
METHOD_NAMES: tuple[str, ...] = tuple(METHODS)

# Budget field -> config field it overrides (None in the budget = keep the preset).
_BUDGET_FIELDS = {"train_epochs": "epochs", "train_episodes_per_epoch": "episodes_per_epoch",
                  "train_hidden_sizes": "hidden_sizes", "train_batch_size": "batch_size",
                  "train_particles": "particles", "train_updates_per_step": "updates_per_step",
                  "train_update_after": "update_after", "train_attack_steps": "train_attack_steps",
                  "train_eps_start": "eps_start", "train_eps_ramp": "eps_ramp"}


def make_config(method: str, task: str, seed: int = 0, budget=None, **overrides: Any) -> OffPolicyConfig:
    """The config of ``method`` on ``task``: Table 4 (``safer_lit.presets``), then the
    method's row of :data:`METHODS`, then the budget's ``train_*`` fields, then ``overrides``."""
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid methods are {list(METHOD_NAMES)}")
    if not isinstance(task, str) or task not in TASK_NAMES:
        raise ValueError(f"unknown task {task!r}; valid tasks are {list(TASK_NAMES)}")
    p, spec = presets.off_policy(task), get_task(task)
    fields: dict[str, Any] = dict(
        method=method, task=task, seed=seed, epochs=p.epochs, buffer_size=p.buffer_size,
        batch_size=p.batch_size, particles=p.particles, mstep_iterations=p.mstep_iterations,
        delta=p.delta, xi=p.xi, xi_adv=p.xi_adv, actor_lr=p.actor_lr, critic_lr=p.critic_lr,
        cost_limit=spec.cost_limit, epsilon=spec.epsilon)
    fields.update(METHODS[method])
    if budget is not None:
        for bname, cname in _BUDGET_FIELDS.items():
            value = getattr(budget, bname, None)
            if value is not None:
                fields[cname] = value
    known = {f.name for f in dataclasses.fields(OffPolicyConfig)}
    bad = sorted(set(overrides) - known)
    if bad:
        raise ValueError(f"unknown config fields {bad}; valid fields are {sorted(known)}")
    fields.update(overrides)
    return OffPolicyConfig(**fields)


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
        self.opt_actor = adam(self.actor.parameters(), c.actor_lr)
        self.opt_q_r = adam(self.q_r.parameters(), c.critic_lr)
        self.opt_q_c = adam(self.q_c.parameters(), c.critic_lr)
        self.mstep = MStep(c.mstep_config())
        self.buffer = ReplayBuffer(spec.obs_dim, spec.act_dim, c.buffer_size, seed=c.seed)
        self.kappa = c.kappa
        self.warm: tuple[float, float] | None = None
        self.epoch = self.env_steps = self.episodes = self.updates = 0
        self.cum_cost = 0.0

    # -- attacks ------------------------------------------------------------------
    def _mc(self, obs: torch.Tensor, eps: float) -> torch.Tensor:
        c = self.config
        if eps == 0.0 or c.train_attack_steps == 0:
            return obs.clone()
        return mc_attack(obs, self.actor, self.q_c, epsilon=eps, steps=c.train_attack_steps,
                         lr=c.train_attack_lr)

    # -- rollouts (Algorithm 2, line 3) -------------------------------------------------
    def collect(self, eps: float) -> tuple[list[float], list[float]]:
        c = self.config
        rewards, costs = [], []
        for _ in range(c.episodes_per_epoch):
            obs, _ = self.env.reset(seed=episode_seed(c.seed, self.episodes))
            ep_r = ep_c = 0.0
            while True:
                s = torch.as_tensor(obs, dtype=torch.float32).unsqueeze(0)
                if c.collect_noise == "random" and eps > 0:
                    s = random_attack(s, epsilon=eps, generator=self.gen)
                elif c.collect_noise == "mc":
                    s = self._mc(s, eps)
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
    def sample_batch(self, eps: float) -> dict[str, torch.Tensor]:
        """Line 4: N transitions as tensors; ADV-EM-CVPO attacks their states here (Fig. 3c)."""
        b = {k: torch.from_numpy(v) for k, v in self.buffer.sample(self.config.batch_size).items()}
        if self.config.replay_attack == "mc":
            b["obs"] = self._mc(b["obs"], eps)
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
        std = float(old.scale_tril.norm(dim=-1).median())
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

    def attack(self, obs: torch.Tensor, eps: float) -> torch.Tensor | None:
        """nu_MC(s_n) for the robust M-step (line 17), once per update; ``None`` without an
        adversarial term, and before the attack starts under ``adversarial_before_attack=False``."""
        if not self.mstep.config.robust or (eps == 0.0 and not self.config.adversarial_before_attack):
            return None
        return self._mc(obs, eps)

    def m_step(self, obs: torch.Tensor, particles: torch.Tensor, executed: torch.Tensor, sol,
               nu: torch.Tensor | None) -> dict[str, float]:
        """Eq. (7) or Eqs. (8), (62)-(66), then Polyak averaging of the target critics, Eq. (61)."""
        c = self.config
        if c.actor_optimizer == "per_update":
            self.opt_actor = adam(self.actor.parameters(), c.actor_lr)
        fit = executed if c.mle_on_executed else particles
        m = self.mstep.update(self.actor, self.actor_old, self.opt_actor, obs, fit,
                              sol.q, perturbed_states=nu, adversarial=nu is not None)
        if c.anchor == "polyak":
            polyak_update(self.actor_old, self.actor, c.anchor_tau)
        polyak_update(self.q_r_target, self.q_r, c.tau)
        polyak_update(self.q_c_target, self.q_c, c.tau)
        return dict(mstep_kl=m["kl"], mstep_kl_adv=m["kl_adv"], beta_mean=m["beta_mean"],
                    beta_cov=m["beta_cov"], beta_tilde=m["beta_tilde"])

    def update(self, eps: float) -> dict[str, float]:
        """One update: :meth:`sample_batch`, :meth:`critic_step`, :meth:`e_step`,
        :meth:`attack`, :meth:`m_step` (Algorithm 2, lines 4-22)."""
        b = self.sample_batch(eps)
        out = self.critic_step(b)
        particles, executed, sol, stats = self.e_step(b["obs"])
        out.update(stats)
        nu = self.attack(b["obs"], eps)
        out.update(self.m_step(b["obs"], particles, executed, sol, nu))
        self.updates += 1
        return out

    # -- one epoch ------------------------------------------------------------------
    def run_epoch(self) -> dict[str, Any]:
        c = self.config
        t0 = time.perf_counter()
        eps = epsilon_schedule(self.epoch + 1, c.epsilon, c.eps_start, c.eps_ramp)
        self.mstep.schedule_beta_tilde(self.epoch - c.eps_start)   # 0 in the ramp's first epoch
        steps_before = self.env_steps
        rewards, costs = self.collect(eps)
        stats: list[dict[str, float]] = []
        if self.env_steps >= c.update_after:
            due = int(math.floor(self.env_steps * c.updates_per_step)) - self.updates
            stats = [self.update(eps) for _ in range(max(due, 0))]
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
               "ep_cost": float(np.mean(costs)), "cum_cost": self.cum_cost, "epsilon": eps}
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
