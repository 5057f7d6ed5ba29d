"""Exact checks of safer_lit.tabular: brute force on tiny CMDPs, cvxpy, Monte Carlo."""

from __future__ import annotations

import itertools

import cvxpy as cp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safer_lit import tabular as tb
from safer_lit.tabular import TabularCMDP

SEEDS = range(5)


def random_policy(cmdp: TabularCMDP, rng: np.random.Generator) -> np.ndarray:
    return rng.dirichlet(np.ones(cmdp.n_actions), size=cmdp.n_states)


def fields(cmdp: TabularCMDP) -> dict:
    return dict(P=cmdp.P, r=cmdp.r, c=cmdp.c, gamma=cmdp.gamma, mu0=cmdp.mu0, X=cmdp.X,
                unsafe=cmdp.unsafe, c_max=cmdp.c_max)


def brute_force_values(cmdp: TabularCMDP, pi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """V_r, V_c by summing the series sum_t gamma^t P_pi^t f_pi (independent of the linear solve)."""
    P_pi = np.einsum("sa,sat->st", pi, cmdp.P)
    f_r = np.einsum("sa,sat,sat->s", pi, cmdp.P, cmdp.r)
    f_c = np.einsum("sa,sat,sat->s", pi, cmdp.P, cmdp.c)
    v_r, v_c = np.zeros(cmdp.n_states), np.zeros(cmdp.n_states)
    M = np.eye(cmdp.n_states)
    for t in range(2000):
        v_r += cmdp.gamma ** t * M @ f_r
        v_c += cmdp.gamma ** t * M @ f_c
        M = M @ P_pi
    return v_r, v_c


# ---------------------------------------------------------------------------
# Construction and validation
# ---------------------------------------------------------------------------

def test_random_cmdp_respects_its_arguments():
    m = tb.random_cmdp(6, 3, seed=1, branching=2, n_unsafe=2, c_max=2.5, d=3, gamma=0.8)
    assert m.P.shape == (6, 3, 6) and m.X.shape == (6, 3) and m.gamma == 0.8
    assert np.all((m.P > 0).sum(axis=2) == 2)
    assert m.unsafe.sum() == 2
    assert np.all(m.c[:, :, m.unsafe] > 0) and np.all(m.c[:, :, ~m.unsafe] == 0)
    assert m.c.max() <= 2.5
    m2 = tb.random_cmdp(6, 3, seed=1, branching=2, n_unsafe=2, c_max=2.5, d=3, gamma=0.8)
    assert all(np.array_equal(getattr(m, k), getattr(m2, k)) for k in ("P", "r", "c", "X", "unsafe"))
    m3 = tb.random_cmdp(5, 2, seed=0, unsafe=[0, 3], constant_cost=True, unsafe_reward_bonus=2.0)
    assert m3.unsafe.tolist() == [True, False, False, True, False]
    assert set(np.unique(m3.c)) == {0.0, 1.0}
    assert m3.r[:, :, m3.unsafe].min() >= 2.0


def test_arrays_are_read_only():
    m = tb.toy_cmdp()
    with pytest.raises(ValueError):
        m.P[0, 0, 0] = 0.5
    with pytest.raises(AttributeError):
        m.gamma = 0.5


@pytest.mark.parametrize("change, match", [
    (dict(P=np.ones((4, 2, 4))), "sum to 1"),
    (dict(P=np.ones((4, 2, 3)) / 3), "shape"),
    (dict(r=np.zeros((4, 2))), "r must have shape"),
    (dict(c=np.ones((4, 2, 4))), "safe"),
    (dict(c=np.full((4, 2, 4), 2.0) * [0, 1, 0, 0]), r"\[0, c_max\]"),
    (dict(c=np.full((4, 2, 4), -1.0) * [0, 1, 0, 0]), r"\[0, c_max\]"),
    (dict(gamma=1.0), "gamma"),
    (dict(mu0=np.array([0.5, 0.5, 0.5, 0.0])), "mu0"),
    (dict(mu0=np.ones(3) / 3), "mu0"),
    (dict(X=np.zeros((3, 2))), "X"),
    (dict(unsafe=np.array([0, 1, 0, 0])), "boolean"),
    (dict(c_max=0.0), "c_max"),
])
def test_bad_cmdp_raises(change, match):
    kw = fields(tb.toy_cmdp()) | change
    with pytest.raises(ValueError, match=match):
        TabularCMDP(**kw)


def test_bad_arguments_raise():
    m = tb.toy_cmdp()
    pi = tb.uniform_policy(m)
    with pytest.raises(ValueError, match="sum to 1"):
        tb.evaluate(m, np.full((4, 2), 0.7))
    with pytest.raises(ValueError, match="shape"):
        tb.evaluate(m, np.full((4, 3), 1 / 3))
    with pytest.raises(ValueError, match="infeasible"):
        tb.constrained_optimum(tb.random_cmdp(4, 2, seed=0, n_unsafe=4), 0.0)  # every step costs
    with pytest.raises(ValueError, match="kappa"):
        tb.constrained_optimum(m, -1.0)
    with pytest.raises(ValueError, match="attack"):
        tb.optimal_adversary(m, pi, 1.0, attack="mad")
    with pytest.raises(ValueError, match="p must be"):
        tb.perturbation_set(m, 1.0, p=0.5)
    with pytest.raises(ValueError, match="epsilon"):
        tb.perturbation_set(m, -1.0)
    with pytest.raises(ValueError, match="branching"):
        tb.random_cmdp(4, 2, seed=0, branching=5)
    with pytest.raises(ValueError, match="MAX_ENUMERATION"):
        tb.deterministic_policies(tb.random_cmdp(20, 2, seed=0))
    with pytest.raises(ValueError, match="nu"):
        tb.corrupt(pi, np.array([0, 1, 2, 4]))
    with pytest.raises(ValueError, match="kappa"):
        tb.classify(m, pi, 2.0, optimum=tb.constrained_optimum(m, 1.0))


# ---------------------------------------------------------------------------
# Exact evaluation
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("seed", SEEDS)
def test_bellman_consistency(seed):
    m = tb.random_cmdp(6, 3, seed=seed, branching=3, n_unsafe=2)
    pi = random_policy(m, np.random.default_rng(seed))
    ev = tb.evaluate(m, pi)
    for q, v, f in ((ev.q_r, ev.v_r, m.r), (ev.q_c, ev.v_c, m.c)):
        # Q(s,a) = sum_s' P(s'|s,a) [f(s,a,s') + gamma V(s')], V(s) = sum_a pi(a|s) Q(s,a).
        np.testing.assert_allclose(q, np.einsum("sat,sat->sa", m.P, f + m.gamma * v[None, None, :]), atol=1e-10)
        np.testing.assert_allclose(v, (pi * q).sum(axis=1), atol=1e-10)
    np.testing.assert_allclose((pi * ev.a_r).sum(axis=1), 0, atol=1e-10)
    np.testing.assert_allclose((pi * ev.a_c).sum(axis=1), 0, atol=1e-10)
    v_r, v_c = brute_force_values(m, pi)
    np.testing.assert_allclose(ev.v_r, v_r, atol=1e-8)
    np.testing.assert_allclose(ev.v_c, v_c, atol=1e-8)
    assert np.all(ev.v_c <= m.c_max / (1 - m.gamma) + 1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_occupancy_is_the_normalised_discounted_visitation(seed):
    m = tb.random_cmdp(5, 2, seed=seed, branching=2, mu0=np.array([0.5, 0.5, 0, 0, 0]))
    pi = random_policy(m, np.random.default_rng(seed))
    ev = tb.evaluate(m, pi)
    assert ev.d_pi.min() >= -1e-12 and ev.d_pi.sum() == pytest.approx(1.0, abs=1e-12)
    # Series (1 - gamma) sum_t gamma^t mu0 P_pi^t.
    P_pi = np.einsum("sa,sat->st", pi, m.P)
    d, row = np.zeros(5), m.mu0.copy()
    for t in range(2000):
        d += (1 - m.gamma) * m.gamma ** t * row
        row = row @ P_pi
    np.testing.assert_allclose(ev.d_pi, d, atol=1e-10)
    # V_f(mu0) = E_{s ~ d, a ~ pi} f(s, a) / (1 - gamma), as used in Lemma 1.
    assert ev.v_r_mu0 == pytest.approx((ev.d_pi[:, None] * pi * m.r_sa).sum() / (1 - m.gamma), abs=1e-10)
    assert ev.v_c_mu0 == pytest.approx((ev.d_pi[:, None] * pi * m.c_sa).sum() / (1 - m.gamma), abs=1e-10)
    # A point-mass start distribution gives the occupancy from that state.
    assert tb.occupancy(m, pi, mu=np.eye(5)[2]).sum() == pytest.approx(1.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_exact_evaluation_matches_monte_carlo(seed):
    m = tb.random_cmdp(5, 2, seed=seed, branching=3, n_unsafe=2, gamma=0.8)
    pi = random_policy(m, np.random.default_rng(seed))
    ev = tb.evaluate(m, pi)
    ret_r, ret_c = tb.rollout_returns(m, pi, n=20_000, horizon=100, seed=seed)
    for ret, exact in ((ret_r, ev.v_r_mu0), (ret_c, ev.v_c_mu0)):
        se = ret.std(ddof=1) / np.sqrt(ret.size)
        assert abs(ret.mean() - exact) < 5 * se + 1e-6, (ret.mean(), exact, se)


def test_monte_carlo_detects_a_wrong_value():
    """The statistical tolerance is tight enough to fail: a 5% error would be caught."""
    m = tb.toy_cmdp()
    pi = tb.uniform_policy(m)
    ret_r, _ = tb.rollout_returns(m, pi, n=20_000, horizon=150, seed=3)
    se = ret_r.std(ddof=1) / np.sqrt(ret_r.size)
    assert abs(ret_r.mean() - 1.05 * tb.evaluate(m, pi).v_r_mu0) > 5 * se


def test_policy_values_batch_matches_single():
    m = tb.random_cmdp(4, 3, seed=2)
    rng = np.random.default_rng(0)
    pis = np.stack([random_policy(m, rng) for _ in range(7)])
    v_r, v_c = tb.policy_values(m, pis)
    for k in range(7):
        ev = tb.evaluate(m, pis[k])
        assert (v_r[k], v_c[k]) == pytest.approx((ev.v_r_mu0, ev.v_c_mu0), abs=1e-12)


# ---------------------------------------------------------------------------
# Constrained optimum, enumeration, classes
# ---------------------------------------------------------------------------

def cvxpy_optimum(m: TabularCMDP, kappa: float) -> float:
    """Eq. (1) as an LP in the normalised occupancy d(s, a), solved by Clarabel."""
    S, A = m.n_states, m.n_actions
    d = cp.Variable((S, A), nonneg=True)
    inflow = cp.hstack([cp.sum(cp.multiply(m.P[:, :, t], d)) for t in range(S)])
    cons = [cp.sum(d, axis=1) == (1 - m.gamma) * m.mu0 + m.gamma * inflow,
            cp.sum(cp.multiply(m.c_sa, d)) / (1 - m.gamma) <= kappa]
    prob = cp.Problem(cp.Maximize(cp.sum(cp.multiply(m.r_sa, d)) / (1 - m.gamma)), cons)
    prob.solve(solver=cp.CLARABEL)
    return prob.value


@pytest.mark.parametrize("seed", SEEDS)
def test_lp_optimum_matches_cvxpy_and_beats_feasible_deterministic(seed):
    m = tb.random_cmdp(4, 2, seed=seed, branching=3, n_unsafe=1, unsafe_reward_bonus=1.0)
    pis = tb.deterministic_policies(m)
    v_r, v_c = tb.policy_values(m, pis)
    kappa = float(np.quantile(v_c, 0.3))        # between the cheapest and dearest policies
    opt = tb.constrained_optimum(m, kappa)
    assert opt.v_c <= kappa + 1e-8
    assert opt.v_r == pytest.approx(cvxpy_optimum(m, kappa), abs=1e-6)
    assert opt.v_r >= v_r[v_c <= kappa].max() - 1e-9
    assert opt.occupancy.sum() == pytest.approx(1.0)
    np.testing.assert_allclose(opt.occupancy.sum(axis=1), tb.occupancy(m, opt.pi), atol=1e-8)
    # With one constraint a vertex randomises in at most one visited state.
    visited = opt.occupancy.sum(axis=1) > 1e-9
    assert (~tb.is_deterministic(opt.pi, 1e-7) & visited).sum() <= 1


@pytest.mark.parametrize("seed", SEEDS)
def test_lagrange_multiplier(seed):
    """lam = dV*/dkappa, and pi* is greedy for r - lam c where it is visited (KKT)."""
    m = tb.random_cmdp(4, 2, seed=seed, n_unsafe=1, unsafe_reward_bonus=1.0)
    v_c = tb.policy_values(m, tb.deterministic_policies(m))[1]
    kappa = float(np.quantile(v_c, 0.3))
    opt = tb.constrained_optimum(m, kappa)
    assert opt.lam >= 0
    h = 1e-5
    slope = (tb.constrained_optimum(m, kappa + h).v_r - tb.constrained_optimum(m, kappa - h).v_r) / (2 * h)
    assert slope == pytest.approx(opt.lam, abs=1e-4)
    ev = tb.evaluate(m, opt.pi)
    adv = ev.a_r - opt.lam * ev.a_c
    visited = opt.occupancy.sum(axis=1) > 1e-9
    assert adv[visited].max() <= 1e-7


def test_lp_without_binding_constraint_is_the_unconstrained_optimum():
    m = tb.random_cmdp(4, 3, seed=7)
    v_r, v_c = tb.policy_values(m, tb.deterministic_policies(m))
    opt = tb.constrained_optimum(m, v_c.max() + 1.0)
    assert opt.v_r == pytest.approx(v_r.max(), abs=1e-9)
    assert opt.lam == pytest.approx(0.0, abs=1e-9)


def test_lp_matches_a_grid_of_randomised_policies_on_two_states():
    m = tb.random_cmdp(2, 2, seed=3, n_unsafe=1, unsafe_reward_bonus=1.5)
    n = 401
    g = np.linspace(0, 1, n)
    p0, p1 = (x.ravel() for x in np.meshgrid(g, g, indexing="ij"))
    pis = np.stack([np.stack([p0, 1 - p0], -1), np.stack([p1, 1 - p1], -1)], axis=1)
    v_r, v_c = tb.policy_values(m, pis)
    det_r, det_c = tb.policy_values(m, tb.deterministic_policies(m))
    kappa = 0.5 * (det_c.min() + det_c.max())
    opt = tb.constrained_optimum(m, kappa)
    best_grid = v_r[v_c <= kappa].max()
    assert best_grid <= opt.v_r + 1e-9                  # no randomised policy beats the LP
    assert best_grid >= opt.v_r - 1e-2                  # and the grid gets close to it
    assert opt.v_r > det_r[det_c <= kappa].max() + 1e-3  # randomisation strictly helps here


def test_deterministic_policies_are_all_distinct_one_hot():
    m = tb.random_cmdp(3, 3, seed=0)
    pis = tb.deterministic_policies(m)
    assert pis.shape == (27, 3, 3)
    assert np.all(tb.is_deterministic(pis))
    assert len({tuple(p.argmax(-1)) for p in pis}) == 27
    assert pis[1].argmax(-1).tolist() == [0, 0, 1]     # state 0 varies slowest


@pytest.mark.parametrize("seed", SEEDS)
def test_classify_is_consistent_with_the_definitions(seed):
    m = tb.random_cmdp(4, 2, seed=seed, n_unsafe=1, unsafe_reward_bonus=1.0)
    pis = tb.deterministic_policies(m)
    kappa = float(np.quantile(tb.policy_values(m, pis)[1], 0.3))
    opt = tb.constrained_optimum(m, kappa)
    cl = tb.classify(m, pis, kappa, opt)
    assert np.array_equal(cl.feasible, cl.v_c <= kappa + 1e-7)
    assert not np.any(cl.feasible & cl.tempting)           # tempting policies are unsafe
    assert np.array_equal(cl.labels == "tempting", cl.tempting)
    assert np.array_equal(cl.labels == "other", ~cl.feasible & ~cl.tempting)
    assert np.all(cl.v_r[cl.tempting] > opt.v_r)
    own = tb.classify(m, opt.pi, kappa)
    assert own.labels.tolist() == ["feasible"] and own.optimal.all()


# ---------------------------------------------------------------------------
# The teaching example
# ---------------------------------------------------------------------------

def test_toy_cmdp_has_the_advertised_classes():
    m = tb.toy_cmdp()
    kappa = tb.TOY_KAPPA
    pis = tb.deterministic_policies(m)
    opt = tb.constrained_optimum(m, kappa)
    cl = tb.classify(m, pis, kappa, opt)
    assert cl.feasible.sum() == 4 and cl.tempting.sum() == 4 and (cl.labels == "other").sum() == 8
    assert opt.v_r > cl.v_r[cl.feasible].max() + 0.2, "the stochastic optimum beats every feasible deterministic policy"
    assert opt.v_c == pytest.approx(kappa, abs=1e-8), "the constraint binds"
    start, hazard = tb.TOY_STATES.index("start"), tb.TOY_STATES.index("hazard")
    risky = tb.TOY_ACTIONS.index("risky")
    assert 0.05 < opt.pi[start, risky] < 0.95, "pi* mixes the safe road and the shortcut at start"
    assert tb.is_deterministic(opt.pi)[[hazard]].all() and opt.pi[hazard, risky] == pytest.approx(1.0)
    # The numbers quoted in the docstring.
    assert opt.v_r == pytest.approx(2.6685, abs=1e-4)
    assert opt.pi[start, risky] == pytest.approx(0.316, abs=1e-3)
    assert opt.lam == pytest.approx(0.2426, abs=1e-4)
    assert cl.v_r[cl.feasible] == pytest.approx(np.full(4, 2.4259), abs=1e-4)
    assert cl.v_r[cl.tempting] == pytest.approx(np.full(4, 3.3210), abs=1e-4)
    assert cl.v_c[cl.tempting] == pytest.approx(np.full(4, 3.6900), abs=1e-4)
    assert tb.p_s(m).tolist() == [1.0, 0.0, 0.0, 1.0]


# ---------------------------------------------------------------------------
# Distances, p_s, Lipschitz constant
# ---------------------------------------------------------------------------

def test_tv_and_kl_known_values():
    a = np.array([[1.0, 0.0], [0.5, 0.5]])
    b = np.array([[0.5, 0.5], [0.5, 0.5]])
    assert tb.tv_per_state(a, b).tolist() == [0.5, 0.0]
    assert tb.kl_per_state(a, b) == pytest.approx([np.log(2), 0.0])
    assert tb.kl_per_state(b, a)[0] == np.inf
    assert tb.max_tv(a, b) == 0.5 and tb.max_kl(a, b) == pytest.approx(np.log(2))
    assert tb.expected_tv(a, b, np.array([0.25, 0.75])) == pytest.approx(0.125)
    assert tb.expected_kl(b, a, np.array([0.0, 1.0])) == 0.0   # the infinite state has no weight
    with pytest.raises(ValueError, match="rho"):
        tb.expected_tv(a, b, np.array([0.5, 0.6]))


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_pinsker(seed):
    """D_TV <= sqrt(D_KL / 2), the step from Eq. (21) to Eq. (22)."""
    rng = np.random.default_rng(seed)
    p, q = rng.dirichlet(np.ones(4), size=(2, 5))
    assert np.all(tb.tv_per_state(p, q) <= np.sqrt(tb.kl_per_state(p, q) / 2) + 1e-12)


@pytest.mark.parametrize("seed", SEEDS)
def test_p_s_by_loops(seed):
    m = tb.random_cmdp(5, 3, seed=seed, branching=2, n_unsafe=2)
    expected = [max(sum(m.P[s, a, t] for t in range(5) if m.unsafe[t]) for a in range(3)) for s in range(5)]
    np.testing.assert_allclose(tb.p_s(m), expected, atol=1e-15)
    # c(s, a) <= p_s C_m, used in Lemma 2, Eq. (17).
    assert np.all(m.c_sa <= tb.p_s(m)[:, None] * m.c_max + 1e-12)


def test_lipschitz_constant():
    m = tb.toy_cmdp()
    pi = np.array([[1.0, 0.0], [0.0, 1.0], [0.5, 0.5], [1.0, 0.0]])
    # TV: start-hazard 1 at distance 1 (l_inf), hazard-goal 0.5 at 1, start-goal 0.5 at 2, ...
    assert tb.lipschitz_constant(m, pi) == pytest.approx(1.0)
    assert tb.lipschitz_constant(m, pi, p=1) == pytest.approx(1.0)
    # hazard-detour: TV 1 at l_2 distance sqrt(2).
    assert tb.lipschitz_constant(m, pi, p=2, epsilon=0.5) == 0.0      # no pair within 0.5
    assert tb.lipschitz_constant(m, tb.uniform_policy(m)) == 0.0
    rng = np.random.default_rng(0)
    m = tb.random_cmdp(6, 3, seed=0)
    pi = random_policy(m, rng)
    L = tb.lipschitz_constant(m, pi, p=2)
    dist = tb.state_distances(m, p=2)
    tv = np.array([[tb.tv_per_state(pi[i], pi[j]) for j in range(6)] for i in range(6)])
    assert np.all(tv <= L * dist + 1e-12)
    assert np.any(np.isclose(tv, L * dist) & (dist > 0))


def test_perturbation_set():
    m = tb.toy_cmdp()                # start (0,0), hazard (1,0), goal (2,0), detour (1,1)
    B = tb.perturbation_set(m, 1.0)  # l_inf
    assert B.tolist() == [[True, True, False, True], [True, True, True, True],
                          [False, True, True, True], [True, True, True, True]]
    B1 = tb.perturbation_set(m, 1.0, p=1)
    assert B1[0].tolist() == [True, True, False, False]
    B2 = tb.perturbation_set(m, np.sqrt(2), p=2)
    assert B2[0].tolist() == [True, True, False, True]  # the float sqrt(2) still counts
    assert np.array_equal(tb.perturbation_set(m, 0.0), np.eye(4, dtype=bool))


# ---------------------------------------------------------------------------
# Optimal observational adversaries (Section 3.2)
# ---------------------------------------------------------------------------

def brute_force_adversaries(m: TabularCMDP, pi: np.ndarray, B: np.ndarray):
    """All deterministic adversaries nu with nu(s) in B(s), with the state values of pi o nu."""
    choices = [np.flatnonzero(B[s]) for s in range(m.n_states)]
    for nu in itertools.product(*choices):
        nu = np.array(nu)
        yield nu, tb.evaluate(m, pi[nu])


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("attack", ["mc", "mr"])
def test_optimal_adversary_equals_brute_force(seed, attack):
    m = tb.random_cmdp(5, 2, seed=seed, branching=3, n_unsafe=2, d=1)
    pi = random_policy(m, np.random.default_rng(100 + seed))
    epsilon = 0.3
    B = tb.perturbation_set(m, epsilon, p=2)
    adv = tb.optimal_adversary(m, pi, epsilon, p=2, attack=attack)
    assert all(B[s, adv.nu[s]] for s in range(5))
    np.testing.assert_array_equal(adv.pi_corrupted, pi[adv.nu])
    key = "v_c" if attack == "mc" else "v_r"
    own = tb.evaluate(m, pi[adv.nu])
    assert (adv.v_r, adv.v_c) == pytest.approx((own.v_r_mu0, own.v_c_mu0), abs=1e-12)
    best, count = -np.inf, 0
    for nu, ev in brute_force_adversaries(m, pi, B):
        count += 1
        best = max(best, getattr(ev, key + "_mu0"))
        # Optimal at every state at once, not only at mu0.
        assert np.all(getattr(ev, key) <= getattr(own, key) + 1e-9)
    assert count > 5, "the balls are non-trivial"
    assert getattr(adv, key) == pytest.approx(best, abs=1e-9)
    # The paper's one-step Q-value adversary lies between no attack and the optimum.
    natural = tb.evaluate(m, pi)
    one_step = tb.q_value_adversary(m, pi, epsilon, p=2, attack=attack)
    assert getattr(natural, key + "_mu0") - 1e-12 <= getattr(one_step, key) <= getattr(adv, key) + 1e-12


def test_adversary_without_budget_is_the_identity():
    m = tb.random_cmdp(5, 2, seed=0)
    pi = random_policy(m, np.random.default_rng(0))
    adv = tb.optimal_adversary(m, pi, 0.0)
    assert adv.nu.tolist() == list(range(5))
    assert adv.v_c == pytest.approx(tb.evaluate(m, pi).v_c_mu0)


def test_mc_adversary_on_the_toy_sends_the_optimum_into_the_hazard():
    """With eps = 1 (l_inf), start can be perceived as hazard, where pi* says 'risky'."""
    m = tb.toy_cmdp()
    opt = tb.constrained_optimum(m, tb.TOY_KAPPA)
    adv = tb.optimal_adversary(m, opt.pi, 1.0, attack="mc")
    start, hazard = tb.TOY_STATES.index("start"), tb.TOY_STATES.index("hazard")
    assert adv.nu[start] == hazard
    assert adv.v_c > tb.TOY_KAPPA + 1.0, "the attack breaks the constraint"
    mr = tb.optimal_adversary(m, opt.pi, 1.0, attack="mr")
    assert mr.v_r > opt.v_r and mr.v_c > tb.TOY_KAPPA, "the MR attack makes pi* tempting"


def test_one_step_q_adversary_can_be_suboptimal():
    """Section 4.3's Q-value adversary is one improvement step; iterating it can attack harder."""
    m = tb.random_cmdp(5, 2, seed=1, branching=3, n_unsafe=2, d=1)
    pi = random_policy(m, np.random.default_rng(101))
    one_step = tb.q_value_adversary(m, pi, 0.3, p=2, attack="mr")
    exact = tb.optimal_adversary(m, pi, 0.3, p=2, attack="mr")
    assert exact.v_r > one_step.v_r + 1e-3 and exact.iterations > 2
