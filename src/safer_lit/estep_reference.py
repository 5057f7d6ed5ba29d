r"""References and test problems for the E-step of Eqs. (4)-(6): cvxpy, SLSQP, random instances.

:mod:`safer_lit.estep` solves the dual of Eq. (6),

$$\min_{\eta \ge 0, \lambda \ge 0}\ g(\eta, \lambda) = \lambda\kappa + \eta\delta +
\eta\,\mathbb{E}_s \log \mathbb{E}_{\pi_{\theta_i}} \exp\big((Q_r - \lambda Q_c)/\eta\big),
\qquad (6)$$

by Newton. This module solves the same problem, and its primal Eq. (4), in other ways,
for tests, teaching and the benchmark (``benchmarks/estep.py``), never in training:

- :func:`dual_cvxpy`: Eq. (6) as a conic program with exponential cones (cvxpy, Clarabel);
- :func:`primal_cvxpy`: Eq. (4) over the simplex, one $q(\cdot|s)$ per state, with
  ``rel_entr``; its two constraint multipliers are $(\eta^*, \lambda^*)$;
- :func:`solve_dual_slsqp`: the baseline, SciPy SLSQP on Eq. (6) with a finite-difference
  gradient and the settings of the public CVPO code (``docs/public_code.md``);
- :func:`random_instance` and :func:`one_dimensional_example`: E-step problems shaped
  like a training batch, in each regime of :data:`REGIMES`, and a 1-D picture of Eq. (5).

Every name here is also importable from :mod:`safer_lit.estep`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ._estep_problem import Problem as _Problem
from .estep import (DualSolution, _check, min_cost_in_kl_ball, optimal_weights, solve_dual,
                    weights_summary)

__all__ = ["dual_cvxpy", "primal_cvxpy", "solve_dual_slsqp", "CVXPY_TIGHT", "EStepInstance",
           "REGIMES", "random_instance", "one_dimensional_example"]


# ---------------------------------------------------------------------------
# cvxpy references
# ---------------------------------------------------------------------------

def _reference_data(q_r, q_c, kappa, delta, weights, rescale: bool):
    """(R, C, P, kappa, prob) in the units the cvxpy problem is posed in."""
    r, c, kappa, delta, w = _check(q_r, q_c, kappa, delta, weights)
    if not math.isfinite(kappa):
        raise ValueError("the cvxpy references need a finite kappa")
    prob = _Problem(r, c, kappa, delta, w)
    n, k = r.shape
    P = np.full((n, k), 1.0 / k) if w is None else w
    if rescale:
        return prob.R.copy(), prob.C.copy(), P, prob.kappa, prob
    return r, c, P, kappa, prob


def _unscale(prob: _Problem, rescale: bool, eta, lam, value):
    if not rescale:
        return eta, lam, value
    eta, lam = prob.from_norm(eta, lam)
    return eta, lam, prob.value_from_norm(value + prob.prior_reward)


def _cvxpy_solve(problem, solver, options, n, k, name) -> DualSolution | None:
    """Solve; on a solver failure return a ``max_iter`` solution saying so."""
    import cvxpy as cp

    try:
        problem.solve(solver=solver, **options)
    except cp.error.SolverError as err:
        return DualSolution(eta=math.nan, lam=math.nan, value=math.nan,
                            q=np.full((n, k), math.nan), kl=math.nan, cost=math.nan,
                            iterations=0, status="max_iter", message=f"solver failed: {err}",
                            solver=name)
    return None


def dual_cvxpy(q_r: Any, q_c: Any, kappa: float, delta: float, weights: Any = None, *,
               solver: str = "CLARABEL", rescale: bool = True, **solver_options) -> DualSolution:
    r"""Reference: solve Eq. (6) with cvxpy using exponential cones.

    With one epigraph variable $t_s$ per state, $\eta\log\sum_a \pi_a e^{f_a/\eta}
    \le t_s$ is $\sum_a \pi_a z_{sa} \le \eta$ with $(f_{sa} - t_s, \eta, z_{sa})$ in
    the exponential cone ($\eta e^{(f - t)/\eta} \le z$); N K cones in all.
    ``rescale`` poses the problem in the normalised units of :mod:`safer_lit._estep_problem` (exact;
    it helps the interior-point solver at large Q scales). A cvxpy status of
    ``unbounded`` is reported as ``infeasible`` (the primal has no feasible q).
    """
    import cvxpy as cp

    R, C, P, kap, prob = _reference_data(q_r, q_c, kappa, delta, weights, rescale)
    n, k = R.shape
    eta = cp.Variable(nonneg=True)
    lam = cp.Variable(nonneg=True)
    t = cp.Variable(n)
    z = cp.Variable((n, k))
    spread = cp.reshape(t, (n, 1), order="C") @ np.ones((1, k))
    cons = [cp.constraints.ExpCone(R - lam * C - spread, eta * np.ones((n, k)), z),
            cp.sum(cp.multiply(P, z), axis=1) <= eta]
    problem = cp.Problem(cp.Minimize(lam * kap + eta * prob.delta + cp.sum(t) / n), cons)
    failed = _cvxpy_solve(problem, solver, solver_options, n, k, "cvxpy-dual")
    if failed is not None:
        return failed
    stats = problem.solver_stats
    solve_time = getattr(stats, "solve_time", None)
    if problem.status in ("unbounded", "unbounded_inaccurate", "infeasible", "infeasible_inaccurate"):
        return DualSolution(eta=math.nan, lam=math.inf, value=-math.inf,
                            q=np.full((n, k), math.nan), kl=math.nan, cost=math.nan,
                            iterations=int(getattr(stats, "num_iters", 0) or 0),
                            status="infeasible", message=f"cvxpy status {problem.status}",
                            solver="cvxpy-dual", solver_time=solve_time)
    e, l_ = max(float(eta.value), 0.0), max(float(lam.value), 0.0)
    eta_o, lam_o, val_o = _unscale(prob, rescale, e, l_, float(problem.value))
    eta_q = eta_o if eta_o > 1e-9 * prob.scale_r else 0.0
    q = optimal_weights(eta_q, lam_o, q_r, q_c, weights)
    s = weights_summary(q, q_r, q_c, weights)
    status = "optimal" if problem.status == "optimal" else "max_iter"
    return DualSolution(eta=eta_o, lam=lam_o, value=val_o, q=q, kl=s.kl, cost=s.cost,
                        iterations=int(getattr(stats, "num_iters", 0) or 0), status=status,
                        message=f"cvxpy status {problem.status}", solver="cvxpy-dual",
                        solver_time=solve_time)


def primal_cvxpy(q_r: Any, q_c: Any, kappa: float, delta: float, weights: Any = None, *,
                 solver: str = "CLARABEL", rescale: bool = True, **solver_options) -> DualSolution:
    r"""Reference: solve the primal Eq. (4) over the simplex with cvxpy (``rel_entr``).

    One $q(\cdot|s)$ per state, the cost and KL constraints on the average over
    the N states (uniform rho, decision 1 of :mod:`safer_lit.estep`). The returned
    ``eta`` and ``lam`` are the multipliers of the KL and cost constraints, which
    equal $(\eta^*, \lambda^*)$ of Eq. (6); ``value`` is the primal optimum. The
    weights are cvxpy's, clipped at 0 and renormalised per row.
    """
    import cvxpy as cp

    import scipy.sparse as sp

    R, C, P, kap, prob = _reference_data(q_r, q_c, kappa, delta, weights, rescale)
    n, k = R.shape
    # One variable per particle with positive prior weight (a zero weight
    # forces q = 0 there, so that particle is simply left out).
    rows, cols = np.nonzero(P > 0)
    x = cp.Variable(rows.size, nonneg=True)
    row_sum = sp.csr_matrix((np.ones(rows.size), (rows, np.arange(rows.size))), shape=(n, rows.size))
    cost_con = (C[rows, cols] @ x) / n <= kap
    kl_con = cp.sum(cp.rel_entr(x, P[rows, cols])) / n <= prob.delta
    cons = [cost_con, kl_con, row_sum @ x == 1]
    problem = cp.Problem(cp.Maximize((R[rows, cols] @ x) / n), cons)
    failed = _cvxpy_solve(problem, solver, solver_options, n, k, "cvxpy-primal")
    if failed is not None:
        return failed
    stats = problem.solver_stats
    solve_time = getattr(stats, "solve_time", None)
    its = int(getattr(stats, "num_iters", 0) or 0)
    if problem.status in ("infeasible", "infeasible_inaccurate"):
        return DualSolution(eta=math.nan, lam=math.inf, value=-math.inf,
                            q=np.full((n, k), math.nan), kl=math.nan, cost=math.nan,
                            iterations=its, status="infeasible",
                            message=f"cvxpy status {problem.status}", solver="cvxpy-primal",
                            solver_time=solve_time)
    qv = np.zeros((n, k))
    qv[rows, cols] = np.clip(x.value, 0.0, None)
    qv = qv / qv.sum(axis=1, keepdims=True)
    eta_o, lam_o, val_o = _unscale(prob, rescale, float(kl_con.dual_value),
                                   float(cost_con.dual_value), float(problem.value))
    s = weights_summary(qv, q_r, q_c, weights)
    status = "optimal" if problem.status == "optimal" else "max_iter"
    return DualSolution(eta=eta_o, lam=lam_o, value=val_o, q=qv, kl=s.kl, cost=s.cost,
                        iterations=its, status=status, message=f"cvxpy status {problem.status}",
                        solver="cvxpy-primal", solver_time=solve_time)


CVXPY_TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
"""Clarabel tolerances for the accuracy reference (its defaults, 1e-8, leave
the dual point ~1e-7 from the optimum in g)."""


# ---------------------------------------------------------------------------
# Baseline: SLSQP with a numerical gradient (as the public CVPO code)
# ---------------------------------------------------------------------------

def _natural_dual(r: np.ndarray, c: np.ndarray, kappa: float, delta: float,
                  w: np.ndarray | None) -> Callable[[np.ndarray], float]:
    """Eq. (6) written the direct way on (N, K) arrays, value only."""
    logw = None if w is None else np.log(np.where(w > 0, w, 1.0)) + np.where(w > 0, 0.0, -np.inf)

    def g(x: np.ndarray) -> float:
        eta, lam = float(x[0]), float(x[1])
        f = r - lam * c
        fmax = f.max(axis=1)
        if logw is None:
            lme = np.log(np.mean(np.exp((f - fmax[:, None]) / eta), axis=1))
        else:
            lme = np.log(np.sum(np.exp((f - fmax[:, None]) / eta + logw), axis=1))
        return lam * kappa + eta * delta + float(np.mean(fmax + eta * lme))
    return g


def solve_dual_slsqp(q_r: Any, q_c: Any, kappa: float, delta: float, weights: Any = None, *,
                     x0: tuple[float, float] = (0.1, 0.1),
                     bounds: tuple[float, float] = (1e-6, 1e5), ftol: float = 1e-3,
                     maxiter: int = 10, evaluator: str = "natural") -> DualSolution:
    """Baseline: SciPy SLSQP on Eq. (6) with a finite-difference gradient.

    The defaults are those of the public CVPO code (``docs/public_code.md``): start
    (0.1, 0.1), bounds (1e-6, 1e5) on both variables, ``ftol`` 1e-3, at most 10
    iterations. ``evaluator="natural"`` writes g directly on (N, K) arrays, the
    way such code is usually written; ``"fast"`` reuses this module's one-pass
    evaluation, so that a comparison isolates the algorithm from the array
    layout. The status is ``optimal`` when SciPy reports success, else
    ``max_iter``; note that success means ``ftol`` was met, not the KKT conditions.
    """
    from scipy.optimize import minimize

    r, c, kappa, delta, w = _check(q_r, q_c, kappa, delta, weights)
    if evaluator == "natural":
        fun = _natural_dual(r, c, kappa, delta, w)
    elif evaluator == "fast":
        prob = _Problem(r, c, kappa, delta, w, workspace=True)

        def fun(x):
            e, l_ = prob.to_norm(float(x[0]), float(x[1]))
            return prob.value_from_norm(prob.evaluate(e, l_, hessian=False).g)
    else:
        raise ValueError(f"evaluator must be 'natural' or 'fast'; got {evaluator!r}")
    res = minimize(fun, np.asarray(x0, dtype=float), method="SLSQP",
                   bounds=[bounds, bounds], options={"ftol": ftol, "maxiter": maxiter})
    eta, lam = float(res.x[0]), float(res.x[1])
    q = optimal_weights(eta, lam, r, c, w)
    s = weights_summary(q, r, c, w)
    return DualSolution(eta=eta, lam=lam, value=float(res.fun), q=q, kl=s.kl, cost=s.cost,
                        iterations=int(res.nit), status="optimal" if res.success else "max_iter",
                        message=f"scipy: {res.message} ({res.nfev} evaluations)", solver="slsqp")


# ---------------------------------------------------------------------------
# Instances
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class EStepInstance:
    """One E-step problem: critics at K particles of N states plus the bounds."""

    q_r: np.ndarray
    """Reward critic, shape (N, K)."""
    q_c: np.ndarray
    """Cost critic, shape (N, K)."""
    kappa: float
    """Cost bound of Eq. (4)."""
    delta: float
    """KL bound of Eq. (4)."""
    weights: np.ndarray | None = None
    """Prior weights pi(a|s) (None = uniform)."""
    regime: str = ""
    """How kappa was chosen (``active``, ``slack``, ``near_infeasible``, ``infeasible``)."""

    def args(self) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(q_r, q_c, kappa, delta), the positional arguments of the solvers."""
        return self.q_r, self.q_c, self.kappa, self.delta


REGIMES = ("active", "slack", "near_infeasible", "infeasible")
"""How :func:`random_instance` chooses kappa relative to what is reachable."""


def random_instance(n_states: int, n_particles: int, *, seed: int = 0, regime: str = "active",
                    delta: float = 0.1, scale: float = 1.0, correlation: float = 0.6,
                    prior: str = "uniform", duplicates: bool = False) -> EStepInstance:
    """A random E-step problem shaped like a training batch.

    Per state a value offset, per action ``Q_r = 10 v_s + x`` and ``Q_c = 5 + 2 w_s
    + correlation * x + sqrt(1 - correlation**2) * y`` (times ``scale``), with x, y, v, w
    standard normal: higher reward costs more. kappa is set from the least
    reachable cost ``c_min`` and the cost ``c_free`` of the solution without a
    cost bound: ``active`` halfway between, ``slack`` above ``c_free``,
    ``near_infeasible`` at ``c_min + 1e-3 (c_free - c_min)``, ``infeasible`` below
    ``c_min``. ``prior="random"`` draws Dirichlet prior weights; ``duplicates``
    makes every particle appear twice.
    """
    if regime not in REGIMES:
        raise ValueError(f"regime must be one of {REGIMES}; got {regime!r}")
    if prior not in ("uniform", "random"):
        raise ValueError(f"prior must be 'uniform' or 'random'; got {prior!r}")
    rng = np.random.default_rng(seed)
    k = n_particles // 2 if duplicates else n_particles
    k = max(k, 1)
    x = rng.standard_normal((n_states, k))
    y = rng.standard_normal((n_states, k))
    v = rng.standard_normal((n_states, 1))
    u = rng.standard_normal((n_states, 1))
    q_r = scale * (10.0 * v + x)
    q_c = scale * (5.0 + 2.0 * u + correlation * x + math.sqrt(1 - correlation ** 2) * y)
    if duplicates:
        q_r = np.repeat(q_r, 2, axis=1)[:, :n_particles]
        q_c = np.repeat(q_c, 2, axis=1)[:, :n_particles]
    weights = None
    if prior == "random":
        weights = rng.dirichlet(np.ones(q_r.shape[1]), size=n_states)
    c_min = min_cost_in_kl_ball(q_c, delta, weights).cost
    c_free = solve_dual(q_r, q_c, math.inf, delta, weights).cost
    gap = c_free - c_min
    if gap <= 1e-9 * scale:          # no trade-off to speak of (K = 1, correlation -1)
        gap = 0.1 * scale
    kappa = {"active": c_min + 0.5 * gap, "slack": c_free + 0.1 * gap,
             "near_infeasible": c_min + 1e-3 * gap, "infeasible": c_min - 0.1 * gap}[regime]
    return EStepInstance(q_r=q_r, q_c=q_c, kappa=float(kappa), delta=delta, weights=weights,
                         regime=regime)


def one_dimensional_example(n_actions: int = 101, *, reward_peak: float = 0.6,
                            prior_mean: float = 0.0, prior_std: float = 0.4):
    """One state with a 1-D action grid on [-1, 1], for plotting Eq. (5).

    Reward peaks at ``reward_peak``; cost rises smoothly with the action
    (a sigmoid), so the best-reward actions are costly. The prior weights are a
    Gaussian pi_old(a) on the grid. Returns (actions, q_r, q_c, weights), each
    Q of shape (1, n_actions).
    """
    a = np.linspace(-1.0, 1.0, n_actions)
    q_r = (1.0 - (a - reward_peak) ** 2)[None, :]
    q_c = (1.0 / (1.0 + np.exp(-6.0 * (a - 0.2))))[None, :]
    w = np.exp(-0.5 * ((a - prior_mean) / prior_std) ** 2)
    return a, q_r, q_c, (w / w.sum())[None, :]
