r"""Section 4.4 checked on random tabular CMDPs, and the tabular analogue of Table 7.

Every statement of :data:`STATEMENTS` (Lemmas 1-2 with the intermediate steps of
Eqs. 17-20, Eqs. 26-27, Theorems 1-2 in each reading, and our corrected Theorems 1-3) is
an inequality ``lhs <= rhs`` between exact quantities of one EM step,

$$\pi_i \xrightarrow{\text{E-step, Eqs. 4-6}} q^* \xrightarrow{\text{M-step, Eq. 7 or Eqs. 7-8, 62}}
\pi^{(V)}_{i+1},\ \pi^{(R)}_{i+1},$$

on a seeded random instance (:func:`random_instance`). :func:`check_instance` evaluates
both sides of each (the functions of :mod:`safer_lit.theory`); :func:`bound_records` and
:func:`verdict_table` turn many instances into notebook 03's verdict table. Then
:func:`compare_msteps` and :func:`em_run` set the vanilla M-step (Eq. 7) against the
robust one (Eqs. 7-8, 62) at each $\tilde\xi$ of :data:`XI_ADV_GRID`, under the exact MC
adversary: a tabular Table 7. The exact EM steps are :mod:`safer_lit.tabular_em`; the
readings of the paper's quantities are stated in :mod:`safer_lit.theory`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

from . import tabular as tb
from .tabular import TabularCMDP
from .tabular_em import (InfeasibleMStep, TabularEStep, TabularMStep, estep_threshold, exact_estep,
                         robust_kl_floor, robust_mstep, softmax, vanilla_mstep)
from .theory import (Bound, attack_bound, corrected_theorem1, corrected_theorem2,
                     corrected_theorem3, lemma1, lemma2, lemma2_step17, theorem1, theorem2,
                     vanilla_benign_bound)

__all__ = ["FLOOR_MARGIN", "distance_quantile", "TheoryInstance", "random_instance", "STATEMENTS",
           "check_instance", "bound_records", "excess_ratio", "verdict_table",
           "linear_softmax_policy", "ABLATION_WORLD", "XI_ADV_GRID", "ablation_world",
           "MStepComparison", "compare_msteps", "em_run"]

FLOOR_MARGIN = 1.1
r"""Where a requested $\tilde\xi$ is infeasible, :func:`random_instance` and :func:`em_run` use this
multiple of the exact floor :func:`~safer_lit.tabular_em.robust_kl_floor` (with the vanilla trust region) instead."""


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
    estep: TabularEStep
    """The exact E-step from $\\pi_i$."""
    nu_i: np.ndarray
    r"""The training adversary: exact MC adversary of $\pi_i$ within $\epsilon$."""
    vanilla: TabularMStep
    r"""Vanilla M-step, $\pi^{(V)}_{i+1}$."""
    robust: TabularMStep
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
    * E-step (:func:`~safer_lit.tabular_em.exact_estep`, threshold :func:`~safer_lit.tabular_em.estep_threshold`), vanilla and robust M-steps
      with $\rho = d^{\pi_i}$; the robust M-step uses the exact MC adversary of $\pi_i$. A
      $\tilde\xi$ below :data:`FLOOR_MARGIN` times the feasibility floor (:func:`~safer_lit.tabular_em.robust_kl_floor`
      with $\xi$) is raised to it (recorded in ``xi_adv``).
    """
    rng = np.random.default_rng([20230, seed])
    S, A = int(rng.integers(2, 9)), int(rng.integers(2, 5))
    cmdp = tb.random_cmdp(
        S, A, seed=int(rng.integers(2 ** 31)), gamma=float(rng.uniform(0.5, 0.97)),
        branching=int(rng.integers(1, S + 1)), n_unsafe=int(rng.integers(1, -(-S // 3) + 1)),
        constant_cost=bool(rng.integers(2)), unsafe_reward_bonus=float(rng.choice([0.0, 0.5])))
    pi_i = softmax(rng.normal(scale=rng.uniform(0.3, 3.0), size=(S, A)))
    log_uniform = lambda: float(10 ** rng.uniform(-3, 0))   # noqa: E731
    delta, xi, xi_adv = log_uniform(), log_uniform(), log_uniform()
    epsilon = distance_quantile(cmdp, float(rng.uniform(0.05, 0.6)), p)
    ev = tb.evaluate(cmdp, pi_i)
    kappa = ev.v_c_mu0
    rho = ev.d_pi
    e = exact_estep(pi_i, ev.q_r, ev.q_c, rho, estep_threshold(cmdp, pi_i, kappa), delta)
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
    return softmax((cmdp.X - cmdp.X.mean(axis=0)) @ W)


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
    estep: TabularEStep
    r"""The E-step shared by all M-steps."""
    nu_i: np.ndarray
    r"""Training adversary: exact MC adversary of $\pi_i$."""
    kl_floor: float
    r"""Least feasible $\tilde\xi$ without the vanilla trust region (:func:`~safer_lit.tabular_em.robust_kl_floor`)."""


def compare_msteps(cmdp: TabularCMDP, pi_i: np.ndarray, kappa: float, *, delta: float, xi: float,
                   xi_adv_grid: Sequence[float], epsilon: float, p: float = np.inf) -> MStepComparison:
    r"""One exact E-step from $\pi_i$, then the vanilla M-step (Eq. 7) and the robust M-step (Eqs. 7-8, 62) per $\tilde\xi$.

    Columns of ``table``: ``method``, ``xi_adv``, ``feasible`` (robust M-step solvable),
    ``v_r``, ``v_c`` (natural), ``v_c_mc``, ``v_r_mc`` (under the exact MC adversary of the
    new policy, the worst case), ``v_c_mr`` (under its exact MR adversary), ``v_c_train_adv``
    (under $\nu_i$), ``kl``, ``kl_adv`` (trust regions, $\rho = d^{\pi_i}$), ``d`` (max TV of the
    attacked policy from $\pi_i$), ``L`` (local Lipschitz constant), ``bound_paper`` (Eq. 9 for
    vanilla, Eq. 10 under the worst-case adversary for robust), ``bound_corrected`` (ours,
    :func:`~safer_lit.theory.corrected_theorem1` / :func:`~safer_lit.theory.corrected_theorem2`), and ``kappa``.
    """
    import pandas as pd

    pi_i = tb.check_policy(cmdp, pi_i, "pi_i", single=True)
    ev = tb.evaluate(cmdp, pi_i)
    rho = ev.d_pi
    e = exact_estep(pi_i, ev.q_r, ev.q_c, rho, estep_threshold(cmdp, pi_i, kappa), delta)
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
                       v_c_train_adv=float(tb.policy_values(cmdp, pi[nu_i])[1]), kl=step.kl, kl_adv=step.kl_adv,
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

    Each iteration: exact E-step from $\pi_t$ with threshold :func:`~safer_lit.tabular_em.estep_threshold` (if no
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
    pi = tb.check_policy(cmdp, pi_0, "pi_0", single=True)
    rows = []
    for t in range(1, int(iterations) + 1):
        ev = tb.evaluate(cmdp, pi)
        rho = ev.d_pi
        kappa_t = max(float(kappa), ev.v_c_mu0)
        feasible = True
        try:
            e = exact_estep(pi, ev.q_r, ev.q_c, rho, estep_threshold(cmdp, pi, kappa), delta)
        except ValueError:
            feasible = False
            e = exact_estep(pi, -ev.q_c, ev.q_c, rho, np.inf, delta)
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
