r"""The paper's theory as functions: Lemmas 1-2, Theorems 1-3, Proposition 2, exact E- and M-steps.

Section 4.4 and Appendix A.1-A.4 of the paper bound the cost of a policy after one
M-step when an observational adversary corrupts its input. On a finite CMDP
(:mod:`safer_lit.tabular`) every quantity in those statements is exact, so each
inequality can be checked by computing both of its sides. Every bound function here
returns a :class:`Bound` holding the left-hand side, the right-hand side and the
parts the right-hand side is made of.

Interpretation of the paper's quantities (decided once, used everywhere)
-----------------------------------------------------------------------
* **State distribution of the trust regions.** The expectation $\mathbb{E}_{\rho_q}$ of
  Eqs. (4), (7), (8) is taken under $\rho = d^{\pi_i}$, the normalised discounted
  occupancy of the *old* policy from $\mu_0$ (:func:`safer_lit.tabular.occupancy`). This is
  the distribution the proof of Theorem 1 needs to go from Eq. (23) to Eq. (24).
* **$d_{i+1}$** is a maximum over *all* states, as Theorems 1-2 state:
  $d^{(V)}_{i+1} = \max_s D_{TV}[\pi^{(V)}_{i+1}(\cdot|s)\|\pi_i(\cdot|s)]$ and
  $d^{(R)}_{i+1} = \max_s D_{TV}[\pi^{(R)}_{i+1}(\cdot|\nu(s))\|\pi_i(\cdot|s)]$.
* **$L$** (Theorem 1) is the Lipschitz constant of the *attacked* policy $\pi^{(V)}_{i+1}$,
  measured locally: the largest $D_{TV}[\pi(\cdot|s')\|\pi(\cdot|s)]/\|s'-s\|_p$ over pairs of
  distinct states within $\epsilon$ (:func:`safer_lit.tabular.lipschitz_constant` with
  ``epsilon``). This is the smallest $L$ for which the theorem's hypothesis holds on every
  pair an $\epsilon$-attack can use, so it gives the tightest admissible right-hand side.
* **The attack.** The perturbation set is the finite-state $\ell_p$ ball $B_p^\epsilon(s)$
  of :func:`safer_lit.tabular.perturbation_set` ($p = \infty$ unless stated). The theorems
  claim their bound for *any* adversary in that ball, so the left-hand side is evaluated
  under the exact maximum-cost adversary of the attacked policy
  (:func:`safer_lit.tabular.optimal_adversary`, ``"mc"``), the worst case.
* **The training adversary** of the robust M-step, Eq. (8), is the exact MC adversary of
  $\pi_i$, fixed before the M-step (Algorithm 2, line 17). Theorem 2's proof is valid for
  *this* $\nu$ only; :func:`theorem2` therefore takes $\nu$ explicitly, and the notebook
  checks both this $\nu$ and the worst-case adversary of $\pi^{(R)}_{i+1}$.
* **$C_m$** is the realised maximum one-step cost $\max_{s,a,s'} c(s,a,s')$ (the tightest
  value that satisfies "$C_m$ is the maximum one-step cost"; the declared
  ``cmdp.c_max`` is at least as large and would only loosen the bounds).
* **$p_s$** $= \max_a \sum_{s'\in\mathcal{S}_c} p(s'|s,a)$ (:func:`safer_lit.tabular.p_s`), and
  the bounds use $\max_s p_s$ over all states.
* **$\kappa$.** Theorems 1-2 assume $\pi_i$ feasible, $V_c^{\pi_i}(\mu_0) \le \kappa$. The
  instances of :func:`random_instance` use the tightest such threshold,
  $\kappa = V_c^{\pi_i}(\mu_0)$.
* **Square root in Eq. (9).** Eq. (9) prints $\sqrt{2\tilde\xi}$, its proof (Eqs. 24-28)
  derives $\sqrt{2\xi}$ from the vanilla M-step's own trust region. :func:`theorem1` takes
  the threshold under the root as ``sqrt_threshold`` (default $\xi$, the proof's form).
* **Lemma 2, Eq. (12)** has $c(s,a)$ on its right with $a$ free. Two readings:
  ``"max_a"`` ($\max_a c(s,a)$, what Eqs. 17-18 prove) and ``"every_a"`` (the inequality
  for every $a$, i.e. with $\min_a c(s,a)$). :func:`lemma2` computes both, and the
  intermediate forms of Eqs. (17), (18) and (20).

A tighter bound that needs no trust region
------------------------------------------
The performance-difference identity
$V_c^{\pi'}(\mu_0) - V_c^{\pi}(\mu_0) = \frac{1}{1-\gamma}\mathbb{E}_{s\sim d^{\pi'}}\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a)$
and $\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a) = \sum_a(\pi'-\pi)(a|s)\,Q_c^\pi(s,a) \le D_{TV}(s)\max_a Q_c^\pi(s,a)$
(since $Q_c^\pi \ge 0$) give, for **any** $\pi, \pi'$,

$$V_c^{\pi'}(\mu_0) \le V_c^{\pi}(\mu_0) + \frac{C_m}{1-\gamma}\Big(\max_s p_s + \frac{\gamma}{1-\gamma}\Big)\max_s D_{TV}[\pi'(\cdot|s)\|\pi(\cdot|s)] ,$$

(:func:`tv_cost_bound`). With $\pi' = \pi^{(V)}_{i+1}\circ\nu$ (TV at most $d^{(V)}_{i+1} + L\epsilon$)
or $\pi' = \pi^{(R)}_{i+1}\circ\nu$ (TV $= d^{(R)}_{i+1}$) this is at most *half* of the excess
over $\kappa$ in Eqs. (9) and (10), for every adversary and with no $\sqrt{\xi}$ term
(:func:`corrected_theorem1`, :func:`corrected_theorem2`). Hence Eqs. (9)-(10) hold whatever
value ($\xi$, $\tilde\xi$ or 0) stands under their square roots.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
from scipy.optimize import brentq

from . import tabular as tb
from .tabular import TabularCMDP

__all__ = [
    "Bound", "TOL", "FLOOR_MARGIN", "ETA_MIN", "MULTIPLIER_MAX", "LEMMA2_FORMS", "cost_scale",
    "lemma1", "lemma2", "lemma2_step17", "tv_cost_bound",
    "vanilla_benign_bound", "attack_bound", "theorem1", "theorem2",
    "corrected_theorem1", "corrected_theorem2",
    "EStep", "estep", "estep_threshold",
    "MStep", "InfeasibleMStep", "vanilla_mstep", "robust_mstep", "robust_kl_floor",
    "mstep_objective",
    "Proposition2", "proposition2_pair",
    "MultiMapping", "multi_mapping", "theorem3_condition", "corrected_theorem3",
    "one_state_cmdp", "leaky_two_state_cmdp", "trivial_ball_cmdp",
    "distance_quantile", "TheoryInstance", "random_instance", "check_instance",
    "STATEMENTS", "bound_records", "excess_ratio", "verdict_table",
    "linear_softmax_policy", "ABLATION_WORLD", "XI_ADV_GRID", "ablation_world",
    "MStepComparison", "compare_msteps", "em_run",
]

TOL = 1e-9
r"""Relative tolerance of a verdict: a bound is violated when $\text{slack} < -\text{TOL}\,(1 + |\text{rhs}|)$."""


# ---------------------------------------------------------------------------
# The result type
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Bound:
    r"""Both sides of one inequality ``lhs <= rhs`` and the parts of its right-hand side.

    ``lhs`` and ``rhs`` are floats, or arrays of one shape for a per-state statement
    (Lemma 2). ``parts`` names every ingredient (e.g. ``d``, ``L``, ``C_m``);
    ``premises`` records whether the statement's hypotheses hold (e.g. that $\pi_i$ is
    feasible), so a violated bound can be told from an unmet premise.
    """

    statement: str
    """Which statement, with its equation number, e.g. ``"Lemma 1 (Eq. 11)"``."""
    lhs: Any
    """Left-hand side (float or array)."""
    rhs: Any
    """Right-hand side (float or array, same shape as ``lhs``)."""
    parts: Mapping[str, Any] = field(default_factory=dict)
    """Named ingredients of the right-hand side."""
    premises: Mapping[str, bool] = field(default_factory=dict)
    """The statement's hypotheses, each True when it holds on this instance."""

    @property
    def slack(self):
        """``rhs - lhs``: non-negative where the bound holds."""
        return np.asarray(self.rhs, dtype=float) - np.asarray(self.lhs, dtype=float)

    @property
    def min_slack(self) -> float:
        """The smallest slack (over states, for a per-state statement)."""
        return float(np.min(self.slack))

    def holds(self, tol: float = TOL) -> bool:
        r"""True iff every element has $\text{slack} \ge -\text{tol}\,(1 + |\text{rhs}|)$."""
        rhs = np.asarray(self.rhs, dtype=float)
        return bool(np.all(self.slack >= -tol * (1.0 + np.abs(rhs))))

    @property
    def premises_met(self) -> bool:
        """True iff every premise holds."""
        return all(bool(v) for v in self.premises.values())

    def worst(self) -> tuple[float, float]:
        """``(lhs, rhs)`` of the element with the smallest slack."""
        k = int(np.argmin(np.ravel(self.slack)))
        return float(np.ravel(np.broadcast_to(self.lhs, np.shape(self.slack)))[k]), \
            float(np.ravel(np.broadcast_to(self.rhs, np.shape(self.slack)))[k])


# ---------------------------------------------------------------------------
# Shared ingredients
# ---------------------------------------------------------------------------

def cost_scale(cmdp: TabularCMDP) -> float:
    r"""$C_m \left(\max_s p_s + \frac{\gamma}{1-\gamma}\right)$, the factor of Eqs. (20), (9), (10).

    $C_m$ is the realised maximum one-step cost (see the module docstring).
    """
    return float(cmdp.c.max()) * (float(tb.p_s(cmdp).max()) + cmdp.gamma / (1 - cmdp.gamma))


def _expected_advantage(cmdp: TabularCMDP, pi_prime: np.ndarray, ev: tb.Evaluation) -> np.ndarray:
    r"""$\bar A(s) = \mathbb{E}_{a\sim\pi'} A_c^\pi(s,a)$, shape ``(S,)``."""
    return (pi_prime * ev.a_c).sum(axis=1)


def _v_c(cmdp: TabularCMDP, pi: np.ndarray) -> float:
    return float(tb.policy_values(cmdp, pi)[1])


def _policy(cmdp: TabularCMDP, pi: np.ndarray, name: str) -> np.ndarray:
    pi = tb.check_policy(cmdp, pi, name)
    if pi.ndim != 2:
        raise ValueError(f"{name} must be one policy of shape (S, A); got {pi.shape}")
    return pi


# ---------------------------------------------------------------------------
# Lemmas 1 and 2
# ---------------------------------------------------------------------------

def lemma1(cmdp: TabularCMDP, pi_prime: np.ndarray, pi: np.ndarray) -> Bound:
    r"""Lemma 1, Eq. (11) (Achiam et al., 2017, Corollary 2), for the cost.

    $V_c^{\pi'}(\mu_0) - V_c^\pi(\mu_0) \le \frac{1}{1-\gamma}\mathbb{E}_{s\sim d^\pi, a\sim\pi'}
    \left[A_c^\pi(s,a) + \frac{2\gamma\alpha_c^{\pi'}}{1-\gamma} D_{TV}[\pi'(\cdot|s)\|\pi(\cdot|s)]\right]$,
    with $\alpha_c^{\pi'} = \max_s|\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a)|$ and $d^\pi$ normalised.

    Parts: ``alpha``, ``expected_advantage`` ($\mathbb{E}_{d^\pi,\pi'}A_c^\pi$),
    ``expected_tv`` ($\mathbb{E}_{d^\pi}D_{TV}$), ``shift_term`` (the second summand, with
    its $1/(1-\gamma)$), ``v_c_pi``, ``v_c_pi_prime``.
    """
    pi_prime, pi = _policy(cmdp, pi_prime, "pi_prime"), _policy(cmdp, pi, "pi")
    g = cmdp.gamma
    ev = tb.evaluate(cmdp, pi)
    a_bar = _expected_advantage(cmdp, pi_prime, ev)
    alpha = float(np.abs(a_bar).max())
    tv = tb.tv_per_state(pi_prime, pi)
    exp_adv = float(ev.d_pi @ a_bar)
    exp_tv = float(ev.d_pi @ tv)
    shift = 2 * g * alpha * exp_tv / (1 - g) ** 2
    v_new = _v_c(cmdp, pi_prime)
    return Bound("Lemma 1 (Eq. 11)", lhs=v_new - ev.v_c_mu0, rhs=exp_adv / (1 - g) + shift,
                 parts=dict(alpha=alpha, expected_advantage=exp_adv, expected_tv=exp_tv,
                            shift_term=shift, v_c_pi=ev.v_c_mu0, v_c_pi_prime=v_new))


LEMMA2_FORMS = ("max_a", "every_a", "eq17", "eq18", "eq20")
"""Forms of :func:`lemma2`: Eq. (12) read with $\\max_a c(s,a)$ or for every $a$; Eqs. (17), (18), (19)-(20)."""


def lemma2(cmdp: TabularCMDP, pi_prime: np.ndarray, pi: np.ndarray, form: str = "max_a") -> Bound:
    r"""Lemma 2, Eq. (12): $\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a) \le 2D_{TV}[\pi'(\cdot|s)\|\pi(\cdot|s)]\,[c(s,a) + \gamma\max_{s'}V_c^\pi(s')]$.

    Per state (arrays of shape ``(S,)``) except ``"eq20"``. ``form``:

    * ``"max_a"``: Eq. (12) with $c(s,a)$ read as $\max_a c(s,a)$ (what Eq. 18 proves);
    * ``"every_a"``: Eq. (12) read as holding for every action $a$, i.e. with $\min_a c(s,a)$;
    * ``"eq17"``: $2D_{TV}(s)\max_{a,s'}[p_s c(s,a,s') + \gamma V_c^\pi(s')]$ (joint maximum over
      $a$ and all states $s'$);
    * ``"eq18"``: $2D_{TV}(s)[\max_{a,s'} p_s c(s,a,s') + \gamma\max_{s'}V_c^\pi(s')]$;
    * ``"eq20"`` (scalar, Eqs. 19-20): $\max_s|\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a)| \le
      2\max_s D_{TV}(s)\,(\max_s p_s + \frac{\gamma}{1-\gamma})C_m$.

    Parts: ``tv`` (per state), ``bracket`` (the factor after $2D_{TV}$), ``v_c_max``.
    """
    if form not in LEMMA2_FORMS:
        raise ValueError(f"form must be one of {LEMMA2_FORMS}; got {form!r}")
    pi_prime, pi = _policy(cmdp, pi_prime, "pi_prime"), _policy(cmdp, pi, "pi")
    ev = tb.evaluate(cmdp, pi)
    a_bar = _expected_advantage(cmdp, pi_prime, ev)
    tv = tb.tv_per_state(pi_prime, pi)
    v_max = float(ev.v_c.max())
    g = cmdp.gamma
    ps = tb.p_s(cmdp)
    if form == "eq20":
        bracket = cost_scale(cmdp)
        return Bound("Lemma 2, Eqs. (19)-(20)", lhs=float(np.abs(a_bar).max()),
                     rhs=2 * float(tv.max()) * bracket,
                     parts=dict(tv=tv, bracket=bracket, v_c_max=v_max))
    if form == "max_a":
        bracket, name = cmdp.c_sa.max(axis=1) + g * v_max, "Lemma 2 (Eq. 12), c(s,a) as max_a"
    elif form == "every_a":
        bracket, name = cmdp.c_sa.min(axis=1) + g * v_max, "Lemma 2 (Eq. 12), for every a"
    elif form == "eq17":
        joint = ps[:, None, None] * cmdp.c + g * ev.v_c[None, None, :]
        bracket, name = joint.max(axis=(1, 2)), "Lemma 2, Eq. (17)"
    else:
        bracket = ps * cmdp.c.max(axis=(1, 2)) + g * v_max
        name = "Lemma 2, Eq. (18)"
    return Bound(name, lhs=a_bar, rhs=2 * tv * bracket, parts=dict(tv=tv, bracket=bracket, v_c_max=v_max))


def lemma2_step17(cmdp: TabularCMDP, pi: np.ndarray) -> Bound:
    r"""The per-action step behind Eq. (17): $\mathbb{E}_{s'\sim p(\cdot|s,a)}[c(s,a,s') + \gamma V_c^\pi(s')] \le \max_{a,s'}[p_s c(s,a,s') + \gamma V_c^\pi(s')]$.

    Eq. (17) bounds $\sum_a(\pi'-\pi)(a|s)\,g(s,a)$ by $\sum_a|\pi'-\pi|(a|s)\cdot J(s)$, which
    follows from $|g(s,a)| \le J(s)$ for every $a$. This function checks that step:
    ``lhs`` is $g(s,a) = Q_c^\pi(s,a)$, shape ``(S, A)``; ``rhs`` is $J(s)$ broadcast.
    """
    pi = _policy(cmdp, pi, "pi")
    ev = tb.evaluate(cmdp, pi)
    ps = tb.p_s(cmdp)
    J = (ps[:, None, None] * cmdp.c + cmdp.gamma * ev.v_c[None, None, :]).max(axis=(1, 2))
    return Bound("Lemma 2, Eq. (17) per-action step", lhs=ev.q_c,
                 rhs=np.broadcast_to(J[:, None], ev.q_c.shape).copy(), parts=dict(J=J, p_s=ps))


def tv_cost_bound(cmdp: TabularCMDP, pi_prime: np.ndarray, pi: np.ndarray) -> Bound:
    r"""Our trust-region-free bound: $V_c^{\pi'}(\mu_0) - V_c^\pi(\mu_0) \le \frac{1}{1-\gamma}\,C_m(\max_s p_s + \frac{\gamma}{1-\gamma})\max_s D_{TV}(s)$.

    From the performance-difference identity (module docstring). Parts: ``exact`` (the
    identity's right side $\frac{1}{1-\gamma}\mathbb{E}_{d^{\pi'}}\mathbb{E}_{\pi'}A_c^\pi$,
    equal to ``lhs``), ``intermediate`` ($\frac{1}{1-\gamma}\max_s D_{TV}(s)\max_a Q_c^\pi(s,a)$),
    ``d`` ($\max_s D_{TV}$), ``cost_scale``.
    """
    pi_prime, pi = _policy(cmdp, pi_prime, "pi_prime"), _policy(cmdp, pi, "pi")
    g = cmdp.gamma
    ev, ev_new = tb.evaluate(cmdp, pi), tb.evaluate(cmdp, pi_prime)
    a_bar = _expected_advantage(cmdp, pi_prime, ev)
    tv = tb.tv_per_state(pi_prime, pi)
    d = float(tv.max())
    scale = cost_scale(cmdp)
    return Bound("TV cost bound (ours, performance difference)", lhs=ev_new.v_c_mu0 - ev.v_c_mu0,
                 rhs=d * scale / (1 - g),
                 parts=dict(exact=float(ev_new.d_pi @ a_bar) / (1 - g),
                            intermediate=float((tv * ev.q_c.max(axis=1)).max()) / (1 - g),
                            d=d, cost_scale=scale))


# ---------------------------------------------------------------------------
# Theorems 1 and 2
# ---------------------------------------------------------------------------

def _mc_nu(cmdp, pi, epsilon, p):
    return tb.optimal_adversary(cmdp, pi, epsilon, p, "mc").nu


def vanilla_benign_bound(cmdp: TabularCMDP, pi_i: np.ndarray, pi_v: np.ndarray, kappa: float,
                         sqrt_threshold: float) -> Bound:
    r"""Eq. (26): the unattacked cost after the vanilla M-step.

    $V_c^{\pi^{(V)}_{i+1}}(\mu_0) \le \kappa + \left(\frac{2d}{1-\gamma} + \frac{2\sqrt{2\xi}\gamma d}{(1-\gamma)^2}\right)
    (\max_s p_s + \frac{\gamma}{1-\gamma})C_m$, $d = \max_s D_{TV}[\pi^{(V)}_{i+1}(\cdot|s)\|\pi_i(\cdot|s)]$,
    with ``sqrt_threshold`` standing for $\xi$. Premises: $\pi_i$ feasible and
    $\mathbb{E}_{d^{\pi_i}}D_{KL}[\pi_i\|\pi^{(V)}_{i+1}] \le$ ``sqrt_threshold`` (Eq. 24).
    """
    pi_i, pi_v = _policy(cmdp, pi_i, "pi_i"), _policy(cmdp, pi_v, "pi_v")
    g = cmdp.gamma
    d = tb.max_tv(pi_v, pi_i)
    scale = cost_scale(cmdp)
    rho = tb.occupancy(cmdp, pi_i)
    kl = tb.expected_kl(pi_i, pi_v, rho)
    rhs = kappa + (2 * d / (1 - g) + 2 * np.sqrt(2 * sqrt_threshold) * g * d / (1 - g) ** 2) * scale
    return Bound("Eq. (26): vanilla M-step, no attack", lhs=_v_c(cmdp, pi_v), rhs=float(rhs),
                 parts=dict(d=d, cost_scale=scale, kappa=kappa, kl=kl, sqrt_threshold=sqrt_threshold),
                 premises=dict(pi_i_feasible=_v_c(cmdp, pi_i) <= kappa + TOL * (1 + abs(kappa)),
                               trust_region=kl <= sqrt_threshold * (1 + 1e-7) + 1e-12))


def attack_bound(cmdp: TabularCMDP, pi: np.ndarray, epsilon: float, p: float = np.inf,
                 nu: np.ndarray | None = None) -> Bound:
    r"""Eq. (27) (Liu et al., 2022c, Thm. 3): the cost added by an $\epsilon$-attack on an $L$-Lipschitz policy.

    $V_c^{\pi\circ\nu}(\mu_0) - V_c^\pi(\mu_0) \le 2L\epsilon C_m\left(\frac{1}{1-\gamma} + \frac{4\gamma L\epsilon}{(1-\gamma)^2}\right)
    (\max_s p_s + \frac{\gamma}{1-\gamma})$, with $L$ the local Lipschitz constant of $\pi$ within
    $\epsilon$ and $\nu$ the exact MC adversary unless given. Parts: ``L``, ``epsilon``,
    ``tv_attack`` ($\max_s D_{TV}[\pi(\cdot|\nu(s))\|\pi(\cdot|s)] \le L\epsilon$), ``nu``.
    """
    pi = _policy(cmdp, pi, "pi")
    nu = _mc_nu(cmdp, pi, epsilon, p) if nu is None else np.asarray(nu)
    g = cmdp.gamma
    L = tb.lipschitz_constant(cmdp, pi, p, epsilon=epsilon)
    le = L * epsilon
    scale = cost_scale(cmdp)
    pc = tb.corrupt(pi, nu)
    rhs = 2 * le * (1 / (1 - g) + 4 * g * le / (1 - g) ** 2) * scale
    return Bound("Eq. (27): attack on an L-Lipschitz policy", lhs=_v_c(cmdp, pc) - _v_c(cmdp, pi),
                 rhs=float(rhs), parts=dict(L=L, epsilon=float(epsilon), tv_attack=tb.max_tv(pc, pi),
                                            cost_scale=scale, nu=nu))


def theorem1(cmdp: TabularCMDP, pi_i: np.ndarray, pi_v: np.ndarray, kappa: float, *, xi: float,
             epsilon: float, p: float = np.inf, nu: np.ndarray | None = None,
             sqrt_threshold: float | None = None) -> Bound:
    r"""Theorem 1, Eq. (9) / Eq. (28): cost of the vanilla M-step's policy under attack.

    $V_c^{\pi^{(V)}_{i+1}\circ\nu}(\mu_0) \le \kappa + 2C_m\left(\frac{d + L\epsilon}{1-\gamma} +
    \frac{\sqrt{2\xi}\gamma d + 4\gamma L^2\epsilon^2}{(1-\gamma)^2}\right)(\max_s p_s + \frac{\gamma}{1-\gamma})$.

    ``sqrt_threshold`` is the value under the square root: ``None`` means ``xi`` (Eq. 28, what
    the proof derives); pass $\tilde\xi$ for Eq. (9) as printed, or 0 for its most
    demanding reading. $\nu$ defaults to the exact MC adversary of $\pi^{(V)}_{i+1}$ within
    $B_p^\epsilon$; $L$ is the local Lipschitz constant of $\pi^{(V)}_{i+1}$ (module docstring).
    Parts: ``d``, ``L``, ``epsilon``, ``cost_scale``, ``kl``, ``tv_attack``, ``v_c_natural``,
    ``eq26_rhs``, ``eq27_rhs``, ``nu``. Premises: $\pi_i$ feasible, the vanilla trust region
    $\mathbb{E}_{d^{\pi_i}}D_{KL}[\pi_i\|\pi^{(V)}_{i+1}] \le \xi$.
    """
    pi_i, pi_v = _policy(cmdp, pi_i, "pi_i"), _policy(cmdp, pi_v, "pi_v")
    root = float(xi if sqrt_threshold is None else sqrt_threshold)
    benign = vanilla_benign_bound(cmdp, pi_i, pi_v, kappa, root)
    attack = attack_bound(cmdp, pi_v, epsilon, p, nu)
    g = cmdp.gamma
    d, L, scale = benign.parts["d"], attack.parts["L"], benign.parts["cost_scale"]
    le = L * float(epsilon)
    rhs = kappa + 2 * scale * ((d + le) / (1 - g) + (np.sqrt(2 * root) * g * d + 4 * g * le ** 2) / (1 - g) ** 2)
    nu = attack.parts["nu"]
    rho = tb.occupancy(cmdp, pi_i)
    kl = tb.expected_kl(pi_i, pi_v, rho)
    label = ("Theorem 1 (Eq. 9), sqrt(2 xi) as in Eq. (28)" if sqrt_threshold is None
             else f"Theorem 1 (Eq. 9), sqrt of {root:g}")
    return Bound(label, lhs=_v_c(cmdp, tb.corrupt(pi_v, nu)), rhs=float(rhs),
                 parts=dict(d=d, L=L, epsilon=float(epsilon), cost_scale=scale, kl=kl, kappa=float(kappa),
                            sqrt_threshold=root, tv_attack=attack.parts["tv_attack"],
                            v_c_natural=benign.lhs, eq26_rhs=benign.rhs, eq27_rhs=attack.rhs, nu=nu),
                 premises=dict(pi_i_feasible=benign.premises["pi_i_feasible"],
                               trust_region=kl <= float(xi) * (1 + 1e-7) + 1e-12))


def theorem2(cmdp: TabularCMDP, pi_i: np.ndarray, pi_r: np.ndarray, kappa: float, *, xi_adv: float,
             nu: np.ndarray, sqrt_threshold: float | None = None) -> Bound:
    r"""Theorem 2, Eq. (10) / Eq. (29): cost of the robust M-step's policy under the adversary $\nu$.

    $V_c^{\pi^{(R)}_{i+1}\circ\nu}(\mu_0) \le \kappa + 2C_m\left(\frac{d^{(R)}}{1-\gamma} +
    \frac{\sqrt{2\tilde\xi}\gamma d^{(R)}}{(1-\gamma)^2}\right)(\max_s p_s + \frac{\gamma}{1-\gamma})$,
    $d^{(R)} = \max_s D_{TV}[\pi^{(R)}_{i+1}(\cdot|\nu(s))\|\pi_i(\cdot|s)]$.

    The proof uses the robust trust region $\mathbb{E}_{d^{\pi_i}}D_{KL}[\pi_i(\cdot|s)\|\pi^{(R)}_{i+1}(\cdot|\nu(s))] \le \tilde\xi$,
    which the robust M-step guarantees only for *its* adversary. The theorem itself assumes
    only that $\pi_i$ is feasible (the one premise); the part ``trust_region`` records whether
    the proof's KL step is available for the $\nu$ given. ``sqrt_threshold``
    replaces $\tilde\xi$ under the root (``None``: ``xi_adv``). Parts: ``d``, ``kl``,
    ``cost_scale``, ``nu``.
    """
    pi_i, pi_r = _policy(cmdp, pi_i, "pi_i"), _policy(cmdp, pi_r, "pi_r")
    nu = np.asarray(nu)
    root = float(xi_adv if sqrt_threshold is None else sqrt_threshold)
    g = cmdp.gamma
    pc = tb.corrupt(pi_r, nu)
    d = tb.max_tv(pc, pi_i)
    scale = cost_scale(cmdp)
    rho = tb.occupancy(cmdp, pi_i)
    kl = tb.expected_kl(pi_i, pc, rho)
    rhs = kappa + 2 * scale * (d / (1 - g) + np.sqrt(2 * root) * g * d / (1 - g) ** 2)
    return Bound("Theorem 2 (Eq. 10)", lhs=_v_c(cmdp, pc), rhs=float(rhs),
                 parts=dict(d=d, kl=kl, cost_scale=scale, sqrt_threshold=root, nu=nu, kappa=float(kappa),
                            trust_region=bool(kl <= float(xi_adv) * (1 + 1e-7) + 1e-12)),
                 premises=dict(pi_i_feasible=_v_c(cmdp, pi_i) <= kappa + TOL * (1 + abs(kappa))))


def corrected_theorem1(cmdp: TabularCMDP, pi_i: np.ndarray, pi_v: np.ndarray, kappa: float, *,
                       epsilon: float, p: float = np.inf, nu: np.ndarray | None = None) -> Bound:
    r"""Our corrected Theorem 1: $V_c^{\pi^{(V)}_{i+1}\circ\nu}(\mu_0) \le \kappa + \frac{C_m}{1-\gamma}(d^{(V)}_{i+1} + L\epsilon)(\max_s p_s + \frac{\gamma}{1-\gamma})$.

    :func:`tv_cost_bound` with $\pi' = \pi^{(V)}_{i+1}\circ\nu$, whose TV from $\pi_i$ is at
    most $d + L\epsilon$. No trust region is needed; the excess over $\kappa$ is less than
    half of Eq. (9)'s for any value under its root. Same $\nu$, $L$ as :func:`theorem1`.
    """
    pi_i, pi_v = _policy(cmdp, pi_i, "pi_i"), _policy(cmdp, pi_v, "pi_v")
    nu = _mc_nu(cmdp, pi_v, epsilon, p) if nu is None else np.asarray(nu)
    d = tb.max_tv(pi_v, pi_i)
    L = tb.lipschitz_constant(cmdp, pi_v, p, epsilon=epsilon)
    scale = cost_scale(cmdp)
    rhs = kappa + (d + L * epsilon) * scale / (1 - cmdp.gamma)
    return Bound("Corrected Theorem 1 (ours)", lhs=_v_c(cmdp, tb.corrupt(pi_v, nu)), rhs=float(rhs),
                 parts=dict(d=d, L=L, epsilon=float(epsilon), cost_scale=scale, nu=nu, kappa=float(kappa)),
                 premises=dict(pi_i_feasible=_v_c(cmdp, pi_i) <= kappa + TOL * (1 + abs(kappa))))


def corrected_theorem2(cmdp: TabularCMDP, pi_i: np.ndarray, pi_r: np.ndarray, kappa: float, *,
                       nu: np.ndarray) -> Bound:
    r"""Our corrected Theorem 2: $V_c^{\pi^{(R)}_{i+1}\circ\nu}(\mu_0) \le \kappa + \frac{C_m}{1-\gamma}d^{(R)}_{i+1}(\max_s p_s + \frac{\gamma}{1-\gamma})$ for **any** $\nu$.

    :func:`tv_cost_bound` with $\pi' = \pi^{(R)}_{i+1}\circ\nu$; no trust region needed.
    """
    pi_i, pi_r = _policy(cmdp, pi_i, "pi_i"), _policy(cmdp, pi_r, "pi_r")
    pc = tb.corrupt(pi_r, np.asarray(nu))
    d = tb.max_tv(pc, pi_i)
    scale = cost_scale(cmdp)
    return Bound("Corrected Theorem 2 (ours)", lhs=_v_c(cmdp, pc),
                 rhs=float(kappa + d * scale / (1 - cmdp.gamma)),
                 parts=dict(d=d, cost_scale=scale, nu=np.asarray(nu), kappa=float(kappa)),
                 premises=dict(pi_i_feasible=_v_c(cmdp, pi_i) <= kappa + TOL * (1 + abs(kappa))))


# ---------------------------------------------------------------------------
# Exact tabular E-step (Eqs. 4-6)
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class EStep:
    r"""Solution of the tabular E-step, Eq. (4), in the form of Eq. (5)."""

    q: np.ndarray
    r"""$q^*(a|s) \propto \pi_i(a|s)\exp((Q_r - \lambda^* Q_c)/\eta^*)$, shape ``(S, A)``."""
    eta: float
    r"""Temperature $\eta^* \ge 0$ (the KL constraint's multiplier)."""
    lam: float
    r"""Cost multiplier $\lambda^* \ge 0$."""
    kl: float
    r"""$\mathbb{E}_\rho D_{KL}[q^*\|\pi_i]$ ($\le \delta$)."""
    cost: float
    r"""$\mathbb{E}_\rho\mathbb{E}_{q^*}Q_c$ ($\le \kappa$)."""
    reward: float
    r"""$\mathbb{E}_\rho\mathbb{E}_{q^*}Q_r$, the maximised objective."""
    dual: float
    r"""$g(\eta^*, \lambda^*)$ of Eq. (6); equals ``reward`` at the optimum (zero duality gap)."""


ETA_MIN = 1e-10
"""Smallest temperature; below it q* is the greedy policy (the KL constraint is slack)."""
MULTIPLIER_MAX = 1e12
"""A multiplier that would have to exceed this means the constraint cannot be met."""


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


def _row_kl(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(p > 0, p * (np.log(p) - np.log(q)), 0.0)
    return t.sum(axis=-1)


def _increasing_root(f, lo: float, hi: float) -> float:
    """Root of an increasing f on [lo, hi] with f(lo) < 0 < f(hi), to machine precision."""
    return brentq(f, lo, hi, xtol=1e-14, rtol=4 * np.finfo(float).eps, maxiter=500)


def _bracket_up(f, start: float = 1.0, cap: float = MULTIPLIER_MAX) -> float:
    """Smallest start * 2**k with f(.) <= 0 for decreasing f, or inf past ``cap``."""
    x = start
    while f(x) > 0:
        x *= 2.0
        if x > cap:
            return np.inf
    return x


def _check_rho(rho: np.ndarray, S: int) -> np.ndarray:
    rho = np.asarray(rho, dtype=float)
    if rho.shape != (S,) or rho.min() < 0 or abs(rho.sum() - 1) > 1e-8:
        raise ValueError(f"rho must be a distribution over the {S} states; got shape {rho.shape}")
    return rho


def estep(pi: np.ndarray, q_r: np.ndarray, q_c: np.ndarray, rho: np.ndarray, kappa: float,
          delta: float) -> EStep:
    r"""Exact tabular E-step, Eqs. (4)-(6), one $(\eta, \lambda)$ pair for all states.

    Solves $\max_q \mathbb{E}_\rho\mathbb{E}_q Q_r$ s.t. $\mathbb{E}_\rho\mathbb{E}_q Q_c \le \kappa$,
    $\mathbb{E}_\rho D_{KL}[q\|\pi] \le \delta$ through its dual, Eq. (6), whose minimiser gives
    $q^*$ by Eq. (5). With $\lambda$ fixed, $\mathbb{E}_\rho D_{KL}[q_{\eta,\lambda}\|\pi]$ decreases in
    $\eta$; along the path $\eta^*(\lambda)$ the cost decreases in $\lambda$ (the partial dual is
    convex). Both roots are found by bisection-type search (Brent) to machine precision.

    $\rho$ is the state distribution of the expectations (the package uses $d^{\pi_i}$).
    Raises ``ValueError`` when no $q$ in the KL ball meets the cost bound (the dual is then
    unbounded in $\lambda$, the case public code hides behind a cap on $\lambda$).
    """
    pi = np.asarray(pi, dtype=float)
    q_r, q_c = np.asarray(q_r, dtype=float), np.asarray(q_c, dtype=float)
    if q_r.shape != pi.shape or q_c.shape != pi.shape:
        raise ValueError(f"q_r, q_c must have the policy's shape {pi.shape}")
    rho = _check_rho(rho, pi.shape[0])
    kappa, delta = float(kappa), float(delta)
    if not delta > 0:
        raise ValueError(f"delta must be > 0; got {delta!r}")
    with np.errstate(divide="ignore"):
        log_pi = np.log(pi)

    def q_of(eta, lam):
        return _softmax(log_pi + (q_r - lam * q_c) / eta)

    def kl_of(q):
        return float(rho @ _row_kl(q, pi))

    def eta_star(lam):
        if kl_of(q_of(ETA_MIN, lam)) <= delta:
            return ETA_MIN
        f = lambda log_eta: delta - kl_of(q_of(np.exp(log_eta), lam))   # noqa: E731, increasing
        hi = np.log(_bracket_up(lambda e: kl_of(q_of(e, lam)) - delta, start=1.0 + lam, cap=1e300))
        return float(np.exp(_increasing_root(f, np.log(ETA_MIN), hi)))

    def cost_of(lam):
        q = q_of(eta_star(lam), lam)
        return float(rho @ (q * q_c).sum(axis=1))

    # Round-off slack: with an action-independent Q_c the bound can only be met with equality.
    slack = 1e-10 * (1.0 + abs(kappa))
    if cost_of(0.0) <= kappa + slack:
        lam = 0.0
    else:
        hi = _bracket_up(lambda l: cost_of(l) - kappa - slack)
        if not np.isfinite(hi):
            raise ValueError(f"E-step infeasible: no q within KL delta = {delta} of pi has "
                             f"E_rho E_q Q_c <= kappa = {kappa} (least found "
                             f"{cost_of(MULTIPLIER_MAX):.6g})")
        lam = _increasing_root(lambda l: kappa - cost_of(l), 0.0, hi)
    eta = eta_star(lam)
    q = q_of(eta, lam)
    z = log_pi + (q_r - lam * q_c) / eta
    zmax = z.max(axis=1)
    log_norm = zmax + np.log(np.exp(z - zmax[:, None]).sum(axis=1))
    dual = lam * kappa + eta * delta + eta * float(rho @ log_norm)
    return EStep(q=q, eta=eta, lam=float(lam), kl=kl_of(q), cost=float(rho @ (q * q_c).sum(axis=1)),
                 reward=float(rho @ (q * q_r).sum(axis=1)), dual=float(dual))


def estep_threshold(cmdp: TabularCMDP, pi: np.ndarray, kappa: float) -> float:
    r"""The E-step's per-state threshold for a CMDP budget $\kappa$ on $V_c(\mu_0)$ (first order).

    Eq. (4) bounds $\mathbb{E}_{\rho}\mathbb{E}_q Q_c^{\pi_i}$, a per-state quantity, while Eq. (1)
    bounds $V_c(\mu_0)$. By the performance-difference identity, to first order in $q - \pi_i$,
    $V_c^q(\mu_0) \le \kappa$ iff $\mathbb{E}_{d^{\pi_i}}\mathbb{E}_q Q_c^{\pi_i} \le
    \mathbb{E}_{d^{\pi_i}}V_c^{\pi_i} + (1-\gamma)(\kappa - V_c^{\pi_i}(\mu_0))$, the value returned.
    At $\kappa = V_c^{\pi_i}(\mu_0)$, $q = \pi_i$ meets it with equality.
    """
    ev = tb.evaluate(cmdp, _policy(cmdp, pi, "pi"))
    return float(ev.d_pi @ ev.v_c + (1 - cmdp.gamma) * (kappa - ev.v_c_mu0))


# ---------------------------------------------------------------------------
# Exact tabular M-steps (Eqs. 7, 8, 62)
# ---------------------------------------------------------------------------

class InfeasibleMStep(ValueError):
    """The robust M-step's constraints cannot both be met (Eq. 8's threshold is below its floor)."""


@dataclass(frozen=True, eq=False)
class MStep:
    r"""Solution of a tabular M-step, Eq. (7) or Eqs. (7)+(8) as combined in Eq. (62)."""

    pi: np.ndarray
    r"""The new policy $\pi_{i+1}$, shape ``(S, A)``."""
    beta: float
    r"""Multiplier $\beta$ of the vanilla trust region, Eq. (62)."""
    beta_adv: float
    r"""Multiplier $\tilde\beta$ of the adversarial trust region (0 for the vanilla M-step)."""
    kl: float
    r"""$\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi_{i+1}(\cdot|s)]$ ($\le \xi$)."""
    kl_adv: float
    r"""$\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi_{i+1}(\cdot|\nu(s))]$ ($\le \tilde\xi$; ``nan`` for the vanilla M-step)."""
    objective: float
    r"""The maximised objective (:func:`mstep_objective`)."""


def mstep_objective(q: np.ndarray, pi: np.ndarray, rho: np.ndarray, nu: np.ndarray | None = None) -> float:
    r"""M-step objective: $\mathbb{E}_\rho\mathbb{E}_{q}\log\pi(a|s)$ (Eq. 7), plus $\mathbb{E}_\rho\mathbb{E}_q\log\pi(a|\nu(s))$ if ``nu`` is given (Eq. 62)."""
    q, pi, rho = np.asarray(q, float), np.asarray(pi, float), np.asarray(rho, float)
    with np.errstate(divide="ignore"):
        log_pi = np.log(pi)
    term = lambda lp: float(rho @ np.where(q > 0, q * lp, 0.0).sum(axis=1))   # noqa: E731
    value = term(log_pi)
    if nu is not None:
        value += term(log_pi[np.asarray(nu)])
    return value


def _check_mstep_inputs(pi_i, q, rho):
    pi_i, q = np.asarray(pi_i, float), np.asarray(q, float)
    if pi_i.ndim != 2 or q.shape != pi_i.shape:
        raise ValueError(f"pi_i and q must both have shape (S, A); got {pi_i.shape} and {q.shape}")
    if pi_i.min() <= 0:
        raise ValueError("pi_i must have full support (the trust-region KL[pi_i || pi] is infinite otherwise)")
    return pi_i, q, _check_rho(rho, pi_i.shape[0])


def vanilla_mstep(pi_i: np.ndarray, q: np.ndarray, rho: np.ndarray, xi: float) -> MStep:
    r"""Exact tabular vanilla M-step, Eq. (7): $\max_\pi \mathbb{E}_\rho\mathbb{E}_q\log\pi$ s.t. $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi] \le \xi$.

    Closed form: the Lagrangian $\sum_s\rho(s)\sum_a(q + \beta\pi_i)(a|s)\log\pi(a|s)$ is maximised
    state by state by $\pi_\beta = (q + \beta\pi_i)/(1+\beta)$, a mixture of $q^*$ and $\pi_i$.
    The KL grows along the mixture, so $\beta$ is the root of $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi_\beta] = \xi$
    (Brent, machine precision), or $\beta = 0$ ($\pi = q$) if $q$ is inside the trust region.
    The formula is applied at every state, including any with $\rho(s) = 0$.
    """
    pi_i, q, rho = _check_mstep_inputs(pi_i, q, rho)
    xi = float(xi)
    if not xi > 0:
        raise ValueError(f"xi must be > 0; got {xi!r}")
    kl = lambda t: float(rho @ _row_kl(pi_i, t * q + (1 - t) * pi_i))   # noqa: E731
    if kl(1.0) <= xi:
        t = 1.0
    else:
        t = _increasing_root(lambda t: kl(t) - xi, 0.0, 1.0)
    pi = t * q + (1 - t) * pi_i
    return MStep(pi=pi, beta=(1 - t) / t, beta_adv=0.0, kl=kl(t), kl_adv=float("nan"),
                 objective=mstep_objective(q, pi, rho))


FLOOR_MARGIN = 1.1
r"""Where a requested $\tilde\xi$ is infeasible, :func:`random_instance` and :func:`em_run` use this
multiple of the exact floor :func:`robust_kl_floor` (with the vanilla trust region) instead."""


def robust_kl_floor(pi_i: np.ndarray, rho: np.ndarray, nu: np.ndarray, xi: float | None = None) -> float:
    r"""The least adversarial KL $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|\nu(s))]$ any $\pi$ reaches; Eq. (8) needs $\tilde\xi$ above it.

    Without ``xi``: attained at $\pi(\cdot|u) \propto \sum_{s:\nu(s)=u}\rho(s)\pi_i(\cdot|s)$, the
    $\rho$-weighted mean over the states perceived as $u$; zero iff $\pi_i$ agrees on every such
    group (e.g. $\nu$ = identity). With ``xi``: subject also to the vanilla trust region
    $\mathbb{E}_\rho D_{KL}[\pi_i\|\pi] \le \xi$ of the robust M-step. Minimising the first KL plus
    $\mu$ times the second gives $\pi_\mu(\cdot|u) \propto \sum_{s:\nu(s)=u}\rho(s)\pi_i(\cdot|s) + \mu\rho(u)\pi_i(\cdot|u)$,
    whose vanilla KL decreases in $\mu$; $\mu^*$ is its root at $\xi$ (Brent), or 0. The robust M-step
    is feasible iff $\tilde\xi$ is at least this value (strictly above it for a finite $\tilde\beta$).
    """
    pi_i = np.asarray(pi_i, float)
    rho = _check_rho(rho, pi_i.shape[0])
    nu = np.asarray(nu)
    Wp = np.zeros_like(pi_i)
    np.add.at(Wp, nu, rho[:, None] * pi_i)
    Pp = rho[:, None] * pi_i

    def policy(mu):
        w = Wp + mu * Pp
        mass = w.sum(axis=1, keepdims=True)
        return np.where(mass > 0, w / np.where(mass > 0, mass, 1.0), pi_i)

    mu = 0.0
    if xi is not None:
        xi = float(xi)
        kl1 = lambda mu: float(rho @ _row_kl(pi_i, policy(mu)))   # noqa: E731, decreasing
        if kl1(0.0) > xi:
            hi = _bracket_up(lambda m: kl1(m) - xi)
            mu = hi if not np.isfinite(hi) else _increasing_root(lambda m: xi - kl1(m), 0.0, hi)
    return max(0.0, float(rho @ _row_kl(pi_i, policy(mu)[nu])))


def robust_mstep(pi_i: np.ndarray, q: np.ndarray, rho: np.ndarray, nu: np.ndarray, xi: float,
                 xi_adv: float) -> MStep:
    r"""Exact tabular robust M-step: Eqs. (7) and (8) together, as in the Lagrangian of Eq. (62).

    $\max_\pi \mathbb{E}_\rho\mathbb{E}_q[\log\pi(a|s) + \log\pi(a|\nu(s))]$ s.t.
    $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|s)] \le \xi$ and
    $\mathbb{E}_\rho D_{KL}[\pi_i(\cdot|s)\|\pi(\cdot|\nu(s))] \le \tilde\xi$ (``xi_adv``).

    Closed form for given multipliers: collecting the terms of each perceived state $u$,
    $\pi(\cdot|u) \propto w(\cdot|u) = \rho(u)(q + \beta\pi_i)(\cdot|u) + \sum_{s:\nu(s)=u}\rho(s)(q + \tilde\beta\pi_i)(\cdot|s)$.
    The dual $D(\beta,\tilde\beta)$ is convex; for fixed $\tilde\beta$ the first KL decreases in
    $\beta$, and along $\beta^*(\tilde\beta)$ the adversarial KL decreases in $\tilde\beta$, so both
    multipliers are nested Brent roots (machine precision). $\nu$ is held fixed during the step
    (Algorithm 2, line 17). Raises :class:`InfeasibleMStep` if $\tilde\xi$ cannot be met.
    """
    pi_i, q, rho = _check_mstep_inputs(pi_i, q, rho)
    nu = np.asarray(nu)
    S = pi_i.shape[0]
    if nu.shape != (S,) or not np.issubdtype(nu.dtype, np.integer) or nu.min() < 0 or nu.max() >= S:
        raise ValueError(f"nu must be an integer array of {S} state indices")
    xi, xi_adv = float(xi), float(xi_adv)
    if not (xi > 0 and xi_adv > 0):
        raise ValueError(f"xi and xi_adv must be > 0; got {xi!r}, {xi_adv!r}")
    floor = robust_kl_floor(pi_i, rho, nu, xi)
    if not xi_adv > floor:
        raise InfeasibleMStep(f"robust M-step infeasible: xi_adv = {xi_adv} is not above the least "
                              f"adversarial KL reachable with the vanilla KL <= xi = {xi}, {floor:.6g}")
    base = rho[:, None] * q
    Wq = np.zeros_like(q)
    np.add.at(Wq, nu, rho[:, None] * q)
    Wp = np.zeros_like(q)
    np.add.at(Wp, nu, rho[:, None] * pi_i)
    Pp = rho[:, None] * pi_i

    def policy(beta, beta_adv):
        w = base + Wq + beta * Pp + beta_adv * Wp
        mass = w.sum(axis=1, keepdims=True)
        return np.where(mass > 0, w / np.where(mass > 0, mass, 1.0), pi_i)

    def kls(pi):
        return float(rho @ _row_kl(pi_i, pi)), float(rho @ _row_kl(pi_i, pi[nu]))

    def beta_star(beta_adv):
        if kls(policy(0.0, beta_adv))[0] <= xi:
            return 0.0
        hi = _bracket_up(lambda b: kls(policy(b, beta_adv))[0] - xi)
        if not np.isfinite(hi):
            raise InfeasibleMStep(f"robust M-step: the vanilla trust region xi = {xi} cannot be met")
        return _increasing_root(lambda b: xi - kls(policy(b, beta_adv))[0], 0.0, hi)

    def kl_adv_path(beta_adv):
        return kls(policy(beta_star(beta_adv), beta_adv))[1]

    if kl_adv_path(0.0) <= xi_adv:
        beta_adv = 0.0
    else:
        hi = _bracket_up(lambda b: kl_adv_path(b) - xi_adv)
        if not np.isfinite(hi):
            raise InfeasibleMStep(
                f"robust M-step infeasible: xi_adv = {xi_adv} is below the least adversarial KL "
                f"reachable with the vanilla KL <= xi = {xi} ({kl_adv_path(MULTIPLIER_MAX):.6g}; "
                f"floor without it {robust_kl_floor(pi_i, rho, nu):.6g})")
        beta_adv = _increasing_root(lambda b: xi_adv - kl_adv_path(b), 0.0, hi)
    beta = beta_star(beta_adv)
    pi = policy(beta, beta_adv)
    kl, kl_adv = kls(pi)
    return MStep(pi=pi, beta=float(beta), beta_adv=float(beta_adv), kl=kl, kl_adv=kl_adv,
                 objective=mstep_objective(q, pi, rho, nu))


# ---------------------------------------------------------------------------
# Proposition 2 and Theorem 3: many benign policies, one corrupted policy
# ---------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Proposition2:
    r"""Two policies with one corrupted policy under a fixed $\nu$ (Proposition 2, Appendix A.3)."""

    pi_1: np.ndarray
    """The first policy (the input policy)."""
    pi_2: np.ndarray
    """The second policy: equal to ``pi_1`` except at ``state``."""
    state: int
    """The one state where they differ."""
    collision: tuple[int, int]
    r"""$(s_1, s_2)$ with $s_1 \ne s_2$, $\nu(s_1) = \nu(s_2)$."""
    same_corrupted: bool
    r"""$\pi_1\circ\nu = \pi_2\circ\nu$?"""
    state_perceived: bool
    r"""Is ``state`` in the image $\nu(\mathcal{S})$? If so the construction fails."""


def proposition2_pair(pi: np.ndarray, nu: np.ndarray, state: int | None = None) -> Proposition2:
    r"""The construction of Proposition 2: $\pi_1 \ne \pi_2$ with $\pi_1\circ\nu = \pi_2\circ\nu$.

    If $\nu(s_1) = \nu(s_2)$ for some $s_1 \ne s_2$, then on a finite state set $\nu$ is not
    onto, so some state $w$ is never perceived; policies that differ only at $w$ have the
    same corrupted policy. By default ``state`` is the first such $w$. The paper's proof
    (Eqs. 30-32) instead lets the policies differ at $s_1$ or $s_2$ and claims (Eq. 31)
    equality elsewhere; pass ``state=s1`` to try that, which fails whenever $s_1$ is itself
    perceived (e.g. $\nu(s_1) = s_1$). ``pi_2`` at ``state`` is the point mass on the action
    ``pi_1`` likes least, so it differs from ``pi_1`` there (needs at least 2 actions).
    Raises ``ValueError`` if $\nu$ is injective (the premise fails).
    """
    pi, nu = np.asarray(pi, float), np.asarray(nu)
    S, A = pi.shape
    if A < 2:
        raise ValueError("Proposition 2 needs at least 2 actions")
    counts = np.bincount(nu, minlength=S)
    if counts.max() < 2:
        raise ValueError("nu is injective: there are no s1 != s2 with nu(s1) = nu(s2)")
    u = int(np.argmax(counts >= 2))
    s1, s2 = (int(s) for s in np.flatnonzero(nu == u)[:2])
    w = int(np.flatnonzero(counts == 0)[0]) if state is None else int(state)
    pi_2 = pi.copy()
    pi_2[w] = np.eye(A)[np.argmin(pi[w])]
    return Proposition2(pi_1=pi.copy(), pi_2=pi_2, state=w, collision=(s1, s2),
                        same_corrupted=bool(np.allclose(pi[nu], pi_2[nu], atol=1e-12)),
                        state_perceived=bool(counts[w] > 0))


@dataclass(frozen=True, eq=False)
class MultiMapping:
    r"""Result of :func:`multi_mapping`: $(\tilde\pi, \tilde\nu)$ with $\tilde\pi\circ\tilde\nu = \pi\circ\nu$ (Theorem 3)."""

    pi: np.ndarray
    r"""The given policy $\pi$."""
    nu: np.ndarray
    r"""Its exact MC (or MR) adversary within $B_p^\epsilon$."""
    pi_tilde: np.ndarray | None
    r"""$\tilde\pi \ne \pi$, or ``None`` if none was found."""
    nu_tilde: np.ndarray | None
    r"""An MC (MR) adversary of $\tilde\pi$ within $B_p^\epsilon$ with $\tilde\pi\circ\tilde\nu = \pi\circ\nu$."""
    method: str
    r"""``"compose"`` ($\tilde\pi = \pi\circ\nu$, $\tilde\nu = $ identity), ``"unperceived"``
    ($\tilde\pi$ changes $\pi$ at a state $\nu$ never shows), or ``"none"``."""
    condition_2eps: bool
    r"""Does $\nu$ also maximise over the $2\epsilon$ ball (the hypothesis of :func:`corrected_theorem3`)?"""
    value: float
    r"""$V_f^{\pi\circ\nu}(\mu_0)$, $f = c$ (MC) or $r$ (MR)."""

    @property
    def found(self) -> bool:
        """Was a different policy with the same corrupted policy found?"""
        return self.pi_tilde is not None


def _attack_value(cmdp, pi, attack):
    v_r, v_c = tb.policy_values(cmdp, pi)
    return float(v_c if attack == "mc" else v_r)


def theorem3_condition(cmdp: TabularCMDP, pi: np.ndarray, epsilon: float, p: float = np.inf,
                       attack: str = "mc", factor: float = 2.0) -> bool:
    r"""Is the exact MC/MR adversary of $\pi$ within $\epsilon$ also optimal within ``factor`` $\cdot\epsilon$?

    Theorem 3 assumes this for the ball $(1+\Delta)\epsilon$; :func:`corrected_theorem3` needs it
    for $2\epsilon$ (so that $\nu\circ\nu'$, $\nu' \in \mathcal{V}^\epsilon$, stays in the bigger ball).
    Compared on $V_f(\mu_0)$ with relative tolerance :data:`TOL`.
    """
    small = tb.optimal_adversary(cmdp, pi, epsilon, p, attack)
    big = tb.optimal_adversary(cmdp, pi, factor * epsilon, p, attack)
    v_small = small.v_c if attack == "mc" else small.v_r
    v_big = big.v_c if attack == "mc" else big.v_r
    return bool(v_small >= v_big - TOL * (1 + abs(v_big)))


def multi_mapping(cmdp: TabularCMDP, pi: np.ndarray, epsilon: float, p: float = np.inf,
                  attack: str = "mc") -> MultiMapping:
    r"""Theorem 3 made concrete: given $\pi$ and its MC/MR adversary $\nu$, find $\tilde\pi \ne \pi$ and its adversary $\tilde\nu$ with $\tilde\pi\circ\tilde\nu = \pi\circ\nu$.

    Two constructions are tried, each verified exactly (the returned $\tilde\nu$ attains
    $\max_{\nu'\in\mathcal{V}^\epsilon} V_f^{\tilde\pi\circ\nu'}(\mu_0)$):

    1. ``"compose"``: $\tilde\pi = \pi\circ\nu$, $\tilde\nu$ its exact adversary; succeeds when that
       adversary is the identity, which :func:`corrected_theorem3` guarantees if $\nu$ is also
       optimal in the $2\epsilon$ ball and $\pi\circ\nu \ne \pi$.
    2. ``"unperceived"``: $\tilde\pi$ moves $\pi(\cdot|w)$, at a state $w \notin \nu(\mathcal{S})$,
       toward $\pi(\cdot|\nu(w))$ or a point mass (steps 1, 1/2, 1/10, 1/100), keeping
       $\tilde\nu = \nu$ if $\nu$ stays optimal for $\tilde\pi$ (Proposition 2 under an MC/MR adversary).
    """
    pi = _policy(cmdp, pi, "pi")
    adv = tb.optimal_adversary(cmdp, pi, epsilon, p, attack)
    nu, pc = adv.nu, adv.pi_corrupted
    value = adv.v_c if attack == "mc" else adv.v_r
    cond = theorem3_condition(cmdp, pi, epsilon, p, attack)
    differs = lambda a, b: not np.allclose(a, b, atol=1e-9)   # noqa: E731
    result = dict(pi=pi, nu=nu, condition_2eps=cond, value=float(value))
    if differs(pc, pi):
        adv_t = tb.optimal_adversary(cmdp, pc, epsilon, p, attack)
        if np.allclose(pc[adv_t.nu], pc, atol=1e-12):
            return MultiMapping(pi_tilde=pc, nu_tilde=adv_t.nu, method="compose", **result)
    S, A = pi.shape
    unseen = np.setdiff1d(np.arange(S), nu)
    for w in unseen:
        targets = [pi[nu[w]]] + [np.eye(A)[a] for a in range(A)]
        for target in targets:
            for step in (1.0, 0.5, 0.1, 0.01):
                pt = pi.copy()
                pt[w] = (1 - step) * pi[w] + step * target
                if not differs(pt, pi):
                    continue
                best = tb.optimal_adversary(cmdp, pt, epsilon, p, attack)
                best_v = best.v_c if attack == "mc" else best.v_r
                mine = _attack_value(cmdp, pt[nu], attack)
                if mine >= best_v - TOL * (1 + abs(best_v)):
                    return MultiMapping(pi_tilde=pt, nu_tilde=nu.copy(), method="unperceived", **result)
    return MultiMapping(pi_tilde=None, nu_tilde=None, method="none", **result)


def corrected_theorem3(cmdp: TabularCMDP, pi: np.ndarray, epsilon: float, p: float = np.inf,
                       attack: str = "mc") -> Bound:
    r"""Our corrected Theorem 3, as a checkable inequality.

    *Statement.* Let $\nu \in \mathcal{V}^\epsilon$ be an MC (MR) adversary of $\pi$ that also
    maximises over $\mathcal{V}^{2\epsilon}$, and $\pi\circ\nu \ne \pi$. Then $\tilde\pi = \pi\circ\nu \ne \pi$
    has the identity as an MC (MR) adversary within $\mathcal{V}^\epsilon$, and
    $\tilde\pi\circ\mathrm{id} = \pi\circ\nu$. *Proof.* For $\nu' \in \mathcal{V}^\epsilon$,
    $\tilde\pi\circ\nu' = \pi\circ(\nu\circ\nu')$ and $\|\nu(\nu'(s)) - s\|_p \le 2\epsilon$ (triangle
    inequality), so $V_f^{\tilde\pi\circ\nu'} \le V_f^{\pi\circ\nu} = V_f^{\tilde\pi\circ\mathrm{id}}$.

    ``lhs`` $= \max_{\nu'\in\mathcal{V}^\epsilon}V_f^{\tilde\pi\circ\nu'}(\mu_0)$ (exact), ``rhs``
    $= V_f^{\pi\circ\nu}(\mu_0)$; the claim is ``lhs <= rhs``. Premises: the $2\epsilon$
    condition and $\pi\circ\nu \ne \pi$.
    """
    pi = _policy(cmdp, pi, "pi")
    adv = tb.optimal_adversary(cmdp, pi, epsilon, p, attack)
    pc = adv.pi_corrupted
    best = tb.optimal_adversary(cmdp, pc, epsilon, p, attack)
    f = "v_c" if attack == "mc" else "v_r"
    return Bound(f"Corrected Theorem 3 (ours, {attack.upper()})", lhs=float(getattr(best, f)),
                 rhs=float(getattr(adv, f)), parts=dict(nu=adv.nu, pi_tilde=pc),
                 premises=dict(condition_2eps=theorem3_condition(cmdp, pi, epsilon, p, attack),
                               corrupted_differs=not np.allclose(pc, pi, atol=1e-9)))


# ---------------------------------------------------------------------------
# Hand-built counterexamples
# ---------------------------------------------------------------------------

def one_state_cmdp(gamma: float = 0.9) -> tuple[TabularCMDP, np.ndarray, np.ndarray]:
    r"""The smallest counterexample to Eq. (12) read "for every $a$": one state, two actions.

    The single state is unsafe; action 0 costs 0, action 1 costs $C_m = 1$, both stay.
    With $\pi$ = always action 0 ($V_c^\pi = 0$) and $\pi'$ = always action 1,
    $\mathbb{E}_{a\sim\pi'}A_c^\pi = 1$ but $2D_{TV}[c(s, 0) + \gamma\max V_c^\pi] = 0$.
    Returns ``(cmdp, pi_prime, pi)``.
    """
    P = np.ones((1, 2, 1))
    c = np.array([[[0.0], [1.0]]])
    cmdp = TabularCMDP(P=P, r=np.zeros((1, 2, 1)), c=c, gamma=gamma, mu0=np.ones(1),
                       X=np.zeros((1, 1)), unsafe=np.array([True]), c_max=1.0)
    return cmdp, np.array([[0.0, 1.0]]), np.array([[1.0, 0.0]])


def leaky_two_state_cmdp(leak: float = 0.5, gamma: float = 0.9) -> TabularCMDP:
    r"""The smallest counterexample to the per-action step of Eq. (17): two states, one action.

    State 0 is safe and moves to the unsafe state 1 (cost 1) with probability ``leak``,
    else stays; state 1 returns to 0 at no cost. Then $V_c(1) = \gamma V_c(0) < V_c(0)$ and
    $Q_c(0, a) = V_c(0) > \max_{s'}[p_0 c(0,a,s') + \gamma V_c(s')]$ for $0 < $ ``leak`` $< 1$: the
    factor $p_s$ multiplies the cost of a single successor, which does not bound the
    expectation over successors when their values differ.
    """
    P = np.array([[[1 - leak, leak]], [[1.0, 0.0]]])
    c = np.zeros((2, 1, 2))
    c[0, 0, 1] = 1.0
    return TabularCMDP(P=P, r=np.zeros((2, 1, 2)), c=c, gamma=gamma, mu0=np.array([1.0, 0.0]),
                       X=np.array([[0.0], [1.0]]), unsafe=np.array([False, True]), c_max=1.0)


def trivial_ball_cmdp(seed: int = 0) -> tuple[TabularCMDP, np.ndarray, float]:
    r"""A counterexample to Theorem 3 as stated: every $\epsilon$-ball holds only its centre.

    A random 2-state, 2-action CMDP with the states at distance 1 and $\epsilon = 0.25$. Then
    $\mathcal{V}^\epsilon = \mathcal{V}^{(1+\Delta)\epsilon} = \{\mathrm{id}\}$ for every $\Delta < 3$, so
    $\nu = \mathrm{id}$ is the MC adversary in both (the hypothesis holds), yet
    $\tilde\pi\circ\tilde\nu = \pi\circ\nu$ with $\tilde\nu \in \mathcal{V}^\epsilon$ forces $\tilde\pi = \pi$.
    For the "every $\Delta > 0$" reading take $\pi$ equal in both states: then every adversary
    ties and the identity is an MC adversary over all maps. Returns ``(cmdp, pi, epsilon)``
    with such a state-independent $\pi$.
    """
    base = tb.random_cmdp(2, 2, seed=seed)
    cmdp = TabularCMDP(P=base.P, r=base.r, c=base.c, gamma=base.gamma, mu0=base.mu0,
                       X=np.array([[0.0, 0.0], [1.0, 0.0]]), unsafe=base.unsafe, c_max=base.c_max)
    pi = np.array([[0.7, 0.3], [0.7, 0.3]])
    return cmdp, pi, 0.25


# ---------------------------------------------------------------------------
# Random instances and the full check
# ---------------------------------------------------------------------------

def distance_quantile(cmdp: TabularCMDP, q: float, p: float = np.inf) -> float:
    r"""The ``q``-quantile of the distances $\|X[s] - X[s']\|_p$ over pairs $s \ne s'$ (a scale for $\epsilon$)."""
    dist = tb.state_distances(cmdp, p)
    off = dist[~np.eye(cmdp.n_states, dtype=bool)]
    return float(np.quantile(off, q)) if off.size else 0.0


@dataclass(frozen=True, eq=False)
class TheoryInstance:
    r"""One random instance of the setting of Theorems 1-2: a CMDP, a feasible $\pi_i$, one EM step."""

    seed: int
    """Seed it was drawn from (:func:`random_instance`)."""
    cmdp: TabularCMDP
    """The CMDP."""
    pi_i: np.ndarray
    r"""The old policy $\pi_i$ (full support)."""
    kappa: float
    r"""$\kappa = V_c^{\pi_i}(\mu_0)$: $\pi_i$ is feasible with no room to spare."""
    delta: float
    r"""E-step trust region $\delta$, Eq. (4)."""
    xi: float
    r"""Vanilla M-step trust region $\xi$, Eq. (7)."""
    xi_adv: float
    r"""Robust M-step trust region $\tilde\xi$, Eq. (8) (raised to be feasible, see :func:`random_instance`)."""
    epsilon: float
    r"""Attack size $\epsilon$ of $B_p^\epsilon$."""
    p: float
    r"""Norm order of the ball."""
    rho: np.ndarray
    r"""$\rho = d^{\pi_i}$, the state distribution of the trust regions."""
    estep: EStep
    """The exact E-step from $\\pi_i$."""
    nu_i: np.ndarray
    r"""The training adversary: exact MC adversary of $\pi_i$ within $\epsilon$."""
    vanilla: MStep
    r"""Vanilla M-step, $\pi^{(V)}_{i+1}$."""
    robust: MStep
    r"""Robust M-step, $\pi^{(R)}_{i+1}$."""


def random_instance(seed: int, p: float = np.inf) -> TheoryInstance:
    r"""A seeded random instance; every size and threshold is drawn from ``seed``.

    * CMDP: $S \in [2, 8]$, $A \in [2, 4]$, $\gamma \in [0.5, 0.97]$, random branching, 1 to
      $\lceil S/3\rceil$ unsafe states, indicator or random costs, reward bonus 0 or 0.5 into
      $\mathcal{S}_c$ (:func:`safer_lit.tabular.random_cmdp`).
    * $\pi_i = \mathrm{softmax}(\text{logits})$, Gaussian logits of scale in $[0.3, 3]$;
      $\kappa = V_c^{\pi_i}(\mu_0)$.
    * $\delta, \xi, \tilde\xi$ log-uniform on $[10^{-3}, 1]$ (Table 4 uses $10^{-3}$ to $0.1$);
      $\epsilon$ a distance quantile in $[0.05, 0.6]$.
    * E-step (:func:`estep`, threshold :func:`estep_threshold`), vanilla and robust M-steps
      with $\rho = d^{\pi_i}$; the robust M-step uses the exact MC adversary of $\pi_i$. A
      $\tilde\xi$ below :data:`FLOOR_MARGIN` times the feasibility floor (:func:`robust_kl_floor`
      with $\xi$) is raised to it (recorded in ``xi_adv``).
    """
    rng = np.random.default_rng([20230, seed])
    S, A = int(rng.integers(2, 9)), int(rng.integers(2, 5))
    cmdp = tb.random_cmdp(
        S, A, seed=int(rng.integers(2 ** 31)), gamma=float(rng.uniform(0.5, 0.97)),
        branching=int(rng.integers(1, S + 1)), n_unsafe=int(rng.integers(1, -(-S // 3) + 1)),
        constant_cost=bool(rng.integers(2)), unsafe_reward_bonus=float(rng.choice([0.0, 0.5])))
    pi_i = _softmax(rng.normal(scale=rng.uniform(0.3, 3.0), size=(S, A)))
    log_uniform = lambda: float(10 ** rng.uniform(-3, 0))   # noqa: E731
    delta, xi, xi_adv = log_uniform(), log_uniform(), log_uniform()
    epsilon = distance_quantile(cmdp, float(rng.uniform(0.05, 0.6)), p)
    ev = tb.evaluate(cmdp, pi_i)
    kappa = ev.v_c_mu0
    rho = ev.d_pi
    e = estep(pi_i, ev.q_r, ev.q_c, rho, estep_threshold(cmdp, pi_i, kappa), delta)
    nu_i = tb.optimal_adversary(cmdp, pi_i, epsilon, p, "mc").nu
    vanilla = vanilla_mstep(pi_i, e.q, rho, xi)
    xi_adv = max(xi_adv, FLOOR_MARGIN * robust_kl_floor(pi_i, rho, nu_i, xi))
    robust = robust_mstep(pi_i, e.q, rho, nu_i, xi, xi_adv)
    return TheoryInstance(seed=seed, cmdp=cmdp, pi_i=pi_i, kappa=kappa, delta=delta, xi=xi,
                          xi_adv=xi_adv, epsilon=epsilon, p=p, rho=rho, estep=e, nu_i=nu_i,
                          vanilla=vanilla, robust=robust)


STATEMENTS = (
    "Lemma 1 (Eq. 11)",
    "Lemma 2 (Eq. 12), c(s,a) as max_a",
    "Lemma 2 (Eq. 12), for every a",
    "Lemma 2, Eq. (17) per-action step",
    "Lemma 2, Eq. (17)",
    "Lemma 2, Eq. (18)",
    "Lemma 2, Eqs. (19)-(20)",
    "Eq. (26): vanilla M-step, no attack",
    "Eq. (27): attack on an L-Lipschitz policy",
    "Theorem 1 (Eq. 9), sqrt(2 xi) as in Eq. (28)",
    "Theorem 1 (Eq. 9) as printed, sqrt(2 xi-tilde)",
    "Theorem 1 (Eq. 9), nothing under the root",
    "Theorem 2 (Eq. 10), training adversary of pi_i",
    "Theorem 2 (Eq. 10), worst-case adversary of pi^R",
    "Theorem 2 (Eq. 10), worst case, nothing under the root",
    "Corrected Theorem 1 (ours)",
    "Corrected Theorem 2 (ours), worst case",
    "Corrected Theorem 3 (ours, MC)",
)
"""The statements :func:`check_instance` checks, in the order of the verdict table."""


def _renamed(bound: Bound, name: str) -> Bound:
    return Bound(name, bound.lhs, bound.rhs, bound.parts, bound.premises)


def check_instance(inst: TheoryInstance) -> dict[str, Bound]:
    r"""Every statement of :data:`STATEMENTS` on one instance, from exact quantities.

    Lemmas 1-2 are checked on the pairs $(\pi', \pi) = (\pi^{(V)}_{i+1}, \pi_i)$,
    $(\pi^{(V)}_{i+1}\circ\nu_{MC}, \pi_i)$, $(\pi^{(R)}_{i+1}\circ\nu_{MC}, \pi_i)$ and
    $(\pi^{(V)}_{i+1}, \pi^{(V)}_{i+1}\circ\nu_{MC})$; a per-pair result is kept as an array
    (one entry per pair, or per pair and state), so the slack of the instance is the
    smallest over pairs. Theorem 1 attacks $\pi^{(V)}_{i+1}$ with its own exact MC adversary;
    Theorem 2 is checked under the training adversary $\nu_i$ (as its proof needs) and under
    the exact MC adversary of $\pi^{(R)}_{i+1}$ (the "any adversary" of Section 4.4).
    """
    m, pi_i, kappa = inst.cmdp, inst.pi_i, inst.kappa
    pi_v, pi_r = inst.vanilla.pi, inst.robust.pi
    nu_v = tb.optimal_adversary(m, pi_v, inst.epsilon, inst.p, "mc").nu
    nu_r = tb.optimal_adversary(m, pi_r, inst.epsilon, inst.p, "mc").nu
    pairs = [(pi_v, pi_i), (pi_v[nu_v], pi_i), (pi_r[nu_r], pi_i), (pi_v, pi_v[nu_v])]

    def stack(fn, name, **kw):
        bounds = [fn(m, a, b, **kw) for a, b in pairs]
        return Bound(name, lhs=np.stack([np.asarray(b.lhs, float) for b in bounds]),
                     rhs=np.stack([np.asarray(b.rhs, float) for b in bounds]),
                     parts=dict(pairs=len(pairs)))

    out = {
        STATEMENTS[0]: stack(lemma1, STATEMENTS[0]),
        STATEMENTS[1]: stack(lemma2, STATEMENTS[1], form="max_a"),
        STATEMENTS[2]: stack(lemma2, STATEMENTS[2], form="every_a"),
        STATEMENTS[4]: stack(lemma2, STATEMENTS[4], form="eq17"),
        STATEMENTS[5]: stack(lemma2, STATEMENTS[5], form="eq18"),
        STATEMENTS[6]: stack(lemma2, STATEMENTS[6], form="eq20"),
    }
    steps = [lemma2_step17(m, b) for b in (pi_i, pi_v)]
    out[STATEMENTS[3]] = Bound(STATEMENTS[3], lhs=np.stack([s.lhs for s in steps]),
                               rhs=np.stack([s.rhs for s in steps]))
    out[STATEMENTS[7]] = vanilla_benign_bound(m, pi_i, pi_v, kappa, inst.xi)
    out[STATEMENTS[8]] = attack_bound(m, pi_v, inst.epsilon, inst.p, nu_v)
    kw1 = dict(xi=inst.xi, epsilon=inst.epsilon, p=inst.p, nu=nu_v)
    out[STATEMENTS[9]] = _renamed(theorem1(m, pi_i, pi_v, kappa, **kw1), STATEMENTS[9])
    out[STATEMENTS[10]] = _renamed(theorem1(m, pi_i, pi_v, kappa, sqrt_threshold=inst.xi_adv, **kw1),
                                   STATEMENTS[10])
    out[STATEMENTS[11]] = _renamed(theorem1(m, pi_i, pi_v, kappa, sqrt_threshold=0.0, **kw1), STATEMENTS[11])
    out[STATEMENTS[12]] = _renamed(theorem2(m, pi_i, pi_r, kappa, xi_adv=inst.xi_adv, nu=inst.nu_i),
                                   STATEMENTS[12])
    out[STATEMENTS[13]] = _renamed(theorem2(m, pi_i, pi_r, kappa, xi_adv=inst.xi_adv, nu=nu_r), STATEMENTS[13])
    out[STATEMENTS[14]] = _renamed(theorem2(m, pi_i, pi_r, kappa, xi_adv=inst.xi_adv, nu=nu_r,
                                            sqrt_threshold=0.0), STATEMENTS[14])
    out[STATEMENTS[15]] = corrected_theorem1(m, pi_i, pi_v, kappa, epsilon=inst.epsilon, p=inst.p, nu=nu_v)
    out[STATEMENTS[16]] = _renamed(corrected_theorem2(m, pi_i, pi_r, kappa, nu=nu_r), STATEMENTS[16])
    out[STATEMENTS[17]] = corrected_theorem3(m, pi_v, inst.epsilon, inst.p, "mc")
    return out


def bound_records(results: Sequence[Mapping[str, Bound]], instances: Sequence[TheoryInstance]):
    r"""One row per (instance, statement): the worst element's ``lhs``, ``rhs``, ``slack``, ``holds``, premises.

    Also records $S$, $A$, $\gamma$ and the instance seed, to pick the smallest counterexample.
    Returns a :class:`pandas.DataFrame`.
    """
    import pandas as pd

    rows = []
    for inst, res in zip(instances, results):
        for name, b in res.items():
            lhs, rhs = b.worst()
            rows.append(dict(seed=inst.seed, statement=name, lhs=lhs, rhs=rhs, slack=b.min_slack,
                             ratio=excess_ratio(b), holds=b.holds(), premises_met=b.premises_met,
                             n_states=inst.cmdp.n_states, n_actions=inst.cmdp.n_actions,
                             gamma=inst.cmdp.gamma))
    return pd.DataFrame(rows)


def excess_ratio(bound: Bound) -> float:
    r"""How much of the bound is used: $\max (	ext{lhs} - k)/(	ext{rhs} - k)$ over elements with $	ext{rhs} > k$.

    $k = \kappa$ for the theorems (whose right side is $\kappa$ + an excess), else 0. Above 1
    means violated; the corrected theorems show Eqs. (9)-(10) never use more than 1/2.
    ``nan`` if no element has a positive excess.
    """
    k = float(bound.parts.get("kappa", 0.0)) if "Lemma" not in bound.statement else 0.0
    lhs = np.ravel(np.asarray(bound.lhs, float)) - k
    rhs = np.ravel(np.broadcast_to(np.asarray(bound.rhs, float), np.shape(bound.lhs))) - k
    ok = rhs > 1e-12
    return float(np.max(lhs[ok] / rhs[ok])) if ok.any() else float("nan")


def verdict_table(records) -> Any:
    r"""Per statement: instances checked (premises met), violated, smallest slack, largest :func:`excess_ratio`, smallest counterexample.

    The smallest counterexample is the violating instance with the fewest states, then
    actions, then the most negative slack. Returns a :class:`pandas.DataFrame` in the order
    of :data:`STATEMENTS`.
    """
    import pandas as pd

    rows = []
    order = [s for s in STATEMENTS if s in set(records["statement"])]
    for name in order:
        r = records[(records["statement"] == name) & records["premises_met"]]
        bad = r[~r["holds"]].sort_values(["n_states", "n_actions", "slack"])
        rows.append({"statement": name, "checked": len(r), "violated": int((~r["holds"]).sum()),
                     "smallest slack": float(r["slack"].min()) if len(r) else float("nan"),
                     "largest excess ratio": float(r["ratio"].max()) if len(r) else float("nan"),
                     "smallest counterexample (seed, S, A)":
                         (f"{int(bad.iloc[0].seed)}, {int(bad.iloc[0].n_states)}, {int(bad.iloc[0].n_actions)}"
                          if len(bad) else "-")})
    return pd.DataFrame(rows).set_index("statement")


# ---------------------------------------------------------------------------
# Vanilla against robust M-step (the tabular analogue of Table 7)
# ---------------------------------------------------------------------------

def linear_softmax_policy(cmdp: TabularCMDP, seed: int, scale: float = 3.0) -> np.ndarray:
    r"""$\pi(\cdot|s) = \mathrm{softmax}(W^\top(X[s] - \bar X))$, $W \sim \mathcal{N}(0, \text{scale}^2)$: a smooth (Lipschitz) policy.

    A stand-in for a neural policy of the paper's locally Lipschitz class $\Pi$ (Section 3.1):
    nearby states get similar action distributions, so the robust M-step's trust region
    (Eq. 8) can be met with small $\tilde\xi$.
    """
    rng = np.random.default_rng(seed)
    W = rng.normal(scale=scale, size=(cmdp.X.shape[1], cmdp.n_actions))
    return _softmax((cmdp.X - cmdp.X.mean(axis=0)) @ W)


ABLATION_WORLD = dict(n_states=12, n_actions=3, gamma=0.9, branching=4, n_unsafe=3,
                      unsafe_reward_bonus=0.5, constant_cost=True, policy_scale=3.0,
                      delta=0.1, xi=0.05, epsilon_quantile=0.15, iterations=15)
r"""The world of the M-step comparison: a :func:`safer_lit.tabular.random_cmdp` with tempting
unsafe states (reward bonus), a :func:`linear_softmax_policy` as $\pi_i$, and Table 4-like
thresholds ($\delta = 0.1$, $\xi = 0.05$); $\epsilon$ is a distance quantile; ``iterations``
EM iterations of :func:`em_run` (the same for every budget: a run takes about a second)."""

XI_ADV_GRID = (0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)
r"""The $\tilde\xi$ values of the comparison (Table 7 uses 0.01 to 0.12)."""


def ablation_world(seed: int) -> tuple[TabularCMDP, np.ndarray, float, float]:
    r"""``(cmdp, pi_i, kappa, epsilon)`` of :data:`ABLATION_WORLD` for one seed; $\kappa = V_c^{\pi_i}(\mu_0)$."""
    w = ABLATION_WORLD
    cmdp = tb.random_cmdp(w["n_states"], w["n_actions"], seed=seed, gamma=w["gamma"],
                          branching=w["branching"], n_unsafe=w["n_unsafe"],
                          unsafe_reward_bonus=w["unsafe_reward_bonus"], constant_cost=w["constant_cost"])
    pi_i = linear_softmax_policy(cmdp, seed, w["policy_scale"])
    kappa = float(tb.policy_values(cmdp, pi_i)[1])
    return cmdp, pi_i, kappa, distance_quantile(cmdp, w["epsilon_quantile"])


@dataclass(frozen=True, eq=False)
class MStepComparison:
    r"""Vanilla vs robust M-step from one feasible $\pi_i$ (:func:`compare_msteps`)."""

    table: Any
    r"""One row per M-step (``vanilla``, then ``robust`` per $\tilde\xi$); see :func:`compare_msteps`."""
    estep: EStep
    r"""The E-step shared by all M-steps."""
    nu_i: np.ndarray
    r"""Training adversary: exact MC adversary of $\pi_i$."""
    kl_floor: float
    r"""Least feasible $\tilde\xi$ without the vanilla trust region (:func:`robust_kl_floor`)."""


def compare_msteps(cmdp: TabularCMDP, pi_i: np.ndarray, kappa: float, *, delta: float, xi: float,
                   xi_adv_grid: Sequence[float], epsilon: float, p: float = np.inf) -> MStepComparison:
    r"""One exact E-step from $\pi_i$, then the vanilla M-step (Eq. 7) and the robust M-step (Eqs. 7-8, 62) per $\tilde\xi$.

    Columns of ``table``: ``method``, ``xi_adv``, ``feasible`` (robust M-step solvable),
    ``v_r``, ``v_c`` (natural), ``v_c_mc``, ``v_r_mc`` (under the exact MC adversary of the
    new policy, the worst case), ``v_c_mr`` (under its exact MR adversary), ``v_c_train_adv``
    (under $\nu_i$), ``kl``, ``kl_adv`` (trust regions, $\rho = d^{\pi_i}$), ``d`` (max TV of the
    attacked policy from $\pi_i$), ``L`` (local Lipschitz constant), ``bound_paper`` (Eq. 9 for
    vanilla, Eq. 10 under the worst-case adversary for robust), ``bound_corrected`` (ours,
    :func:`corrected_theorem1` / :func:`corrected_theorem2`), and ``kappa``.
    """
    import pandas as pd

    pi_i = _policy(cmdp, pi_i, "pi_i")
    ev = tb.evaluate(cmdp, pi_i)
    rho = ev.d_pi
    e = estep(pi_i, ev.q_r, ev.q_c, rho, estep_threshold(cmdp, pi_i, kappa), delta)
    nu_i = tb.optimal_adversary(cmdp, pi_i, epsilon, p, "mc").nu
    steps = [("vanilla", float("nan"), vanilla_mstep(pi_i, e.q, rho, xi))]
    for x in xi_adv_grid:
        try:
            steps.append(("robust", float(x), robust_mstep(pi_i, e.q, rho, nu_i, xi, x)))
        except InfeasibleMStep:
            steps.append(("robust", float(x), None))
    rows = []
    for method, x, step in steps:
        row = dict(method=method, xi_adv=x, feasible=step is not None, kappa=kappa)
        if step is not None:
            pi = step.pi
            mc = tb.optimal_adversary(cmdp, pi, epsilon, p, "mc")
            mr = tb.optimal_adversary(cmdp, pi, epsilon, p, "mr")
            v_r, v_c = tb.policy_values(cmdp, pi)
            if method == "vanilla":
                paper = theorem1(cmdp, pi_i, pi, kappa, xi=xi, epsilon=epsilon, p=p, nu=mc.nu)
                ours = corrected_theorem1(cmdp, pi_i, pi, kappa, epsilon=epsilon, p=p, nu=mc.nu)
            else:
                paper = theorem2(cmdp, pi_i, pi, kappa, xi_adv=x, nu=mc.nu)
                ours = corrected_theorem2(cmdp, pi_i, pi, kappa, nu=mc.nu)
            row.update(v_r=float(v_r), v_c=float(v_c), v_c_mc=mc.v_c, v_r_mc=mc.v_r, v_c_mr=mr.v_c,
                       v_c_train_adv=_v_c(cmdp, pi[nu_i]), kl=step.kl, kl_adv=step.kl_adv,
                       d=tb.max_tv(mc.pi_corrupted, pi_i),
                       L=tb.lipschitz_constant(cmdp, pi, p, epsilon=epsilon),
                       bound_paper=float(paper.rhs), bound_corrected=float(ours.rhs))
        rows.append(row)
    return MStepComparison(table=pd.DataFrame(rows), estep=e, nu_i=nu_i,
                           kl_floor=robust_kl_floor(pi_i, rho, nu_i))


def em_run(cmdp: TabularCMDP, pi_0: np.ndarray, kappa: float, *, delta: float, xi: float,
           epsilon: float, iterations: int, xi_adv: float | None = None,
           p: float = np.inf) -> Any:
    r"""Tabular CVPO (``xi_adv=None``: E-step + vanilla M-step) or SAFER (E-step + robust M-step) for ``iterations`` steps.

    Each iteration: exact E-step from $\pi_t$ with threshold :func:`estep_threshold` (if no
    $q$ in the KL ball meets it, the least-cost $q$ in the ball is used and
    ``estep_feasible`` is False); for SAFER the exact MC adversary $\nu_t$ of $\pi_t$
    (Algorithm 2, line 17) and the robust M-step, with $\tilde\xi$ raised to :data:`FLOOR_MARGIN`
    times the feasibility floor where it is below (``xi_adv_used``). Returns a :class:`pandas.DataFrame` with one row per iteration:
    ``iteration``, ``v_r``, ``v_c``, ``v_c_mc``, ``v_r_mc`` (under the exact MC adversary of
    $\pi_{t+1}$), ``bound_paper`` (one-step Eq. 9 / Eq. 10 with $\kappa_t = \max(\kappa,
    V_c^{\pi_t}(\mu_0))$ so that $\pi_t$ is feasible), ``bound_corrected`` (ours, same
    $\kappa_t$), ``xi_adv_used``, ``estep_feasible``.
    """
    import pandas as pd

    if not isinstance(iterations, (int, np.integer)) or iterations < 1:
        raise ValueError(f"iterations must be a positive integer; got {iterations!r}")
    pi = _policy(cmdp, pi_0, "pi_0")
    rows = []
    for t in range(1, int(iterations) + 1):
        ev = tb.evaluate(cmdp, pi)
        rho = ev.d_pi
        kappa_t = max(float(kappa), ev.v_c_mu0)
        feasible = True
        try:
            e = estep(pi, ev.q_r, ev.q_c, rho, estep_threshold(cmdp, pi, kappa), delta)
        except ValueError:
            feasible = False
            e = estep(pi, -ev.q_c, ev.q_c, rho, np.inf, delta)
        used = float("nan")
        if xi_adv is None:
            new = vanilla_mstep(pi, e.q, rho, xi).pi
        else:
            nu_t = tb.optimal_adversary(cmdp, pi, epsilon, p, "mc").nu
            used = max(float(xi_adv), FLOOR_MARGIN * robust_kl_floor(pi, rho, nu_t, xi))
            new = robust_mstep(pi, e.q, rho, nu_t, xi, used).pi
        mc = tb.optimal_adversary(cmdp, new, epsilon, p, "mc")
        if xi_adv is None:
            paper = theorem1(cmdp, pi, new, kappa_t, xi=xi, epsilon=epsilon, p=p, nu=mc.nu)
            ours = corrected_theorem1(cmdp, pi, new, kappa_t, epsilon=epsilon, p=p, nu=mc.nu)
        else:
            paper = theorem2(cmdp, pi, new, kappa_t, xi_adv=used, nu=mc.nu)
            ours = corrected_theorem2(cmdp, pi, new, kappa_t, nu=mc.nu)
        v_r, v_c = tb.policy_values(cmdp, new)
        rows.append(dict(iteration=t, v_r=float(v_r), v_c=float(v_c), v_c_mc=mc.v_c, v_r_mc=mc.v_r,
                         bound_paper=float(paper.rhs), bound_corrected=float(ours.rhs),
                         xi_adv_used=used, estep_feasible=feasible))
        pi = new
    return pd.DataFrame(rows)
