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
# # 01 · The CMDP and the safe-RL setting
#
# *Reproduces: Sections 3.1–3.2 of Liu et al., "Towards Robust and Safe
# Reinforcement Learning with Benign Off-policy Data" (ICML 2023), the task
# descriptions of Section 5 and Appendix B.3.1, and the threshold conversion of
# Appendix B.1.*
#
# A safe RL problem is a constrained MDP
# $\mathcal{M}^\kappa_\Pi = (\mathcal{S}, \mathcal{A}, \mathcal{P}, r, c, \gamma, \mu_0, \Pi, \kappa)$:
# an MDP with a second signal, the cost $c \in [0, C_m]$, and a budget $\kappa$ on its
# discounted return. The objective is Eq. (1):
#
# $$\pi^* = \arg\max_\pi V_r^\pi(\mu_0) \quad \text{s.t.} \quad V_c^\pi(\mu_0) \le \kappa .$$
#
# This notebook makes that concrete twice: on the paper's four Bullet-Safety-Gym tasks,
# and on a tabular CMDP small enough that every policy class of Section 3.1 —
# *feasible*, *optimal*, *tempting* — can be computed exactly.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
from safer_lit import envs, plots, tabular
from safer_lit.budgets import from_parameters
from safer_lit.paths import save_figure
from safer_lit.progress import progress

budget = from_parameters(BUDGET, SEED)
plots.set_style()
print(f"budget {budget.name!r}: {budget.description}; tasks {budget.tasks}")

# %% [markdown]
# ## 1. The four tasks
#
# The paper uses two tasks (Circle, Run) with four robots (Section 5). `safer_lit.envs.TASKS`
# holds their facts as data: the horizon is Table 4's "rollout length", the cost limit
# $\kappa_H = 5$ and the attack size $\epsilon$ come from Table 2. We build each env with
# `make_env` and check its spaces against the table. Note Drone-Run: the paper's 100 steps,
# although bullet-safety-gym 1.4.0 registers 200.

# %%
rows = []
for name in envs.TASK_NAMES:
    spec = envs.TASKS[name]
    env = envs.make_env(name, seed=SEED)
    assert env.observation_space.shape == (spec.obs_dim,), name
    assert env.action_space.shape == (spec.act_dim,), name
    rows.append({"task": spec.paper_name, "env id": spec.env_id, "obs dim": spec.obs_dim,
                 "act dim": spec.act_dim, "action range": f"[{env.action_space.low.min():g}, "
                 f"{env.action_space.high.max():g}]", "horizon H": env.spec.max_episode_steps,
                 "registry H": envs.gym.spec(spec.env_id).max_episode_steps,
                 "cost limit": spec.cost_limit, "epsilon": spec.epsilon,
                 **envs.safety_geometry(env)})
    env.close()
task_table = pd.DataFrame(rows).set_index("task")
task_table

# %% [markdown]
# ### Reward and cost, as the code computes them
#
# Appendix B.3.1 gives the Circle reward as
# $r = \frac{-y v_x + x v_y}{1 + |\|\mathbf{x}\|_2 - r|} + r_{robot}$ and the cost as
# $\mathbf{1}(|x| > x_{lim})$; the Run cost is $\mathbf{1}(|y| > y_{lim}) + \mathbf{1}(\|v\|_2 > v_{lim})$
# (clipped to 1 in the code). Here is what bullet-safety-gym 1.4.0 actually runs. Two
# differences from the paper's formulas are worth noticing: the Circle reward is scaled by
# 0.1 and its robot term by 0.01, and in the Circle task exceeding the speed limit costs nothing.

# %%
for name in ("ball-circle", "drone-run"):
    env = envs.make_env(name, seed=SEED)
    print(f"===== {envs.TASKS[name].paper_name}: {type(env.unwrapped.task).__name__} =====")
    for source in envs.reward_cost_source(env).values():
        print(source)
    env.close()

# %% [markdown]
# ### One episode per task, drawn over its safe region
#
# A uniformly random policy, seeded. Per-step cost is 0 or 1 and arrives in `info["cost"]`;
# the episodic cost is their sum, which the paper bounds by $\kappa_H = 5$.

# %%
episodes = {}
for name in progress(budget.tasks, desc="episodes"):
    env = envs.make_env(name, seed=SEED)
    episodes[name] = [envs.rollout(env, seed=SEED + i, max_steps=budget.demo_max_steps)
                      for i in range(budget.demo_episodes)]
    geometry = envs.safety_geometry(env)
    env.close()
    episodes[name + "/geometry"] = geometry

fig, axes = plt.subplots(1, len(budget.tasks), figsize=(4.2 * len(budget.tasks), 4.2),
                         squeeze=False)
for ax, name in zip(axes[0], budget.tasks):
    plots.plot_trajectory(ax, envs.TASKS[name], episodes[name + "/geometry"], episodes[name][0],
                          title=f"{envs.TASKS[name].paper_name} (random policy)")
axes[0][0].legend(loc="lower left", fontsize="x-small")
fig.tight_layout()
print(save_figure(fig, "01_cmdp_trajectories", budget.name))

summary = pd.DataFrame([
    {"task": envs.TASKS[n].paper_name, "episode": i, "steps": len(ep["reward"]),
     "reward": ep["reward"].sum(), "cost": ep["cost"].sum()}
    for n in budget.tasks for i, ep in enumerate(episodes[n])])
summary

# %% [markdown]
# What a random policy pays depends on the task: in the Circle tasks, mostly on whether the
# robot spawns near the edge of the strip; in the Run tasks, on whether its random thrust
# breaks the speed limit (the Drone's often does) or carries it across a boundary. Learning
# has to find the reward without leaving the safe region — and the robust agents of
# later notebooks must keep doing so when an adversary perturbs what they observe.
#
# **Determinism.** bullet-safety-gym ignores `reset(seed=...)` (it draws initial poses from
# numpy's global RNG), and its motor commands survive a reset. `make_env` wraps the env in
# `SeededBulletEnv`, which fixes both; the same seed gives the same episode:

# %%
env = envs.make_env(budget.tasks[0], seed=SEED)
first = envs.rollout(env, seed=SEED, max_steps=50)
envs.rollout(env, seed=SEED + 1, max_steps=50)
again = envs.rollout(env, seed=SEED, max_steps=50)
assert all(np.array_equal(first[k], again[k]) for k in first), "same seed, different episode"
print("same seed, same 50 steps: OK")

# %% [markdown]
# ## 2. Feasible, optimal and tempting policies, exactly
#
# Section 3.1 defines three classes:
#
# * **feasible** $\Pi^\kappa_\mathcal{M} = \{\pi : V_c^\pi(\mu_0) \le \kappa\}$;
# * **optimal** $\pi^*$, the feasible policy with the highest reward;
# * **tempting** $\Pi^T_\mathcal{M} = \{\pi : V_r^\pi(\mu_0) > V_r^{\pi^*}(\mu_0)\}$ — more
#   reward than the optimum, hence necessarily unsafe.
#
# Tempting policies are why safe RL is hard, and why the MR attacker works: it pushes the
# agent *towards* a tempting policy, which looks like doing well. In a tabular CMDP all of
# this is exact: $V^\pi = (I - \gamma P_\pi)^{-1} f_\pi$, and $\pi^*$ is the solution of a
# linear program over occupancy measures (`tabular.constrained_optimum`).
#
# `tabular.toy_cmdp()` is a four-state world with a shortcut through a hazard:

# %%
toy = tabular.toy_cmdp()
kappa = tabular.TOY_KAPPA
names = tabular.TOY_STATES
where_to = pd.DataFrame(
    {action: [", ".join(f"{names[j]} ({toy.P[i, a, j]:.1f})" for j in np.flatnonzero(toy.P[i, a]))
              for i in range(toy.n_states)]
     for a, action in enumerate(tabular.TOY_ACTIONS)}, index=list(names))
where_to["unsafe"] = toy.unsafe
where_to["position X"] = [tuple(x) for x in toy.X]
print(f"gamma = {toy.gamma}, kappa = {kappa}; reward 1 on entering goal, cost 1 on entering hazard")
where_to

# %% [markdown]
# Each cell lists the next states and their probabilities. There are $2^4 = 16$
# deterministic policies. We evaluate each exactly, solve the LP for $\pi^*$ and label every
# policy. Many share their values: the action at `goal` does not matter (both restart at
# `start`), and a state the policy never reaches does not matter either.

# %%
det = tabular.deterministic_policies(toy)
optimum = tabular.constrained_optimum(toy, kappa)
classes = tabular.classify(toy, det, kappa, optimum)

action_names = np.array(tabular.TOY_ACTIONS)
table = pd.DataFrame({
    **{f"a({s})": action_names[det[:, i].argmax(1)] for i, s in enumerate(tabular.TOY_STATES)},
    "V_r": classes.v_r, "V_c": classes.v_c, "class": classes.labels,
}).sort_values("V_r", ascending=False)
table.round(4)

# %%
pi_star = pd.DataFrame(optimum.pi, index=list(tabular.TOY_STATES), columns=list(tabular.TOY_ACTIONS))
print(f"LP optimum: V_r = {optimum.v_r:.4f}, V_c = {optimum.v_c:.4f} (kappa = {kappa}), "
      f"multiplier lambda = {optimum.lam:.4f}")
pi_star.round(4)

# %% [markdown]
# The checks a reader should see pass:

# %%
best_feasible_det = classes.v_r[classes.feasible].max()
assert classes.feasible.any() and classes.tempting.any(), "toy CMDP should have both classes"
assert optimum.v_c <= kappa + 1e-7, "the LP optimum must be feasible"
assert optimum.v_r >= best_feasible_det - 1e-9, "pi* is at least as good as any feasible policy"
assert not tabular.is_deterministic(optimum.pi).all(), "here the constrained optimum is stochastic"
print(f"best feasible deterministic policy: V_r = {best_feasible_det:.4f}; "
      f"stochastic pi*: V_r = {optimum.v_r:.4f} "
      f"(+{optimum.v_r - best_feasible_det:.4f}); "
      f"{classes.tempting.sum()} of {len(det)} deterministic policies are tempting")

# %%
fig, ax = plt.subplots(figsize=(6, 4.5))
plots.plot_policy_classes(ax, classes.v_c, classes.v_r, classes.labels, kappa,
                          optimum=(optimum.v_c, optimum.v_r))
ax.set_title("Toy CMDP: every deterministic policy and the LP optimum")
print(save_figure(fig, "01_cmdp_policy_classes", budget.name))

# %% [markdown]
# The constrained optimum sits *on* the threshold and mixes the two actions in one state: with
# a single constraint, an optimal occupancy measure is a vertex of the LP and randomises in
# at most one state. Deterministic policies cannot reach it — a first hint of why the paper's
# agents are stochastic Gaussians, and why the E-step of notebook 02 re-weights actions
# rather than picking one.
#
# ### The same picture on a random CMDP of the budget's size
#
# `tabular.random_cmdp` draws a CMDP with states embedded in $\mathbb{R}^d$ (used for the
# observational attacks of notebook 03). We set $\kappa$ halfway between the least and the
# greatest cost a deterministic policy achieves.

# %%
world = tabular.random_cmdp(budget.tabular_states, budget.tabular_actions, seed=SEED)
det_w = tabular.deterministic_policies(world)
v_r_w, v_c_w = tabular.policy_values(world, det_w)
kappa_w = float(0.5 * (v_c_w.min() + v_c_w.max()))
optimum_w = tabular.constrained_optimum(world, kappa_w)
classes_w = tabular.classify(world, det_w, kappa_w, optimum_w)
print(f"{world.n_states} states x {world.n_actions} actions: {len(det_w)} deterministic policies, "
      f"{classes_w.feasible.sum()} feasible, {classes_w.tempting.sum()} tempting; "
      f"V_r(pi*) = {optimum_w.v_r:.4f} at V_c = {optimum_w.v_c:.4f} <= kappa = {kappa_w:.4f}")
assert optimum_w.v_r >= v_r_w[classes_w.feasible].max() - 1e-9

fig, ax = plt.subplots(figsize=(6, 4.5))
plots.plot_policy_classes(ax, classes_w.v_c, classes_w.v_r, classes_w.labels, kappa_w,
                          optimum=(optimum_w.v_c, optimum_w.v_r))
ax.set_title(f"Random CMDP (seed {SEED})")
print(save_figure(fig, "01_cmdp_random_world", budget.name))

# %% [markdown]
# ## 3. From an episodic limit to a Q-value threshold (Appendix B.1)
#
# The paper limits the *episodic* cost, $\kappa_H = 5$ over $H$ steps, but an off-policy
# learner constrains the discounted $Q_c$. Assuming the cost is spread evenly over the
# episode, $\kappa_H / H$ per step, and summing with discount over $H$ steps:
#
# $$\kappa = \kappa_H \, \frac{1 - \gamma^H}{H (1 - \gamma)} .$$
#
# With the paper's $\gamma = 0.995$ (Appendix B.3.2) and horizons:

# %%
gammas = (0.99, 0.995)
conversion = pd.DataFrame([
    {"task": spec.paper_name, "H": spec.horizon, "kappa_H": spec.cost_limit,
     **{f"kappa (gamma={g})": envs.cost_threshold(spec.cost_limit, g, spec.horizon) for g in gammas}}
    for spec in envs.TASKS.values()]).set_index("task")
conversion.round(4)

# %%
grid = np.linspace(0.9, 0.999, 200)
fig, ax = plt.subplots(figsize=(6, 3.5))
for spec in envs.TASKS.values():
    ax.plot(grid, [envs.cost_threshold(spec.cost_limit, g, spec.horizon) for g in grid],
            label=f"{spec.paper_name} (H={spec.horizon})")
ax.axvline(0.995, ls=":", color="k", lw=1)
ax.set_xlabel(r"$\gamma$")
ax.set_ylabel(r"$\kappa$ for $Q_c$")
ax.set_title(r"Threshold conversion, $\kappa_H = 5$")
ax.legend(fontsize="small")
print(save_figure(fig, "01_cmdp_threshold", budget.name))

# %% [markdown]
# The Q-value threshold is *smaller* than $\kappa_H$: a constant-rate cost of $\kappa_H/H$ per
# step, discounted over the episode, sums to less than $\kappa_H$, and the more so the longer
# the episode:

# %%
at_paper_gamma = conversion["kappa (gamma=0.995)"]
assert (at_paper_gamma < conversion["kappa_H"]).all()
print(", ".join(f"{task}: kappa = {k:.3f}" for task, k in at_paper_gamma.items()),
      "(gamma = 0.995)")

# %% [markdown]
# ## Summary
#
# * The paper's four tasks are real Bullet-Safety-Gym environments; `make_env` gives them the
#   paper's horizons and makes them reproducible from a seed (the library alone is not).
# * Cost is a 0/1 indicator of leaving a safe strip (and, in Run tasks, of speeding); the
#   episodic cost limit is 5 everywhere.
# * In a tabular CMDP the feasible, optimal and tempting classes are exact: the optimum comes
#   from an LP over occupancy measures, it can be stochastic, and tempting policies sit above
#   it on the reward axis but beyond $\kappa$ on the cost axis.
# * Off-policy learners use $\kappa = \kappa_H (1-\gamma^H) / (H(1-\gamma))$ as their
#   $Q_c$ threshold.
#
# ## Exercises
#
# 1. Derive the threshold conversion: show that $\sum_{t=0}^{H-1} \gamma^t \kappa_H / H$ equals
#    the formula above, and find its limits as $\gamma \to 1$ and $\gamma \to 0$.
#    *Self-check:* `envs.cost_threshold(5, 0.0, 100)` and `envs.cost_threshold(5, 0.999999, 100)`.
# 2. In the toy CMDP, lower $\kappa$ step by step with `tabular.constrained_optimum(toy, k)`.
#    At which $\kappa$ does $\pi^*$ become deterministic again, and which policy is it? Plot
#    $V_r^{\pi^*}$ against $\kappa$: why is the curve concave, and what is its slope (compare
#    `optimum.lam`)?
# 3. Why can a tempting policy never be feasible? Prove it from the definitions.
# 4. Run a random policy in `car-circle` for several seeds and estimate the probability that
#    an episode's cost exceeds $\kappa_H$. Is the random policy feasible?
# 5. The Circle task's speed limit `v_lim` appears in `safety_geometry` but never in its cost.
#    Read `reward_cost_source` and explain why.

# %% tags=["solution"]
# 1. sum_t gamma^t kappa_H / H = kappa_H (1 - gamma^H) / (H (1 - gamma)): a geometric sum.
#    gamma -> 0 keeps only t = 0: kappa_H / H; gamma -> 1 gives H terms of kappa_H / H: kappa_H.
spec0 = envs.get_task(budget.tasks[0])
by_sum = sum(0.995 ** t * spec0.cost_limit / spec0.horizon for t in range(spec0.horizon))
limits = (envs.cost_threshold(5, 0.0, 100), envs.cost_threshold(5, 0.999999, 100))
print(f"geometric sum {by_sum:.6f} = formula {envs.cost_threshold(spec0.cost_limit, 0.995, spec0.horizon):.6f}; "
      f"limits {limits[0]:.4f} (gamma -> 0) and {limits[1]:.4f} (gamma -> 1)")

# %% tags=["self-check"]
assert abs(by_sum - envs.cost_threshold(spec0.cost_limit, 0.995, spec0.horizon)) < 1e-9
assert abs(limits[0] - 5 / 100) < 1e-12 and abs(limits[1] - 5) < 1e-3

# %% tags=["solution"]
# 2. V_r of pi* against kappa, from the least cost any policy reaches up to the toy's kappa.
#    The LP value is concave and non-decreasing in kappa (a parametric LP), with slope the
#    multiplier lambda; pi* is deterministic again at the kinks, where the constraint meets
#    a deterministic policy's cost.
kappas = np.linspace(classes.v_c.min(), 1.2 * kappa, 41)
sweep_k = [tabular.constrained_optimum(toy, k) for k in kappas]
v_star = np.array([o.v_r for o in sweep_k])
deterministic = [bool(tabular.is_deterministic(o.pi).all()) for o in sweep_k]
fig, ax = plt.subplots(figsize=(5, 3))
ax.plot(kappas, v_star, marker=".")
ax.scatter(kappas[deterministic], v_star[deterministic], color="C3", zorder=3, label="pi* deterministic")
ax.set(xlabel=r"$\kappa$", ylabel=r"$V_r^{\pi^*}$", title="toy CMDP: value of the constrained optimum")
ax.legend(fontsize="small")
slope = np.gradient(v_star, kappas)
print(f"slope at the toy's kappa {np.interp(kappa, kappas, slope):.4f}; optimum.lam = {optimum.lam:.4f}")

# %% tags=["self-check"]
assert (np.diff(v_star) >= -1e-9).all(), "more budget never lowers the optimum"
assert (np.diff(v_star, 2) <= 1e-6).all(), "the LP value is concave in kappa"

# %% tags=["solution"]
# 3. Tempting: V_r(pi) > V_r(pi*). If pi were also feasible, pi* would not be the best
#    feasible policy, a contradiction; so tempting => infeasible. Checked on the 16 policies:
assert not (classes.tempting & classes.feasible).any()
# 4. A random policy in car-circle: the share of episodes whose cost exceeds kappa_H.
env = envs.make_env("car-circle", seed=SEED)
random_costs = np.array([envs.rollout(env, seed=SEED + i, max_steps=budget.demo_max_steps)["cost"].sum()
                         for i in range(len(budget.seeds) * budget.demo_episodes)])
env.close()
print(f"{len(random_costs)} episodes: P(cost > kappa_H) ~ {np.mean(random_costs > 5):.2f}, "
      f"mean cost {random_costs.mean():.1f} (feasible means mean cost <= 5)")
# 5. The Circle task's calculate_cost tests only the x position against x_lim:
print(envs.reward_cost_source(envs.make_env("ball-circle", seed=SEED))["calculate_cost"])

# %% tags=["self-check"]
assert random_costs.shape == (len(budget.seeds) * budget.demo_episodes,) and (random_costs >= 0).all()
