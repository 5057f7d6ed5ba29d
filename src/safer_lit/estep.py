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
- :func:`solve_dual` is the fast solver used in training (projected Newton).
- :func:`optimal_weights` is Eq. (5); :func:`weights_summary` gives the
  reward, cost and KL of any weights; :func:`lagrangian` is Eqs. (43)-(46).
- :func:`min_cost_in_kl_ball` is the infeasibility certificate.
- :func:`dual_cvxpy` (Eq. 6 with exponential cones) and :func:`primal_cvxpy`
  (Eq. 4 over the simplex with ``rel_entr``) are references, for tests and
  teaching, not for training.
- :func:`solve_dual_slsqp` is the baseline: SciPy SLSQP on Eq. (6) with a
  finite-difference gradient, with the settings of the public CVPO code.
- :func:`random_instance`, :func:`one_dimensional_example` and
  :func:`benchmark_solvers` build instances and time the solvers
  (``benchmarks/estep.py``, ``BENCHMARKS.md``, notebook ``02_estep_dual``).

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
3. **Normalised form.** Internally $Q_r$ and $Q_c$ are centred per state on
   their prior mean and divided by one global scale each, $\sigma_r$ and
   $\sigma_c$ (the root of the mean per-state prior variance). Centring
   changes $g$ by a constant and $\kappa$ by the mean prior cost; scaling maps
   $(\eta, \lambda)$ to $(\eta/\sigma_r, \lambda\sigma_c/\sigma_r)$ and $g$ to
   $g/\sigma_r$. All of it is exact, results are returned in the caller's
   units, and the solver is scale-invariant: Q from 1e-3 to 1e4 take the same
   iterations. Centred, $f = Q_r - \lambda Q_c$ has $E_\pi f = 0$ for every
   $\lambda$, so by Jensen $E_\pi e^{f/\eta} \ge 1$: the log-mean-exp cannot
   underflow, and it needs the per-state max shift of log-sum-exp only when
   a global bound says $f/\eta$ could overflow (small eta, large lambda).
   Tolerances below are in these normalised units ("cost units" = $\sigma_c$).
4. **Solver.** Projected Newton on the two variables $(\eta, \lambda)$ with the
   closed-form gradient and Hessian $H = \eta^{-1}\,\mathbb{E}_s \mathrm{Cov}_q
   [(Q_r - \lambda Q_c)/\eta,\; Q_c]$, an Armijo backtracking line search on
   $g$ (near the optimum, where $g$ is flat to rounding, a step that halves the
   KKT residual is accepted), the bound $\lambda \ge 0$ by an active set, and a
   trust region in ratios ($\eta$ may shrink 100x or grow 10x per step). The
   start is the closed-form minimiser of the second-order (small-delta)
   expansion of Eq. (6) (:func:`_quadratic_start`), typically within 1-2 % of
   the optimum, so 2-3 iterations reach the default ``tol = 1e-8``; a warm
   start ``init=(eta, lam)`` may replace it. One iteration is one pass of
   ``exp`` over the N x K particles plus a few BLAS reductions over the
   contiguous K axis (``@``, ``np.vecdot``); the Hessian's sums are only
   formed when a step is taken. The solve is bound by memory traffic, so it
   is written to make few passes over few arrays: ``(Q_r - lam Q_c)/eta`` is
   one BLAS product with the stacked ``[R; C]``, the per-state sums of
   ``q c`` and ``q u`` one ``vecdot`` with the stacked ``[C; U]``, the
   Hessian reuses the weights' buffer, the centring is a BLAS rank-1 update
   (numpy's row broadcast is slow for short rows), and the finiteness check
   of the inputs rides on the row means the centring needs anyway. Five
   (N, K) arrays (R, C, U, C2, W), cached per thread and shape (training
   calls with one shape every step, and fresh 256 kB buffers cost page
   faults). float64 numpy on one thread.
   **Robust path.** If Newton does not converge (a singular Hessian: N = 1
   with K = 2, or $Q_r$ affine in $Q_c$; or $\eta^* = 0$ with $\lambda^* >
   0$), the solver minimises the convex profile $\phi(\lambda) = \min_\eta
   g(\eta, \lambda)$ by a bracketed root search on $\phi'(\lambda) = \kappa -
   \mathbb{E}_q Q_c$ (:func:`_lam_root`), with $\eta(\lambda)$ from the
   monotone equation KL = delta (:func:`_inner_eta`). Slower (tens of passes),
   but it does not fail on these cases.
5. **lam* = 0 (cost slack)** is exact: when $\lambda = 0$ and $\partial
   g/\partial\lambda \ge 0$, lambda is held at exactly 0 and Newton runs on eta.
6. **Infeasibility.** If no $q$ inside the KL ball meets the cost bound, $g$ is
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
7. **eta* = 0 (KL slack).** The KL bound is inactive at the optimum when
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
   $e^{-\mu Q_c}$ so that the bound holds with equality
   (:func:`_floor_polish`). Numerically $\eta$ is held at ``ETA_FLOOR``
   (1e-8, normalised); the KL and cost are recomputed from the weights. The
   primal optimum need not be unique here (with constant $Q_r$ any feasible
   $q$ is optimal; we return the one Eq. (5) tends to).
8. **K = 1** is the extreme of 7: $q = \pi = 1$, KL = 0, ``"kl_slack"`` with
   ``eta = lam = 0`` when the cost bound holds, ``"infeasible"`` otherwise.

Statuses (:data:`STATUSES`)
---------------------------
``"optimal"``
    $\eta^* > 0$ and the KKT conditions hold to ``tol`` (default 1e-8):
    $|KL - \delta| \le$ ``tol`` $\cdot\,\delta$, and either $\lambda^* > 0$ with
    $|\mathbb{E}_q Q_c - \kappa| \le$ ``tol`` cost units, or $\lambda^* = 0$
    exactly with $\mathbb{E}_q Q_c \le \kappa$. Each row of ``q`` sums to 1.
``"kl_slack"``
    $\eta^* = 0$: the KL bound is not active (decision 7); KL <= delta, and
    the cost bound holds to ``tol`` (or to $10^{-7}\max(1, \lambda)$ cost
    units when the tie cannot be resolved more finely).
``"infeasible"``
    No weights within KL delta of the prior meet the cost bound (decision 6).
``"max_iter"``
    Neither path met the tolerance; the last iterate is returned and
    ``message`` gives the KKT residuals. Not seen in the tests or in the
    3,400-instance stress runs made while writing this; reported, never hidden.
"""

from __future__ import annotations

import math
import statistics
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from safer_lit.blas import one_blas_thread

__all__ = [
    "ETA_FLOOR", "STATUSES", "DualEval", "DualSolution", "MinCost", "EStepInstance",
    "dual", "solve_dual", "optimal_weights", "weights_summary", "lagrangian",
    "min_cost_in_kl_ball", "dual_cvxpy", "primal_cvxpy", "solve_dual_slsqp",
    "random_instance", "one_dimensional_example", "benchmark_solvers",
    "speedup_rows", "WeightsSummary", "REGIMES", "SOLVERS", "CVXPY_TIGHT",
]

ETA_FLOOR = 1e-8
"""Lower bound on eta in normalised units (decision 7); below it eta counts as 0."""

STATUSES: dict[str, str] = {
    "optimal": "eta* > 0; KKT conditions met to tolerance (lam* may be exactly 0)",
    "kl_slack": "eta* = 0: the KL bound is inactive; q* is the eta -> 0 limit of Eq. (5)",
    "infeasible": "no q within KL delta of the prior meets the cost bound; "
                  "q is the least-cost q in the KL ball, lam = inf, value = -inf",
    "max_iter": "not converged within max_iter; last iterate returned",
}
"""Every status :func:`solve_dual` can return, with its meaning."""

_LAM_MAX = 1e9          # normalised lambda beyond which feasibility is checked
_FEAS_TOL = 1e-9        # normalised margin below which kappa counts as unreachable
_ZERO_VAR = 64 * np.finfo(float).eps  # relative size below which a spread is 0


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


# ---------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------

def _as_matrix(name: str, value: Any, *, finite: bool = True) -> np.ndarray:
    """``value`` as a float64 (N, K) array; ``finite=False`` leaves the NaN/inf
    check to the caller (:class:`_Problem` does it on the row means it needs anyway)."""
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


def _largest_finite(name: str, row_means: np.ndarray) -> float:
    """max |row_means|, raising unless the prior means of the rows of ``name`` are finite.

    A row mean with prior weights summing to 1 is NaN or +-inf exactly when its
    row holds a NaN or an inf (a zero weight gives 0 * inf = NaN), and a mean of
    finite numbers cannot overflow; ``max`` propagates NaN.
    """
    top = float(np.abs(row_means).max())
    if not math.isfinite(top):
        raise ValueError(f"{name} must be finite; it holds NaN or inf")
    return top


def _check(q_r: Any, q_c: Any, kappa: Any, delta: Any, weights: Any, *, finite: bool = True):
    """Validated (q_r, q_c, kappa, delta, weights); ``finite=False`` defers the
    NaN/inf check of q_r, q_c to :class:`_Problem`, which always makes it."""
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
# The normalised problem and its one-pass evaluation
# ---------------------------------------------------------------------------

@dataclass
class _Eval:
    g: float
    g_eta: float   # delta - KL
    g_lam: float   # kappa - E_q c
    h_ee: float
    h_el: float
    h_ll: float
    kl: float
    cost: float


_LOCAL = threading.local()


def _new_buffers(n: int, k: int) -> list[np.ndarray]:
    """Work arrays: a (3, n, k) stack holding R, C and U (so that [R; C] and [C; U]
    are each one contiguous block for BLAS), then C2 and W of shape (n, k)."""
    return [np.empty((3, n, k)), np.empty((n, k)), np.empty((n, k))]


def _buffers(n: int, k: int) -> list[np.ndarray]:
    """:func:`_new_buffers`, cached per thread for the last two shapes."""
    cache = getattr(_LOCAL, "cache", None)
    if cache is None:
        cache = _LOCAL.cache = {}
    bufs = cache.pop((n, k), None)
    if bufs is None:
        bufs = _new_buffers(n, k)
    cache[(n, k)] = bufs               # most recent last
    while len(cache) > 2:
        cache.pop(next(iter(cache)))
    return bufs


_EXP_SAFE = 700.0   # exp(700) ~ 1e304: below it K such terms cannot overflow

_DGER: list[Callable[..., np.ndarray]] = []


def _centre_rows(out: np.ndarray, x: np.ndarray, m: np.ndarray, ones: np.ndarray,
                 scale: float = 1.0) -> None:
    """``out = scale * (x - m[:, None])`` for (N, K) arrays: a scaled copy plus one
    BLAS rank-1 update.

    numpy's broadcast over short rows (K = 32) runs at half the speed of a plain
    pass; BLAS ``dger`` on the transposed (Fortran-ordered) view does the same
    subtraction in place.
    """
    if not _DGER:
        from scipy.linalg.blas import dger
        _DGER.append(dger)
    if scale == 1.0:
        np.copyto(out, x)
    else:
        np.multiply(x, scale, out=out)
    a = out.T
    res = _DGER[0](-scale, ones, m, a=a, overwrite_a=1)
    if res is not a:                            # (f2py copied; not expected)
        np.copyto(out, res.T)


class _Problem:
    """Eq. (6) in normalised units, (N, K) arrays with work buffers.

    Per state, Q_r and Q_c are centred on their prior mean and divided by a
    global scale (decision 3). Centred, f = Q_r - lam Q_c has E_pi[f] = 0, so
    by Jensen S0 = E_pi exp(f / eta) >= 1: the log-mean-exp can never
    underflow, and needs no per-state max shift unless f / eta could overflow,
    which a global bound rules out cheaply (then the usual max shift is used).
    Sums over the K actions of a state are BLAS matrix-vector products and
    ``np.vecdot``, fast on the contiguous last axis. ``R``, ``C`` and the
    exponent ``U`` are the three slices of one (3, N, K) buffer (decision 4).
    """

    def __init__(self, r: np.ndarray, c: np.ndarray, kappa: float, delta: float,
                 w: np.ndarray | None, *, workspace: bool = False):
        n, k = r.shape
        self.n, self.k = n, k
        self.delta = delta
        # Five (N, K) arrays; a thread-local cache reuses them across calls of the
        # same shape (training calls the E-step with one shape every step), which
        # avoids page-faulting fresh memory each call. Only a short-lived problem
        # inside one public call may use it (a second one of the same shape would
        # overwrite the first); results handed to callers are always fresh arrays.
        RCU, C2, W = _buffers(n, k) if workspace else _new_buffers(n, k)
        R, C, U = RCU[0], RCU[1], RCU[2]
        RC = RCU[:2]
        self.ones = np.ones(k)
        self.uniform = w is None
        if self.uniform:
            self.P = None
            self.logP = None
            avg = np.full(k, 1.0 / k)
            mr, mc = r @ avg, c @ avg                      # prior means per state
        else:
            self.P = np.ascontiguousarray(w)
            with np.errstate(divide="ignore"):
                self.logP = np.log(self.P)
            mr, mc = np.vecdot(self.P, r), np.vecdot(self.P, c)
        top_r = _largest_finite("q_r", mr)
        top_c = _largest_finite("q_c", mc)
        moments = self._raw_moments(r, c, mr, mc) if self.uniform else None
        if moments is not None:
            # Spread well above the offsets: scale and centre in one go.
            var_r, var_c, cov_rc = moments
            self.flat_r = self.flat_c = False
            self.scale_r, self.scale_c = math.sqrt(var_r), math.sqrt(var_c)
            _centre_rows(R, r, mr, self.ones, 1.0 / self.scale_r)
            _centre_rows(C, c, mc, self.ones, 1.0 / self.scale_c)
        else:
            _centre_rows(R, r, mr, self.ones)
            _centre_rows(C, c, mc, self.ones)
            var_r, var_c, cov_rc = self._prior_moments(R, C, W)
            # A spread below the rounding of the centring (eps * |offset|) is no
            # spread: duplicate actions, K = 1.
            tiny_r = (_ZERO_VAR * top_r) ** 2
            tiny_c = (_ZERO_VAR * top_c) ** 2
            self.flat_r = var_r <= tiny_r
            self.flat_c = var_c <= tiny_c
            if self.flat_r:
                R.fill(0.0)
            if self.flat_c:
                C.fill(0.0)
            self.scale_c = math.sqrt(var_c) if not self.flat_c else 1.0
            self.scale_r = (math.sqrt(var_r) if not self.flat_r
                            else (self.scale_c if not self.flat_c else 1.0))
            np.multiply(RC, np.array([1.0 / self.scale_r, 1.0 / self.scale_c])[:, None, None],
                        out=RC)
        np.square(C, out=C2)
        self.R, self.C, self.C2, self.U, self.W = R, C, C2, U, W
        self.RC_flat, self.U_flat = RC.reshape(2, n * k), U.reshape(n * k)
        self.CU = RCU[1:]                  # [C; U]: both per-state sums in one call
        # For the overflow bound f / eta <= (max R + lam max(-C)) / eta. With a
        # uniform prior sum R^2 = N K var(R), which bounds max |R| without a
        # pass; the exact max and min are found only if that bound is too weak.
        self._exact_top = not self.uniform
        if self.uniform:
            v_r = 0.0 if self.flat_r else var_r / self.scale_r ** 2
            v_c = 0.0 if self.flat_c else var_c / self.scale_c ** 2
            self.r_top = 1.01 * math.sqrt(n * k * v_r)
            self.c_neg = 1.01 * math.sqrt(n * k * v_c)
        else:
            self.r_top = float(R.max())
            self.c_neg = float(-C.min())
        # Q_r = scale_r R + offset_r + (a per-state constant averaging to 0); same for Q_c
        self.offset_r = float(mr.sum()) / n
        self.offset_c = float(mc.sum()) / n
        self.prior_reward = 0.0            # E_s E_pi[R]: centred
        self.prior_cost = 0.0              # E_s E_pi[C]
        self.var_r = 0.0 if self.flat_r else var_r / self.scale_r ** 2
        self.var_c = 0.0 if self.flat_c else 1.0
        self.cov_rc = (0.0 if (self.flat_r or self.flat_c)
                       else cov_rc / (self.scale_r * self.scale_c))
        self.kappa = ((kappa - self.offset_c) / self.scale_c) if math.isfinite(kappa) else math.inf
        self.log_k = math.log(k)
        self.S0 = np.ones(n)
        self._moments = None
        self._w_stale = False      # add_hessian reuses W; weights() then recomputes it

    def _raw_moments(self, r, c, mr, mc) -> tuple[float, float, float] | None:
        """Prior moments of :meth:`_prior_moments` from the raw (uncentred) Q,
        uniform prior: E[x y] - E_s[m_x m_y]. None when the offsets dwarf the
        spread (a variance under 1e-6 of the mean square would lose digits),
        then the data are centred first."""
        m, n = r.size, self.n
        rr, cc = float(np.vdot(r, r)) / m, float(np.vdot(c, c)) / m
        var_r = rr - float(mr @ mr) / n
        var_c = cc - float(mc @ mc) / n
        if not (var_r > 1e-6 * rr and var_c > 1e-6 * cc):
            return None
        return var_r, var_c, float(np.vdot(r, c)) / m - float(mr @ mc) / n

    def _prior_moments(self, R, C, T):
        """Mean over states of Var_pi(Q_r), Var_pi(Q_c), Cov_pi(Q_r, Q_c) (centred R, C)."""
        if self.uniform:
            m = R.size
            return (float(np.vdot(R, R)) / m, float(np.vdot(C, C)) / m,
                    float(np.vdot(R, C)) / m)
        n, P = self.n, self.P
        np.multiply(P, R, out=T)
        rr, rc = float(np.vdot(T, R)) / n, float(np.vdot(T, C)) / n
        np.multiply(P, C, out=T)
        return rr, float(np.vdot(T, C)) / n, rc

    # -- units ---------------------------------------------------------------
    def to_norm(self, eta: float, lam: float) -> tuple[float, float]:
        return eta / self.scale_r, lam * self.scale_c / self.scale_r

    def from_norm(self, eta: float, lam: float) -> tuple[float, float]:
        return eta * self.scale_r, lam * self.scale_r / self.scale_c

    def value_from_norm(self, g: float) -> float:
        return self.scale_r * g + self.offset_r

    def cost_from_norm(self, cost: float) -> float:
        return self.scale_c * cost + self.offset_c

    # -- one pass --------------------------------------------------------------
    def evaluate(self, eta: float, lam: float, R: np.ndarray | None = None,
                 hessian: bool = True) -> _Eval:
        """g, gradient (and Hessian) at (eta > 0, lam >= 0); leaves q's numerator in ``W``.

        With u = (Q_r - lam Q_c)/eta - m (m a per-state shift, 0 unless
        overflow threatens) and S0 = sum_a pi exp(u), the per-state
        log E_pi exp(f/eta) is m + log S0, the KL is E_q[u] - log S0, and
        q = pi exp(u) / S0 (for uniform pi the 1/K is carried as log K).
        ``R`` replaces the normalised Q_r (the least-cost problem passes -C).
        """
        C, U, W, n = self.C, self.U, self.W, self.n
        inv_eta = 1.0 / eta
        if R is None:
            R, r_top = self.R, self.r_top
            if lam != 0.0:                               # f / eta = [1/eta, -lam/eta] @ [R; C]
                np.matmul(np.array([inv_eta, -lam * inv_eta]), self.RC_flat, out=self.U_flat)
            else:
                np.multiply(R, inv_eta, out=U)
        else:
            r_top = float(R.max())
            np.multiply(R, inv_eta, out=U)
            if lam != 0.0:
                np.multiply(C, lam * inv_eta, out=W)
                np.subtract(U, W, out=U)                 # f / eta
        Z = U if self.uniform else np.add(U, self.logP, out=W)   # log pi + f/eta
        m_sum = 0.0
        if (r_top + lam * self.c_neg) * inv_eta >= _EXP_SAFE and not self._exact_top:
            self.r_top, self.c_neg, self._exact_top = float(self.R.max()), float(-C.min()), True
            if R is self.R:
                r_top = self.r_top
        if (r_top + lam * self.c_neg) * inv_eta < _EXP_SAFE:
            np.exp(Z, out=W)
        else:                                            # log-sum-exp with a max shift
            m = Z.max(axis=1)
            np.subtract(U, m[:, None], out=U)
            if Z is not U:
                np.subtract(Z, m[:, None], out=Z)
            np.exp(Z, out=W)
            m_sum = float(m.sum())
        S0 = W @ self.ones
        inv = 1.0 / S0
        self.S0 = S0
        S = np.vecdot(W, self.CU)                        # per state: S0 E_q[c], S0 E_q[u]
        sum_c, sum_u = (S @ inv).tolist()                # sums over states of E_q[c], E_q[u]
        log_s0 = float(np.log(S0).sum())
        kl = (sum_u - log_s0) / n
        lse = (m_sum + log_s0) / n                       # E_s log E_pi exp(f / eta)
        if self.uniform:
            kl += self.log_k
            lse -= self.log_k
        cost = sum_c / n
        g = eta * (self.delta + lse)
        if lam != 0.0:
            g += lam * self.kappa
        self._moments = (eta, inv, S)
        self._w_stale = False
        ev = _Eval(g=g, g_eta=self.delta - kl, g_lam=self.kappa - cost,
                   h_ee=math.nan, h_el=math.nan, h_ll=math.nan, kl=kl, cost=cost)
        if hessian:
            self.add_hessian(ev)
        return ev

    def add_hessian(self, ev: _Eval) -> _Eval:
        """Fill in the Hessian of the *last* evaluation (its buffers are still in place).

        H = eta^-1 E_s Cov_q[(u, c)] with u = f/eta (any per-state shift), from
        the weighted sums of u^2, u c and c^2 per state. The product W u is
        formed in place of W (no further work array); :meth:`weights` recomputes
        W from ``U`` if it is asked for afterwards (the solvers never do: a
        Hessian is formed only to take a step, and the step evaluates anew).
        """
        eta, inv, S = self._moments
        W, n = self.W, self.n
        E = S * inv                                      # per state E_q[c], E_q[u]
        (cc, cu), (_, uu) = (E @ E.T).tolist()           # sums over states of their products
        with np.errstate(over="ignore", invalid="ignore"):
            var_c = float(np.vecdot(W, self.C2) @ inv) - cc
            np.multiply(W, self.U, out=W)
            self._w_stale = True
            sum_uc, sum_uu = (np.vecdot(W, self.CU) @ inv).tolist()
        if not (math.isfinite(var_c) and math.isfinite(sum_uc) and math.isfinite(sum_uu)):
            # Unshifted exp(u) may reach exp(700) ~ 1e304 (_EXP_SAFE), and times u^2 that
            # overflows. The same sums from q = exp(u) / S0 (entries <= 1) cannot.
            q = np.exp(self.U if self.uniform else np.add(self.U, self.logP)) * inv[:, None]
            var_c = float(np.vecdot(q, self.C2).sum()) - cc
            sum_uc, sum_uu = np.vecdot(q * self.U, self.CU).sum(axis=1).tolist()
        var_u = sum_uu - uu
        cov_uc = sum_uc - cu
        ev.h_ee = max(var_u, 0.0) / (n * eta)
        ev.h_el = cov_uc / (n * eta)
        ev.h_ll = max(var_c, 0.0) / (n * eta)
        return ev

    def weights(self) -> np.ndarray:
        """q of the last :meth:`evaluate`, a fresh (N, K) array."""
        if self._w_stale:                   # W was reused by add_hessian: exp(u) again
            np.exp(self.U if self.uniform else np.add(self.U, self.logP, out=self.W), out=self.W)
            self._w_stale = False
        return np.einsum("sa,s->sa", self.W, 1.0 / self.S0)

    def max_kl(self) -> float:
        """Largest mean KL(q || pi) any q can have: E_s max_a log(1 / pi(a|s))."""
        if self.uniform:
            return self.log_k
        return float(np.where(self.P > 0, -self.logP, -np.inf).max(axis=1).mean())

    def kl_and_cost(self, q: np.ndarray) -> tuple[float, float]:
        """Mean KL(q || pi) and mean E_q[C] (normalised) of weights q, shape (N, K), directly."""
        p = (1.0 / self.k) if self.uniform else self.P
        with np.errstate(divide="ignore", invalid="ignore"):
            terms = np.where(q > 0, q * np.log(q / p), 0.0)
        return float(terms.sum()) / self.n, float(np.vdot(q, self.C)) / self.n

    def limit(self, lam: float) -> tuple[float, float, float, np.ndarray]:
        """eta = 0 limit at lam: (g, KL, cost, q) in normalised units.

        g(0, lam) = lam kappa + E_s max_a (r - lam c); q puts the prior's mass
        on the maximisers (ties within 1e-12 of the spread count as ties).
        """
        f = self.R - lam * self.C
        if not self.uniform:
            f = np.where(self.P > 0, f, -np.inf)
        m = f.max(axis=1)
        tol = 1e-12 * (1.0 + np.abs(m))
        top = f >= (m - tol)[:, None]
        mass = top if self.uniform else top * self.P
        total = mass.sum(axis=1)
        q = mass / total[:, None]
        prior_mass = total / self.k if self.uniform else total
        kl = float(-np.log(prior_mass).mean())
        cost = float((q * self.C).sum(axis=1).mean())
        g = lam * self.kappa + float(m.mean()) if lam > 0 else float(m.mean())
        return g, kl, cost, q


# ---------------------------------------------------------------------------
# Newton
# ---------------------------------------------------------------------------

def _quadratic_start(prob: _Problem) -> tuple[float, float, bool]:
    r"""Closed-form minimiser of the second-order expansion of Eq. (6).

    For small delta, $\eta \log E_\pi e^{f/\eta} \approx E_\pi f + \mathrm{Var}_\pi
    f / (2\eta)$ with $f = Q_r - \lambda Q_c$. In normalised units ($E_\pi f = 0$,
    $V(\lambda) = V_r - 2\lambda C_{rc} + \lambda^2 V_c$) the expansion is
    $\lambda\kappa + \eta\delta + V(\lambda)/(2\eta)$, minimised by
    $\eta = \sqrt{V/(2\delta)}$ and, with $b = -\kappa/\sqrt{2\delta}$,
    $\lambda V_c - C_{rc} = b\sqrt{(V_rV_c - C_{rc}^2)/(V_c - b^2)}$.
    Returns (eta, lam, feasible_in_the_expansion).
    """
    vr, vc, crc, delta = prob.var_r, prob.var_c, prob.cov_rc, prob.delta
    kappa = prob.kappa - prob.prior_cost        # the prior's slack
    s = math.sqrt(2.0 * delta)
    lam = 0.0
    feasible = True
    if math.isfinite(kappa) and vc > 0:
        b = -kappa / s
        slope0 = -crc / math.sqrt(vr) if vr > 0 else -math.inf
        if b > slope0:                     # the expansion wants lam > 0
            if b * b < vc:
                u = b * math.sqrt(max(vr * vc - crc * crc, 0.0) / (vc - b * b))
                lam = max((u + crc) / vc, 0.0)
            else:
                feasible = False
    v = vr - 2 * lam * crc + lam * lam * vc
    # (Q_r affine in Q_c makes V(lam*) ~ 0; then start from the spread instead)
    v = max(v, 1e-2 * (vr + lam * lam * vc))
    eta = math.sqrt(v / (2 * delta)) if v > 0 else 1.0
    return max(eta, 1e3 * ETA_FLOOR), lam, feasible


@dataclass
class _NewtonResult:
    eta: float
    lam: float
    ev: _Eval
    iterations: int
    converged: bool
    at_floor: bool
    lam_diverged: bool


def _residual(ev: _Eval, delta: float, with_lam: bool) -> float:
    """Size of the KKT residual: relative KL slack and (normalised) cost slack."""
    r = abs(ev.g_eta) / delta
    return max(r, abs(ev.g_lam)) if with_lam else r


def _newton(prob: _Problem, eta: float, lam: float, *, fix_lam: bool, tol: float,
            max_iter: int, R: np.ndarray | None = None) -> _NewtonResult:
    """Projected Newton on g(eta, lam) with bounds eta >= ETA_FLOOR, lam >= 0."""
    delta = prob.delta
    eta = max(eta, ETA_FLOOR)
    lam = 0.0 if fix_lam else max(lam, 0.0)
    ev = prob.evaluate(eta, lam, R, hessian=False)
    it = 0
    while True:
        at_floor = eta <= ETA_FLOOR * (1 + 1e-12)
        free_eta = not (at_floor and ev.g_eta >= 0)
        free_lam = not fix_lam and not (lam == 0.0 and ev.g_lam >= 0)
        ok_eta = (not free_eta) or abs(ev.g_eta) <= tol * delta
        ok_lam = (not free_lam) or abs(ev.g_lam) <= tol
        if ok_eta and ok_lam:
            return _NewtonResult(eta, lam, ev, it, True, at_floor and not free_eta, False)
        if not free_eta and free_lam:
            # eta pinned at the floor: the 1-D lam problem there is step-like,
            # which the bracketed solver handles; hand over.
            return _NewtonResult(eta, lam, ev, it, False, True, False)
        if it >= max_iter:
            return _NewtonResult(eta, lam, ev, it, False, at_floor, False)
        if lam > _LAM_MAX:
            return _NewtonResult(eta, lam, ev, it, False, at_floor, True)
        it += 1
        prob.add_hessian(ev)
        d_eta = d_lam = 0.0
        if free_eta and free_lam:
            det = ev.h_ee * ev.h_ll - ev.h_el ** 2
            if det > 1e-14 * max(ev.h_ee * ev.h_ll, 1e-300):
                d_eta = (-ev.h_ll * ev.g_eta + ev.h_el * ev.g_lam) / det
                d_lam = (ev.h_el * ev.g_eta - ev.h_ee * ev.g_lam) / det
            else:                               # (near) singular: diagonal steps
                d_eta = -ev.g_eta / ev.h_ee if ev.h_ee > 0 else -math.copysign(eta, ev.g_eta)
                d_lam = -ev.g_lam / ev.h_ll if ev.h_ll > 0 else -math.copysign(1.0 + lam, ev.g_lam)
        else:
            d_eta = -ev.g_eta / ev.h_ee if ev.h_ee > 0 else -math.copysign(eta, ev.g_eta)
        if not math.isfinite(d_eta):
            d_eta = -math.copysign(eta, ev.g_eta)
        g_lam = ev.g_lam if free_lam else 0.0    # (kappa = inf: g_lam = inf, unused)
        slope = ev.g_eta * d_eta + g_lam * d_lam
        if slope >= 0:                          # not a descent direction: steepest descent
            d_eta, d_lam = -ev.g_eta * eta, (-ev.g_lam if free_lam else 0.0)
        # A trust region in ratios: eta may shrink 100x or grow 10x per step and
        # lam grow to 10 lam + 10; far from the optimum (tiny eta, where the
        # Hessian is nearly singular) a full Newton step can be absurd.
        t = 1.0
        if d_eta < -0.99 * eta:
            t = 0.99 * eta / -d_eta
        elif d_eta > 9.0 * eta:
            t = 9.0 * eta / d_eta
        if d_lam > 9.0 * lam + 10.0:
            t = min(t, (9.0 * lam + 10.0) / d_lam)
        accepted = False
        res0 = _residual(ev, delta, free_lam)
        for _ in range(60):
            eta_n = max(eta + t * d_eta, ETA_FLOOR)
            lam_n = 0.0 if fix_lam else max(lam + t * d_lam, 0.0)
            ev_n = prob.evaluate(eta_n, lam_n, R, hessian=False)
            dec = ev.g_eta * (eta_n - eta) + (g_lam * (lam_n - lam) if lam_n != lam else 0.0)
            # Armijo on g; near the optimum g is flat to rounding, and there a
            # step that shrinks the KKT residual is accepted instead.
            if (ev_n.g <= ev.g + 1e-4 * dec + 1e-14 * (1.0 + abs(ev.g))
                    or (res0 < 1e-6 and _residual(ev_n, delta, free_lam) < 0.5 * res0)):
                accepted = True
                break
            t *= 0.5
        eta, lam, ev = eta_n, lam_n, ev_n
        if not accepted:                        # cannot decrease g further (rounding)
            return _NewtonResult(eta, lam, ev, it, False, False, False)


def _inner_eta(prob: _Problem, lam: float, eta: float, tol: float, max_iter: int = 100):
    """eta(lam): the root of KL(eta, lam) = delta, or ETA_FLOOR if KL <= delta there.

    KL of Eq. (5) falls as eta grows, so the root is bracketed; Newton steps
    in log eta (dKL/dlog eta = -eta d2g/deta2) are kept inside the bracket.
    Returns (eta, ev, evaluations).
    """
    delta = prob.delta
    lo, hi = ETA_FLOOR, math.inf
    eta = max(eta, ETA_FLOOR)
    ev = prob.evaluate(eta, lam, hessian=False)
    its = 1
    while its < max_iter:
        r = -ev.g_eta                              # KL - delta
        if abs(r) <= tol * delta:
            break
        at_floor = eta <= ETA_FLOOR * (1 + 1e-12)
        if r < 0 and at_floor:                     # KL bound inactive at this lam
            break
        if r > 0:
            lo = eta
        else:
            hi = eta
        prob.add_hessian(ev)
        slope = eta * ev.h_ee                      # -dKL / dlog eta
        eta_n = eta * math.exp(min(max(r / slope, -5.0), 5.0)) if slope > 0 else math.nan
        if not (lo < eta_n < hi):
            eta_n = math.sqrt(lo * hi) if math.isfinite(hi) else 10.0 * eta
        if hi <= lo * (1 + 1e-15):
            break
        eta = max(eta_n, ETA_FLOOR)
        ev = prob.evaluate(eta, lam, hessian=False)
        its += 1
    return eta, ev, its


def _cost_tol(tol: float, lam: float, at_floor: bool) -> float:
    """Cost tolerance (normalised). At eta = 1e-8 the cost moves ~1e8 lam times
    faster than lam, so the rounding of lam limits the cost residual to ~1e-8 lam."""
    return max(tol, 1e-7 * max(1.0, lam)) if at_floor else tol


def _lam_root(prob: _Problem, lam: float, eta: float, tol: float, *, at_floor: bool,
              max_iter: int = 200) -> _NewtonResult:
    """Robust path: the root in lam of phi'(lam) = kappa - E_q[c], bracketed.

    ``at_floor=False`` minimises the profile phi(lam) = min_eta g(eta, lam), a
    1-D convex function whose derivative is phi'(lam) by the envelope theorem,
    with eta(lam) from :func:`_inner_eta`; ``at_floor=True`` holds eta at
    ETA_FLOOR, the eta* = 0 case of decision 7, where the root mixes the tied
    actions so that the cost bound holds with equality. phi' is nondecreasing;
    Newton steps on phi'' (= H_ll - H_el^2/H_ee, or H_ll at the floor) are kept
    inside the bracket, else it is bisected. Used when the 2-D Newton does not
    converge: a (nearly) singular Hessian (N = 1 with K = 2, Q_r affine in Q_c),
    or eta* = 0 with lam* > 0.
    """
    its = 0

    def phi_prime(x, eta_guess):
        nonlocal its
        if at_floor:
            its += 1
            return ETA_FLOOR, prob.evaluate(ETA_FLOOR, x, hessian=False)
        e, ev, k = _inner_eta(prob, x, eta_guess, tol)
        its += k
        return e, ev

    def result(e, x, ev, converged):
        return _NewtonResult(e, x, ev, its, converged, e <= ETA_FLOOR * (1 + 1e-12), False)

    eta, ev = phi_prime(0.0, eta)
    if ev.g_lam >= 0:
        return result(eta, 0.0, ev, True)
    # Bracket [lo, hi] with phi'(lo) < 0 <= phi'(hi), tightly around the guess first.
    lo, width = 0.0, 1e-6 * max(lam, 1.0)
    hi = lam + width
    eta_hi, ev_hi = phi_prime(hi, eta)
    while ev_hi.g_lam < 0:
        lo, eta, width = hi, eta_hi, 10.0 * width
        hi = hi + width
        if hi > _LAM_MAX:
            return _NewtonResult(eta_hi, hi, ev_hi, its, False, False, True)
        eta_hi, ev_hi = phi_prime(hi, eta_hi)
    trial = lam - width
    while lo == 0.0 and trial > 0.0:
        e, ev_t = phi_prime(trial, eta_hi)
        if ev_t.g_lam < 0:
            lo = trial
            break
        hi, eta_hi, ev_hi = trial, e, ev_t
        width *= 10.0
        trial = lam - width
    x, eta, ev = hi, eta_hi, ev_hi
    while its < max_iter:
        if abs(ev.g_lam) <= _cost_tol(tol, x, at_floor):
            return result(eta, x, ev, True)
        if hi - lo <= 4e-16 * hi:
            break
        if ev.g_lam < 0:
            lo = x
        else:
            hi = x
        prob.add_hessian(ev)
        floor = eta <= ETA_FLOOR * (1 + 1e-12)
        curv = ev.h_ll if floor or ev.h_ee <= 0 else ev.h_ll - ev.h_el ** 2 / ev.h_ee
        x_n = x - ev.g_lam / curv if curv > 0 else math.nan
        if not (lo < x_n < hi):
            x_n = 0.5 * (lo + hi)
        x = x_n
        eta, ev = phi_prime(x, eta)
    return result(eta, x, ev, False)


def _floor_polish(prob: _Problem, lam0: float, tol: float, max_iter: int = 60):
    """Meet the cost bound exactly at eta = ETA_FLOOR by tilting the tied actions.

    At the floor, cost(lam) jumps by the whole cost spread of the tied actions
    over a lam-window of width ~1e-8, finer than the rounding of lam allows
    when Q_r is (nearly) affine in Q_c. Writing lam = lam0 + ETA_FLOOR * mu,
    q(mu) is proportional to pi exp((f(lam0) - max) / ETA_FLOOR - mu c): a smooth,
    decreasing cost(mu) to solve for mu by bracketed Newton.
    Returns (lam, q as (N, K), evaluations, converged).
    """
    eta = ETA_FLOOR
    base, W, C = prob.U, prob.W, prob.C
    np.multiply(C, -lam0, out=base)
    np.add(base, prob.R, out=base)
    np.multiply(base, 1.0 / eta, out=base)
    if not prob.uniform:
        np.add(base, prob.logP, out=base)
    np.subtract(base, base.max(axis=1)[:, None], out=base)   # -inf off the prior's support
    kappa, n = prob.kappa, prob.n
    lo, hi, mu = -math.inf, math.inf, 0.0
    its = 0
    while True:
        np.multiply(C, -mu, out=W)
        np.add(W, base, out=W)
        np.subtract(W, W.max(axis=1)[:, None], out=W)
        np.exp(W, out=W)
        inv = 1.0 / (W @ prob.ones)
        Ec = np.vecdot(W, C) * inv
        resid = kappa - float(Ec.sum()) / n               # increases with mu
        its += 1
        if abs(resid) <= tol or its >= max_iter:
            break
        if math.isfinite(lo) and math.isfinite(hi) and hi - lo <= 1e-15 * max(abs(lo), abs(hi), 1.0):
            break
        if resid < 0:
            lo = mu
        else:
            hi = mu
        var_c = float(np.vecdot(W, prob.C2) @ inv - Ec @ Ec) / n
        mu_n = mu - resid / var_c if var_c > 0 else math.nan
        if not (lo < mu_n < hi):
            if math.isfinite(lo) and math.isfinite(hi):
                mu_n = 0.5 * (lo + hi)
            else:
                mu_n = mu + (1.0 if resid < 0 else -1.0) * max(1.0, 2 * abs(mu))
        mu = mu_n
    q = W * inv[:, None]
    return max(lam0 + eta * mu, 0.0), q, its, abs(resid) <= max(tol, 1e-12)


def _min_cost(prob: _Problem, tol: float, max_iter: int) -> tuple[float, float, float, _NewtonResult]:
    """Least mean E_q[c] within the KL ball (normalised): Eq. (6) with r := -c, no cost bound."""
    neg_c = -prob.C
    eta0 = math.sqrt(prob.var_c / (2 * prob.delta)) if prob.var_c > 0 else 1.0
    res = _newton(prob, max(eta0, 1e3 * ETA_FLOOR), 0.0, fix_lam=True, tol=tol,
                  max_iter=max_iter, R=neg_c)
    return res.ev.cost, res.ev.kl, res.eta, res


def _solve(prob: _Problem, init: tuple[float, float] | None, tol: float, max_iter: int):
    """Core of :func:`solve_dual` in normalised units.

    Returns (status, eta, lam, g, kl, cost, q, iterations, message), the
    multipliers and values still normalised.
    """
    delta, kappa = prob.delta, prob.kappa
    n, k = prob.n, prob.k
    prior = (lambda: np.full((n, k), 1.0 / k)) if prob.uniform else (lambda: prob.P.copy())

    # Degenerate data: every action of a state is the same (K = 1, duplicates).
    # With Q_c flat within states every q has cost offset_c; compare it with
    # kappa to the rounding of the data.
    flat_margin = 1e-12 * (abs(prob.offset_c) + abs(prob.kappa)) if prob.flat_c else 0.0
    if prob.flat_r and prob.flat_c:
        if kappa >= -flat_margin:
            return ("kl_slack", 0.0, 0.0, 0.0, 0.0, 0.0, prior(), 0,
                    "all actions of each state have equal Q: q = prior")
        return ("infeasible", math.nan, math.inf, -math.inf, 0.0, 0.0, prior(), 0,
                "all actions of each state have equal Q_c and the prior violates kappa")
    # Costs equal within each state: no q changes the cost.
    fix_lam = not math.isfinite(kappa)
    if prob.flat_c:
        if kappa < -flat_margin:
            return ("infeasible", math.nan, math.inf, -math.inf, 0.0, 0.0, prior(), 0,
                    "Q_c is constant within each state and its mean exceeds kappa")
        fix_lam = True

    eta0, lam0, approx_feasible = _quadratic_start(prob)
    if init is not None:
        eta0, lam0 = prob.to_norm(*init)
        eta0 = max(eta0, ETA_FLOOR)
        approx_feasible = True
    if fix_lam:
        lam0 = 0.0
    iterations = 0
    checked = False
    message = ""

    def infeasible_or_none():
        nonlocal iterations, checked
        checked = True
        c_min, kl_min, eta_min, res = _min_cost(prob, tol, max_iter)
        iterations += res.iterations
        # Within 1e-9 of c_min the bound can be met only on the edge of the KL
        # ball: Slater's condition fails and lam* is unbounded. Reported as
        # infeasible too (decision 6).
        if c_min > kappa - _FEAS_TOL:
            q = prob.weights()
            return ("infeasible", math.nan, math.inf, -math.inf, kl_min, c_min, q,
                    iterations, f"least reachable cost {prob.cost_from_norm(c_min)!r} "
                                f"> kappa {prob.cost_from_norm(kappa)!r}")
        return c_min, eta_min

    prior_ok = kappa >= prob.prior_cost           # pi itself meets the bound
    if not approx_feasible and not prior_ok:
        out = infeasible_or_none()
        if isinstance(out[0], str):
            return out
        c_min, eta_min = out
        # Feasible but close to the edge: start on the ridge lam/eta = 1/eta_min.
        eta0 = 10.0 * max(eta0, 1.0)
        lam0 = eta0 / max(eta_min, ETA_FLOOR)

    # No q is further than max_a log(1 / pi(a|s)) from pi in KL: with delta above
    # that the KL bound cannot bind, eta* = 0, and Newton is skipped for the
    # eta -> 0 path at once.
    if delta >= prob.max_kl():
        if fix_lam:
            ev = prob.evaluate(ETA_FLOOR, 0.0, hessian=False)
            res = _NewtonResult(ETA_FLOOR, 0.0, ev, 1, True, True, False)
        else:
            res = _lam_root(prob, lam0, ETA_FLOOR, tol, at_floor=True)
            if res.lam_diverged and not checked:
                out = infeasible_or_none()
                if isinstance(out[0], str):
                    return out
    else:
        # Fast path: projected Newton on (eta, lam).
        res = _newton(prob, eta0, lam0, fix_lam=fix_lam, tol=tol, max_iter=max_iter)
    iterations += res.iterations
    if not res.converged:
        # Robust path. First rule out infeasibility (lam may be running away).
        if not prior_ok and not checked:
            out = infeasible_or_none()
            if isinstance(out[0], str):
                return out
        if fix_lam:
            eta_f, ev, its = _inner_eta(prob, 0.0, res.eta, tol)
            res = _NewtonResult(eta_f, 0.0, ev, its, True,
                                eta_f <= ETA_FLOOR * (1 + 1e-12), False)
        else:
            res = _lam_root(prob, res.lam, max(res.eta, 1e-3), tol, at_floor=False)
            if not res.converged or res.at_floor:
                # eta(lam) ran to 0 at a kink of the profile: try eta* = 0.
                iterations += res.iterations
                res = _lam_root(prob, res.lam, ETA_FLOOR, tol, at_floor=True)
        iterations += res.iterations
    ev = res.ev
    if res.converged and not res.at_floor:
        return ("optimal", res.eta, res.lam, ev.g, ev.kl, ev.cost, prob.weights(),
                iterations, message)
    q_last = prob.weights()
    at_floor = res.eta <= ETA_FLOOR * (1 + 1e-12)
    if at_floor and ev.g_eta >= -tol * delta and (res.converged or abs(ev.g_lam) <= 1e-4):
        # eta* = 0: the KL bound is inactive (decision 7); report g(0, lam).
        lam, q = res.lam, q_last
        if lam > 0 and abs(ev.g_lam) > tol:
            lam, q, its, _ = _floor_polish(prob, lam, tol)
            iterations += its
        # (at eta = 1e-8 the one-pass KL loses digits to cancellation: recompute)
        kl, cost = prob.kl_and_cost(q)
        cost_ok = lam == 0.0 or abs(prob.kappa - cost) <= _cost_tol(tol, lam, True)
        if kl <= delta * (1 + tol) and cost_ok:
            return ("kl_slack", 0.0, lam, prob.limit(lam)[0], kl, cost, q, iterations, message)
    return ("max_iter", res.eta, res.lam, ev.g, ev.kl, ev.cost, q_last,
            iterations, f"KKT residuals: delta - KL = {ev.g_eta:.3e}, "
                        f"kappa - cost = {ev.g_lam:.3e} (normalised)")


# ---------------------------------------------------------------------------
# Public functions
# ---------------------------------------------------------------------------

@one_blas_thread   # small arrays: one BLAS thread, whatever the caller set (safer_lit.blas)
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
        $|E_q Q_c - \kappa| \le$ tol in normalised cost units (decision 3).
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
    \le \delta$ (decision 6).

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
    ``rescale`` poses the problem in the normalised units of decision 3 (exact;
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
    the N states (uniform rho, decision 1). The returned ``eta`` and ``lam`` are
    the multipliers of the KL and cost constraints, which equal $(\eta^*,
    \lambda^*)$ of Eq. (6); ``value`` is the primal optimum. The weights are
    cvxpy's, clipped at 0 and renormalised per row.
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

    The defaults are those of the public CVPO code (REFERENCE.md): start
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
# Instances and benchmark
# ---------------------------------------------------------------------------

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


CVXPY_TIGHT = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10}
"""Clarabel tolerances for the accuracy reference (its defaults, 1e-8, leave
the dual point ~1e-7 from the optimum in g)."""

SOLVERS = ("newton", "newton-warm", "slsqp-cvpo", "slsqp-cvpo-warm", "slsqp-cvpo-fast",
           "slsqp-tight", "cvxpy", "cvxpy-tight")
"""Solvers timed by :func:`benchmark_solvers`."""


def _solver_calls(args: tuple, warm: tuple[float, float]) -> dict[str, Callable[[], DualSolution]]:
    return {
        "newton": lambda: solve_dual(*args),
        "newton-warm": lambda: solve_dual(*args, init=warm),
        "slsqp-cvpo": lambda: solve_dual_slsqp(*args),
        "slsqp-cvpo-warm": lambda: solve_dual_slsqp(*args, x0=warm),
        "slsqp-cvpo-fast": lambda: solve_dual_slsqp(*args, evaluator="fast"),
        "slsqp-tight": lambda: solve_dual_slsqp(*args, ftol=1e-12, maxiter=200, evaluator="fast"),
        "cvxpy": lambda: dual_cvxpy(*args),
        "cvxpy-tight": lambda: dual_cvxpy(*args, **CVXPY_TIGHT),
    }


def benchmark_solvers(n_states: int, n_particles: int, *, instances: int = 2, repeats: int = 5,
                      reference_repeats: int = 1, seed: int = 0, delta: float = 0.1,
                      regime: str = "active", solvers: tuple[str, ...] = SOLVERS,
                      progress: Callable[[str], None] | None = None) -> list[dict[str, Any]]:
    """Median solve time and accuracy of each solver on random instances of one size.

    Solvers (:data:`SOLVERS`):

    - ``newton``: :func:`solve_dual`, cold start;
    - ``slsqp-cvpo``: SLSQP with the public CVPO code's settings, cold start
      (0.1, 0.1), and the natural evaluator;
    - ``newton-warm``, ``slsqp-cvpo-warm``: both started from the solution of a
      sibling instance of the same distribution, as training starts from the
      previous batch's solution (CVPO warm-starts SLSQP so);
    - ``slsqp-cvpo-fast``: CVPO's settings on this module's one-pass evaluator,
      which separates the algorithm from the array layout;
    - ``slsqp-tight``: ``ftol`` 1e-12, up to 200 iterations, fast evaluator;
    - ``cvxpy``: :func:`dual_cvxpy` with Clarabel's default tolerances;
    - ``cvxpy-tight``: tolerances :data:`CVXPY_TIGHT`; its solution is the
      accuracy reference.

    cvxpy times are wall times including cvxpy's compilation; ``clarabel_s``
    is Clarabel's own share.

    On each of ``instances`` instances (seeds ``seed, seed + 1, ...``) the
    fast solvers run ``repeats`` times in turn (interleaved, so machine noise
    hits all alike) and the cvxpy ones ``reference_repeats`` times. A row per
    solver gives the median time over all runs, the median iterations, and the
    worst accuracy over instances: ``rel_gap = (g(solver) - g(ref)) / |g(ref)|``
    with both points evaluated by :func:`dual` (negative: better than the
    reference), ``kl_violation = max(KL - delta, 0)`` and ``cost_violation =
    max(E_q[Q_c] - kappa, 0) / spread(Q_c)``. numpy runs on one thread when the
    caller set ``OMP_NUM_THREADS=1`` before importing it (``benchmarks/estep.py`` does).
    """
    unknown = set(solvers) - set(SOLVERS)
    if unknown:
        raise ValueError(f"unknown solvers {sorted(unknown)}; choose from {SOLVERS}")
    if "cvxpy-tight" not in solvers:
        solvers = (*solvers, "cvxpy-tight")
    times: dict[str, list[float]] = {name: [] for name in solvers}
    stats: dict[str, list[dict[str, float]]] = {name: [] for name in solvers}
    for i in range(instances):
        inst = random_instance(n_states, n_particles, seed=seed + i, regime=regime, delta=delta)
        args = inst.args()
        # warm start as in training: the solution for the previous batch, here a
        # sibling instance of the same distribution
        sibling = random_instance(n_states, n_particles, seed=seed + i + 10_000, regime=regime,
                                  delta=delta)
        prev = solve_dual(*sibling.args())
        calls = _solver_calls(args, (prev.eta, prev.lam))
        last: dict[str, DualSolution] = {}
        order = [(name, repeats) for name in solvers if not name.startswith("cvxpy")]
        order += [(name, reference_repeats) for name in solvers if name.startswith("cvxpy")]
        for rep in range(max(repeats, reference_repeats)):
            for name, reps in order:
                if rep >= reps:
                    continue
                if progress is not None and rep == 0:
                    progress(f"N={n_states} K={n_particles} instance {i}: {name}")
                t0 = time.perf_counter()
                last[name] = calls[name]()
                times[name].append(time.perf_counter() - t0)
        ref = last["cvxpy-tight"]
        if ref.status != "optimal":              # (Clarabel can fail; then the primal)
            ref = primal_cvxpy(*args, **CVXPY_TIGHT)
        g_ref = dual(ref.eta, ref.lam, *args).value
        spread_c = float(np.ptp(inst.q_c, axis=1).max())
        for name, sol in last.items():
            finite = math.isfinite(sol.eta) and math.isfinite(sol.lam)
            g = dual(max(sol.eta, 0.0), sol.lam, *args).value if finite else math.nan
            stats[name].append({
                "rel_gap": (g - g_ref) / abs(g_ref),
                "kl_violation": max(sol.kl - inst.delta, 0.0),
                "cost_violation": max(sol.cost - inst.kappa, 0.0) / spread_c,
                "iterations": sol.iterations,
                "clarabel_s": sol.solver_time if sol.solver_time is not None else math.nan,
                "ok": float(sol.status == "optimal"),
            })
    rows = []
    for name in solvers:
        st = stats[name]
        worst = max(st, key=lambda d: abs(d["rel_gap"]) if math.isfinite(d["rel_gap"]) else math.inf)
        rows.append({
            "N": n_states, "K": n_particles, "solver": name,
            "median_s": statistics.median(times[name]), "runs": len(times[name]),
            "rel_gap": worst["rel_gap"],
            "kl_violation": max(d["kl_violation"] for d in st),
            "cost_violation": max(d["cost_violation"] for d in st),
            "iterations": statistics.median(d["iterations"] for d in st),
            "clarabel_s": statistics.median(d["clarabel_s"] for d in st),
            "all_optimal": all(d["ok"] for d in st),
        })
    return rows


def speedup_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (N, K): each solver's median time divided by the Newton solver's."""
    out = []
    for key in sorted({(r["N"], r["K"]) for r in rows}):
        group = {r["solver"]: r for r in rows if (r["N"], r["K"]) == key}
        base = group["newton"]["median_s"]
        entry: dict[str, Any] = {"N": key[0], "K": key[1], "newton_ms": 1e3 * base}
        for name, r in group.items():
            if name != "newton":
                entry[f"{name} / newton"] = r["median_s"] / base
        out.append(entry)
    return out
