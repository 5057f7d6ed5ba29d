r"""Constrained E-step, Section 4.2: Eqs. (4)-(6), Proposition 1 (proof in Appendix A.6).

SAFER shares its E-step with CVPO. Given the critics at K sampled actions of N
states, the E-step finds non-parametric action weights $q(a|s)$ that maximise
reward while meeting the cost bound and staying near the old policy:

$$\max_q \; \mathbb{E}_s \mathbb{E}_{q(\cdot|s)}[Q_r] \quad\text{s.t.}\quad
\mathbb{E}_s \mathbb{E}_{q(\cdot|s)}[Q_c] \le \kappa, \quad
\mathbb{E}_s\, D_{KL}(q(\cdot|s) \,\|\, \pi_{\theta_i}(\cdot|s)) \le \delta \qquad (4)$$

Proposition 1: the optimum is the re-weighting of Eq. (5),

$$q^*(a|s) \propto \pi_{\theta_i}(a|s)\,\exp\big((Q_r(s,a) - \lambda^* Q_c(s,a))/\eta^*\big), \qquad (5)$$

where $(\eta^*, \lambda^*)$ minimise the convex dual of Eq. (6),

$$g(\eta, \lambda) = \lambda\kappa + \eta\delta + \eta\,\mathbb{E}_s \log
\mathbb{E}_{\pi_{\theta_i}} \exp\big((Q_r - \lambda Q_c)/\eta\big). \qquad (6)$$

Public API
----------
- :func:`dual` evaluates $g$ with its gradient and Hessian in closed form.
  The gradient is the constraint slack: $\partial g/\partial\eta = \delta -
  \mathrm{KL}(q\|\pi)$ and $\partial g/\partial\lambda = \kappa - \mathbb{E}_q[Q_c]$.
- :func:`optimal_weights` is Eq. (5); :func:`weights_summary` gives the
  reward, cost and KL of any weights; :func:`lagrangian` is Eqs. (43)-(46).
- :func:`min_cost_in_kl_ball` is the infeasibility certificate.
- :func:`solve_dual` is the fast solver used in training (projected Newton; the
  solver itself is the private :mod:`safer_lit._estep_newton`, on the one-pass
  evaluation of :mod:`safer_lit._estep_problem`).
- The references and test problems live in :mod:`safer_lit.estep_reference` and
  are importable from here too: :func:`dual_cvxpy` (Eq. 6 with exponential cones)
  and :func:`primal_cvxpy` (Eq. 4 over the simplex with ``rel_entr``), for tests
  and teaching, not for training; :func:`solve_dual_slsqp`, the baseline (SciPy
  SLSQP on Eq. (6) with a finite-difference gradient, with the settings of the
  public CVPO code); :func:`random_instance` and :func:`one_dimensional_example`.
  The solver benchmark is ``benchmarks/estep.py`` (``BENCHMARKS.md``).

Decisions (and where the paper leaves room)
-------------------------------------------
1. **One (eta, lam) for the batch, uniform rho.** Eq. (6) averages the
   per-state log-mean-exp over states with one shared pair, as the public CVPO
   code does. The primal that matches it (Eq. 4 with $\rho$ uniform over the N
   batch states) has a separate $q(\cdot|s)$ per state but the KL and cost
   constraints on the *average over states*. :func:`primal_cvxpy` solves
   exactly that, so its two constraint multipliers equal $(\eta^*, \lambda^*)$.
2. **Prior weights.** ``weights`` are the prior $\pi_{\theta_i}(a|s)$ over the K
   particles, shape (K,) or (N, K), normalised per state here. ``None`` means
   uniform (actions sampled from $\pi_{\theta_i}$, so each particle has weight
   1/K). A zero weight removes that particle.
3. **lam* = 0 (cost slack)** is exact: when $\lambda = 0$ and $\partial
   g/\partial\lambda \ge 0$, lambda is held at exactly 0 and Newton runs on eta.
4. **Infeasibility.** If no $q$ inside the KL ball meets the cost bound, $g$ is
   unbounded below as $\lambda \to \infty$. The check is exact: the least
   average cost reachable within the KL ball, $c_{\min}$, is itself a 1-D
   problem of the same form (Eq. 6 with $Q_r := -Q_c$ and no cost constraint),
   solved by the same Newton code (:func:`min_cost_in_kl_ball`). It runs only
   when needed: when $\pi_{\theta_i}$ itself violates the bound *and* either
   the quadratic start predicts infeasibility or Newton does not converge. A
   converged KKT point is itself a certificate of feasibility. If
   $c_{\min} > \kappa - 10^{-9}$ (normalised; within that margin Slater's
   condition fails and $\lambda^*$ is unbounded too) the status is
   ``"infeasible"``, ``lam = inf``, ``eta = nan``, ``value = -inf``, and the
   returned weights are the fallback: **the weights of least expected cost
   within the KL ball** (so ``cost`` is $c_{\min}$, telling by how much the
   bound cannot be met). The public code instead caps lambda (1e5, 500 or 20);
   we never return a capped number.
5. **eta* = 0 (KL slack).** The KL bound is inactive at the optimum when
   $K = 1$, when every action of a state has the same Q values, when $Q_r$ is
   constant within each state, or when delta is at least the KL of the greedy
   (LP) solution; always when delta >= $E_s \max_a \log(1/\pi(a|s))$ (log K
   for a uniform prior), which is checked up front. Then $g$ attains its
   minimum on the boundary $\eta = 0$, where $g(0, \lambda) = \lambda\kappa +
   \mathbb{E}_s\max_a (Q_r - \lambda Q_c)$ (the limit of the log-mean-exp), and
   the status is ``"kl_slack"`` with ``eta = 0.0`` and value $g(0,
   \lambda^*)$. The weights are the $\eta \to 0$ limit of Eq. (5): all mass on
   the maximisers of $Q_r - \lambda^* Q_c$, ties split in proportion to the
   prior and, when the cost bound is active, the tied actions tilted by
   $e^{-\mu Q_c}$ so that the bound holds with equality. Numerically $\eta$ is
   held at ``ETA_FLOOR`` (1e-8, normalised); the KL and cost are recomputed from
   the weights. The primal optimum need not be unique here (with constant $Q_r$
   any feasible $q$ is optimal; we return the one Eq. (5) tends to).
6. **K = 1** is the extreme of 5: $q = \pi = 1$, KL = 0, ``"kl_slack"`` with
   ``eta = lam = 0`` when the cost bound holds, ``"infeasible"`` otherwise.

Tolerances are in normalised units: $Q_r$ and $Q_c$ centred per state and divided
by one global scale each (:mod:`safer_lit._estep_problem`); "cost units" are that
scale of $Q_c$.

Statuses (:data:`STATUSES`)
---------------------------
``"optimal"``
    $\eta^* > 0$ and the KKT conditions hold to ``tol`` (default 1e-8):
    $|KL - \delta| \le$ ``tol`` $\cdot\,\delta$, and either $\lambda^* > 0$ with
    $|\mathbb{E}_q Q_c - \kappa| \le$ ``tol`` cost units, or $\lambda^* = 0$
    exactly with $\mathbb{E}_q Q_c \le \kappa$. Each row of ``q`` sums to 1.
``"kl_slack"``
    $\eta^* = 0$: the KL bound is not active (decision 5); KL <= delta, and
    the cost bound holds to ``tol`` (or to $10^{-7}\max(1, \lambda)$ cost
    units when the tie cannot be resolved more finely).
``"infeasible"``
    No weights within KL delta of the prior meet the cost bound (decision 4).
``"max_iter"``
    Neither path met the tolerance; the last iterate is returned and
    ``message`` gives the KKT residuals: reported, never hidden.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._estep_newton import ETA_FLOOR, min_cost as _min_cost, solve as _solve
from ._estep_problem import Problem as _Problem

__all__ = [
    "ETA_FLOOR", "STATUSES", "DualEval", "DualSolution", "MinCost", "WeightsSummary",
    "dual", "optimal_weights", "weights_summary", "lagrangian", "min_cost_in_kl_ball",
    "solve_dual",
    # from safer_lit.estep_reference (see __getattr__ below)
    "dual_cvxpy", "primal_cvxpy", "solve_dual_slsqp", "CVXPY_TIGHT", "EStepInstance",
    "REGIMES", "random_instance", "one_dimensional_example",
]

STATUSES: dict[str, str] = {
    "optimal": "eta* > 0; KKT conditions met to tolerance (lam* may be exactly 0)",
    "kl_slack": "eta* = 0: the KL bound is inactive; q* is the eta -> 0 limit of Eq. (5)",
    "infeasible": "no q within KL delta of the prior meets the cost bound; "
                  "q is the least-cost q in the KL ball, lam = inf, value = -inf",
    "max_iter": "not converged within max_iter; last iterate returned",
}
"""Every status :func:`solve_dual` can return, with its meaning."""



# ---------------------------------------------------------------------------
# Results
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class DualEval:
    """The dual g of Eq. (6) at one (eta, lam), with its derivatives."""

    value: float
    """g(eta, lam)."""
    grad: np.ndarray
    """(dg/deta, dg/dlam) = (delta - KL(q||pi), kappa - E_q[Q_c]): the constraint slacks."""
    hess: np.ndarray
    """2 x 2 Hessian in (eta, lam); ``nan`` at eta = 0, where g is not smooth."""
    kl: float
    """Mean over states of KL(q(.|s) || pi(.|s)) for the q of Eq. (5) at (eta, lam)."""
    cost: float
    """Mean over states of E_q[Q_c] for that q."""


@dataclass(frozen=True)
class DualSolution:
    """Solution of the E-step: multipliers of Eq. (6) and weights of Eq. (5)."""

    eta: float
    """eta*: temperature / multiplier of the KL bound (0 when ``kl_slack``, nan when infeasible)."""
    lam: float
    """lambda*: multiplier of the cost bound (exactly 0 when the bound is slack, inf when infeasible)."""
    value: float
    """Dual value g(eta*, lam*) (= the primal optimum, mean over states of E_q*[Q_r])."""
    q: np.ndarray
    """Weights q*(a|s), shape (N, K); each row sums to 1."""
    kl: float
    """Achieved mean KL(q* || pi); equals delta when eta* > 0."""
    cost: float
    """Achieved mean E_q*[Q_c]; <= kappa unless infeasible."""
    iterations: int
    """Newton iterations (one exp pass each); on the robust and degenerate paths,
    passes over the particles; for cvxpy and SLSQP, the solver's own count."""
    status: str
    """One of :data:`STATUSES`."""
    message: str = ""
    """Details, e.g. the KKT residuals or the least reachable cost."""
    solver: str = "newton"
    """Which solver produced it (``newton``, ``cvxpy-dual``, ``cvxpy-primal``, ``slsqp``)."""
    solver_time: float | None = None
    """Time inside the external solver, seconds (cvxpy only)."""


@dataclass(frozen=True)
class MinCost:
    """Least average cost reachable within the KL ball (the infeasibility certificate)."""

    cost: float
    """min_q E_s E_q[Q_c] s.t. E_s KL(q||pi) <= delta."""
    q: np.ndarray
    """The minimising weights, shape (N, K)."""
    kl: float
    """Their KL (= delta unless the greedy least-cost q is already inside the ball)."""
    eta: float
    """The temperature of that 1-D problem (0 when its KL bound is inactive)."""



# ---------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------

def _as_matrix(name: str, value: Any, *, finite: bool = True) -> np.ndarray:
    """``value`` as a float64 (N, K) array; ``finite=False`` leaves the NaN/inf check
    to the caller (:class:`~safer_lit._estep_problem.Problem` does it on the row means
    it needs anyway)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be a real (N, K) array; got {type(value).__name__}") from None
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] < 1:
        raise ValueError(f"{name} must have shape (N states, K actions) with N, K >= 1; "
                         f"got shape {arr.shape}")
    if not finite:
        return arr
    # 0 * x is NaN exactly when x is NaN or +-inf, so one BLAS product over the
    # rows finds any non-finite entry (faster than isfinite, which allocates).
    with np.errstate(invalid="ignore"):
        probe = float((arr @ np.zeros(arr.shape[1])).sum())
    if not math.isfinite(probe):
        raise ValueError(f"{name} must be finite; it holds NaN or inf")
    return arr


def _as_scalar(name: str, value: Any, *, positive: bool = False, allow_inf: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        if not (isinstance(value, np.ndarray) and value.ndim == 0):
            raise TypeError(f"{name} must be a real number; got {value!r}")
    x = float(value)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ValueError(f"{name} must be finite; got {x}")
    if positive and not x > 0:
        raise ValueError(f"{name} must be > 0; got {x}")
    return x



def _check(q_r: Any, q_c: Any, kappa: Any, delta: Any, weights: Any, *, finite: bool = True):
    """Validated (q_r, q_c, kappa, delta, weights); ``finite=False`` defers the
    NaN/inf check of q_r, q_c to :class:`~safer_lit._estep_problem.Problem`, which always
    makes it."""
    r = _as_matrix("q_r", q_r, finite=finite)
    c = _as_matrix("q_c", q_c, finite=finite)
    if r.shape != c.shape:
        raise ValueError(f"q_r and q_c must have the same shape; got {r.shape} and {c.shape}")
    kappa = _as_scalar("kappa", kappa, allow_inf=True)
    if kappa == -math.inf:
        raise ValueError("kappa must not be -inf")
    delta = _as_scalar("delta", delta, positive=True)
    n, k = r.shape
    w = None
    if weights is not None:
        try:
            w = np.asarray(weights, dtype=np.float64)
        except (TypeError, ValueError):
            raise TypeError("weights must be a real array of shape (K,) or (N, K)") from None
        if w.shape == (k,):
            w = np.broadcast_to(w, (n, k))
        if w.shape != (n, k):
            raise ValueError(f"weights must have shape ({k},) or ({n}, {k}); got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("weights must be finite; they hold NaN or inf")
        if np.any(w < 0):
            raise ValueError("weights must be >= 0 (they are the prior pi_old(a|s)); "
                             f"got a minimum of {w.min()}")
        if np.any(w.sum(axis=1) <= 0):
            raise ValueError("each row of weights must have a positive sum")
        w = w / w.sum(axis=1, keepdims=True)
        if np.all(w == w[:, :1]):      # equal weights in every row: the uniform case
            w = None
    return r, c, kappa, delta, w



# ---------------------------------------------------------------------------
# Eqs. (4)-(6)
# ---------------------------------------------------------------------------

def dual(eta: float, lam: float, q_r: Any, q_c: Any, kappa: float, delta: float,
         weights: Any = None) -> DualEval:
    r"""Dual function g(eta, lambda) of the constrained E-step, Eq. (6), with derivatives.

    $g = \lambda\kappa + \eta\delta + \eta\,E_s \log E_\pi \exp((Q_r - \lambda Q_c)/\eta)$,
    evaluated with a per-state max shift (log-sum-exp), so no ``exp`` overflows.

    Gradient (the constraint slacks, by the envelope theorem):
      - $\partial g/\partial\eta = \delta - E_s\,\mathrm{KL}(q\|\pi)$,
      - $\partial g/\partial\lambda = \kappa - E_s E_q[Q_c]$,

    with $q$ of Eq. (5) at $(\eta, \lambda)$. Hessian, with $f = Q_r - \lambda Q_c$:
      - $\partial^2 g/\partial\eta^2 = E_s \mathrm{Var}_q[f] / \eta^3$,
      - $\partial^2 g/\partial\eta\partial\lambda = E_s \mathrm{Cov}_q[f, Q_c] / \eta^2$,
      - $\partial^2 g/\partial\lambda^2 = E_s \mathrm{Var}_q[Q_c] / \eta$,

    i.e. $\eta^{-1} E_s \mathrm{Cov}_q[(f/\eta, Q_c)]$, positive semidefinite, so g is convex.

    At ``eta = 0`` the value is the limit $\lambda\kappa + E_s \max_a f$, the gradient
    is the one-sided limit (greedy q, ties split by the prior) and the Hessian is nan.
    """
    r, c, kappa, delta, w = _check(q_r, q_c, kappa, delta, weights)
    eta = _as_scalar("eta", eta)
    lam = _as_scalar("lam", lam)
    if eta < 0 or lam < 0:
        raise ValueError(f"eta and lam must be >= 0; got eta={eta}, lam={lam}")
    if not math.isfinite(kappa):
        raise ValueError("dual needs a finite kappa")
    prob = _Problem(r, c, kappa, delta, w, workspace=True)
    eta_n, lam_n = prob.to_norm(eta, lam)
    sr, sc = prob.scale_r, prob.scale_c
    if eta == 0.0:
        g, kl, cost, _ = prob.limit(lam_n)
        return DualEval(value=prob.value_from_norm(g),
                        grad=np.array([delta - kl, sc * (prob.kappa - cost)]),
                        hess=np.full((2, 2), math.nan), kl=kl, cost=prob.cost_from_norm(cost))
    ev = prob.evaluate(eta_n, lam_n)
    hess = np.array([[ev.h_ee / sr, sc * ev.h_el / sr],
                     [sc * ev.h_el / sr, sc * sc * ev.h_ll / sr]])
    return DualEval(value=prob.value_from_norm(ev.g), grad=np.array([ev.g_eta, sc * ev.g_lam]),
                    hess=hess, kl=ev.kl, cost=prob.cost_from_norm(ev.cost))


def optimal_weights(eta: float, lam: float, q_r: Any, q_c: Any, weights: Any = None) -> np.ndarray:
    r"""The weights of Eq. (5): $q(a|s) = \pi(a|s)\exp((Q_r - \lambda Q_c)/\eta)/Z(s)$.

    Shape (N, K); rows sum to 1. ``eta = 0`` gives the limit: the prior's mass on
    the maximisers of $Q_r - \lambda Q_c$.
    """
    r, c, _, _, w = _check(q_r, q_c, 0.0, 1.0, weights)
    eta = _as_scalar("eta", eta)
    lam = _as_scalar("lam", lam)
    if eta < 0 or lam < 0:
        raise ValueError(f"eta and lam must be >= 0; got eta={eta}, lam={lam}")
    prob = _Problem(r, c, 0.0, 1.0, w, workspace=True)
    eta_n, lam_n = prob.to_norm(eta, lam)
    if eta == 0.0:
        return np.ascontiguousarray(prob.limit(lam_n)[3])
    prob.evaluate(eta_n, lam_n, hessian=False)
    return np.ascontiguousarray(prob.weights())


@dataclass(frozen=True)
class WeightsSummary:
    """Terms of Eq. (4) for given weights q, averaged over states."""

    reward: float
    """E_s E_q[Q_r] (the objective)."""
    cost: float
    """E_s E_q[Q_c] (must be <= kappa)."""
    kl: float
    """E_s KL(q(.|s) || pi(.|s)) (must be <= delta)."""


def weights_summary(q: Any, q_r: Any, q_c: Any, weights: Any = None) -> WeightsSummary:
    """Objective, cost and KL of Eq. (4) for any weights q of shape (N, K)."""
    r, c, _, _, w = _check(q_r, q_c, 0.0, 1.0, weights)
    q = _as_matrix("q", q)
    if q.shape != r.shape:
        raise ValueError(f"q must have shape {r.shape}; got {q.shape}")
    if np.any(q < 0):
        raise ValueError("q must be >= 0")
    p = np.full(r.shape, 1.0 / r.shape[1]) if w is None else w
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(q > 0, q * (np.log(q) - np.log(p)), 0.0)
    return WeightsSummary(reward=float((q * r).sum(axis=1).mean()),
                          cost=float((q * c).sum(axis=1).mean()),
                          kl=float(terms.sum(axis=1).mean()))


def lagrangian(q: Any, eta: float, lam: float, q_r: Any, q_c: Any, kappa: float,
               delta: float, weights: Any = None) -> float:
    r"""Lagrangian of Eqs. (43)-(46) for weights q whose rows sum to 1 (so the
    $\gamma$ term vanishes): $E_q Q_r + \lambda(\kappa - E_q Q_c) + \eta(\delta - KL)$,
    everything averaged over states. Its maximum over q is g(eta, lam) (Eq. 51)."""
    s = weights_summary(q, q_r, q_c, weights)
    return s.reward + lam * (kappa - s.cost) + eta * (delta - s.kl)


def min_cost_in_kl_ball(q_c: Any, delta: float, weights: Any = None, *,
                        tol: float = 1e-8, max_iter: int = 50) -> MinCost:
    r"""Least average cost within the KL ball: $\min_q E_s E_q[Q_c]$ s.t. $E_s KL(q\|\pi)
    \le \delta$ (decision 4).

    This is the $\lambda \to \infty$ limit of Eq. (6) divided by $\lambda$, a 1-D
    problem of the same form: Eq. (6) with $Q_r := -Q_c$ and no cost bound, so
    $q \propto \pi \exp(-Q_c/\eta)$. The E-step with bound kappa is feasible iff
    ``min_cost_in_kl_ball(q_c, delta).cost <= kappa``.
    """
    c = _as_matrix("q_c", q_c)
    _, c, _, delta, w = _check(np.zeros_like(c), c, 0.0, delta, weights)
    prob = _Problem(np.zeros_like(c), c, 0.0, delta, w, workspace=True)
    if prob.flat_c:
        p = np.full(c.shape, 1.0 / c.shape[1]) if w is None else w.copy()
        return MinCost(cost=prob.offset_c, q=p, kl=0.0, eta=0.0)
    cost, kl, eta, res = _min_cost(prob, tol, max_iter)
    at_floor = res.at_floor
    return MinCost(cost=prob.cost_from_norm(cost), q=prob.weights(), kl=kl,
                   eta=0.0 if at_floor else eta * prob.scale_c)


# ---------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------

def solve_dual(q_r: Any, q_c: Any, kappa: float, delta: float, weights: Any = None, *,
               init: tuple[float, float] | None = None, tol: float = 1e-8,
               max_iter: int = 50) -> DualSolution:
    r"""Solve the dual of Eq. (6) by projected Newton and return q* of Eq. (5).

    Parameters
    ----------
    q_r, q_c : (N, K) arrays
        $Q_r$ and $Q_c$ at K sampled actions of N states.
    kappa : float
        Cost bound of Eq. (4) (per-step units of $Q_c$; ``inf`` means none).
    delta : float
        KL bound of Eq. (4), > 0.
    weights : (K,) or (N, K) array, optional
        Prior $\pi_{\theta_i}(a|s)$ of the particles; ``None`` = uniform.
    init : (eta, lam), optional
        Warm start, e.g. the previous training step's solution.
    tol : float
        KKT tolerance: $|KL - \delta| \le$ tol $\cdot\,\delta$ and
        $|E_q Q_c - \kappa| \le$ tol in normalised cost units
        (:mod:`safer_lit._estep_problem`).
    max_iter : int
        Newton iterations per phase.

    Returns
    -------
    DualSolution
        See :data:`STATUSES` for what each status guarantees.
    """
    r, c, kappa, delta, w = _check(q_r, q_c, kappa, delta, weights, finite=False)
    if init is not None:
        init = (_as_scalar("init eta", init[0], positive=True), _as_scalar("init lam", init[1]))
        if init[1] < 0:
            raise ValueError(f"init lam must be >= 0; got {init[1]}")
    prob = _Problem(r, c, kappa, delta, w, workspace=True)
    status, eta, lam, g, kl, cost, q, its, msg = _solve(prob, init, tol, max_iter)
    if status == "infeasible":
        return DualSolution(eta=math.nan, lam=math.inf, value=-math.inf, q=q, kl=kl,
                            cost=prob.cost_from_norm(cost), iterations=its, status=status,
                            message=msg)
    eta_o, lam_o = prob.from_norm(eta, lam)
    return DualSolution(eta=eta_o, lam=lam_o, value=prob.value_from_norm(g), q=q, kl=kl,
                        cost=prob.cost_from_norm(cost), iterations=its, status=status,
                        message=msg)


# ---------------------------------------------------------------------------
# References and test problems, importable from here
# ---------------------------------------------------------------------------

_REFERENCE_NAMES = ("dual_cvxpy", "primal_cvxpy", "solve_dual_slsqp", "CVXPY_TIGHT",
                    "EStepInstance", "REGIMES", "random_instance", "one_dimensional_example")


def __getattr__(name: str):
    """The names of :mod:`safer_lit.estep_reference`, which imports this module (so
    they are looked up on first use rather than imported at the top)."""
    if name in _REFERENCE_NAMES:
        from . import estep_reference
        return getattr(estep_reference, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_REFERENCE_NAMES))
