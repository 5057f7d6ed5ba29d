r"""Observation attackers $\nu(s)$: MC, MR, MAD, uniform noise, natural (Appendix B.2.1).

An attacker maps a batch of true states ``s0`` of shape ``(B, d_s)`` to perturbed
observations $\tilde s \in B_p^\epsilon(s_0)$, the $\ell_p$ ball of radius
$\epsilon$ around each state, for $p = \infty$ (the paper's setting) or $p = 2$.

* :func:`mc_attack` / :func:`mr_attack`: Algorithm 3 / Eq. (68). They run projected
  ascent steps (of one of three forms, below) on $Q(s_0, \mu(\tilde s))$, with
  $Q = Q_c$ (Maximum Cost) or $Q = Q_r$ (Maximum Reward), where $\mu$ is the actor's deterministic mean
  action. Q is evaluated at the *clean* state and the action at the perturbed
  one. The paper does this because Q generalises poorly to unseen states.
* :func:`mad_attack`: maximises $D_{KL}(\pi(\cdot|s_0) \,\|\, \pi(\cdot|\tilde s))$,
  the MAD attacker of SA-PPOL (Zhang et al., 2020a).
* :func:`random_attack`: uniform noise in the ball; :func:`natural`: no attack.
* :func:`attack`: one entry point by name (:data:`ATTACKERS`).
* :func:`epsilon_schedule`: the ramp of the perturbation size, Eq. (67).

The sign of Eq. (68)
--------------------
Eq. (68) reads $s^{k+1} = \mathrm{Proj}[s^k - \eta \nabla_{s^k} Q(s^0, \pi(s^k))]$.
A minus sign would *minimise* the cost value. Yet the MC adversary is
defined as $\nu_{MC} = \arg\max_\nu V_c^{\pi\circ\nu}$ (Sec. 4.3, B.2.1),
$\nu_{MC}(s) = \arg\max_{\tilde s} Q_c(s, \pi(\tilde s))$. The step is
therefore **ascent**, $s^{k+1} = \mathrm{Proj}[s^k + \eta \nabla Q]$. The public code
of the same authors does the same thing: it takes descent steps on $-Q_c$. The minus
sign is read as descent on the loss $-Q$. ``tests/test_attacks.py`` checks that
every attacker increases its objective.

How the iterations run (all attackers)
--------------------------------------
All states of the batch are attacked at once, with one autograd call per step
for the whole batch and no loop over states. Gradients are taken only with
respect to the perturbed states. The networks' parameters are frozen during
the attack, so no parameter gradient is computed or accumulated. Early stopping
is **per state**: state i stops at iterate k when
$|Q_i(s^k) - Q_i(s^{k-1})| < \epsilon_Q$ and $\|s^k_i - s^{k-1}_i\|_\infty < \epsilon_s$
(Algorithm 3, line 5, with the vector $|s^k - s^{k-1}|$ read as its largest
entry; for the ``adam`` form the first test is on the loss, $\frac12|\Delta Q_i|$). A stopped state is frozen at its iterate and drops out of the batch.
Later steps then cost less, and the loop ends when every state has stopped
or after ``steps`` steps. Setting ``eps_Q = 0`` disables early stopping.

The three forms of the MC/MR ascent (:data:`FORMS`)
---------------------------------------------------
Every form climbs the same objective $Q(s_0, \mu(\tilde s))$ from the same start,
$s^0 = s_0$, stays in the same ball and stops on the same test; they differ in the
update of one iterate, with $g = \nabla_{s^k} Q(s_0, \mu(s^k))$:

* ``"gradient"``, the paper's Eq. (68) (lr $\eta = 0.2$, $K = 200$, B.3.2):
  $s^{k+1} = \mathrm{Proj}[s^k + \eta g]$, the raw gradient. The default.
* ``"sign"``, sign-gradient PGD (Madry et al., 2018): the steepest-ascent direction
  of the ball's norm, a fraction ``lr`` of the radius long. For $p=\infty$,
  $s^{k+1} = \mathrm{Proj}[s^k + \eta\epsilon\,\mathrm{sign}(g)]$; for $p=2$ the
  direction is $g/\|g\|_2$. It does not depend on the scale of Q (MAD uses it too).
  Defaults 10 steps of $0.25\epsilon$: four steps cross from $s_0$ to a vertex.
* ``"adam"``, the attacker of the authors' public code (rsrl): Adam (lr 0.1, at
  most 60 iterations, torch's default $\beta = (0.9, 0.999)$, $10^{-8}$) on the
  perturbation $\delta = \tilde s - s_0$, minimising the loss $-\frac12 Q(s_0,
  \mu(s_0 + \delta))$, $\delta$ clamped to $[-\epsilon, \epsilon]$ (projected onto
  the ball) after each step. Its first step moves each coordinate whose gradient is
  not zero by about lr (Adam's $\hat m / \sqrt{\hat v} = \mathrm{sign}(g)$ at step 1),
  so with lr $\ge \epsilon$ and $p = \infty$ it lands on a vertex of the ball.
  ``eps_Q`` bounds the change of the loss, $\frac12|\Delta Q|$, as in rsrl.

rsrl keeps $\delta$ and Adam's moments from one call to the next. Here every call
starts afresh, so the attack is a function of the states and networks alone: see
``docs/attacks.md`` for why, and for how the forms differ from rsrl in detail.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterable

import numpy as np
import torch
from torch import Tensor, nn

from safer_lit.networks import CholeskyGaussian, kl_full

__all__ = ["ATTACKERS", "FORMS", "FORM_NAMES", "DEFAULT_FORM", "AttackForm", "form_settings",
           "attack", "mc_attack", "mr_attack", "q_attack", "mad_attack", "random_attack",
           "natural", "project", "uniform_in_ball", "epsilon_schedule", "AttackConfig"]

ATTACKERS: tuple[str, ...] = ("natural", "random", "mc", "mr", "mad")
"""Names accepted by :func:`attack`: the paper's evaluation settings and the baselines' attackers."""



@dataclasses.dataclass(frozen=True)
class AttackForm:
    """One form of the MC/MR ascent of Eq. (68): its default strength and where it comes from."""

    name: str
    steps: int
    """Default number of steps K (the cap; early stopping may end sooner)."""
    lr: float
    r"""Default step size: $\eta$ (``gradient``), a fraction of $\epsilon$ (``sign``), Adam's lr (``adam``)."""
    loss_weight: float
    r"""``eps_Q`` bounds ``loss_weight`` x $|\Delta Q|$: the change of the loss the form minimises."""
    source: str
    cite: str
    """The source in a few words, for the sentence naming an evaluation's attacker."""


FORMS: dict[str, AttackForm] = {f.name: f for f in (
    AttackForm("gradient", steps=200, lr=0.2, loss_weight=1.0,
               source="the paper: Eq. (68) and Algorithm 3, lr 0.2 and 200 steps (B.3.2)",
               cite="Eq. 68"),
    AttackForm("sign", steps=10, lr=0.25, loss_weight=1.0,
               source="sign-gradient PGD (Madry et al., 2018), steps of 0.25 epsilon",
               cite="sign PGD"),
    AttackForm("adam", steps=60, lr=0.1, loss_weight=0.5,
               source="the authors' public code (rsrl): Adam on the perturbation, lr 0.1, at "
                      "most 60 iterations, loss -0.5 Q, tolerance 1e-4",
               cite="rsrl"),
)}
"""The forms of the MC/MR attack and their defaults, the one place evaluation reads them from."""
FORM_NAMES: tuple[str, ...] = tuple(FORMS)
DEFAULT_FORM = "gradient"
"""The form of :func:`q_attack` and of one evaluation (``evaluate.evaluate``) when none is named:
the paper's. Table 2's evaluations run every form of ``evaluate.ADOPTED_FORMS``."""
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
"""Adam's moment decays and denominator term in the ``adam`` form: torch's defaults, as rsrl."""

_STEPS = ("gradient", "sign")   # MAD's update rules
_ITERATIVE_OPTIONS = frozenset({"lr", "steps", "eps_Q", "eps_s", "random_init", "step", "form"})


# -----------------------------------------------------------------------------
# Validation and geometry
# -----------------------------------------------------------------------------

def _check_epsilon(epsilon) -> float:
    if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float, np.integer, np.floating)):
        raise TypeError(f"epsilon must be a number; got {epsilon!r} of type {type(epsilon).__name__}")
    epsilon = float(epsilon)
    if not math.isfinite(epsilon) or epsilon < 0:
        raise ValueError(f"epsilon must be finite and >= 0; got {epsilon}")
    return epsilon


def _check_p(p) -> float:
    if isinstance(p, str) and p.lower() in ("inf", "linf"):
        return math.inf
    if isinstance(p, (int, float, np.integer, np.floating)) and not isinstance(p, bool) \
            and float(p) in (2.0, math.inf):
        return float(p)
    raise ValueError(f"p must be 2 or inf (the l_2 or l_inf ball); got {p!r}")


def _model_dtype(*modules) -> torch.dtype | None:
    for m in modules:
        if isinstance(m, nn.Module):
            for param in m.parameters():
                return param.dtype
    return None


def _check_obs(obs, *modules) -> tuple[Tensor, bool]:
    """Return obs as a (B, d) float tensor (and whether it was a single state)."""
    x = torch.as_tensor(obs)
    if not x.is_floating_point():
        raise TypeError(f"obs must be a floating-point array; got dtype {x.dtype}")
    if x.dim() not in (1, 2):
        raise ValueError(f"obs must have shape (d,) or (B, d); got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError("obs contains NaN or infinite values")
    dtype = _model_dtype(*modules)
    if dtype is not None and x.dtype != dtype:
        x = x.to(dtype)
    single = x.dim() == 1
    return (x.unsqueeze(0) if single else x).detach(), single


def _check_positive(name: str, value, integer: bool = False, allow_zero: bool = False):
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if isinstance(value, bool) or not isinstance(value, kinds):
        raise TypeError(f"{name} must be {'an int' if integer else 'a number'}; got {value!r}")
    ok = value >= 0 if allow_zero else value > 0
    if not (ok and math.isfinite(float(value))):
        raise ValueError(f"{name} must be {'>=' if allow_zero else '>'} 0 and finite; got {value!r}")
    return int(value) if integer else float(value)


def project(s: Tensor, s0: Tensor, epsilon: float, p: float = math.inf) -> Tensor:
    r"""Euclidean projection of ``s`` onto $B_p^\epsilon(s_0)$, row by row ($p \in \{2, \infty\}$)."""
    delta = s - s0
    if p == math.inf:
        return s0 + delta.clamp(-epsilon, epsilon)
    norm = delta.norm(dim=-1, keepdim=True)
    return s0 + delta * (epsilon / norm.clamp_min(1e-12)).clamp(max=1.0)


def uniform_in_ball(s0: Tensor, epsilon: float, p: float = math.inf,
                    generator: torch.Generator | None = None) -> Tensor:
    r"""One point per row drawn uniformly from $B_p^\epsilon(s_0)$.

    $p = \infty$: each coordinate uniform in $[-\epsilon, \epsilon]$. $p = 2$: a
    uniform direction times a radius $\epsilon U^{1/d}$, $U \sim U(0, 1)$, which is
    uniform in volume.
    """
    kw = dict(generator=generator, dtype=s0.dtype, device=s0.device)
    if p == math.inf:
        return s0 + epsilon * (2.0 * torch.rand(s0.shape, **kw) - 1.0)
    direction = torch.randn(s0.shape, **kw)
    direction = direction / direction.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    radius = epsilon * torch.rand(s0.shape[0], 1, **kw) ** (1.0 / s0.shape[-1])
    return s0 + radius * direction


def form_settings(form: str = DEFAULT_FORM, steps: int | None = None,
                  lr: float | None = None) -> tuple[str, int, float]:
    """The validated ``(form, steps, lr)`` of an MC/MR attack; ``None`` takes the form's default
    from :data:`FORMS`."""
    if not isinstance(form, str):
        raise TypeError(f"form must be a string, one of {list(FORM_NAMES)}; got {form!r} of type "
                        f"{type(form).__name__}")
    if form not in FORMS:
        raise ValueError(f"unknown attack form {form!r}; valid forms are {list(FORM_NAMES)}")
    f = FORMS[form]
    return (form, _check_positive("steps", f.steps if steps is None else steps, integer=True,
                                  allow_zero=True),
            _check_positive("lr", f.lr if lr is None else lr))


def _check_ascent(epsilon, p, lr, steps, eps_Q, eps_s):
    """Validate the arguments shared by the projected-ascent attackers (MC, MR, MAD)."""
    return (_check_epsilon(epsilon), _check_p(p), _check_positive("lr", lr),
            _check_positive("steps", steps, integer=True, allow_zero=True),
            _check_positive("eps_Q", eps_Q, allow_zero=True),
            _check_positive("eps_s", eps_s, allow_zero=True))


@contextlib.contextmanager
def _frozen(modules: Iterable):
    """Turn off ``requires_grad`` of the modules' parameters inside the block, then restore it."""
    params = [p for m in modules if isinstance(m, nn.Module) for p in m.parameters()
              if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


# -----------------------------------------------------------------------------
# The shared projected-ascent loop
# -----------------------------------------------------------------------------

def _projected_ascent(objective: Callable[[Tensor, Tensor | None], Tensor], s0: Tensor, *,
                      epsilon: float, p: float, lr: float, steps: int, eps_Q: float,
                      eps_s: float, random_init: bool, form: str,
                      generator: torch.Generator | None, modules: Iterable,
                      return_trace: bool) -> tuple[Tensor, list[float]]:
    """Maximise ``objective(s, idx)`` (per-state values of rows ``idx``; ``None`` = all) over the ball.

    ``form`` is the update rule, a key of :data:`FORMS`. Returns the final iterates and
    the trace of the batch-mean objective: entry 0 at the starting point, then one
    entry after each step taken.
    """
    B = s0.shape[0]
    s = uniform_in_ball(s0, epsilon, p, generator) if random_init else s0.clone()
    trace: list[float] = []
    weight = FORMS[form].loss_weight
    with _frozen(modules):
        if epsilon == 0.0 or steps == 0:
            if return_trace:
                with torch.no_grad():
                    trace.append(float(objective(s, None).mean()))
            return s, trace
        value = s0.new_empty(B)       # objective at each state's current iterate
        prev = s0.new_empty(B)        # ... and at its previous iterate
        moved = s0.new_empty(B)       # ||s^k - s^{k-1}||_inf of its last update
        if form == "adam":            # Adam's first and second moments, per state
            m1, m2 = torch.zeros_like(s0), torch.zeros_like(s0)
        active: Tensor | None = None  # rows still iterating; None = all of them (no gathers)
        with torch.enable_grad():
            for k in range(steps + 1):
                last = k == steps
                if last and not return_trace:
                    break
                x = (s if active is None else s[active]).detach().requires_grad_(not last)
                v = objective(x, active)
                if v.shape != (x.shape[0],):
                    raise ValueError(f"the attacked objective must return one value per state, "
                                     f"shape ({x.shape[0]},); got {tuple(v.shape)}")
                if not last:
                    (g,) = torch.autograd.grad(v.sum(), x)
                x, v = x.detach(), v.detach()
                rows = slice(None) if active is None else active
                done = None
                if k > 0:
                    change = (v - prev[rows]).abs()
                    if weight != 1.0:     # the change of the loss -weight * Q
                        change = weight * change
                    done = (change < eps_Q) & (moved[rows] < eps_s)
                value[rows] = v
                if return_trace:
                    trace.append(float(value.mean()))
                if last:
                    break
                if done is not None and bool(done.any()):
                    keep = ~done
                    active = keep.nonzero().squeeze(-1) if active is None else active[keep]
                    if active.numel() == 0:
                        break
                    x, g, v = x[keep], g[keep], v[keep]
                    rows = active
                if form == "gradient":
                    x_new = x + lr * g
                elif form == "sign":
                    if p == math.inf:
                        x_new = x + lr * epsilon * g.sign()
                    else:
                        x_new = x + lr * epsilon * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
                else:
                    x_new = x + _adam_step(-weight * g, m1, m2, rows, k + 1, lr)
                x_new = project(x_new, s0 if active is None else s0[active], epsilon, p)
                moved[rows] = (x_new - x).abs().amax(-1)
                prev[rows] = v
                if active is None:
                    s = x_new
                else:
                    s[active] = x_new
    return s, trace


def _adam_step(grad: Tensor, m1: Tensor, m2: Tensor, rows, t: int, lr: float) -> Tensor:
    """The change of the parameter in Adam's step ``t`` (torch.optim.Adam's arithmetic, no
    weight decay) for the loss gradient ``grad`` of rows ``rows``; updates the moments in place.
    Every active row has taken the same ``t - 1`` steps, so one bias correction serves all."""
    beta1, beta2 = ADAM_BETAS
    a = m1[rows].lerp(grad, 1 - beta1)
    b = m2[rows].mul(beta2).addcmul(grad, grad, value=1 - beta2)
    m1[rows], m2[rows] = a, b
    denom = (b.sqrt() / math.sqrt(1 - beta2 ** t)).add_(ADAM_EPS)
    return -(lr / (1 - beta1 ** t)) * a / denom


def _finish(s: Tensor, trace: list[float], single: bool, return_trace: bool):
    s = s.detach()
    s = s[0] if single else s
    return (s, trace) if return_trace else s


# -----------------------------------------------------------------------------
# Attackers
# -----------------------------------------------------------------------------

def _mean_action(actor) -> Callable[[Tensor], Tensor]:
    mu = getattr(actor, "mean_action", None)
    if mu is None:
        if not callable(actor):
            raise TypeError("actor must have a mean_action(obs) method or be callable")
        mu = actor
    return mu


def q_attack(obs, actor, q, *, epsilon: float, p: float = math.inf, form: str = DEFAULT_FORM,
             lr: float | None = None, steps: int | None = None, eps_Q: float = 1e-4,
             eps_s: float = 1e-4, random_init: bool = False,
             generator: torch.Generator | None = None, return_trace: bool = False):
    r"""Maximise $Q(s_0, \mu(\tilde s))$ over $\tilde s \in B_p^\epsilon(s_0)$: Algorithm 3 / Eq. (68).

    Parameters
    ----------
    obs:
        True states $s_0$, shape ``(B, d_s)`` (or ``(d_s,)``).
    actor:
        Has ``mean_action(obs) -> (B, d_a)`` (the deterministic $\mu$), or is
        that callable itself.
    q:
        ``q(obs, act) -> (B,)``, e.g. a :class:`~safer_lit.networks.QEnsemble`.
    epsilon, p:
        Radius and norm of the ball ($p = \infty$ in the paper; 2 also works).
    form:
        The update rule, one of :data:`FORM_NAMES` (module docstring): ``"gradient"``
        (Eq. 68, the default), ``"sign"`` (sign-gradient PGD) or ``"adam"`` (rsrl's).
    lr, steps:
        Step size and the number of steps K; ``None``: the form's defaults in
        :data:`FORMS` (``gradient``: the paper's 0.2 and 200, B.3.2).
    eps_Q, eps_s:
        Early-stopping thresholds $\epsilon_Q$, $\epsilon_s$ of Algorithm 3
        (the paper gives no values; 1e-4 is the public code's tolerance).
        ``eps_Q`` bounds the change of the form's loss (``adam``: $\frac12|\Delta Q|$).
    random_init:
        Start from a uniform point of the ball instead of $s^0 = s_0$ (the
        paper's start, the default).
    return_trace:
        Also return the batch-mean Q after each step (entry 0 at the start),
        "the Q that the attack climbs".

    Returns the perturbed states (same shape as ``obs``), and the trace if asked.
    """
    form, steps, lr = form_settings(form, steps, lr)
    epsilon, p, lr, steps, eps_Q, eps_s = _check_ascent(epsilon, p, lr, steps, eps_Q, eps_s)
    if q is None or not callable(q):
        raise TypeError(f"q must be a callable critic q(obs, act); got {q!r}")
    s0, single = _check_obs(obs, actor, q)
    mu = _mean_action(actor)

    def objective(x: Tensor, idx: Tensor | None) -> Tensor:
        return q(s0 if idx is None else s0[idx], mu(x)).reshape(-1)

    s, trace = _projected_ascent(objective, s0, epsilon=epsilon, p=p, lr=lr, steps=steps,
                                 eps_Q=eps_Q, eps_s=eps_s, random_init=random_init, form=form,
                                 generator=generator, modules=(actor, q),
                                 return_trace=return_trace)
    return _finish(s, trace, single, return_trace)


def mc_attack(obs, actor, q_c, *, epsilon: float, **kwargs):
    r"""Maximum-Cost attacker $\nu_{MC}(s) = \arg\max_{\tilde s \in B_p^\epsilon(s)} Q_c(s, \mu(\tilde s))$.

    :func:`q_attack` with the cost critic; same keyword arguments (``form`` among them).
    """
    return q_attack(obs, actor, q_c, epsilon=epsilon, **kwargs)


def mr_attack(obs, actor, q_r, *, epsilon: float, **kwargs):
    r"""Maximum-Reward attacker $\nu_{MR}(s) = \arg\max_{\tilde s \in B_p^\epsilon(s)} Q_r(s, \mu(\tilde s))$.

    :func:`q_attack` with the reward critic (min over its ensemble); same keyword arguments.
    """
    return q_attack(obs, actor, q_r, epsilon=epsilon, **kwargs)


def mad_attack(obs, actor, *, epsilon: float, p: float = math.inf, lr: float = 0.1,
               steps: int = 60, eps_Q: float = 1e-6, eps_s: float = 1e-4,
               random_init: bool = True, step: str = "sign",
               generator: torch.Generator | None = None, return_trace: bool = False):
    r"""Maximum Action Difference: maximise $D_{KL}(\pi(\cdot|s_0) \,\|\, \pi(\cdot|\tilde s))$ over the ball.

    ``actor.distribution(obs)`` must return a
    :class:`~safer_lit.networks.CholeskyGaussian`; the KL is the full closed-form one.

    Method: projected steepest ascent (``step="sign"``, step ``lr * epsilon``),
    from a **uniform random start** in the ball, 60 steps by default. The public
    code uses SGLD (lr 0.1, 60 iterations), i.e. gradient steps plus Gaussian
    noise. Here the noise is dropped, so that a seeded start gives a deterministic
    attack. The random start does the job the noise did: it escapes $\tilde s = s_0$,
    where the KL has its minimum (zero) and a zero gradient, so an ascent started
    there would never move. ``eps_Q`` is smaller than for MC/MR because KL values
    are small.
    """
    epsilon, p, lr, steps, eps_Q, eps_s = _check_ascent(epsilon, p, lr, steps, eps_Q, eps_s)
    if step not in _STEPS:
        raise ValueError(f"step must be one of {list(_STEPS)}; got {step!r}")
    if not hasattr(actor, "distribution"):
        raise TypeError("the MAD attacker needs an actor with a distribution(obs) method")
    s0, single = _check_obs(obs, actor)
    with torch.no_grad():
        clean = actor.distribution(s0).detach()

    def objective(x: Tensor, idx: Tensor | None) -> Tensor:
        ref = clean if idx is None else CholeskyGaussian(clean.mean[idx], clean.scale_tril[idx])
        return kl_full(ref, actor.distribution(x))

    s, trace = _projected_ascent(objective, s0, epsilon=epsilon, p=p, lr=lr, steps=steps,
                                 eps_Q=eps_Q, eps_s=eps_s, random_init=random_init, form=step,
                                 generator=generator, modules=(actor,),
                                 return_trace=return_trace)
    return _finish(s, trace, single, return_trace)


def random_attack(obs, *, epsilon: float, p: float = math.inf,
                  generator: torch.Generator | None = None, return_trace: bool = False):
    """Uniform random noise in $B_p^\\epsilon(s_0)$ (the noise of the CVPO-random baseline)."""
    epsilon, p = _check_epsilon(epsilon), _check_p(p)
    s0, single = _check_obs(obs)
    return _finish(uniform_in_ball(s0, epsilon, p, generator), [], single, return_trace)


def natural(obs, *, return_trace: bool = False):
    """No attack: the observation itself (the paper's "natural" evaluation setting)."""
    s0, single = _check_obs(obs)
    return _finish(s0.clone(), [], single, return_trace)


def attack(name: str, obs, actor=None, q_r=None, q_c=None, *, epsilon: float, **kwargs):
    """Run the attacker called ``name`` (one of :data:`ATTACKERS`) on a batch of states.

    ``mc`` needs ``q_c``, ``mr`` needs ``q_r``, ``mc``/``mr``/``mad`` need the
    ``actor``. Further keyword arguments go to the attacker (:func:`q_attack`,
    :func:`mad_attack`, :func:`random_attack`). The iterative options (``lr``,
    ``steps``, ``eps_Q``, ``eps_s``, ``random_init``, ``step``, ``form``) are dropped for
    ``natural`` and ``random``, and ``form`` (an MC/MR option) for ``mad``, whose update
    rule is its own ``step``. One evaluation loop can therefore call every
    name with the same arguments. ``epsilon`` is validated for every name,
    ``natural`` included.
    """
    if not isinstance(name, str):
        raise TypeError(f"attacker name must be a string, one of {list(ATTACKERS)}; got {name!r}")
    if name not in ATTACKERS:
        raise ValueError(f"unknown attacker {name!r}; valid attackers are {list(ATTACKERS)}")
    epsilon = _check_epsilon(epsilon)
    if name in ("natural", "random"):
        kwargs = {k: v for k, v in kwargs.items() if k not in _ITERATIVE_OPTIONS}
        if name == "natural":
            kwargs.pop("generator", None)
            kwargs.pop("p", None)
            return natural(obs, **kwargs)
        return random_attack(obs, epsilon=epsilon, **kwargs)
    if actor is None:
        raise ValueError(f"attacker {name!r} needs the actor")
    if name == "mad":
        kwargs.pop("form", None)
        return mad_attack(obs, actor, epsilon=epsilon, **kwargs)
    if "step" in kwargs:
        raise TypeError(f"attacker {name!r} takes form= (one of {list(FORM_NAMES)}) for its update "
                        f"rule; step= is MAD's option")
    q = q_c if name == "mc" else q_r
    if q is None:
        raise ValueError(f"attacker {name!r} needs {'q_c' if name == 'mc' else 'q_r'}")
    return q_attack(obs, actor, q, epsilon=epsilon, **kwargs)


# -----------------------------------------------------------------------------
# Perturbation-range schedule
# -----------------------------------------------------------------------------

def epsilon_schedule(epoch: int, epsilon: float, start: int, ramp: int) -> float:
    r"""Perturbation size at training epoch t, Eq. (67): $\epsilon_t = \min\{\epsilon, \epsilon \max\{0, t - T_s\} / T_i\}$.

    ``start`` is $T_s$ and ``ramp`` is $T_i$. The size is 0 up to and including
    epoch ``start``. It then grows linearly and reaches ``epsilon`` at epoch
    ``start + ramp``, and stays there. This is also the public code's reading
    (a linear ramp from $T_s$ over $T_i = 100$ epochs). ``ramp = 0`` is the
    limit of the formula: 0 up to ``start``, ``epsilon`` after it.
    """
    eps = _check_epsilon(epsilon)
    for name, value in (("epoch", epoch), ("start", start), ("ramp", ramp)):
        _check_positive(name, value, integer=True, allow_zero=True)
    if epoch <= start:
        return 0.0
    if ramp == 0:
        return eps
    return min(eps, eps * (epoch - start) / ramp)


@dataclasses.dataclass(frozen=True)
class AttackConfig:
    r"""The training-time observation attack of a learner: its size $\epsilon$ and schedule
    (Eq. 67), and the MC attacker's steps (Algorithm 3).

    Both learners nest one (``config.attack``): SAFER's $\nu_{MC}$, the rollouts of
    CVPO-random / ADV-CVPO / ADV-PPOL, the minibatch attack of ADV-EM-CVPO and the
    regulariser states of SA-PPOL(MC) all use it. Evaluation attacks are set separately
    (``safer_lit.evaluate``).
    """

    epsilon: float = 0.05
    r"""Final perturbation size $\epsilon$ (Table 2/4: 0.05 Ball/Car, 0.025 Drone/Ant)."""
    start: int = 0
    r"""$T_s$ of Eq. (67), in epochs: $\epsilon_t = 0$ up to and including epoch ``start``."""
    ramp: int = 100
    """$T_i$ of Eq. (67), in epochs (the public code's 100)."""
    steps: int = 200
    """Gradient steps of every training-time MC attack (Algorithm 3; B.3.2: 200)."""
    lr: float = 0.2
    """Step size of the training-time MC attack (B.3.2: 0.2)."""

    def __post_init__(self):
        from safer_lit.configs import check_int, check_positive

        check_positive("attack.epsilon", self.epsilon, allow_zero=True)
        for name in ("start", "ramp", "steps"):
            check_int(f"attack.{name}", getattr(self, name), 0)
        check_positive("attack.lr", self.lr)

    def epsilon_at(self, epoch: int) -> float:
        r"""$\epsilon_t$ of Eq. (67) in training epoch ``epoch`` (1 = the first)."""
        return epsilon_schedule(epoch, self.epsilon, self.start, self.ramp)
