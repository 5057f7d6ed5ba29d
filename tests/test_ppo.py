"""safer_lit.ppo and safer_lit.rollout: GAE, Eqs. (69)-(70), PID Lagrangian, target KL, SA-PPOL
regulariser, rollout buffer, update; and the on-policy actor and critics of safer_lit.networks."""

import copy
import io
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from safer_lit import presets
from safer_lit.networks import DiagonalGaussianActor, GaussianActor, ValueCritic, kl_full
from safer_lit.ppo import (PIDLagrangian, PPOConfig, approx_kl, cost_surrogate, kl_early_stop,
                           make_optimizers, ppo_surrogate, ppo_update, ppol_loss,
                           robustness_regulariser)
from safer_lit.rollout import (RolloutBuffer, act_and_values, gae, minibatch_indices,
                               normalize_advantages)

torch.set_num_threads(1)


# -- GAE -------------------------------------------------------------------------

def gae_reference(r, v, last, term, trunc, gamma, lam, tv):
    """A_t = sum_l (gamma lam)^l delta_{t+l} up to the end of t's episode segment: O(T^2) loops."""
    T, E = r.shape
    adv = np.zeros((T, E))
    for e in range(E):
        for t in range(T):
            total, weight = 0.0, 1.0
            for k in range(t, T):
                if term[k, e]:
                    v_next = 0.0
                elif trunc[k, e]:
                    v_next = tv[k, e]
                elif k == T - 1:
                    v_next = last[e]
                else:
                    v_next = v[k + 1, e]
                total += weight * (r[k, e] + gamma * v_next - v[k, e])
                if term[k, e] or trunc[k, e]:
                    break
                weight *= gamma * lam
            adv[t, e] = total
    return adv, adv + v


R3, V3 = [1.0, 2.0, 3.0], [0.5, 1.0, 1.5]
F3 = [False, False, False]


def test_gae_hand_computed_no_cut():
    # gamma = lam = 0.5: deltas 1.0, 1.75, 2.5; A2 = 2.5, A1 = 1.75 + .25 * 2.5, A0 = 1 + .25 * A1
    adv, ret = gae(R3, V3, 2.0, F3, F3, gamma=0.5, gae_lambda=0.5)
    np.testing.assert_allclose(adv, [1.59375, 2.375, 2.5])
    np.testing.assert_allclose(ret, np.array([1.59375, 2.375, 2.5]) + V3)


def test_gae_hand_computed_termination_does_not_bootstrap():
    # terminated at t=1: delta1 = 2 + 0 - 1 = 1 and the chain is cut; t=2 starts a new episode
    adv, _ = gae(R3, V3, 2.0, [False, True, False], F3, gamma=0.5, gae_lambda=0.5)
    np.testing.assert_allclose(adv, [1.25, 1.0, 2.5])


def test_gae_hand_computed_truncation_bootstraps_from_the_cut_state():
    # truncated at t=1 with V(s_T) = 4: delta1 = 2 + .5 * 4 - 1 = 3, chain cut
    tv = [np.nan, 4.0, np.nan]
    adv, _ = gae(R3, V3, 2.0, F3, [False, True, False], gamma=0.5, gae_lambda=0.5,
                 truncated_value=tv)
    np.testing.assert_allclose(adv, [1.75, 3.0, 2.5])
    # both flags set: termination wins (no bootstrap), as if only terminated
    adv_both, _ = gae(R3, V3, 2.0, [False, True, False], [False, True, False], gamma=0.5,
                      gae_lambda=0.5, truncated_value=tv)
    np.testing.assert_allclose(adv_both, [1.25, 1.0, 2.5])


def test_gae_last_value_is_ignored_after_a_cut():
    adv, _ = gae(R3, V3, np.nan, F3, [False, False, True], gamma=0.5, gae_lambda=0.5,
                 truncated_value=[0.0, 0.0, 2.0])
    np.testing.assert_allclose(adv, [1.59375, 2.375, 2.5])


@given(st.integers(1, 12), st.integers(1, 3), st.integers(0, 2**31 - 1),
       st.floats(0.0, 1.0), st.floats(0.0, 1.0))
def test_gae_matches_reference_loop(T, E, seed, gamma, lam):
    rng = np.random.default_rng(seed)
    r, v = rng.normal(size=(T, E)), rng.normal(size=(T, E))
    term, trunc = rng.random((T, E)) < 0.2, rng.random((T, E)) < 0.2
    tv, last = rng.normal(size=(T, E)), rng.normal(size=E)
    adv, ret = gae(r, v, last, term, trunc, gamma, lam, truncated_value=tv)
    ref_adv, ref_ret = gae_reference(r, v, last, term, trunc & ~term, gamma, lam, tv)
    np.testing.assert_allclose(adv, ref_adv, atol=1e-10)
    np.testing.assert_allclose(ret, ref_ret, atol=1e-10)
    if E == 1:                                          # the 1-D path agrees with the 2-D one
        adv1, _ = gae(r[:, 0], v[:, 0], last[0], term[:, 0], trunc[:, 0], gamma, lam,
                      truncated_value=tv[:, 0])
        np.testing.assert_allclose(adv1, adv[:, 0], atol=1e-12)


def test_gae_lambda_one_is_discounted_return_and_lambda_zero_is_td():
    rng = np.random.default_rng(0)
    T, gamma = 6, 0.9
    r, v, last = rng.normal(size=T), rng.normal(size=T), 1.7
    _, ret = gae(r, v, last, [False] * T, [False] * T, gamma, 1.0)
    mc = [sum(gamma ** (k - t) * r[k] for k in range(t, T)) + gamma ** (T - t) * last
          for t in range(T)]
    np.testing.assert_allclose(ret, mc)
    adv0, _ = gae(r, v, last, [False] * T, [False] * T, gamma, 0.0)
    np.testing.assert_allclose(adv0, r + gamma * np.append(v[1:], last) - v)


def test_gae_bad_input():
    with pytest.raises(ValueError, match="truncated_value"):
        gae(R3, V3, 0.0, F3, [True, False, False])
    with pytest.raises(ValueError, match="values must have shape"):
        gae(R3, V3[:2], 0.0, F3, F3)
    with pytest.raises(ValueError, match="gamma"):
        gae(R3, V3, 0.0, F3, F3, gamma=1.5)
    with pytest.raises(ValueError, match="finite"):
        gae(R3, V3, np.nan, F3, F3)                      # the last value is needed here
    with pytest.raises(ValueError, match="last_value"):
        gae(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), np.zeros((3, 2)), np.zeros((3, 2)))


# -- Eq. (69) and Eq. (70) --------------------------------------------------------------

def _grad_of(fn, logp_values, logp_old=0.0):
    logp = torch.tensor(logp_values, dtype=torch.float64, requires_grad=True)
    out = fn(logp, torch.full_like(logp, logp_old))
    out.sum().backward()
    return out.detach(), logp.grad


@pytest.mark.parametrize("ratio,adv,zero_grad", [
    (1.3, 1.0, True),      # above 1+eps with A > 0: clipped, no gradient
    (0.7, -1.0, True),     # below 1-eps with A < 0: clipped, no gradient
    (1.3, -1.0, False),    # above 1+eps with A < 0: the unclipped term is the min
    (0.7, 1.0, False),     # below 1-eps with A > 0: the unclipped term is the min
    (1.1, 1.0, False),     # inside the range
])
def test_ppo_clip_zero_gradient_exactly_on_the_favourable_side(ratio, adv, zero_grad):
    a = torch.tensor([adv], dtype=torch.float64)
    value, grad = _grad_of(lambda lp, lo: ppo_surrogate(lp, lo, a, 0.2), [math.log(ratio)])
    clipped = min(max(ratio, 0.8), 1.2)
    assert value.item() == pytest.approx(min(ratio * adv, clipped * adv))
    if zero_grad:
        assert grad.item() == 0.0
    else:
        assert grad.item() == pytest.approx(ratio * adv)      # d(r A)/d log r = r A


def test_ppol_loss_value_and_cost_gradient_is_nonzero():
    lam = 2.0
    logp = torch.tensor([0.1, -0.2, 0.05], dtype=torch.float64, requires_grad=True)
    logp_old = torch.zeros(3, dtype=torch.float64)
    adv_r = torch.zeros(3, dtype=torch.float64)
    adv_c = torch.tensor([1.0, -0.5, 2.0], dtype=torch.float64)
    loss, info = ppol_loss(logp, logp_old, adv_r, adv_c, lam, 0.2)
    ratio = logp.detach().exp()
    assert loss.item() == pytest.approx((lam * (ratio * adv_c).mean() / (1 + lam)).item())
    loss.backward()
    # the cost term alone drives the actor: d loss / d logp_i = lam/(1+lam) r_i A_c,i / N
    torch.testing.assert_close(logp.grad, lam / (1 + lam) * ratio * adv_c / 3)
    assert logp.grad.abs().min() > 0
    assert info["surrogate_r"] == 0.0 and info["clip_frac"] == pytest.approx(0.0)


def test_ppol_loss_without_multiplier_is_minus_eq69():
    logp = torch.tensor([0.3, -0.4])
    adv = torch.tensor([1.0, 1.0])
    loss, info = ppol_loss(logp, torch.zeros(2), adv, torch.tensor([5.0, 5.0]), 0.0, 0.2)
    assert loss.item() == pytest.approx(-ppo_surrogate(logp, torch.zeros(2), adv).mean().item())
    assert info["clip_frac"] == pytest.approx(1.0)


def test_clipped_cost_surrogate_is_pessimistic():
    adv_c = torch.tensor([1.0], dtype=torch.float64)
    # costly action already made rarer than 1 - eps: the clipped max is constant -> no gradient
    _, g = _grad_of(lambda lp, lo: cost_surrogate(lp, lo, adv_c, 0.2, "clipped"), [math.log(0.7)])
    assert g.item() == 0.0
    _, g = _grad_of(lambda lp, lo: cost_surrogate(lp, lo, adv_c, 0.2, "clipped"), [math.log(1.3)])
    assert g.item() == pytest.approx(1.3)
    _, g = _grad_of(lambda lp, lo: cost_surrogate(lp, lo, adv_c, 0.2, "ratio"), [math.log(0.7)])
    assert g.item() == pytest.approx(0.7)


def test_normalize_advantages():
    a = torch.tensor([1.0, 2.0, 6.0])
    assert normalize_advantages(a, "none") is a
    torch.testing.assert_close(normalize_advantages(a, "center"), a - 3.0)
    z = normalize_advantages(a, "standardize")
    assert abs(z.mean().item()) < 1e-6 and z.std(unbiased=False).item() == pytest.approx(1.0, abs=1e-6)
    with pytest.raises(ValueError, match="standardize"):
        normalize_advantages(a, "whiten")


# -- PID Lagrangian --------------------------------------------------------------------

def test_pid_constant_violation_grows_the_multiplier():
    pid = PIDLagrangian(cost_limit=5.0)
    lams = [pid.update(15.0) for _ in range(50)]
    assert all(b > a for a, b in zip(lams, lams[1:]))
    # e = 10 every epoch: lam_k = Kp e + Ki k e (D = 0 for a constant cost)
    assert lams[-1] == pytest.approx(0.1 * 10 + 0.003 * 50 * 10)


def test_pid_satisfied_constraint_drives_it_to_zero():
    pid = PIDLagrangian(cost_limit=5.0)
    for _ in range(20):
        pid.update(25.0)                                 # integral = 400
    assert pid.lam > 1.0
    lams = [pid.update([1.0, 2.0, 3.0]) for _ in range(200)]   # mean 2: e = -3
    assert all(b <= a for a, b in zip(lams, lams[1:]))
    assert lams[-1] == 0.0 and pid.integral == 0.0       # reaches exactly 0 (integral clamped)
    assert pid.update(2.0) == 0.0                        # and stays there while satisfied
    # the one-sided D term reacts to a rising cost even below the limit: Kd * (4.9 - 2)
    assert pid.update(4.9) == pytest.approx(0.001 * 2.9)


def test_pid_terms_separately():
    p = PIDLagrangian(5.0, kp=0.1, ki=0.0, kd=0.0)
    assert [p.update(c) for c in (8.0, 2.0, 7.0)] == pytest.approx([0.3, 0.0, 0.2])
    i = PIDLagrangian(5.0, kp=0.0, ki=0.5, kd=0.0)
    # I = max(0, I + e): 3, 0 (clamped: 3 - 4 = -1), 2
    assert [i.update(c) for c in (8.0, 1.0, 7.0)] == pytest.approx([1.5, 0.0, 1.0])
    d = PIDLagrangian(5.0, kp=0.0, ki=0.0, kd=1.0)
    # first update: no derivative; then only rises count
    assert [d.update(c) for c in (8.0, 10.0, 4.0, 6.0)] == pytest.approx([0.0, 2.0, 0.0, 2.0])


def test_pid_ema_smooths_the_p_term():
    pid = PIDLagrangian(0.0, kp=1.0, ki=0.0, kd=0.0, ema_p=0.5)
    assert [pid.update(c) for c in (4.0, 0.0, 0.0)] == pytest.approx([4.0, 2.0, 1.0])


def test_pid_state_roundtrip_weights_only():
    pid = PIDLagrangian(5.0, ema_d=0.3)
    for c in (9.0, 12.0, 3.0):
        pid.update(c)
    state = pid.state_dict()
    assert all(v is None or type(v) in (float, int) for v in state.values())
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    other = PIDLagrangian(5.0, ema_d=0.3)
    other.load_state_dict(torch.load(buf, weights_only=True))
    assert [other.update(c) for c in (20.0, 1.0)] == [pid.update(c) for c in (20.0, 1.0)]
    with pytest.raises(ValueError, match="integral"):
        other.load_state_dict({"lam": 0.0})


@pytest.mark.parametrize("kwargs", [dict(kp=-0.1), dict(ki=math.nan), dict(ema_p=1.0),
                                    dict(cost_limit=-1.0)])
def test_pid_bad_values(kwargs):
    kwargs = {"cost_limit": 5.0, **kwargs}
    with pytest.raises(ValueError):
        PIDLagrangian(**kwargs)
    with pytest.raises(ValueError, match="episode_costs"):
        PIDLagrangian(5.0).update([])


# -- target KL ----------------------------------------------------------------------------

def test_approx_kl_estimators():
    g = torch.Generator().manual_seed(0)
    logp_old = torch.randn(4000, generator=g, dtype=torch.float64)
    assert approx_kl(logp_old, logp_old).item() == 0.0
    # actions from N(0, 1) scored by N(0.1, 1): KL(old || new) = 0.005
    a = torch.randn(200_000, generator=g, dtype=torch.float64)
    lp_old, lp_new = -0.5 * a ** 2, -0.5 * (a - 0.1) ** 2
    for est in ("k1", "k3"):
        assert approx_kl(lp_old, lp_new, est).item() == pytest.approx(0.005, rel=0.1)
    assert approx_kl(lp_old[:300], lp_new[:300], "k3").item() >= 0.0


def test_kl_early_stop_threshold():
    assert not kl_early_stop(0.015, 0.01)               # exactly 1.5 x target: continue
    assert kl_early_stop(0.0151, 0.01)
    assert not kl_early_stop(10.0, None)
    assert kl_early_stop(0.03, 0.01, factor=2.0)
    with pytest.raises(ValueError, match="target_kl"):
        kl_early_stop(0.1, 0.0)


# -- SA-PPOL regulariser ----------------------------------------------------------------

@pytest.fixture(params=["diagonal", "cholesky"])
def actor(request):
    torch.manual_seed(0)
    if request.param == "diagonal":
        return DiagonalGaussianActor(3, 2, (16, 16))
    return GaussianActor(3, 2, (16, 16))


@pytest.mark.parametrize("kind", ["kl", "mse"])
def test_regulariser_is_zero_without_perturbation(actor, kind):
    obs = torch.randn(10, 3)
    assert robustness_regulariser(actor, obs, obs.clone(), kind).item() == pytest.approx(0.0, abs=1e-6)
    assert robustness_regulariser(actor, obs, obs + 0.5, kind).item() > 0


@pytest.mark.parametrize("pass_clean", [False, True])
@pytest.mark.parametrize("kind", ["kl", "mse"])
def test_regulariser_has_no_gradient_through_the_clean_path(actor, kind, pass_clean):
    obs = torch.randn(10, 3, requires_grad=True)
    obs_adv = (obs.detach() + 0.3 * torch.randn(10, 3)).requires_grad_(True)
    clean = actor.distribution(obs) if pass_clean else None     # as ppo_update passes it: with grad
    reg = robustness_regulariser(actor, obs, obs_adv, kind, clean=clean)
    reg.backward()
    assert obs.grad is None                              # nothing flows into the clean state
    assert obs_adv.grad is not None and obs_adv.grad.abs().sum() > 0
    grads = [p.grad.clone() for p in actor.parameters() if p.grad is not None]
    # the same parameter gradient as with the clean policy frozen in a copy of the actor
    frozen = copy.deepcopy(actor)
    actor.zero_grad()
    with torch.no_grad():
        p_clean = frozen.distribution(obs.detach())
    if kind == "kl":
        ref = kl_full(p_clean, actor.distribution(obs_adv.detach())).mean()
    else:
        ref = (p_clean.mean - actor.mean_action(obs_adv.detach())).square().sum(-1).mean()
    ref.backward()
    ref_grads = [p.grad for p in actor.parameters() if p.grad is not None]
    assert len(grads) == len(ref_grads)
    for a, b in zip(grads, ref_grads):
        torch.testing.assert_close(a, b)


def test_two_sided_regulariser_lets_gradient_into_the_clean_state(actor):
    obs = torch.randn(10, 3, requires_grad=True)
    reg = robustness_regulariser(actor, obs, obs.detach() + 0.3, "kl", stop_gradient=False)
    reg.backward()
    assert obs.grad is not None and obs.grad.abs().sum() > 0


def test_regulariser_kl_equals_weighted_mse_for_the_diagonal_actor():
    torch.manual_seed(1)
    actor = DiagonalGaussianActor(3, 2, (16, 16))
    obs = torch.randn(7, 3)
    obs_adv = obs + 0.2
    var = actor.log_std.detach().exp() ** 2
    dmu = actor.mean_action(obs) - actor.mean_action(obs_adv)
    expected = (0.5 * dmu ** 2 / var).sum(-1).mean()
    torch.testing.assert_close(robustness_regulariser(actor, obs, obs_adv, "kl").detach(),
                               expected.detach())


# -- actor and critic -------------------------------------------------------------------------

def test_diagonal_actor_log_prob_matches_torch_normal():
    torch.manual_seed(0)
    actor = DiagonalGaussianActor(4, 3, (8,))
    obs, a = torch.randn(5, 4), torch.randn(5, 3)
    dist = actor.distribution(obs)
    ref = torch.distributions.Normal(actor.mean_action(obs), actor.log_std.exp())
    torch.testing.assert_close(dist.log_prob(a), ref.log_prob(a).sum(-1))
    torch.testing.assert_close(dist.entropy(), ref.entropy().sum(-1))
    assert actor.act(np.zeros(4), deterministic=True).shape == (3,)
    with pytest.raises(ValueError, match="init_log_std"):
        DiagonalGaussianActor(4, 3, init_log_std=5.0)


def test_value_critic_shapes_and_rollout_step():
    torch.manual_seed(0)
    actor, critic = DiagonalGaussianActor(3, 2, (8,)), ValueCritic(3, (8,))
    v_r, v_c = critic(torch.randn(6, 3))
    assert v_r.shape == v_c.shape == (6,)
    nv_r, nv_c = critic.values(np.zeros((4, 3)))
    assert nv_r.shape == (4,) and nv_r.dtype == np.float64
    step = act_and_values(actor, critic, np.zeros((4, 3)), torch.Generator().manual_seed(0))
    assert step["action"].shape == (4, 2) and step["logp"].shape == (4,)
    with torch.no_grad():
        lp = actor.distribution(torch.zeros(4, 3)).log_prob(torch.as_tensor(step["action"]))
    np.testing.assert_allclose(step["logp"], lp.double().numpy(), rtol=1e-6)


# -- rollout buffer ------------------------------------------------------------------------

def _fill(buf, rng, trunc_every=None, perturbed=False):
    T, E = buf.steps, buf.n_envs
    for t in range(T):
        trunc = np.zeros(E, bool) if trunc_every is None else np.full(E, (t + 1) % trunc_every == 0)
        kw = dict(final_v_r=rng.normal(size=E), final_v_c=rng.normal(size=E)) if trunc.any() else {}
        if perturbed:
            kw["obs_perturbed"] = rng.normal(size=(E, buf.obs_dim))
        buf.store(rng.normal(size=(E, buf.obs_dim)), rng.normal(size=(E, buf.act_dim)),
                  rng.normal(size=E), rng.normal(size=E), rng.random(E) < 0.3,
                  rng.normal(size=E), rng.normal(size=E), np.zeros(E, bool), trunc, **kw)


def test_buffer_runs_gae_for_reward_and_cost():
    rng = np.random.default_rng(0)
    buf = RolloutBuffer(3, 2, steps=10, n_envs=2, gamma=0.9, gae_lambda=0.8)
    _fill(buf, rng, trunc_every=4)
    last_r, last_c = rng.normal(size=2), rng.normal(size=2)
    buf.finish(last_r, last_c)
    data = buf.get()
    adv_r, ret_r = gae(buf.reward, buf.v_r, last_r, buf.terminated, buf.truncated, 0.9, 0.8,
                       truncated_value=buf.final_v_r)
    adv_c, _ = gae(buf.cost, buf.v_c, last_c, buf.terminated, buf.truncated, 0.9, 0.8,
                   truncated_value=buf.final_v_c)
    np.testing.assert_allclose(data["adv_r"].numpy(), adv_r.reshape(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(data["ret_r"].numpy(), ret_r.reshape(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(data["adv_c"].numpy(), adv_c.reshape(-1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(data["obs"].numpy(), buf.obs.reshape(-1, 3))   # index t * E + e
    assert data["obs"].shape == (20, 3) and data["act"].shape == (20, 2)
    assert data["obs"].dtype == torch.float32 and "obs_perturbed" not in data


def test_buffer_value_target_lambda_one_gives_reward_to_go():
    rng = np.random.default_rng(1)
    buf = RolloutBuffer(2, 1, steps=5, gamma=0.9, gae_lambda=0.5, value_target_lambda=1.0)
    _fill(buf, rng)
    buf.finish(0.3, 0.0)
    mc = [sum(0.9 ** (k - t) * buf.reward[k, 0] for k in range(t, 5)) + 0.9 ** (5 - t) * 0.3
          for t in range(5)]
    np.testing.assert_allclose(buf.get()["ret_r"].numpy(), mc, rtol=1e-5)


def test_buffer_minibatches_cover_every_sample_once_and_are_seeded():
    rng = np.random.default_rng(2)
    passes = {}
    for seed in (0, 0, 1):
        buf = RolloutBuffer(3, 2, steps=25, n_envs=3, seed=seed)
        _fill(buf, rng)
        mbs = buf.minibatches(10)
        assert [len(m) for m in mbs] == [10] * 7 + [5]
        assert sorted(torch.cat(mbs).tolist()) == list(range(75))
        second = buf.minibatches(10)                      # a new permutation each pass
        assert not torch.equal(torch.cat(second), torch.cat(mbs))
        passes.setdefault(seed, []).append(torch.cat(mbs))
    assert torch.equal(passes[0][0], passes[0][1])
    assert not torch.equal(passes[0][0], passes[1][0])
    assert sorted(torch.cat(minibatch_indices(7, 3)).tolist()) == list(range(7))


def test_buffer_generator_state_roundtrip():
    a = RolloutBuffer(2, 1, steps=4, seed=3)
    b = RolloutBuffer(2, 1, steps=4, seed=99)
    _fill(a, np.random.default_rng(0))
    _fill(b, np.random.default_rng(0))
    a.minibatches(2)
    b.load_state_dict(a.state_dict())
    assert all(torch.equal(x, y) for x, y in zip(a.minibatches(2), b.minibatches(2)))


def test_buffer_bad_use():
    rng = np.random.default_rng(0)
    buf = RolloutBuffer(3, 2, steps=2, n_envs=2)
    with pytest.raises(ValueError, match="final_v_r"):
        buf.store(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.zeros(2),
                  np.zeros(2), np.zeros(2), [False, False], [True, False])
    with pytest.raises(ValueError, match=r"obs must have shape \(2, 3\)"):
        buf.store(np.zeros(3), np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.zeros(2),
                  np.zeros(2), np.zeros(2), [False, False], [False, False])
    with pytest.raises(ValueError, match="obs_perturbed"):
        buf.store(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros(2), np.zeros(2), np.zeros(2),
                  np.zeros(2), np.zeros(2), [False, False], [False, False],
                  obs_perturbed=np.zeros((2, 3)))
    _fill(buf, rng)
    with pytest.raises(ValueError, match="full"):
        _fill(buf, rng)
    with pytest.raises(ValueError, match="finish"):
        buf.get()
    with pytest.raises(ValueError, match="n_envs"):
        RolloutBuffer(3, 2, steps=2, n_envs=0)


def test_buffer_single_env_accepts_unbatched_steps_and_stores_perturbed():
    buf = RolloutBuffer(3, 2, steps=2, store_perturbed=True)
    for _ in range(2):
        buf.store(np.zeros(3), np.zeros(2), 0.0, 1.0, 0.0, 0.0, 0.0, False, False,
                  obs_perturbed=np.ones(3))
    buf.finish(0.0, 0.0)
    data = buf.get()
    assert data["obs_perturbed"].shape == (2, 3) and data["obs_perturbed"].eq(1).all()


# -- ppo_update -------------------------------------------------------------------------------

def bandit_batch(actor, n=600, seed=0, cost=False):
    """One-step bandit: a_0 > 0 has advantage +1 (or cost advantage +1), else -1."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 3, generator=g)
    with torch.no_grad():
        dist = actor.distribution(obs)
        act = dist.sample(1, g)[:, 0]
        logp = dist.log_prob(act)
    sign = torch.where(act[:, 0] > 0, 1.0, -1.0)
    zero = torch.zeros(n)
    adv_r, adv_c = (zero, sign) if cost else (sign, zero)
    return {"obs": obs, "act": act, "logp": logp, "adv_r": adv_r, "adv_c": adv_c,
            "ret_r": sign, "ret_c": zero}


def _setup(config, seed=0):
    torch.manual_seed(seed)
    actor, critic = DiagonalGaussianActor(3, 2, (32, 32)), ValueCritic(3, (32, 32))
    return actor, critic, make_optimizers(actor, critic, config)


def test_ppo_update_raises_probability_of_positive_advantage_actions():
    config = PPOConfig(actor_lr=3e-3, minibatch_size=100, actor_iters=40, critic_iters=20,
                       target_kl=None)
    actor, critic, opts = _setup(config)
    batch = bandit_batch(actor)
    with torch.no_grad():
        before = actor.distribution(batch["obs"]).log_prob(batch["act"])
    out = ppo_update(actor, critic, opts, batch, 0.0, config, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        after = actor.distribution(batch["obs"]).log_prob(batch["act"])
        mean_a0 = actor.mean_action(batch["obs"])[:, 0].mean()
    pos = batch["adv_r"] > 0
    assert (after - before)[pos].mean() > 0 > (after - before)[~pos].mean()
    assert mean_a0 > 0.05
    assert out["actor_iters"] == 40 and out["stopped_early"] == 0.0
    assert out["regulariser"] != out["regulariser"]      # NaN: no perturbed states given
    assert set(out) >= {"loss_actor", "loss_ppol", "surrogate_r", "surrogate_c", "clip_frac",
                        "entropy", "approx_kl", "approx_kl_final", "loss_v_r", "loss_v_c",
                        "multiplier"}
    assert all(isinstance(v, float) for v in out.values())


def test_ppo_update_cost_term_lowers_probability_of_costly_actions():
    config = PPOConfig(actor_lr=3e-3, minibatch_size=None, actor_iters=30, critic_iters=1,
                       target_kl=None, adv_c_norm="none")
    actor, critic, opts = _setup(config)
    batch = bandit_batch(actor, cost=True)
    ppo_update(actor, critic, opts, batch, 5.0, config)
    with torch.no_grad():
        assert actor.mean_action(batch["obs"])[:, 0].mean() < -0.05
    # with lambda = 0 the cost has no effect at all (reward advantages are zero): nothing moves
    actor0, critic0, opts0 = _setup(config)
    w = copy.deepcopy(actor0.state_dict())
    ppo_update(actor0, critic0, opts0, bandit_batch(actor0, cost=True), 0.0, config)
    assert all(torch.equal(w[k], v) for k, v in actor0.state_dict().items())


def test_ppo_update_early_stopping_fires_at_the_target_kl():
    config = PPOConfig(actor_lr=0.05, minibatch_size=200, actor_iters=80, critic_iters=1,
                       target_kl=0.01, max_grad_norm=None)
    actor, critic, opts = _setup(config)
    out = ppo_update(actor, critic, opts, bandit_batch(actor), 0.0, config,
                     generator=torch.Generator().manual_seed(0))
    assert out["stopped_early"] == 1.0
    assert 1 <= out["actor_iters"] < 80
    assert out["approx_kl"] > 1.5 * 0.01


def test_ppo_update_with_regulariser_and_buffer_is_deterministic():
    def run():
        config = PPOConfig(minibatch_size=8, actor_iters=5, critic_iters=5)
        actor, critic, opts = _setup(config, seed=3)
        buf = RolloutBuffer.from_config(config, 3, 2, steps=6, n_envs=4, seed=7,
                                        store_perturbed=True)
        _fill(buf, np.random.default_rng(0), trunc_every=3, perturbed=True)
        with torch.no_grad():                            # the behaviour policy is the actor
            buf.logp[:] = actor.distribution(torch.as_tensor(buf.obs.reshape(-1, 3))).log_prob(
                torch.as_tensor(buf.act.reshape(-1, 2))).reshape(6, 4).double().numpy()
        buf.finish(np.zeros(4), np.zeros(4))
        out = ppo_update(actor, critic, opts, buf, 0.5, config,
                         perturbed_obs=buf.get()["obs_perturbed"], regulariser="mse")
        return out, [p.detach().clone() for p in actor.parameters()]
    (o1, p1), (o2, p2) = run(), run()
    assert all(not math.isnan(v) for v in o1.values())
    assert o1 == o2 and all(torch.equal(a, b) for a, b in zip(p1, p2))
    assert o1["regulariser"] > 0 and o1["multiplier"] == 0.5 and o1["actor_iters"] == 5


@pytest.mark.parametrize("kind", ["kl", "mse"])
def test_ppo_update_adds_beta_times_the_regulariser(kind):
    """With zero advantages, one plain SGD step is exactly -lr * beta * grad(L_KL)."""
    config = PPOConfig(minibatch_size=None, actor_iters=1, critic_iters=1, beta=2.0,
                       max_grad_norm=None, target_kl=None)
    actor, critic, _ = _setup(config)
    opts = {"actor": torch.optim.SGD(actor.parameters(), lr=0.1),
            "critic": torch.optim.SGD(critic.parameters(), lr=0.1)}
    batch = bandit_batch(actor, n=50)
    batch["adv_r"] = torch.zeros(50)                     # Eq. (70) has no gradient: only the regulariser
    obs_adv = batch["obs"] + 0.3
    ref = copy.deepcopy(actor)
    robustness_regulariser(ref, batch["obs"], obs_adv, kind).backward()
    expected = [p.detach() - 0.1 * 2.0 * (p.grad if p.grad is not None else 0.0)
                for p in ref.parameters()]
    out = ppo_update(actor, critic, opts, batch, 0.0, config, perturbed_obs=obs_adv, regulariser=kind)
    assert out["regulariser"] > 0 and out["actor_iters"] == 1
    for p, e in zip(actor.parameters(), expected):
        torch.testing.assert_close(p.detach(), e)
    # and without perturbed states nothing moves
    w = copy.deepcopy(actor.state_dict())
    ppo_update(actor, critic, opts, batch, 0.0, config)
    assert all(torch.equal(w[k], v) for k, v in actor.state_dict().items())


def test_ppo_update_normalises_advantages_over_the_batch():
    """Standardised A_r and centred A_c: an affine change of A_r and a shift of A_c change nothing."""
    config = PPOConfig(minibatch_size=50, actor_iters=10, critic_iters=1, target_kl=None)
    params = []
    for scale, shift in ((1.0, 0.0), (3.0, 5.0)):
        actor, critic, opts = _setup(config)
        batch = bandit_batch(actor, n=200)
        batch["adv_c"] = torch.linspace(-1, 1, 200)
        batch["adv_r"] = batch["adv_r"] * scale + shift
        batch["adv_c"] = batch["adv_c"] + shift
        ppo_update(actor, critic, opts, batch, 1.0, config, generator=torch.Generator().manual_seed(0))
        params.append(torch.cat([p.detach().reshape(-1) for p in actor.parameters()]))
    torch.testing.assert_close(params[0], params[1], atol=1e-5, rtol=1e-4)


def test_ppo_update_critic_fits_returns():
    config = PPOConfig(minibatch_size=None, actor_iters=1, critic_iters=150, critic_lr=3e-3)
    actor, critic, opts = _setup(config)
    batch = bandit_batch(actor)
    batch["ret_r"] = batch["obs"][:, 0] * 2.0
    batch["ret_c"] = torch.ones(len(batch["obs"])) * 3.0
    before = [float(x) for x in
              (critic(batch["obs"])[0] - batch["ret_r"]).square().mean().detach().reshape(1)]
    out = ppo_update(actor, critic, opts, batch, 0.0, config)
    assert out["loss_v_r"] < before[0]
    with torch.no_grad():
        v_r, v_c = critic(batch["obs"])
    assert (v_r - batch["ret_r"]).square().mean() < 0.1 * before[0]
    assert (v_c - 3.0).abs().mean() < 0.3


def test_ppo_update_bad_input():
    config = PPOConfig(actor_iters=1, critic_iters=1)
    actor, critic, opts = _setup(config)
    batch = bandit_batch(actor, n=20)
    with pytest.raises(ValueError, match="lagrangian_multiplier"):
        ppo_update(actor, critic, opts, batch, -1.0, config)
    with pytest.raises(ValueError, match="regulariser"):
        ppo_update(actor, critic, opts, batch, 0.0, config, regulariser="l2")
    with pytest.raises(ValueError, match="perturbed_obs"):
        ppo_update(actor, critic, opts, batch, 0.0, config, perturbed_obs=torch.zeros(3, 3))
    with pytest.raises(ValueError, match="lacks"):
        ppo_update(actor, critic, opts, {"obs": batch["obs"]}, 0.0, config)
    with pytest.raises(TypeError, match="PPOConfig"):
        ppo_update(actor, critic, opts, batch, 0.0, {"clip_ratio": 0.2})


# -- config ------------------------------------------------------------------------------------

@pytest.mark.parametrize("field,value", [
    ("clip_ratio", 0.0), ("clip_ratio", 1.0), ("clip_ratio", math.nan), ("target_kl", 0.0),
    ("kl_stop_factor", -1.0), ("kl_estimator", "k2"), ("actor_iters", 0), ("critic_iters", 1.5),
    ("minibatch_size", 0), ("actor_lr", 0.0), ("gamma", 1.2), ("gae_lambda", -0.1),
    ("value_target_lambda", 2.0), ("adv_r_norm", "zscore"), ("adv_c_norm", None),
    ("cost_surrogate", "literal"), ("beta", -1.0), ("max_grad_norm", 0.0), ("kp", -0.1),
    ("pid_ema_d", 1.0), ("actor_iters", True), ("regulariser_stop_gradient", 1),
])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        PPOConfig(**{field: value})


def test_config_defaults_and_preset():
    c = PPOConfig()
    assert (c.clip_ratio, c.target_kl, c.kl_stop_factor, c.actor_iters, c.critic_iters) == \
        (0.2, 0.01, 1.5, 80, 80)
    assert (c.gamma, c.gae_lambda, c.kp, c.ki, c.kd) == (0.995, 0.97, 0.1, 0.003, 0.001)
    ant = PPOConfig.from_preset("ant-run", beta=0.5)
    p = presets.on_policy("ant-run")
    assert (ant.actor_iters, ant.minibatch_size, ant.actor_lr, ant.critic_lr, ant.beta) == \
        (p.actor_steps, p.minibatch_size, p.actor_lr, p.critic_lr, 0.5) == (160, 300, 0.0005, 0.001, 0.5)
    pid = PIDLagrangian.from_config(c, cost_limit=5.0)
    assert (pid.kp, pid.ki, pid.kd, pid.cost_limit) == (0.1, 0.003, 0.001, 5.0)
    with pytest.raises(ValueError, match="nope"):
        PPOConfig.from_preset("nope")
