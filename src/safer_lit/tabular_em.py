r"""Exact tabular E-step and M-steps: Eqs. (4)-(6), (7), (8) and (62) on a finite CMDP.

On a :class:`~safer_lit.tabular.TabularCMDP` every expectation of the EM steps is a finite
sum, so the steps the deep learners approximate can be solved exactly, to machine
precision, with one $(\eta, \lambda)$ pair (and one $(\beta, \tilde\beta)$ pair) for all
states, as in the paper:

* **E-step** (:func:`exact_estep`), Eq. (4) through its dual, Eq. (6):
  $\max_q \mathbb{E}_\rho\mathbb{E}_q Q_r$ s.t. $\mathbb{E}_\rho\mathbb{E}_q Q_c \le \kappa$,
  $\mathbb{E}_\rho D_{KL}[q\|\pi_i] \le \delta$, solved by
  $q^*(a|s) \propto \pi_i(a|s)\exp((Q_r - \lambda^* Q_c)/\eta^*)$ (Eq. 5).
* **Vanilla M-step** (:func:`vanilla_mstep`), Eq. (7):
  $\max_\pi \mathbb{E}_\rho\mathbb{E}_{q}\log\pi(a|s)$ s.t.
  $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi] \le \xi$, whose solution is the mixture
  $(q + \beta\pi_i)/(1+\beta)$.
* **Robust M-step** (:func:`robust_mstep`), Eqs. (7) and (8) together as in the Lagrangian
  of Eq. (62): the adversarial log-likelihood $\mathbb{E}_\rho\mathbb{E}_q\log\pi(a|\nu(s))$
  added, under the extra trust region $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|\nu(s))]
  \le \tilde\xi$, with its feasibility floor :func:`robust_kl_floor`.

$\rho$ is the state distribution of the trust regions; the package uses $d^{\pi_i}$ (the
readings of the paper's quantities are stated once, in :mod:`safer_lit.theory`). The
deep E-step is :mod:`safer_lit.estep`, the deep M-steps :mod:`safer_lit.mstep`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from . import tabular as tb
from .tabular import TabularCMDP

__all__ = ["TabularEStep", "ETA_MIN", "MULTIPLIER_MAX", "softmax", "exact_estep",
           "estep_threshold", "InfeasibleMStep", "TabularMStep", "mstep_objective", "vanilla_mstep",
           "robust_kl_floor", "robust_mstep"]


# ---------------------------------------------------------------------------
# Exact tabular E-step (Eqs. 4-6)
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class TabularEStep:
    r"""Solution of the tabular E-step, Eq. (4), in the form of Eq. (5)."""

    q: np.ndarray
    r"""$q^*(a|s) \propto \pi_i(a|s)\exp((Q_r - \lambda^* Q_c)/\eta^*)$, shape ``(S, A)``."""
    eta: float
    r"""Temperature $\eta^* \ge 0$ (the KL constraint's multiplier)."""
    lam: float
    r"""Cost multiplier $\lambda^* \ge 0$."""
    kl: float
    r"""$\mathbb{E}_\rho D_{KL}[q^*\|\pi_i]$ ($\le \delta$)."""
    cost: float
    r"""$\mathbb{E}_\rho\mathbb{E}_{q^*}Q_c$ ($\le \kappa$)."""
    reward: float
    r"""$\mathbb{E}_\rho\mathbb{E}_{q^*}Q_r$, the maximised objective."""
    dual: float
    r"""$g(\eta^*, \lambda^*)$ of Eq. (6); equals ``reward`` at the optimum (zero duality gap)."""


ETA_MIN = 1e-10
"""Smallest temperature; below it q* is the greedy policy (the KL constraint is slack)."""
MULTIPLIER_MAX = 1e12
"""A multiplier that would have to exceed this means the constraint cannot be met."""


def softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _row_kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(p > 0, p * (np.log(p) - np.log(q)), 0.0)
    return t.sum(axis=-1)


def _increasing_root(f, lo: float, hi: float) -> float:
    """Root of an increasing f on [lo, hi] with f(lo) < 0 < f(hi), to machine precision."""
    return brentq(f, lo, hi, xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=500)


def _bracket_up(f, start: float = 1.0, cap: float = MULTIPLIER_MAX) -> float:
    """Smallest start * 2**k with f(.) <= 0 for decreasing f, or inf past ``cap``."""
    x = start
    while f(x) > 0:
        x *= 2.0
        if x > cap:
            return np.inf
    return x


def _check_rho(rho: np.ndarray, S: int) -> np.ndarray:
    rho = np.asarray(rho, dtype=float)
    if rho.shape != (S,) or rho.min() < 0 or abs(rho.sum() - 1) > 1e-8:
        raise ValueError(f"rho must be a distribution over the {S} states; got shape {rho.shape}")
    return rho


def exact_estep(pi: np.ndarray, q_r: np.ndarray, q_c: np.ndarray, rho: np.ndarray, kappa: float,
                delta: float) -> TabularEStep:
    r"""Exact tabular E-step, Eqs. (4)-(6), one $(\eta, \lambda)$ pair for all states.

    Solves $\max_q \mathbb{E}_\rho\mathbb{E}_q Q_r$ s.t. $\mathbb{E}_\rho\mathbb{E}_q Q_c \le \kappa$,
    $\mathbb{E}_\rho D_{KL}[q\|\pi] \le \delta$ through its dual, Eq. (6), whose minimiser gives
    $q^*$ by Eq. (5). With $\lambda$ fixed, $\mathbb{E}_\rho D_{KL}[q_{\eta,\lambda}\|\pi]$ decreases in
    $\eta$; along the path $\eta^*(\lambda)$ the cost decreases in $\lambda$ (the partial dual is
    convex). Both roots are found by bisection-type search (Brent) to machine precision.

    $\rho$ is the state distribution of the expectations (the package uses $d^{\pi_i}$).
    Raises ``ValueError`` when no $q$ in the KL ball meets the cost bound (the dual is then
    unbounded in $\lambda$, the case public code hides behind a cap on $\lambda$).
    """
    pi = np.asarray(pi, dtype=float)
    q_r, q_c = np.asarray(q_r, dtype=float), np.asarray(q_c, dtype=float)
    if q_r.shape != pi.shape or q_c.shape != pi.shape:
        raise ValueError(f"q_r, q_c must have the policy's shape {pi.shape}")
    rho = _check_rho(rho, pi.shape[0])
    kappa, delta = float(kappa), float(delta)
    if not delta > 0:
        raise ValueError(f"delta must be > 0; got {delta!r}")
    with np.errstate(divide="ignore"):
        log_pi = np.log(pi)

    def q_of(eta, lam):
        return softmax(log_pi + (q_r - lam * q_c) / eta)

    def kl_of(q):
        return float(rho @ _row_kl(q, pi))

    def eta_star(lam):
        if kl_of(q_of(ETA_MIN, lam)) <= delta:
            return ETA_MIN
        f = lambda log_eta: delta - kl_of(q_of(np.exp(log_eta), lam))   # noqa: E731, increasing
        hi = np.log(_bracket_up(lambda e: kl_of(q_of(e, lam)) - delta, start=1.0 + lam, cap=1e300))
        return float(np.exp(_increasing_root(f, np.log(ETA_MIN), hi)))

    def cost_of(lam):
        q = q_of(eta_star(lam), lam)
        return float(rho @ (q * q_c).sum(axis=1))

    # Round-off slack: with an action-independent Q_c the bound can only be met with equality.
    slack = 1e-10 * (1.0 + abs(kappa))
    if cost_of(0.0) <= kappa + slack:
        lam = 0.0
    else:
        hi = _bracket_up(lambda l: cost_of(l) - kappa - slack)
        if not np.isfinite(hi):
            raise ValueError(f"E-step infeasible: no q within KL delta = {delta} of pi has "
                             f"E_rho E_q Q_c <= kappa = {kappa} (least found "
                             f"{cost_of(MULTIPLIER_MAX):.6g})")
        lam = _increasing_root(lambda l: kappa - cost_of(l), 0.0, hi)
    eta = eta_star(lam)
    q = q_of(eta, lam)
    z = log_pi + (q_r - lam * q_c) / eta
    zmax = z.max(axis=1)
    log_norm = zmax + np.log(np.exp(z - zmax[:, None]).sum(axis=1))
    dual = lam * kappa + eta * delta + eta * float(rho @ log_norm)
    return TabularEStep(q=q, eta=eta, lam=float(lam), kl=kl_of(q),
                        cost=float(rho @ (q * q_c).sum(axis=1)),
                        reward=float(rho @ (q * q_r).sum(axis=1)), dual=float(dual))


def estep_threshold(cmdp: TabularCMDP, pi: np.ndarray, kappa: float) -> float:
    r"""The E-step's per-state threshold for a CMDP budget $\kappa$ on $V_c(\mu_0)$ (first order).

    Eq. (4) bounds $\mathbb{E}_{\rho}\mathbb{E}_q Q_c^{\pi_i}$, a per-state quantity, while Eq. (1)
    bounds $V_c(\mu_0)$. By the performance-difference identity, to first order in $q - \pi_i$,
    $V_c^q(\mu_0) \le \kappa$ iff $\mathbb{E}_{d^{\pi_i}}\mathbb{E}_q Q_c^{\pi_i} \le
    \mathbb{E}_{d^{\pi_i}}V_c^{\pi_i} + (1-\gamma)(\kappa - V_c^{\pi_i}(\mu_0))$, the value returned.
    At $\kappa = V_c^{\pi_i}(\mu_0)$, $q = \pi_i$ meets it with equality.
    """
    ev = tb.evaluate(cmdp, tb.check_policy(cmdp, pi, "pi", single=True))
    return float(ev.d_pi @ ev.v_c + (1 - cmdp.gamma) * (kappa - ev.v_c_mu0))


# ---------------------------------------------------------------------------
# Exact tabular M-steps (Eqs. 7, 8, 62)
# ---------------------------------------------------------------------------

class InfeasibleMStep(ValueError):
    """The robust M-step's constraints cannot both be met (Eq. 8's threshold is below its floor)."""


@dataclass(frozen=True, eq=False)
class TabularMStep:
    r"""Solution of a tabular M-step, Eq. (7) or Eqs. (7)+(8) as combined in Eq. (62)."""

    pi: np.ndarray
    r"""The new policy $\pi_{i+1}$, shape ``(S, A)``."""
    beta: float
    r"""Multiplier $\beta$ of the vanilla trust region, Eq. (62)."""
    beta_adv: float
    r"""Multiplier $\tilde\beta$ of the adversarial trust region (0 for the vanilla M-step)."""
    kl: float
    r"""$\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi_{i+1}(\cdot|s)]$ ($\le \xi$)."""
    kl_adv: float
    r"""$\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi_{i+1}(\cdot|\nu(s))]$ ($\le \tilde\xi$; ``nan`` for the vanilla M-step)."""
    objective: float
    r"""The maximised objective (:func:`mstep_objective`)."""


def mstep_objective(q: np.ndarray, pi: np.ndarray, rho: np.ndarray, nu: np.ndarray | None = None) -> float:
    r"""M-step objective: $\mathbb{E}_\rho\mathbb{E}_{q}\log\pi(a|s)$ (Eq. 7), plus $\mathbb{E}_\rho\mathbb{E}_q\log\pi(a|\nu(s))$ if ``nu`` is given (Eq. 62)."""
    q, pi, rho = np.asarray(q, float), np.asarray(pi, float), np.asarray(rho, float)
    with np.errstate(divide="ignore"):
        log_pi = np.log(pi)
    term = lambda lp: float(rho @ np.where(q > 0, q * lp, 0.0).sum(axis=1))   # noqa: E731
    value = term(log_pi)
    if nu is not None:
        value += term(log_pi[np.asarray(nu)])
    return value


def _check_mstep_inputs(pi_i, q, rho):
    pi_i, q = np.asarray(pi_i, float), np.asarray(q, float)
    if pi_i.ndim != 2 or q.shape != pi_i.shape:
        raise ValueError(f"pi_i and q must both have shape (S, A); got {pi_i.shape} and {q.shape}")
    if pi_i.min() <= 0:
        raise ValueError("pi_i must have full support (the trust-region KL[pi_i || pi] is infinite otherwise)")
    return pi_i, q, _check_rho(rho, pi_i.shape[0])


def vanilla_mstep(pi_i: np.ndarray, q: np.ndarray, rho: np.ndarray, xi: float) -> TabularMStep:
    r"""Exact tabular vanilla M-step, Eq. (7): $\max_\pi \mathbb{E}_\rho\mathbb{E}_q\log\pi$ s.t. $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi] \le \xi$.

    Closed form: the Lagrangian $\sum_s\rho(s)\sum_a(q + \beta\pi_i)(a|s)\log\pi(a|s)$ is maximised
    state by state by $\pi_\beta = (q + \beta\pi_i)/(1+\beta)$, a mixture of $q^*$ and $\pi_i$.
    The KL grows along the mixture, so $\beta$ is the root of $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi_\beta] = \xi$
    (Brent, machine precision), or $\beta = 0$ ($\pi = q$) if $q$ is inside the trust region.
    The formula is applied at every state, including any with $\rho(s) = 0$.
    """
    pi_i, q, rho = _check_mstep_inputs(pi_i, q, rho)
    xi = float(xi)
    if not xi > 0:
        raise ValueError(f"xi must be > 0; got {xi!r}")
    kl = lambda t: float(rho @ _row_kl(pi_i, t * q + (1 - t) * pi_i))   # noqa: E731
    if kl(1.0) <= xi:
        t = 1.0
    else:
        t = _increasing_root(lambda t: kl(t) - xi, 0.0, 1.0)
    pi = t * q + (1 - t) * pi_i
    return TabularMStep(pi=pi, beta=(1 - t) / t, beta_adv=0.0, kl=kl(t), kl_adv=float("nan"),
                        objective=mstep_objective(q, pi, rho))




def robust_kl_floor(pi_i: np.ndarray, rho: np.ndarray, nu: np.ndarray, xi: float | None = None) -> float:
    r"""The least adversarial KL $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|\nu(s))]$ any $\pi$ reaches; Eq. (8) needs $\tilde\xi$ above it.

    Without ``xi``: attained at $\pi(\cdot|u) \propto \sum_{s:\nu(s)=u}\rho(s)\pi_i(\cdot|s)$, the
    $\rho$-weighted mean over the states perceived as $u$; zero iff $\pi_i$ agrees on every such
    group (e.g. $\nu$ = identity). With ``xi``: subject also to the vanilla trust region
    $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi] \le \xi$ of the robust M-step. Minimising the first KL plus
    $\mu$ times the second gives $\pi_\mu(\cdot|u) \propto \sum_{s:\nu(s)=u}\rho(s)\pi_i(\cdot|s) + \mu\rho(u)\pi_i(\cdot|u)$,
    whose vanilla KL decreases in $\mu$; $\mu^*$ is its root at $\xi$ (Brent), or 0. The robust M-step
    is feasible iff $\tilde\xi$ is at least this value (strictly above it for a finite $\tilde\beta$).
    """
    pi_i = np.asarray(pi_i, float)
    rho = _check_rho(rho, pi_i.shape[0])
    nu = np.asarray(nu)
    Wp = np.zeros_like(pi_i)
    np.add.at(Wp, nu, rho[:, None] * pi_i)
    Pp = rho[:, None] * pi_i

    def policy(mu):
        w = Wp + mu * Pp
        mass = w.sum(axis=1, keepdims=True)
        return np.where(mass > 0, w / np.where(mass > 0, mass, 1.0), pi_i)

    mu = 0.0
    if xi is not None:
        xi = float(xi)
        kl1 = lambda mu: float(rho @ _row_kl(pi_i, policy(mu)))   # noqa: E731, decreasing
        if kl1(0.0) > xi:
            hi = _bracket_up(lambda m: kl1(m) - xi)
            mu = hi if not np.isfinite(hi) else _increasing_root(lambda m: xi - kl1(m), 0.0, hi)
    return max(0.0, float(rho @ _row_kl(pi_i, policy(mu)[nu])))


def robust_mstep(pi_i: np.ndarray, q: np.ndarray, rho: np.ndarray, nu: np.ndarray, xi: float,
                 xi_adv: float) -> TabularMStep:
    r"""Exact tabular robust M-step: Eqs. (7) and (8) together, as in the Lagrangian of Eq. (62).

    $\max_\pi \mathbb{E}_\rho\mathbb{E}_q[\log\pi(a|s) + \log\pi(a|\nu(s))]$ s.t.
    $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|s)] \le \xi$ and
    $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|\nu(s))] \le \tilde\xi$ (``xi_adv``).

    Closed form for given multipliers: collecting the terms of each perceived state $u$,
    $\pi(\cdot|u) \propto w(\cdot|u) = \rho(u)(q + \beta\pi_i)(\cdot|u) + \sum_{s:\nu(s)=u}\rho(s)(q + \tilde\beta\pi_i)(\cdot|s)$.
    The dual $D(\beta,\tilde\beta)$ is convex; for fixed $\tilde\beta$ the first KL decreases in
    $\beta$, and along $\beta^*(\tilde\beta)$ the adversarial KL decreases in $\tilde\beta$, so both
    multipliers are nested Brent roots (machine precision). $\nu$ is held fixed during the step
    (Algorithm 2, line 17). Raises :class:`InfeasibleMStep` if $\tilde\xi$ cannot be met.
    """
    pi_i, q, rho = _check_mstep_inputs(pi_i, q, rho)
    nu = np.asarray(nu)
    S = pi_i.shape[0]
    if nu.shape != (S,) or not np.issubdtype(nu.dtype, np.integer) or nu.min() < 0 or nu.max() >= S:
        raise ValueError(f"nu must be an integer array of {S} state indices")
    xi, xi_adv = float(xi), float(xi_adv)
    if not (xi > 0 and xi_adv > 0):
        raise ValueError(f"xi and xi_adv must be > 0; got {xi!r}, {xi_adv!r}")
    floor = robust_kl_floor(pi_i, rho, nu, xi)
    if not xi_adv > floor:
        raise InfeasibleMStep(f"robust M-step infeasible: xi_adv = {xi_adv} is not above the least "
                              f"adversarial KL reachable with the vanilla KL <= xi = {xi}, {floor:.6g}")
    base = rho[:, None] * q
    Wq = np.zeros_like(q)
    np.add.at(Wq, nu, rho[:, None] * q)
    Wp = np.zeros_like(q)
    np.add.at(Wp, nu, rho[:, None] * pi_i)
    Pp = rho[:, None] * pi_i

    def policy(beta, beta_adv):
        w = base + Wq + beta * Pp + beta_adv * Wp
        mass = w.sum(axis=1, keepdims=True)
        return np.where(mass > 0, w / np.where(mass > 0, mass, 1.0), pi_i)

    def kls(pi):
        return float(rho @ _row_kl(pi_i, pi)), float(rho @ _row_kl(pi_i, pi[nu]))

    def beta_star(beta_adv):
        if kls(policy(0.0, beta_adv))[0] <= xi:
            return 0.0
        hi = _bracket_up(lambda b: kls(policy(b, beta_adv))[0] - xi)
        if not np.isfinite(hi):
            raise InfeasibleMStep(f"robust M-step: the vanilla trust region xi = {xi} cannot be met")
        return _increasing_root(lambda b: xi - kls(policy(b, beta_adv))[0], 0.0, hi)

    def kl_adv_path(beta_adv):
        return kls(policy(beta_star(beta_adv), beta_adv))[1]

    if kl_adv_path(0.0) <= xi_adv:
        beta_adv = 0.0
    else:
        hi = _bracket_up(lambda b: kl_adv_path(b) - xi_adv)
        if not np.isfinite(hi):
            raise InfeasibleMStep(
                f"robust M-step infeasible: xi_adv = {xi_adv} is below the least adversarial KL "
                f"reachable with the vanilla KL <= xi = {xi} ({kl_adv_path(MULTIPLIER_MAX):.6g}; "
                f"floor without it {robust_kl_floor(pi_i, rho, nu):.6g})")
        beta_adv = _increasing_root(lambda b: xi_adv - kl_adv_path(b), 0.0, hi)
    beta = beta_star(beta_adv)
    pi = policy(beta, beta_adv)
    kl, kl_adv = kls(pi)
    return TabularMStep(pi=pi, beta=float(beta), beta_adv=float(beta_adv), kl=kl, kl_adv=kl_adv,
                        objective=mstep_objective(q, pi, rho, nu))
