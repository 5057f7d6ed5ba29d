r"""The tuned projected-Newton solver behind :func:`safer_lit.estep.solve_dual` (private).

It minimises the convex dual of Eq. (6) over $\eta \ge 0$, $\lambda \ge 0$ on a
:class:`~safer_lit._estep_problem.Problem` (normalised units), and returns the
weights of Eq. (5) at the minimiser:

$$(\eta^*, \lambda^*) = \arg\min_{\eta \ge 0, \lambda \ge 0} g(\eta, \lambda), \qquad
q^*(a|s) \propto \pi_{\theta_i}(a|s)\,\exp\big((Q_r - \lambda^* Q_c)/\eta^*\big).$$

Newton
------
Projected Newton on the two variables $(\eta, \lambda)$ with the closed-form gradient
and Hessian, an Armijo backtracking line search on $g$ (near the optimum, where $g$
is flat to rounding, a step that halves the KKT residual is accepted), the bound
$\lambda \ge 0$ by an active set, and a trust region in ratios ($\eta$ may shrink
100x or grow 10x per step). The start is the closed-form minimiser of the
second-order (small-delta) expansion of Eq. (6) (:func:`_quadratic_start`),
typically within 1-2 % of the optimum, so 2-3 iterations reach the default ``tol =
1e-8``; a warm start ``init=(eta, lam)`` may replace it.

Robust path
-----------
If Newton does not converge (a singular Hessian: N = 1 with K = 2, or $Q_r$ affine
in $Q_c$; or $\eta^* = 0$ with $\lambda^* > 0$), the solver minimises the convex
profile $\phi(\lambda) = \min_\eta g(\eta, \lambda)$ by a bracketed root search on
$\phi'(\lambda) = \kappa - \mathbb{E}_q Q_c$ (:func:`_lam_root`), with
$\eta(\lambda)$ from the monotone equation KL = delta (:func:`_inner_eta`). Slower
(tens of passes), but it does not fail on these cases. At $\eta^* = 0$ the cost
bound is met exactly by tilting the tied actions (:func:`_floor_polish`).

:func:`solve` returns the status, multipliers and weights that
:func:`safer_lit.estep.solve_dual` converts to the caller's units; :func:`min_cost`
is the least cost within the KL ball (the infeasibility certificate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._estep_problem import Eval, Problem

ETA_FLOOR = 1e-8
"""Lower bound on eta in normalised units (the eta* = 0 case); below it eta counts as 0."""

_LAM_MAX = 1e9          # normalised lambda beyond which feasibility is checked
_FEAS_TOL = 1e-9        # normalised margin below which kappa counts as unreachable


# ---------------------------------------------------------------------------
# Newton and the robust path
# ---------------------------------------------------------------------------

def _quadratic_start(prob: Problem) -> tuple[float, float, bool]:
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
    ev: Eval
    iterations: int
    converged: bool
    at_floor: bool
    lam_diverged: bool


def _residual(ev: Eval, delta: float, with_lam: bool) -> float:
    """Size of the KKT residual: relative KL slack and (normalised) cost slack."""
    r = abs(ev.g_eta) / delta
    return max(r, abs(ev.g_lam)) if with_lam else r


def _newton(prob: Problem, eta: float, lam: float, *, fix_lam: bool, tol: float,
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


def _inner_eta(prob: Problem, lam: float, eta: float, tol: float, max_iter: int = 100):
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


def _lam_root(prob: Problem, lam: float, eta: float, tol: float, *, at_floor: bool,
              max_iter: int = 200) -> _NewtonResult:
    """Robust path: the root in lam of phi'(lam) = kappa - E_q[c], bracketed.

    ``at_floor=False`` minimises the profile phi(lam) = min_eta g(eta, lam), a
    1-D convex function whose derivative is phi'(lam) by the envelope theorem,
    with eta(lam) from :func:`_inner_eta`; ``at_floor=True`` holds eta at
    ETA_FLOOR, the eta* = 0 case of :mod:`safer_lit.estep`, where the root mixes the tied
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


def _floor_polish(prob: Problem, lam0: float, tol: float, max_iter: int = 60):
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


def min_cost(prob: Problem, tol: float, max_iter: int) -> tuple[float, float, float, _NewtonResult]:
    """Least mean E_q[c] within the KL ball (normalised): Eq. (6) with r := -c, no cost bound."""
    neg_c = -prob.C
    eta0 = math.sqrt(prob.var_c / (2 * prob.delta)) if prob.var_c > 0 else 1.0
    res = _newton(prob, max(eta0, 1e3 * ETA_FLOOR), 0.0, fix_lam=True, tol=tol,
                  max_iter=max_iter, R=neg_c)
    return res.ev.cost, res.ev.kl, res.eta, res


def solve(prob: Problem, init: tuple[float, float] | None, tol: float, max_iter: int):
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
        c_min, kl_min, eta_min, res = min_cost(prob, tol, max_iter)
        iterations += res.iterations
        # Within 1e-9 of c_min the bound can be met only on the edge of the KL
        # ball: Slater's condition fails and lam* is unbounded. Reported as
        # infeasible too (see the infeasible case in safer_lit.estep).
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
        # eta* = 0: the KL bound is inactive (safer_lit.estep); report g(0, lam).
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
