r"""The paper's theory as functions: Lemmas 1-2, Theorems 1-3, Proposition 2 (Section 4.4).

Section 4.4 and Appendix A.1-A.4 of the paper bound the cost of a policy after one
M-step when an observational adversary corrupts its input. On a finite CMDP
(:mod:`safer_lit.tabular`) every quantity in those statements is exact, so each
inequality can be checked by computing both of its sides. Every bound function here
returns a :class:`Bound` holding the left-hand side, the right-hand side and the
parts the right-hand side is made of. The exact E- and M-steps that produce the
policies of the statements are :mod:`safer_lit.tabular_em`; the random instances and
the check of every statement on them are :mod:`safer_lit.theory_checks`.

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
  instances of :func:`safer_lit.theory_checks.random_instance` use the tightest such threshold,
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
from typing import Any, Mapping

import numpy as np

from . import tabular as tb
from .tabular import TabularCMDP

__all__ = [
    "Bound", "TOL", "LEMMA2_FORMS", "cost_scale",
    "lemma1", "lemma2", "lemma2_step17", "tv_cost_bound",
    "vanilla_benign_bound", "attack_bound", "theorem1", "theorem2",
    "corrected_theorem1", "corrected_theorem2",
    "Proposition2", "proposition2_pair",
    "MultiMapping", "multi_mapping", "theorem3_condition", "corrected_theorem3",
    "one_state_cmdp", "leaky_two_state_cmdp", "trivial_ball_cmdp",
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
    pi_prime, pi = tb.check_policy(cmdp, pi_prime, "pi_prime", single=True), tb.check_policy(cmdp, pi, "pi", single=True)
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
    pi_prime, pi = tb.check_policy(cmdp, pi_prime, "pi_prime", single=True), tb.check_policy(cmdp, pi, "pi", single=True)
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
    pi = tb.check_policy(cmdp, pi, "pi", single=True)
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
    pi_prime, pi = tb.check_policy(cmdp, pi_prime, "pi_prime", single=True), tb.check_policy(cmdp, pi, "pi", single=True)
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
    pi_i, pi_v = tb.check_policy(cmdp, pi_i, "pi_i", single=True), tb.check_policy(cmdp, pi_v, "pi_v", single=True)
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
    pi = tb.check_policy(cmdp, pi, "pi", single=True)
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
    pi_i, pi_v = tb.check_policy(cmdp, pi_i, "pi_i", single=True), tb.check_policy(cmdp, pi_v, "pi_v", single=True)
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
    pi_i, pi_r = tb.check_policy(cmdp, pi_i, "pi_i", single=True), tb.check_policy(cmdp, pi_r, "pi_r", single=True)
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
    pi_i, pi_v = tb.check_policy(cmdp, pi_i, "pi_i", single=True), tb.check_policy(cmdp, pi_v, "pi_v", single=True)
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
    pi_i, pi_r = tb.check_policy(cmdp, pi_i, "pi_i", single=True), tb.check_policy(cmdp, pi_r, "pi_r", single=True)
    pc = tb.corrupt(pi_r, np.asarray(nu))
    d = tb.max_tv(pc, pi_i)
    scale = cost_scale(cmdp)
    return Bound("Corrected Theorem 2 (ours)", lhs=_v_c(cmdp, pc),
                 rhs=float(kappa + d * scale / (1 - cmdp.gamma)),
                 parts=dict(d=d, cost_scale=scale, nu=np.asarray(nu), kappa=float(kappa)),
                 premises=dict(pi_i_feasible=_v_c(cmdp, pi_i) <= kappa + TOL * (1 + abs(kappa))))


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
    pi = tb.check_policy(cmdp, pi, "pi", single=True)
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
    pi = tb.check_policy(cmdp, pi, "pi", single=True)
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
