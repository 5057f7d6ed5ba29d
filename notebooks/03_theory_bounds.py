# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: tags,-all
#     formats: ipynb,py:percent
#     notebook_metadata_filter: kernelspec,jupytext,-widgets,-varInspector
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 · The theory of Section 4.4, checked exactly
#
# *Reproduces: Sections 4.3–4.4 of Liu et al., "Towards Robust and Safe Reinforcement
# Learning with Benign Off-policy Data" (ICML 2023) — the M-steps of Eqs. (7)–(8),
# Lemmas 1–2 (Eqs. 11–12), Theorems 1–2 (Eqs. 9–10), Proposition 2 — and Appendix
# A.1–A.4 (Eqs. 13–39, Theorem 3); plus a tabular analogue of Table 7.*
#
# The paper bounds the cost of a policy after one M-step when an observational adversary
# corrupts its input. Theorem 1 says the vanilla M-step of CVPO can be arbitrarily unsafe
# under attack, because its bound grows with the policy's Lipschitz constant $L$; Theorem 2
# says the robust M-step of SAFER is not, because its bound involves only the adversarial
# trust region $\tilde\xi$. Both are stated for *any* CMDP, so a finite CMDP, where every
# value, occupancy and worst-case adversary is exact, is a fair place to test them.
#
# We compute both sides of every inequality on many random CMDPs, look hard at the steps
# the reference notes flag as suspect (the $\xi$ / $\tilde\xi$ of Eq. 9, the factor
# $p_s c(s,a,s')$ of Eqs. 17–18), and then compare the two M-steps under the exact
# maximum-cost (MC) adversary.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import time

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from safer_lit import plots, tabular, tabular_em, theory_checks
from safer_lit import theory as th
from safer_lit.budgets import from_parameters
from safer_lit.paths import results_dir, save_figure

budget = from_parameters(BUDGET, SEED)
plots.set_style()
pd.set_option("display.max_colwidth", 80)
out_dir = results_dir(budget.name)
out_dir.mkdir(parents=True, exist_ok=True)
started = time.perf_counter()
print(f"budget {budget.name!r}: {budget.theory_instances} random instances, worlds {budget.seeds}")

# %% [markdown]
# ## 1. The statements, and how we read them
#
# Write $\pi_i$ for the policy before the M-step, $\pi^{(V)}_{i+1}$ and $\pi^{(R)}_{i+1}$ for
# the policies after the vanilla (Eq. 7) and robust (Eqs. 7–8, combined in Eq. 62) M-steps,
# $p_s = \max_a \sum_{s'\in\mathcal{S}_c} p(s'|s,a)$, $C_m$ the largest one-step cost and
# $A_c^\pi = Q_c^\pi - V_c^\pi$.
#
# * **Lemma 1** (Eq. 11, CPO's Corollary 2):
#   $V_c^{\pi'}(\mu_0) - V_c^\pi(\mu_0) \le \frac{1}{1-\gamma}\mathbb{E}_{s\sim d^\pi, a\sim\pi'}
#   \big[A_c^\pi(s,a) + \frac{2\gamma\alpha}{1-\gamma}D_{TV}(s)\big]$, $\alpha = \max_s|\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a)|$.
# * **Lemma 2** (Eq. 12): $\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a) \le 2D_{TV}(s)\,[c(s,a) + \gamma\max_{s'}V_c^\pi(s')]$.
# * **Theorem 1** (Eq. 9): $V_c^{\pi^{(V)}_{i+1}\circ\nu}(\mu_0) \le \kappa + 2C_m\Big(\frac{d + L\epsilon}{1-\gamma}
#   + \frac{\sqrt{2\tilde\xi}\gamma d + 4\gamma L^2\epsilon^2}{(1-\gamma)^2}\Big)\big(\max_s p_s + \frac{\gamma}{1-\gamma}\big)$,
#   $d = \max_s D_{TV}[\pi^{(V)}_{i+1}(\cdot|s)\|\pi_i(\cdot|s)]$.
# * **Theorem 2** (Eq. 10): $V_c^{\pi^{(R)}_{i+1}\circ\nu}(\mu_0) \le \kappa + 2C_m\Big(\frac{d^{(R)}}{1-\gamma}
#   + \frac{\sqrt{2\tilde\xi}\gamma d^{(R)}}{(1-\gamma)^2}\Big)\big(\max_s p_s + \frac{\gamma}{1-\gamma}\big)$,
#   $d^{(R)} = \max_s D_{TV}[\pi^{(R)}_{i+1}(\cdot|\nu(s))\|\pi_i(\cdot|s)]$.
#
# Several quantities are not pinned down by the text. `safer_lit.theory` fixes each once
# (its module docstring has the details):

# %%
pd.DataFrame([
    {"quantity": "E_rho of the trust regions (Eqs. 4, 7, 8)", "our reading": "rho = d^{pi_i}, the old policy's discounted occupancy",
     "why": "the step Eq. (23) -> (24) needs it"},
    {"quantity": "d_{i+1} (Thms 1-2)", "our reading": "max over all states of the TV distance",
     "why": "as stated"},
    {"quantity": "L (Thm 1)", "our reading": "local Lipschitz constant of the attacked policy pi^V over pairs within epsilon",
     "why": "smallest L meeting the hypothesis on every pair the attack can use"},
    {"quantity": "the adversary nu", "our reading": "exact MC adversary in the finite-state l_inf ball B^eps(s) of the attacked policy",
     "why": "the theorems claim 'any adversary'; MC is the worst for cost"},
    {"quantity": "adversary of the robust M-step (Eq. 8)", "our reading": "exact MC adversary of pi_i, fixed during the step",
     "why": "Algorithm 2, line 17"},
    {"quantity": "C_m", "our reading": "realised max_{s,a,s'} c(s,a,s')", "why": "tightest admissible value"},
    {"quantity": "p_s", "our reading": "max_a P(S_c | s, a); bounds use max_s p_s", "why": "Section 4.4"},
    {"quantity": "kappa", "our reading": "V_c^{pi_i}(mu0): pi_i feasible with no room", "why": "hardest admissible case"},
    {"quantity": "root in Eq. (9)", "our reading": "checked with xi (proof), xi-tilde (as printed) and 0", "why": "the suspect"},
    {"quantity": "c(s,a) in Eq. (12)", "our reading": "checked as max_a c(s,a) and as 'for every a'", "why": "a is free on the right"},
]).set_index("quantity")

# %% [markdown]
# ## 2. One instance, every quantity
#
# `theory_checks.random_instance(seed)` draws a CMDP (2–8 states, 2–4 actions, $\gamma \in [0.5, 0.97]$),
# a full-support $\pi_i$, thresholds $\delta, \xi, \tilde\xi$ log-uniform on $[10^{-3}, 1]$ and an
# attack size $\epsilon$. It then runs one exact EM step from $\pi_i$: the E-step of Eqs. (4)–(6)
# (one $(\eta, \lambda)$ pair, solved through its dual to machine precision), the vanilla M-step
# of Eq. (7) (closed form: a mixture of $q^*$ and $\pi_i$) and the robust M-step of Eq. (62)
# (closed form given its two multipliers, found by nested root finding). Both M-steps agree
# with cvxpy in `tests/test_theory.py`.

# %%
inst = theory_checks.random_instance(SEED)
m = inst.cmdp
print(f"S = {m.n_states}, A = {m.n_actions}, gamma = {m.gamma:.3f}, unsafe states {np.flatnonzero(m.unsafe)}, "
      f"max p_s = {tabular.p_s(m).max():.3f}, C_m = {m.c.max():.3f}")
print(f"kappa = V_c^pi_i(mu0) = {inst.kappa:.4f}; delta = {inst.delta:.4f}, xi = {inst.xi:.4f}, "
      f"xi-tilde = {inst.xi_adv:.4f}, epsilon = {inst.epsilon:.4f}")
print(f"E-step: eta* = {inst.estep.eta:.4f}, lambda* = {inst.estep.lam:.4f}, KL = {inst.estep.kl:.4f} (<= delta)")
print(f"vanilla M-step: beta = {inst.vanilla.beta:.4f}, KL = {inst.vanilla.kl:.4f} (<= xi)")
print(f"robust M-step: beta = {inst.robust.beta:.4f}, beta-tilde = {inst.robust.beta_adv:.4f}, "
      f"KL = {inst.robust.kl:.4f} (<= xi), adversarial KL = {inst.robust.kl_adv:.4f} (<= xi-tilde)")
one = theory_checks.check_instance(inst)
pd.DataFrame([{"statement": k, "lhs (worst element)": b.worst()[0], "rhs": b.worst()[1],
               "slack": b.min_slack, "holds": b.holds(), "premises met": b.premises_met}
              for k, b in one.items()]).set_index("statement")

# %% [markdown]
# The parts of Theorem 1's right-hand side on this instance: $d$, the local Lipschitz constant
# $L$, the attack's actual TV shift (at most $L\epsilon$), and the two pieces it is assembled
# from, Eq. (26) (no attack) and Eq. (27) (the attack).

# %%
t1 = one["Theorem 1 (Eq. 9), sqrt(2 xi) as in Eq. (28)"]
pd.Series({k: v for k, v in t1.parts.items() if k != "nu"}, name="Theorem 1 parts").to_frame()

# %% [markdown]
# ## 3. Many instances: the verdicts
#
# Now the same on `budget.theory_instances` instances. Lemmas 1–2 are checked on four
# policy pairs per instance ($\pi^{(V)}$ against $\pi_i$, both corrupted policies against
# $\pi_i$, and $\pi^{(V)}$ against its own corruption), and per state; an instance counts as
# violating a statement if any pair or state does. A bound is violated when its slack
# (right minus left) is below $-10^{-9}(1 + |\text{rhs}|)$.

# %%
seeds = range(SEED * 10 ** 6, SEED * 10 ** 6 + budget.theory_instances)
instances, results = [], []
for seed in tqdm(seeds, desc="instances"):
    instances.append(theory_checks.random_instance(seed))
    results.append(theory_checks.check_instance(instances[-1]))
records = theory_checks.bound_records(results, instances)
records.to_csv(out_dir / "03_theory_bounds_records.csv", index=False)
verdict = theory_checks.verdict_table(records)
verdict.to_csv(out_dir / "03_theory_bounds_verdicts.csv")
print(f"{len(instances)} instances: S in [{records.n_states.min()}, {records.n_states.max()}], "
      f"A in [{records.n_actions.min()}, {records.n_actions.max()}]; records in {out_dir}")
verdict

# %% [markdown]
# The checks a reader should see pass: every statement except the two readings of Lemma 2
# marked below holds on every instance.

# %%
VIOLATED = ("Lemma 2 (Eq. 12), for every a", "Lemma 2, Eq. (17) per-action step")
for name, row in verdict.iterrows():
    if name not in VIOLATED:
        assert row["violated"] == 0, f"{name} is violated on {row['violated']} instances"
print("all other statements hold on every instance; violated:",
      {name: int(verdict.loc[name, "violated"]) for name in VIOLATED})

# %%
names = list(verdict.index)
ncols = 6
nrows = -(-len(names) // ncols)
fig, axes = plt.subplots(nrows, ncols, figsize=(3.1 * ncols, 3.0 * nrows), squeeze=False)
checked = records[records.premises_met]          # a statement is only checked where its premises hold
for ax, name in zip(axes.flat, names):
    r = checked[checked.statement == name]
    ok = r["holds"].to_numpy()
    ax.scatter(r.rhs[ok], r.lhs[ok], s=6, alpha=0.5, color=plots.SAFE, label="holds")
    ax.scatter(r.rhs[~ok], r.lhs[~ok], s=10, color=plots.UNSAFE, label="violated")
    lim = [min(r.lhs.min(), r.rhs.min()), max(r.lhs.max(), r.rhs.max())]
    ax.plot(lim, lim, color="k", lw=0.8, ls="--")
    ax.set_xscale("symlog", linthresh=1e-2)
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.set_title(name, fontsize=7.5)
    ax.tick_params(labelsize=6)
for ax in axes.flat[len(names):]:
    ax.axis("off")
axes[0][0].set_ylabel("left-hand side")
axes[-1][0].set_xlabel("right-hand side")
axes[0][0].legend(fontsize=6)
fig.suptitle("Left against right side, one point per instance (worst element); above the dashed line = violated",
             fontsize=10)
fig.tight_layout()
print(save_figure(fig, "03_theory_bounds_lhs_rhs", budget.name))

# %%
fig, axes = plt.subplots(nrows, ncols, figsize=(3.1 * ncols, 2.6 * nrows), squeeze=False)
for ax, name in zip(axes.flat, names):
    r = checked[checked.statement == name]
    rel = (r.slack / (1 + r.rhs.abs())).to_numpy()
    ax.ecdf(rel, color=plots.SAFE if (rel >= -th.TOL).all() else plots.UNSAFE)
    ax.axvline(0, color="k", lw=0.8)
    ax.set_xscale("symlog", linthresh=1e-4)
    ax.set_ylim(0, 1.02)
    ax.set_title(name, fontsize=7.5)
    ax.tick_params(labelsize=6)
for ax in axes.flat[len(names):]:
    ax.axis("off")
axes[-1][0].set_xlabel("slack / (1 + |rhs|)")
axes[0][0].set_ylabel("fraction of instances")
fig.suptitle("Slack distributions (empirical CDF; the height at 0 is the fraction violated)", fontsize=10)
fig.tight_layout()
print(save_figure(fig, "03_theory_bounds_slack", budget.name))

# %% [markdown]
# Two things stand out. The theorems hold everywhere, with a right-hand side that is
# typically orders of magnitude above the true worst-case cost (Eq. 9 is often above
# $C_m/(1-\gamma)$, the largest cost any policy can have). And two readings of Lemma 2 are
# violated. We take these in turn.
#
# ## 4. The suspects
#
# ### 4.1 $\xi$ or $\tilde\xi$ under the root of Eq. (9)?
#
# Eq. (9) prints $\sqrt{2\tilde\xi}$, but the proof (Eqs. 22–25) uses the vanilla M-step's
# own constraint $\mathbb{E}_{d^{\pi_i}}D_{KL}[\pi_i\|\pi^{(V)}_{i+1}] \le \xi$: $\tilde\xi$ belongs to
# the robust M-step, which the vanilla M-step never sees. What the proof shows is Eq. (28),
# with $\xi$. **Finding: it makes no observable difference** — the verdict table has no
# violation with $\xi$, with $\tilde\xi$, or with *nothing* under the root. The reason is an
# argument shorter than the paper's. The performance-difference identity
#
# $$V_c^{\pi'}(\mu_0) - V_c^{\pi}(\mu_0) = \tfrac{1}{1-\gamma}\,\mathbb{E}_{s\sim d^{\pi'}}\,\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a)$$
#
# and $\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a) = \sum_a(\pi'-\pi)(a|s)\,Q_c^\pi(s,a) \le D_{TV}(s)\max_aQ_c^\pi(s,a)$ (because $Q_c^\pi \ge 0$)
# give, for *any* two policies,
#
# $$V_c^{\pi'}(\mu_0) \le V_c^{\pi}(\mu_0) + \frac{C_m}{1-\gamma}\Big(\max_s p_s + \frac{\gamma}{1-\gamma}\Big)\max_s D_{TV}[\pi'(\cdot|s)\|\pi(\cdot|s)] .$$
#
# Take $\pi' = \pi^{(V)}_{i+1}\circ\nu$ (TV from $\pi_i$ at most $d + L\epsilon$) or $\pi' = \pi^{(R)}_{i+1}\circ\nu$
# (TV $= d^{(R)}$): the excess over $\kappa$ is at most **half** of the first term of Eq. (9) or
# Eq. (10). The $\sqrt{\xi}$ term, the $L^2\epsilon^2$ term and the trust region are not needed;
# Eqs. (9)–(10) hold whatever stands under their roots. The "largest excess ratio" column,
# $(\text{lhs}-\kappa)/(\text{rhs}-\kappa)$, shows it:

# %%
theorem_rows = [n for n in verdict.index if n.startswith(("Theorem", "Corrected Theorem 1", "Corrected Theorem 2"))]
excess = verdict.loc[theorem_rows, ["checked", "violated", "largest excess ratio"]]
for name in theorem_rows:
    if name.startswith("Theorem"):
        assert excess.loc[name, "largest excess ratio"] <= 0.5 + 1e-9, name
excess

# %% [markdown]
# So Eq. (9) with $\tilde\xi$ is a typo for Eq. (28) with $\xi$, harmless because the term it
# sits in is not needed. (A smaller slip of the same kind: Eq. 27 has $4\gamma L\epsilon$ where
# applying Lemmas 1–2 to $\pi\circ\nu$ against $\pi$ gives $2\gamma L\epsilon$; it only loosens.)
#
# ### 4.2 Lemma 2: what is $c(s,a)$, and the factor $p_s c(s,a,s')$ of Eqs. (17)–(18)
#
# In Eq. (12) the action $a$ is bound by the expectation on the left but free on the right.
# Read as "for every $a$" (so with $\min_a c(s,a)$) **the lemma is false**. The smallest
# counterexample has one state and two actions (`th.one_state_cmdp`): the state is unsafe,
# action 0 costs nothing and action 1 costs 1. For $\pi$ = always action 0, $V_c^\pi = 0$; for
# $\pi'$ = always action 1, $\mathbb{E}_{a\sim\pi'}A_c^\pi = 1$, but the right side at $a = 0$ is 0.

# %%
cm1, pi_prime1, pi1 = th.one_state_cmdp()
every_a = th.lemma2(cm1, pi_prime1, pi1, "every_a")
max_a = th.lemma2(cm1, pi_prime1, pi1, "max_a")
print(f"Eq. (12) for every a: {every_a.lhs[0]:.3f} <= {every_a.rhs[0]:.3f}?  {every_a.holds()}")
print(f"Eq. (12) with max_a c(s,a): {max_a.lhs[0]:.3f} <= {max_a.rhs[0]:.3f}?  {max_a.holds()}")
assert not every_a.holds() and max_a.holds()

# %% [markdown]
# With $\max_a c(s,a)$ — what Eq. (18) actually proves — it holds on every instance.
#
# The proof's Eq. (17) bounds $\sum_a(\pi'-\pi)(a|s)\,g(s,a)$, $g(s,a) = \mathbb{E}_{s'}[c(s,a,s') + \gamma V_c^\pi(s')] = Q_c^\pi(s,a)$,
# by $\sum_a|\pi'-\pi|(a|s)\cdot J(s)$ with $J(s) = \max_{a,s'}[p_s c(s,a,s') + \gamma V_c^\pi(s')]$. That needs
# $g(s,a) \le J(s)$, and **this per-action step is false**: $p_s$ multiplies the cost of one
# successor inside a joint maximum, which does not bound an *expectation* over successors whose
# values differ. The smallest counterexample has two states and one action
# (`th.leaky_two_state_cmdp`): a safe state leaks into the unsafe one with probability 1/2,
# and the unsafe one returns at no cost.

# %%
cm2 = th.leaky_two_state_cmdp()
step = th.lemma2_step17(cm2, np.ones((2, 1)))
print(f"g(0, a) = Q_c(0, a) = {step.lhs[0, 0]:.4f} > J(0) = {step.rhs[0, 0]:.4f}: the step of Eq. (17) fails")
print(f"  p_0 = {step.parts['p_s'][0]}, V_c = {tabular.evaluate(cm2, np.ones((2, 1))).v_c.round(4)}")
assert not step.holds()

# %% [markdown]
# Eq. (17) itself, and Eqs. (18)–(20), still hold on every instance — there is a factor 2 to
# spare: since $Q_c^\pi \ge 0$, $\sum_a(\pi'-\pi)Q_c^\pi \le D_{TV}\max_aQ_c^\pi$, while $\max_aQ_c^\pi \le p_sC_m^{(s)} + \gamma\max V_c^\pi \le 2J(s)$.
# Eq. (18) separates the two maxima, which is the valid form. The random instances show the
# same failures; the smallest random counterexamples of the verdict table:

# %%
for name in VIOLATED:
    r = records[(records.statement == name) & ~records.holds].sort_values(["n_states", "n_actions", "slack"])
    if len(r):
        row = r.iloc[0]
        print(f"{name}: seed {int(row.seed)}, S = {int(row.n_states)}, A = {int(row.n_actions)}, "
              f"gamma = {row.gamma:.3f}: lhs {row.lhs:.4f} > rhs {row.rhs:.4f}")
    else:
        print(f"{name}: no random counterexample among {budget.theory_instances} instances "
              f"(the hand-built ones above stand)")

# %% [markdown]
# ### 4.3 Theorem 2 for "any adversary"
#
# Section 4.4 states both theorems "given **any** adversary". Theorem 2's proof uses
# $\mathbb{E}_{d^{\pi_i}}D_{KL}[\pi_i(\cdot|s)\|\pi^{(R)}_{i+1}(\cdot|\nu(s))] \le \tilde\xi$, which the robust
# M-step enforces for *its* adversary $\nu_i$ (the MC adversary of $\pi_i$) only. Against the
# worst-case adversary of $\pi^{(R)}_{i+1}$ that step of the proof is often unavailable:

# %%
tr_fail = np.mean([not r["Theorem 2 (Eq. 10), worst-case adversary of pi^R"].parts["trust_region"] for r in results])
print(f"the proof's KL step fails for the worst-case adversary on {tr_fail:.1%} of instances; "
      f"Theorem 2 is nevertheless violated on "
      f"{verdict.loc['Theorem 2 (Eq. 10), worst-case adversary of pi^R', 'violated']} of them")

# %% [markdown]
# The statement survives for the reason of §4.1: its $\tilde\xi$ term is never needed, and the
# corrected bound holds for any $\nu$ with $d^{(R)}$ measured for that $\nu$. The gap is in the
# proof, not in the claim.
#
# ## 5. Vanilla against robust M-step: a tabular Table 7
#
# Table 7 shows SAFER's worst-case cost rising with $\tilde\xi$. The tabular analogue:
# `theory_checks.ablation_world(seed)` is a 12-state CMDP with tempting unsafe states (a reward bonus) and
# a smooth starting policy $\pi_i$ (softmax of a linear function of the state embedding, a
# stand-in for a neural policy), with $\kappa = V_c^{\pi_i}(\mu_0)$ and Table 4-like thresholds.
#
# ### 5.1 One M-step
#
# From $\pi_i$: one E-step, then the vanilla M-step and the robust M-step for each $\tilde\xi$.
# Costs are exact: natural, under the training adversary $\nu_i$, and under the exact MC
# adversary of the *new* policy. `bound_paper` is Eq. (9) for the vanilla row and Eq. (10)
# (worst-case $\nu$) for the robust rows; `bound_corrected` is ours.

# %%
w = theory_checks.ABLATION_WORLD
cmdp7, pi7, kappa7, eps7 = theory_checks.ablation_world(budget.seeds[0])
comp = theory_checks.compare_msteps(cmdp7, pi7, kappa7, delta=w["delta"], xi=w["xi"],
                                    xi_adv_grid=theory_checks.XI_ADV_GRID, epsilon=eps7)
print(f"kappa = {kappa7:.4f}, epsilon = {eps7:.4f}, least feasible xi-tilde (no vanilla constraint) "
      f"= {comp.kl_floor:.4g}; pi_i under MC: {tabular.optimal_adversary(cmdp7, pi7, eps7).v_c:.4f}")
comp.table[["method", "xi_adv", "feasible", "v_r", "v_c", "v_c_train_adv", "v_c_mc", "kl", "kl_adv",
            "L", "bound_paper", "bound_corrected"]].round(4)

# %%
assert (comp.table.v_c_mc <= comp.table.bound_corrected + 1e-9).all(), "the corrected bound must hold"
assert (comp.table.bound_corrected <= comp.table.bound_paper).all()

# %% [markdown]
# After one step the robust M-step keeps the cost under the *training* adversary $\nu_i$
# close to $\kappa$ (column `v_c_train_adv`) while the vanilla M-step does not. Against an
# adversary re-optimised for the new policy (`v_c_mc`) the advantage is small after a single
# step: the robust M-step smooths the policy along the attack directions of $\nu_i$, and the
# fresh adversary finds others. Robustness builds up over iterations, with the adversary
# recomputed every step (Algorithm 2, line 17).
#
# ### 5.2 Many EM iterations
#
# `theory_checks.em_run` iterates E-step and M-step from $\pi_i$ (tabular CVPO with the vanilla M-step,
# tabular SAFER with the robust one), on each world of `budget.seeds`.

# %%
runs = []
settings = [("vanilla", None)] + [("robust", x) for x in theory_checks.XI_ADV_GRID]
for seed in tqdm(budget.seeds, desc="worlds"):
    cm, p0, kap, eps = theory_checks.ablation_world(seed)
    pi_mc0 = tabular.optimal_adversary(cm, p0, eps).v_c
    for method, x in settings:
        run = theory_checks.em_run(cm, p0, kap, delta=w["delta"], xi=w["xi"], epsilon=eps,
                        iterations=w["iterations"], xi_adv=x)
        runs.append(run.assign(world=seed, method=method, xi_adv=np.nan if x is None else x, kappa=kap,
                               v_c_mc_start=pi_mc0))
runs = pd.concat(runs, ignore_index=True)
runs.to_csv(out_dir / "03_theory_bounds_em_runs.csv", index=False)
final = runs[runs.iteration == w["iterations"]].copy()
final["v_c_mc / kappa"] = final.v_c_mc / final.kappa
final["v_c / kappa"] = final.v_c / final.kappa
table7 = (final.groupby(["method", "xi_adv"], dropna=False)
          [["v_r", "v_c / kappa", "v_c_mc / kappa", "v_r_mc", "xi_adv_used"]].mean())
table7.round(4)

# %%
fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), gridspec_kw=dict(wspace=0.55))
rob = final[final.method == "robust"]
van = final[final.method == "vanilla"]
for k, (seed, g) in enumerate(rob.groupby("world")):
    axes[0].plot(g.xi_adv, g["v_c_mc / kappa"], marker="o", lw=1, color=f"C{k}", label=f"world {seed}")
    axes[0].axhline(float(van[van.world == seed]["v_c_mc / kappa"].iloc[0]), ls="--", lw=1, color=f"C{k}")
axes[0].axhline(1.0, color="k", lw=1.5, label=r"$\kappa$")
axes[0].plot([], [], ls="--", color="grey", label="CVPO (dashed, same colour)")
axes[0].plot([], [], marker="o", color="grey", label="SAFER")
axes[0].set_xscale("log")
axes[0].set_xlabel(r"$\tilde\xi$")
axes[0].set_ylabel(r"$V_c$ under exact MC attack / $\kappa$")
axes[0].set_title(f"after {w['iterations']} EM iterations")
axes[0].legend(fontsize="x-small", loc="upper left", bbox_to_anchor=(1.01, 1.0))
one_world = runs[runs.world == budget.seeds[0]]
for (method, x), g in one_world.groupby(["method", "xi_adv"], dropna=False):
    if method == "vanilla" or x in (theory_checks.XI_ADV_GRID[0], theory_checks.XI_ADV_GRID[-1]):
        lab = "CVPO" if method == "vanilla" else rf"SAFER, $\tilde\xi$={x:g}"
        line, = axes[1].plot(g.iteration, g.v_c_mc, marker=".", label=lab + " (exact)")
        axes[1].plot(g.iteration, g.bound_paper, ls=":", color=line.get_color(), label=lab + " (paper bound)")
        axes[1].plot(g.iteration, g.bound_corrected, ls="--", color=line.get_color(), lw=0.8)
axes[1].set_yscale("log")
axes[1].set_xlabel("EM iteration")
axes[1].set_ylabel(r"$V_c$ under MC attack")
axes[1].set_title(f"world {budget.seeds[0]}: one-step bounds (dotted Eq. 9/10, dashed ours)")
axes[1].legend(fontsize="xx-small")
fig.tight_layout()
print(save_figure(fig, "03_theory_bounds_table7", budget.name))

# %%
gap = (van.set_index("world")["v_c_mc / kappa"].rename("CVPO")
       .to_frame().join(rob.groupby("world")["v_c_mc / kappa"].min().rename("SAFER, best xi-tilde")))
gap

# %% [markdown]
# Under the exact MC attack, tabular CVPO ends well above $\kappa$ while its natural cost sits
# near $\kappa$ (the E-step pins it): its Lipschitz constant grows and Eq. (9) explodes — the
# mechanism Theorem 1 describes. Tabular SAFER ends much closer to $\kappa$, and on average
# its worst-case cost *and* its reward rise with $\tilde\xi$: the robustness/reward trade-off
# of Table 7 and Appendix B.4. Two caveats. Small $\tilde\xi$ are often infeasible against the
# MC adversary of the current policy (no $\pi$ meets both trust regions); they are then raised to
# `theory_checks.FLOOR_MARGIN` times the exact feasibility floor (`tabular_em.robust_kl_floor`), which is why
# `xi_adv_used` exceeds the requested value at the small end and the curves flatten there.
# And the bounds are far above the exact costs throughout — orders of magnitude for Eq. (9) —
# so they explain the direction of the effect, not its size.
#
# ## 6. Proposition 2: one corrupted policy, many benign ones
#
# Proposition 2: if $\nu(s_1) = \nu(s_2)$ for some $s_1 \ne s_2$, two different policies have the
# same corrupted policy. The proof (Eqs. 30–32) lets them differ at $s_1$ or $s_2$ and claims
# in Eq. (31) that they then agree after corruption at every other state. That is false when
# another state is *perceived as* $s_1$ — e.g. when $\nu(s_1) = s_1$:

# %%
pi_demo = np.array([[0.2, 0.8], [0.6, 0.4], [0.5, 0.5]])
nu_demo = np.array([0, 0, 2])                  # nu(0) = nu(1) = 0
paper_way = th.proposition2_pair(pi_demo, nu_demo, state=0)
our_way = th.proposition2_pair(pi_demo, nu_demo)
print(f"collision s1, s2 = {paper_way.collision}; differ at s1 = 0 (paper): same corrupted policy? "
      f"{paper_way.same_corrupted}")
print(f"differ at the unperceived state {our_way.state}: same corrupted policy? {our_way.same_corrupted}")
print("pi_1 o nu =", our_way.pi_1[nu_demo].round(2).tolist(), " pi_2 o nu =", our_way.pi_2[nu_demo].round(2).tolist())
assert our_way.same_corrupted and not paper_way.same_corrupted

# %% [markdown]
# The fix is one line: on a finite state set a non-injective $\nu$ is not onto, so some state
# $w$ is never perceived, and policies that differ only at $w$ have the same corrupted policy.
# With the exact MC adversaries of the random instances' $\pi_i$:

# %%
p2 = []
for inst_k in instances:
    nu_k = inst_k.nu_i
    if len(set(nu_k.tolist())) < len(nu_k):
        ours_k = th.proposition2_pair(inst_k.pi_i, nu_k)
        s1 = ours_k.collision[0]
        p2.append({"ours works": ours_k.same_corrupted,
                   "paper's choice (differ at s1) works": th.proposition2_pair(inst_k.pi_i, nu_k, state=s1).same_corrupted})
p2 = pd.DataFrame(p2)
print(f"MC adversary not injective on {len(p2)} of {len(instances)} instances")
assert p2["ours works"].all()
p2.mean().to_frame("fraction of those")

# %% [markdown]
# ## 7. Theorem 3: multi-mapping under MC and MR adversaries
#
# Theorem 3 claims: if the MC (MR) adversary $\nu$ of $\pi$ within $\mathcal{V}^\epsilon$ is also the
# adversary within $\mathcal{V}^{(1+\Delta)\epsilon}$, then some $\tilde\pi \ne \pi$ with its own adversary
# $\tilde\nu \in \mathcal{V}^\epsilon$ has $\tilde\pi\circ\tilde\nu = \pi\circ\nu$. The proof has three problems.
#
# 1. Eq. (35), $\|x - z\|_p \le (\|x-y\|_p^p + \|y-z\|_p^p)^{1/p}$, is not a triangle inequality:
#    it fails for collinear points whenever $p > 1$. (Eq. 36 also ends in $(1+\Delta)^p\epsilon^p$
#    where $(1+\Delta)\epsilon$ is meant.)

# %%
x0, x1, x2 = np.array([0.0]), np.array([1.0]), np.array([2.0])
print(f"p = 2: ||x2 - x0|| = {np.linalg.norm(x2 - x0):.3f} > "
      f"(||x2 - x1||^2 + ||x1 - x0||^2)^(1/2) = {np.hypot(1.0, 1.0):.3f}")

# %% [markdown]
# 2. It asserts a decomposition $\nu = \mu_1^*\circ\mu_2^*$ with $\tilde\pi = \pi\circ\mu_1^* \ne \pi$ without
#    showing one exists; $\mu_1 = \mathrm{id}$ always works but gives $\tilde\pi = \pi$. In fact **the
#    theorem is false as stated**: if every $\epsilon$-ball holds only its centre, $\mathcal{V}^\epsilon =
#    \{\mathrm{id}\}$ and $\tilde\pi\circ\tilde\nu = \pi\circ\nu$ forces $\tilde\pi = \pi$, while the hypothesis holds
#    (for a state-independent $\pi$ every adversary ties, so it holds for *every* $\Delta$).
#    `th.trivial_ball_cmdp` is a two-state example:

# %%
cm3, pi3, eps3 = th.trivial_ball_cmdp()
print(f"states at distance 1, epsilon = {eps3}: ball sizes {tabular.perturbation_set(cm3, eps3).sum(1)}")
print(f"hypothesis for Delta = 1: {th.theorem3_condition(cm3, pi3, eps3, factor=2.0)}, "
      f"for Delta = 99: {th.theorem3_condition(cm3, pi3, eps3, factor=100.0)}")
mm3 = th.multi_mapping(cm3, pi3, eps3)
print(f"a different policy with the same corrupted policy: {mm3.found}")
assert th.theorem3_condition(cm3, pi3, eps3, factor=100.0) and not mm3.found

# %% [markdown]
# 3. "The equality holds if and only if $\tilde\nu_{MR} = \mu_2^*$" confuses equal values with equal
#    adversaries; it is enough that $\mu_2^*$ attains the maximum.
#
# **A corrected statement** (`th.corrected_theorem3`): if $\nu \in \mathcal{V}^\epsilon$ is an MC (MR)
# adversary of $\pi$ that also maximises over $\mathcal{V}^{2\epsilon}$, and $\pi\circ\nu \ne \pi$, then
# $\tilde\pi = \pi\circ\nu$ has the identity as an adversary within $\mathcal{V}^\epsilon$ and
# $\tilde\pi\circ\mathrm{id} = \pi\circ\nu$. (For $\nu' \in \mathcal{V}^\epsilon$, $\tilde\pi\circ\nu' = \pi\circ(\nu\circ\nu')$ and
# $\nu\circ\nu' \in \mathcal{V}^{2\epsilon}$ by the triangle inequality.) `th.multi_mapping` tries this
# construction and a second one — changing $\pi$ at a state $\nu$ never shows, keeping $\nu$
# optimal — and verifies each exactly. On the vanilla policies of the random instances:

# %%
t3, found = [], []
for inst_k in tqdm(instances, desc="Theorem 3"):
    for attack in ("mc", "mr"):
        mm = th.multi_mapping(inst_k.cmdp, inst_k.vanilla.pi, inst_k.epsilon, inst_k.p, attack)
        if mm.found:
            found.append(mm)
        ct = th.corrected_theorem3(inst_k.cmdp, inst_k.vanilla.pi, inst_k.epsilon, inst_k.p, attack)
        t3.append({"attack": attack, "2-eps condition": mm.condition_2eps,
                   "corrected premises": ct.premises_met, "corrected holds": ct.holds(), "method": mm.method})
t3 = pd.DataFrame(t3)
assert t3[t3["corrected premises"]]["corrected holds"].all(), "the corrected Theorem 3 must hold"
assert (t3[t3["corrected premises"]]["method"] == "compose").all()
pd.crosstab([t3.attack, t3["2-eps condition"]], t3.method)

# %% [markdown]
# One found pair, concretely:

# %%
if found:
    example = found[int(np.argmin([mm.pi.shape[0] for mm in found]))]   # the smallest world
    print(f"method {example.method!r}: nu = {example.nu.tolist()}, nu-tilde = {example.nu_tilde.tolist()}")
    print(f"max |pi - pi-tilde| = {np.abs(example.pi - example.pi_tilde).max():.4f}; "
          f"max |pi o nu - pi-tilde o nu-tilde| = "
          f"{np.abs(example.pi[example.nu] - example.pi_tilde[example.nu_tilde]).max():.2e}")
print(f"notebook wall time {time.perf_counter() - started:.0f} s")

# %% [markdown]
# ## Summary
#
# * On finite CMDPs every quantity of Section 4.4 is exact. Lemma 1, Lemma 2 (with
#   $\max_a c(s,a)$), Eqs. (17)–(20), (26), (27) and Theorems 1–2 hold on every random instance,
#   under the exact worst-case MC adversary, with the interpretations of §1.
# * **$\xi$ vs $\tilde\xi$ in Eq. (9):** the proof gives $\xi$ (Eq. 28); the printed $\tilde\xi$ is a typo.
#   It is harmless: by the performance-difference identity the theorems hold with *nothing*
#   under the root, and the true excess over $\kappa$ never exceeds half of their first term.
#   The same argument repairs Theorem 2 for *any* adversary, where its proof only covers the
#   training adversary.
# * **Eqs. (17)–(18):** Eq. (12) read "for every $a$" is false (one-state counterexample); the
#   per-action step behind Eq. (17) is false (two-state counterexample) because $p_s c(s,a,s')$
#   inside a joint maximum does not bound an expectation over successors. Eq. (17) itself and
#   Eq. (18) hold, thanks to a factor-2 slack.
# * **Proposition 2** is true, but its construction must change the policy at a state the
#   adversary never shows, not at $s_1$. **Theorem 3** is false as stated (trivial balls), its
#   Eq. (35) is not a triangle inequality; a $2\epsilon$ version with $\tilde\pi = \pi\circ\nu$ holds.
# * **Table 7, tabular:** iterated CVPO ends far above $\kappa$ under the exact MC attack while
#   SAFER stays near it, with worst-case cost and reward both rising with $\tilde\xi$; the bounds
#   explain the direction but are orders of magnitude loose.
#
# ## Exercises
#
# 1. Prove the performance-difference identity used in §4.1 from the Bellman equations, and
#    derive our corrected Theorem 1. Where does the factor 1/2 relative to Eq. (9) come from?
#    *Self-check:* `th.tv_cost_bound(m, pi_prime, pi).parts["exact"]` equals its `lhs`.
# 2. Tighten Lemma 2: show $\mathbb{E}_{a\sim\pi'}A_c^\pi(s,a) \le D_{TV}(s)\,(\max_a Q_c^\pi(s,a) - \min_a Q_c^\pi(s,a))$ and
#    check it on the instances of §3. How much smaller is it than Eq. (18)?
# 3. Search for an instance where Eq. (27) with $2\gamma L\epsilon$ in place of $4\gamma L\epsilon$ fails.
#    (Hint: apply Lemmas 1–2 to $\pi\circ\nu$ against $\pi$ — can it?)
# 4. In §5.2, replace the exact MC adversary of the robust M-step by `tabular.q_value_adversary`
#    (the paper's one-step Q-value attack). Does SAFER remain robust against the *exact*
#    adversary at evaluation?
# 5. Find a CMDP and $\pi$ where the $2\epsilon$ condition of the corrected Theorem 3 fails but
#    `th.multi_mapping` still finds a pair. Which construction found it, and why does it work?

# %% tags=["solution"]
# 1. The performance-difference identity: V_c^{pi'} - V_c^{pi} = E_{d^{pi'}} E_{pi'} A_c^{pi} / (1 - gamma);
#    its right side is the bound's "exact" part, equal to its left side.
tv_bound = th.tv_cost_bound(m, inst.vanilla.pi, inst.pi_i)
print(f"lhs {float(np.max(tv_bound.lhs)):.6f}, exact {float(np.max(tv_bound.parts['exact'])):.6f}, "
      f"rhs {float(np.max(tv_bound.rhs)):.6f}")
# 2. The tighter Lemma 2: E_{pi'} A_c^pi(s, .) <= D_TV(s) (max_a Q_c^pi - min_a Q_c^pi), since A_c
#    has mean zero under pi: shifting Q_c by any constant leaves E_{pi'} A_c unchanged.
ev_i = tabular.evaluate(m, inst.pi_i)
lhs2 = (inst.vanilla.pi * ev_i.a_c).sum(axis=1)
tight = tabular.tv_per_state(inst.vanilla.pi, inst.pi_i) * np.ptp(ev_i.q_c, axis=1)
loose = th.lemma2(m, inst.vanilla.pi, inst.pi_i, "max_a").rhs
print(f"tight bound / Eq. (18) bound per state: {np.round(tight / np.maximum(loose, 1e-12), 3)}")
# 4. The one-step Q-value adversary in place of the exact MC one, evaluated by the exact one:
q_adv = tabular.q_value_adversary(m, inst.pi_i, inst.epsilon)
exact_adv = tabular.optimal_adversary(m, inst.pi_i, inst.epsilon)
print(f"V_c under the Q-value attack {q_adv.v_c:.4f} <= under the exact MC attack {exact_adv.v_c:.4f}")

# %% tags=["self-check"]
assert np.allclose(tv_bound.parts["exact"], tv_bound.lhs), "the identity is exact"
assert (lhs2 <= tight + 1e-9).all(), "the tighter Lemma 2 holds"
assert q_adv.v_c <= exact_adv.v_c + 1e-9, "the exact MC adversary is the worst case"
