r"""PPO-Lagrangian and its robust variants SA-PPOL and ADV-PPOL: the update, Eqs. (69)-(70), Appendix B.2.2.

The on-policy baselines of Tables 2 and 5 are all one learner, PPO-Lagrangian
(PPOL), with a different input or an extra loss term:

* **PPOL**: the clipped PPO objective, Eq. (69), with a cost term and a PID
  Lagrange multiplier, Eq. (70).
* **SA-PPOL** (Algorithm 4): PPOL plus $\beta\,D_{KL}(\pi(\cdot|s)\,\|\,\pi_\theta(\cdot|\tilde s))$,
  with $\tilde s$ from the MAD attacker. **SA-PPOL(MC)**: the same, with $\tilde s$ from the MC attacker.
* **ADV-PPOL** (Algorithm 5): PPOL trained on rollouts collected by $\pi_\theta \circ \nu_{MC}$.
  The stored observations are the perturbed ones. There is no regulariser.

This module holds the update. The rollouts it learns from (GAE, the rollout buffer, the
minibatches) are :mod:`safer_lit.rollout`; the actor and the value critics are
:class:`safer_lit.networks.DiagonalGaussianActor` and :class:`safer_lit.networks.ValueCritic`;
the rollout loop and the Q critics of the attackers are :mod:`safer_lit.onpolicy`'s; the
logging, checkpoints and resume are the shared run machinery of :mod:`safer_lit.training`.
The pieces are:

* :func:`ppo_surrogate` (Eq. 69), :func:`cost_surrogate` and :func:`ppol_loss` (Eq. 70).
* :class:`PIDLagrangian`, the multiplier $\lambda$ of Stooke et al. (2020).
* :func:`approx_kl` and :func:`kl_early_stop`, target-KL early stopping.
* :func:`robustness_regulariser`, the SA-PPOL term (Algorithm 4, line 7), in KL or MSE form.
* :class:`PPOConfig` and :func:`ppo_update`, one epoch's actor and critic iterations.

Equations
---------
With $r = \pi_\theta(a|s)/\pi_{\theta_k}(a|s)$ and advantages $A_r$, $A_c$ of the data
collected by $\pi_{\theta_k}$:

$$\ell_{ppo} = \min\big(r A_r,\ \mathrm{clip}(r, 1-\epsilon, 1+\epsilon) A_r\big), \qquad (69)$$

$$\mathcal{L}_{ppol} = -\frac{1}{1+\lambda}\Big(\overline{\ell_{ppo}} - \lambda\,\overline{r A_c}\Big)
\quad\text{(Eq. 70, minimised)},$$

plus $\beta\,\tilde L_{KL}$ for SA-PPOL, with the regulariser of Algorithm 4, line 7,

$$\tilde L_{KL} = D_{KL}\big(\mathrm{sg}[\pi_\theta(\cdot|s)]\ \|\ \pi_\theta(\cdot|\tilde s)\big)
\quad\text{(or, ``mse``: } \|\mathrm{sg}[\mu_\theta(s)] - \mu_\theta(\tilde s)\|_2^2).$$

The multiplier is a PID controller on the epoch's mean episodic cost, $e_k = \bar J_{c,k} - d$:

$$I_k = \max(0, I_{k-1} + e_k),\quad D_k = \max(0, \hat J_k - \hat J_{k-1}),\quad
\lambda_k = \max\big(0,\ K_P \max(0, \hat e_k) + K_I I_k + K_D D_k\big),$$

with $\hat e$, $\hat J$ exponential moving averages (rates ``pid_ema_p``, ``pid_ema_d``; 0 =
the raw signals). The actor loop stops when $k_3 = \mathbb{E}[(r - 1) - \log r]$, an
estimate of $D_{KL}(\pi_{\theta_k}\|\pi_\theta)$ on the step's minibatch, exceeds
``kl_stop_factor * target_kl``.

Readings
--------
Where the paper leaves room, the defaults read it as follows; ``docs/onpolicy.md`` says
why, and ``docs/public_code.md`` what the authors' public code does.

* The cost term of Eq. (70) is the importance-weighted $r A_c$ (``cost_surrogate="ratio"``;
  Eq. 70's literal $A_c$ has no gradient in $\theta$); ``"clipped"`` is $\max(rA_c,
  \mathrm{clip}(r)A_c)$.
* The ratio clip is 0.2 and the actor's gradient norm is clipped at 0.02
  (``clip_ratio``, ``max_grad_norm``): B.3.2's "clipping coefficient of 0.02" read as
  the latter.
* Advantages are normalised once over the epoch's batch: reward advantages
  standardised, cost advantages only centred (``adv_r_norm``, ``adv_c_norm``).
* One iteration is one Adam step on a minibatch of ``minibatch_size`` (Table 4: 300),
  drawn from consecutive shuffled passes; ``None`` = full-batch steps.
* $\pi(\cdot|s)$ in the regulariser is the current policy on the clean state, gradient
  stopped (``regulariser_stop_gradient``), recomputed every iteration; $\beta = 1$; the
  term is added after the division by $1 + \lambda$ (Algorithm 4, line 9). The perturbed
  states are computed once per epoch (Algorithm 4, line 4), an input of :func:`ppo_update`.
* Every function takes any actor with ``distribution(obs)`` returning a
  :class:`~safer_lit.networks.CholeskyGaussian` and a ``mean_action(obs)``
  (:class:`~safer_lit.networks.DiagonalGaussianActor`, B.3.2, or
  :class:`~safer_lit.networks.GaussianActor`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from ._checks import check_choice, check_float, check_int
from .networks import CholeskyGaussian, ValueCritic, kl_full, value_loss
from .rollout import ADV_NORMS, RolloutBuffer, minibatch_stream, normalize_advantages

__all__ = ["ppo_surrogate", "cost_surrogate", "ppol_loss", "PIDLagrangian", "approx_kl",
           "kl_early_stop", "robustness_regulariser", "PPOConfig", "make_optimizers", "ppo_update",
           "COST_SURROGATES", "KL_ESTIMATORS", "REGULARISERS"]

COST_SURROGATES: tuple[str, ...] = ("ratio", "clipped")
"""Forms of the cost term of Eq. (70) (:func:`cost_surrogate`)."""
KL_ESTIMATORS: tuple[str, ...] = ("k3", "k1")
"""Sample estimators of $D_{KL}(\\pi_{\\theta_k}\\|\\pi_\\theta)$ (:func:`approx_kl`)."""
REGULARISERS: tuple[str, ...] = ("kl", "mse")
"""Forms of the SA-PPOL robustness regulariser (:func:`robustness_regulariser`)."""


# -----------------------------------------------------------------------------
# Clipped PPO objective, Eq. (69), and the PPO-Lagrangian loss, Eq. (70)
# -----------------------------------------------------------------------------

def _check_clip(clip_ratio) -> float:
    return check_float("clip_ratio", clip_ratio, 0.0, 1.0, lo_open=True, hi_open=True)


def ppo_surrogate(logp: Tensor, logp_old: Tensor, adv: Tensor, clip_ratio: float = 0.2) -> Tensor:
    r"""Per-sample clipped objective of Eq. (69), to be *maximised*:

    $$\ell_{ppo} = \min\big(r A,\ \mathrm{clip}(r, 1-\epsilon, 1+\epsilon) A\big),\qquad
      r = \pi_\theta(a|s) / \pi_{\theta_k}(a|s) = \exp(\log\pi_\theta - \log\pi_{\theta_k}).$$

    When r is outside $[1-\epsilon, 1+\epsilon]$ on the side that A favours
    ($r > 1+\epsilon$ with $A > 0$, or $r < 1-\epsilon$ with $A < 0$), the clipped term is
    the minimum and is constant in θ, so the sample gives no gradient.
    """
    clip_ratio = _check_clip(clip_ratio)
    ratio = torch.exp(logp - logp_old)
    return torch.min(ratio * adv, ratio.clamp(1.0 - clip_ratio, 1.0 + clip_ratio) * adv)


def cost_surrogate(logp: Tensor, logp_old: Tensor, adv_c: Tensor, clip_ratio: float = 0.2,
                   mode: str = "ratio") -> Tensor:
    r"""Per-sample cost term of Eq. (70), to be *minimised*. See the module docstring.

    ``ratio``: $r A_c$ (rsrl; the default). ``clipped``: $\max(r A_c, \mathrm{clip}(r) A_c)$,
    the pessimistic form for a quantity being minimised. Eq. (70)'s literal $A_c$
    is not offered: it has no gradient with respect to θ.
    """
    check_choice("mode", mode, COST_SURROGATES)
    ratio = torch.exp(logp - logp_old)
    if mode == "ratio":
        return ratio * adv_c
    clip_ratio = _check_clip(clip_ratio)
    return torch.max(ratio * adv_c, ratio.clamp(1.0 - clip_ratio, 1.0 + clip_ratio) * adv_c)


def ppol_loss(logp: Tensor, logp_old: Tensor, adv_r: Tensor, adv_c: Tensor, lam: float,
              clip_ratio: float = 0.2, cost_mode: str = "ratio") -> tuple[Tensor, dict[str, float]]:
    r"""The PPO-Lagrangian loss, $-\ell_{ppol}$ of Eq. (70), averaged over the batch:

    $$\mathcal{L} = -\frac{1}{1+\lambda}\Big(\overline{\ell_{ppo}} - \lambda\,\overline{r A_c}\Big).$$

    ``lam`` is the multiplier λ, a constant here (no gradient flows into it).
    Returns the loss and a dict of floats: ``surrogate_r`` (mean of Eq. 69),
    ``surrogate_c`` (mean cost term) and ``clip_frac`` (the fraction of samples
    with r outside the clip range).
    """
    lam = check_float("lam", lam, 0.0)
    clip_ratio = _check_clip(clip_ratio)
    s_r = ppo_surrogate(logp, logp_old, adv_r, clip_ratio).mean()
    s_c = cost_surrogate(logp, logp_old, adv_c, clip_ratio, cost_mode).mean()
    loss = -(s_r - lam * s_c) / (1.0 + lam)
    with torch.no_grad():
        ratio = torch.exp(logp - logp_old)
        clip_frac = ((ratio - 1.0).abs() > clip_ratio).float().mean()
    return loss, {"surrogate_r": float(s_r.detach()), "surrogate_c": float(s_c.detach()),
                  "clip_frac": float(clip_frac)}


# -----------------------------------------------------------------------------
# PID Lagrangian (Stooke et al., 2020)
# -----------------------------------------------------------------------------

class PIDLagrangian:
    r"""The PID-controlled Lagrange multiplier λ of Eq. (70). See the module docstring for the equations.

    Call :meth:`update` once per epoch with the epoch's episode costs (or their
    mean). It returns the multiplier for that epoch's update. The gains default
    to B.3.2: $K_P = 0.1$, $K_I = 0.003$, $K_D = 0.001$. The state consists of plain
    Python floats (:meth:`state_dict`), so it fits a ``weights_only`` checkpoint.
    """

    _STATE_KEYS = ("integral", "p_signal", "d_signal", "lam", "updates")

    def __init__(self, cost_limit: float, kp: float = 0.1, ki: float = 0.003, kd: float = 0.001,
                 ema_p: float = 0.0, ema_d: float = 0.0):
        self.cost_limit = check_float("cost_limit", cost_limit, 0.0)
        self.kp = check_float("kp", kp, 0.0)
        self.ki = check_float("ki", ki, 0.0)
        self.kd = check_float("kd", kd, 0.0)
        self.ema_p = check_float("ema_p", ema_p, 0.0, 1.0, hi_open=True)
        self.ema_d = check_float("ema_d", ema_d, 0.0, 1.0, hi_open=True)
        self.integral = 0.0                 # I_k, clamped at 0 from below
        self.p_signal: float | None = None  # EMA of the error e (P term)
        self.d_signal: float | None = None  # EMA of the cost J (D term)
        self.lam = 0.0
        self.updates = 0

    @classmethod
    def from_config(cls, config: PPOConfig, cost_limit: float) -> PIDLagrangian:
        return cls(cost_limit, config.kp, config.ki, config.kd, config.pid_ema_p, config.pid_ema_d)

    def update(self, episode_costs) -> float:
        r"""One controller step with the epoch's episodic costs. Returns λ_k.

        ``episode_costs``: a number (the mean episodic cost $\bar J_{c,k}$) or a
        non-empty sequence of the epoch's finished episodes' costs (averaged).
        """
        costs = np.asarray(episode_costs, dtype=np.float64).reshape(-1)
        if costs.size == 0 or not np.isfinite(costs).all():
            raise ValueError("episode_costs must be a finite number or a non-empty sequence of "
                             f"finite numbers; got {episode_costs!r}")
        cost = float(costs.mean())
        error = cost - self.cost_limit
        self.integral = max(0.0, self.integral + error)
        self.p_signal = error if self.p_signal is None else \
            self.ema_p * self.p_signal + (1.0 - self.ema_p) * error
        d_prev = self.d_signal
        self.d_signal = cost if d_prev is None else self.ema_d * d_prev + (1.0 - self.ema_d) * cost
        derivative = 0.0 if d_prev is None else max(0.0, self.d_signal - d_prev)
        self.lam = max(0.0, self.kp * max(0.0, self.p_signal) + self.ki * self.integral
                       + self.kd * derivative)
        self.updates += 1
        return self.lam

    @property
    def multiplier(self) -> float:
        """The current λ (0 before the first update)."""
        return self.lam

    def state_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self._STATE_KEYS}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        missing = set(self._STATE_KEYS) - set(state)
        if missing:
            raise ValueError(f"PID state lacks {sorted(missing)}")
        self.integral, self.lam = float(state["integral"]), float(state["lam"])
        self.p_signal = None if state["p_signal"] is None else float(state["p_signal"])
        self.d_signal = None if state["d_signal"] is None else float(state["d_signal"])
        self.updates = int(state["updates"])


# -----------------------------------------------------------------------------
# Target-KL early stopping
# -----------------------------------------------------------------------------

def approx_kl(logp_old: Tensor, logp: Tensor, estimator: str = "k3") -> Tensor:
    r"""Sample estimate of $D_{KL}(\pi_{\theta_k}\|\pi_\theta)$ from actions drawn by $\pi_{\theta_k}$.

    With $\log r = \log\pi_\theta(a|s) - \log\pi_{\theta_k}(a|s)$: ``k1`` is
    $\mathbb{E}[-\log r]$ (Spinning Up, rsrl). ``k3`` is $\mathbb{E}[(r - 1) - \log r]$,
    which is never negative and has lower variance.
    """
    check_choice("estimator", estimator, KL_ESTIMATORS)
    with torch.no_grad():
        log_ratio = logp - logp_old
        if estimator == "k1":
            return (-log_ratio).mean()
        return (torch.expm1(log_ratio) - log_ratio).mean()


def kl_early_stop(kl: float, target_kl: float | None = 0.01, factor: float = 1.5) -> bool:
    """Whether to stop the actor iterations: ``kl > factor * target_kl`` (rsrl: 1.5 x 0.01).

    ``target_kl=None`` disables early stopping.
    """
    if target_kl is None:
        return False
    target_kl = check_float("target_kl", target_kl, 0.0, lo_open=True)
    factor = check_float("factor", factor, 0.0, lo_open=True)
    return float(kl) > factor * target_kl


# -----------------------------------------------------------------------------
# SA-PPOL robustness regulariser (Algorithm 4, line 7)
# -----------------------------------------------------------------------------

def robustness_regulariser(actor: nn.Module, obs: Tensor, obs_perturbed: Tensor, kind: str = "kl",
                           clean: CholeskyGaussian | None = None,
                           stop_gradient: bool = True) -> Tensor:
    r"""$\tilde L_{KL}$ of Algorithm 4, averaged over the batch, with no gradient through the clean state.

    ``kl`` (default, the paper): $D_{KL}(\mathrm{sg}[\pi_\theta(\cdot|s)]\ \|\ \pi_\theta(\cdot|\tilde s))$,
    the closed-form Gaussian KL. ``mse`` (rsrl):
    $\|\mathrm{sg}[\mu_\theta(s)] - \mu_\theta(\tilde s)\|_2^2$, summed over action dimensions.
    ``clean`` may pass $\pi_\theta(\cdot|s)$ if it is already computed. With
    ``stop_gradient`` (the default, Algorithm 4) it is detached here either way.
    ``stop_gradient=False`` lets the gradient flow through both states (see the
    measurement in ``docs/onpolicy.md``). Both forms are 0 when $\tilde s = s$.
    """
    check_choice("kind", kind, REGULARISERS)
    if not isinstance(stop_gradient, bool):
        raise TypeError(f"stop_gradient must be a bool; got {stop_gradient!r}")
    if obs.shape != obs_perturbed.shape:
        raise ValueError(f"obs and obs_perturbed must have the same shape; got {tuple(obs.shape)} "
                         f"and {tuple(obs_perturbed.shape)}")
    if stop_gradient:
        if clean is None:
            with torch.no_grad():
                clean = actor.distribution(obs)
        clean = clean.detach()
    elif clean is None:
        clean = actor.distribution(obs)
    if kind == "kl":
        return kl_full(clean, actor.distribution(obs_perturbed)).mean()
    return (clean.mean - actor.mean_action(obs_perturbed)).square().sum(-1).mean()


# -----------------------------------------------------------------------------
# Config and the update
# -----------------------------------------------------------------------------

@dataclass(frozen=True)
class PPOConfig:
    """Hyperparameters of one PPO-Lagrangian update (the on-policy baselines of B.2.2 and B.3.2).

    Defaults follow B.3.2 and, where it is silent, rsrl (``docs/public_code.md``).
    :meth:`from_preset` takes the
    per-task values of Table 4 (left half). Run-level numbers (epochs, env steps per epoch,
    horizon, cost limit, attack epsilon) belong to the run config and are read from
    :mod:`safer_lit.presets` and :data:`safer_lit.envs.TASKS`.
    """

    clip_ratio: float = 0.2
    """PPO ratio clip epsilon of Eq. (69) (rsrl: 0.2; B.3.2's "0.02" is read as the
    gradient-norm clip, see ``max_grad_norm`` and ``docs/onpolicy.md``)."""
    target_kl: float | None = 0.01
    """Target KL of early stopping (B.3.2 delta_KL = 0.01); ``None`` disables it."""
    kl_stop_factor: float = 1.5
    """Stop the actor iterations when the estimated KL exceeds this times ``target_kl`` (rsrl: 1.5)."""
    kl_estimator: str = "k3"
    """:data:`KL_ESTIMATORS`: ``k3`` (non-negative, low variance) or ``k1`` (rsrl)."""
    actor_iters: int = 80
    """Maximum actor gradient steps per epoch (Table 4 "actor optimization step": 80, 80, 80, 160)."""
    critic_iters: int = 80
    """Critic gradient steps per epoch (rsrl: 80)."""
    minibatch_size: int | None = 300
    """Samples per gradient step (Table 4 "minibatch size"); ``None`` = the full batch, as rsrl does."""
    actor_lr: float = 3e-4
    """Actor Adam learning rate (rsrl: 3e-4; Table 4: 5e-4, 3e-4, 3e-4, 5e-4)."""
    critic_lr: float = 1e-3
    """Critic Adam learning rate (Table 4 and rsrl: 1e-3)."""
    gamma: float = 0.995
    """Discount factor of GAE, for both reward and cost (B.3.2)."""
    gae_lambda: float = 0.97
    """GAE lambda of the advantages (B.3.2 lambda^GAE)."""
    value_target_lambda: float | None = None
    """Lambda of the critics' return targets; ``None`` = ``gae_lambda``; 1.0 = rsrl's reward-to-go."""
    adv_r_norm: str = "standardize"
    """:data:`~safer_lit.rollout.ADV_NORMS`: normalisation of the reward advantages over the
    batch (rsrl: standardise)."""
    adv_c_norm: str = "center"
    """:data:`~safer_lit.rollout.ADV_NORMS`: normalisation of the cost advantages over the
    batch (rsrl: none)."""
    cost_surrogate: str = "ratio"
    """:data:`COST_SURROGATES`: the cost term of Eq. (70), ``ratio`` (r A_c, rsrl) or ``clipped``."""
    beta: float = 1.0
    """Weight beta of the SA-PPOL regulariser, Algorithm 4 line 9 (not in the paper; rsrl: 1)."""
    regulariser_stop_gradient: bool = True
    """No gradient through pi(.|s) in the regulariser (Algorithm 4 line 7); ``False`` = two-sided."""
    max_grad_norm: float | None = 0.02
    """Actor gradient-norm clip per step (rsrl: 0.02); ``None`` = none. The critics are not clipped."""
    kp: float = 0.1
    """PID proportional gain K_P (B.3.2)."""
    ki: float = 0.003
    """PID integral gain K_I (B.3.2)."""
    kd: float = 0.001
    """PID derivative gain K_D (B.3.2)."""
    pid_ema_p: float = 0.0
    """EMA rate of the error in the P term (Stooke et al.); 0 = raw error, as rsrl."""
    pid_ema_d: float = 0.0
    """EMA rate of the cost in the D term (Stooke et al.); 0 = raw cost, as rsrl."""

    def __post_init__(self):
        _check_clip(self.clip_ratio)
        if self.target_kl is not None:
            check_float("target_kl", self.target_kl, 0.0, lo_open=True)
        check_float("kl_stop_factor", self.kl_stop_factor, 0.0, lo_open=True)
        check_choice("kl_estimator", self.kl_estimator, KL_ESTIMATORS)
        check_int("actor_iters", self.actor_iters)
        check_int("critic_iters", self.critic_iters)
        if self.minibatch_size is not None:
            check_int("minibatch_size", self.minibatch_size)
        for name in ("actor_lr", "critic_lr"):
            check_float(name, getattr(self, name), 0.0, lo_open=True)
        check_float("gamma", self.gamma, 0.0, 1.0)
        check_float("gae_lambda", self.gae_lambda, 0.0, 1.0)
        if self.value_target_lambda is not None:
            check_float("value_target_lambda", self.value_target_lambda, 0.0, 1.0)
        check_choice("adv_r_norm", self.adv_r_norm, ADV_NORMS)
        check_choice("adv_c_norm", self.adv_c_norm, ADV_NORMS)
        check_choice("cost_surrogate", self.cost_surrogate, COST_SURROGATES)
        check_float("beta", self.beta, 0.0)
        if not isinstance(self.regulariser_stop_gradient, bool):
            raise ValueError(f"regulariser_stop_gradient must be a bool; got "
                             f"{self.regulariser_stop_gradient!r}")
        if self.max_grad_norm is not None:
            check_float("max_grad_norm", self.max_grad_norm, 0.0, lo_open=True)
        for name in ("kp", "ki", "kd"):
            check_float(name, getattr(self, name), 0.0)
        for name in ("pid_ema_p", "pid_ema_d"):
            check_float(name, getattr(self, name), 0.0, 1.0, hi_open=True)

    @classmethod
    def from_preset(cls, task: str, **overrides: Any) -> PPOConfig:
        """The config for ``task``: Table 4, left half (``safer_lit.presets.on_policy``), then ``overrides``."""
        from safer_lit import presets

        p = presets.on_policy(task)
        values = dict(actor_iters=p.actor_steps, minibatch_size=p.minibatch_size,
                      actor_lr=p.actor_lr, critic_lr=p.critic_lr)
        return cls(**{**values, **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def make_optimizers(actor: nn.Module, critic: nn.Module, config: PPOConfig
                    ) -> dict[str, torch.optim.Optimizer]:
    """Adam for the actor (``actor_lr``) and for both critics (``critic_lr``): ``{"actor", "critic"}``."""
    return {"actor": torch.optim.Adam(actor.parameters(), lr=config.actor_lr),
            "critic": torch.optim.Adam(critic.parameters(), lr=config.critic_lr)}


_BATCH_KEYS = ("obs", "act", "logp", "adv_r", "adv_c", "ret_r", "ret_c")


def _unpack_optimizers(optimizers) -> tuple[torch.optim.Optimizer, torch.optim.Optimizer]:
    if isinstance(optimizers, Mapping):
        if set(optimizers) != {"actor", "critic"}:
            raise ValueError(f"optimizers must have the keys 'actor' and 'critic'; "
                             f"got {sorted(optimizers)}")
        return optimizers["actor"], optimizers["critic"]
    if isinstance(optimizers, Sequence) and len(optimizers) == 2:
        return optimizers[0], optimizers[1]
    raise TypeError("optimizers must be {'actor': opt, 'critic': opt} or a pair (actor_opt, critic_opt)")


def _mean(xs: list[float]) -> float:
    return float(np.mean(xs)) if xs else math.nan


def ppo_update(actor: nn.Module, critic: ValueCritic, optimizers, batch, lagrangian_multiplier: float,
               config: PPOConfig, perturbed_obs: Tensor | None = None, regulariser: str = "kl",
               generator: torch.Generator | None = None) -> dict[str, float]:
    r"""One epoch's update of PPO-Lagrangian (Eqs. 69-70), SA-PPOL (Algorithm 4) or ADV-PPOL (Algorithm 5).

    Actor: up to ``config.actor_iters`` Adam steps on minibatches of
    $-\ell_{ppol}$ (:func:`ppol_loss`), plus $\beta \tilde L_{KL}$ when ``perturbed_obs`` is given.
    Before each step, the KL to the collecting policy is estimated on the step's
    minibatch, and the loop ends when :func:`kl_early_stop` fires. Then critics:
    ``config.critic_iters`` steps of :func:`~safer_lit.networks.value_loss` on minibatches.

    ``batch``: a finished :class:`~safer_lit.rollout.RolloutBuffer`, or a mapping with the keys of
    :meth:`~safer_lit.rollout.RolloutBuffer.get` (``obs, act, logp, adv_r, adv_c, ret_r, ret_c``),
    flat over N samples. ``obs`` is what the policy acted on. For ADV-PPOL that is
    $\nu(s)$, so the ratio and the critics use the perturbed states (Algorithm 5).
    Advantages are normalised here, over the whole batch (``config.adv_r_norm``,
    ``config.adv_c_norm``).

    ``lagrangian_multiplier``: λ for this epoch (:meth:`PIDLagrangian.update`).
    ``perturbed_obs``: $\tilde s$ aligned with ``obs``, shape ``(N, d_s)``, for SA-PPOL and
    SA-PPOL(MC). ``None`` (PPOL, ADV-PPOL) turns the regulariser off.
    ``regulariser``: ``kl`` (paper, default) or ``mse`` (rsrl). See :func:`robustness_regulariser`.
    ``generator``: the minibatch shuffling generator. ``None`` uses the buffer's own
    generator if ``batch`` is a buffer, else torch's global RNG.

    Returns floats: ``loss_actor``, ``loss_ppol``, ``surrogate_r``, ``surrogate_c``,
    ``regulariser`` (means over the steps taken, NaN if none), ``clip_frac``, ``entropy``,
    ``approx_kl`` (the estimate at the last check: the one that stopped the loop,
    or the one before the last step), ``approx_kl_final`` (the updated policy,
    whole batch), ``actor_iters`` (steps taken), ``stopped_early`` (0 or 1),
    ``loss_v_r``, ``loss_v_c`` (means over the critic steps) and ``multiplier``.
    """
    if not isinstance(config, PPOConfig):
        raise TypeError(f"config must be a PPOConfig; got {type(config).__name__}")
    lam = check_float("lagrangian_multiplier", lagrangian_multiplier, 0.0)
    check_choice("regulariser", regulariser, REGULARISERS)
    opt_actor, opt_critic = _unpack_optimizers(optimizers)
    if isinstance(batch, RolloutBuffer):
        generator = batch.generator if generator is None else generator
        batch = batch.get()
    if not isinstance(batch, Mapping):
        raise TypeError(f"batch must be a RolloutBuffer or a mapping; got {type(batch).__name__}")
    missing = [k for k in _BATCH_KEYS if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}; it needs {list(_BATCH_KEYS)}")
    dtype = next(actor.parameters()).dtype
    data = {k: torch.as_tensor(batch[k], dtype=dtype) for k in _BATCH_KEYS}
    obs, act, logp_old = data["obs"], data["act"], data["logp"]
    n = obs.shape[0]
    if n == 0 or any(data[k].shape[0] != n for k in _BATCH_KEYS):
        shapes = {k: tuple(v.shape) for k, v in data.items()}
        raise ValueError(f"every batch entry needs the same number N >= 1 of samples; got {shapes}")
    if perturbed_obs is not None:
        perturbed_obs = torch.as_tensor(perturbed_obs, dtype=dtype)
        if perturbed_obs.shape != obs.shape:
            raise ValueError(f"perturbed_obs must have the shape of obs {tuple(obs.shape)}; "
                             f"got {tuple(perturbed_obs.shape)}")
    adv_r = normalize_advantages(data["adv_r"], config.adv_r_norm)
    adv_c = normalize_advantages(data["adv_c"], config.adv_c_norm)
    size = n if config.minibatch_size is None else min(config.minibatch_size, n)

    # -- actor: Eq. (70) (+ beta * L_KL, Algorithm 4), target-KL early stopping -------------
    stats: dict[str, list[float]] = {k: [] for k in ("loss_actor", "loss_ppol", "surrogate_r",
                                                      "surrogate_c", "regulariser", "clip_frac",
                                                      "entropy")}
    stream = minibatch_stream(n, size, generator)
    steps_taken, stopped, kl = 0, False, 0.0
    for _ in range(config.actor_iters):
        idx = next(stream)
        dist = actor.distribution(obs[idx])
        logp = dist.log_prob(act[idx])
        kl = float(approx_kl(logp_old[idx], logp, config.kl_estimator))
        if kl_early_stop(kl, config.target_kl, config.kl_stop_factor):
            stopped = True
            break
        loss_ppol, info = ppol_loss(logp, logp_old[idx], adv_r[idx], adv_c[idx], lam,
                                    config.clip_ratio, config.cost_surrogate)
        loss = loss_ppol
        if perturbed_obs is not None:
            reg = robustness_regulariser(actor, obs[idx], perturbed_obs[idx], regulariser, clean=dist,
                                         stop_gradient=config.regulariser_stop_gradient)
            loss = loss + config.beta * reg
            stats["regulariser"].append(float(reg.detach()))
        opt_actor.zero_grad(set_to_none=True)
        loss.backward()
        if config.max_grad_norm is not None:
            nn.utils.clip_grad_norm_(actor.parameters(), config.max_grad_norm)
        opt_actor.step()
        steps_taken += 1
        stats["loss_actor"].append(float(loss.detach()))
        stats["loss_ppol"].append(float(loss_ppol.detach()))
        stats["entropy"].append(float(dist.entropy().mean().detach()))
        for k in ("surrogate_r", "surrogate_c", "clip_frac"):
            stats[k].append(info[k])
    with torch.no_grad():
        kl_final = float(approx_kl(logp_old, actor.distribution(obs).log_prob(act),
                                   config.kl_estimator))

    # -- critics: MSE to the return targets -------------------------------------------------
    ret_r, ret_c = data["ret_r"], data["ret_c"]
    loss_v_r, loss_v_c = [], []
    stream = minibatch_stream(n, size, generator)
    for _ in range(config.critic_iters):
        idx = next(stream)
        loss, l_r, l_c = value_loss(critic, obs[idx], ret_r[idx], ret_c[idx])
        opt_critic.zero_grad(set_to_none=True)
        loss.backward()
        opt_critic.step()
        loss_v_r.append(float(l_r.detach()))
        loss_v_c.append(float(l_c.detach()))

    out = {k: _mean(v) for k, v in stats.items()}
    out.update(approx_kl=kl, approx_kl_final=kl_final, actor_iters=float(steps_taken),
               stopped_early=float(stopped), loss_v_r=_mean(loss_v_r), loss_v_c=_mean(loss_v_c),
               multiplier=lam)
    return out
