r"""Actors and critics of both learners, Appendix B.1 and B.3.2.

Off-policy (CVPO, SAFER):

* :class:`GaussianActor`, the policy $\pi_\theta(a|s) = \mathcal{N}(\mu_\theta(s),
  L_\theta(s) L_\theta(s)^\top)$: a full-covariance Gaussian with a state-dependent
  Cholesky factor and a tanh-squashed mean, so $\mu_\theta(s) \in [-1, 1]^{d_a}$.
* :class:`CholeskyGaussian`, a batch of such Gaussians with the operations the
  E-step, the M-step and the attackers need: ``log_prob`` of K particles per
  state, sampling, and the closed-form KL divergences :func:`kl_full`,
  :func:`kl_mean`, :func:`kl_cov`.
* :class:`QEnsemble`, a critic made of ``n_members`` MLPs whose weights are
  stacked so that all members run in one batched matmul. The reward critic is
  an ensemble of 2 with a min backup; the cost critic has one member.
* :func:`td_target`, :func:`critic_loss`, :func:`polyak_update`, Eqs. (58)-(61):

  $$y_f = f + \gamma (1 - d)\, \mathbb{E}_{a' \sim \pi}[Q'_f(s', a')],\quad
  \mathcal{L}(\phi_f) = \mathbb{E}_{\mathcal{D}}\big[(Q_f(s, a) - y_f)^2\big],\quad
  \phi'_f \leftarrow \rho\,\phi'_f + (1 - \rho)\,\phi_f,$$

  for the reward ($f = r$) and the cost ($f = c$) critic, $Q'$ the target critic.

On-policy (PPOL, SA-PPOL, ADV-PPOL; the update is :mod:`safer_lit.ppo`):

* :class:`DiagonalGaussianActor`, $\pi_\theta(\cdot|s) = \mathcal{N}(\tanh(f_\theta(s)),
  \mathrm{diag}(\sigma^2))$ with a learnable, state-independent $\log\sigma$ (B.3.2),
  returning the same :class:`CholeskyGaussian` (with a diagonal factor).
* :class:`ValueCritic`, the two state-value critics $(V_r, V_c)$, and :func:`value_loss`,
  their regression on the returns $\hat R$ of GAE (:mod:`safer_lit.rollout`).

Why a full-covariance Cholesky Gaussian (and not a diagonal one)
----------------------------------------------------------------
The public CVPO code, on which SAFER is built, uses it, and so does MPO, whose
decoupled M-step (a separate trust region for the mean and for the covariance)
CVPO inherits. A diagonal Gaussian is the special case with zero off-diagonal
entries, so nothing is lost. The cost is a few ``d_a x d_a`` triangular solves
per state, with ``d_a <= 8`` here: negligible next to the MLPs. Every KL and
log-density below is computed in closed form from the Cholesky factors, so the
decoupled KL is exact, not an approximation.

Actions sampled from the Gaussian are *not* squashed or clipped: only the mean is
bounded. The environments clip actions to [-1, 1] (as the public CVPO code
relies on), and ``log_prob`` is the density of the unsquashed Gaussian, which is
what the E-step's weights (Eq. 5) and the M-step's likelihood (Eq. 7) refer to.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from ._checks import check_float

__all__ = ["CholeskyGaussian", "GaussianActor", "QEnsemble", "kl_full", "kl_mean", "kl_cov",
           "td_target", "critic_loss", "polyak_update", "make_target", "adam",
           "DiagonalGaussianActor", "ValueCritic", "value_loss"]

_LOG_2PI = math.log(2.0 * math.pi)


def _solve_lower(L: Tensor, B: Tensor) -> Tensor:
    """``L^{-1} B`` for lower-triangular ``L`` (batched)."""
    return torch.linalg.solve_triangular(L, B, upper=False)


def _half_log_det(L: Tensor) -> Tensor:
    """``0.5 log det(L L^T) = sum(log diag L)``."""
    return L.diagonal(dim1=-2, dim2=-1).log().sum(-1)


# -----------------------------------------------------------------------------
# A batch of Gaussians and their KL divergences
# -----------------------------------------------------------------------------

class CholeskyGaussian:
    r"""A batch of B Gaussians $\mathcal{N}(\mu_b, L_b L_b^\top)$ over $\mathbb{R}^{d_a}$.

    ``mean`` has shape ``(B, d_a)`` and ``scale_tril`` ``(B, d_a, d_a)`` (lower
    triangular with a positive diagonal). :meth:`to_torch` gives the equivalent
    ``torch.distributions.MultivariateNormal``; this class exists because the
    E-step and M-step need the density of K particles *per state*, shape
    ``(B, K, d_a)``, which it evaluates with one batched triangular solve.
    """

    __slots__ = ("mean", "scale_tril")

    def __init__(self, mean: Tensor, scale_tril: Tensor):
        if mean.dim() != 2 or scale_tril.shape != (*mean.shape, mean.shape[-1]):
            raise ValueError(f"mean must be (B, d) and scale_tril (B, d, d); got "
                             f"{tuple(mean.shape)} and {tuple(scale_tril.shape)}")
        self.mean = mean
        self.scale_tril = scale_tril

    @property
    def batch_size(self) -> int:
        return self.mean.shape[0]

    @property
    def act_dim(self) -> int:
        return self.mean.shape[-1]

    @property
    def covariance(self) -> Tensor:
        """$\\Sigma = L L^\\top$, shape ``(B, d_a, d_a)``."""
        return self.scale_tril @ self.scale_tril.transpose(-1, -2)

    def detach(self) -> CholeskyGaussian:
        """The same distributions with gradients stopped (the ``sg[.]`` of Appendix B.1)."""
        return CholeskyGaussian(self.mean.detach(), self.scale_tril.detach())

    def to_torch(self) -> torch.distributions.MultivariateNormal:
        return torch.distributions.MultivariateNormal(self.mean, scale_tril=self.scale_tril)

    def log_prob(self, actions: Tensor) -> Tensor:
        r"""$\log \pi(a|s)$ of ``actions`` ``(B, d_a)`` -> ``(B,)``, or ``(B, K, d_a)`` -> ``(B, K)``.

        Row b of ``actions`` is scored under distribution b.
        """
        single = actions.dim() == 2
        if single:
            actions = actions.unsqueeze(1)
        if actions.dim() != 3 or actions.shape[0] != self.batch_size \
                or actions.shape[-1] != self.act_dim:
            raise ValueError(f"actions must be (B, d) or (B, K, d) with B={self.batch_size}, "
                             f"d={self.act_dim}; got {tuple(actions.shape)}")
        diff = (actions - self.mean.unsqueeze(1)).transpose(-1, -2)      # (B, d, K)
        maha = _solve_lower(self.scale_tril, diff).square().sum(-2)      # (B, K)
        out = -0.5 * maha - _half_log_det(self.scale_tril).unsqueeze(-1) \
            - 0.5 * self.act_dim * _LOG_2PI
        return out.squeeze(1) if single else out

    def rsample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` reparameterised samples per distribution, shape ``(B, n, d_a)``."""
        noise = torch.randn(self.batch_size, n, self.act_dim, generator=generator,
                            dtype=self.mean.dtype, device=self.mean.device)
        return self.mean.unsqueeze(1) + noise @ self.scale_tril.transpose(-1, -2)

    def sample(self, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` samples per distribution, shape ``(B, n, d_a)``, without gradient."""
        with torch.no_grad():
            return self.rsample(n, generator)

    def entropy(self) -> Tensor:
        return 0.5 * self.act_dim * (1.0 + _LOG_2PI) + _half_log_det(self.scale_tril)


def _check_pair(p: CholeskyGaussian, q: CholeskyGaussian) -> None:
    if p.mean.shape != q.mean.shape:
        raise ValueError(f"KL needs two batches of the same shape; got {tuple(p.mean.shape)} "
                         f"and {tuple(q.mean.shape)}")


def _kl_cov_part(p: CholeskyGaussian, q: CholeskyGaussian) -> Tensor:
    """Covariance part of KL(p || q): 0.5 [tr(Sigma_q^-1 Sigma_p) - d + log |Sigma_q| / |Sigma_p|]."""
    trace = _solve_lower(q.scale_tril, p.scale_tril).square().sum((-1, -2))  # tr(Sq^-1 Sp)
    log_det = 2.0 * (_half_log_det(q.scale_tril) - _half_log_det(p.scale_tril))
    return 0.5 * (trace - p.act_dim + log_det)


def _half_maha(L: Tensor, delta_mean: Tensor) -> Tensor:
    """0.5 dmu^T (L L^T)^-1 dmu per state, for ``delta_mean`` (B, d)."""
    return 0.5 * _solve_lower(L, delta_mean.unsqueeze(-1)).square().sum((-1, -2))


def kl_full(p: CholeskyGaussian, q: CholeskyGaussian) -> Tensor:
    r"""$D_{KL}(p \| q)$ per state, shape ``(B,)``.

    $$D_{KL} = \tfrac12\big[\mathrm{tr}(\Sigma_q^{-1}\Sigma_p) - d
      + (\mu_q-\mu_p)^\top \Sigma_q^{-1} (\mu_q-\mu_p) + \log\tfrac{|\Sigma_q|}{|\Sigma_p|}\big]$$

    In the M-step $p$ is the old policy $\pi_{\theta_i}$ and $q$ the new one
    $\pi_\theta$, the order of Eqs. (7) and (8).
    """
    _check_pair(p, q)
    return _kl_cov_part(p, q) + _half_maha(q.scale_tril, q.mean - p.mean)


def kl_mean(p: CholeskyGaussian, q: CholeskyGaussian) -> Tensor:
    r"""Mean part of the decoupled KL (MPO): $D_{KL}(\mathcal{N}(\mu_p,\Sigma_p)\,\|\,\mathcal{N}(\mu_q,\Sigma_p))$.

    $= \tfrac12 (\mu_q-\mu_p)^\top \Sigma_p^{-1} (\mu_q-\mu_p)$: the new mean,
    measured with the *old* covariance. Shape ``(B,)``.
    """
    _check_pair(p, q)
    return _half_maha(p.scale_tril, q.mean - p.mean)


def kl_cov(p: CholeskyGaussian, q: CholeskyGaussian) -> Tensor:
    r"""Covariance part of the decoupled KL (MPO): $D_{KL}(\mathcal{N}(\mu_p,\Sigma_p)\,\|\,\mathcal{N}(\mu_p,\Sigma_q))$.

    $= \tfrac12[\mathrm{tr}(\Sigma_q^{-1}\Sigma_p) - d + \log|\Sigma_q|/|\Sigma_p|]$. Shape ``(B,)``.

    The exact relation of the three KLs is
    ``kl_full(p, q) = kl_cov(p, q) + 0.5 (mu_q-mu_p)^T Sigma_q^{-1} (mu_q-mu_p)``,
    hence ``kl_full = kl_mean + kl_cov + 0.5 dmu^T (Sigma_q^{-1} - Sigma_p^{-1}) dmu``:
    the two parts sum to the full KL exactly when the covariances agree (or the
    means do), and otherwise differ by that cross term.
    """
    _check_pair(p, q)
    return _kl_cov_part(p, q)


# -----------------------------------------------------------------------------
# Actor
# -----------------------------------------------------------------------------

def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
    return nn.Sequential(*layers)


def _check_sizes(obs_dim: int, act_dim: int, hidden_sizes: Sequence[int]) -> tuple[int, ...]:
    for name, value in (("obs_dim", obs_dim), ("act_dim", act_dim)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
            raise ValueError(f"{name} must be a positive int; got {value!r}")
    hidden = tuple(hidden_sizes)
    if not hidden or any(isinstance(h, bool) or not isinstance(h, (int, np.integer)) or h <= 0
                         for h in hidden):
        raise ValueError(f"hidden_sizes must be a non-empty sequence of positive ints; "
                         f"got {hidden_sizes!r}")
    return tuple(int(h) for h in hidden)


INIT_STD = 0.5
"""The actor's initial std in every state and action dimension."""


def check_max_std(max_std: float | None, init_std: float = INIT_STD, name: str = "max_std") -> None:
    """Raise ``ValueError`` unless ``max_std`` is ``None`` or a finite number above
    ``init_std`` (the bound of :class:`GaussianActor` must leave room for its start)."""
    if max_std is not None and (isinstance(max_std, bool) or not isinstance(max_std, (int, float))
                                or not math.isfinite(max_std) or not init_std < max_std):
        raise ValueError(f"{name} must be None or a finite number > {init_std} (the actor's "
                         f"initial std); got {max_std!r}")


class GaussianActor(nn.Module):
    r"""$\pi_\theta(\cdot|s) = \mathcal{N}(\tanh(f_\mu(h)),\, L(h) L(h)^\top)$, $h$ = MLP(s).

    A shared ReLU trunk (Appendix B.3.2: two hidden layers of 256) feeds two
    linear heads: the mean (squashed by tanh into the action box [-1, 1]) and
    the ``d_a (d_a + 1) / 2`` entries of the lower-triangular Cholesky factor,
    whose diagonal is ``softplus(.) + min_std``. The Cholesky head starts at zero
    weight, so the initial policy has covariance ``init_std**2 * I`` in every state.

    ``shared_trunk=False`` gives the Cholesky head its own trunk (same sizes), so a loss
    on the mean alone cannot move the covariance through shared features. SAFER's
    smoothing terms act on the mean at perturbed states; through a shared trunk their
    large gradients widened the covariance (``safer_lit.offpolicy``, ``actor_trunk``).

    ``max_std`` (default ``None``: unbounded) bounds the covariance: the diagonal of L is
    ``min_std + (max_std - min_std) * sigmoid(.)`` and each off-diagonal entry is
    ``max_std * tanh(. / max_std)``, so every entry of L lies within ``max_std`` and the
    std of action dimension i is at most ``sqrt(i + 1) * max_std``. Not in the paper: an
    option against the widening of SAFER's policy (``safer_lit.offpolicy``,
    ``max_policy_std``; ``docs/offpolicy_findings.md``).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int] = (256, 256),
                 init_std: float = INIT_STD, min_std: float = 1e-3, shared_trunk: bool = True,
                 max_std: float | None = None):
        super().__init__()
        hidden = _check_sizes(obs_dim, act_dim, hidden_sizes)
        if not (math.isfinite(min_std) and math.isfinite(init_std) and 0 < min_std < init_std):
            raise ValueError(f"need 0 < min_std < init_std; got min_std={min_std}, "
                             f"init_std={init_std}")
        check_max_std(max_std, init_std)
        self.obs_dim, self.act_dim, self.min_std = int(obs_dim), int(act_dim), float(min_std)
        self.max_std = None if max_std is None else float(max_std)
        self.trunk = _mlp((self.obs_dim, *hidden))
        self.mean_head = nn.Linear(hidden[-1], self.act_dim)
        n_tril = self.act_dim * (self.act_dim + 1) // 2
        self.chol_head = nn.Linear(hidden[-1], n_tril)
        rows, cols = torch.tril_indices(self.act_dim, self.act_dim)
        self.register_buffer("_tril_flat", rows * self.act_dim + cols, persistent=False)
        self.register_buffer("_is_diag", rows == cols, persistent=False)
        with torch.no_grad():
            self.chol_head.weight.zero_()
            bias = torch.zeros(n_tril)
            if self.max_std is None:
                # inverse softplus, so that softplus(bias) + min_std = init_std on the diagonal
                bias[rows == cols] = math.log(math.expm1(init_std - min_std))
            else:   # inverse sigmoid of the same diagonal
                frac = (init_std - min_std) / (self.max_std - min_std)
                bias[rows == cols] = math.log(frac / (1.0 - frac))
            self.chol_head.bias.copy_(bias)
        if not isinstance(shared_trunk, bool):
            raise TypeError(f"shared_trunk must be a bool; got {shared_trunk!r}")
        # built last, so the shared parts start from the same draws as a shared-trunk actor
        self.chol_trunk = None if shared_trunk else _mlp((self.obs_dim, *hidden))

    def _heads(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        h = self.trunk(obs)
        mean = torch.tanh(self.mean_head(h))
        raw = self.chol_head(h if self.chol_trunk is None else self.chol_trunk(obs))
        if self.max_std is None:
            raw = torch.where(self._is_diag, F.softplus(raw) + self.min_std, raw)
        else:
            span = self.max_std - self.min_std
            raw = torch.where(self._is_diag, torch.sigmoid(raw) * span + self.min_std,
                              torch.tanh(raw / self.max_std) * self.max_std)
        L = raw.new_zeros(raw.shape[0], self.act_dim * self.act_dim)
        L = L.index_copy(1, self._tril_flat, raw).view(-1, self.act_dim, self.act_dim)
        return mean, L

    def distribution(self, obs: Tensor) -> CholeskyGaussian:
        r"""$\pi_\theta(\cdot|s)$ for a batch ``obs`` of shape ``(B, d_s)``."""
        return CholeskyGaussian(*self._heads(obs))

    forward = distribution

    def mean_action(self, obs: Tensor) -> Tensor:
        r"""The deterministic action $\mu_\theta(s) \in [-1, 1]^{d_a}$, shape ``(B, d_a)``.

        Used by the attackers (Eq. 68) and by evaluation; it skips the Cholesky head.
        """
        return torch.tanh(self.mean_head(self.trunk(obs)))

    def sample(self, obs: Tensor, n: int, generator: torch.Generator | None = None) -> Tensor:
        """``n`` actions per state from $\\pi_\\theta(\\cdot|s)$, shape ``(B, n, d_a)``, no gradient."""
        with torch.no_grad():
            return self.distribution(obs).sample(n, generator)

    def act(self, obs, deterministic: bool = False,
            generator: torch.Generator | None = None) -> np.ndarray:
        """One action per observation for the environment loop (numpy in, numpy out)."""
        param = self.mean_head.weight
        x = torch.as_tensor(np.asarray(obs), dtype=param.dtype, device=param.device)
        single = x.dim() == 1
        x = x.reshape(1, -1) if single else x
        with torch.no_grad():
            a = self.mean_action(x) if deterministic else self.distribution(x).sample(1, generator)[:, 0]
        a = a.cpu().numpy()
        return a[0] if single else a

    def sample_one(self, obs: Tensor, generator: torch.Generator | None = None) -> Tensor:
        """One action from $\\pi_\\theta(\\cdot|s)$ for one state ``obs`` ``(1, d_s)``, shape ``(d_a,)``.

        The rollout loop's call: the same operations and generator draws as
        ``distribution(obs).sample(1, generator)[0, 0]``, hence the same bits
        (``tests/test_networks.py``), without the autograd bookkeeping
        (``inference_mode``) and the batch checks, which dominate at one state.
        """
        with torch.inference_mode():
            mean, L = self._heads(obs)
            noise = torch.randn(1, 1, self.act_dim, generator=generator, dtype=mean.dtype,
                                device=mean.device)
            return (mean.unsqueeze(1) + noise @ L.transpose(-1, -2))[0, 0]

    @staticmethod
    def log_prob(dist: CholeskyGaussian, actions: Tensor) -> Tensor:
        """``dist.log_prob(actions)``: ``(B, d_a)`` -> ``(B,)`` or ``(B, K, d_a)`` -> ``(B, K)``."""
        return dist.log_prob(actions)

    kl_full = staticmethod(kl_full)
    kl_mean = staticmethod(kl_mean)
    kl_cov = staticmethod(kl_cov)


# -----------------------------------------------------------------------------
# Critics
# -----------------------------------------------------------------------------

class QEnsemble(nn.Module):
    r"""``n_members`` critics $Q_j(s, a)$ evaluated together; ``forward`` returns $\min_j Q_j$.

    Each member is a ReLU MLP on $[s; a]$ (Appendix B.3.2: two hidden layers of
    256). The first layer is split into its observation and action blocks,
    $W_1 [s; a] = W_s s + W_a a$, so for the E-step's N states x K particles the
    observation block is computed once per state and broadcast over the K
    actions, and the ``(N K, d_s + d_a)`` concatenated input is never built.

    Members run in a Python loop of ``F.linear`` calls: the evaluation is compute-bound
    (about 1 GFLOP per member for the 256 x 256 layer over the E-step's particles), so
    stacking the members into one batched kernel per layer saves no work, and on one
    thread ``torch.baddbmm`` over stacked weights ran slower than the plain matmuls.

    Shapes: ``obs (..., d_s)`` with ``act (..., d_a)`` of the same leading shape,
    or ``obs (N, d_s)`` with ``act (N, K, d_a)`` (K particles per state); the
    value has the leading shape of ``act``.

    The reward critic is ``QEnsemble(..., n_members=2)`` (clipped double-Q: the
    min over two members is used both in the backup and in the E-step); the cost
    critic is ``QEnsemble(..., n_members=1)``, for which the min is the member
    itself (a min over cost critics would be optimistic about safety).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int] = (256, 256),
                 n_members: int = 2):
        super().__init__()
        hidden = _check_sizes(obs_dim, act_dim, hidden_sizes)
        if isinstance(n_members, bool) or not isinstance(n_members, (int, np.integer)) \
                or n_members <= 0:
            raise ValueError(f"n_members must be a positive int; got {n_members!r}")
        self.obs_dim, self.act_dim, self.n_members = int(obs_dim), int(act_dim), int(n_members)
        sizes = (self.obs_dim + self.act_dim, *hidden, 1)
        self.n_layers = len(sizes) - 1
        # weights[j * n_layers + l] is member j's layer l, shape (fan_out, fan_in) as in
        # nn.Linear (a little faster than (fan_in, fan_out) with torch.addmm)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for _ in range(self.n_members):
            for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
                bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation
                self.weights.append(nn.Parameter(torch.empty(fan_out, fan_in).uniform_(-bound, bound)))
                self.biases.append(nn.Parameter(torch.empty(fan_out).uniform_(-bound, bound)))

    def _member(self, j: int, obs: Tensor, act: Tensor, particles: bool) -> Tensor:
        base = j * self.n_layers
        W1, b1 = self.weights[base], self.biases[base]
        W_s, W_a = W1[:, : self.obs_dim], W1[:, self.obs_dim:]
        # The sums and ReLUs run in place on the fresh output of the preceding F.linear
        # (whose backward does not need its output): the same values with two fewer
        # (N K, H) temporaries per layer, which matters for the E-step's N x K particles.
        if particles:                                   # obs (N, d_s), act (N*K, d_a)
            N = obs.shape[0]
            hs = F.linear(obs, W_s, b1)                                        # (N, H)
            h = F.linear(act, W_a)
            h.view(N, -1, W1.shape[0]).add_(hs.unsqueeze(1))                   # (N, K, H)
        else:                                           # obs (M, d_s), act (M, d_a)
            h = F.linear(obs, W_s, b1)
            h.add_(F.linear(act, W_a))
        for layer in range(1, self.n_layers):
            h = F.linear(h.relu_(), self.weights[base + layer], self.biases[base + layer])
        return h.squeeze(-1)

    def members(self, obs: Tensor, act: Tensor) -> Tensor:
        """Every member's value, shape ``(E, *act.shape[:-1])``."""
        if obs.shape[-1] != self.obs_dim or act.shape[-1] != self.act_dim:
            raise ValueError(f"expected obs (..., {self.obs_dim}) and act (..., {self.act_dim}); "
                             f"got {tuple(obs.shape)} and {tuple(act.shape)}")
        if act.dim() == 3 and obs.dim() == 2 and obs.shape[0] == act.shape[0]:
            particles = True
            obs_flat, act_flat = obs, act.reshape(-1, self.act_dim)
        elif obs.shape[:-1] == act.shape[:-1]:
            particles = False
            obs_flat, act_flat = obs.reshape(-1, self.obs_dim), act.reshape(-1, self.act_dim)
        else:
            raise ValueError("obs and act must share leading dims, or be (N, d_s) and (N, K, d_a); "
                             f"got {tuple(obs.shape)} and {tuple(act.shape)}")
        q = [self._member(j, obs_flat, act_flat, particles) for j in range(self.n_members)]
        return torch.stack(q).view(self.n_members, *act.shape[:-1])

    def forward(self, obs: Tensor, act: Tensor) -> Tensor:
        r"""$\min_j Q_j(s, a)$, shape ``act.shape[:-1]``."""
        q = self.members(obs, act)
        return q[0] if self.n_members == 1 else q.amin(0)


def td_target(target_critic: QEnsemble, reward: Tensor, done: Tensor, obs_next: Tensor,
              next_actions: Tensor, gamma: float) -> Tensor:
    r"""Bellman target $y = f + \gamma (1 - d) \mathbb{E}_{a' \sim \pi}[Q'(s', a')]$, Eqs. (58)-(59).

    ``f`` is the reward r (Eq. 58) or the cost c (Eq. 59), ``Q'`` the *target*
    critic (min over its members), and ``d`` is ``done`` = **terminated only**:
    a time-limit truncation keeps ``d = 0`` and bootstraps, since the state
    after it has a value (Bullet-Safety-Gym episodes end only by truncation).

    ``next_actions`` are drawn by the caller from the current policy at s',
    shape ``(N, d_a)`` (one sample) or ``(N, K', d_a)`` (the K' values are
    averaged, a lower-variance estimate of the same expectation). The paper writes
    $\mathbb{E}_{a'\sim\pi}$ without saying how it is estimated. The public CVPO
    code uses one sample from the current actor, and this package's choice is
    the same, K' = 1: it is unbiased for the expectation and costs one
    (N, d_a) evaluation instead of N x K'. The min over members is taken per
    sample, before averaging.
    Returns shape ``(N,)``, without gradient.
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must lie in [0, 1); got {gamma!r}")
    with torch.no_grad():
        q_next = target_critic(obs_next, next_actions)
        if next_actions.dim() == 3:
            q_next = q_next.mean(-1)
        return reward + gamma * (1.0 - done.to(q_next.dtype)) * q_next


def critic_loss(critic: QEnsemble, obs: Tensor, act: Tensor, target: Tensor) -> Tensor:
    """Mean-squared Bellman error, Eqs. (58)-(59), summed over the ensemble's members.

    Each member regresses on the same (min-backed) target.
    """
    q = critic.members(obs, act)                      # (E, N)
    return (q - target.detach().unsqueeze(0)).square().mean(-1).sum()


def polyak_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    r"""$\phi' \leftarrow (1 - \tau)\phi' + \tau\phi$, Eq. (61) with $\rho = 1 - \tau$.

    The paper's $\rho$ weighs the *old target* (0.995 in the public code), so
    ``tau = 1 - rho``; ``tau = 1`` copies the source exactly.
    """
    if not 0.0 <= tau <= 1.0:
        raise ValueError(f"tau must lie in [0, 1]; got {tau!r}")
    tgt = [p.data for p in target.parameters()]
    src = [p.data for p in source.parameters()]
    if len(tgt) != len(src) or any(a.shape != b.shape for a, b in zip(tgt, src)):
        raise ValueError("target and source must have the same parameter shapes")
    with torch.no_grad():
        if tau == 1.0:
            torch._foreach_copy_(tgt, src)
        elif tau > 0.0:
            torch._foreach_lerp_(tgt, src, float(tau))


def adam(params, lr: float) -> torch.optim.Adam:
    """``torch.optim.Adam(params, lr)`` with the multi-tensor (``foreach``) step.

    On CPU torch defaults to a Python loop over the tensors; the ``foreach`` step
    does the same arithmetic per element, so the updates are bitwise the same
    (``tests/test_networks.py``), with fewer dispatches per step.
    """
    return torch.optim.Adam(params, lr=lr, foreach=True)


def make_target(module: nn.Module) -> nn.Module:
    """A frozen copy of ``module`` for target networks (updated only by :func:`polyak_update`)."""
    target = copy.deepcopy(module)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


# -----------------------------------------------------------------------------
# The on-policy actor and critics (B.3.2)
# -----------------------------------------------------------------------------

class DiagonalGaussianActor(nn.Module):
    r"""$\pi_\theta(\cdot|s) = \mathcal{N}(\tanh(f_\theta(s)),\ \mathrm{diag}(\sigma^2))$, $\log\sigma$ learnable, state-independent.

    This is the on-policy actor of B.3.2: the mean comes from a ReLU MLP (two
    hidden layers of 256), and the variances are "separate learnable
    parameters". ``distribution`` returns a :class:`~safer_lit.networks.CholeskyGaussian`
    with a diagonal factor, so ``log_prob``, ``entropy``, :func:`~safer_lit.networks.kl_full`
    and the attackers work unchanged. Sampled actions are not squashed. The
    environment clips them to [-1, 1], and ``log_prob`` is the density of the
    unsquashed Gaussian, so a rollout must store the *raw* sample.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden_sizes: Sequence[int] = (256, 256),
                 init_log_std: float = -0.5, log_std_bounds: tuple[float, float] = (-20.0, 2.0)):
        super().__init__()
        hidden = _check_sizes(obs_dim, act_dim, hidden_sizes)
        lo, hi = (check_float("log_std_bounds", b) for b in log_std_bounds)
        init_log_std = check_float("init_log_std", init_log_std)
        if not lo < init_log_std < hi:
            raise ValueError(f"need log_std_bounds[0] < init_log_std < log_std_bounds[1]; got "
                             f"{log_std_bounds} and {init_log_std}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.log_std_bounds = (lo, hi)
        self.trunk = _mlp((self.obs_dim, *hidden))
        self.mean_head = nn.Linear(hidden[-1], self.act_dim)
        self.log_std = nn.Parameter(torch.full((self.act_dim,), init_log_std))

    def mean_action(self, obs: Tensor) -> Tensor:
        r"""The deterministic action $\tanh(f_\theta(s)) \in [-1, 1]^{d_a}$, shape ``(B, d_a)``."""
        return torch.tanh(self.mean_head(self.trunk(obs)))

    def distribution(self, obs: Tensor) -> CholeskyGaussian:
        r"""$\pi_\theta(\cdot|s)$ for ``obs`` of shape ``(B, d_s)``."""
        mean = self.mean_action(obs)
        std = self.log_std.clamp(*self.log_std_bounds).exp()
        return CholeskyGaussian(mean, torch.diag_embed(std.expand_as(mean)))

    forward = distribution

    def act(self, obs, deterministic: bool = False,
            generator: torch.Generator | None = None) -> np.ndarray:
        """One action per observation for the environment loop (numpy in, numpy out)."""
        x = torch.as_tensor(np.asarray(obs), dtype=self.log_std.dtype)
        single = x.dim() == 1
        x = x.reshape(1, -1) if single else x
        with torch.no_grad():
            a = self.mean_action(x) if deterministic else self.distribution(x).sample(1, generator)[:, 0]
        a = a.numpy()
        return a[0] if single else a


class ValueCritic(nn.Module):
    r"""The two state-value critics $V_r(s)$ and $V_c(s)$ of PPO-Lagrangian, as two separate MLPs.

    Each net is ReLU MLP(s) -> scalar, with two hidden layers of 256 (B.3.2).
    ``forward(obs)`` returns ``(v_r, v_c)``, each of shape ``(B,)``. The nets are separate
    (no shared trunk), as in rsrl, so one Adam over both is the same as one Adam per critic.
    """

    def __init__(self, obs_dim: int, hidden_sizes: Sequence[int] = (256, 256)):
        super().__init__()
        hidden = _check_sizes(obs_dim, 1, hidden_sizes)
        self.obs_dim = int(obs_dim)
        self.v_r = nn.Sequential(_mlp((self.obs_dim, *hidden)), nn.Linear(hidden[-1], 1))
        self.v_c = nn.Sequential(_mlp((self.obs_dim, *hidden)), nn.Linear(hidden[-1], 1))

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        return self.v_r(obs).squeeze(-1), self.v_c(obs).squeeze(-1)

    def values(self, obs) -> tuple[np.ndarray, np.ndarray]:
        """``(V_r, V_c)`` of numpy observations ``(..., d_s)`` as float64 numpy arrays, without gradient."""
        param = self.v_r[-1].weight
        x = torch.as_tensor(np.asarray(obs), dtype=param.dtype)
        with torch.no_grad():
            v_r, v_c = self(x.reshape(-1, self.obs_dim))
        shape = x.shape[:-1]
        return (v_r.reshape(shape).double().numpy(), v_c.reshape(shape).double().numpy())


def value_loss(critic: ValueCritic, obs: Tensor, ret_r: Tensor, ret_c: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
    r"""$\mathrm{MSE}(V_r, \hat R_r) + \mathrm{MSE}(V_c, \hat R_c)$. Returns ``(total, loss_r, loss_c)``."""
    v_r, v_c = critic(obs)
    loss_r = (v_r - ret_r.detach()).square().mean()
    loss_c = (v_c - ret_c.detach()).square().mean()
    return loss_r + loss_c, loss_r, loss_c
