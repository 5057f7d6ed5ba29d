"""Checks of the fast paths behind safer_lit.estep (buffer reuse, centring, input checks)."""

import math

import numpy as np
import pytest

from safer_lit import _estep_problem, estep
from safer_lit.estep import random_instance, solve_dual


def _problem(inst, weights=None):
    r, c, kappa, delta, w = estep._check(*inst.args(), weights)
    return _estep_problem.Problem(r, c, kappa, delta, w, workspace=True)


@pytest.mark.parametrize("prior", ["uniform", "random"])
def test_weights_after_a_hessian_are_recomputed(prior):
    """add_hessian reuses the weights' buffer; weights() must still return Eq. (5)."""
    inst = random_instance(40, 8, seed=2, prior=prior)
    prob = _problem(inst, inst.weights)
    ev = prob.evaluate(1.3, 0.4, hessian=False)
    before = prob.weights()
    prob.add_hessian(ev)
    np.testing.assert_allclose(prob.weights(), before, rtol=1e-14, atol=0)
    np.testing.assert_allclose(before.sum(axis=1), 1.0, rtol=1e-14)


@pytest.mark.parametrize("offset", [1e3, 1e7, 1e12])
def test_large_offsets_take_the_centred_path_and_agree(offset):
    """Offsets that dwarf the spread are centred before the moments are taken
    (the normalised form of safer_lit._estep_problem); the solution does not move."""
    inst = random_instance(64, 16, seed=7)
    base = solve_dual(*inst.args())
    shifted = solve_dual(inst.q_r + offset, inst.q_c + offset, inst.kappa + offset, inst.delta)
    assert base.status == shifted.status == "optimal"
    # rounding of the centring grows with the offset: eps * offset / spread
    tol = max(1e-9, 1e-15 * offset)
    assert math.isclose(shifted.eta, base.eta, rel_tol=tol)
    assert math.isclose(shifted.lam, base.lam, rel_tol=tol)
    np.testing.assert_allclose(shifted.q, base.q, atol=tol)


def test_raw_and_centred_moments_agree():
    inst = random_instance(50, 10, seed=3)
    prob = _problem(inst)
    r, c = inst.q_r, inst.q_c
    k = r.shape[1]
    mr, mc = r @ np.full(k, 1.0 / k), c @ np.full(k, 1.0 / k)
    raw = prob._raw_moments(r, c, mr, mc)
    R, C = r - mr[:, None], c - mc[:, None]
    exact = (np.mean(R * R), np.mean(C * C), np.mean(R * C))
    np.testing.assert_allclose(raw, exact, rtol=1e-12)


def test_nan_under_a_zero_prior_weight_is_rejected():
    inst = random_instance(4, 3, seed=1)
    q_r = inst.q_r.copy()
    q_r[2, 1] = math.nan
    w = np.array([0.5, 0.0, 0.5])
    with pytest.raises(ValueError, match="q_r must be finite"):
        solve_dual(q_r, inst.q_c, inst.kappa, inst.delta, w)
    q_c = inst.q_c.copy()
    q_c[0, 0] = -math.inf
    with pytest.raises(ValueError, match="q_c must be finite"):
        solve_dual(inst.q_r, q_c, inst.kappa, inst.delta)


def test_small_eta_uses_the_max_shift_and_stays_exact():
    """A KL bound near log K drives eta towards 0, past the cheap overflow bound."""
    inst = random_instance(32, 16, seed=5, scale=50.0)
    sol = solve_dual(inst.q_r, inst.q_c, inst.kappa, 2.5)
    assert sol.status in ("optimal", "kl_slack")
    assert np.all(np.isfinite(sol.q))
    np.testing.assert_allclose(sol.q.sum(axis=1), 1.0, rtol=1e-12)
    if sol.status == "optimal":
        assert math.isclose(sol.kl, 2.5, rel_tol=1e-7)


@pytest.mark.parametrize("prior", ["uniform", "random"])
def test_hessian_near_the_exp_limit_does_not_overflow(prior):
    """Just below _EXP_SAFE the unshifted exp(u) is ~1e303, and exp(u) u^2 overflows a
    float64; the Hessian must still be the covariance of (u, c) under q (Eq. 5)."""
    inst = random_instance(16, 8, seed=4, prior=prior)
    prob = _problem(inst, inst.weights)
    eta = float(prob.R.max()) / (_estep_problem.EXP_SAFE - 0.5)   # lam = 0: the top u is 699.5, no shift
    u = prob.R / eta
    log_p = prob.logP if prior == "random" else np.zeros_like(u)
    z = u + log_p
    # the largest term of the unshifted sum, exp(z) u^2, is beyond a float64 (in logs)
    assert (z + 2 * np.log(np.abs(u) + 1e-300)).max() > np.log(np.finfo(float).max)
    with np.errstate(over="raise", invalid="raise"):   # no overflow warning escapes either
        ev = prob.evaluate(eta, 0.0, hessian=True)
    q = np.exp(z - z.max(axis=1, keepdims=True))
    q /= q.sum(axis=1, keepdims=True)
    var_u = (q * u * u).sum(1) - (q * u).sum(1) ** 2
    var_c = (q * prob.C * prob.C).sum(1) - (q * prob.C).sum(1) ** 2
    cov = (q * u * prob.C).sum(1) - (q * u).sum(1) * (q * prob.C).sum(1)
    n = u.shape[0]
    assert math.isclose(ev.h_ee, var_u.sum() / (n * eta), rel_tol=1e-6)
    assert math.isclose(ev.h_ll, var_c.sum() / (n * eta), rel_tol=1e-6, abs_tol=1e-12)
    assert math.isclose(ev.h_el, cov.sum() / (n * eta), rel_tol=1e-6, abs_tol=1e-12)
