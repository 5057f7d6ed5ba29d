"""safer_lit.mstep: vanilla M-step (Eq. 7), robust M-step (Eqs. 8, 62-66) and its ablations."""

import copy
import io
import math

import pytest
import torch
from torch.distributions import MultivariateNormal, kl_divergence

from safer_lit.mstep import ABLATIONS, MStep, MStepConfig
from safer_lit.networks import GaussianActor, kl_full, make_target

torch.set_num_threads(1)
N, K, D_S, D_A = 32, 8, 3, 2


def problem(seed=0, dtype=torch.float32, shift_old=0.0):
    """Actor, its snapshot, and an E-step batch whose q* favours a large first action."""
    torch.manual_seed(seed)
    actor = GaussianActor(D_S, D_A, hidden_sizes=(32, 32)).to(dtype)
    old = make_target(actor)
    if shift_old:   # make pi_theta differ from pi_theta_i so that every KL term has a gradient
        with torch.no_grad():
            for p in actor.parameters():
                p.add_(shift_old * torch.randn_like(p))
    states = torch.randn(N, D_S, dtype=dtype)
    actions = old.sample(states, K)
    weights = torch.softmax(3.0 * actions[..., 0], dim=-1)
    perturbed = states + 0.3 * torch.randn(N, D_S, dtype=dtype)
    return actor, old, states, actions, weights, perturbed


def expected_log_lik(dist, actions, weights):
    """E_s sum_k q* log pi(a_k|s), with torch.distributions (an independent code path)."""
    return (weights * dist.log_prob(actions.transpose(0, 1)).T).sum(-1).mean()


def mvn(mean, L):
    return MultivariateNormal(mean, scale_tril=L)


def reference_loss(cfg, m, actor, old, states, actions, weights, perturbed):
    """-L(theta, beta, beta_tilde) of Eq. (62) written out with torch.distributions."""
    with torch.no_grad():
        o = old.distribution(states)
    n = actor.distribution(states)
    loss = 0.0
    if cfg.vanilla_step:
        if cfg.vanilla_kl == "decoupled":
            kl_m = kl_divergence(mvn(o.mean, o.scale_tril), mvn(n.mean, o.scale_tril)).mean()
            kl_c = kl_divergence(mvn(o.mean, o.scale_tril), mvn(o.mean, n.scale_tril)).mean()
            loss = loss - expected_log_lik(mvn(n.mean, o.scale_tril), actions, weights) \
                - expected_log_lik(mvn(o.mean, n.scale_tril), actions, weights) \
                + float(m.beta_mean) * kl_m + float(m.beta_cov) * kl_c
        else:
            loss = loss - expected_log_lik(mvn(n.mean, n.scale_tril), actions, weights) \
                + float(m.beta) * kl_divergence(mvn(o.mean, o.scale_tril),
                                                mvn(n.mean, n.scale_tril)).mean()
    if cfg.robust:
        a = actor.distribution(perturbed)
        if cfg.adversarial_kl:
            r_mean, r_L = (n.mean.detach(), n.scale_tril.detach()) if cfg.stop_gradient \
                else (o.mean, o.scale_tril)
            k_mean = kl_divergence(mvn(r_mean, r_L), mvn(a.mean, r_L)).mean()
            k_cov = kl_divergence(mvn(r_mean, r_L), mvn(r_mean, a.scale_tril)).mean()
            if cfg.adversarial_kl_form == "full":
                k = kl_divergence(mvn(r_mean, r_L), mvn(a.mean, a.scale_tril)).mean()
                loss = loss + float(m.beta_tilde) * k
            elif cfg.adversarial_kl_form == "decoupled":   # both parts under one multiplier
                loss = loss + float(m.beta_tilde) * (k_mean + k_cov)
            else:                                          # separate: one multiplier each
                loss = loss + float(m.beta_tilde) * k_mean + float(m.beta_tilde_cov) * k_cov
        if cfg.adversarial_mle and cfg.adversarial_mle_form == "full":
            loss = loss - expected_log_lik(mvn(a.mean, a.scale_tril), actions, weights)
        elif cfg.adversarial_mle:   # decoupled: mean under the old covariance, and vice versa
            loss = loss - expected_log_lik(mvn(a.mean, o.scale_tril), actions, weights)
            if cfg.adversarial_mle_form == "decoupled":
                loss = loss - expected_log_lik(mvn(o.mean, a.scale_tril), actions, weights)
    return loss


CONFIGS = {
    "cvpo-decoupled": MStepConfig.cvpo(),
    "cvpo-full": MStepConfig.cvpo(vanilla_kl="full"),
    "safer": MStepConfig.safer(),
    "safer-full-kl": MStepConfig.safer(vanilla_kl="full"),
    "safer-stop-gradient": MStepConfig.safer(stop_gradient=True),
    "safer-full-adversarial-mle": MStepConfig.safer(adversarial_mle_form="full"),
    "safer-full-adversarial-kl": MStepConfig.safer(adversarial_kl_form="full"),
    "safer-mean-adversarial-mle": MStepConfig.safer(adversarial_mle_form="mean"),
    "safer-separate-adversarial-kl": MStepConfig.safer(adversarial_kl_form="separate",
                                                       adversarial_mle_form="mean"),
    "safer-full-adversarial-kl-stop-gradient": MStepConfig.safer(adversarial_kl_form="full",
                                                                 stop_gradient=True),
    **{name: MStepConfig.ablation(name) for name in ABLATIONS if name != "full"},
}


@pytest.mark.parametrize("impl", ["terms", "fused"])
@pytest.mark.parametrize("name", list(CONFIGS))
def test_policy_step_is_the_gradient_of_eq_62(name, impl):
    """One SGD step moves theta by exactly -lr * grad of the hand-written Lagrangian, whichever
    way the terms are computed (term by term, or from the particles' moments)."""
    base = CONFIGS[name]
    cfg = MStepConfig(**{**base.to_dict(), "loss_impl": impl, "iterations": 1, "lr_beta": 1e-12,
                         "lr_beta_mean": 1e-12, "lr_beta_cov": 1e-12, "lr_beta_tilde": 1e-12})
    actor, old, states, actions, weights, perturbed = problem(dtype=torch.float64, shift_old=0.05)
    m = MStep(cfg)
    m.load_state_dict({"beta": torch.tensor(2.0), "beta_mean": torch.tensor(0.7),
                       "beta_cov": torch.tensor(5.0), "beta_tilde": torch.tensor(3.0),
                       "beta_tilde_cov": torch.tensor(4.0)})
    ref_actor = copy.deepcopy(actor)
    loss = reference_loss(cfg, m, ref_actor, old, states, actions, weights,
                          perturbed if cfg.robust else None)
    grads = torch.autograd.grad(loss, list(ref_actor.parameters()), allow_unused=True)
    lr = 1e-3
    before = [p.detach().clone() for p in actor.parameters()]
    out = m.update(actor, old, torch.optim.SGD(actor.parameters(), lr=lr), states, actions,
                   weights, perturbed if cfg.robust else None)
    assert out["loss"] == pytest.approx(float(loss.detach()), rel=1e-6)
    for p0, p1, g in zip(before, actor.parameters(), grads):
        g = torch.zeros_like(p0) if g is None else g
        torch.testing.assert_close((p1.detach() - p0) / -lr, g, atol=1e-6, rtol=1e-5)


def test_ablation_flags_match_table_3():
    full = MStepConfig.ablation("full")
    assert (full.vanilla_step, full.adversarial_mle, full.adversarial_kl) == (True, True, True)
    assert full == MStepConfig.safer()
    flags = lambda c: (c.vanilla_step, c.adversarial_mle, c.adversarial_kl)  # noqa: E731
    assert flags(MStepConfig.ablation("without_vm")) == (False, True, True)
    assert flags(MStepConfig.ablation("without_kl")) == (True, True, False)
    assert flags(MStepConfig.ablation("without_mle")) == (True, False, True)
    assert not MStepConfig.cvpo().robust and MStepConfig.safer().robust
    with pytest.raises(ValueError, match=r"'no_vm'.*without_vm.*without_kl.*without_mle"):
        MStepConfig.ablation("no_vm")


# -- multipliers ----------------------------------------------------------------

def test_small_step_stays_in_the_trust_region_and_multipliers_stay_zero():
    for vanilla_kl in ("decoupled", "full"):
        actor, old, states, actions, weights, _ = problem()
        m = MStep(MStepConfig(iterations=5, vanilla_kl=vanilla_kl))
        out = m.update(actor, old, torch.optim.Adam(actor.parameters(), lr=1e-5), states, actions,
                       weights)
        assert 0 < out["kl_mean"] <= m.config.xi and out["kl_cov"] <= m.config.xi_cov
        assert out["kl"] <= m.config.xi
        assert out["beta_mean"] == out["beta_cov"] == out["beta"] == 0.0


def test_a_violated_bound_makes_the_multiplier_grow():
    actor, old, states, actions, weights, _ = problem()
    m = MStep(MStepConfig(iterations=10))
    out = m.update(actor, old, torch.optim.Adam(actor.parameters(), lr=3e-2), states, actions,
                   weights)
    assert out["kl_mean"] > m.config.xi and out["beta_mean"] > 0
    assert out["kl_cov"] > m.config.xi_cov and out["beta_cov"] > 0


def test_vanilla_multiplier_follows_eq_64_exactly():
    cfg = MStepConfig(iterations=1)
    actor, old, states, actions, weights, _ = problem()
    m = MStep(cfg)
    m.load_state_dict({**m.state_dict(), "beta_mean": torch.tensor(1.0)})
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    out = m.update(actor, old, opt, states, actions, weights)
    # first iteration: theta = theta_i, KL = 0, so beta <- beta - lr * xi
    assert out["beta_mean"] == pytest.approx(1.0 - cfg.lr_beta_mean * cfg.xi)
    assert out["beta_cov"] == 0.0                                     # clipped at 0
    # the next call starts from the KL measured after this one
    out2 = m.update(actor, old, opt, states, actions, weights)
    expected = min(cfg.beta_mean_max, max(0.0, out["beta_mean"]
                                          - cfg.lr_beta_mean * (cfg.xi - out["kl_mean"])))
    assert out2["beta_mean"] == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("stop_gradient", [False, True])
def test_beta_tilde_moves_with_the_adversarial_constraint_violation(stop_gradient):
    actor, old, states, actions, weights, perturbed = problem(shift_old=0.05)
    far = states + 2.0
    with torch.no_grad():
        ref = actor.distribution(states) if stop_gradient else old.distribution(states)
        kl0 = float(kl_full(ref, actor.distribution(far)).mean())
    # violated (xi_adv below the KL): beta_tilde rises by lr * (KL - xi_adv), Eq. (65)
    cfg = MStepConfig.safer(iterations=1, xi_adv=1e-4, stop_gradient=stop_gradient,
                            beta_tilde_schedule="dual")
    m = MStep(cfg)
    frozen = copy.deepcopy(actor)
    out = m.update(frozen, old, torch.optim.SGD(frozen.parameters(), lr=0.0), states, actions,
                   weights, far)
    assert kl0 > cfg.xi_adv
    assert out["beta_tilde"] == pytest.approx(min(cfg.beta_tilde_max,
                                                  cfg.lr_beta_tilde * (kl0 - 1e-4)), rel=1e-5)
    # satisfied (xi_adv far above the KL): beta_tilde falls, here to its floor 0
    m2 = MStep(MStepConfig.safer(iterations=1, xi_adv=10.0, stop_gradient=stop_gradient,
                                 beta_tilde_schedule="dual"))
    m2.load_state_dict({**m2.state_dict(), "beta_tilde": torch.tensor(5.0)})
    out = m2.update(actor, old, torch.optim.SGD(actor.parameters(), lr=1e-4), states, actions,
                    weights, far)
    assert out["beta_tilde"] == 0.0


def test_separate_adversarial_kl_bounds_each_part_with_its_own_multiplier():
    """adversarial_kl_form="separate": the mean part against xi_adv moves beta_tilde, the
    covariance part against xi_cov moves beta_tilde_cov (Eqs. 64-65, one step each)."""
    from safer_lit.networks import kl_cov, kl_mean

    actor, old, states, actions, weights, perturbed = problem(shift_old=0.05)
    far = states + 2.0
    with torch.no_grad():
        ref, adv = old.distribution(states), actor.distribution(far)
        k_mean, k_cov = float(kl_mean(ref, adv).mean()), float(kl_cov(ref, adv).mean())
    cfg = MStepConfig.safer(iterations=1, adversarial_kl_form="separate", xi_adv=1e-4,
                            xi_cov=1e-6, beta_tilde_max=math.inf, beta_cov_max=math.inf,
                            beta_tilde_schedule="dual")
    assert k_mean > cfg.xi_adv and k_cov > cfg.xi_cov
    m = MStep(cfg)
    out = m.update(actor, old, torch.optim.SGD(actor.parameters(), lr=0.0), states, actions,
                   weights, far)
    assert out["beta_tilde"] == pytest.approx(cfg.lr_beta_tilde * (k_mean - cfg.xi_adv), rel=1e-5)
    assert out["beta_tilde_cov"] == pytest.approx(cfg.lr_beta_cov * (k_cov - cfg.xi_cov), rel=1e-5)
    # the other forms never touch beta_tilde_cov
    out = MStep(MStepConfig.safer(iterations=1)).update(
        actor, old, torch.optim.SGD(actor.parameters(), lr=0.0), states, actions, weights, far)
    assert out["beta_tilde_cov"] == 0.0


def test_ablations_leave_unused_multipliers_alone():
    actor, old, states, actions, weights, perturbed = problem(shift_old=0.05)
    for name, untouched in (("without_vm", ("beta_mean", "beta_cov")),
                            ("without_kl", ("beta_tilde",))):
        m = MStep(MStepConfig.ablation(name, iterations=3))
        m.load_state_dict({k: torch.tensor(1.0) for k in MStep.MULTIPLIERS})
        learner = copy.deepcopy(actor)
        out = m.update(learner, old, torch.optim.SGD(learner.parameters(), lr=1e-3), states,
                       actions, weights, perturbed)
        for key in untouched:
            assert out[key] == 1.0, (name, key)
        assert not math.isnan(out["kl_adv"])


# -- learning does what the MLE asks --------------------------------------------

def test_m_step_increases_the_weighted_likelihood_and_moves_the_mean():
    actor, old, states, actions, weights, _ = problem()
    with torch.no_grad():
        mean0 = actor.mean_action(states)
        ll0 = expected_log_lik(actor.distribution(states).to_torch(), actions, weights)
    m = MStep(MStepConfig(iterations=10))
    m.update(actor, old, torch.optim.Adam(actor.parameters(), lr=1e-3), states, actions, weights)
    with torch.no_grad():
        ll1 = expected_log_lik(actor.distribution(states).to_torch(), actions, weights)
        mean1 = actor.mean_action(states)
    assert ll1 > ll0
    assert float((mean1 - mean0)[:, 0].mean()) > 0   # q* favours a large first action


def smoothness(actor, states, perturbed):
    """E_s KL(pi(.|s) || pi(.|nu(s))) of the current policy."""
    with torch.no_grad():
        return float(kl_full(actor.distribution(states), actor.distribution(perturbed)).mean())


def test_adversarial_kl_term_pulls_the_corrupted_policy_toward_the_benign_one():
    actor, old, states, actions, weights, perturbed = problem()
    with torch.no_grad():
        kl_before = float(kl_full(old.distribution(states), actor.distribution(perturbed)).mean())
    only_kl = MStepConfig(iterations=20, vanilla_step=False, adversarial_kl=True, xi_adv=1e-4)
    out = MStep(only_kl).update(actor, old, torch.optim.Adam(actor.parameters(), lr=1e-3), states,
                                actions, weights, perturbed)
    assert out["kl_adv"] < 0.5 * kl_before and out["beta_tilde"] > 0


def test_robust_m_step_gives_a_smoother_policy_than_the_vanilla_one():
    results = {}
    for name, cfg in (("cvpo", MStepConfig(iterations=20)),
                      # a strong multiplier (the full-KL settings, Eq. 65) shows the mechanism
                      ("safer-strong", MStepConfig.safer(iterations=20, xi_adv=1e-4,
                                                         lr_beta_tilde=320.0, beta_tilde_max=32.0,
                                                         beta_tilde_schedule="dual")),
                      ("safer", MStepConfig.safer(iterations=20, xi_adv=1e-4))):
        actor, old, states, actions, weights, perturbed = problem()
        MStep(cfg).update(actor, old, torch.optim.Adam(actor.parameters(), lr=1e-3), states,
                          actions, weights, perturbed if cfg.robust else None)
        results[name] = smoothness(actor, states, perturbed)
    assert results["safer-strong"] < 0.8 * results["cvpo"]
    assert results["safer"] < results["cvpo"]        # the default, fixed 0.64, is gentler


def test_gradient_clipping_bounds_the_step():
    actor, old, states, actions, weights, _ = problem(shift_old=0.05)
    before = torch.nn.utils.parameters_to_vector(actor.parameters()).detach().clone()
    m = MStep(MStepConfig(iterations=1, max_grad_norm=0.01))
    m.update(actor, old, torch.optim.SGD(actor.parameters(), lr=1.0), states, actions, weights)
    step = torch.nn.utils.parameters_to_vector(actor.parameters()).detach() - before
    assert 0 < float(step.norm()) <= 0.01 + 1e-6


# -- checkpoints and bad input ---------------------------------------------------

def test_multipliers_round_trip_through_torch_weights_only():
    m = MStep(MStepConfig.safer())
    m.load_state_dict({"beta": torch.tensor(1.5), "beta_mean": torch.tensor(0.25),
                       "beta_cov": torch.tensor(7.0), "beta_tilde": torch.tensor(2.0)})
    blob = io.BytesIO()
    torch.save(m.state_dict(), blob)
    blob.seek(0)
    m2 = MStep(MStepConfig.safer())
    m2.load_state_dict(torch.load(blob, weights_only=True))
    # a checkpoint written before beta_tilde_cov existed reads it as 0
    assert {k: float(v) for k, v in m2.state_dict().items()} == \
        {"beta": 1.5, "beta_mean": 0.25, "beta_cov": 7.0, "beta_tilde": 2.0, "beta_tilde_cov": 0.0}
    m2.reset()      # 0, but a fixed beta-tilde (the default) holds its value from the start
    assert {k: float(v) for k, v in m2.state_dict().items()} == \
        {"beta": 0.0, "beta_mean": 0.0, "beta_cov": 0.0, "beta_tilde": 0.64, "beta_tilde_cov": 0.0}
    dual = MStep(MStepConfig.safer(beta_tilde_schedule="dual"))
    assert all(float(v) == 0 for v in dual.state_dict().values())
    with pytest.raises(ValueError, match="beta_tilde"):
        m2.load_state_dict({"beta": torch.tensor(1.0)})


def test_update_rejects_bad_batches():
    actor, old, states, actions, weights, perturbed = problem()
    opt = torch.optim.SGD(actor.parameters(), lr=1e-3)
    vanilla, robust = MStep(MStepConfig()), MStep(MStepConfig.safer())
    with pytest.raises(ValueError, match="rows summing to 1"):
        vanilla.update(actor, old, opt, states, actions, 2 * weights)
    negative = torch.zeros_like(weights)
    negative[:, 0], negative[:, 1] = 1.5, -0.5          # rows sum to 1, one weight < 0
    with pytest.raises(ValueError, match="non-negative"):
        vanilla.update(actor, old, opt, states, actions, negative)
    bad = states.clone()
    bad[0, 0] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        vanilla.update(actor, old, opt, bad, actions, weights)
    with pytest.raises(ValueError, match="perturbed_states"):
        robust.update(actor, old, opt, states, actions, weights)
    with pytest.raises(ValueError, match="perturbed_states"):
        vanilla.update(actor, old, opt, states, actions, weights, perturbed)
    with pytest.raises(ValueError, match="shape"):
        robust.update(actor, old, opt, states, actions, weights, perturbed[:-1])
    with pytest.raises(ValueError, match="snapshot"):
        vanilla.update(actor, actor, opt, states, actions, weights)
    with pytest.raises(ValueError):
        vanilla.update(actor, old, opt, states, actions[:-1], weights)


@pytest.mark.parametrize("kwargs", [dict(xi=0.0), dict(xi_adv=-1.0), dict(iterations=0),
                                    dict(vanilla_kl="reverse"), dict(beta_max=math.nan),
                                    dict(beta_max=-1.0), dict(lr_beta=math.inf),
                                    dict(max_grad_norm=0.0),
                                    dict(vanilla_step=False, adversarial_mle=False,
                                         adversarial_kl=False)])
def test_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError):
        MStepConfig(**kwargs)


def test_numpy_weights_from_the_e_step_are_accepted():
    actor, old, states, actions, weights, _ = problem()
    a, b = copy.deepcopy(actor), copy.deepcopy(actor)
    out_t = MStep().update(a, old, torch.optim.SGD(a.parameters(), lr=1e-2), states, actions, weights)
    out_n = MStep().update(b, old, torch.optim.SGD(b.parameters(), lr=1e-2), states, actions,
                           weights.double().numpy())
    assert out_n["kl_mean"] == pytest.approx(out_t["kl_mean"], rel=1e-5)
    with pytest.raises(TypeError):
        MStep().update(b, old, torch.optim.SGD(b.parameters(), lr=1e-2), states, actions,
                       weights.tolist())


def test_adversarial_mle_form_is_validated():
    with pytest.raises(ValueError, match=r"adversarial_mle_form.*'decoupled', 'full'.*'both'"):
        MStepConfig.safer(adversarial_mle_form="both")


def _particles_around(n: int, k: int):
    """n benign means m0, k particles around each (sd 0.3), softmax weights, the old policy."""
    from safer_lit.networks import CholeskyGaussian
    torch.manual_seed(0)
    m0 = torch.randn(n, D_A, dtype=torch.float64)
    actions = m0[:, None] + 0.3 * torch.randn(n, k, D_A, dtype=torch.float64)
    weights = torch.softmax(torch.randn(n, k, dtype=torch.float64), -1)
    old = CholeskyGaussian(m0, 0.3 * torch.eye(D_A, dtype=torch.float64).expand(n, -1, -1))
    return m0, actions, weights, old


def test_decoupled_adversarial_mle_cannot_buy_likelihood_with_a_wider_covariance():
    """The failure the decoupled form fixes, checked at a known optimum: with the mean at
    nu(s) off the particles' centre by d, the full adversarial MLE is maximised by the
    weighted scatter around the *shifted* mean (which contains d d^T), the decoupled one
    by the scatter around the benign mean, which does not grow with d."""
    from safer_lit.networks import CholeskyGaussian
    m0, actions, weights, old = _particles_around(4, 64)
    m1 = m0 + torch.tensor([2.0, -1.0], dtype=torch.float64)      # the attack moved the mean

    def scatter(centre):
        x = actions - centre[:, None]
        return torch.einsum("nk,nki,nkj->nij", weights, x, x)

    for form, centre in (("full", m1), ("decoupled", m0)):
        m = MStep(MStepConfig.safer(adversarial_mle_form=form))
        L = torch.linalg.cholesky(scatter(centre)).requires_grad_(True)
        value = m._adversarial_mle(old, CholeskyGaussian(m1, L), actions, weights)
        (grad,) = torch.autograd.grad(value, L)
        assert float(grad.abs().max()) < 1e-8, (form, grad)      # the optimum
    full_opt, decoupled_opt = scatter(m1), scatter(m0)
    assert bool((torch.linalg.det(full_opt) > 10 * torch.linalg.det(decoupled_opt)).all())


def test_decoupled_adversarial_kl_cannot_be_lowered_by_widening():
    """With the means apart, the full KL falls as the covariance at nu(s) grows (the
    loophole); the decoupled sum is stationary at the old covariance (its minimum)."""
    from safer_lit.networks import CholeskyGaussian
    n = 5
    m0 = torch.randn(n, D_A, dtype=torch.float64)
    L0 = 0.3 * torch.eye(D_A, dtype=torch.float64).expand(n, -1, -1)
    old = CholeskyGaussian(m0, L0)
    m1 = m0 + 0.5                                              # the attack moved the mean
    slopes = {}
    for form in ("full", "decoupled"):
        m = MStep(MStepConfig.safer(adversarial_kl_form=form))
        log_scale = torch.zeros((), dtype=torch.float64, requires_grad=True)
        kl = m._adversarial_kl(old, CholeskyGaussian(m1, L0 * log_scale.exp()))
        (slopes[form],) = torch.autograd.grad(kl, log_scale)
    assert float(slopes["full"]) < -0.1                          # widening lowers the full KL
    assert abs(float(slopes["decoupled"])) < 1e-12               # ... but not the decoupled one
    with pytest.raises(ValueError, match=r"adversarial_kl_form.*'decoupled', 'full', 'separate'"):
        MStepConfig.safer(adversarial_kl_form="sum")


def test_mean_form_adversarial_mle_leaves_the_covariance_alone():
    """``adversarial_mle_form="mean"``: the term's gradient reaches the Cholesky head only
    through the shared trunk, never through the covariance it outputs (the covariance part
    of the decoupled form is what widened SAFER's policy, mstep docstring)."""
    from safer_lit.networks import CholeskyGaussian
    n = 4
    m0, actions, weights, old = _particles_around(n, 16)
    mean = (m0 + 0.5).requires_grad_(True)
    L = (0.7 * torch.eye(D_A, dtype=torch.float64).expand(n, -1, -1)).clone().requires_grad_(True)
    value = MStep(MStepConfig.safer(adversarial_mle_form="mean"))._adversarial_mle(
        old, CholeskyGaussian(mean, L), actions, weights)
    g_mean, g_L = torch.autograd.grad(value, (mean, L), allow_unused=True)
    assert g_L is None or float(g_L.abs().max()) == 0.0
    # the mean is pulled to the q*-weighted mean of the particles (its optimum)
    target = (weights[..., None] * actions).sum(1)
    assert bool(((g_mean * (target - mean.detach())).sum(-1) > 0).all())


def test_uncapped_multiplier_grows_past_the_public_cap():
    """``beta_mean_max=inf`` is Eq. (64) as written: with the KL held above its bound, the
    multiplier keeps rising by alpha (KL - xi) per iteration instead of stopping at 3.2."""
    actor, old, states, actions, weights, _ = problem(dtype=torch.float64, shift_old=0.5)
    caps = {}
    for cap in (3.2, math.inf):
        a = copy.deepcopy(actor)
        m = MStep(MStepConfig(iterations=20, xi=1e-6, beta_mean_max=cap))
        m.update(a, old, torch.optim.SGD(a.parameters(), lr=1e-9), states, actions, weights)
        caps[cap] = float(m.beta_mean)
    assert caps[3.2] == pytest.approx(3.2)
    assert caps[math.inf] > 3.2


# -- beta-tilde schedules and the pre-attack M-step (issue 20) ------------------------------

def test_beta_tilde_schedules_give_their_values():
    fixed = MStep(MStepConfig.safer(beta_tilde_schedule="fixed", beta_tilde_value=0.64))
    assert [fixed.beta_tilde_at(k) for k in (0, 10, 500)] == [0.64, 0.64, 0.64]
    step = MStep(MStepConfig.safer(beta_tilde_schedule="step", beta_tilde_value=0.64,
                                   beta_tilde_every=25, beta_tilde_max=3.2))
    got = [step.beta_tilde_at(k) for k in (-3, 0, 24, 25, 49, 50, 99, 100, 1000)]
    assert got == pytest.approx([0.64, 0.64, 0.64, 1.28, 1.28, 1.92, 2.56, 3.2, 3.2])
    assert float(fixed.beta_tilde) == 0.64 and float(step.beta_tilde) == 0.64   # from the start
    step.schedule_beta_tilde(30)
    assert float(step.beta_tilde) == pytest.approx(1.28)
    cvpo = MStep(MStepConfig.cvpo(beta_tilde_schedule="fixed"))
    cvpo.schedule_beta_tilde(30)                    # a no-op: no adversarial KL to weigh
    assert float(cvpo.beta_tilde) == 0.0
    dual = MStep(MStepConfig.safer(beta_tilde_schedule="dual"))
    dual.schedule_beta_tilde(30)                    # a no-op: Eq. (65) sets it
    assert float(dual.beta_tilde) == 0.0
    with pytest.raises(ValueError, match="dual"):
        dual.beta_tilde_at(0)
    with pytest.raises(ValueError, match=r"beta_tilde_schedule.*'dual', 'fixed', 'step'.*'ramp'"):
        MStepConfig.safer(beta_tilde_schedule="ramp")
    with pytest.raises(ValueError, match="beta_tilde_every"):
        MStepConfig.safer(beta_tilde_every=0)


@pytest.mark.parametrize("form", ["full", "separate"])
def test_a_scheduled_beta_tilde_is_held_over_the_m_step(form):
    actor, old, states, actions, weights, perturbed = problem(shift_old=0.3)
    m = MStep(MStepConfig.safer(beta_tilde_schedule="fixed", beta_tilde_value=0.7,
                                adversarial_kl_form=form, iterations=3))
    m.schedule_beta_tilde(0)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    out = m.update(actor, old, opt, states, actions, weights, perturbed_states=perturbed)
    assert out["beta_tilde"] == pytest.approx(0.7)   # not moved by Eq. (65)


@pytest.mark.parametrize("impl", ["terms", "fused"])
def test_without_the_adversarial_terms_the_robust_m_step_is_the_vanilla_one_bitwise(impl):
    actor, old, states, actions, weights, perturbed = problem(shift_old=0.3)
    a2 = copy.deepcopy(actor)
    robust = MStep(MStepConfig.safer(iterations=3, loss_impl=impl))
    vanilla = MStep(MStepConfig.cvpo(iterations=3, loss_impl=impl))
    beta_tilde = float(robust.beta_tilde)
    o1 = robust.update(actor, old, torch.optim.Adam(actor.parameters(), lr=1e-2), states, actions,
                       weights, adversarial=False)
    o2 = vanilla.update(a2, old, torch.optim.Adam(a2.parameters(), lr=1e-2), states, actions,
                        weights)
    for p, q in zip(actor.parameters(), a2.parameters()):
        assert torch.equal(p, q)
    assert math.isnan(o1["kl_adv"]) and o1["beta_tilde"] == beta_tilde and o1["loss"] == o2["loss"]
    with pytest.raises(ValueError, match="without an adversarial term"):
        robust.update(actor, old, torch.optim.Adam(actor.parameters()), states, actions, weights,
                      perturbed_states=perturbed, adversarial=False)


# -- the terms of Eq. (62) without a step (MStep.terms) ------------------------------

STARTING_MULTIPLIERS = {"beta": torch.tensor(2.0), "beta_mean": torch.tensor(0.7),
                        "beta_cov": torch.tensor(5.0), "beta_tilde": torch.tensor(3.0),
                        "beta_tilde_cov": torch.tensor(4.0)}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_terms_loss_is_the_loss_update_minimises(name):
    """terms() reports, bit for bit, the loss and multiplier step of update's first iteration
    under loss_impl="terms" (its code path), with beta-tilde by Eq. (65), and changes neither
    the policy nor the multipliers."""
    cfg = MStepConfig(**{**CONFIGS[name].to_dict(), "iterations": 1, "loss_impl": "terms",
                         "beta_tilde_schedule": "dual"})
    actor, old, states, actions, weights, perturbed = problem(shift_old=0.05)
    nu = perturbed if cfg.robust else None
    m = MStep(cfg)
    m.load_state_dict(STARTING_MULTIPLIERS)
    before = [p.detach().clone() for p in actor.parameters()]
    terms = m.terms(actor, old, states, actions, weights, nu)
    assert all(torch.equal(p, q) for p, q in zip(before, actor.parameters()))
    assert m.state_dict() == {k: v.double() for k, v in STARTING_MULTIPLIERS.items()}
    for key, value in STARTING_MULTIPLIERS.items():
        assert terms[key] == float(value)
    out = m.update(actor, old, torch.optim.Adam(actor.parameters(), lr=1e-3), states, actions,
                   weights, nu)
    assert terms["loss"] == out["loss"]
    for key in MStep.MULTIPLIERS:
        assert terms[f"{key}_next"] == out[key], key


@pytest.mark.parametrize("name", ["cvpo-decoupled", "cvpo-full", "safer",
                                  "safer-separate-adversarial-kl", "safer-stop-gradient",
                                  "without_vm"])
def test_terms_are_the_terms_of_eq_62(name):
    """Each term against torch.distributions, and L = -loss + the multipliers times their bounds."""
    cfg = CONFIGS[name]
    actor, old, states, actions, weights, perturbed = problem(dtype=torch.float64, shift_old=0.05)
    m = MStep(cfg)
    m.load_state_dict(STARTING_MULTIPLIERS)
    t = m.terms(actor, old, states, actions, weights, perturbed if cfg.robust else None)
    stepped = MStep(cfg)
    stepped.load_state_dict({k: torch.tensor(t[f"{k}_next"], dtype=torch.float64)
                            for k in MStep.MULTIPLIERS})
    with torch.no_grad():
        ref = reference_loss(cfg, stepped, actor, old, states, actions, weights,
                             perturbed if cfg.robust else None)
        o, n = old.distribution(states), actor.distribution(states)
        a = actor.distribution(perturbed)
        r = n if cfg.stop_gradient else o
    assert t["loss"] == pytest.approx(float(ref), rel=1e-10)
    assert t["mle"] == pytest.approx(float(expected_log_lik(mvn(n.mean, n.scale_tril), actions,
                                                            weights)), rel=1e-10)
    assert t["mle_mean"] == pytest.approx(float(expected_log_lik(mvn(n.mean, o.scale_tril),
                                                                 actions, weights)), rel=1e-10)
    assert t["kl"] == pytest.approx(float(kl_divergence(mvn(o.mean, o.scale_tril),
                                                        mvn(n.mean, n.scale_tril)).mean()), rel=1e-10)
    assert t["kl_mean"] == pytest.approx(float(kl_divergence(mvn(o.mean, o.scale_tril),
                                                             mvn(n.mean, o.scale_tril)).mean()), rel=1e-10)
    if cfg.robust:
        assert t["kl_adv_full"] == pytest.approx(float(kl_divergence(
            mvn(r.mean, r.scale_tril), mvn(a.mean, a.scale_tril)).mean()), rel=1e-10)
        assert t["kl_adv_cov"] == pytest.approx(float(kl_divergence(
            mvn(r.mean, r.scale_tril), mvn(r.mean, a.scale_tril)).mean()), rel=1e-10)
    else:
        assert math.isnan(t["kl_adv"]) and math.isnan(t["mle_adv"])
    bounds = {"beta": cfg.xi, "beta_mean": cfg.xi, "beta_cov": cfg.xi_cov,
              "beta_tilde": cfg.xi_adv, "beta_tilde_cov": cfg.xi_cov}
    active = {"cvpo-decoupled": ["beta_mean", "beta_cov"], "cvpo-full": ["beta"],
              "safer": ["beta_mean", "beta_cov", "beta_tilde"],
              "safer-separate-adversarial-kl": ["beta_mean", "beta_cov", "beta_tilde",
                                                "beta_tilde_cov"],
              "safer-stop-gradient": ["beta_mean", "beta_cov", "beta_tilde"],
              "without_vm": ["beta_tilde"]}[name]
    assert t["lagrangian"] == pytest.approx(
        -t["loss"] + sum(t[f"{k}_next"] * bounds[k] for k in active), rel=1e-12)


def test_terms_at_the_anchor_have_zero_vanilla_kl_and_rejects_what_update_rejects():
    actor, old, states, actions, weights, perturbed = problem()   # pi_theta = pi_theta_i
    m = MStep(MStepConfig.safer(beta_tilde_schedule="dual"))
    t = m.terms(actor, old, states, actions, weights, perturbed)
    assert t["kl"] == t["kl_mean"] == t["kl_cov"] == 0.0
    assert t["mle"] == t["mle_mean"] == t["mle_cov"]
    assert t["kl_adv"] > 0
    # Eq. (64) from KL = 0: beta_mean <- clip(0 - lr (xi - 0), 0) = 0; Eq. (65) from kl_adv
    assert t["beta_mean_next"] == 0.0
    assert t["beta_tilde_next"] == pytest.approx(
        min(m.config.beta_tilde_max, max(0.0, m.config.lr_beta_tilde * (t["kl_adv"] - m.config.xi_adv))))
    with pytest.raises(ValueError, match="needs perturbed_states"):
        m.terms(actor, old, states, actions, weights)
    with pytest.raises(ValueError, match="separate snapshot"):
        m.terms(actor, actor, states, actions, weights, perturbed)
    with pytest.raises(TypeError, match="adversarial must be a bool"):
        m.terms(actor, old, states, actions, weights, perturbed, adversarial=1)
    vanilla = m.terms(actor, old, states, actions, weights, adversarial=False)
    assert math.isnan(vanilla["kl_adv"]) and vanilla["beta_tilde_next"] == 0.0

def test_fused_loss_is_validated_and_the_default():
    with pytest.raises(ValueError, match=r"loss_impl must be one of \['terms', 'fused', 'compiled'\]"):
        MStepConfig(loss_impl="fast")
    assert MStepConfig().loss_impl == MStepConfig.safer(stop_gradient=True).loss_impl == "fused"


def _run(cfg, iterations=6, updates=3, dtype=torch.float64):
    actor, old, states, actions, weights, perturbed = problem(dtype=dtype, shift_old=0.05)
    m = MStep(cfg)
    opt = torch.optim.Adam(actor.parameters(), lr=2e-3)
    outs = [m.update(actor, old, opt, states, actions, weights,
                     perturbed if cfg.robust else None) for _ in range(updates)]
    return actor, m, outs


@pytest.mark.parametrize("schedule", ["dual", "fixed"])    # Eq. (65), and the adopted weight
@pytest.mark.parametrize("name", list(CONFIGS))
def test_fused_m_step_follows_the_term_by_term_one(name, schedule):
    """Several M-steps (Adam; the multipliers moving by Eq. 64, and beta-tilde by Eq. 65 or
    held fixed) of loss_impl='fused' follow loss_impl='terms' in float64: parameters,
    multipliers and diagnostics agree to rounding."""
    base = {**CONFIGS[name].to_dict(), "iterations": 6, "beta_tilde_schedule": schedule}
    a_terms, m_terms, o_terms = _run(MStepConfig(**{**base, "loss_impl": "terms"}))
    a_fused, m_fused, o_fused = _run(MStepConfig(**{**base, "loss_impl": "fused"}))
    for p, q in zip(a_terms.parameters(), a_fused.parameters()):
        torch.testing.assert_close(q, p, rtol=1e-9, atol=1e-11)
    for name_ in MStep.MULTIPLIERS:
        assert float(getattr(m_fused, name_)) == pytest.approx(float(getattr(m_terms, name_)),
                                                              rel=1e-9, abs=1e-12)
    for key in ("loss", "mle", "mle_adv", "kl", "kl_adv"):
        x, y = o_terms[-1][key], o_fused[-1][key]
        assert (math.isnan(x) and math.isnan(y)) or y == pytest.approx(x, rel=1e-8, abs=1e-12)


def test_fused_m_step_runs_before_the_attack_as_the_vanilla_one():
    """adversarial=False under loss_impl='fused' is the vanilla M-step of the same config."""
    actor, old, states, actions, weights, _ = problem(dtype=torch.float64, shift_old=0.05)
    twin = copy.deepcopy(actor)
    robust = MStep(MStepConfig.safer(loss_impl="fused"))
    vanilla = MStep(MStepConfig.cvpo(loss_impl="fused"))
    robust.update(actor, old, torch.optim.SGD(actor.parameters(), lr=1e-2), states, actions,
                  weights, adversarial=False)
    vanilla.update(twin, old, torch.optim.SGD(twin.parameters(), lr=1e-2), states, actions, weights)
    for p, q in zip(actor.parameters(), twin.parameters()):
        assert torch.equal(p, q)
