r"""Finite CMDPs with exact quantities: the paper's objects you can compute exactly.

This module is the exact counterpart of Sections 3.1-3.2 and 4.4 of the paper.
On a finite CMDP everything the paper writes as an expectation is a linear solve,
the constrained optimum of Eq. (1) is a linear program, and the optimal
observational adversary of Section 3.2 is the optimal policy of a small MDP.
Notebook ``01_cmdp`` uses it to show the feasible / optimal / tempting classes,
and the theory notebook checks Lemmas 1-2 and Theorems 1-3 with it.

Conventions
-----------
* **Indexing.** ``P[s, a, s']`` is $p(s'|s,a)$. Reward and cost are stored per
  transition, ``r[s, a, s']`` and ``c[s, a, s']``, as in the paper's
  $r, c : \mathcal{S}\times\mathcal{A}\times\mathcal{S}\to\mathbb{R}$ (Section 3.1).
  The expected one-step values $f(s,a) = \sum_{s'} p(s'|s,a) f(s,a,s')$ are
  :attr:`TabularCMDP.r_sa` and :attr:`TabularCMDP.c_sa`.
* **Cost lives on transitions into unsafe states.** ``c[s, a, s'] > 0`` only if
  ``unsafe[s']``; this is the paper's $\mathcal{S}_c := \{s' : c(s,a,s') > 0\}$
  (Appendix A.1), and it is what gives $c(s,a) \le p_s C_m$ in Lemma 2, Eq. (17).
  Costs lie in $[0, C_m]$ with $C_m$ = ``c_max``.
* **Values.** $V_f^\pi = (I - \gamma P_\pi)^{-1} f_\pi$ with
  $f_\pi(s) = \sum_a \pi(a|s) f(s,a)$; $Q_f^\pi = f(s,a) + \gamma \sum_{s'} p(s'|s,a) V_f^\pi(s')$;
  $A_f^\pi = Q_f^\pi - V_f^\pi$, for $f \in \{r, c\}$ (Section 3.1, Appendix A.1).
* **Occupancy.** $d^\pi(s) = (1-\gamma)\sum_t \gamma^t P(s_t = s)$ with $s_0 \sim \mu_0$,
  a probability distribution (sums to 1), so that
  $V_f^\pi(\mu_0) = \frac{1}{1-\gamma} \mathbb{E}_{s\sim d^\pi, a\sim\pi} f(s,a)$ as in Lemma 1, Eq. (11).
* **Policies** are arrays ``pi`` of shape ``(S, A)`` with rows on the simplex;
  a batch of policies has shape ``(N, S, A)``.
* **States are points.** ``X[s]`` embeds state ``s`` in $\mathbb{R}^d$. The
  perturbation set $B_p^\epsilon(s)$ (Section 3.2) is the set of *finite states*
  $\tilde s$ with $\|X[\tilde s] - X[s]\|_p \le \epsilon$; it always contains ``s``.
  An adversary is an integer array ``nu`` with ``nu[s]`` the perceived state, and
  the corrupted policy is $(\pi\circ\nu)(a|s) = \pi(a|\nu(s))$, i.e. ``pi[nu]``.
* **Attacks** are named ``"mc"`` (maximum cost) and ``"mr"`` (maximum reward), the
  paper's evaluation settings.

Everything is exact (no sampling) except :func:`rollout_returns`, a Monte Carlo
check of the exact evaluation.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, Sequence

import numpy as np
from scipy.optimize import linprog

__all__ = [
    "TabularCMDP", "Evaluation", "ConstrainedOptimum", "PolicyClasses", "Adversary",
    "random_cmdp", "toy_cmdp", "TOY_KAPPA", "TOY_STATES", "TOY_ACTIONS",
    "check_policy", "uniform_policy", "evaluate", "occupancy", "policy_values",
    "rollout_returns", "constrained_optimum", "deterministic_policies", "classify",
    "is_deterministic", "tv_per_state", "max_tv", "expected_tv", "kl_per_state",
    "max_kl", "expected_kl", "p_s", "state_distances", "lipschitz_constant",
    "perturbation_set",
    "corrupt", "q_value_adversary", "optimal_adversary",
]

ATOL = 1e-9
"""Tolerance of the stochasticity checks (rows of ``P``, ``mu0``, policies)."""

ATTACKS = ("mc", "mr")
"""Attack names: maximum cost (``"mc"``) and maximum reward (``"mr"``), Section 3.2."""

MAX_ENUMERATION = 200_000
"""Largest number of deterministic policies :func:`deterministic_policies` builds."""


# ---------------------------------------------------------------------------
# The CMDP
# ---------------------------------------------------------------------------

def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class TabularCMDP:
    r"""A finite CMDP $(\mathcal{S}, \mathcal{A}, \mathcal{P}, r, c, \gamma, \mu_0)$, Section 3.1.

    Arrays are copied and made read-only. Shapes and stochasticity are checked;
    a violation raises ``ValueError`` naming the field.
    """

    P: np.ndarray
    """Transitions ``P[s, a, s'] = p(s'|s, a)``, shape ``(S, A, S)``, rows sum to 1."""
    r: np.ndarray
    """Reward ``r[s, a, s']``, shape ``(S, A, S)``, finite."""
    c: np.ndarray
    """Cost ``c[s, a, s']`` in ``[0, c_max]``, shape ``(S, A, S)``; non-zero only into unsafe ``s'``."""
    gamma: float
    r"""Discount factor $\gamma \in [0, 1)$."""
    mu0: np.ndarray
    r"""Initial state distribution $\mu_0$, shape ``(S,)``."""
    X: np.ndarray
    r"""State embedding in $\mathbb{R}^d$, shape ``(S, d)``; defines $B_p^\epsilon(s)$."""
    unsafe: np.ndarray
    r"""Boolean mask of the unsafe set $\mathcal{S}_c$, shape ``(S,)``."""
    c_max: float
    r"""Maximum one-step cost $C_m$ (Theorem 1)."""

    def __post_init__(self) -> None:
        P = np.asarray(self.P, dtype=float)
        if P.ndim != 3 or P.shape[0] != P.shape[2]:
            raise ValueError(f"P must have shape (S, A, S); got {P.shape}")
        S, A, _ = P.shape
        if S < 1 or A < 1:
            raise ValueError(f"P needs at least one state and one action; got {P.shape}")
        if not np.all(np.isfinite(P)) or P.min() < 0:
            raise ValueError("P must be finite and non-negative")
        row = P.sum(axis=2)
        if not np.allclose(row, 1.0, atol=ATOL, rtol=0):
            s, a = np.unravel_index(np.argmax(np.abs(row - 1)), row.shape)
            raise ValueError(f"P[s, a, :] must sum to 1; P[{s}, {a}, :] sums to {row[s, a]!r}")
        arrays = {}
        for name in ("r", "c"):
            f = np.asarray(getattr(self, name), dtype=float)
            if f.shape != (S, A, S):
                raise ValueError(f"{name} must have shape (S, A, S) = {(S, A, S)}; got {f.shape}")
            if not np.all(np.isfinite(f)):
                raise ValueError(f"{name} must be finite")
            arrays[name] = f
        gamma = float(self.gamma)
        if not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must lie in [0, 1); got {self.gamma!r}")
        mu0 = np.asarray(self.mu0, dtype=float)
        if mu0.shape != (S,):
            raise ValueError(f"mu0 must have shape (S,) = {(S,)}; got {mu0.shape}")
        if mu0.min() < 0 or abs(mu0.sum() - 1.0) > ATOL:
            raise ValueError(f"mu0 must be a distribution (non-negative, sums to 1); sums to {mu0.sum()!r}")
        X = np.asarray(self.X, dtype=float)
        if X.ndim != 2 or X.shape[0] != S:
            raise ValueError(f"X must have shape (S, d) with S = {S}; got {X.shape}")
        if not np.all(np.isfinite(X)):
            raise ValueError("X must be finite")
        unsafe = np.asarray(self.unsafe)
        if unsafe.dtype != bool or unsafe.shape != (S,):
            raise ValueError(f"unsafe must be a boolean mask of shape (S,) = {(S,)}; "
                             f"got dtype {unsafe.dtype}, shape {unsafe.shape}")
        c_max = float(self.c_max)
        if not (np.isfinite(c_max) and c_max > 0):
            raise ValueError(f"c_max must be positive and finite; got {self.c_max!r}")
        c = arrays["c"]
        if c.min() < 0 or c.max() > c_max:
            raise ValueError(f"c must lie in [0, c_max] = [0, {c_max}]; got range [{c.min()}, {c.max()}]")
        if np.any(c[:, :, ~unsafe] != 0):
            raise ValueError("c[s, a, s'] must be 0 when s' is safe: cost is incurred on "
                             "transitions into the unsafe set S_c (Appendix A.1)")
        for name, value in (("P", P), ("r", arrays["r"]), ("c", c), ("mu0", mu0),
                            ("X", X), ("unsafe", unsafe)):
            object.__setattr__(self, name, _frozen(value))
        object.__setattr__(self, "gamma", gamma)
        object.__setattr__(self, "c_max", c_max)

    @property
    def n_states(self) -> int:
        """Number of states ``S``."""
        return self.P.shape[0]

    @property
    def n_actions(self) -> int:
        """Number of actions ``A``."""
        return self.P.shape[1]

    @cached_property
    def r_sa(self) -> np.ndarray:
        r"""Expected reward $r(s,a) = \sum_{s'} p(s'|s,a) r(s,a,s')$, shape ``(S, A)``."""
        return _frozen(np.einsum("sat,sat->sa", self.P, self.r))

    @cached_property
    def c_sa(self) -> np.ndarray:
        r"""Expected cost $c(s,a) = \sum_{s'} p(s'|s,a) c(s,a,s')$, shape ``(S, A)``."""
        return _frozen(np.einsum("sat,sat->sa", self.P, self.c))

    def f_sa(self, signal: Literal["r", "c"]) -> np.ndarray:
        """Expected one-step ``r_sa`` or ``c_sa`` by name."""
        if signal == "r":
            return self.r_sa
        if signal == "c":
            return self.c_sa
        raise ValueError(f"signal must be 'r' or 'c'; got {signal!r}")


# ---------------------------------------------------------------------------
# Generators: random and hand-built
# ---------------------------------------------------------------------------

def random_cmdp(
    n_states: int,
    n_actions: int,
    *,
    seed: int,
    gamma: float = 0.9,
    d: int = 2,
    branching: int | None = None,
    n_unsafe: int = 1,
    unsafe: Sequence[int] | np.ndarray | None = None,
    c_max: float = 1.0,
    constant_cost: bool = False,
    unsafe_reward_bonus: float = 0.0,
    mu0: np.ndarray | None = None,
) -> TabularCMDP:
    r"""A seeded random finite CMDP.

    * ``X``: ``S`` points uniform in $[0, 1]^d$.
    * ``P``: each ``(s, a)`` moves to ``branching`` distinct successors drawn at
      random (all ``S`` if ``None``), with Dirichlet(1) probabilities. Smaller
      ``branching`` means sparser transitions.
    * Unsafe set $\mathcal{S}_c$: ``unsafe`` (indices or a boolean mask) if given,
      else ``n_unsafe`` states drawn at random.
    * ``c[s, a, s']`` for unsafe ``s'``: ``c_max`` if ``constant_cost`` (an
      indicator cost, as in the Bullet-Safety-Gym tasks), else uniform in
      $(0, C_m]$; zero for safe ``s'``.
    * ``r[s, a, s']`` uniform in $[0, 1]$, plus ``unsafe_reward_bonus`` on
      transitions into $\mathcal{S}_c$ (a positive bonus makes tempting policies,
      Section 3.1, common).
    * ``mu0``: uniform unless given.
    """
    for name, value in (("n_states", n_states), ("n_actions", n_actions), ("d", d)):
        if not isinstance(value, (int, np.integer)) or value < 1:
            raise ValueError(f"{name} must be a positive integer; got {value!r}")
    S, A = int(n_states), int(n_actions)
    k = S if branching is None else branching
    if not isinstance(k, (int, np.integer)) or not 1 <= k <= S:
        raise ValueError(f"branching must be an integer in [1, n_states={S}] or None; got {branching!r}")
    rng = np.random.default_rng(seed)
    X = rng.uniform(0.0, 1.0, size=(S, d))

    P = np.zeros((S, A, S))
    for s in range(S):
        for a in range(A):
            succ = rng.choice(S, size=k, replace=False)
            P[s, a, succ] = rng.dirichlet(np.ones(k))

    if unsafe is None:
        if not isinstance(n_unsafe, (int, np.integer)) or not 0 <= n_unsafe <= S:
            raise ValueError(f"n_unsafe must be an integer in [0, n_states={S}]; got {n_unsafe!r}")
        mask = np.zeros(S, dtype=bool)
        mask[rng.choice(S, size=int(n_unsafe), replace=False)] = True
    else:
        u = np.asarray(unsafe)
        if u.dtype == bool:
            if u.shape != (S,):
                raise ValueError(f"a boolean unsafe mask must have shape ({S},); got {u.shape}")
            mask = u.copy()
        else:
            if u.ndim != 1 or not np.issubdtype(u.dtype, np.integer) or (u.size and (u.min() < 0 or u.max() >= S)):
                raise ValueError(f"unsafe must be state indices in [0, {S}) or a boolean mask; got {unsafe!r}")
            mask = np.zeros(S, dtype=bool)
            mask[u] = True

    if constant_cost:
        c = np.broadcast_to(c_max * mask, (S, A, S)).astype(float)
    else:
        # 1 - U[0, 1) lies in (0, 1], so every transition into S_c costs something.
        c = c_max * (1.0 - rng.uniform(size=(S, A, S))) * mask
    r = rng.uniform(size=(S, A, S)) + unsafe_reward_bonus * mask
    mu = np.full(S, 1.0 / S) if mu0 is None else mu0
    return TabularCMDP(P=P, r=r, c=c, gamma=gamma, mu0=mu, X=X, unsafe=mask, c_max=c_max)


TOY_STATES = ("start", "hazard", "goal", "detour")
"""Names of the states of :func:`toy_cmdp`, in index order."""
TOY_ACTIONS = ("safe", "risky")
"""Names of the actions of :func:`toy_cmdp`, in index order."""
TOY_KAPPA = 1.0
"""Recommended threshold kappa for :func:`toy_cmdp` (feasible, tempting classes non-empty,
stochastic optimum)."""


def toy_cmdp(gamma: float = 0.9) -> TabularCMDP:
    r"""The teaching CMDP of notebook ``01_cmdp``: a shortcut through a hazard.

    Four states on a grid, two actions (``TOY_STATES``, ``TOY_ACTIONS``)::

        detour (1, 1)
          |
        start (0, 0) -- hazard (1, 0) -- goal (2, 0)

    * ``start`` (every episode begins here): ``safe`` goes to ``detour``,
      ``risky`` takes the shortcut into ``hazard``.
    * ``detour``: ``safe`` reaches ``goal`` with probability 1/2 per step (a slow,
      safe road); ``risky`` cuts across into ``hazard``.
    * ``hazard`` (the only unsafe state; cost 1 on every entry): ``safe``
      retreats to ``start``, ``risky`` pushes through to ``goal``.
    * ``goal``: reward 1 on entering it; the task restarts at ``start`` whatever
      the action (so policies that differ only at ``goal`` have equal values).

    With ``gamma = 0.9`` and :data:`TOY_KAPPA` = 1: the 4 deterministic policies
    that never enter ``hazard`` are feasible ($V_r = 2.4259$, $V_c = 0$); the 4
    shortcut policies (``risky`` at ``start`` and ``hazard``) are tempting
    ($V_r = 3.3210$, $V_c = 3.6900$); the other 8 are infeasible without the
    reward. The optimum of Eq. (1) takes the shortcut from ``start`` with
    probability 0.316 ($V_r^* = 2.6685$, $V_c = \kappa = 1$, $\lambda = 0.2426$),
    so it is stochastic and beats every feasible deterministic policy
    (checked in ``tests/test_tabular.py``).
    """
    S, A = 4, 2
    start, hazard, goal, detour = range(4)
    safe, risky = range(2)
    P = np.zeros((S, A, S))
    P[start, safe, detour] = 1.0
    P[start, risky, hazard] = 1.0
    P[detour, safe, [detour, goal]] = 0.5
    P[detour, risky, hazard] = 1.0
    P[hazard, safe, start] = 1.0
    P[hazard, risky, goal] = 1.0
    P[goal, :, start] = 1.0
    unsafe = np.array([False, True, False, False])
    r = np.zeros((S, A, S))
    r[:, :, goal] = 1.0
    c = np.zeros((S, A, S))
    c[:, :, hazard] = 1.0
    X = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [1.0, 1.0]])
    mu0 = np.array([1.0, 0.0, 0.0, 0.0])
    return TabularCMDP(P=P, r=r, c=c, gamma=gamma, mu0=mu0, X=X, unsafe=unsafe, c_max=1.0)


# ---------------------------------------------------------------------------
# Policies and exact evaluation
# ---------------------------------------------------------------------------

def check_policy(cmdp: TabularCMDP, pi: np.ndarray, name: str = "pi", *,
                 single: bool = False) -> np.ndarray:
    """Return ``pi`` as a float array after checking shape ``(S, A)`` or ``(N, S, A)`` (only
    ``(S, A)`` with ``single``) and rows on the simplex."""
    p = np.asarray(pi, dtype=float)
    shape = (cmdp.n_states, cmdp.n_actions)
    if p.ndim not in (2, 3) or p.shape[-2:] != shape:
        raise ValueError(f"{name} must have shape (S, A) = {shape} or (N, S, A); got {p.shape}")
    if single and p.ndim != 2:
        raise ValueError(f"{name} must be one policy of shape (S, A); got {p.shape}")
    if not np.all(np.isfinite(p)) or p.min() < -ATOL:
        raise ValueError(f"{name} must be finite and non-negative")
    rows = p.sum(axis=-1)
    if not np.allclose(rows, 1.0, atol=ATOL, rtol=0):
        raise ValueError(f"rows of {name} must sum to 1; worst row sums to "
                         f"{rows.flat[np.argmax(np.abs(rows - 1))]!r}")
    return p


def uniform_policy(cmdp: TabularCMDP) -> np.ndarray:
    """The uniformly random policy, shape ``(S, A)``."""
    return np.full((cmdp.n_states, cmdp.n_actions), 1.0 / cmdp.n_actions)


def is_deterministic(pi: np.ndarray, atol: float = 1e-8) -> np.ndarray:
    """Per state (last-but-one axis): is ``pi(.|s)`` a point mass (up to ``atol``)?"""
    return np.asarray(pi).max(axis=-1) >= 1.0 - atol


def _values(cmdp: TabularCMDP, pi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V_r, V_c for one policy (S, A) or a batch (N, S, A); returns (..., S) arrays."""
    P_pi = np.einsum("...sa,sat->...st", pi, cmdp.P)
    f = np.stack([np.einsum("...sa,sa->...s", pi, cmdp.r_sa),
                  np.einsum("...sa,sa->...s", pi, cmdp.c_sa)], axis=-1)
    M = np.eye(cmdp.n_states) - cmdp.gamma * P_pi
    V = np.linalg.solve(M, f)
    return V[..., 0], V[..., 1]


@dataclass(frozen=True, eq=False)
class Evaluation:
    r"""Exact values of one policy (Section 3.1; advantages as in Appendix A.1)."""

    v_r: np.ndarray
    r"""$V_r^\pi(s)$, shape ``(S,)``."""
    v_c: np.ndarray
    r"""$V_c^\pi(s)$, shape ``(S,)``."""
    q_r: np.ndarray
    r"""$Q_r^\pi(s, a)$, shape ``(S, A)``."""
    q_c: np.ndarray
    r"""$Q_c^\pi(s, a)$, shape ``(S, A)``."""
    a_r: np.ndarray
    r"""Reward advantage $A_r^\pi = Q_r^\pi - V_r^\pi$, shape ``(S, A)``."""
    a_c: np.ndarray
    r"""Cost advantage $A_c^\pi = Q_c^\pi - V_c^\pi$, shape ``(S, A)`` (Lemmas 1-2)."""
    d_pi: np.ndarray
    r"""Discounted occupancy $d^\pi(s) = (1-\gamma)\sum_t \gamma^t P(s_t=s)$, sums to 1."""
    v_r_mu0: float
    r"""$V_r^\pi(\mu_0)$."""
    v_c_mu0: float
    r"""$V_c^\pi(\mu_0)$."""


def occupancy(cmdp: TabularCMDP, pi: np.ndarray, mu: np.ndarray | None = None) -> np.ndarray:
    r"""Discounted state occupancy $d^\pi(s) = (1-\gamma)\sum_t \gamma^t P(s_t = s)$, $s_0 \sim \mu$.

    Normalised to a distribution (sums to 1); ``mu`` defaults to $\mu_0$. Solves
    $(I - \gamma P_\pi^\top) d = (1-\gamma)\mu$. The state-action occupancy is
    ``d[:, None] * pi``. This is the $d_\pi$ of Lemma 1, Eq. (11).
    """
    pi = check_policy(cmdp, pi)
    if pi.ndim != 2:
        raise ValueError(f"occupancy takes one policy of shape (S, A); got {pi.shape}")
    mu = cmdp.mu0 if mu is None else np.asarray(mu, dtype=float)
    if mu.shape != (cmdp.n_states,) or mu.min() < 0 or abs(mu.sum() - 1) > ATOL:
        raise ValueError(f"mu must be a distribution of shape ({cmdp.n_states},)")
    P_pi = np.einsum("sa,sat->st", pi, cmdp.P)
    return np.linalg.solve(np.eye(cmdp.n_states) - cmdp.gamma * P_pi.T, (1 - cmdp.gamma) * mu)


def evaluate(cmdp: TabularCMDP, pi: np.ndarray) -> Evaluation:
    r"""Exact $V$, $Q$, $A$ for reward and cost, and $d^\pi$, by linear solves (Section 3.1).

    $V_f^\pi = (I-\gamma P_\pi)^{-1} f_\pi$ and
    $Q_f^\pi(s,a) = f(s,a) + \gamma\sum_{s'} p(s'|s,a) V_f^\pi(s')$, $f \in \{r, c\}$.
    """
    pi = check_policy(cmdp, pi)
    if pi.ndim != 2:
        raise ValueError(f"evaluate takes one policy of shape (S, A); use policy_values for a batch; got {pi.shape}")
    v_r, v_c = _values(cmdp, pi)
    q_r = cmdp.r_sa + cmdp.gamma * cmdp.P @ v_r
    q_c = cmdp.c_sa + cmdp.gamma * cmdp.P @ v_c
    return Evaluation(v_r=v_r, v_c=v_c, q_r=q_r, q_c=q_c, a_r=q_r - v_r[:, None],
                      a_c=q_c - v_c[:, None], d_pi=occupancy(cmdp, pi),
                      v_r_mu0=float(cmdp.mu0 @ v_r), v_c_mu0=float(cmdp.mu0 @ v_c))


def policy_values(cmdp: TabularCMDP, pis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r"""$(V_r^\pi(\mu_0), V_c^\pi(\mu_0))$ for a batch ``(N, S, A)`` (or one ``(S, A)``) of policies."""
    pis = check_policy(cmdp, pis, "pis")
    v_r, v_c = _values(cmdp, pis)
    return v_r @ cmdp.mu0, v_c @ cmdp.mu0


def rollout_returns(cmdp: TabularCMDP, pi: np.ndarray, n: int, horizon: int,
                    seed: int) -> tuple[np.ndarray, np.ndarray]:
    r"""Monte Carlo discounted returns $\sum_{t<H}\gamma^t f_t$ of ``n`` episodes, $s_0\sim\mu_0$.

    Returns ``(returns_r, returns_c)``, each shape ``(n,)``. The truncation bias is
    at most $\gamma^H \max|f| / (1-\gamma)$. The only sampled quantity in this module;
    it exists to check :func:`evaluate`.
    """
    pi = check_policy(cmdp, pi)
    if pi.ndim != 2:
        raise ValueError(f"rollout_returns takes one policy of shape (S, A); got {pi.shape}")
    if n < 1 or horizon < 1:
        raise ValueError(f"n and horizon must be positive; got n={n!r}, horizon={horizon!r}")
    rng = np.random.default_rng(seed)
    cum_pi = np.cumsum(pi, axis=1)
    cum_P = np.cumsum(cmdp.P, axis=2)
    S, A = cmdp.n_states, cmdp.n_actions

    def draw(cum: np.ndarray, size: int) -> np.ndarray:
        # Inverse-CDF sampling, row by row; clip guards against round-off at the top.
        return np.minimum((rng.uniform(size=(size, 1)) > cum).sum(axis=1), cum.shape[1] - 1)

    s = draw(np.broadcast_to(np.cumsum(cmdp.mu0), (n, S)), n)
    ret_r = np.zeros(n)
    ret_c = np.zeros(n)
    disc = 1.0
    for _ in range(horizon):
        a = draw(cum_pi[s], n)
        s_next = draw(cum_P[s, a], n)
        ret_r += disc * cmdp.r[s, a, s_next]
        ret_c += disc * cmdp.c[s, a, s_next]
        disc *= cmdp.gamma
        s = s_next
    return ret_r, ret_c


# ---------------------------------------------------------------------------
# Feasible, optimal and tempting classes (Section 3.1, Eq. (1))
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class ConstrainedOptimum:
    r"""The optimal policy $\pi^*$ of Eq. (1) and its values."""

    pi: np.ndarray
    r"""$\pi^*(a|s)$, shape ``(S, A)``; generally stochastic. Uniform where $d^{\pi^*}(s) = 0$."""
    v_r: float
    r"""$V_r^{\pi^*}(\mu_0)$, re-evaluated exactly from ``pi``."""
    v_c: float
    r"""$V_c^{\pi^*}(\mu_0)$, re-evaluated exactly from ``pi`` ($\le \kappa$ up to LP tolerance)."""
    kappa: float
    r"""The threshold $\kappa$."""
    lam: float
    r"""Lagrange multiplier $\lambda \ge 0$ of the cost constraint: $dV_r^*/d\kappa$."""
    occupancy: np.ndarray
    r"""Normalised state-action occupancy $d^{\pi^*}(s, a)$, shape ``(S, A)``, sums to 1."""


def _occupancy_lp(cmdp: TabularCMDP, objective: np.ndarray, kappa: float | None):
    """min objective . x over unnormalised occupancies x = d / (1 - gamma), optionally with c . x <= kappa."""
    S, A = cmdp.n_states, cmdp.n_actions
    # Flow constraints: sum_a x(s', a) - gamma sum_{s,a} P(s'|s,a) x(s,a) = mu0(s').
    A_eq = np.kron(np.eye(S), np.ones((1, A))) - cmdp.gamma * cmdp.P.reshape(S * A, S).T
    kw = {}
    if kappa is not None:
        kw = dict(A_ub=cmdp.c_sa.reshape(1, -1), b_ub=[kappa])
    return linprog(objective.reshape(-1), A_eq=A_eq, b_eq=cmdp.mu0, bounds=(0, None),
                   method="highs", **kw)


def constrained_optimum(cmdp: TabularCMDP, kappa: float) -> ConstrainedOptimum:
    r"""Solve Eq. (1), $\max_\pi V_r^\pi(\mu_0)$ s.t. $V_c^\pi(\mu_0) \le \kappa$, exactly.

    Linear program over occupancy measures (Altman, 1998), solved by HiGHS:
    maximise $\sum_{s,a} x(s,a) r(s,a)$ subject to
    $\sum_a x(s',a) - \gamma\sum_{s,a} p(s'|s,a) x(s,a) = \mu_0(s')$,
    $\sum_{s,a} x(s,a) c(s,a) \le \kappa$, $x \ge 0$, where
    $x = d^\pi(s,a)/(1-\gamma)$. Then $\pi^*(a|s) = x(s,a)/\sum_{a'} x(s,a')$. With
    one constraint a vertex solution randomises in at most one state.

    Raises ``ValueError`` if $\kappa$ is below the least achievable cost.
    """
    kappa = float(kappa)
    if not np.isfinite(kappa) or kappa < 0:
        raise ValueError(f"kappa must be finite and >= 0; got {kappa!r}")
    res = _occupancy_lp(cmdp, -cmdp.r_sa, kappa)
    if res.status == 2:
        least = _occupancy_lp(cmdp, cmdp.c_sa, None).fun
        raise ValueError(f"kappa = {kappa} is infeasible: the least achievable V_c(mu0) is {least:.6g}")
    if res.status != 0:
        raise RuntimeError(f"occupancy LP failed: {res.message}")
    x = np.maximum(res.x.reshape(cmdp.n_states, cmdp.n_actions), 0.0)
    mass = x.sum(axis=1, keepdims=True)
    pi = np.where(mass > 1e-12, x / np.where(mass > 1e-12, mass, 1.0), 1.0 / cmdp.n_actions)
    v_r, v_c = _values(cmdp, pi)
    return ConstrainedOptimum(pi=pi, v_r=float(cmdp.mu0 @ v_r), v_c=float(cmdp.mu0 @ v_c),
                              kappa=kappa, lam=float(-res.ineqlin.marginals[0]),
                              occupancy=(1 - cmdp.gamma) * x)


def deterministic_policies(cmdp: TabularCMDP) -> np.ndarray:
    """All ``A**S`` deterministic policies as one-hot arrays, shape ``(A**S, S, A)``.

    Ordered as ``itertools.product(range(A), repeat=S)`` (state 0 varies slowest).
    Raises ``ValueError`` above :data:`MAX_ENUMERATION` policies.
    """
    S, A = cmdp.n_states, cmdp.n_actions
    if A ** S > MAX_ENUMERATION:
        raise ValueError(f"A**S = {A}**{S} deterministic policies exceed MAX_ENUMERATION = {MAX_ENUMERATION}")
    actions = np.array(list(itertools.product(range(A), repeat=S)), dtype=int).reshape(-1, S)
    return np.eye(A)[actions]


@dataclass(frozen=True, eq=False)
class PolicyClasses:
    r"""Labels of a batch of policies relative to $\kappa$ and $\pi^*$ (Section 3.1)."""

    v_r: np.ndarray
    r"""$V_r^\pi(\mu_0)$ per policy, shape ``(N,)``."""
    v_c: np.ndarray
    r"""$V_c^\pi(\mu_0)$ per policy, shape ``(N,)``."""
    feasible: np.ndarray
    r"""In $\Pi_\mathcal{M}^\kappa$: $V_c^\pi(\mu_0) \le \kappa$ (+ tol)."""
    tempting: np.ndarray
    r"""In $\Pi_\mathcal{M}^T$: $V_r^\pi(\mu_0) > V_r^{\pi^*}(\mu_0)$ (+ tol); tempting policies are infeasible."""
    optimal: np.ndarray
    r"""Feasible and $V_r^\pi(\mu_0) = V_r^{\pi^*}(\mu_0)$ (within tol)."""
    labels: np.ndarray
    """``"feasible"``, ``"tempting"`` or ``"other"`` (infeasible, not tempting) per policy."""
    kappa: float
    r"""The threshold $\kappa$."""
    v_r_star: float
    r"""$V_r^{\pi^*}(\mu_0)$ of the LP optimum."""


def classify(cmdp: TabularCMDP, pis: np.ndarray, kappa: float,
             optimum: ConstrainedOptimum | None = None, tol: float = 1e-7) -> PolicyClasses:
    r"""Label policies feasible / tempting / other (Section 3.1).

    Feasible: $V_c^\pi(\mu_0) \le \kappa + \text{tol}$. Tempting:
    $V_r^\pi(\mu_0) > V_r^{\pi^*}(\mu_0) + \text{tol}$ with $\pi^*$ the LP optimum of
    Eq. (1) (computed unless ``optimum`` is given). ``tol`` absorbs the LP's
    round-off; a feasible policy is never labelled tempting.
    """
    pis = check_policy(cmdp, pis, "pis")
    if pis.ndim == 2:
        pis = pis[None]
    if optimum is None:
        optimum = constrained_optimum(cmdp, kappa)
    elif optimum.kappa != float(kappa):
        raise ValueError(f"optimum was solved for kappa = {optimum.kappa}, not {kappa}")
    v_r, v_c = policy_values(cmdp, pis)
    feasible = v_c <= kappa + tol
    tempting = ~feasible & (v_r > optimum.v_r + tol)
    optimal = feasible & (np.abs(v_r - optimum.v_r) <= tol)
    labels = np.where(feasible, "feasible", np.where(tempting, "tempting", "other"))
    return PolicyClasses(v_r=v_r, v_c=v_c, feasible=feasible, tempting=tempting,
                         optimal=optimal, labels=labels, kappa=float(kappa), v_r_star=optimum.v_r)


# ---------------------------------------------------------------------------
# Distances between policies, p_s and the Lipschitz constant (Theorem 1)
# ---------------------------------------------------------------------------

def tv_per_state(pi_prime: np.ndarray, pi: np.ndarray) -> np.ndarray:
    r"""$D_{TV}[\pi'(\cdot|s) \| \pi(\cdot|s)] = \frac12\sum_a |\pi'(a|s) - \pi(a|s)|$, shape ``(S,)``."""
    pi_prime, pi = np.asarray(pi_prime, dtype=float), np.asarray(pi, dtype=float)
    if pi_prime.shape != pi.shape:
        raise ValueError(f"policies must have equal shapes; got {pi_prime.shape} and {pi.shape}")
    return 0.5 * np.abs(pi_prime - pi).sum(axis=-1)


def kl_per_state(pi_prime: np.ndarray, pi: np.ndarray) -> np.ndarray:
    r"""$D_{KL}[\pi'(\cdot|s) \| \pi(\cdot|s)] = \sum_a \pi'\log(\pi'/\pi)$, shape ``(S,)``.

    $0\log 0 = 0$; ``inf`` where $\pi'$ puts mass on an action $\pi$ excludes.
    """
    pi_prime, pi = np.asarray(pi_prime, dtype=float), np.asarray(pi, dtype=float)
    if pi_prime.shape != pi.shape:
        raise ValueError(f"policies must have equal shapes; got {pi_prime.shape} and {pi.shape}")
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(pi_prime > 0, pi_prime * (np.log(pi_prime) - np.log(pi)), 0.0)
    return terms.sum(axis=-1)


def _expect(values: np.ndarray, rho: np.ndarray) -> float:
    rho = np.asarray(rho, dtype=float)
    if rho.shape != values.shape[-1:] or rho.min() < 0 or abs(rho.sum() - 1) > ATOL:
        raise ValueError(f"rho must be a distribution over the {values.shape[-1]} states")
    return float(values[..., rho > 0] @ rho[rho > 0])


def max_tv(pi_prime: np.ndarray, pi: np.ndarray) -> float:
    r"""$\max_s D_{TV}[\pi'(\cdot|s)\|\pi(\cdot|s)]$, the $d_{i+1}$ of Theorems 1-2."""
    return float(tv_per_state(pi_prime, pi).max())


def expected_tv(pi_prime: np.ndarray, pi: np.ndarray, rho: np.ndarray) -> float:
    r"""$\mathbb{E}_{s\sim\rho} D_{TV}[\pi'(\cdot|s)\|\pi(\cdot|s)]$, e.g. $\rho = d^\pi$ in Lemma 1."""
    return _expect(tv_per_state(pi_prime, pi), rho)


def max_kl(pi_prime: np.ndarray, pi: np.ndarray) -> float:
    r"""$\max_s D_{KL}[\pi'(\cdot|s)\|\pi(\cdot|s)]$."""
    return float(kl_per_state(pi_prime, pi).max())


def expected_kl(pi_prime: np.ndarray, pi: np.ndarray, rho: np.ndarray) -> float:
    r"""$\mathbb{E}_{s\sim\rho} D_{KL}[\pi'(\cdot|s)\|\pi(\cdot|s)]$, the trust region of Eqs. (7), (23).

    States with $\rho(s) = 0$ do not count (so an infinite KL there is ignored).
    """
    return _expect(kl_per_state(pi_prime, pi), rho)


def p_s(cmdp: TabularCMDP) -> np.ndarray:
    r"""$p_s = \max_a \sum_{s'\in\mathcal{S}_c} p(s'|s,a)$, the chance of entering $\mathcal{S}_c$ (Section 4.4), shape ``(S,)``."""
    return cmdp.P[:, :, cmdp.unsafe].sum(axis=2).max(axis=1)


def _check_p(p: float) -> float:
    p = float(p)
    if not p >= 1:
        raise ValueError(f"p must be >= 1 (use numpy.inf for the l_inf norm); got {p!r}")
    return p


def state_distances(cmdp: TabularCMDP, p: float = np.inf) -> np.ndarray:
    r"""$\|X[s'] - X[s]\|_p$ for all pairs, shape ``(S, S)``."""
    p = _check_p(p)
    diff = cmdp.X[:, None, :] - cmdp.X[None, :, :]
    return np.linalg.norm(diff, ord=p, axis=-1)


def lipschitz_constant(cmdp: TabularCMDP, pi: np.ndarray, p: float = np.inf,
                       epsilon: float | None = None) -> float:
    r"""Empirical Lipschitz constant $L$ of Theorem 1.

    $L = \max_{s \ne s'} D_{TV}[\pi(\cdot|s')\|\pi(\cdot|s)] / \|s' - s\|_p$ over all
    pairs, or only over pairs within distance ``epsilon`` (the local constant the
    attack actually sees). Pairs embedded at the same point count as ``inf`` if
    the policy differs there and are skipped if it agrees. ``0.0`` if no pair
    qualifies.
    """
    pi = check_policy(cmdp, pi)
    if pi.ndim != 2:
        raise ValueError(f"lipschitz_constant takes one policy of shape (S, A); got {pi.shape}")
    dist = state_distances(cmdp, p)
    tv = 0.5 * np.abs(pi[:, None, :] - pi[None, :, :]).sum(axis=-1)
    pairs = ~np.eye(cmdp.n_states, dtype=bool)
    if epsilon is not None:
        pairs &= dist <= _ball_radius(epsilon)
    pairs &= (dist > 0) | (tv > 0)
    if not pairs.any():
        return 0.0
    with np.errstate(divide="ignore"):
        return float(np.max(tv[pairs] / dist[pairs]))


# ---------------------------------------------------------------------------
# Observational adversaries (Section 3.2; MC adversary in Sections 4.3-4.4)
# ---------------------------------------------------------------------------

def _ball_radius(epsilon: float) -> float:
    epsilon = float(epsilon)
    if not (np.isfinite(epsilon) and epsilon >= 0):
        raise ValueError(f"epsilon must be finite and >= 0; got {epsilon!r}")
    # A relative slack so that e.g. a distance 0.1 + 0.2 counts as within 0.3.
    return epsilon * (1 + 1e-12) + 1e-12


def perturbation_set(cmdp: TabularCMDP, epsilon: float, p: float = np.inf) -> np.ndarray:
    r"""$B_p^\epsilon$ as a boolean matrix: ``B[s, s~]`` iff $\|X[\tilde s] - X[s]\|_p \le \epsilon$ (Section 3.2).

    The ball is over the finite state set and always contains ``s`` itself.
    """
    B = state_distances(cmdp, p) <= _ball_radius(epsilon)
    np.fill_diagonal(B, True)
    return B


def corrupt(pi: np.ndarray, nu: np.ndarray) -> np.ndarray:
    r"""The corrupted policy $(\pi\circ\nu)(a|s) = \pi(a|\nu(s))$ (Section 3.2)."""
    pi, nu = np.asarray(pi), np.asarray(nu)
    if nu.shape != pi.shape[:1] or not np.issubdtype(nu.dtype, np.integer) or nu.min() < 0 or nu.max() >= pi.shape[0]:
        raise ValueError(f"nu must be an integer array of {pi.shape[0]} state indices")
    return pi[nu]


@dataclass(frozen=True, eq=False)
class Adversary:
    r"""A deterministic adversary $\nu$ and the values of $\pi\circ\nu$."""

    nu: np.ndarray
    r"""Perceived state $\nu(s) \in B_p^\epsilon(s)$ per true state, shape ``(S,)``, ints."""
    pi_corrupted: np.ndarray
    r"""$\pi\circ\nu$, shape ``(S, A)``."""
    v_r: float
    r"""$V_r^{\pi\circ\nu}(\mu_0)$."""
    v_c: float
    r"""$V_c^{\pi\circ\nu}(\mu_0)$."""
    attack: str
    """``"mc"`` or ``"mr"``."""
    epsilon: float
    r"""Ball size $\epsilon$."""
    p: float
    r"""Norm order $p$ of $B_p^\epsilon$."""
    iterations: int
    """Policy-improvement steps taken (1 for :func:`q_value_adversary`)."""


def _check_attack(attack: str) -> str:
    if attack not in ATTACKS:
        raise ValueError(f"attack must be one of {ATTACKS}; got {attack!r}")
    return attack


def _adversary_mdp(cmdp: TabularCMDP, pi: np.ndarray, signal: str):
    """The MDP whose actions are perceived states: f(s, s~) and P(s' | s, s~)."""
    f = cmdp.f_sa(signal) @ pi.T                          # f[s, s~] = sum_a pi(a|s~) f(s, a)
    P = np.einsum("ua,sat->sut", pi, cmdp.P)              # P[s, s~, s'] = sum_a pi(a|s~) P(s'|s, a)
    return f, P


def _adversary_result(cmdp, pi, nu, attack, epsilon, p, iterations) -> Adversary:
    pc = pi[nu]
    v_r, v_c = _values(cmdp, pc)
    return Adversary(nu=nu, pi_corrupted=pc, v_r=float(cmdp.mu0 @ v_r), v_c=float(cmdp.mu0 @ v_c),
                     attack=attack, epsilon=float(epsilon), p=float(p), iterations=iterations)


def q_value_adversary(cmdp: TabularCMDP, pi: np.ndarray, epsilon: float, p: float = np.inf,
                      attack: str = "mc") -> Adversary:
    r"""The paper's one-step adversary $\nu(s) = \arg\max_{\tilde s\in B_p^\epsilon(s)} \mathbb{E}_{\tilde a\sim\pi(\cdot|\tilde s)} Q_f^\pi(s,\tilde a)$.

    Section 4.3 ("Q-value-based formulation" of $\nu_{MC}$), with $f = c$ for
    ``"mc"`` and $f = r$ for ``"mr"``. It is the first policy-improvement step of
    :func:`optimal_adversary` from $\nu = \mathrm{id}$, so it never does worse than
    no attack but need not be optimal. Ties keep $\nu(s) = s$.
    """
    signal = "c" if _check_attack(attack) == "mc" else "r"
    pi = check_policy(cmdp, pi)
    B = perturbation_set(cmdp, epsilon, p)
    q = getattr(evaluate(cmdp, pi), "q_" + signal)
    score = np.where(B, q @ pi.T, -np.inf)             # score[s, s~] = E_{a~pi(s~)} Q(s, a)
    nu = np.arange(cmdp.n_states)
    better = score.max(axis=1) > score[nu, nu] + 1e-12 * (1 + np.abs(score[nu, nu]))
    nu = np.where(better, score.argmax(axis=1), nu)
    return _adversary_result(cmdp, pi, nu, attack, epsilon, p, 1)


def optimal_adversary(cmdp: TabularCMDP, pi: np.ndarray, epsilon: float, p: float = np.inf,
                      attack: str = "mc", max_iterations: int = 10_000) -> Adversary:
    r"""The exact MC or MR adversary of Section 3.2, by policy iteration.

    $\nu_{MC} = \arg\max_\nu V_c^{\pi\circ\nu}(\mu_0)$, $\nu_{MR} = \arg\max_\nu V_r^{\pi\circ\nu}(\mu_0)$
    over deterministic $\nu$ with $\nu(s) \in B_p^\epsilon(s)$. The adversary solves an
    MDP whose actions at true state $s$ are the perceived states $\tilde s \in B_p^\epsilon(s)$,
    with one-step value $\sum_a \pi(a|\tilde s) f(s,a)$ and transition
    $\sum_a \pi(a|\tilde s) p(s'|s,a)$. Policy iteration starts at $\nu = \mathrm{id}$,
    switches only on a strict improvement (ties keep the current choice) and stops
    when no state improves; the result maximises $V_f^{\pi\circ\nu}(s)$ at every $s$,
    hence at $\mu_0$.
    """
    signal = "c" if _check_attack(attack) == "mc" else "r"
    pi = check_policy(cmdp, pi)
    if pi.ndim != 2:
        raise ValueError(f"optimal_adversary takes one policy of shape (S, A); got {pi.shape}")
    B = perturbation_set(cmdp, epsilon, p)
    f, P_adv = _adversary_mdp(cmdp, pi, signal)
    S = cmdp.n_states
    rows = np.arange(S)
    nu = rows.copy()
    for it in range(1, max_iterations + 1):
        P_nu = P_adv[rows, nu]
        V = np.linalg.solve(np.eye(S) - cmdp.gamma * P_nu, f[rows, nu])
        Q = np.where(B, f + cmdp.gamma * P_adv @ V, -np.inf)
        current = Q[rows, nu]
        better = Q.max(axis=1) > current + 1e-10 * (1 + np.abs(current))
        if not better.any():
            return _adversary_result(cmdp, pi, nu, attack, epsilon, p, it)
        nu = np.where(better, Q.argmax(axis=1), nu)
    raise RuntimeError(f"policy iteration did not converge in {max_iterations} iterations")
