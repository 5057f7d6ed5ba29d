"""safer_lit.networks: Gaussian actor, closed-form KLs, critics and their targets (Eqs. 58-61)."""

import math

import numpy as np
import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence
from torch.nn import functional as F

from safer_lit.networks import (INIT_STD, CholeskyGaussian, GaussianActor, QEnsemble, adam,
                                critic_loss, kl_cov, kl_full, kl_mean, make_target, polyak_update, td_target)

torch.set_num_threads(1)


def random_gaussians(B, d, seed, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    mean = torch.randn(B, d, generator=g, dtype=dtype)
    L = torch.randn(B, d, d, generator=g, dtype=dtype).tril(-1)
    L = L + torch.diag_embed(0.3 + torch.rand(B, d, generator=g, dtype=dtype))
    return CholeskyGaussian(mean, L)


# -- Gaussians and KL ----------------------------------------------------------

@pytest.mark.parametrize("d", [1, 2, 4])
def test_log_prob_matches_torch_for_one_and_k_particles(d):
    p = random_gaussians(5, d, seed=d)
    ref = p.to_torch()
    a = torch.randn(5, d, dtype=torch.float64)
    torch.testing.assert_close(p.log_prob(a), ref.log_prob(a))
    a_k = torch.randn(5, 7, d, dtype=torch.float64)                       # (B, K, d)
    torch.testing.assert_close(p.log_prob(a_k), ref.log_prob(a_k.transpose(0, 1)).T)


@pytest.mark.parametrize("d", [1, 2, 4])
def test_stddev_is_the_marginal_std_of_the_full_covariance(d):
    p = random_gaussians(5, d, seed=10 + d)
    assert p.stddev.shape == (5, d)
    torch.testing.assert_close(p.stddev, p.to_torch().stddev)
    torch.testing.assert_close(p.stddev, p.covariance.diagonal(dim1=-2, dim2=-1).sqrt())


@pytest.mark.parametrize("d", [1, 3, 8])
def test_kl_full_matches_torch(d):
    p, q = random_gaussians(6, d, seed=1), random_gaussians(6, d, seed=2)
    torch.testing.assert_close(kl_full(p, q), kl_divergence(p.to_torch(), q.to_torch()))


@pytest.mark.parametrize("d", [1, 3, 8])
def test_decoupled_kl_parts_are_the_mpo_definitions_and_their_exact_relation(d):
    p, q = random_gaussians(6, d, seed=3), random_gaussians(6, d, seed=4)
    torch_kl = lambda m1, L1, m2, L2: kl_divergence(MultivariateNormal(m1, scale_tril=L1),  # noqa: E731
                                                    MultivariateNormal(m2, scale_tril=L2))
    # mean part: new mean, old covariance; covariance part: old mean, new covariance
    torch.testing.assert_close(kl_mean(p, q), torch_kl(p.mean, p.scale_tril, q.mean, p.scale_tril))
    torch.testing.assert_close(kl_cov(p, q), torch_kl(p.mean, p.scale_tril, p.mean, q.scale_tril))
    # full = mean + cov + 0.5 dmu^T (Sq^-1 - Sp^-1) dmu
    dmu = (q.mean - p.mean).unsqueeze(-1)
    cross = 0.5 * (dmu.transpose(-1, -2) @ (torch.linalg.inv(q.covariance)
                                            - torch.linalg.inv(p.covariance)) @ dmu).reshape(-1)
    torch.testing.assert_close(kl_full(p, q), kl_mean(p, q) + kl_cov(p, q) + cross)
    assert cross.abs().max() > 1e-3  # the cross term is really there for distinct covariances


def test_decoupled_parts_sum_to_full_kl_when_covariances_or_means_agree():
    p, q = random_gaussians(4, 3, seed=5), random_gaussians(4, 3, seed=6)
    same_cov = CholeskyGaussian(q.mean, p.scale_tril)
    torch.testing.assert_close(kl_full(p, same_cov), kl_mean(p, same_cov) + kl_cov(p, same_cov))
    torch.testing.assert_close(kl_cov(p, same_cov), torch.zeros(4, dtype=torch.float64))
    same_mean = CholeskyGaussian(p.mean, q.scale_tril)
    torch.testing.assert_close(kl_full(p, same_mean), kl_cov(p, same_mean))
    torch.testing.assert_close(kl_mean(p, same_mean), torch.zeros(4, dtype=torch.float64))


def test_kl_of_a_distribution_with_itself_is_zero():
    p = random_gaussians(3, 4, seed=7)
    for f in (kl_full, kl_mean, kl_cov):
        torch.testing.assert_close(f(p, p), torch.zeros(3, dtype=torch.float64))


def test_kl_rejects_mismatched_batches():
    with pytest.raises(ValueError):
        kl_full(random_gaussians(3, 2, 0), random_gaussians(4, 2, 1))


# -- Actor ---------------------------------------------------------------------

def test_actor_mean_respects_action_bounds_and_initial_covariance():
    torch.manual_seed(0)
    actor = GaussianActor(5, 3, hidden_sizes=(16, 16), init_std=0.4)
    obs = 1e3 * torch.randn(64, 5)                       # far outside any training range
    dist = actor.distribution(obs)
    assert dist.mean.abs().max() <= 1.0
    torch.testing.assert_close(actor.mean_action(obs), dist.mean)
    L = dist.scale_tril
    assert torch.equal(L, L.tril()) and (L.diagonal(dim1=-2, dim2=-1) > 0).all()
    torch.testing.assert_close(dist.covariance, 0.16 * torch.eye(3).expand(64, 3, 3))


def test_actor_has_full_covariance_after_training_signal():
    torch.manual_seed(0)
    actor = GaussianActor(2, 2, hidden_sizes=(8,))
    opt = torch.optim.Adam(actor.parameters(), lr=0.05)
    obs = torch.randn(32, 2)
    target = torch.tensor([[1.0, 0.9], [0.9, 1.0]]).expand(32, 2, 2)
    for _ in range(50):
        opt.zero_grad()
        (actor.distribution(obs).covariance - target).square().mean().backward()
        opt.step()
    assert actor.distribution(obs).covariance[:, 0, 1].min() > 0.5


def test_sample_shape_reproducibility_and_statistics():
    torch.manual_seed(0)
    actor = GaussianActor(4, 2, hidden_sizes=(16,))
    obs = torch.randn(3, 4)
    a1 = actor.sample(obs, 32, generator=torch.Generator().manual_seed(1))
    a2 = actor.sample(obs, 32, generator=torch.Generator().manual_seed(1))
    assert a1.shape == (3, 32, 2) and torch.equal(a1, a2) and not a1.requires_grad
    big = actor.sample(obs, 20000, generator=torch.Generator().manual_seed(2))
    dist = actor.distribution(obs)
    torch.testing.assert_close(big.mean(1), dist.mean.detach(), atol=0.02, rtol=0)
    centred = big - big.mean(1, keepdim=True)
    emp_cov = centred.transpose(1, 2) @ centred / big.shape[1]
    torch.testing.assert_close(emp_cov, dist.covariance.detach(), atol=0.01, rtol=0)


def test_log_prob_staticmethod_and_act_numpy():
    torch.manual_seed(0)
    actor = GaussianActor(4, 2, hidden_sizes=(16,))
    obs = torch.randn(3, 4)
    dist = actor.distribution(obs)
    a = dist.sample(5)
    torch.testing.assert_close(GaussianActor.log_prob(dist, a), dist.log_prob(a))
    single = actor.act(np.zeros(4), deterministic=True)
    assert single.shape == (2,) and isinstance(single, np.ndarray)
    np.testing.assert_allclose(single, actor.mean_action(torch.zeros(1, 4))[0].detach().numpy())
    assert actor.act(np.zeros((6, 4))).shape == (6, 2)


@pytest.mark.parametrize("kwargs", [dict(obs_dim=0, act_dim=2), dict(obs_dim=3, act_dim=2.5),
                                    dict(obs_dim=3, act_dim=2, hidden_sizes=()),
                                    dict(obs_dim=3, act_dim=2, init_std=1e-4)])
def test_actor_rejects_bad_sizes(kwargs):
    with pytest.raises(ValueError):
        GaussianActor(**kwargs)


# -- Critics -------------------------------------------------------------------

def reference_member(critic, j, obs, act):
    """Member j as a plain MLP on the concatenated [s; a]."""
    x = torch.cat([obs, act], -1)
    for layer in range(critic.n_layers):
        x = x @ critic.weights[j * critic.n_layers + layer].T + critic.biases[j * critic.n_layers + layer]
        if layer < critic.n_layers - 1:
            x = torch.relu(x)
    return x.squeeze(-1)


def test_ensemble_particles_match_flattened_and_plain_mlp():
    torch.manual_seed(0)
    critic = QEnsemble(5, 3, hidden_sizes=(16, 16), n_members=2)
    obs, act = torch.randn(4, 5), torch.randn(4, 7, 3)
    q = critic.members(obs, act)
    assert q.shape == (2, 4, 7)
    flat_obs = obs.unsqueeze(1).expand(4, 7, 5)
    torch.testing.assert_close(critic.members(flat_obs, act), q)
    torch.testing.assert_close(critic.members(flat_obs.reshape(28, 5), act.reshape(28, 3)),
                               q.reshape(2, 28))
    for j in range(2):
        torch.testing.assert_close(q[j], reference_member(critic, j, flat_obs, act))


def test_ensemble_forward_is_min_over_members():
    torch.manual_seed(0)
    critic = QEnsemble(3, 2, hidden_sizes=(8,), n_members=2)
    obs, act = torch.randn(50, 3), torch.randn(50, 2)
    q = critic.members(obs, act)
    assert not torch.equal(q[0], q[1])
    torch.testing.assert_close(critic(obs, act), torch.minimum(q[0], q[1]))
    single = QEnsemble(3, 2, hidden_sizes=(8,), n_members=1)
    torch.testing.assert_close(single(obs, act), single.members(obs, act)[0])


def test_ensemble_rejects_bad_shapes():
    critic = QEnsemble(3, 2, hidden_sizes=(8,))
    with pytest.raises(ValueError):
        critic(torch.randn(4, 3), torch.randn(5, 2))
    with pytest.raises(ValueError):
        critic(torch.randn(4, 2), torch.randn(4, 2))
    with pytest.raises(ValueError):
        QEnsemble(3, 2, n_members=0)


def test_td_target_done_blocks_bootstrap_and_truncation_bootstraps():
    torch.manual_seed(0)
    target = QEnsemble(3, 2, hidden_sizes=(8,), n_members=2)
    reward = torch.tensor([1.0, -2.0, 0.5])
    obs_next, a_next = torch.randn(3, 3), torch.randn(3, 2)
    terminated = torch.tensor([1.0, 1.0, 1.0])
    torch.testing.assert_close(td_target(target, reward, terminated, obs_next, a_next, 0.99), reward)
    # done = 0 (a truncated or ordinary step) bootstraps from the min over members
    y = td_target(target, reward, torch.zeros(3), obs_next, a_next, 0.99)
    q = target.members(obs_next, a_next).detach()
    torch.testing.assert_close(y, reward + 0.99 * torch.minimum(q[0], q[1]))
    mixed = td_target(target, reward, torch.tensor([0.0, 1.0, 0.0]), obs_next, a_next, 0.99)
    torch.testing.assert_close(mixed[1], reward[1])
    torch.testing.assert_close(mixed[[0, 2]], y[[0, 2]])


def test_td_target_averages_k_next_actions_of_the_min():
    torch.manual_seed(0)
    target = QEnsemble(3, 2, hidden_sizes=(8,), n_members=2)
    obs_next, a_next = torch.randn(3, 3), torch.randn(3, 4, 2)
    y = td_target(target, torch.zeros(3), torch.zeros(3), obs_next, a_next, 0.5)
    torch.testing.assert_close(y, 0.5 * target(obs_next, a_next).detach().mean(-1))
    assert not y.requires_grad
    with pytest.raises(ValueError):
        td_target(target, torch.zeros(3), torch.zeros(3), obs_next, a_next, 1.0)


def test_critic_loss_sums_member_mses():
    torch.manual_seed(0)
    critic = QEnsemble(3, 2, hidden_sizes=(8,), n_members=2)
    obs, act, y = torch.randn(10, 3), torch.randn(10, 2), torch.randn(10)
    loss = critic_loss(critic, obs, act, y)
    q = critic.members(obs, act)
    torch.testing.assert_close(loss, ((q[0] - y) ** 2).mean() + ((q[1] - y) ** 2).mean())
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())


def test_polyak_tau_one_copies_tau_zero_keeps_and_half_averages():
    torch.manual_seed(0)
    source = QEnsemble(3, 2, hidden_sizes=(8,))
    target = make_target(QEnsemble(3, 2, hidden_sizes=(8,)))
    assert all(not p.requires_grad for p in target.parameters())
    before = [p.clone() for p in target.parameters()]
    polyak_update(target, source, 0.0)
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), before))
    polyak_update(target, source, 0.5)
    for t, s, b in zip(target.parameters(), source.parameters(), before):
        torch.testing.assert_close(t, 0.5 * (s + b))
    polyak_update(target, source, 1.0)
    assert all(torch.equal(t, s) for t, s in zip(target.parameters(), source.parameters()))
    # a copy, not shared storage
    next(source.parameters()).data.add_(1.0)
    assert not torch.equal(next(target.parameters()), next(source.parameters()))
    with pytest.raises(ValueError):
        polyak_update(target, source, 1.5)


def test_make_target_is_an_independent_frozen_copy():
    actor = GaussianActor(3, 2, hidden_sizes=(8,))
    target = make_target(actor)
    obs = torch.randn(4, 3)
    torch.testing.assert_close(target.mean_action(obs), actor.mean_action(obs))
    assert all(p.requires_grad for p in actor.parameters())
    assert not math.isnan(float(target.distribution(obs).entropy().sum()))


# -- fast paths: the same bits as the plain code (issue 8) -----------------------

def _member_out_of_place(critic, j, obs, act, particles):
    """QEnsemble._member as it was before its sums and ReLUs ran in place."""
    base = j * critic.n_layers
    W1, b1 = critic.weights[base], critic.biases[base]
    W_s, W_a = W1[:, : critic.obs_dim], W1[:, critic.obs_dim:]
    if particles:
        N = obs.shape[0]
        h = F.linear(act, W_a).view(N, -1, W1.shape[0]) + F.linear(obs, W_s, b1).unsqueeze(1)
        h = h.view(act.shape[0], -1)
    else:
        h = F.linear(obs, W_s, b1) + F.linear(act, W_a)
    for layer in range(1, critic.n_layers):
        h = F.linear(torch.relu(h), critic.weights[base + layer], critic.biases[base + layer])
    return h.squeeze(-1)


@pytest.mark.parametrize("particles", [False, True])
def test_in_place_ensemble_gives_the_out_of_place_values_and_gradients_bitwise(particles):
    torch.manual_seed(0)
    critic = QEnsemble(6, 2, hidden_sizes=(32, 32), n_members=2)
    obs = torch.randn(16, 6, requires_grad=True)
    act = torch.randn(16, 8, 2) if particles else torch.randn(16, 2)
    act.requires_grad_(True)
    act_flat = act.reshape(-1, 2)
    fast = critic.members(obs, act)
    ref = torch.stack([_member_out_of_place(critic, j, obs, act_flat, particles)
                       for j in range(2)]).view(2, *act.shape[:-1])
    assert torch.equal(fast, ref)
    params = [obs, act, *critic.parameters()]
    g_fast = torch.autograd.grad(fast.square().sum(), params)
    g_ref = torch.autograd.grad(ref.square().sum(), params)
    assert all(torch.equal(a, b) for a, b in zip(g_fast, g_ref))


def test_sample_one_is_the_batched_sample_bitwise():
    torch.manual_seed(0)
    actor = GaussianActor(8, 2, (32, 32))
    with torch.no_grad():
        actor.chol_head.weight.normal_(0.0, 0.3)      # a state-dependent full covariance
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    for _ in range(20):
        s = torch.randn(1, 8)
        fast = actor.sample_one(s, g1)
        with torch.no_grad():
            ref = actor.distribution(s).sample(1, g2)[0, 0]
        assert fast.shape == (2,) and torch.equal(fast, ref)
    assert torch.equal(g1.get_state(), g2.get_state())


@pytest.mark.parametrize("make", [lambda: GaussianActor(8, 2, (32, 32)),
                                  lambda: QEnsemble(8, 2, (32, 32), n_members=2)])
def test_foreach_adam_takes_the_default_adams_steps_bitwise(make):
    torch.manual_seed(0)
    a = make()
    b = make_target(a)
    for p in b.parameters():
        p.requires_grad_(True)
    opt_a, opt_b = torch.optim.Adam(a.parameters(), lr=0.002), adam(b.parameters(), 0.002)
    g = torch.Generator().manual_seed(1)
    for it in range(25):
        for p, q in zip(a.parameters(), b.parameters()):
            grad = torch.randn(p.shape, generator=g) * 10.0 ** (it % 5 - 2)
            p.grad, q.grad = grad.clone(), grad.clone()
        opt_a.step()
        opt_b.step()
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))


def test_separate_trunk_keeps_a_mean_loss_off_the_covariance():
    """One SGD step on a loss of the mean alone changes the covariance through a shared
    trunk, and leaves it bitwise unchanged with shared_trunk=False."""
    from safer_lit.networks import GaussianActor
    obs = torch.randn(16, 5)
    changed = {}
    for shared in (True, False):
        torch.manual_seed(0)
        actor = GaussianActor(5, 2, (8, 8), shared_trunk=shared)
        with torch.no_grad():
            actor.chol_head.weight.normal_()        # a trained head, not the zero init
        before = actor.distribution(obs).scale_tril.detach().clone()
        opt = torch.optim.SGD(actor.parameters(), lr=0.1)
        actor.distribution(obs).mean.pow(2).sum().backward()
        opt.step()
        changed[shared] = float((actor.distribution(obs).scale_tril.detach() - before).abs().max())
    assert changed[True] > 1e-4
    assert changed[False] == 0.0
    torch.manual_seed(0)
    a = GaussianActor(5, 2, (8, 8))
    torch.manual_seed(0)
    b = GaussianActor(5, 2, (8, 8), shared_trunk=False)
    assert torch.equal(a.distribution(obs).mean, b.distribution(obs).mean)   # same draws
    assert torch.equal(a.distribution(obs).scale_tril, b.distribution(obs).scale_tril)
    with pytest.raises(TypeError, match="shared_trunk"):
        GaussianActor(5, 2, (8, 8), shared_trunk="no")


@pytest.mark.parametrize("max_std", [0.6, 2.0])
def test_max_std_bounds_every_cholesky_entry_and_keeps_the_initial_covariance(max_std):
    """With ``max_std`` the initial covariance is still ``INIT_STD**2 I``; heads driven far
    in either direction keep the diagonal in [min_std, max_std] and the off-diagonal within
    ``max_std``; an unbounded actor under the same push is not bounded."""
    torch.manual_seed(0)
    obs = torch.randn(64, 5)
    actor = GaussianActor(5, 3, (8, 8), max_std=max_std)
    L = actor.distribution(obs).scale_tril
    torch.testing.assert_close(L, torch.eye(3).expand_as(L) * INIT_STD)
    for push in (-1e3, 1e3):
        with torch.no_grad():
            actor.chol_head.bias.fill_(push)
            actor.chol_head.weight.normal_(0.0, 10.0)
        L = actor.distribution(obs).scale_tril
        diag = L.diagonal(dim1=-2, dim2=-1)
        assert torch.all(diag >= actor.min_std) and torch.all(diag <= max_std)
        assert torch.all(L.tril(-1).abs() <= max_std) and torch.all(L.triu(1) == 0)
        # std of dimension i is at most sqrt(i + 1) * max_std
        std = actor.distribution(obs).covariance.diagonal(dim1=-2, dim2=-1).sqrt()
        assert torch.all(std <= torch.arange(1, 4).sqrt() * max_std + 1e-6)
    unbounded = GaussianActor(5, 3, (8, 8))
    with torch.no_grad():
        unbounded.chol_head.bias.fill_(1e3)
    assert unbounded.distribution(obs).scale_tril.diagonal(dim1=-2, dim2=-1).min() > 100


@pytest.mark.parametrize("bad", [0.5, 0.3, -1.0, float("nan"), float("inf"), True, "1"])
def test_max_std_rejects_values_at_or_below_the_initial_std(bad):
    with pytest.raises(ValueError, match="max_std"):
        GaussianActor(5, 2, (8, 8), max_std=bad)


def test_fused_adam_is_adam_to_rounding_and_validated():
    """adam(fused=True) takes Adam's steps (equal to float32 rounding over 25 steps), and the
    default stays the foreach step."""
    torch.manual_seed(0)
    a = GaussianActor(8, 2, (32, 32))
    b = make_target(a)
    for p in b.parameters():
        p.requires_grad_(True)
    opt_a, opt_b = adam(a.parameters(), 0.002), adam(b.parameters(), 0.002, fused=True)
    assert opt_a.param_groups[0]["foreach"] and not opt_a.param_groups[0]["fused"]
    assert opt_b.param_groups[0]["fused"]
    g = torch.Generator().manual_seed(1)
    for _ in range(25):
        for p, q in zip(a.parameters(), b.parameters()):
            grad = torch.randn(p.shape, generator=g)
            p.grad, q.grad = grad.clone(), grad.clone()
        opt_a.step()
        opt_b.step()
    for p, q in zip(a.parameters(), b.parameters()):
        torch.testing.assert_close(q, p, rtol=0, atol=1e-6)
    with pytest.raises(TypeError, match="fused must be a bool"):
        adam(a.parameters(), 0.002, fused=1)
