"""Checks of safer_lit.theory: bound parts, verdicts, counterexamples, and exact E-/M-steps against cvxpy."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safer_lit import tabular as tb
from safer_lit import tabular_em as em
from safer_lit import theory as th
from safer_lit import theory_checks as tc

SEEDS = range(30)
"""Seeded random instances on which the bounds the notebook reports as holding must hold."""

VIOLATED = ("Lemma 2 (Eq. 12), for every a", "Lemma 2, Eq. (17) per-action step")
"""The statements the notebook reports as violated (each has a counterexample test below)."""


@pytest.fixture(scope="module")
def instances():
    return [tc.random_instance(s) for s in SEEDS]


@pytest.fixture(scope="module")
def checks(instances):
    return [tc.check_instance(i) for i in instances]


def random_policy(cmdp, rng, conc=1.0):
    return rng.dirichlet(np.full(cmdp.n_actions, conc), size=cmdp.n_states)


# ---------------------------------------------------------------------------
# Each bound returns its documented parts
# ---------------------------------------------------------------------------

def test_bound_api():
    b = th.Bound("x", lhs=np.array([1.0, 2.0]), rhs=np.array([1.5, 1.0]), premises=dict(a=True))
    np.testing.assert_allclose(b.slack, [0.5, -1.0])
    assert b.min_slack == -1.0 and not b.holds() and b.premises_met
    assert b.worst() == (2.0, 1.0)
    assert th.Bound("y", 1.0, 1.0 + 1e-12).holds()


def test_parts(instances):
    inst = instances[0]
    m, pi_i, pi_v, pi_r = inst.cmdp, inst.pi_i, inst.vanilla.pi, inst.robust.pi
    expect = {
        th.lemma1(m, pi_v, pi_i): {"alpha", "expected_advantage", "expected_tv", "shift_term",
                                   "v_c_pi", "v_c_pi_prime"},
        th.lemma2(m, pi_v, pi_i): {"tv", "bracket", "v_c_max"},
        th.lemma2(m, pi_v, pi_i, "eq20"): {"tv", "bracket", "v_c_max"},
        th.lemma2_step17(m, pi_i): {"J", "p_s"},
        th.tv_cost_bound(m, pi_v, pi_i): {"exact", "intermediate", "d", "cost_scale"},
        th.vanilla_benign_bound(m, pi_i, pi_v, inst.kappa, inst.xi): {"d", "cost_scale", "kappa", "kl",
                                                                       "sqrt_threshold"},
        th.attack_bound(m, pi_v, inst.epsilon): {"L", "epsilon", "tv_attack", "cost_scale", "nu"},
        th.theorem1(m, pi_i, pi_v, inst.kappa, xi=inst.xi, epsilon=inst.epsilon):
            {"d", "L", "epsilon", "cost_scale", "kl", "kappa", "sqrt_threshold", "tv_attack",
             "v_c_natural", "eq26_rhs", "eq27_rhs", "nu"},
        th.theorem2(m, pi_i, pi_r, inst.kappa, xi_adv=inst.xi_adv, nu=inst.nu_i):
            {"d", "kl", "cost_scale", "sqrt_threshold", "nu", "kappa", "trust_region"},
        th.corrected_theorem1(m, pi_i, pi_v, inst.kappa, epsilon=inst.epsilon):
            {"d", "L", "epsilon", "cost_scale", "nu", "kappa"},
        th.corrected_theorem2(m, pi_i, pi_r, inst.kappa, nu=inst.nu_i): {"d", "cost_scale", "nu", "kappa"},
    }
    for bound, keys in expect.items():
        assert set(bound.parts) == keys, bound.statement
        assert np.shape(bound.lhs) == np.shape(bound.rhs)
    t1 = th.theorem1(m, pi_i, pi_v, inst.kappa, xi=inst.xi, epsilon=inst.epsilon)
    assert set(t1.premises) == {"pi_i_feasible", "trust_region"} and t1.premises_met
    # Theorem 1's parts recombine into its right-hand side, Eq. (28)
    g, P = m.gamma, t1.parts
    le = P["L"] * P["epsilon"]
    rhs = inst.kappa + 2 * P["cost_scale"] * ((P["d"] + le) / (1 - g)
                                              + (np.sqrt(2 * inst.xi) * g * P["d"] + 4 * g * le ** 2) / (1 - g) ** 2)
    assert np.isclose(t1.rhs, rhs)
    assert P["tv_attack"] <= P["L"] * P["epsilon"] + 1e-12
    with pytest.raises(ValueError, match="form"):
        th.lemma2(m, pi_v, pi_i, "eq99")


def test_cost_scale_and_parts_follow_definitions():
    m = tb.toy_cmdp()
    assert th.cost_scale(m) == pytest.approx(1.0 * (tb.p_s(m).max() + 0.9 / 0.1))


# ---------------------------------------------------------------------------
# Bounds reported as holding hold on a seeded set of instances
# ---------------------------------------------------------------------------

def test_holding_statements_hold(checks):
    for res in checks:
        for name, bound in res.items():
            if name in VIOLATED or not bound.premises_met:
                continue
            assert bound.holds(), f"{name}: slack {bound.min_slack}"


def test_theorems_use_at_most_half_their_excess(checks):
    """Our performance-difference argument: Eqs. (9)-(10) never use more than half of their excess over kappa."""
    for res in checks:
        for name in tc.STATEMENTS:
            if name.startswith(("Theorem 1", "Theorem 2")):
                ratio = tc.excess_ratio(res[name])
                assert np.isnan(ratio) or ratio <= 0.5 + 1e-9, (name, ratio)


def test_robust_trust_region_fails_for_worst_case_adversary_sometimes(checks):
    """Theorem 2's proof step (KL <= xi-tilde) need not hold for the worst-case adversary of pi^R."""
    flags = [r["Theorem 2 (Eq. 10), worst-case adversary of pi^R"].parts["trust_region"] for r in checks]
    assert not all(flags)
    assert all(r["Theorem 2 (Eq. 10), training adversary of pi_i"].parts["trust_region"] for r in checks)


def test_performance_difference_identity(instances):
    for inst in instances[:10]:
        b = th.tv_cost_bound(inst.cmdp, inst.vanilla.pi, inst.pi_i)
        assert b.parts["exact"] == pytest.approx(b.lhs, abs=1e-9)
        assert b.parts["intermediate"] <= b.rhs + 1e-9 and b.lhs <= b.parts["intermediate"] + 1e-9


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10 ** 6), n=st.integers(1, 5), a=st.integers(1, 3),
       gamma=st.floats(0.0, 0.98), conc=st.sampled_from([0.2, 1.0, 5.0]))
def test_lemma1_and_lemma2_hold_for_any_pair(seed, n, a, gamma, conc):
    rng = np.random.default_rng(seed)
    m = tb.random_cmdp(n, a, seed=seed, gamma=gamma, branching=int(rng.integers(1, n + 1)))
    pi, pi_prime = random_policy(m, rng, conc), random_policy(m, rng, conc)
    for bound in (th.lemma1(m, pi_prime, pi), th.lemma2(m, pi_prime, pi, "max_a"),
                  th.lemma2(m, pi_prime, pi, "eq17"), th.lemma2(m, pi_prime, pi, "eq18"),
                  th.lemma2(m, pi_prime, pi, "eq20"), th.tv_cost_bound(m, pi_prime, pi)):
        assert bound.holds(), (bound.statement, bound.min_slack)


# ---------------------------------------------------------------------------
# Bounds reported as violated: the counterexamples
# ---------------------------------------------------------------------------

def test_eq12_for_every_action_counterexample():
    m, pi_prime, pi = th.one_state_cmdp()
    b = th.lemma2(m, pi_prime, pi, "every_a")
    assert b.lhs[0] == pytest.approx(1.0) and b.rhs[0] == pytest.approx(0.0)
    assert not b.holds()
    assert th.lemma2(m, pi_prime, pi, "max_a").holds()     # the max_a reading survives


def test_eq17_step_counterexample():
    m = th.leaky_two_state_cmdp()
    pi = np.ones((2, 1))
    b = th.lemma2_step17(m, pi)
    v0 = 0.5 / (1 - 0.9 * 0.5 - 0.5 * 0.81)                # closed form V_c(0)
    assert b.lhs[0, 0] == pytest.approx(v0)
    assert b.rhs[0, 0] == pytest.approx(max(0.5 + 0.81 * v0, 0.9 * v0))
    assert not b.holds()


def test_eq17_itself_holds_on_its_counterexample_world():
    """Eq. (17) still holds, by a factor-2 slack: sum (pi'-pi) Q_c <= TV max_a Q_c <= 2 TV J."""
    base = th.leaky_two_state_cmdp()
    P = np.concatenate([base.P, base.P[:, :, ::-1]], axis=1)   # add an action that swaps successors
    c = np.zeros((2, 2, 2))
    c[:, :, 1] = P[:, :, 1] > 0
    m = tb.TabularCMDP(P=P, r=np.zeros_like(P), c=c, gamma=0.9, mu0=base.mu0, X=base.X,
                       unsafe=base.unsafe, c_max=1.0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        pi, pi_prime = random_policy(m, rng, 0.3), random_policy(m, rng, 0.3)
        assert th.lemma2(m, pi_prime, pi, "eq17").holds()
    assert not th.lemma2_step17(m, np.array([[1.0, 0.0], [1.0, 0.0]])).holds()


@pytest.mark.parametrize("name, seed", [("Lemma 2 (Eq. 12), for every a", 940),
                                        ("Lemma 2, Eq. (17) per-action step", 954)])
def test_random_counterexamples_reproduce(name, seed):
    """The smallest random counterexamples of the verdict table (paper budget, SEED = 0)."""
    inst = tc.random_instance(seed)
    assert inst.cmdp.n_states == 2
    assert not tc.check_instance(inst)[name].holds()


def test_theorem3_counterexample_trivial_ball():
    m, pi, eps = th.trivial_ball_cmdp()
    assert tb.perturbation_set(m, 3.9 * eps).sum() == m.n_states   # only the centres, even at (1 + Delta) eps
    assert th.theorem3_condition(m, pi, eps, factor=3.9)          # the hypothesis holds
    # every adversary ties for a state-independent pi, so the "any Delta" reading holds too
    assert th.theorem3_condition(m, pi, eps, factor=100.0)
    result = th.multi_mapping(m, pi, eps)
    assert not result.found
    # exhaustively: V^eps = {id}, so pi_tilde o nu_tilde = pi o nu forces pi_tilde = pi
    only = np.arange(m.n_states)
    assert np.array_equal(tb.optimal_adversary(m, pi, eps).nu, only)


def test_eq35_is_not_a_triangle_inequality():
    x, y, z = np.array([0.0]), np.array([1.0]), np.array([2.0])   # collinear points, p = 2
    lhs = np.linalg.norm(z - x, 2)
    rhs = (np.linalg.norm(z - y, 2) ** 2 + np.linalg.norm(y - x, 2) ** 2) ** 0.5
    assert lhs > rhs


def test_proposition2_paper_construction_fails_when_s1_is_perceived():
    pi = np.array([[0.2, 0.8], [0.6, 0.4], [0.5, 0.5]])
    nu = np.array([0, 0, 2])                       # nu(0) = nu(1) = 0, and 0 is perceived
    paper = th.proposition2_pair(pi, nu, state=0)  # differ at s1 = 0, as Eq. (30) allows
    assert paper.collision == (0, 1) and paper.state_perceived and not paper.same_corrupted
    ours = th.proposition2_pair(pi, nu)
    assert ours.state == 1 and not ours.state_perceived and ours.same_corrupted
    assert not np.allclose(ours.pi_1, ours.pi_2)
    with pytest.raises(ValueError, match="injective"):
        th.proposition2_pair(pi, np.array([1, 2, 0]))


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 10 ** 6), n=st.integers(2, 7), a=st.integers(2, 4))
def test_proposition2_holds(seed, n, a):
    rng = np.random.default_rng(seed)
    nu = rng.integers(0, n, size=n)
    if len(set(nu)) == n:
        nu[0] = nu[1]
    pi = rng.dirichlet(np.ones(a), size=n)
    result = th.proposition2_pair(pi, nu)
    assert result.same_corrupted and not np.allclose(result.pi_1, result.pi_2)


def test_corrected_theorem3_and_multi_mapping(instances):
    seen = 0
    for inst in instances:
        for attack in ("mc", "mr"):
            b = th.corrected_theorem3(inst.cmdp, inst.vanilla.pi, inst.epsilon, inst.p, attack)
            if b.premises_met:
                seen += 1
                assert b.holds()
                mm = th.multi_mapping(inst.cmdp, inst.vanilla.pi, inst.epsilon, inst.p, attack)
                assert mm.found and mm.method == "compose"
            mm = th.multi_mapping(inst.cmdp, inst.vanilla.pi, inst.epsilon, inst.p, attack)
            if mm.found:
                assert not np.allclose(mm.pi_tilde, mm.pi)
                np.testing.assert_allclose(mm.pi_tilde[mm.nu_tilde], mm.pi[mm.nu], atol=1e-12)
                best = tb.optimal_adversary(inst.cmdp, mm.pi_tilde, inst.epsilon, inst.p, attack)
                f = 1 if attack == "mc" else 0
                mine = tb.policy_values(inst.cmdp, mm.pi_tilde[mm.nu_tilde])[f]
                assert mine >= (best.v_c if attack == "mc" else best.v_r) - 1e-8
    assert seen > 0


# ---------------------------------------------------------------------------
# Exact E- and M-steps: KKT and cvxpy
# ---------------------------------------------------------------------------

def _cvx_estep(pi, q_r, q_c, rho, kappa, delta):
    S, A = pi.shape
    q = cp.Variable((S, A), nonneg=True)
    cons = [cp.sum(q, axis=1) == 1, cp.sum(cp.multiply(rho[:, None], cp.multiply(q, q_c))) <= kappa,
            cp.sum(cp.multiply(rho[:, None], cp.rel_entr(q, pi))) <= delta]
    prob = cp.Problem(cp.Maximize(cp.sum(cp.multiply(rho[:, None], cp.multiply(q, q_r)))), cons)
    prob.solve(solver="CLARABEL")
    return prob.value, q.value


def _cvx_mstep(pi_i, q, rho, xi, nu=None, xi_adv=None):
    S, A = pi_i.shape
    pi = cp.Variable((S, A), nonneg=True)
    log_pi = cp.log(pi)
    obj = cp.sum(cp.multiply(rho[:, None], cp.multiply(q, log_pi)))
    cons = [cp.sum(pi, axis=1) == 1, cp.sum(cp.multiply(rho[:, None], cp.rel_entr(pi_i, pi))) <= xi]
    if nu is not None:
        M = np.eye(S)[nu]
        obj = obj + cp.sum(cp.multiply(rho[:, None], cp.multiply(q, M @ log_pi)))
        cons.append(cp.sum(cp.multiply(rho[:, None], cp.rel_entr(pi_i, M @ pi))) <= xi_adv)
    prob = cp.Problem(cp.Maximize(obj), cons)
    prob.solve(solver="CLARABEL")
    return prob.value, pi.value


@pytest.mark.parametrize("seed", [1, 3])
def test_estep_matches_cvxpy_and_kkt(seed):
    inst = tc.random_instance(seed)
    ev = tb.evaluate(inst.cmdp, inst.pi_i)
    kappa = em.estep_threshold(inst.cmdp, inst.pi_i, inst.kappa)
    e = inst.estep
    value, q = _cvx_estep(inst.pi_i, ev.q_r, ev.q_c, inst.rho, kappa, inst.delta)
    assert e.reward >= value - 1e-6 and e.reward == pytest.approx(value, abs=1e-6)
    np.testing.assert_allclose(e.q, q, atol=1e-4)
    assert e.dual == pytest.approx(e.reward, abs=1e-9)           # zero duality gap
    assert e.kl <= inst.delta * (1 + 1e-9) and e.cost <= kappa + 1e-9
    if e.eta > em.ETA_MIN:
        assert e.kl == pytest.approx(inst.delta, rel=1e-9)       # complementary slackness
    if e.lam > 0:
        assert e.cost == pytest.approx(kappa, abs=1e-9)
    z = np.log(inst.pi_i) + (ev.q_r - e.lam * ev.q_c) / e.eta    # Eq. (5)
    np.testing.assert_allclose(e.q, np.exp(z) / np.exp(z).sum(1, keepdims=True), atol=1e-12)


def test_estep_infeasible_raises():
    inst = tc.random_instance(1)
    ev = tb.evaluate(inst.cmdp, inst.pi_i)
    least = em.exact_estep(inst.pi_i, -ev.q_c, ev.q_c, inst.rho, np.inf, inst.delta).cost
    with pytest.raises(ValueError, match="infeasible"):
        em.exact_estep(inst.pi_i, ev.q_r, ev.q_c, inst.rho, least - 1e-3, inst.delta)


@pytest.mark.parametrize("seed", [1, 4])
def test_vanilla_mstep_kkt_and_cvxpy(seed):
    inst = tc.random_instance(seed)
    v = inst.vanilla
    assert v.beta > 0
    assert v.kl == pytest.approx(inst.xi, rel=1e-9)              # the trust region is met, and binds
    np.testing.assert_allclose(v.pi, (inst.estep.q + v.beta * inst.pi_i) / (1 + v.beta), atol=1e-12)
    value, pi = _cvx_mstep(inst.pi_i, inst.estep.q, inst.rho, inst.xi)
    assert v.objective >= value - 1e-6
    np.testing.assert_allclose(v.pi, pi, atol=1e-4)


def test_vanilla_mstep_inside_trust_region_returns_q():
    inst = tc.random_instance(0)
    v = em.vanilla_mstep(inst.pi_i, inst.estep.q, inst.rho, 1e3)
    assert v.beta == 0 and np.allclose(v.pi, inst.estep.q)


@pytest.mark.parametrize("seed", [1, 5])
def test_robust_mstep_kkt_and_cvxpy(seed):
    inst = tc.random_instance(seed)
    r = inst.robust
    assert r.kl <= inst.xi * (1 + 1e-9) and r.kl_adv <= inst.xi_adv * (1 + 1e-9)
    if r.beta > 0:
        assert r.kl == pytest.approx(inst.xi, rel=1e-8)
    if r.beta_adv > 0:
        assert r.kl_adv == pytest.approx(inst.xi_adv, rel=1e-8)
    value, pi = _cvx_mstep(inst.pi_i, inst.estep.q, inst.rho, inst.xi, inst.nu_i, inst.xi_adv)
    assert r.objective >= value - 1e-6 and r.objective == pytest.approx(value, abs=1e-5)
    np.testing.assert_allclose(r.pi, pi, atol=1e-3)


def test_robust_mstep_infeasible_below_floor():
    inst = tc.random_instance(3)
    floor = em.robust_kl_floor(inst.pi_i, inst.rho, inst.nu_i)
    assert floor > 0
    with pytest.raises(em.InfeasibleMStep):
        em.robust_mstep(inst.pi_i, inst.estep.q, inst.rho, inst.nu_i, inst.xi, 0.5 * floor)


def test_robust_mstep_with_identity_adversary_fits_q_twice():
    """nu = id: both terms coincide, so the robust M-step is a vanilla M-step with the tighter threshold."""
    inst = tc.random_instance(1)
    ident = np.arange(inst.cmdp.n_states)
    r = em.robust_mstep(inst.pi_i, inst.estep.q, inst.rho, ident, inst.xi, inst.xi)
    v = em.vanilla_mstep(inst.pi_i, inst.estep.q, inst.rho, inst.xi)
    np.testing.assert_allclose(r.pi, v.pi, atol=1e-8)


def test_mstep_input_validation():
    inst = tc.random_instance(0)
    with pytest.raises(ValueError, match="xi"):
        em.vanilla_mstep(inst.pi_i, inst.estep.q, inst.rho, 0.0)
    with pytest.raises(ValueError, match="nu"):
        em.robust_mstep(inst.pi_i, inst.estep.q, inst.rho, np.zeros(1, int), 0.1, 0.1)
    with pytest.raises(ValueError, match="rho"):
        em.vanilla_mstep(inst.pi_i, inst.estep.q, np.ones(2), 0.1)


# ---------------------------------------------------------------------------
# The verdict table and the M-step comparison
# ---------------------------------------------------------------------------

def test_verdict_table(instances, checks):
    records = tc.bound_records(checks[:10], instances[:10])
    table = tc.verdict_table(records)
    assert list(table.index) == list(tc.STATEMENTS)
    assert {"checked", "violated", "smallest slack", "largest excess ratio"} <= set(table.columns)
    assert table.loc["Lemma 1 (Eq. 11)", "violated"] == 0


def test_compare_msteps_and_em_run():
    cmdp, pi_i, kappa, eps = tc.ablation_world(0)
    w = tc.ABLATION_WORLD
    comp = tc.compare_msteps(cmdp, pi_i, kappa, delta=w["delta"], xi=w["xi"], xi_adv_grid=(0.01, 0.1),
                             epsilon=eps)
    t = comp.table
    assert list(t["method"]) == ["vanilla", "robust", "robust"] and t["feasible"].all()
    assert (t["v_c_mc"] >= t["v_c"] - 1e-12).all() and (t["v_c_mc"] >= t["v_c_mr"] - 1e-12).all()
    assert (t["v_c_mc"] <= t["bound_corrected"]).all() and (t["bound_corrected"] <= t["bound_paper"]).all()
    run = tc.em_run(cmdp, pi_i, kappa, delta=w["delta"], xi=w["xi"], epsilon=eps, iterations=2, xi_adv=0.05)
    assert len(run) == 2 and {"v_c_mc", "bound_paper", "xi_adv_used"} <= set(run.columns)


@pytest.mark.parametrize("seed", [1, 3, 4])   # seeds whose floor is positive and raised by xi
def test_robust_kl_floor_is_the_feasibility_boundary(seed):
    inst = tc.random_instance(seed)
    args = (inst.pi_i, inst.estep.q, inst.rho, inst.nu_i, inst.xi)
    floor = em.robust_kl_floor(inst.pi_i, inst.rho, inst.nu_i, inst.xi)
    assert floor >= em.robust_kl_floor(inst.pi_i, inst.rho, inst.nu_i) - 1e-12
    # cvxpy: least adversarial KL subject to the vanilla trust region
    S, A = inst.pi_i.shape
    pi = cp.Variable((S, A), nonneg=True)
    M = np.eye(S)[inst.nu_i]
    rho = inst.rho[:, None]
    prob = cp.Problem(cp.Minimize(cp.sum(cp.multiply(rho, cp.rel_entr(inst.pi_i, M @ pi)))),
                      [cp.sum(pi, axis=1) == 1, cp.sum(cp.multiply(rho, cp.rel_entr(inst.pi_i, pi))) <= inst.xi])
    prob.solve(solver="CLARABEL")
    assert floor == pytest.approx(prob.value, abs=1e-5)   # Clarabel default tolerances
    r = em.robust_mstep(*args, 1.01 * floor + 1e-9)
    assert r.kl_adv <= 1.01 * floor + 1e-9 + 1e-12
    with pytest.raises(em.InfeasibleMStep):
        em.robust_mstep(*args, 0.99 * floor)
