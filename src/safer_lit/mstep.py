r"""The M-step: vanilla (Eq. 7) and robust (Eqs. 8, 62-66), with the ablations of Tables 3 and 8.

The E-step (``safer_lit.estep``) returns, for N states and K actions sampled from
the old policy $\pi_{\theta_i}$, the weights $q^*(a_k|s_n)$ of Eq. (5), shape
``(N, K)``, each row normalised (Algorithm 2, line 15). The M-step fits the
parametric policy to them:

**Vanilla M-step, Eq. (7)**, the M-step of CVPO:
$$\max_\theta\ \mathbb{E}_{s}\big[\textstyle\sum_k q^*(a_k|s)\log\pi_\theta(a_k|s)\big]
\quad\text{s.t.}\quad \mathbb{E}_s\, D_{KL}(\pi_{\theta_i}(\cdot|s)\,\|\,\pi_\theta(\cdot|s)) \le \xi .$$

**Robust M-step, Eq. (62)**: the vanilla step plus an adversarial step, Eq. (8), on
the perturbed states $\nu(s)$ (computed by the caller, e.g. with
:func:`safer_lit.attacks.mc_attack`):
$$L(\theta,\beta,\tilde\beta) = \mathbb{E}_s\big[\mathbb{E}_{q^*}\log\pi_\theta(a|s)
 + \beta(\xi - D_{KL}(\pi_{\theta_i}(\cdot|s)\|\pi_\theta(\cdot|s)))\big]
 + \mathbb{E}_s\big[\mathbb{E}_{q^*}\log\pi_\theta(a|\nu(s))
 + \tilde\beta(\tilde\xi - D_{KL}(\pi_{\theta_i}(\cdot|s)\|\pi_\theta(\cdot|\nu(s))))\big].$$
The adversarial KL goes from the *old, benign* policy at the clean state to the
*new* policy at the corrupted state. It smooths $\pi_\theta$ around s and also
keeps it in the trust region. The targets $q^*$ of the adversarial MLE are the
benign state's weights: the policy at $\nu(s)$ should act as the E-step wants at s.

Each iteration is one round of the gradient descent-ascent of Eqs. (63)-(66), in
the order of Algorithm 2, lines 19-20. First the multipliers take a step from the
current KLs, $\beta \leftarrow \mathrm{clip}(\beta - \alpha_\beta(\xi - D_{KL}), 0, \beta_{max})$
(Eqs. 64-65). The multipliers are clipped to $[0, \beta_{max}]$, as in the public
CVPO code. Then the policy takes one optimizer step on $-L$ (Eq. 66). The
multipliers persist across calls, like the public code's. :meth:`MStep.terms` evaluates
every term of Eq. (62) by the same code, without a step (notebook ``08_robust_mstep``).

Which KL each M-step uses, and why
----------------------------------
* The **vanilla term** uses the MPO/CVPO **decoupled** KL by default
  (``vanilla_kl="decoupled"``). The mean part
  $D_{KL}(\mathcal N(\mu_i,\Sigma_i)\|\mathcal N(\mu_\theta,\Sigma_i))$ gets bound
  ``xi``; the covariance part
  $D_{KL}(\mathcal N(\mu_i,\Sigma_i)\|\mathcal N(\mu_i,\Sigma_\theta))$ gets bound
  ``xi_cov``; each has its own multiplier. The likelihood is decoupled the same
  way: $\log\mathcal N(a;\mu_\theta,\Sigma_i) + \log\mathcal N(a;\mu_i,\Sigma_\theta)$.
  This is what the public CVPO code (SAFER's base) does, and CVPO-vanilla is that
  code's algorithm. Decoupling lets the mean move by ``xi`` while the
  covariance is held much tighter (``xi_cov`` = 1e-4), so the policy does not
  shrink its variance to fit the weights. That collapse is what MPO introduced the
  split to prevent. ``vanilla_kl="full"`` gives Eq. (7) literally: one full KL
  with the same bound ``xi``, the single "VM-step KL threshold" of Table 4.
* The **adversarial step** is Eq. (8) as written by default: the full likelihood
  $\log\pi_\theta(a|\nu(s))$ (``adversarial_mle_form="full"``) and one full KL
  $D_{KL}(\pi_{\theta_i}(\cdot|s)\|\pi_\theta(\cdot|\nu(s)))$ with bound ``xi_adv``
  ($\tilde\xi$) and multiplier $\tilde\beta$ (``adversarial_kl_form="full"``,
  ``stop_gradient=False``). $\tilde\beta$ has no public setting; it takes the full-KL
  multiplier's rate and cap (320, 32).

The forms of the adversarial step
---------------------------------
Eq. (8) leaves room in how its two terms are written, and the options below name the
readings (what each did in training is in ``docs/offpolicy_findings.md``):

* ``adversarial_mle_form``: ``"full"`` (Eq. 8 as written), ``"decoupled"`` (the vanilla
  term's MPO split, at $\nu(s)$), ``"mean"`` (only the mean part of that split).
* ``adversarial_kl_form``: ``"full"`` (Eq. 8 as written), ``"decoupled"`` (mean part +
  covariance part under the one bound $\tilde\xi$), ``"separate"`` (the mean part bounded by
  $\tilde\xi$ with $\tilde\beta$, the covariance part by ``xi_cov`` with its own multiplier).
* ``stop_gradient``: the reference of the adversarial KL is $\mathrm{sg}[\pi_\theta(\cdot|s)]$
  (Appendix B.1) instead of $\pi_{\theta_i}(\cdot|s)$.
* ``beta_tilde_schedule``: $\tilde\beta$ by the dual ascent of Eq. (65) (``"dual"``),
  ``"fixed"`` (the default, the SAFER diagnosis's choice), or stepped up per epoch of the attack
  (``"step"``); the paper gives no rate, cap or schedule.

The likelihood is the paper's expectation $\sum_k q^*_k \log\pi_\theta(a_k|s)$ (rows of
$q^*$ sum to 1). The public code takes the *mean* over the K particles, which is
this expectation divided by K. The loss of the public code is therefore ours
divided by K, once our multipliers are K times its own. The default multiplier
rates and caps below are the public code's times 32 (K = 32, Table 4). With Adam
(scale-invariant), they give the same updates at K = 32.

Ablations (Table 3 / Table 8, Sec. 5.2 and B.4)
-----------------------------------------------
They are fields of :class:`MStepConfig`, see :meth:`MStepConfig.ablation`:

* ``without_vm``: drop the vanilla M-step, Eq. (7), from Eq. (62). Both its MLE
  term and its $\xi$ constraint go; only Eq. (8) is left.
* ``without_kl``: drop the $\tilde\xi$ KL constraint of the adversarial step. What
  remains is the vanilla M-step plus the adversarial MLE.
* ``without_mle``: drop the adversarial MLE term $\log\pi_\theta(a|\nu(s))$. What
  remains is the vanilla M-step plus the $\tilde\xi$ KL constraint.

Two ways to compute the terms
-----------------------------
``loss_impl="terms"`` computes each KL and likelihood above on its own, with the closed forms
of ``safer_lit.networks``: two or three triangular solves per term and iteration.
``loss_impl="fused"`` (the default) computes the same quantities from the weighted moments of
the particles about the old mean (:class:`_Moments`): a Gaussian's weighted log-likelihood
depends on the particles only through $\sum_k q_k$, $\sum_k q_k (a_k - \mu_o)$ and
$\sum_k q_k (a_k-\mu_o)(a_k-\mu_o)^\top$, so an iteration needs one solve of the new
Cholesky factors against the identity, and the old policy's solves are made once per M-step.
The stop-gradient reference $\mathrm{sg}[\pi_\theta(\cdot|s)]$ uses the same inverse factor
of the clean half. The two agree to rounding (``tests/test_mstep.py``); they are different
sums, so a run's numbers change with the choice. Either way the terms go to one assembly,
:func:`_assemble`: the multipliers' steps of Eqs. (64)-(65) and the loss $-L$ of Eq. (62).
:meth:`MStep.terms` always evaluates term by term.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from safer_lit.configs import ADOPTED
from safer_lit.networks import CholeskyGaussian, kl_cov, kl_full, kl_mean

__all__ = ["MStepConfig", "MStep", "ABLATIONS", "VANILLA_KL", "BETA_TILDE_SCHEDULES", "LOSS_IMPLS",
           "weighted_log_likelihood"]

ABLATIONS: tuple[str, ...] = ("full", "without_vm", "without_kl", "without_mle")
"""Names of :meth:`MStepConfig.ablation`: full SAFER and the three rows of Table 3."""

VANILLA_KL: tuple[str, ...] = ("decoupled", "full")
"""Choices of :attr:`MStepConfig.vanilla_kl`."""

ADVERSARIAL_MLE: tuple[str, ...] = ("decoupled", "full", "mean")
"""Choices of :attr:`MStepConfig.adversarial_mle_form`."""

ADVERSARIAL_KL: tuple[str, ...] = ("decoupled", "full", "separate")
r"""Choices of :attr:`MStepConfig.adversarial_kl_form`: ``full`` (Eq. 8 as written),
``decoupled`` (mean part + covariance part under the one bound $\tilde\xi$) and ``separate``
(the vanilla term's MPO split applied to Eq. 8: the mean part bounded by $\tilde\xi$ with
$\tilde\beta$, the covariance part by ``xi_cov`` with its own multiplier
``beta_tilde_cov`` at the vanilla covariance multiplier's rate and cap)."""


LOSS_IMPLS: tuple[str, ...] = ("terms", "fused", "compiled")
"""Choices of :attr:`MStepConfig.loss_impl`."""

BETA_TILDE_SCHEDULES: tuple[str, ...] = ("dual", "fixed", "step")
r"""How $\tilde\beta$ is set (:attr:`MStepConfig.beta_tilde_schedule`): by the dual ascent of
Eq. (65) (``dual``), held at ``beta_tilde_value`` (``fixed``), or raised by ``beta_tilde_value``
every ``beta_tilde_every`` epochs of the attack, up to ``beta_tilde_max`` (``step``)."""


@dataclass(frozen=True)
class MStepConfig:
    """Hyperparameters of one M-step. Defaults: the vanilla (CVPO) M-step.

    :meth:`safer` gives the robust M-step of SAFER and :meth:`ablation` gives the
    rows of Table 3. ``beta`` is $\\beta$ of Eq. (62) and ``beta_tilde`` is $\\tilde\\beta$.
    """

    iterations: int = 5
    """Policy steps per call, M (Table 4 "M-step iterations": 6, 15, 6, 8; public code 5)."""
    vanilla_kl: str = "decoupled"
    """``"decoupled"`` (mean and covariance bounds, as in the public CVPO code) or ``"full"`` (Eq. 7)."""
    xi: float = 0.01
    """$\\xi$, Table 4's "VM-step KL threshold": the bound of the mean part of the decoupled
    vanilla KL, or of the full KL under ``vanilla_kl="full"`` (public code 0.01)."""
    xi_cov: float = 1e-4
    """Bound of the covariance part of the decoupled vanilla KL (public code 1e-4)."""
    xi_adv: float = 0.05
    """$\\tilde\\xi$: bound of the adversarial KL of Eq. (8) (Table 4: 0.05, 0.012, 0.06, 0.06)."""
    lr_beta: float = 320.0
    """$\\alpha_\\beta$ of Eq. (64) for the full vanilla KL (public discrete-action code: 10, times 32)."""
    lr_beta_mean: float = 32.0
    """Rate of the mean-part multiplier (public code 1.0, times 32)."""
    lr_beta_cov: float = 3200.0
    """Rate of the covariance-part multiplier (public code 100, times 32)."""
    lr_beta_tilde: float = 320.0
    """$\\alpha_{\\tilde\\beta}$ of Eq. (65). No public value; the full-KL multiplier's rate
    (``lr_beta``), because the default adversarial KL is the full KL. The mean-part
    multiplier's rate (32) was measured worse (module docstring, "Defaults")."""
    beta_max: float = 32.0
    """Cap of $\\beta$ for the full vanilla KL (public discrete-action code: 1, times 32)."""
    beta_mean_max: float = 3.2
    """Cap of the mean-part multiplier (public code 0.1, times 32)."""
    beta_cov_max: float = 320.0
    """Cap of the covariance-part multiplier (public code 10, times 32)."""
    beta_tilde_max: float = 32.0
    """Cap of $\\tilde\\beta$. No public value; the full-KL multiplier's cap (``beta_max``),
    as for ``lr_beta_tilde``."""
    vanilla_step: bool = True
    """Include the vanilla M-step, Eq. (7) (its MLE and its KL constraint); ``False`` is "without VM"."""
    adversarial_mle: bool = False
    """Include the adversarial MLE $\\mathbb{E}_{q^*}\\log\\pi_\\theta(a|\\nu(s))$ of Eq. (8); ``False`` in "without MLE"."""
    adversarial_kl: bool = False
    """Include the $\\tilde\\xi$ constraint of Eq. (8); ``False`` in "without KL"."""
    adversarial_mle_form: str = "full"
    """How the adversarial MLE of Eq. (8) is written: ``"decoupled"`` (mean at $\\nu(s)$
    fitted under the old covariance at s, covariance at $\\nu(s)$ under the old mean at s,
    as the vanilla term), ``"mean"`` (only the first of those two parts: the covariance is
    left to the vanilla step's trust region) or ``"full"`` ($\\log\\pi_\\theta(a|\\nu(s))$
    literally). See the module docstring for the measurements behind each."""
    adversarial_kl_form: str = "full"
    """How the $\\tilde\\xi$ constraint of Eq. (8) measures the KL: ``"decoupled"`` (mean
    part + covariance part, one bound $\\tilde\\xi$ on their sum) or ``"full"`` (one full
    KL, Eq. 8 as written). See the module docstring for why the default is the full KL."""
    stop_gradient: bool = False
    """Adversarial KL against ``sg[pi_theta(.|s)]`` instead of $\\pi_{\\theta_i}(\\cdot|s)$ (Appendix B.1)."""
    max_grad_norm: float | None = None
    """Clip the actor's gradient norm before each step; ``None`` = no clipping (the paper
    states none; the public code clips at 0.01, i.e. 0.32 in this loss's scale at K = 32)."""
    beta_tilde_schedule: str = ADOPTED["mstep.beta_tilde_schedule"]
    r"""One of :data:`BETA_TILDE_SCHEDULES`; default ``"fixed"``. ``dual`` is Eq. (65) as
    written, for which the paper gives no rate or cap; ``fixed`` and ``step`` follow the public
    precursor's small, scheduled adversarial weight (rsrl's ``RobustCVPO``,
    ``docs/public_code.md``). The default is the reading the SAFER diagnosis chose
    (:data:`safer_lit.configs.ADOPTED`): as a dual variable $\tilde\beta$ went to its cap and
    the agent stopped learning. :meth:`MStep.schedule_beta_tilde` sets the value per epoch."""
    beta_tilde_value: float = ADOPTED["mstep.beta_tilde_value"]
    r"""$\tilde\beta$ under ``fixed``, and the increment under ``step``; default 0.64, the public
    precursor's 0.02 per mean-over-K loss times K = 32 (the diagnosis's choice)."""
    beta_tilde_every: int = 25
    """Epochs of the attack between two increments of the ``step`` schedule."""
    loss_impl: str = ADOPTED["mstep.loss_impl"]
    """:data:`LOSS_IMPLS`, how an iteration's KLs and likelihoods are computed; default
    ``"fused"`` (a speed lever, ``BENCHMARKS.md``; :data:`safer_lit.configs.ADOPTED`).
    ``"terms"``: each by its own triangular solves (``safer_lit.networks``), the code of the
    runs before the lever became the default.
    ``"fused"``: the same quantities from the particles' weighted moments (:class:`_Moments`),
    one triangular solve per iteration and fewer tensor ops, so a faster M-step; equal up to
    rounding, so the numbers differ from ``"terms"``. ``"compiled"``: ``"fused"`` under
    ``torch.compile`` (inductor, a C++ compiler; compiled once per process and shape)."""

    def __post_init__(self):
        if isinstance(self.iterations, bool) or not isinstance(self.iterations, int) \
                or self.iterations <= 0:
            raise ValueError(f"iterations must be a positive int; got {self.iterations!r}")
        if self.vanilla_kl not in VANILLA_KL:
            raise ValueError(f"vanilla_kl must be one of {list(VANILLA_KL)}; got {self.vanilla_kl!r}")
        if self.adversarial_kl_form not in ADVERSARIAL_KL:
            raise ValueError(f"adversarial_kl_form must be one of {list(ADVERSARIAL_KL)}; "
                             f"got {self.adversarial_kl_form!r}")
        if self.adversarial_mle_form not in ADVERSARIAL_MLE:
            raise ValueError(f"adversarial_mle_form must be one of {list(ADVERSARIAL_MLE)}; "
                             f"got {self.adversarial_mle_form!r}")
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name.startswith(("xi", "lr_beta", "beta")) \
                    and f.name not in ("beta_tilde_schedule", "beta_tilde_every"):
                # a cap may be inf: Eqs. (64)-(65) as written clip the multipliers only at 0
                finite = math.isfinite(value) if isinstance(value, (int, float)) else False
                ok_inf = f.name.endswith("_max") and value == math.inf
                if isinstance(value, bool) or not isinstance(value, (int, float)) \
                        or not (finite or ok_inf) or value <= 0:
                    kind = "a number > 0 (or inf)" if f.name.endswith("_max") else "a finite number > 0"
                    raise ValueError(f"{f.name} must be {kind}; got {value!r}")
            elif f.type in ("bool",) and not isinstance(value, bool):
                raise TypeError(f"{f.name} must be a bool; got {value!r}")
        if self.max_grad_norm is not None and not (
                isinstance(self.max_grad_norm, (int, float)) and self.max_grad_norm > 0):
            raise ValueError(f"max_grad_norm must be None or > 0; got {self.max_grad_norm!r}")
        if self.beta_tilde_schedule not in BETA_TILDE_SCHEDULES:
            raise ValueError(f"beta_tilde_schedule must be one of {list(BETA_TILDE_SCHEDULES)}; "
                             f"got {self.beta_tilde_schedule!r}")
        if isinstance(self.beta_tilde_every, bool) or not isinstance(self.beta_tilde_every, int) \
                or self.beta_tilde_every <= 0:
            raise ValueError(f"beta_tilde_every must be a positive int; got {self.beta_tilde_every!r}")
        if self.loss_impl not in LOSS_IMPLS:
            raise ValueError(f"loss_impl must be one of {list(LOSS_IMPLS)}; got {self.loss_impl!r}")
        if not (self.vanilla_step or self.adversarial_mle or self.adversarial_kl):
            raise ValueError("an M-step needs at least one of vanilla_step, adversarial_mle, "
                             "adversarial_kl")

    @property
    def robust(self) -> bool:
        """Whether the adversarial step, Eq. (8), is on, which needs the perturbed states."""
        return self.adversarial_mle or self.adversarial_kl

    @classmethod
    def cvpo(cls, **overrides: Any) -> MStepConfig:
        """The vanilla M-step of CVPO, Eq. (7)."""
        return cls(**overrides)

    @classmethod
    def safer(cls, **overrides: Any) -> MStepConfig:
        """The robust M-step of SAFER, Eq. (62): vanilla step + adversarial MLE + $\\tilde\\xi$ KL."""
        return cls(**{"adversarial_mle": True, "adversarial_kl": True, **overrides})

    @classmethod
    def ablation(cls, name: str, **overrides: Any) -> MStepConfig:
        """SAFER with one component removed (Table 3 / Table 8), or ``"full"`` SAFER."""
        flags = {"full": {}, "without_vm": {"vanilla_step": False},
                 "without_kl": {"adversarial_kl": False},
                 "without_mle": {"adversarial_mle": False}}
        if name not in flags:
            raise ValueError(f"unknown ablation {name!r}; valid ablations are {list(ABLATIONS)}")
        return cls.safer(**{**flags[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def weighted_log_likelihood(dist: CholeskyGaussian, actions: Tensor, weights: Tensor) -> Tensor:
    r"""$\mathbb{E}_s \sum_k q^*(a_k|s) \log \pi(a_k|s)$, the MLE objective of Eqs. (7)-(8).

    ``actions`` ``(N, K, d_a)``, ``weights`` ``(N, K)`` with rows summing to 1.
    """
    return (weights * dist.log_prob(actions)).sum(-1).mean()


def _as_float_tensor(name: str, x, dtype: torch.dtype, ndim: int) -> Tensor:
    if isinstance(x, np.ndarray):   # e.g. the E-step's weights
        x = torch.from_numpy(x)
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array; got {type(x).__name__}")
    if x.dim() != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions; got shape {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")
    return x.detach().to(dtype)


class _Moments:
    r"""What the likelihoods and KLs of Eqs. (7)-(8) need of one M-step's fixed data, made once.

    Every Gaussian the M-step scores, $\mathcal N(\mu, LL^\top)$ (the new policy at s or at
    $\nu(s)$, or a mix of its mean and the old covariance), is scored against the same weighted
    particles and the same old policy $\mathcal N(\mu_o, L_oL_o^\top)$. With $D_k = a_k - \mu_o$,
    $s = \sum_k q_k$, $\bar d = \sum_k q_k D_k$, $S = \sum_k q_k D_k D_k^\top$ and $e = \mu - \mu_o$,
    $$\textstyle\sum_k q_k \log\mathcal N(a_k; \mu, \Sigma) = -\tfrac12\big[\mathrm{tr}(\Sigma^{-1}S)
      - 2e^\top\Sigma^{-1}\bar d + s\, e^\top\Sigma^{-1}e\big] - s\big(\log|L| + \tfrac d2\log 2\pi\big),$$
    $$D_{KL}(\pi_{\theta_i}\|\mathcal N(\mu,\Sigma)) = \tfrac12\big[\mathrm{tr}(\Sigma^{-1}\Sigma_o) - d
      + 2(\log|L| - \log|L_o|) + e^\top\Sigma^{-1}e\big],\qquad
      D_{KL}^{mean} = \tfrac12 e^\top\Sigma_o^{-1}e,$$
    so an iteration needs $L^{-1}$ (one triangular solve against the identity), two traces and
    two quadratic forms per state; the old covariance's solves are made here, once per M-step
    instead of once per iteration. The moments are taken about $\mu_o$, near which the
    particles lie, so no large terms cancel. ``halves`` = 2 stacks every per-state tensor
    twice, for the clean and the perturbed half of the actor's one forward pass.
    """

    def __init__(self, old: CholeskyGaussian, actions: Tensor, weights: Tensor, halves: int):
        n, k, d = actions.shape
        D = actions - old.mean.unsqueeze(1)                                # (N, K, d)
        dbar = torch.einsum("nk,nki->ni", weights, D)
        S = torch.einsum("nk,nki,nkj->nij", weights, D, D)
        eye = torch.eye(d, dtype=actions.dtype).expand(n, d, d)
        Lo_inv = torch.linalg.solve_triangular(old.scale_tril, eye, upper=False)
        zbar = (Lo_inv @ dbar.unsqueeze(-1)).squeeze(-1)                   # L_o^-1 dbar
        s = weights.sum(-1)
        h_o = old.scale_tril.diagonal(dim1=-2, dim2=-1).log().sum(-1)     # log |L_o|
        tr_so = ((Lo_inv @ S) * Lo_inv).sum((-1, -2))                    # tr(Sigma_o^-1 S)
        per_state = dict(mu_o=old.mean, A=torch.stack([old.covariance, S], 1), dbar=dbar,
                         Lo_inv=Lo_inv, zbar=zbar, s=s, h_o=h_o, tr_so=tr_so, eye=eye)
        self.tensors = {name: torch.cat([x] * halves) if halves > 1 else x.contiguous()
                        for name, x in per_state.items()}


_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _fused_terms(cfg: MStepConfig, actor: nn.Module, n: int, inputs: Tensor, mu_o: Tensor,
                 A: Tensor, dbar: Tensor, Lo_inv: Tensor, zbar: Tensor, s: Tensor, h_o: Tensor,
                 tr_so: Tensor, eye: Tensor) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    r"""One iteration's KLs and likelihoods from the moments of :class:`_Moments` (mean over
    states), the terms of Eqs. (7)-(8) that ``cfg`` switches on, named as :func:`_assemble`
    takes them; and the actor's ``(mean, scale_tril)`` at ``inputs``. The same quantities as
    :meth:`MStep._terms` makes with :func:`kl_mean`, :func:`kl_cov`, :func:`kl_full` and
    :func:`weighted_log_likelihood`, up to rounding."""
    both = actor.distribution(inputs)
    mean, L = both.mean, both.scale_tril
    d = mean.shape[-1]
    c = d * _HALF_LOG_2PI                     # log-density constant, d/2 log(2 pi)
    full = ((cfg.vanilla_step and cfg.vanilla_kl == "full")
            or (cfg.adversarial_kl and cfg.adversarial_kl_form == "full")
            or (cfg.adversarial_mle and cfg.adversarial_mle_form == "full"))
    parts = ((cfg.vanilla_step and cfg.vanilla_kl == "decoupled")
             or (cfg.adversarial_kl and cfg.adversarial_kl_form != "full")
             or (cfg.adversarial_mle and cfg.adversarial_mle_form != "full"))
    L_inv = torch.linalg.solve_triangular(L, eye, upper=False)
    tr = ((L_inv.unsqueeze(1) @ A) * L_inv.unsqueeze(1)).sum((-1, -2))  # tr(S^-1 S_o), tr(S^-1 S)
    h = L.diagonal(dim1=-2, dim2=-1).log().sum(-1)                      # log |L|
    e = mean - mu_o
    kl_cov_s = 0.5 * (tr[:, 0] - d + 2.0 * (h - h_o))
    wll_cov_s = -0.5 * tr[:, 1] - s * (h + c)               # mean mu_o, cov of L
    if parts:                   # the mean parts: the old covariance, e^T S_o^-1 e and e^T S_o^-1 dbar
        y = (Lo_inv @ e.unsqueeze(-1)).squeeze(-1)
        o_ee = y.square().sum(-1)
        wll_mean_s = -0.5 * (tr_so - 2.0 * (y * zbar).sum(-1) + s * o_ee) \
            - s * (h_o + c)
    if full:                    # the full forms: e^T S^-1 e and e^T S^-1 dbar
        w = L_inv @ torch.stack([e, dbar], -1)
        q_ee = w[..., 0].square().sum(-1)
        wll_full_s = -0.5 * (tr[:, 1] - 2.0 * (w[..., 0] * w[..., 1]).sum(-1) + s * q_ee) \
            - s * (h + c)

    def at(x: Tensor, half: int) -> Tensor:     # mean over the states of one half
        return x[half * n:(half + 1) * n].mean()

    out: dict[str, Tensor] = {}
    if cfg.vanilla_step:
        if cfg.vanilla_kl == "decoupled":
            out["kl_mean"], out["kl_cov"] = at(0.5 * o_ee, 0), at(kl_cov_s, 0)
            out["mle"] = at(wll_mean_s + wll_cov_s, 0)
        else:
            out["kl"], out["mle"] = at(kl_cov_s + 0.5 * q_ee, 0), at(wll_full_s, 0)
    if cfg.adversarial_kl and cfg.stop_gradient:
        out.update(_stop_gradient_kl(cfg.adversarial_kl_form, mean, L, L_inv, h, n))
    elif cfg.adversarial_kl:
        if cfg.adversarial_kl_form == "full":
            out["kl_adv"] = at(kl_cov_s + 0.5 * q_ee, 1)
        elif cfg.adversarial_kl_form == "decoupled":
            out["kl_adv"] = at(0.5 * o_ee + kl_cov_s, 1)
        else:
            out["kl_adv_mean"], out["kl_adv_cov"] = at(0.5 * o_ee, 1), at(kl_cov_s, 1)
    if cfg.adversarial_mle:
        form = cfg.adversarial_mle_form
        out["mle_adv"] = at(wll_full_s if form == "full" else
                            wll_mean_s if form == "mean" else wll_mean_s + wll_cov_s, 1)
    return out, mean, L


def _stop_gradient_kl(form: str, mean: Tensor, L: Tensor, L_inv: Tensor, h: Tensor, n: int
                      ) -> dict[str, Tensor]:
    r"""The adversarial KL of Eq. (8) against $\mathrm{sg}[\pi_\theta(\cdot|s)]$ (Appendix B.1)
    in ``form`` (``adversarial_kl_form``), mean over states, for :func:`_fused_terms`: rows
    ``:n`` of the actor's ``mean``, Cholesky factor ``L``, its inverse and ``log |L|`` are the
    clean states (detached: the reference), rows ``n:`` the perturbed ones. With
    $e = \mu(\nu(s)) - \mu(s)$, $D^{cov} = \tfrac12[\|L_\nu^{-1}L_s\|_F^2 - d
    + 2(\log|L_\nu| - \log|L_s|)]$, the full KL adds $\tfrac12\|L_\nu^{-1}e\|^2$ and the
    mean part is $\tfrac12\|L_s^{-1}e\|^2$ (:func:`kl_cov`, :func:`kl_full`, :func:`kl_mean`)."""
    d = mean.shape[-1]
    m_s, L_s, Li_s, h_s = mean[:n].detach(), L[:n].detach(), L_inv[:n].detach(), h[:n].detach()
    e = (mean[n:] - m_s).unsqueeze(-1)
    cov = 0.5 * ((L_inv[n:] @ L_s).square().sum((-1, -2)) - d + 2.0 * (h[n:] - h_s))
    if form == "full":
        return {"kl_adv": (cov + 0.5 * (L_inv[n:] @ e).square().sum((-1, -2))).mean()}
    mean_part = 0.5 * (Li_s @ e).square().sum((-1, -2))
    if form == "decoupled":
        return {"kl_adv": (mean_part + cov).mean()}
    return {"kl_adv_mean": mean_part.mean(), "kl_adv_cov": cov.mean()}


def _ascended(value: Tensor, kl: Tensor, bound: float, lr: float, cap: float) -> Tensor:
    r"""$\beta \leftarrow \mathrm{clip}(\beta - \alpha (\xi - D_{KL}), 0, \beta_{max})$, Eqs. (64)-(65)."""
    return (value - lr * (bound - float(kl.detach()))).clamp(0.0, cap)


def _assemble(cfg: MStepConfig, terms: dict[str, Tensor], beta: dict[str, Tensor]
              ) -> tuple[Tensor, dict[str, Tensor]]:
    r"""One iteration of the descent-ascent of Eqs. (63)-(66) from its terms: ``(loss, beta)``.

    ``terms`` are the iteration's tensors, each a mean over states, as ``cfg`` switches them
    on: ``mle`` (the vanilla likelihood of Eq. 7, decoupled or full as ``vanilla_kl``),
    ``kl_mean`` and ``kl_cov`` (decoupled vanilla KL) or ``kl`` (full), ``kl_adv`` (the
    adversarial KL of Eq. 8, full or decoupled) or ``kl_adv_mean`` and ``kl_adv_cov``
    (``"separate"``), and ``mle_adv`` (the adversarial likelihood of Eq. 8).

    First each active multiplier of ``beta`` (``MStep.MULTIPLIERS``, not changed in place)
    takes its step of Eqs. (64)-(65) from its KL (Algorithm 2, line 19); $\tilde\beta$ only
    under the ``dual`` schedule. ``beta`` is returned with every multiplier after that step.
    Then ``loss`` is $-L$ of Eq. (62) at the stepped multipliers, without the constants
    $\beta\xi$, $\tilde\beta\tilde\xi$ (they do not depend on $\theta$): the function the
    policy step of Eq. (66) descends. Its terms are added in one fixed order (vanilla
    likelihood, vanilla KLs, adversarial KLs, adversarial likelihood), the same for every
    ``loss_impl``.
    """
    beta = dict(beta)

    def penalty(name: str, kl: Tensor, bound: float, lr: float, cap: float,
                ascend: bool = True) -> Tensor:
        """Multiplier ``name`` times ``kl``, after the multiplier's step when ``ascend``."""
        if ascend:
            beta[name] = _ascended(beta[name], kl, bound, lr, cap)
        return float(beta[name]) * kl

    # -- vanilla M-step, Eq. (7) -----------------------------------------------
    if cfg.vanilla_step:
        loss = -terms["mle"]
        if cfg.vanilla_kl == "decoupled":
            loss = loss + penalty("beta_mean", terms["kl_mean"], cfg.xi, cfg.lr_beta_mean,
                                  cfg.beta_mean_max)
            loss = loss + penalty("beta_cov", terms["kl_cov"], cfg.xi_cov, cfg.lr_beta_cov,
                                  cfg.beta_cov_max)
        else:
            loss = loss + penalty("beta", terms["kl"], cfg.xi, cfg.lr_beta, cfg.beta_max)
    else:
        loss = next(iter(terms.values())).new_zeros(())
    # -- adversarial step, Eq. (8) ---------------------------------------------
    if cfg.adversarial_kl:
        separate = cfg.adversarial_kl_form == "separate"
        # beta_tilde takes Eq. (65)'s step only under "dual"; otherwise it is scheduled
        loss = loss + penalty("beta_tilde", terms["kl_adv_mean" if separate else "kl_adv"],
                              cfg.xi_adv, cfg.lr_beta_tilde, cfg.beta_tilde_max,
                              ascend=cfg.beta_tilde_schedule == "dual")
        if separate:
            loss = loss + penalty("beta_tilde_cov", terms["kl_adv_cov"], cfg.xi_cov,
                                  cfg.lr_beta_cov, cfg.beta_cov_max)
    if cfg.adversarial_mle:
        loss = loss - terms["mle_adv"]
    return loss, beta


class MStep:
    """Runs M-steps with persistent Lagrange multipliers (``beta*``), Eqs. (62)-(66).

    Multipliers: ``beta`` (full vanilla KL), ``beta_mean`` and ``beta_cov``
    (decoupled vanilla KL), ``beta_tilde`` (adversarial KL, or its mean part under
    ``adversarial_kl_form="separate"``) and ``beta_tilde_cov`` (its covariance part
    under ``"separate"``). They are 0-dimensional tensors and start at 0, except a
    scheduled $\tilde\beta$ (``beta_tilde_schedule`` ``"fixed"`` or ``"step"``), which starts at
    its value in the attack's first epoch; :meth:`state_dict` / :meth:`load_state_dict`
    checkpoint them.
    """

    MULTIPLIERS: tuple[str, ...] = ("beta", "beta_mean", "beta_cov", "beta_tilde", "beta_tilde_cov")
    LATER: tuple[str, ...] = ("beta_tilde_cov",)
    """Multipliers added after checkpoints were first written; a state without them reads them as 0."""

    def __init__(self, config: MStepConfig | None = None):
        config = MStepConfig() if config is None else config
        if not isinstance(config, MStepConfig):
            raise TypeError(f"config must be an MStepConfig; got {type(config).__name__}")
        self.config = config
        self._compiled = None   # (key, compiled _fused_terms) under loss_impl="compiled"
        self.reset()

    def reset(self) -> None:
        """Set every multiplier to 0, and a scheduled $\tilde\beta$ to its value in the attack's
        first epoch (:meth:`schedule_beta_tilde`), so that ``fixed`` holds from the first update."""
        for name in self.MULTIPLIERS:
            setattr(self, name, torch.zeros((), dtype=torch.float64))
        self.schedule_beta_tilde(0)

    def state_dict(self) -> dict[str, Tensor]:
        return {name: getattr(self, name).clone() for name in self.MULTIPLIERS}

    def load_state_dict(self, state: dict[str, Tensor]) -> None:
        state = {**{name: torch.zeros((), dtype=torch.float64) for name in self.LATER}, **state}
        missing = set(self.MULTIPLIERS) - set(state)
        if missing:
            raise ValueError(f"state lacks multipliers {sorted(missing)}")
        for name in self.MULTIPLIERS:
            setattr(self, name, torch.as_tensor(state[name], dtype=torch.float64).clone().reshape(()))

    def _multipliers(self) -> dict[str, Tensor]:
        """Every multiplier now, by name (not copied: :func:`_assemble` does not change them)."""
        return {name: getattr(self, name) for name in self.MULTIPLIERS}

    def beta_tilde_at(self, epochs_of_attack: int) -> float:
        r"""The scheduled $\tilde\beta$ in the attack's epoch ``epochs_of_attack`` (0 = the first
        epoch of the eps ramp; earlier epochs count as 0): ``beta_tilde_value`` under ``fixed``,
        ``min((k // beta_tilde_every + 1) * beta_tilde_value, beta_tilde_max)`` under ``step``."""
        cfg = self.config
        if cfg.beta_tilde_schedule == "dual":
            raise ValueError("beta_tilde_schedule='dual' sets beta_tilde by Eq. (65), not by epoch")
        if cfg.beta_tilde_schedule == "fixed":
            return float(cfg.beta_tilde_value)
        steps = max(int(epochs_of_attack), 0) // cfg.beta_tilde_every + 1
        return float(min(steps * cfg.beta_tilde_value, cfg.beta_tilde_max))

    def schedule_beta_tilde(self, epochs_of_attack: int) -> None:
        r"""Set $\tilde\beta$ for the coming epoch (:meth:`beta_tilde_at`); a no-op under ``dual``
        and without the adversarial KL of Eq. (8) (CVPO's $\tilde\beta$ stays 0)."""
        if self.config.beta_tilde_schedule != "dual" and self.config.adversarial_kl:
            self.beta_tilde = torch.tensor(self.beta_tilde_at(epochs_of_attack), dtype=torch.float64)

    def _adversarial_kl(self, ref: CholeskyGaussian, new_adv: CholeskyGaussian) -> Tensor:
        r"""The KL of the $\tilde\xi$ constraint of Eq. (8), full or decoupled, mean over states."""
        if self.config.adversarial_kl_form == "full":
            return kl_full(ref, new_adv).mean()
        return kl_mean(ref, new_adv).mean() + kl_cov(ref, new_adv).mean()   # decoupled, separate

    def _adversarial_mle(self, old: CholeskyGaussian, new_adv: CholeskyGaussian,
                         actions: Tensor, weights: Tensor) -> Tensor:
        r"""$\mathbb{E}_{q^*}\log\pi_\theta(a|\nu(s))$ of Eq. (8): full, decoupled, or its mean part."""
        form = self.config.adversarial_mle_form
        if form == "full":
            return weighted_log_likelihood(new_adv, actions, weights)
        mean_part = weighted_log_likelihood(CholeskyGaussian(new_adv.mean, old.scale_tril),
                                            actions, weights)
        if form == "mean":
            return mean_part
        return mean_part + weighted_log_likelihood(CholeskyGaussian(old.mean, new_adv.scale_tril),
                                                   actions, weights)

    def _terms_fn(self, cfg: MStepConfig, actor: nn.Module):
        """:func:`_fused_terms` for ``cfg`` and ``actor``: eager, or compiled once per process
        (``torch.compile`` recompiles by itself for a new input shape)."""
        fn = functools.partial(_fused_terms, cfg, actor)
        if cfg.loss_impl != "compiled":
            return fn
        key = (cfg, id(actor))
        if self._compiled is None or self._compiled[0] != key:
            self._compiled = (key, torch.compile(fn, dynamic=False))
        return self._compiled[1]

    def _batch(self, actor: nn.Module, actor_old: nn.Module, states, actions, weights,
               perturbed_states, adversarial: bool):
        """Check an M-step's inputs; return ``(config, states, actions, weights, old, inputs, forward)``.

        ``old`` is $\\pi_{\\theta_i}(\\cdot|s)$; ``forward()`` evaluates $\\pi_\\theta$ at s and at
        $\\nu(s)$ in one batch, ``(new, new_adv)`` (``new_adv`` is ``None`` without Eq. 8).
        """
        cfg = self.config
        if not isinstance(adversarial, bool):
            raise TypeError(f"adversarial must be a bool; got {adversarial!r}")
        if not adversarial and cfg.robust:   # the same multipliers, without Eq. (8)
            cfg = dataclasses.replace(cfg, vanilla_step=True, adversarial_mle=False,
                                      adversarial_kl=False)
        if actor_old is actor:
            raise ValueError("actor_old must be a separate snapshot of the policy (pi_theta_i), "
                             "not the actor being updated")
        dtype = next(actor.parameters()).dtype
        states = _as_float_tensor("states", states, dtype, 2)
        actions = _as_float_tensor("actions", actions, dtype, 3)
        weights = _as_float_tensor("weights", weights, dtype, 2)
        N, K = actions.shape[:2]
        if states.shape[0] != N or weights.shape != (N, K):
            raise ValueError(f"need states (N, d_s), actions (N, K, d_a), weights (N, K); got "
                             f"{tuple(states.shape)}, {tuple(actions.shape)}, {tuple(weights.shape)}")
        if bool((weights < 0).any()) or \
                float((weights.sum(-1) - 1.0).abs().max()) > 1e-3:
            raise ValueError("weights must be non-negative with rows summing to 1 "
                             "(the normalised q* of Algorithm 2, line 15)")
        if cfg.robust:
            if perturbed_states is None:
                raise ValueError("this M-step has an adversarial term (Eq. 8) and needs "
                                 "perturbed_states = nu(s)")
            perturbed_states = _as_float_tensor("perturbed_states", perturbed_states, dtype, 2)
            if perturbed_states.shape != states.shape:
                raise ValueError(f"perturbed_states must have the shape of states "
                                 f"{tuple(states.shape)}; got {tuple(perturbed_states.shape)}")
        elif perturbed_states is not None:
            raise ValueError("perturbed_states given to an M-step without an adversarial term; "
                             "use MStepConfig.safer() or an ablation to use them")

        with torch.no_grad():
            old = actor_old.distribution(states).detach()
        inputs = torch.cat([states, perturbed_states]) if cfg.robust else states

        def forward() -> tuple[CholeskyGaussian, CholeskyGaussian | None]:
            both = actor.distribution(inputs)
            if not cfg.robust:
                return both, None
            return (CholeskyGaussian(both.mean[:N], both.scale_tril[:N]),
                    CholeskyGaussian(both.mean[N:], both.scale_tril[N:]))

        return cfg, states, actions, weights, old, inputs, forward

    def _terms(self, cfg: MStepConfig, old: CholeskyGaussian, new: CholeskyGaussian,
               new_adv: CholeskyGaussian | None, actions: Tensor, weights: Tensor
               ) -> dict[str, Tensor]:
        r"""One iteration's terms of Eq. (62) under ``loss_impl="terms"``, each by its own
        closed form (:func:`kl_mean`, :func:`kl_cov`, :func:`kl_full`,
        :func:`weighted_log_likelihood`), named as :func:`_assemble` takes them.

        The order they are made in (vanilla KL, vanilla likelihood, adversarial KL, adversarial
        likelihood) is part of the numbers: autograd sums the gradients that flow into a tensor
        several terms share in an order set by when the terms were made, so making the
        likelihood first changes the last bits (``tests/test_mstep_digests.py`` catches it).
        """
        terms: dict[str, Tensor] = {}
        # -- vanilla M-step, Eq. (7) -------------------------------------------
        if cfg.vanilla_step:
            if cfg.vanilla_kl == "decoupled":
                terms["kl_mean"], terms["kl_cov"] = kl_mean(old, new).mean(), kl_cov(old, new).mean()
                terms["mle"] = weighted_log_likelihood(CholeskyGaussian(new.mean, old.scale_tril),
                                                       actions, weights) \
                    + weighted_log_likelihood(CholeskyGaussian(old.mean, new.scale_tril),
                                              actions, weights)
            else:
                terms["kl"] = kl_full(old, new).mean()
                terms["mle"] = weighted_log_likelihood(new, actions, weights)
        # -- adversarial step, Eq. (8) -----------------------------------------
        if cfg.adversarial_kl:
            ref = new.detach() if cfg.stop_gradient else old
            if cfg.adversarial_kl_form == "separate":
                terms["kl_adv_mean"] = kl_mean(ref, new_adv).mean()
                terms["kl_adv_cov"] = kl_cov(ref, new_adv).mean()
            else:
                terms["kl_adv"] = self._adversarial_kl(ref, new_adv)
        if cfg.adversarial_mle:
            terms["mle_adv"] = self._adversarial_mle(old, new_adv, actions, weights)
        return terms

    def update(self, actor: nn.Module, actor_old: nn.Module, optimizer: torch.optim.Optimizer,
               states: Tensor, actions: Tensor, weights: Tensor,
               perturbed_states: Tensor | None = None, adversarial: bool = True
               ) -> dict[str, float]:
        r"""Run ``config.iterations`` steps of the configured M-step; return diagnostics.

        Each iteration is Algorithm 2, lines 19-20: the multipliers' step of Eqs. (64)-(65),
        then one optimizer step on $-L$ of Eq. (62) (Eq. 66). :meth:`terms` evaluates the
        same objective without stepping.

        Parameters
        ----------
        actor:
            $\pi_\theta$ (a :class:`~safer_lit.networks.GaussianActor`), updated in place.
        actor_old:
            $\pi_{\theta_i}$, a separate frozen snapshot: the policy the E-step
            sampled from. It is the reference of every trust region.
        optimizer:
            Optimizer over ``actor``'s parameters (Table 4 "actor learning rate").
        states, actions, weights:
            The E-step's batch: ``(N, d_s)``, ``(N, K, d_a)`` sampled from
            ``actor_old``, and $q^*$ ``(N, K)`` with rows summing to 1
            (tensors, or numpy arrays such as ``estep.optimal_weights``'s).
        perturbed_states:
            $\nu(s)$, ``(N, d_s)``. It is required exactly when the adversarial
            step is on, and it is held fixed over the iterations (Algorithm 2,
            line 17, computes it once before the loop). For Algorithm 1, which
            attacks at every iteration, call with ``iterations=1`` repeatedly.
        adversarial:
            ``False`` runs the vanilla M-step of Eq. (7) alone, whatever the config's
            adversarial and ablation switches, and takes no ``perturbed_states``: the
            update before the attack starts (epochs up to $T_s$ of Eq. 67), when the
            public precursor makes no adversarial data at all.

        Returns
        -------
        Floats. From the last iteration: ``loss`` ($-L$), ``mle``
        ($\mathbb{E}_{q^*}\log\pi_\theta(a|s)$) and ``mle_adv``. Measured *after*
        the update: ``kl``, ``kl_mean``, ``kl_cov`` (old vs new at s) and ``kl_adv``
        (the adversarial KL in the configured form, ``nan`` without perturbed
        states). Also every multiplier's value after the update.
        """
        cfg, states, actions, weights, old, inputs, forward = self._batch(
            actor, actor_old, states, actions, weights, perturbed_states, adversarial)
        params = [p for p in actor.parameters() if p.requires_grad]
        nan = float("nan")
        loss_value = mle_value = mle_adv_value = nan
        if cfg.loss_impl == "terms":   # term by term (networks.kl_* and weighted_log_likelihood)
            def iteration_terms() -> tuple[dict[str, Tensor], CholeskyGaussian]:
                new, new_adv = forward()
                return self._terms(cfg, old, new, new_adv, actions, weights), new
        else:                          # "fused" / "compiled": from the particles' moments
            n = actions.shape[0]
            moments = _Moments(old, actions, weights, 2 if cfg.robust else 1).tensors
            fused_terms = self._terms_fn(cfg, actor)

            def iteration_terms() -> tuple[dict[str, Tensor], CholeskyGaussian]:
                terms, mean, L = fused_terms(n, inputs, **moments)
                return terms, CholeskyGaussian(mean[:n], L[:n])
        for it in range(cfg.iterations):
            terms, new = iteration_terms()
            loss, beta = _assemble(cfg, terms, self._multipliers())
            for name, value in beta.items():
                setattr(self, name, value)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
            optimizer.step()
            if it == cfg.iterations - 1:   # diagnostics of the last iteration only
                loss_value = float(loss.detach())
                if cfg.adversarial_mle:
                    mle_adv_value = float(terms["mle_adv"].detach())
                with torch.no_grad():
                    mle_value = float(weighted_log_likelihood(new, actions, weights))

        with torch.no_grad():
            new, new_adv = forward()
            out = {"loss": loss_value, "mle": mle_value, "mle_adv": mle_adv_value,
                   "kl": float(kl_full(old, new).mean()),
                   "kl_mean": float(kl_mean(old, new).mean()),
                   "kl_cov": float(kl_cov(old, new).mean()), "kl_adv": nan}
            if new_adv is not None:
                ref = new if cfg.stop_gradient else old
                out["kl_adv"] = float(self._adversarial_kl(ref, new_adv))
        out.update({name: float(getattr(self, name)) for name in self.MULTIPLIERS})
        return out

    def terms(self, actor: nn.Module, actor_old: nn.Module, states: Tensor, actions: Tensor,
              weights: Tensor, perturbed_states: Tensor | None = None, adversarial: bool = True
              ) -> dict[str, float]:
        r"""Every term of Eq. (62) at the current $\theta$, by the code path of :meth:`update`;
        no policy step, and the multipliers are left as they are.

        The inputs are those of :meth:`update`. Returns floats, each a mean over the N states:

        * ``mle``: $\mathbb{E}_{q^*}\log\pi_\theta(a|s)$; ``mle_mean`` and ``mle_cov``: its
          decoupled parts $\log\mathcal N(a;\mu_\theta,\Sigma_i)$ and
          $\log\mathcal N(a;\mu_i,\Sigma_\theta)$, which the loss uses under
          ``vanilla_kl="decoupled"``;
        * ``kl``, ``kl_mean``, ``kl_cov``: $D_{KL}(\pi_{\theta_i}(\cdot|s)\|\pi_\theta(\cdot|s))$,
          full and its two parts (bounds ``xi`` / ``xi_cov``);
        * ``mle_adv``: the adversarial likelihood of Eq. (8) in the configured form;
          ``kl_adv``: the adversarial KL in the configured form, and ``kl_adv_full``,
          ``kl_adv_mean``, ``kl_adv_cov`` (its full KL and parts, against the configured
          reference); all ``nan`` without an adversarial term;
        * every multiplier now (``beta``, ``beta_mean``, ...) and after the step of
          Eqs. (64)-(65) that the next :meth:`update` takes first (``beta_mean_next``, ...);
        * ``loss``: $-L$ without its constants, at the stepped multipliers: exactly the
          ``loss`` that ``update`` with ``iterations=1`` reports (and minimises) on the same
          inputs under ``loss_impl="terms"`` (the fused forms reach it by other roundings); ``lagrangian``: $L(\theta, \beta, \tilde\beta)$ of Eq. (62) itself, the
          constants $\beta\xi$ included, at the same multipliers.
        """
        cfg, states, actions, weights, old, inputs, forward = self._batch(
            actor, actor_old, states, actions, weights, perturbed_states, adversarial)
        nan = float("nan")
        with torch.no_grad():
            new, new_adv = forward()
            loss, beta = _assemble(cfg, self._terms(cfg, old, new, new_adv, actions, weights),
                                   self._multipliers())
            out = {"loss": float(loss),
                   "mle": float(weighted_log_likelihood(new, actions, weights)),
                   "mle_mean": float(weighted_log_likelihood(
                       CholeskyGaussian(new.mean, old.scale_tril), actions, weights)),
                   "mle_cov": float(weighted_log_likelihood(
                       CholeskyGaussian(old.mean, new.scale_tril), actions, weights)),
                   "kl": float(kl_full(old, new).mean()),
                   "kl_mean": float(kl_mean(old, new).mean()),
                   "kl_cov": float(kl_cov(old, new).mean()),
                   "mle_adv": nan, "kl_adv": nan, "kl_adv_full": nan, "kl_adv_mean": nan,
                   "kl_adv_cov": nan}
            if new_adv is not None:
                ref = new if cfg.stop_gradient else old
                out.update(mle_adv=float(self._adversarial_mle(old, new_adv, actions, weights)),
                           kl_adv=float(self._adversarial_kl(ref, new_adv)),
                           kl_adv_full=float(kl_full(ref, new_adv).mean()),
                           kl_adv_mean=float(kl_mean(ref, new_adv).mean()),
                           kl_adv_cov=float(kl_cov(ref, new_adv).mean()))
        # the constants of Eq. (62): each active multiplier times its bound
        bounds = {"beta": cfg.xi, "beta_mean": cfg.xi, "beta_cov": cfg.xi_cov,
                  "beta_tilde": cfg.xi_adv, "beta_tilde_cov": cfg.xi_cov}
        active = []
        if cfg.vanilla_step:
            active += ["beta_mean", "beta_cov"] if cfg.vanilla_kl == "decoupled" else ["beta"]
        if cfg.adversarial_kl:
            active += ["beta_tilde"] + (["beta_tilde_cov"]
                                        if cfg.adversarial_kl_form == "separate" else [])
        out["lagrangian"] = -out["loss"] + sum(float(beta[n]) * bounds[n] for n in active)
        for name in self.MULTIPLIERS:
            out[name] = float(getattr(self, name))
            out[f"{name}_next"] = float(beta[name])
        return out
