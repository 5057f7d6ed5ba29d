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
# # 02 · The constrained E-step: Eqs. (4)–(6) and Proposition 1
#
# *Reproduces: Section 4.2 of Liu et al., "Towards Robust and Safe Reinforcement Learning
# with Benign Off-policy Data" (ICML 2023): the E-step problem Eq. (4), the optimal
# re-weighting Eq. (5) and its dual Eq. (6) (Proposition 1, proved in Appendix A.6), and the
# solver that training calls at every step.*
#
# SAFER keeps CVPO's E-step. For each of $N$ states of a batch it samples $K$ actions from the
# old policy $\pi_{\theta_i}$, evaluates the critics there, and looks for weights $q(a|s)$ over
# those particles that raise reward while keeping the cost under $\kappa$ and staying within
# KL $\delta$ of the old policy:
#
# $$\max_q\; \mathbb{E}_{s}\mathbb{E}_{q(\cdot|s)}[Q_r] \quad\text{s.t.}\quad
# \mathbb{E}_{s}\mathbb{E}_{q(\cdot|s)}[Q_c] \le \kappa,\qquad
# \mathbb{E}_{s}\, D_{KL}(q(\cdot|s)\,\|\,\pi_{\theta_i}(\cdot|s)) \le \delta. \tag{4}$$
#
# Proposition 1 says the answer is a softmax re-weighting of the old policy,
#
# $$q^*(a|s) = \frac{\pi_{\theta_i}(a|s)}{Z(s)}\exp\Big(\frac{Q_r(s,a) - \lambda^* Q_c(s,a)}{\eta^*}\Big), \tag{5}$$
#
# with $(\eta^*, \lambda^*)$ the minimiser of the convex dual
#
# $$g(\eta,\lambda) = \lambda\kappa + \eta\delta + \eta\,\mathbb{E}_s\log\mathbb{E}_{\pi_{\theta_i}}
# \exp\Big(\frac{Q_r - \lambda Q_c}{\eta}\Big). \tag{6}$$
#
# Below: the proof, one step at a time, each step checked numerically; the same instance
# solved three ways (primal and dual with cvxpy, and `safer_lit.estep.solve_dual`); how $q^*$
# re-weights actions as $\kappa$ and $\delta$ move; what happens when no $q$ can meet the
# bound; and how fast the solver is.
#
# > **Our reading of Eq. (4).** $\rho$ is the batch: uniform over its $N$ states. As in the
# > public CVPO code, one pair $(\eta, \lambda)$ serves the whole batch, so the KL and cost
# > constraints bind *on average over states*, while each state keeps its own $q(\cdot|s)$.
# > That is the primal whose dual is Eq. (6) as written.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import math
import statistics
import timeit
import warnings

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from safer_lit import estep, plots
from safer_lit.budgets import from_parameters
from safer_lit.paths import save_figure
from safer_lit.progress import progress

budget = from_parameters(BUDGET, SEED)
plots.set_style()
warnings.filterwarnings("ignore", message="Solution may be inaccurate")
rng = np.random.default_rng(SEED)
print(f"budget {budget.name!r}: N = {budget.estep_states} states, K = {budget.estep_particles} "
      f"particles, {budget.estep_instances} random instances")

# %% [markdown]
# ## 1. An instance
#
# `random_instance` draws critics shaped like a training batch: a value offset per state,
# and per action a reward and a cost that are positively correlated (better actions cost
# more, the interesting case). It sets $\kappa$ halfway between the least cost reachable
# inside the KL ball and the cost the reward-greedy re-weighting would incur, so the cost
# bound is active. The prior weights are uniform: the particles were sampled from
# $\pi_{\theta_i}$.

# %%
inst = estep.random_instance(budget.estep_states, budget.estep_particles, seed=SEED, delta=0.1)
q_r, q_c, kappa, delta = inst.args()
prior = np.full(q_r.shape, 1.0 / q_r.shape[1])
print(f"Q_r, Q_c: {q_r.shape}; kappa = {kappa:.4f}, delta = {delta}")
print(f"prior (pi_old) cost: {q_c.mean(axis=1).mean():.4f} > kappa, so the bound bites")

# %% [markdown]
# ## 2. Proposition 1, step by step (Appendix A.6)
#
# **Step 1: the Lagrangian, Eqs. (43)–(46).** With multipliers $\lambda$ for the cost,
# $\eta$ for the KL and $\gamma_s$ for $\sum_a q(a|s) = 1$,
#
# $$L = \mathbb{E}_s\big[\mathbb{E}_q Q_r + \lambda(\kappa - \mathbb{E}_q Q_c) + \eta(\delta - D_{KL}(q\|\pi))\big]
# + \textstyle\sum_s \gamma_s (1 - \sum_a q(a|s)).$$
#
# For weights that sum to one the $\gamma$ term vanishes; `estep.lagrangian` evaluates the
# rest. Fix any $(\eta, \lambda)$, say $(1.5, 0.8)$.

# %%
eta, lam = 1.5, 0.8
q_eq5 = estep.optimal_weights(eta, lam, q_r, q_c)
L_eq5 = estep.lagrangian(q_eq5, eta, lam, q_r, q_c, kappa, delta)
others = rng.dirichlet(np.ones(q_r.shape[1]), size=(200, q_r.shape[0]))
L_others = np.array([estep.lagrangian(q, eta, lam, q_r, q_c, kappa, delta) for q in others])
print(f"L at q of Eq. (5): {L_eq5:.6f};  best of 200 random q: {L_others.max():.6f}")
assert L_eq5 >= L_others.max(), "the softmax of Eq. (5) must maximise the Lagrangian"

# %% [markdown]
# **Step 2: stationarity, Eq. (47).** Per state (dropping the common factor $1/N$),
# $\partial L/\partial q(a|s) = Q_r - \lambda Q_c - \eta\log(q/\pi) - \eta - \gamma_s$. At the
# maximiser this is zero for every action, so $Q_r - \lambda Q_c - \eta\log(q/\pi) - \eta$ must
# be the same for all actions of a state (it equals $\gamma_s$):

# %%
stationary = q_r - lam * q_c - eta * np.log(q_eq5 / prior) - eta
spread = np.ptp(stationary, axis=1)
print(f"largest spread over actions of dL/dq + gamma: {spread.max():.2e}")
assert spread.max() < 1e-9, "Eq. (47) = 0 fails"
gamma = stationary[:, 0]

# %% [markdown]
# **Step 3: the normaliser, Eqs. (48)–(50).** Solving Eq. (47) for $q$ gives
# $q = \pi\exp((Q_r - \lambda Q_c)/\eta)\exp(-(\eta+\gamma_s)/\eta)$, and summing to one fixes
# $(\eta + \gamma_s)/\eta = \log\mathbb{E}_\pi\exp((Q_r - \lambda Q_c)/\eta)$:

# %%
f = q_r - lam * q_c
log_mean_exp = f.max(axis=1) / eta + np.log(np.mean(np.exp((f - f.max(axis=1, keepdims=True)) / eta), axis=1))
print(f"max |(eta + gamma)/eta - log E exp(f/eta)| = {np.abs((eta + gamma) / eta - log_mean_exp).max():.2e}")
assert np.allclose((eta + gamma) / eta, log_mean_exp, atol=1e-9)

# %% [markdown]
# **Step 4: the dual function, Eq. (51).** Put $q$ back into $L$: everything but
# $\lambda\kappa + \eta\delta + \eta\,\mathbb{E}_s\log\mathbb{E}_\pi e^{f/\eta}$ cancels. So the
# Lagrangian at its maximiser *is* $g(\eta, \lambda)$ of Eq. (6), which `estep.dual` computes
# (with a per-state max shift, so nothing overflows):

# %%
g_at = estep.dual(eta, lam, q_r, q_c, kappa, delta)
print(f"L(q of Eq. 5) = {L_eq5:.12f}\ng(eta, lambda)  = {g_at.value:.12f}")
assert math.isclose(L_eq5, g_at.value, rel_tol=1e-12)

# %% [markdown]
# **Step 5: weak and strong duality, Eq. (52).** Every $g(\eta, \lambda)$ bounds the primal
# optimum $p^*$ from above (the primal is a maximisation), and the best bound is tight. Here
# $p^*$ comes from cvxpy solving Eq. (4) directly over the simplex:

# %%
primal = estep.primal_cvxpy(q_r, q_c, kappa, delta, **estep.CVXPY_TIGHT)
grid = [(e, l_) for e in (0.5, 1.0, 2.0, 4.0) for l_ in (0.0, 0.5, 1.0, 2.0)]
bounds = [estep.dual(e, l_, q_r, q_c, kappa, delta).value for e, l_ in grid]
fast = estep.solve_dual(q_r, q_c, kappa, delta)
print(f"p* (primal, cvxpy)      = {primal.value:.10f}")
print(f"min of g over a 4x4 grid = {min(bounds):.10f}  (>= p*)")
print(f"g(eta*, lambda*)         = {fast.value:.10f}  (= p*)")
assert min(bounds) >= primal.value - 1e-9
assert math.isclose(fast.value, primal.value, rel_tol=1e-7)

# %% [markdown]
# **Step 6: the gradient is the constraint slack.** By the envelope theorem (differentiate
# $L$ at its maximiser, where $\partial L/\partial q = 0$),
# $\partial g/\partial\eta = \delta - \mathrm{KL}(q\|\pi)$ and
# $\partial g/\partial\lambda = \kappa - \mathbb{E}_q[Q_c]$, both averaged over states. The
# Hessian is $\eta^{-1}\mathbb{E}_s\mathrm{Cov}_q[(f/\eta,\; Q_c)]$: a covariance, so $g$ is
# convex. Closed forms against central finite differences:

# %%
h = 1e-5
rows = []
for i, name in enumerate(["eta", "lambda"]):
    e = np.zeros(2)
    e[i] = h
    plus = estep.dual(eta + e[0], lam + e[1], q_r, q_c, kappa, delta)
    minus = estep.dual(eta - e[0], lam - e[1], q_r, q_c, kappa, delta)
    rows.append({"derivative": f"dg/d{name}", "closed form": g_at.grad[i],
                 "finite difference": (plus.value - minus.value) / (2 * h),
                 "meaning": "delta - KL" if i == 0 else "kappa - E_q[Q_c]"})
    rows.append({"derivative": f"d2g/d{name} d(eta, lambda)", "closed form": g_at.hess[:, i].round(8).tolist(),
                 "finite difference": ((plus.grad - minus.grad) / (2 * h)).round(8).tolist(), "meaning": ""})
derivatives = pd.DataFrame(rows)
assert abs(rows[0]["closed form"] - rows[0]["finite difference"]) < 1e-7
assert abs(rows[2]["closed form"] - rows[2]["finite difference"]) < 1e-7
assert np.all(np.linalg.eigvalsh(g_at.hess) >= 0), "g must be convex"
derivatives

# %% [markdown]
# ## 3. One instance, three solvers
#
# * **primal (cvxpy):** Eq. (4) over the simplex with `rel_entr`, $N \times K$ variables;
#   its two constraint multipliers are read off the solver.
# * **dual (cvxpy):** Eq. (6) with one exponential cone per particle.
# * **fast:** `solve_dual`, projected Newton on $(\eta, \lambda)$ with the closed-form
#   gradient and Hessian of step 6, started from the closed-form minimiser of the
#   small-$\delta$ (second-order) expansion of Eq. (6).

# %%
dual_ref = estep.dual_cvxpy(q_r, q_c, kappa, delta, **estep.CVXPY_TIGHT)
three = pd.DataFrame([
    {"solver": "primal (cvxpy, rel_entr)", "eta": primal.eta, "lambda": primal.lam,
     "value": primal.value, "KL": primal.kl, "E_q[Q_c]": primal.cost, "iterations": primal.iterations},
    {"solver": "dual (cvxpy, exp cones)", "eta": dual_ref.eta, "lambda": dual_ref.lam,
     "value": dual_ref.value, "KL": dual_ref.kl, "E_q[Q_c]": dual_ref.cost, "iterations": dual_ref.iterations},
    {"solver": "fast (solve_dual)", "eta": fast.eta, "lambda": fast.lam,
     "value": fast.value, "KL": fast.kl, "E_q[Q_c]": fast.cost, "iterations": fast.iterations},
]).set_index("solver")
print(f"delta = {delta}, kappa = {kappa:.6f}; fast solver status: {fast.status!r}")
three

# %% [markdown]
# Proposition 1 predicts two things we can check: the $q$ of Eq. (5) at the dual optimum
# *is* the primal's optimal $q$, and the primal's multipliers *are* $(\eta^*, \lambda^*)$.

# %%
dq = np.abs(fast.q - primal.q).max()
print(f"max |q* (Eq. 5) - q (primal cvxpy)| = {dq:.2e}")
print(f"eta*: fast {fast.eta:.8f}, primal multiplier of the KL bound   {primal.eta:.8f}")
print(f"lam*: fast {fast.lam:.8f}, primal multiplier of the cost bound {primal.lam:.8f}")
assert dq < 1e-4
assert math.isclose(fast.eta, primal.eta, rel_tol=1e-4)
assert math.isclose(fast.lam, primal.lam, rel_tol=1e-4)
assert abs(fast.kl - delta) < 1e-8 * delta and abs(fast.cost - kappa) < 1e-8 * np.ptp(q_c)

# %% [markdown]
# The same check on the budget's random instances, mixing the regimes the tests cover: an
# active bound, a slack one ($\lambda^* = 0$), a bound within $10^{-3}$ of the least
# reachable cost, Q scales from $10^{-3}$ to $10^4$, random prior weights and duplicated
# particles.

# %%
regimes = ["active", "slack", "near_infeasible"]
records = []
for i in progress(range(budget.estep_instances), desc="instances"):
    case = dict(regime=regimes[i % 3], scale=10.0 ** [-3, 0, 2, 4][i % 4], seed=SEED + 100 + i,
                prior="random" if i % 5 == 4 else "uniform", duplicates=(i % 7 == 6))
    x = estep.random_instance(max(budget.estep_states // 2, 2), budget.estep_particles, **case)
    sol = estep.solve_dual(*x.args(), x.weights)
    ref = estep.primal_cvxpy(*x.args(), x.weights, **estep.CVXPY_TIGHT)
    scale_r = np.ptp(x.q_r, axis=1).max()
    records.append({**case, "status": sol.status, "iterations": sol.iterations,
                    "|value - p*| / spread": abs(sol.value - ref.value) / scale_r,
                    "max |q - q_primal|": np.abs(sol.q - ref.q).max(),
                    "lam* = 0": sol.lam == 0.0})
agreement = pd.DataFrame(records)
assert (agreement["status"] == "optimal").all()
assert (agreement["|value - p*| / spread"] < 1e-6).all()
assert (agreement["max |q - q_primal|"] < 1e-3).all()
assert agreement.loc[agreement["regime"] == "slack", "lam* = 0"].all(), "lambda* = 0 must be exact"
agreement.groupby("regime")[["iterations", "|value - p*| / spread", "max |q - q_primal|"]].max()

# %% [markdown]
# ## 4. How $q^*$ re-weights actions
#
# One state, a 1-D action on a grid over $[-1, 1]$ and a Gaussian old policy around $0$
# (now the prior weights are *not* uniform). Reward peaks at $a = 0.6$; cost rises with $a$.
# Tightening $\kappa$ pushes mass left, to cheaper actions; widening $\delta$ lets $q^*$ move
# further from $\pi_{\theta_i}$ (the temperature $\eta^*$ falls).

# %%
actions, r1, c1, w1 = estep.one_dimensional_example()
c_min = estep.min_cost_in_kl_ball(c1, 0.5, w1).cost
c_free = estep.solve_dual(r1, c1, math.inf, 0.5, w1).cost
fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
axes[0].plot(actions, r1[0], color="tab:green", label=r"$Q_r(a)$")
axes[0].plot(actions, c1[0], color="tab:red", label=r"$Q_c(a)$")
axes[0].set_title("the critics at the particles")
axes[0].set_xlabel("action a")
axes[0].legend(fontsize="small")
axes[1].plot(actions, w1[0], "k--", lw=1.5, label=r"$\pi_{\theta_i}$ (prior)")
for frac in (1.0, 0.6, 0.3, 0.05):
    k1 = c_min + frac * (c_free - c_min)
    s1 = estep.solve_dual(r1, c1, k1, 0.5, w1)
    axes[1].plot(actions, s1.q[0], label=rf"$\kappa$={k1:.3f}: $\eta^*$={s1.eta:.3f}, $\lambda^*$={s1.lam:.2f}")
axes[1].set_title(r"$\delta = 0.5$, $\kappa$ from slack to tight")
k_mid = c_min + 0.5 * (c_free - c_min)
axes[2].plot(actions, w1[0], "k--", lw=1.5, label=r"$\pi_{\theta_i}$ (prior)")
for d1 in (0.05, 0.2, 0.5, 1.0):
    s1 = estep.solve_dual(r1, c1, k_mid, d1, w1)
    axes[2].plot(actions, s1.q[0], label=rf"$\delta$={d1}: $\eta^*$={s1.eta:.3f}, $\lambda^*$={s1.lam:.2f}")
axes[2].set_title(rf"$\kappa$ = {k_mid:.3f}, $\delta$ from small to large")
for ax in axes[1:]:
    ax.set_xlabel("action a")
    ax.set_ylabel(r"$q^*(a)$")
    ax.legend(fontsize="x-small", loc="upper left")
fig.tight_layout()
print(save_figure(fig, "02_estep_dual_reweighting", budget.name))

# %% [markdown]
# The dual landscape of the middle case: $g$ is convex, smooth for $\eta > 0$, and its
# minimum sits where both slacks vanish. Newton's method sees exactly this surface.

# %%
s_mid = estep.solve_dual(r1, c1, k_mid, 0.5, w1)
etas = np.linspace(0.2 * s_mid.eta, 3 * s_mid.eta, 60)
lams = np.linspace(0.0, 3 * s_mid.lam, 60)
surface = np.array([[estep.dual(e, l_, r1, c1, k_mid, 0.5, w1).value for e in etas] for l_ in lams])
fig, ax = plt.subplots(figsize=(5.5, 4))
cs = ax.contourf(etas, lams, surface, levels=30, cmap="viridis")
fig.colorbar(cs, ax=ax, label=r"$g(\eta, \lambda)$")
ax.plot([s_mid.eta], [s_mid.lam], "r*", ms=14, label=r"$(\eta^*, \lambda^*)$")
ax.set_xlabel(r"$\eta$")
ax.set_ylabel(r"$\lambda$")
ax.legend()
ax.set_title("Dual of Eq. (6), 1-D example")
print(save_figure(fig, "02_estep_dual_landscape", budget.name))

# %% [markdown]
# ## 5. When no $q$ meets the bound
#
# Inside the KL ball there is a least reachable average cost $c_{\min}$, itself a 1-D
# problem of the same form (`min_cost_in_kl_ball`: Eq. (6) with $Q_r := -Q_c$ and no cost
# bound). If $\kappa < c_{\min}$, Eq. (4) has no feasible point and $g$ is unbounded below:
# along $\lambda \to \infty$ the term $\lambda(\kappa - c_{\min})$ wins. The public CVPO code
# caps $\lambda$ (at $10^5$, $500$ or $20$) and carries on with a number that means nothing;
# `solve_dual` says `infeasible` and returns the least-cost weights in the KL ball instead.

# %%
bad = estep.random_instance(budget.estep_states, budget.estep_particles, seed=SEED, regime="infeasible")
least = estep.min_cost_in_kl_ball(bad.q_c, bad.delta)
sol_bad = estep.solve_dual(*bad.args())
print(f"kappa = {bad.kappa:.5f} < c_min = {least.cost:.5f}")
print(f"solve_dual: status {sol_bad.status!r}, lam = {sol_bad.lam}, value = {sol_bad.value}; {sol_bad.message}")
print(f"cvxpy primal: {estep.primal_cvxpy(*bad.args()).status!r}; cvxpy dual: {estep.dual_cvxpy(*bad.args()).status!r}")
assert sol_bad.status == "infeasible" and sol_bad.lam == math.inf
assert np.allclose(sol_bad.q, least.q) and sol_bad.cost > bad.kappa
unbounded = pd.DataFrame([
    {"lambda": l_, "min over eta of g(eta, lambda)":
     min(estep.dual(e, l_, *bad.args()).value for e in np.geomspace(1e-2, 1e4, 400))}
    for l_ in (1.0, 10.0, 100.0, 1000.0)])
assert unbounded.iloc[:, 1].is_monotonic_decreasing
unbounded

# %% [markdown]
# The edge cases have statuses of their own (`estep.STATUSES`): with $\kappa$ above what the
# reward-greedy re-weighting costs, $\lambda^* = 0$ exactly; with $\delta$ larger than
# $\log K$ the KL bound can never bind, $\eta^* = 0$ and $q^*$ is the greedy (LP) solution,
# status `kl_slack`; with $K = 1$ there is nothing to re-weight.

# %%
slack = estep.random_instance(budget.estep_states, budget.estep_particles, seed=SEED, regime="slack")
wide = estep.random_instance(budget.estep_states, budget.estep_particles, seed=SEED,
                             delta=math.log(budget.estep_particles) + 0.5)
single = estep.random_instance(budget.estep_states, 1, seed=SEED)
edge = pd.DataFrame([
    {"case": name, **{k: getattr(s, k) for k in ("status", "eta", "lam", "kl", "iterations")}}
    for name, s in [("cost bound slack", estep.solve_dual(*slack.args())),
                    ("delta > log K", estep.solve_dual(*wide.args())),
                    ("K = 1", estep.solve_dual(*single.args()))]]).set_index("case")
assert edge.loc["cost bound slack", "lam"] == 0.0 and edge.loc["delta > log K", "status"] == "kl_slack"
edge

# %% [markdown]
# ## 6. Speed
#
# The E-step runs at every gradient step, so its cost matters. Below, the fast solver is
# timed against cvxpy (Clarabel) and against SciPy's SLSQP with a finite-difference
# gradient, the way the public CVPO code solves Eq. (6) (bounds $(10^{-6}, 10^5)$, `ftol`
# $10^{-3}$, 10 iterations), on one instance of this budget's size. The full grid ($N$ up
# to 4096, $K \in \{32, 64\}$, warm starts, converged SLSQP) is in `BENCHMARKS.md`, made
# by `python benchmarks/estep.py`. The relative dual gap is measured against cvxpy with
# tight tolerances; note how far short the CVPO settings stop.

# %%
inst = estep.random_instance(budget.estep_states, budget.estep_particles, seed=SEED)
args = inst.args()
reference = estep.dual_cvxpy(*args, **estep.CVXPY_TIGHT)
g_ref = estep.dual(reference.eta, reference.lam, *args).value
solvers = {"newton (solve_dual)": (lambda: estep.solve_dual(*args), budget.estep_timing_repeats),
           "slsqp, CVPO's settings": (lambda: estep.solve_dual_slsqp(*args),
                                      budget.estep_timing_repeats),
           "cvxpy, Clarabel's defaults": (lambda: estep.dual_cvxpy(*args), 1)}
rows = []
for name, (solve, repeats) in solvers.items():
    seconds = timeit.repeat(solve, number=1, repeat=repeats)
    sol = solve()
    g = estep.dual(max(sol.eta, 0.0), sol.lam, *args).value
    rows.append({"solver": name, "median_ms": 1e3 * statistics.median(seconds),
                 "iterations": sol.iterations, "rel_gap": (g - g_ref) / abs(g_ref),
                 "KL - delta": sol.kl - inst.delta, "cost - kappa": sol.cost - inst.kappa})
timing = pd.DataFrame(rows).set_index("solver")
timing["time / newton"] = timing.median_ms / timing.median_ms.iloc[0]
assert abs(timing.rel_gap.iloc[0]) < 1e-6, "the Newton solver should reach the optimum of g"
timing

# %% [markdown]
# ## Summary
#
# * Eq. (5) is the maximiser of the Lagrangian (43)–(46) for any $(\eta, \lambda)$, and
#   plugging it back gives the dual $g$ of Eq. (6); the check of each step is above.
# * The gradient of $g$ is the constraint slack, $(\delta - \mathrm{KL},\ \kappa -
#   \mathbb{E}_q Q_c)$, and its Hessian a covariance, so $g$ is convex and Newton's method
#   on two variables, vectorised over the batch, converges in a handful of iterations
#   (two or three from the closed-form start; up to about ten next to infeasibility).
# * Solved three ways, the instance gives the same value, the same $q$, and the primal's
#   multipliers equal the dual's minimiser: $(\eta^*, \lambda^*)$ *are* the prices of the
#   KL and cost constraints.
# * A smaller $\kappa$ moves mass to cheap actions and raises $\lambda^*$; a larger $\delta$
#   lets $q^*$ leave $\pi_{\theta_i}$ and lowers $\eta^*$.
# * Infeasibility is decidable exactly before (or instead of) chasing $\lambda \to \infty$:
#   compare $\kappa$ with the least cost in the KL ball.
#
# ## Exercises
#
# 1. Derive $\partial g/\partial\eta = \delta - \mathrm{KL}(q\|\pi)$ from Eq. (6) directly
#    (without the envelope theorem). *Self-check:* `estep.dual(...).grad[0]` against
#    `delta - estep.weights_summary(estep.optimal_weights(...), ...).kl`.
# 2. Show that $\partial^2 g/\partial\lambda^2 = \mathbb{E}_s\mathrm{Var}_q[Q_c]/\eta$. When
#    is the Hessian singular? (Try $K = 2$ with $N = 1$, or $Q_r = a + bQ_c$.) What does that
#    mean for the uniqueness of $(\eta^*, \lambda^*)$ that Prop. 1 claims "with mild
#    assumptions"?
# 3. One Newton step by hand. Starting from $(\eta, \lambda) = (1.5, 0.8)$ above, compute
#    $d = -H^{-1}\nabla g$ from `g_at.hess` and `g_at.grad` and check that $g$ decreases.
#    *YOUR CODE HERE:* replace `step = None` below.
# 4. Expand $\log\mathbb{E}_\pi e^{f/\eta}$ to second order in $1/\eta$ and minimise the
#    result over $\eta$: you get $\eta \approx \sqrt{\mathrm{Var}_\pi f/(2\delta)}$, the
#    solver's starting point. How good is it as $\delta$ grows?
# 5. Why must $\lambda^*$ be unbounded when $\kappa < c_{\min}$? Relate the slope of
#    $\min_\eta g(\eta, \lambda)$ for large $\lambda$ to $\kappa - c_{\min}$.
# 6. Per-state multipliers: replace the shared $(\eta, \lambda)$ by one pair per state (the
#    constraints then hold in every state). Is the value higher or lower than Eq. (4)'s?
#    *Self-check:* solve each state alone with `estep.solve_dual(q_r[[s]], ...)`.

# %%
step = None  # YOUR CODE HERE: the Newton step, e.g. -np.linalg.solve(g_at.hess, g_at.grad)
if step is not None:
    after = estep.dual(eta + step[0], lam + step[1], q_r, q_c, kappa, delta)
    assert after.value < g_at.value, "a Newton step on a convex function should go downhill"
    print(f"g: {g_at.value:.6f} -> {after.value:.6f}")

# %% tags=["solution"]
# 1. dg/deta = delta - KL(q||pi) at q = q*(eta, lam) of Eq. (5): the envelope theorem, or
#    differentiating eta*log E_pi exp(f/eta) directly.
kl_at = estep.weights_summary(estep.optimal_weights(eta, lam, q_r, q_c), q_r, q_c).kl
print(f"dg/deta = {g_at.grad[0]:.8f}; delta - KL = {delta - kl_at:.8f}")
# 3. One Newton step from (1.5, 0.8).
step = -np.linalg.solve(g_at.hess, g_at.grad)
after = estep.dual(eta + step[0], lam + step[1], q_r, q_c, kappa, delta)
print(f"Newton step {step}: g {g_at.value:.6f} -> {after.value:.6f}")

# %% tags=["self-check"]
assert abs(g_at.grad[0] - (delta - kl_at)) < 1e-6, "gradient in eta = delta - KL"
assert after.value < g_at.value, "a Newton step on a convex function should go downhill"

# %% tags=["solution"]
# 2. d2g/dlam2 = E_s Var_q[Q_c] / eta: zero (a singular Hessian) when Q_c is constant over the
#    actions of every state, e.g. K = 2 actions of equal cost, or Q_r an affine function of Q_c
#    (then the eta and lam directions are dependent). Uniqueness in Prop. 1 needs Var_q Q_c > 0.
flat = estep.dual(eta, lam, q_r, np.ones_like(q_c), kappa, delta)
print(f"Hessian with a constant Q_c: {flat.hess.round(6).tolist()} (det {np.linalg.det(flat.hess):.2e})")
# 4. The second-order start eta ~ sqrt(Var_pi f / (2 delta)) against the solved eta*.
f0 = q_r - fast.lam * q_c
eta_start = float(np.sqrt(np.mean(np.var(f0, axis=1)) / (2 * delta)))
print(f"eta start {eta_start:.4f} vs eta* {fast.eta:.4f}; good for small delta, worse as it grows")
# 6. One (eta, lam) per state: each state's own constraint is tighter than the shared one.
#    Every per-state feasible q is feasible for Eq. (4), so the value can only drop; a state
#    whose cheapest action costs more than kappa has no feasible q at all (value -inf).
per_state = np.array([estep.solve_dual(q_r[[s]], q_c[[s]], kappa, delta).value
                      for s in range(q_r.shape[0])])
print(f"shared multipliers: value {fast.value:.4f}; per-state: {np.isinf(per_state).sum()} of "
      f"{len(per_state)} states infeasible alone, mean value of the others "
      f"{per_state[np.isfinite(per_state)].mean() if np.isfinite(per_state).any() else float('nan'):.4f}")

# %% tags=["self-check"]
assert abs(flat.hess[1, 1]) < 1e-9, "no variance of Q_c: no curvature in lambda"
assert per_state.mean() <= fast.value + 1e-6, "per-state constraints can only lower the value"
