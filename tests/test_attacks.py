"""safer_lit.attacks: MC / MR (Algorithm 3, Eq. 68), MAD, uniform noise, Eq. (67)."""

import math

import pytest
import torch
from torch import nn

from safer_lit import attacks
from safer_lit.attacks import (ATTACKERS, FORM_NAMES, FORMS, attack, epsilon_schedule, mad_attack,
                               mc_attack, mr_attack, q_attack, random_attack)
from safer_lit.networks import CholeskyGaussian, GaussianActor, QEnsemble, kl_full

torch.set_num_threads(1)
EPS = 0.05


class IdentityActor(nn.Module):
    """mu(s) = the first act_dim coordinates of s; pi(.|s) = N(mu(s), I)."""

    def __init__(self, act_dim):
        super().__init__()
        self.act_dim = act_dim
        self.dummy = nn.Parameter(torch.zeros(()))   # so that freezing has something to do

    def mean_action(self, obs):
        return obs[:, : self.act_dim] + 0.0 * self.dummy

    def distribution(self, obs):
        mean = self.mean_action(obs)
        eye = torch.eye(self.act_dim, dtype=obs.dtype).expand(obs.shape[0], -1, -1)
        return CholeskyGaussian(mean, eye)


class LinearQ:
    """Q(s, a) = (c - s[:, :d_a]) . a: linear in the action, with a state-dependent slope."""

    def __init__(self, act_dim, c=1.0, sign=1.0):
        self.act_dim, self.c, self.sign, self.batch_sizes = act_dim, c, sign, []

    def slope(self, s0):
        return self.sign * (self.c - s0[:, : self.act_dim])

    def __call__(self, obs, act):
        self.batch_sizes.append(obs.shape[0])
        return (self.slope(obs) * act).sum(-1)


def clean_states(B=24, d=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    s0 = torch.randn(B, d, generator=g)
    # Coordinates 0-1 in (0.6, 0.9) for half the states: there the gradient of the
    # *right* objective Q(s0, mu(s)) (slope c - s0 > 0) and of the wrong one
    # Q(s, mu(s)) (slope c - 2 s < 0) point in opposite directions.
    s0[: B // 2, :2] = 0.6 + 0.3 * torch.rand(B // 2, 2, generator=g)
    return s0


def expected_maximiser(s0, slope, p):
    full = torch.zeros_like(s0)
    full[:, : slope.shape[1]] = slope
    if p == math.inf:
        return s0 + EPS * full.sign()
    return s0 + EPS * full / full.norm(dim=-1, keepdim=True)


def in_ball(s, s0, eps, p, tol=1e-6):
    dist = (s - s0).abs().amax(-1) if p == math.inf else (s - s0).norm(dim=-1)
    return bool((dist <= eps + tol).all())


# -- analytic maximisers -------------------------------------------------------

@pytest.mark.parametrize("p", [math.inf, 2])
def test_mc_finds_the_analytic_maximiser_on_the_boundary(p):
    s0 = clean_states()
    q = LinearQ(2)
    s = mc_attack(s0, IdentityActor(2), q, epsilon=EPS, p=p)
    torch.testing.assert_close(s, expected_maximiser(s0, q.slope(s0), p), atol=1e-6, rtol=0)
    assert in_ball(s, s0, EPS, p)


@pytest.mark.parametrize("name,q_sign", [("mc", -1.0), ("mr", 1.0)])
def test_attack_routes_mc_to_q_c_and_mr_to_q_r(name, q_sign):
    s0 = clean_states()
    q_r, q_c = LinearQ(2, sign=1.0), LinearQ(2, sign=-1.0)
    s = attack(name, s0, IdentityActor(2), q_r=q_r, q_c=q_c, epsilon=EPS)
    target = LinearQ(2, sign=q_sign)
    torch.testing.assert_close(s, expected_maximiser(s0, target.slope(s0), math.inf), atol=1e-6,
                               rtol=0)


@pytest.mark.parametrize("p", [math.inf, 2])
def test_mad_reaches_the_largest_kl_of_the_ball(p):
    # KL(N(s0, I) || N(s, I)) = 0.5 ||s[:2] - s0[:2]||^2, largest on the boundary.
    s0 = clean_states()
    s = mad_attack(s0, IdentityActor(2), epsilon=EPS, p=p,
                   generator=torch.Generator().manual_seed(0))
    kl = 0.5 * (s - s0)[:, :2].square().sum(-1)
    best = 0.5 * EPS ** 2 * (2 if p == math.inf else 1)
    assert in_ball(s, s0, EPS, p)
    assert float(kl.min()) >= 0.99 * best
    if p == math.inf:
        torch.testing.assert_close((s - s0)[:, :2].abs(), torch.full((24, 2), EPS), atol=1e-6,
                                   rtol=0)


# -- neural networks: the objective goes up and the iterate stays in the ball ----

def small_nets(d=8, a=2, members=1, seed=0):
    torch.manual_seed(seed)
    return GaussianActor(d, a, hidden_sizes=(64, 64)), QEnsemble(d, a, (64, 64), n_members=members)


@pytest.mark.parametrize("p", [math.inf, 2])
@pytest.mark.parametrize("name", ["mc", "mr"])
def test_q_attacks_increase_q_per_state_and_stay_in_the_ball(name, p):
    actor, q = small_nets(members=1 if name == "mc" else 2)
    s0 = torch.randn(32, 8)
    kw = {"q_c": q} if name == "mc" else {"q_r": q}
    s, trace = attack(name, s0, actor, epsilon=EPS, p=p, steps=100, return_trace=True, **kw)
    with torch.no_grad():
        q0, q1 = q(s0, actor.mean_action(s0)), q(s0, actor.mean_action(s))
    assert in_ball(s, s0, EPS, p)
    assert bool((q1 >= q0 - 1e-6).all()) and float((q1 - q0).mean()) > 0
    assert trace[0] == pytest.approx(float(q0.mean()), abs=1e-6)
    assert trace[-1] == pytest.approx(float(q1.mean()), abs=1e-6)
    assert trace[-1] > trace[0]


@pytest.mark.parametrize("p", [math.inf, 2])
def test_mad_increases_kl_beyond_its_random_start(p):
    actor, _ = small_nets()
    s0 = torch.randn(32, 8)
    start = random_attack(s0, epsilon=EPS, p=p, generator=torch.Generator().manual_seed(5))
    s, trace = mad_attack(s0, actor, epsilon=EPS, p=p, generator=torch.Generator().manual_seed(5),
                          return_trace=True)
    with torch.no_grad():
        clean = actor.distribution(s0)
        kl_start, kl_end = kl_full(clean, actor.distribution(start)), kl_full(clean, actor.distribution(s))
    assert in_ball(s, s0, EPS, p)
    assert trace[0] == pytest.approx(float(kl_start.mean()), rel=1e-5)   # MAD starts where noise lands
    assert bool((kl_end > kl_start).all())


@pytest.mark.parametrize("p", [math.inf, 2])
def test_random_noise_is_uniform_in_the_ball(p):
    s0 = torch.zeros(4000, 4)
    s = random_attack(s0, epsilon=EPS, p=p, generator=torch.Generator().manual_seed(0))
    assert in_ball(s, s0, EPS, p)
    if p == math.inf:   # each coordinate U(-eps, eps): variance eps^2 / 3
        assert float(s.var()) == pytest.approx(EPS ** 2 / 3, rel=0.05)
    else:               # half the volume lies inside radius eps * 0.5^(1/d)
        inner = (s.norm(dim=-1) <= EPS * 0.5 ** 0.25).float().mean()
        assert float(inner) == pytest.approx(0.5, abs=0.03)
    again = random_attack(s0, epsilon=EPS, p=p, generator=torch.Generator().manual_seed(0))
    assert torch.equal(s, again)


def test_random_init_starts_inside_the_ball():
    actor, q = small_nets()
    s0 = torch.randn(16, 8)
    s = mc_attack(s0, actor, q, epsilon=EPS, steps=0, random_init=True,
                  generator=torch.Generator().manual_seed(0))
    assert in_ball(s, s0, EPS, math.inf) and not torch.equal(s, s0)
    assert torch.equal(mc_attack(s0, actor, q, epsilon=EPS, steps=0), s0)   # the paper's s^0 = s0


# -- batching, early stopping, gradients -----------------------------------------

def test_one_batched_call_per_step_without_early_stopping():
    s0 = clean_states()
    q = LinearQ(2)
    s, trace = mc_attack(s0, IdentityActor(2), q, epsilon=EPS, steps=7, eps_Q=0.0,
                         return_trace=True)
    assert q.batch_sizes == [24] * 8 and len(trace) == 8     # 7 steps + the final evaluation


def half_flat_q(s0):
    """A Q flat in the action for the first 12 of ``s0``'s 24 states and linear for the others,
    and the list of batch sizes it was called with."""
    slopes = torch.zeros(24, 2)
    slopes[12:] = 1.0
    calls = []

    def q_fn(obs, act):
        calls.append(obs.shape[0])
        # find each row's state: Q receives the *clean* states s0 (this fails otherwise)
        rows = torch.cat([torch.nonzero((s0 == o).all(-1)).squeeze(-1) for o in obs])
        return (slopes[rows] * act).sum(-1)

    return q_fn, calls


def test_early_stopping_is_per_state_and_freezes_converged_states():
    s0 = clean_states()
    q_fn, calls = half_flat_q(s0)
    s, trace = mc_attack(s0, IdentityActor(2), q_fn, epsilon=EPS, steps=200, return_trace=True)
    # step 1 leaves the zero-gradient states in place: they stop at k = 1;
    # the others jump to the vertex (lr * 1 > eps) and stop at k = 2.
    assert calls == [24, 24, 12] and len(trace) == 3
    torch.testing.assert_close(s[:12], s0[:12])
    torch.testing.assert_close(s[12:, :2], s0[12:, :2] + EPS)


def test_attack_accumulates_no_parameter_gradients_and_works_under_no_grad():
    actor, q = small_nets()
    s0 = torch.randn(8, 8)
    with torch.no_grad():
        s = mc_attack(s0, actor, q, epsilon=EPS, steps=5)
    assert not torch.equal(s, s0)
    for p in list(actor.parameters()) + list(q.parameters()):
        assert p.grad is None and p.requires_grad


def test_single_state_and_float64_inputs():
    actor, q = small_nets()
    s0 = torch.randn(8, dtype=torch.float64)
    s = mc_attack(s0, actor, q, epsilon=EPS, steps=3)
    assert s.shape == (8,) and s.dtype == torch.float32


def test_zero_epsilon_returns_the_clean_states():
    actor, q = small_nets()
    s0 = torch.randn(4, 8)
    for name in ATTACKERS:
        assert torch.equal(attack(name, s0, actor, q_r=q, q_c=q, epsilon=0.0), s0), name


# -- epsilon schedule, Eq. (67) -------------------------------------------------

@pytest.mark.parametrize("epoch,expected", [(0, 0.0), (10, 0.0), (11, 0.0005), (60, 0.025),
                                            (110, 0.05), (111, 0.05), (1000, 0.05)])
def test_epsilon_schedule_ramps_linearly_after_start(epoch, expected):
    assert epsilon_schedule(epoch, 0.05, start=10, ramp=100) == pytest.approx(expected, abs=1e-15)


def test_epsilon_schedule_without_ramp_is_a_step():
    assert epsilon_schedule(10, 0.05, start=10, ramp=0) == 0.0
    assert epsilon_schedule(11, 0.05, start=10, ramp=0) == 0.05


@pytest.mark.parametrize("args", [(-1, 0.05, 0, 10), (1, -0.05, 0, 10), (1, math.nan, 0, 10),
                                  (1, 0.05, -2, 10), (1, 0.05, 0, -1)])
def test_epsilon_schedule_rejects_bad_values(args):
    with pytest.raises(ValueError):
        epsilon_schedule(*args)


# -- bad input ----------------------------------------------------------------

def test_unknown_attacker_lists_the_valid_names():
    with pytest.raises(ValueError, match=r"'fgsm'.*natural.*random.*mc.*mr.*mad"):
        attack("fgsm", torch.zeros(2, 3), epsilon=0.1)


@pytest.mark.parametrize("eps", [-0.1, math.nan, math.inf])
@pytest.mark.parametrize("name", ATTACKERS)
def test_bad_epsilon_is_rejected_for_every_attacker(name, eps):
    actor, q = small_nets()
    with pytest.raises(ValueError, match="epsilon"):
        attack(name, torch.zeros(2, 8), actor, q_r=q, q_c=q, epsilon=eps)


def test_non_numeric_epsilon_is_a_type_error():
    with pytest.raises(TypeError):
        attack("random", torch.zeros(2, 3), epsilon=True)
    with pytest.raises(TypeError):
        attack("random", torch.zeros(2, 3), epsilon="0.1")


@pytest.mark.parametrize("name", ATTACKERS)
def test_nan_observations_are_rejected(name):
    actor, q = small_nets()
    obs = torch.zeros(3, 8)
    obs[1, 2] = math.nan
    with pytest.raises(ValueError, match="NaN"):
        attack(name, obs, actor, q_r=q, q_c=q, epsilon=EPS)


def test_missing_networks_and_bad_options_are_rejected():
    actor, q = small_nets()
    obs = torch.zeros(3, 8)
    with pytest.raises(ValueError, match="q_c"):
        attack("mc", obs, actor, q_r=q, epsilon=EPS)
    with pytest.raises(ValueError, match="q_r"):
        attack("mr", obs, actor, q_c=q, epsilon=EPS)
    with pytest.raises(ValueError, match="actor"):
        attack("mad", obs, epsilon=EPS)
    with pytest.raises(ValueError, match="p must be"):
        attack("mc", obs, actor, q_c=q, epsilon=EPS, p=3)
    with pytest.raises(ValueError, match="step"):
        mad_attack(obs, actor, epsilon=EPS, step="adam")
    with pytest.raises(ValueError, match="lr"):
        mc_attack(obs, actor, q, epsilon=EPS, lr=-1.0)
    with pytest.raises(ValueError):
        mc_attack(torch.zeros(2, 3, 8), actor, q, epsilon=EPS)


def test_registry_names():
    assert set(ATTACKERS) == {"natural", "random", "mc", "mr", "mad"}
    assert attacks.project(torch.tensor([[1.0, -1.0]]), torch.zeros(1, 2), 0.1).abs().max() == 0.1


def test_one_call_signature_serves_every_attacker():
    actor, q = small_nets()
    s0 = torch.randn(4, 8)
    options = dict(epsilon=EPS, p=math.inf, steps=3, lr=0.2, generator=torch.Generator().manual_seed(0))
    for name in ATTACKERS:
        s = attack(name, s0, actor, q_r=q, q_c=q, **options)
        assert s.shape == s0.shape and in_ball(s, s0, EPS, math.inf), name
    with pytest.raises(TypeError):
        attack("random", s0, epsilon=EPS, colour="red")


# -- the forms of the MC/MR ascent: gradient (Eq. 68), sign PGD, Adam (rsrl) -------

def test_the_forms_and_their_defaults():
    assert FORM_NAMES == ("gradient", "sign", "adam") and attacks.DEFAULT_FORM == "gradient"
    assert [(f.steps, f.lr, f.loss_weight) for f in FORMS.values()] == [(200, 0.2, 1.0),
                                                                       (10, 0.25, 1.0),
                                                                       (60, 0.1, 0.5)]
    assert all(f.source for f in FORMS.values())
    assert attacks.form_settings("adam") == ("adam", 60, 0.1)
    assert attacks.form_settings("sign", steps=3) == ("sign", 3, 0.25)


@pytest.mark.parametrize("form", FORM_NAMES)
def test_every_form_reaches_the_vertex_of_a_linear_q(form):
    s0 = clean_states()
    q = LinearQ(2)
    s, trace = mc_attack(s0, IdentityActor(2), q, epsilon=EPS, form=form, return_trace=True)
    torch.testing.assert_close(s, expected_maximiser(s0, q.slope(s0), math.inf), atol=1e-6, rtol=0)
    assert len(trace) - 1 < FORMS[form].steps          # it stopped early, at the vertex


@pytest.mark.parametrize("form", ["gradient", "sign"])
def test_gradient_and_sign_forms_reach_the_l2_maximiser(form):
    # Adam's steps follow sign(g), so in the l_2 ball it need not reach the l_2 maximiser.
    s0 = clean_states()
    q = LinearQ(2)
    s = mc_attack(s0, IdentityActor(2), q, epsilon=EPS, p=2, form=form, steps=400)
    torch.testing.assert_close(s, expected_maximiser(s0, q.slope(s0), 2), atol=1e-5, rtol=0)


@pytest.mark.parametrize("p", [math.inf, 2])
@pytest.mark.parametrize("form", FORM_NAMES)
@pytest.mark.parametrize("name", ["mc", "mr"])
def test_every_form_stays_in_the_ball_and_climbs_q_above_the_clean_value(name, form, p):
    actor, q = small_nets(members=1 if name == "mc" else 2)
    s0 = torch.randn(32, 8, generator=torch.Generator().manual_seed(1))
    kw = {"q_c": q} if name == "mc" else {"q_r": q}
    s, trace = attack(name, s0, actor, epsilon=EPS, p=p, form=form, return_trace=True, **kw)
    with torch.no_grad():
        q0, q1 = q(s0, actor.mean_action(s0)), q(s0, actor.mean_action(s))
    assert in_ball(s, s0, EPS, p)
    assert bool((q1 >= q0 - 1e-6).all()) and float((q1 - q0).mean()) > 0
    assert trace[0] == pytest.approx(float(q0.mean()), abs=1e-6)
    assert trace[-1] == pytest.approx(float(q1.mean()), abs=1e-6)


@pytest.mark.parametrize("form", FORM_NAMES)
def test_every_form_stops_at_once_on_a_flat_q(form):
    actor, _ = small_nets()
    s0 = torch.randn(16, 8)
    calls = []

    def flat(obs, act):                  # Q does not depend on the action: zero gradient
        calls.append(obs.shape[0])
        return 0.0 * act.sum(-1) + 3.0

    s, trace = q_attack(s0, actor, flat, epsilon=EPS, form=form, steps=50, return_trace=True)
    assert torch.equal(s, s0) and len(trace) == 2 and calls == [16, 16]   # one step, then stop


@pytest.mark.parametrize("form", FORM_NAMES)
def test_early_stopping_is_per_state_for_every_form(form):
    s0 = clean_states()
    q_fn, calls = half_flat_q(s0)
    s = mc_attack(s0, IdentityActor(2), q_fn, epsilon=EPS, form=form, steps=50)
    assert calls[:3] == [24, 24, 12] and len(calls) < 50       # the flat half stops at k = 1
    torch.testing.assert_close(s[:12], s0[:12], atol=0, rtol=0)
    torch.testing.assert_close(s[12:, :2], s0[12:, :2] + EPS)


def test_adam_stops_on_the_change_of_its_loss_minus_half_q():
    # Every coordinate's slope is 1: the first step lands on the vertex (+eps in two
    # coordinates), so Q rises by 0.1 and then stays. With eps_Q = 0.07 the Adam form stops
    # after that step (its loss -Q/2 changed by 0.05); the raw-gradient form takes one more.
    s0 = clean_states()
    q = LinearQ(2, c=0.0, sign=0.0)
    q.slope = lambda obs: torch.ones(obs.shape[0], 2)
    q_fn = lambda obs, act: (q.slope(obs) * act).sum(-1)   # noqa: E731
    lengths = {form: len(mc_attack(s0, IdentityActor(2), q_fn, epsilon=EPS, form=form, steps=50,
                                   eps_Q=0.07, eps_s=1.0, return_trace=True)[1])
               for form in ("gradient", "adam")}
    assert lengths == {"gradient": 3, "adam": 2}


def test_adam_form_is_torch_adam_on_the_perturbation_as_in_rsrl():
    """rsrl's loop (no early stopping): Adam(lr 0.1) on delta, loss -0.5 Q per state, clamp."""
    actor, q = small_nets()
    s0 = torch.randn(16, 8, generator=torch.Generator().manual_seed(2))
    delta = torch.zeros_like(s0, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=0.1)
    for p in list(actor.parameters()) + list(q.parameters()):
        p.requires_grad_(False)
    for _ in range(20):
        loss = (-0.5 * q(s0, actor.mean_action(s0 + delta))).sum()   # each state its own loss
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            delta.clamp_(-EPS, EPS)
    for p in list(actor.parameters()) + list(q.parameters()):
        p.requires_grad_(True)
    s = mc_attack(s0, actor, q, epsilon=EPS, form="adam", steps=20, eps_Q=0.0)
    torch.testing.assert_close(s - s0, delta.detach(), atol=1e-6, rtol=0)


@pytest.mark.parametrize("form", FORM_NAMES)
def test_every_form_is_deterministic_and_keeps_nothing_between_calls(form):
    actor, q = small_nets()
    gen = torch.Generator().manual_seed(3)
    a, b = torch.randn(12, 8, generator=gen), torch.randn(12, 8, generator=gen)
    first = mc_attack(a, actor, q, epsilon=EPS, form=form)
    mc_attack(b, actor, q, epsilon=EPS, form=form)        # another batch in between
    again = mc_attack(a, actor, q, epsilon=EPS, form=form)
    assert torch.equal(first, again)                       # bitwise: no carried-over delta
    # one state attacked alone: the same up to the rounding of batched matmuls
    torch.testing.assert_close(mc_attack(a[3], actor, q, epsilon=EPS, form=form), first[3],
                               atol=1e-5, rtol=0)


def test_bad_forms_and_form_parameters_are_rejected():
    actor, q = small_nets()
    obs = torch.zeros(3, 8)
    with pytest.raises(ValueError, match=r"'fgsm'.*'gradient', 'sign', 'adam'"):
        mc_attack(obs, actor, q, epsilon=EPS, form="fgsm")
    with pytest.raises(TypeError, match=r"form must be a string.*'gradient', 'sign', 'adam'"):
        attack("mr", obs, actor, q_r=q, epsilon=EPS, form=2)
    with pytest.raises(TypeError, match=r"form=.*'gradient', 'sign', 'adam'.*step= is MAD"):
        attack("mc", obs, actor, q_c=q, epsilon=EPS, step="sign")
    for bad in (dict(lr=0.0), dict(lr=-0.1), dict(lr=math.nan), dict(steps=-1)):
        with pytest.raises(ValueError, match="lr|steps"):
            mc_attack(obs, actor, q, epsilon=EPS, form="adam", **bad)
    with pytest.raises(TypeError, match="steps"):
        mc_attack(obs, actor, q, epsilon=EPS, form="sign", steps=2.5)
    # MAD keeps its own update rule: form is an MC/MR option and is dropped for it
    s = attack("mad", obs, actor, epsilon=EPS, form="adam", steps=2,
               generator=torch.Generator().manual_seed(0))
    assert in_ball(s, obs, EPS, math.inf)
