r"""On-policy rollouts of the PPO-Lagrangian learners, Appendix B.2.2: GAE, the rollout buffer, minibatches.

The on-policy baselines (PPOL, SA-PPOL, SA-PPOL(MC), ADV-PPOL) collect T steps x E envs
with the current policy, then score them with Generalised Advantage Estimation
(Schulman et al., 2016), for the reward and for the cost:

$$\delta_t = f_t + \gamma\, V_{next,t} - V(s_t),\qquad
  \hat A_t = \delta_t + \gamma\lambda\,(1 - \mathrm{cut}_t)\,\hat A_{t+1},\qquad
  \hat R_t = \hat A_t + V(s_t),$$

with $f$ the reward or the cost, and termination and truncation told apart
(:func:`gae`). The critics regress on $\hat R_t$, the GAE $\lambda$-returns (or, with
``value_target_lambda=1``, the discounted reward-to-go). The update of Eqs. (69)-(70)
(:mod:`safer_lit.ppo`) draws its minibatches from consecutive shuffled passes over the
epoch's samples (:func:`minibatch_stream`), and normalises the advantages over the whole
batch first (:func:`normalize_advantages`).

* :func:`act_and_values`: one rollout step, a raw action sample, its log-density and $(V_r, V_c)$.
* :func:`gae`, :func:`normalize_advantages`.
* :class:`RolloutBuffer`: stores T steps x E envs, runs GAE and yields seeded minibatches.
* :func:`minibatch_indices`, :func:`minibatch_stream`.

The actor and the value critics are :class:`safer_lit.networks.DiagonalGaussianActor` and
:class:`safer_lit.networks.ValueCritic`.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor, nn

from ._checks import check_choice, check_float, check_int
from .networks import ValueCritic

if TYPE_CHECKING:
    from .ppo import PPOConfig

__all__ = ["ADV_NORMS", "act_and_values", "gae", "normalize_advantages", "minibatch_indices",
           "minibatch_stream", "RolloutBuffer"]

ADV_NORMS: tuple[str, ...] = ("none", "center", "standardize")
"""Advantage normalisations over the epoch's batch (:func:`normalize_advantages`)."""


# -----------------------------------------------------------------------------
# One rollout step
# -----------------------------------------------------------------------------

def act_and_values(actor: nn.Module, critic: ValueCritic, obs,
                   generator: torch.Generator | None = None) -> dict[str, np.ndarray]:
    """One rollout step: a raw action sample, its log-density and ``(V_r, V_c)`` at ``obs`` ``(E, d_s)``.

    Returns numpy arrays ``action (E, d_a)`` (unclipped; clip it for the env,
    store it raw), ``logp (E,)``, ``v_r (E,)``, ``v_c (E,)``.
    """
    param = next(actor.parameters())
    x = torch.as_tensor(np.asarray(obs), dtype=param.dtype).reshape(-1, critic.obs_dim)
    with torch.no_grad():
        dist = actor.distribution(x)
        a = dist.sample(1, generator)[:, 0]
        logp = dist.log_prob(a)
        v_r, v_c = critic(x)
    return {"action": a.numpy(), "logp": logp.double().numpy(),
            "v_r": v_r.double().numpy(), "v_c": v_c.double().numpy()}


# -----------------------------------------------------------------------------
# GAE
# -----------------------------------------------------------------------------

def _as_float_array(name: str, x, shape: tuple[int, ...] | None = None) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    a = np.asarray(x, dtype=np.float64)
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got {a.shape}")
    return a


def _as_bool_array(name: str, x, shape: tuple[int, ...]) -> np.ndarray:
    if isinstance(x, Tensor):
        x = x.detach().cpu().numpy()
    a = np.asarray(x)
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}; got {a.shape}")
    return a.astype(bool)


def gae(rewards, values, last_value, terminated, truncated, gamma: float = 0.995,
        gae_lambda: float = 0.97, truncated_value=None) -> tuple[np.ndarray, np.ndarray]:
    r"""Generalised Advantage Estimation (Schulman et al., 2016) over a rollout of T steps (x E envs).

    $$\delta_t = f_t + \gamma\, V_{next,t} - V(s_t),\qquad
      \hat A_t = \delta_t + \gamma\lambda\,(1 - \mathrm{cut}_t)\,\hat A_{t+1},\qquad
      \hat R_t = \hat A_t + V(s_t),$$

    where $f$ is the reward or the cost, and the state after step t decides $V_{next,t}$:

    * **terminated** at t: $V_{next,t} = 0$. The episode ended in a terminal state, so no bootstrap.
    * **truncated** at t (time limit): $V_{next,t}$ = ``truncated_value[t]``, the value of
      the state the episode was cut at. The caller computes it from the final
      observation, since the next stored observation is the reset one.
    * otherwise: $V_{next,t} = V(s_{t+1})$ = ``values[t+1]``, or ``last_value`` at t = T - 1
      (the rollout ends mid-episode, so bootstrap from the state after it).

    $\mathrm{cut}_t$ = terminated or truncated. The λ-chain stops at an episode boundary.
    A step that is both terminated and truncated counts as terminated.

    Shapes: ``rewards``, ``values``, ``terminated``, ``truncated`` (and
    ``truncated_value``, read only where ``truncated``) are ``(T,)`` or ``(T, E)``.
    ``last_value`` is a scalar or ``(E,)``. It is read only for envs whose last step
    is not a cut, so it may be NaN elsewhere. Returns ``(advantages, returns)``
    as float64 arrays of the rewards' shape. ``returns`` are the critic's
    regression targets (λ-returns).
    """
    gamma = check_float("gamma", gamma, 0.0, 1.0)
    gae_lambda = check_float("gae_lambda", gae_lambda, 0.0, 1.0)
    r = _as_float_array("rewards", rewards)
    if r.ndim not in (1, 2) or r.shape[0] == 0:
        raise ValueError(f"rewards must have shape (T,) or (T, E) with T >= 1; got {r.shape}")
    shape = r.shape
    v = _as_float_array("values", values, shape)
    term = _as_bool_array("terminated", terminated, shape)
    trunc = _as_bool_array("truncated", truncated, shape) & ~term
    last = _as_float_array("last_value", last_value)
    if last.shape not in ((), shape[1:]):
        raise ValueError(f"last_value must be a scalar or have shape {shape[1:]}; got {last.shape}")
    next_v = np.empty(shape)
    next_v[:-1] = v[1:]
    next_v[-1] = last
    if trunc.any():
        if truncated_value is None:
            raise ValueError("a step is truncated: pass truncated_value, the value V(s_T) of the "
                             "state each truncated episode was cut at")
        next_v = np.where(trunc, _as_float_array("truncated_value", truncated_value, shape), next_v)
    next_v = np.where(term, 0.0, next_v)
    if not (np.isfinite(r).all() and np.isfinite(v).all() and np.isfinite(next_v).all()):
        raise ValueError("rewards, values and every bootstrap value that is used must be finite")
    delta = r + gamma * next_v - v
    coef = (gamma * gae_lambda) * ~(term | trunc)
    adv = np.empty(shape)
    if r.ndim == 1:                          # plain floats: ~5x faster than 0-d numpy ops
        running = 0.0
        d_list, c_list = delta.tolist(), coef.tolist()
        out = [0.0] * shape[0]
        for t in range(shape[0] - 1, -1, -1):
            running = d_list[t] + c_list[t] * running
            out[t] = running
        adv[:] = out
    else:
        running = np.zeros(shape[1:])
        for t in range(shape[0] - 1, -1, -1):
            running = delta[t] + coef[t] * running
            adv[t] = running
    return adv, adv + v


def normalize_advantages(adv: Tensor, mode: str) -> Tensor:
    """Normalise advantages over the whole batch: ``none``, ``center`` (minus the mean) or ``standardize``.

    ``standardize`` divides by the population std plus 1e-8. ``docs/onpolicy.md`` says
    why the cost advantages are only centred.
    """
    check_choice("mode", mode, ADV_NORMS)
    if mode == "none":
        return adv
    centred = adv - adv.mean()
    if mode == "center":
        return centred
    return centred / (adv.std(unbiased=False) + 1e-8)


# -----------------------------------------------------------------------------
# Rollout buffer and minibatches
# -----------------------------------------------------------------------------

def minibatch_indices(n: int, size: int, generator: torch.Generator | None = None) -> list[Tensor]:
    """One shuffled pass over ``range(n)`` in minibatches of ``size``: every index exactly once.

    The last minibatch holds the remainder when ``size`` does not divide ``n``.
    The permutation comes from ``generator`` (torch's global RNG if ``None``).
    """
    n, size = check_int("n", n), check_int("size", size)
    perm = torch.randperm(n, generator=generator)
    return list(perm.split(size))


def minibatch_stream(n: int, size: int, generator: torch.Generator | None) -> Iterator[Tensor]:
    """Endless minibatches: consecutive shuffled passes (a full batch is never shuffled)."""
    if size >= n:
        full = torch.arange(n)
        while True:
            yield full
    while True:
        yield from minibatch_indices(n, size, generator)


class RolloutBuffer:
    r"""On-policy storage for T steps x E envs, GAE for reward and cost, and seeded minibatches.

    Per step, :meth:`store` takes, for every env: the observation the policy acted on
    (for ADV-PPOL that is $\nu(s)$, Algorithm 5, line 3), the *raw* action sample,
    its log-density, r, c, $V_r(s)$, $V_c(s)$, terminated, truncated, and, at a truncation, the
    values of the state the episode was cut at. An optional extra observation
    goes in the ``obs_perturbed`` slot (``store_perturbed=True``).
    :meth:`finish` takes the values of the observations that follow the last stored step and
    runs :func:`gae` for reward and cost. :meth:`get` returns flat tensors in
    time-major order (index ``t * E + e``), and :meth:`minibatches` yields one
    seeded shuffled pass.
    """

    def __init__(self, obs_dim: int, act_dim: int, steps: int, n_envs: int = 1, *,
                 gamma: float = 0.995, gae_lambda: float = 0.97,
                 value_target_lambda: float | None = None, store_perturbed: bool = False,
                 seed: int = 0):
        self.obs_dim, self.act_dim = check_int("obs_dim", obs_dim), check_int("act_dim", act_dim)
        self.steps, self.n_envs = check_int("steps", steps), check_int("n_envs", n_envs)
        self.gamma = check_float("gamma", gamma, 0.0, 1.0)
        self.gae_lambda = check_float("gae_lambda", gae_lambda, 0.0, 1.0)
        self.value_target_lambda = None if value_target_lambda is None else \
            check_float("value_target_lambda", value_target_lambda, 0.0, 1.0)
        if not isinstance(store_perturbed, bool):
            raise TypeError(f"store_perturbed must be a bool; got {store_perturbed!r}")
        self.store_perturbed = store_perturbed
        self.generator = torch.Generator().manual_seed(check_int("seed", seed, 0))
        T, E = self.steps, self.n_envs
        self.obs = np.zeros((T, E, self.obs_dim), np.float32)
        self.act = np.zeros((T, E, self.act_dim), np.float32)
        self.obs_perturbed = np.zeros((T, E, self.obs_dim), np.float32) if store_perturbed else None
        for name in ("logp", "reward", "cost", "v_r", "v_c"):
            setattr(self, name, np.zeros((T, E)))
        self.final_v_r, self.final_v_c = np.full((T, E), np.nan), np.full((T, E), np.nan)
        self.terminated, self.truncated = np.zeros((T, E), bool), np.zeros((T, E), bool)
        self.reset()

    @classmethod
    def from_config(cls, config: PPOConfig, obs_dim: int, act_dim: int, steps: int,
                    n_envs: int = 1, **kwargs) -> RolloutBuffer:
        """A buffer with the config's ``gamma``, ``gae_lambda`` and ``value_target_lambda``."""
        return cls(obs_dim, act_dim, steps, n_envs, gamma=config.gamma,
                   gae_lambda=config.gae_lambda, value_target_lambda=config.value_target_lambda,
                   **kwargs)

    def reset(self) -> None:
        """Empty the buffer for the next epoch (the minibatch generator keeps its state)."""
        self.ptr = 0
        self._result: dict[str, np.ndarray] | None = None
        self.final_v_r.fill(np.nan)
        self.final_v_c.fill(np.nan)

    def __len__(self) -> int:
        return self.ptr * self.n_envs

    @property
    def full(self) -> bool:
        return self.ptr == self.steps

    def _per_env(self, name: str, x, trailing: tuple[int, ...] = ()) -> np.ndarray:
        if isinstance(x, Tensor):
            x = x.detach().cpu().numpy()
        a = np.asarray(x)
        want = (self.n_envs, *trailing)
        if a.shape != want:
            if self.n_envs == 1 and a.shape == trailing:
                a = a.reshape(want)
            else:
                raise ValueError(f"{name} must have shape {want}"
                                 + (f" or {trailing}" if self.n_envs == 1 else "")
                                 + f"; got {a.shape}")
        return a

    def store(self, obs, act, logp, reward, cost, v_r, v_c, terminated, truncated, *,
              final_v_r=None, final_v_c=None, obs_perturbed=None) -> None:
        """Append one step of every env. Shapes ``(E, ...)``, or unbatched when E = 1.

        ``final_v_r`` / ``final_v_c``: $V_r$, $V_c$ of the state reached by a truncated
        episode (its final observation, not the reset one), shape ``(E,)``. They are read only
        where ``truncated`` and required if any env is truncated.
        """
        if self.ptr >= self.steps:
            raise ValueError(f"the buffer is full ({self.steps} steps); call reset() first")
        if self._result is not None:
            raise ValueError("the buffer is finished; call reset() before storing a new rollout")
        t = self.ptr
        term = self._per_env("terminated", terminated).astype(bool)
        trunc = self._per_env("truncated", truncated).astype(bool)
        if (trunc & ~term).any():
            if final_v_r is None or final_v_c is None:
                raise ValueError("an env is truncated: pass final_v_r and final_v_c, the values of "
                                 "the state its episode was cut at")
            self.final_v_r[t] = self._per_env("final_v_r", final_v_r)
            self.final_v_c[t] = self._per_env("final_v_c", final_v_c)
        if self.store_perturbed:
            if obs_perturbed is None:
                raise ValueError("store_perturbed=True: pass obs_perturbed")
            self.obs_perturbed[t] = self._per_env("obs_perturbed", obs_perturbed, (self.obs_dim,))
        elif obs_perturbed is not None:
            raise ValueError("obs_perturbed given, but the buffer was built with store_perturbed=False")
        self.obs[t] = self._per_env("obs", obs, (self.obs_dim,))
        self.act[t] = self._per_env("act", act, (self.act_dim,))
        for name, value in (("logp", logp), ("reward", reward), ("cost", cost), ("v_r", v_r),
                            ("v_c", v_c)):
            getattr(self, name)[t] = self._per_env(name, value)
        self.terminated[t], self.truncated[t] = term, trunc
        self.ptr += 1

    def finish(self, last_v_r, last_v_c) -> None:
        """Run GAE for reward and cost over the stored steps.

        ``last_v_r`` / ``last_v_c``: $V_r$, $V_c$ of the observation after the last stored step,
        ``(E,)`` (or scalars for E = 1). They are used for envs whose last step is not a cut.
        """
        if self.ptr == 0:
            raise ValueError("the buffer is empty")
        n = self.ptr
        sl = slice(0, n)
        out: dict[str, np.ndarray] = {}
        for key, f, v, fv, last in (("r", self.reward, self.v_r, self.final_v_r, last_v_r),
                                    ("c", self.cost, self.v_c, self.final_v_c, last_v_c)):
            last = self._per_env(f"last_v_{key}", last).astype(np.float64)
            args = (f[sl], v[sl], last, self.terminated[sl], self.truncated[sl])
            adv, ret = gae(*args, gamma=self.gamma, gae_lambda=self.gae_lambda,
                           truncated_value=fv[sl])
            if self.value_target_lambda is not None and self.value_target_lambda != self.gae_lambda:
                ret = gae(*args, gamma=self.gamma, gae_lambda=self.value_target_lambda,
                          truncated_value=fv[sl])[1]
            out[f"adv_{key}"], out[f"ret_{key}"] = adv, ret
        self._result = out

    def get(self) -> dict[str, Tensor]:
        """The finished rollout as flat float32 tensors, index ``t * E + e``.

        Keys: ``obs, act, logp, adv_r, adv_c, ret_r, ret_c, v_r, v_c`` and
        ``obs_perturbed`` if stored. The advantages are raw here. :func:`~safer_lit.ppo.ppo_update`
        normalises them over the batch.
        """
        if self._result is None:
            raise ValueError("call finish(last_v_r, last_v_c) before get()")
        n = self.ptr
        flat = {"obs": self.obs[:n].reshape(-1, self.obs_dim),
                "act": self.act[:n].reshape(-1, self.act_dim),
                "logp": self.logp[:n].reshape(-1), "v_r": self.v_r[:n].reshape(-1),
                "v_c": self.v_c[:n].reshape(-1)}
        flat.update({k: v.reshape(-1) for k, v in self._result.items()})
        if self.store_perturbed:
            flat["obs_perturbed"] = self.obs_perturbed[:n].reshape(-1, self.obs_dim)
        return {k: torch.as_tensor(np.ascontiguousarray(v), dtype=torch.float32)
                for k, v in flat.items()}

    def minibatches(self, size: int) -> list[Tensor]:
        """One seeded shuffled pass over the stored samples in minibatches of ``size``.

        See :func:`minibatch_indices`. Each call draws a new permutation.
        """
        if self.ptr == 0:
            raise ValueError("the buffer is empty")
        return minibatch_indices(len(self), size, self.generator)

    def state_dict(self) -> dict[str, Tensor]:
        """The minibatch generator's state (checkpoints happen between epochs, when the buffer is empty)."""
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: Mapping[str, Tensor]) -> None:
        self.generator.set_state(state["generator"])
