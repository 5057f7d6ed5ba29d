"""Tests of the constrained E-step (Section 4.2, Eqs. 4-6, Proposition 1).

Exact checks first: the fast solver against the two cvxpy references (the dual
of Eq. 6 with exponential cones and the primal of Eq. 4 with rel_entr), the KKT
conditions, closed-form derivatives against finite differences, and the
degenerate cases (lam* = 0, eta* = 0, K = 1, duplicate actions, infeasible).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safer_lit import estep
from safer_lit.estep import (
    STATUSES, dual, dual_cvxpy, min_cost_in_kl_ball, optimal_weights, primal_cvxpy,
    random_instance, solve_dual, solve_dual_slsqp, weights_summary,
)

# Clarabel's default tolerances (1e-8) leave the reference itself ~1e-7 off;
# the checks below want the reference tighter than the tolerance they test.
CVX = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)


def _spread(q):
    """A scale for absolute tolerances: the spread of Q within states (or, when
    every state's actions are equal, the rounding of Q itself)."""
    return max(float(np.ptp(q, axis=1).max()), 1e-6 * float(np.abs(q).max()), 1e-300)


def _references(inst):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # cvxpy's "may be inaccurate" notes
        d = dual_cvxpy(*inst.args(), inst.weights, **CVX)
        p = primal_cvxpy(*inst.args(), inst.weights, **CVX)
    return d, p


def _assert_kkt(sol, inst, tol=1e-7):
    """KKT of Eq. (4) for a solution of solve_dual, in the caller's units."""
    q = sol.q
    assert q.shape == inst.q_r.shape
    assert np.all(q >= 0)
    np.testing.assert_allclose(q.sum(axis=1), 1.0, atol=1e-12)
    s = weights_summary(q, inst.q_r, inst.q_c, inst.weights)
    assert math.isclose(s.kl, sol.kl, rel_tol=1e-9, abs_tol=1e-12)
    assert math.isclose(s.cost, sol.cost, rel_tol=1e-9, abs_tol=1e-9 * _spread(inst.q_c))
    cost_tol = tol * _spread(inst.q_c)
    assert sol.kl <= inst.delta * (1 + tol)                       # KL bound
    assert sol.cost <= inst.kappa + cost_tol                      # cost bound
    if sol.status == "optimal":
        assert sol.eta > 0
        assert abs(sol.kl - inst.delta) <= tol * inst.delta       # eta > 0 => KL active
    if sol.lam > 0:                                               # complementary slackness
        assert abs(sol.cost - inst.kappa) <= cost_tol
    # Strong duality: the dual value is the primal objective of q*, up to the
    # multipliers times the residual slacks.
    slack = (sol.lam * abs(inst.kappa - sol.cost) if sol.lam > 0 else 0.0) \
        + (sol.eta * abs(inst.delta - sol.kl) if sol.eta > 0 else 0.0)
    # At eta* = 0 the weights are the tie-mixed limit of Eq. (5), exact only up to the
    # documented kl_slack tolerance (1e-7 max(1, lam) normalised), hence `tol` there.
    floor = 1e-9 if sol.status == "optimal" else tol * max(1.0, sol.lam)
    assert abs(sol.value - s.reward) <= slack + floor * _spread(inst.q_r)


def _assert_agree(sol, d, p, inst):
    """Fast solver == dual cvxpy == primal cvxpy (values, multipliers, weights)."""
    scale_r = _spread(inst.q_r)
    # Clarabel sometimes stops at "optimal_inaccurate" on the tight-bound
    # instances; the comparisons below still hold to their tolerances.
    for ref in (d, p):
        assert ref.status == "optimal" or ref.message.endswith("optimal_inaccurate"), ref.message
    g = lambda s: dual(max(s.eta, 0.0), s.lam, *inst.args(), inst.weights).value  # noqa: E731
    # The fast solver is at least as good as cvxpy's dual point and not
    # below the primal optimum (weak duality), up to the reference's accuracy.
    assert g(sol) <= g(d) + 1e-9 * scale_r
    assert abs(sol.value - p.value) <= 1e-6 * scale_r
    assert abs(sol.value - d.value) <= 1e-6 * scale_r
    np.testing.assert_allclose(sol.q, p.q, atol=1e-4)
    if sol.status == "optimal":
        assert math.isclose(sol.eta, p.eta, rel_tol=1e-3)
        assert math.isclose(sol.eta, d.eta, rel_tol=1e-3)
    lam_scale = scale_r / _spread(inst.q_c)
    assert abs(sol.lam - p.lam) <= 1e-3 * max(sol.lam, lam_scale)
    assert abs(sol.lam - d.lam) <= 1e-3 * max(sol.lam, lam_scale)


# ---------------------------------------------------------------------------
# Agreement with the references
# ---------------------------------------------------------------------------

CASES = [
    dict(regime="active"),
    dict(regime="slack"),                                   # lam* = 0
    dict(regime="near_infeasible"),                         # tight cost bound
    dict(regime="active", scale=1e-3),
    dict(regime="active", scale=1e4),
    dict(regime="slack", scale=1e4),
    dict(regime="near_infeasible", scale=1e-3),
    dict(regime="active", duplicates=True),
    dict(regime="active", prior="random"),
    dict(regime="slack", prior="random"),
    dict(regime="active", delta=0.01),
    dict(regime="active", delta=1.0),
]


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(f"{k}={v}" for k, v in c.items()))
@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_cvxpy_dual_and_primal(case, seed):
    inst = random_instance(6, 5, seed=seed, **case)
    sol = solve_dual(*inst.args(), inst.weights)
    assert sol.status == "optimal", sol.message
    d, p = _references(inst)
    _assert_agree(sol, d, p, inst)
    _assert_kkt(sol, inst)
    if case["regime"] == "slack":
        assert sol.lam == 0.0                               # exactly, not 1e-9
    if case["regime"] == "near_infeasible":
        assert sol.lam > 0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(1, 5), k=st.integers(1, 6), seed=st.integers(0, 10_000),
       regime=st.sampled_from(["active", "slack", "near_infeasible", "infeasible"]),
       log_scale=st.sampled_from([-3, -1, 0, 2, 4]),
       delta=st.sampled_from([0.001, 0.01, 0.1, 0.5, 2.0]),
       prior=st.sampled_from(["uniform", "random"]),
       correlation=st.sampled_from([0.0, 0.6, 0.99, 1.0, -1.0]),
       duplicates=st.booleans())
def test_random_instances_agree(n, k, seed, regime, log_scale, delta, prior, correlation,
                                duplicates):
    """Small, often degenerate instances (N = 1, K = 1 or 2, Q_r affine in Q_c,
    delta > log K): the fast solver against the primal, statuses included."""
    inst = random_instance(n, k, seed=seed, regime=regime, scale=10.0 ** log_scale,
                           delta=delta, prior=prior, correlation=correlation,
                           duplicates=duplicates and k >= 2)
    sol = solve_dual(*inst.args(), inst.weights)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p = primal_cvxpy(*inst.args(), inst.weights, **CVX)
    if p.message.startswith("solver failed"):
        return
    if regime == "infeasible":
        # (cvxpy may stop "inaccurate" when kappa misses c_min by a hair)
        assert sol.status == "infeasible" and p.status != "optimal", p.message
        assert sol.cost > inst.kappa
        return
    assert sol.status in ("optimal", "kl_slack"), sol.message
    _assert_kkt(sol, inst, tol=1e-6 if sol.status == "kl_slack" else 1e-7)
    assert p.status == "optimal" or p.message.endswith("optimal_inaccurate")
    assert abs(sol.value - p.value) <= 1e-6 * _spread(inst.q_r)


def test_iterations_are_few_and_scale_free():
    """A handful of Newton iterations, the same at every Q scale (the normalised form)."""
    its = []
    for scale in (1e-3, 1.0, 1e4):
        inst = random_instance(256, 32, seed=3, scale=scale)
        sol = solve_dual(*inst.args())
        assert sol.status == "optimal"
        its.append(sol.iterations)
    assert max(its) <= 6, its
    assert len(set(its)) == 1, its


def test_warm_start_reaches_the_same_solution_faster():
    inst = random_instance(128, 16, seed=4)
    cold = solve_dual(*inst.args())
    assert solve_dual(*inst.args(), init=(cold.eta, cold.lam)).iterations <= 1
    warm = solve_dual(*inst.args(), init=(cold.eta * 1.001, cold.lam * 0.999))
    assert warm.status == "optimal"
    assert warm.iterations < cold.iterations
    assert math.isclose(warm.eta, cold.eta, rel_tol=1e-7)
    assert math.isclose(warm.lam, cold.lam, rel_tol=1e-7)


# ---------------------------------------------------------------------------
# The dual function: value, gradient = slack, Hessian
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("prior", ["uniform", "random"])
def test_dual_gradient_and_hessian_match_finite_differences(prior):
    inst = random_instance(7, 6, seed=5, prior=prior, scale=3.0)
    args = (*inst.args(), inst.weights)
    x = np.array([2.3, 0.7])
    ev = dual(*x, *args)
    h = 1e-5
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fd = (dual(*(x + e), *args).value - dual(*(x - e), *args).value) / (2 * h)
        assert math.isclose(ev.grad[i], fd, rel_tol=1e-6, abs_tol=1e-8)
        fd2 = (dual(*(x + e), *args).grad - dual(*(x - e), *args).grad) / (2 * h)
        np.testing.assert_allclose(ev.hess[:, i], fd2, rtol=1e-5, atol=1e-8)
    assert np.all(np.linalg.eigvalsh(ev.hess) >= -1e-12)       # convex


def test_dual_gradient_is_the_constraint_slack():
    inst = random_instance(5, 4, seed=6)
    eta, lam = 1.7, 0.4
    ev = dual(eta, lam, *inst.args())
    q = optimal_weights(eta, lam, inst.q_r, inst.q_c)
    s = weights_summary(q, inst.q_r, inst.q_c)
    assert math.isclose(ev.grad[0], inst.delta - s.kl, rel_tol=1e-10, abs_tol=1e-12)
    assert math.isclose(ev.grad[1], inst.kappa - s.cost, rel_tol=1e-10, abs_tol=1e-12)
    # and g is the Lagrangian at its maximiser q (Eq. 51)
    L = estep.lagrangian(q, eta, lam, *inst.args())
    assert math.isclose(ev.value, L, rel_tol=1e-12)


def test_dual_is_stable_for_huge_and_tiny_ratios():
    """Log-sum-exp with a max shift: no overflow at Q/eta ~ 1e6, finite at eta -> 0."""
    inst = random_instance(4, 5, seed=7, scale=1e4)
    ev = dual(1e-2, 0.3, *inst.args())
    assert np.isfinite(ev.value) and np.all(np.isfinite(ev.grad))
    limit = dual(0.0, 0.3, *inst.args())
    near = dual(1e-9, 0.3, *inst.args())
    assert math.isclose(limit.value, near.value, rel_tol=1e-9)
    f = inst.q_r - 0.3 * inst.q_c
    assert math.isclose(limit.value, 0.3 * inst.kappa + f.max(axis=1).mean(), rel_tol=1e-12)


def test_dual_is_exactly_invariant_to_shifts_and_scales():
    """Decision 3: per-state shifts move g by a constant; scaling maps (eta, lam)."""
    inst = random_instance(6, 5, seed=8)
    rng = np.random.default_rng(0)
    b_r, b_c = rng.normal(size=(6, 1)), rng.normal(size=(6, 1))
    base = solve_dual(*inst.args())
    shifted = solve_dual(inst.q_r + b_r, inst.q_c + b_c, inst.kappa + b_c.mean(), inst.delta)
    assert math.isclose(shifted.value, base.value + b_r.mean(), rel_tol=1e-10)
    np.testing.assert_allclose(shifted.q, base.q, atol=1e-12)
    sr, sc = 250.0, 0.02
    scaled = solve_dual(sr * inst.q_r, sc * inst.q_c, sc * inst.kappa, inst.delta)
    assert math.isclose(scaled.eta, sr * base.eta, rel_tol=1e-9)
    assert math.isclose(scaled.lam, base.lam * sr / sc, rel_tol=1e-9)
    np.testing.assert_allclose(scaled.q, base.q, atol=1e-12)


# ---------------------------------------------------------------------------
# Degenerate cases
# ---------------------------------------------------------------------------

def test_k_equals_one():
    rng = np.random.default_rng(9)
    q_r, q_c = rng.normal(size=(5, 1)), rng.normal(size=(5, 1))
    ok = solve_dual(q_r, q_c, q_c.mean() + 0.1, 0.1)
    assert ok.status == "kl_slack" and ok.eta == 0.0 and ok.lam == 0.0
    assert np.all(ok.q == 1.0) and ok.kl == 0.0
    assert math.isclose(ok.value, q_r.mean())
    bad = solve_dual(q_r, q_c, q_c.mean() - 0.1, 0.1)
    assert bad.status == "infeasible" and bad.lam == math.inf
    assert primal_cvxpy(q_r, q_c, q_c.mean() + 0.1, 0.1).value == pytest.approx(q_r.mean())


def test_duplicate_actions_share_weight_and_match_the_deduplicated_problem():
    inst = random_instance(6, 8, seed=10, duplicates=True)
    sol = solve_dual(*inst.args())
    np.testing.assert_allclose(sol.q[:, 0::2], sol.q[:, 1::2], atol=1e-14)
    single = solve_dual(inst.q_r[:, 0::2], inst.q_c[:, 0::2], inst.kappa, inst.delta)
    np.testing.assert_allclose(sol.q[:, 0::2] * 2, single.q, atol=1e-12)
    assert math.isclose(sol.eta, single.eta, rel_tol=1e-10)
    assert math.isclose(sol.lam, single.lam, rel_tol=1e-10)


def test_identical_actions_give_the_prior():
    rng = np.random.default_rng(11)
    q_r = np.repeat(rng.normal(size=(4, 1)), 5, axis=1)
    q_c = np.repeat(rng.normal(size=(4, 1)), 5, axis=1)
    sol = solve_dual(q_r, q_c, q_c.mean() + 1.0, 0.1)
    assert sol.status == "kl_slack" and sol.eta == 0.0
    np.testing.assert_allclose(sol.q, 0.2)


def test_large_delta_makes_the_kl_bound_slack():
    """delta > log K: eta* = 0 and q* is the greedy (LP) solution, mixed to meet kappa."""
    for regime in ("active", "slack"):
        inst = random_instance(6, 4, seed=12, regime=regime, delta=2.0)
        sol = solve_dual(*inst.args())
        assert sol.status == "kl_slack" and sol.eta == 0.0, sol.message
        _assert_kkt(sol, inst, tol=1e-6)
        p = primal_cvxpy(*inst.args(), **CVX)
        assert abs(sol.value - p.value) <= 1e-6 * _spread(inst.q_r)
        if regime == "slack":
            assert sol.lam == 0.0


def test_constant_costs_leave_lambda_at_zero_or_are_infeasible():
    rng = np.random.default_rng(13)
    q_r = rng.normal(size=(5, 4))
    q_c = np.repeat(rng.normal(size=(5, 1)), 4, axis=1)
    ok = solve_dual(q_r, q_c, q_c.mean() + 0.1, 0.1)
    assert ok.status == "optimal" and ok.lam == 0.0
    assert solve_dual(q_r, q_c, q_c.mean() - 0.1, 0.1).status == "infeasible"


def test_zero_prior_weight_removes_a_particle():
    inst = random_instance(5, 5, seed=14, prior="random")
    w = inst.weights.copy()
    w[:, 2] = 0.0
    sol = solve_dual(inst.q_r, inst.q_c, inst.kappa, inst.delta, w)
    assert np.all(sol.q[:, 2] == 0.0)
    keep = [0, 1, 3, 4]
    sub = solve_dual(inst.q_r[:, keep], inst.q_c[:, keep], inst.kappa, inst.delta, w[:, keep])
    np.testing.assert_allclose(sol.q[:, keep], sub.q, atol=1e-12)
    p = primal_cvxpy(inst.q_r, inst.q_c, inst.kappa, inst.delta, w, **CVX)
    np.testing.assert_allclose(sol.q, p.q, atol=1e-4)


# ---------------------------------------------------------------------------
# Infeasibility
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_infeasible_is_detected_and_reported(scale):
    inst = random_instance(8, 6, seed=15, regime="infeasible", scale=scale)
    sol = solve_dual(*inst.args())
    assert sol.status == "infeasible"
    assert sol.lam == math.inf and math.isnan(sol.eta) and sol.value == -math.inf
    mc = min_cost_in_kl_ball(inst.q_c, inst.delta)
    assert sol.cost > inst.kappa
    assert math.isclose(sol.cost, mc.cost, rel_tol=1e-9)
    np.testing.assert_allclose(sol.q, mc.q, atol=1e-12)       # fallback: least-cost q
    assert mc.kl <= inst.delta * (1 + 1e-9)
    np.testing.assert_allclose(sol.q.sum(axis=1), 1.0)
    assert primal_cvxpy(*inst.args()).status == "infeasible"
    assert dual_cvxpy(*inst.args()).status == "infeasible"


def test_min_cost_matches_cvxpy():
    inst = random_instance(6, 5, seed=16)
    mc = min_cost_in_kl_ball(inst.q_c, inst.delta)
    # minimising cost = maximising -cost with a slack cost bound
    p = primal_cvxpy(-inst.q_c, inst.q_c, 1e9, inst.delta, **CVX)
    assert math.isclose(mc.cost, -p.value, rel_tol=1e-7)
    np.testing.assert_allclose(mc.q, p.q, atol=1e-4)


def test_feasibility_boundary_is_sharp():
    inst = random_instance(6, 5, seed=17)
    c_min = min_cost_in_kl_ball(inst.q_c, inst.delta).cost
    margin = 1e-6 * _spread(inst.q_c)
    assert solve_dual(inst.q_r, inst.q_c, c_min + margin, inst.delta).status == "optimal"
    assert solve_dual(inst.q_r, inst.q_c, c_min - margin, inst.delta).status == "infeasible"


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------

GOOD = random_instance(3, 4, seed=18)


@pytest.mark.parametrize("mutate", [
    lambda a: dict(a, q_r=np.where(np.eye(3, 4) > 0, np.nan, a["q_r"])),
    lambda a: dict(a, q_c=np.where(np.eye(3, 4) > 0, np.inf, a["q_c"])),
    lambda a: dict(a, q_c=a["q_c"][:, :3]),
    lambda a: dict(a, q_r=a["q_r"][0]),
    lambda a: dict(a, q_r=np.zeros((0, 4)), q_c=np.zeros((0, 4))),
    lambda a: dict(a, delta=0.0),
    lambda a: dict(a, delta=-0.1),
    lambda a: dict(a, delta=math.nan),
    lambda a: dict(a, kappa=math.nan),
    lambda a: dict(a, weights=np.array([0.5, 0.5, 0.5, -0.5])),
    lambda a: dict(a, weights=np.ones(3)),
    lambda a: dict(a, weights=np.zeros(4)),
    lambda a: dict(a, weights=np.array([1.0, np.nan, 1.0, 1.0])),
], ids=["nan-q_r", "inf-q_c", "shape-mismatch", "1-d", "empty", "delta-0", "delta<0",
        "delta-nan", "kappa-nan", "negative-weight", "weight-shape", "zero-weights",
        "nan-weight"])
def test_bad_input_raises_value_error(mutate):
    args = mutate(dict(q_r=GOOD.q_r, q_c=GOOD.q_c, kappa=GOOD.kappa, delta=GOOD.delta,
                       weights=None))
    with pytest.raises(ValueError):
        solve_dual(**args)
    with pytest.raises(ValueError):
        dual(1.0, 0.5, **args)


def test_wrong_types_and_multipliers_raise():
    with pytest.raises(TypeError):
        solve_dual(GOOD.q_r, GOOD.q_c, "5", GOOD.delta)
    with pytest.raises(TypeError):
        solve_dual([["a"]], [["b"]], 1.0, 0.1)
    with pytest.raises(ValueError):
        dual(-1.0, 0.5, *GOOD.args())
    with pytest.raises(ValueError):
        dual(1.0, -0.5, *GOOD.args())
    with pytest.raises(ValueError):
        solve_dual(*GOOD.args(), init=(1.0, -1.0))


# ---------------------------------------------------------------------------
# Baseline, instances, statuses
# ---------------------------------------------------------------------------

def test_slsqp_baseline_runs_and_is_less_accurate():
    inst = random_instance(64, 16, seed=19)
    fast = solve_dual(*inst.args())
    loose = solve_dual_slsqp(*inst.args())
    tight = solve_dual_slsqp(*inst.args(), ftol=1e-12, maxiter=200, evaluator="fast")
    assert loose.solver == "slsqp"
    g = lambda s: dual(s.eta, s.lam, *inst.args()).value  # noqa: E731
    assert g(fast) <= g(loose) + 1e-12
    assert abs(g(tight) - g(fast)) <= 1e-7 * abs(g(fast))
    np.testing.assert_allclose(loose.q.sum(axis=1), 1.0)


@pytest.mark.parametrize("regime", estep.REGIMES)
def test_random_instance_regimes(regime):
    inst = random_instance(8, 6, seed=20, regime=regime)
    sol = solve_dual(*inst.args())
    expected = {"active": "optimal", "slack": "optimal", "near_infeasible": "optimal",
                "infeasible": "infeasible"}[regime]
    assert sol.status == expected
    if regime == "slack":
        assert sol.lam == 0.0
    if regime in ("active", "near_infeasible"):
        assert sol.lam > 0
    with pytest.raises(ValueError):
        random_instance(2, 2, regime="nope")


def test_statuses_are_documented():
    assert set(STATUSES) == {"optimal", "kl_slack", "infeasible", "max_iter"}
    for name in STATUSES:
        assert name in estep.__doc__


def test_benchmark_helpers_on_a_tiny_grid(script):
    """The solver benchmark's harness (``benchmarks/estep.py``) on one tiny instance."""
    bench = script("benchmarks/estep.py")
    rows = bench.benchmark_solvers(16, 4, instances=1, repeats=1,
                                   solvers=("newton", "slsqp-cvpo", "cvxpy"))
    assert {r["solver"] for r in rows} == {"newton", "slsqp-cvpo", "cvxpy", "cvxpy-tight"}
    newton = next(r for r in rows if r["solver"] == "newton")
    assert newton["all_optimal"] and abs(newton["rel_gap"]) <= 1e-6
    ratios = bench.speedup_rows(rows)
    assert ratios[0]["N"] == 16 and ratios[0]["cvxpy / newton"] > 0
    with pytest.raises(ValueError):
        bench.benchmark_solvers(4, 2, solvers=("nope",))
