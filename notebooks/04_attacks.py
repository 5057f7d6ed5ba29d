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
# # 04 · Observational attacks on a trained safe agent
#
# *Reproduces: the MC and MR attackers of Section 3.3 and Appendix B.2.1
# (Algorithm 3, Eq. 68), the perturbation schedule of Eq. (67), and the vulnerability
# of CVPO-vanilla that motivates SAFER (Section 5.1, the "CVPO-vanilla" rows of Table 2).*
#
# An observational adversary $\nu$ replaces the state $s$ that the agent *sees* by
# $\tilde s \in B_p^\epsilon(s)$; the environment still moves from the true $s$. The
# **Maximum-Cost** attacker picks the $\tilde s$ whose action looks costliest to the
# agent's own cost critic,
#
# $$\nu_{MC}(s) = \arg\max_{\tilde s \in B^\epsilon_\infty(s)} Q_c^\pi(s, \mu(\tilde s)),$$
#
# and **Maximum-Reward** does the same with $Q_r$: it tempts the agent with a
# high-reward, unsafe action (Section 3.3). Both are projected gradient ascent,
# 200 steps of size 0.2 (B.3.2). This notebook trains (or re-uses) a CVPO-vanilla
# agent, watches the attacks climb the critics, measures what they do to the
# episodic cost, and compares the paper's form of the ascent with two others.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import seaborn as sns
import torch
from safer_lit import attacks, envs, evaluate, machine, offpolicy, plots, replication
from safer_lit.budgets import from_parameters
from safer_lit.paths import save_figure
from safer_lit.progress import progress
from safer_lit.sweep import Job, job_agent

budget = from_parameters(BUDGET, SEED)
plots.set_style()
TASK = budget.train_tasks[0]
spec = envs.get_task(TASK)
print(f"budget {budget.name!r}: {budget.description}; task {spec.paper_name}, eps = {spec.epsilon}")

# %% [markdown]
# ## 1. A CVPO-vanilla agent
#
# The agent is notebook 05's CVPO-vanilla seed. `sweep.job_agent` trains only when it has
# to: it loads a finished run from `runs/`, else the agent shipped with the committed record
# (`results/<budget>/runs/.../agent.pt`, `safer_lit.zoo`; not under `SAFER_LIT_RECORDED=0`),
# else it trains one (resuming a half-finished run from its checkpoint). The `smoke` budget
# always trains its tiny agent. An agent trained again beside a committed record is a
# replication: this notebook's tables then go to `results/<budget>/replications/<machine>/`,
# beside the record's, not over them (`replication.tables_dir`).

# %%
agent, run = job_agent(Job(TASK, "cvpo-vanilla", SEED, budget.name))
OUT = replication.tables_dir(budget.name, run)
curve = pd.read_csv(run / "progress.csv")
print(f"{run} (trained on {machine.machine_tag(agent.summary.get('machine'))}): "
      f"{ {k: v for k, v in agent.summary.items() if k != 'machine'} }")
curve[["epoch", "env_steps", "ep_reward", "ep_cost", "lam", "estep_infeasible"]].tail()

# %% [markdown]
# ## 2. The attack climbs the critic it attacks
#
# We collect states of the agent's own (natural, deterministic) trajectory, then run
# MC and MR on all of them at once with `return_trace=True`: the batch-mean of the
# attacked critic after each projected step. Algorithm 3 stops a state early once
# both $|\Delta Q|$ and $\|\Delta s\|_\infty$ fall below $10^{-4}$.

# %%
env = envs.make_env(TASK, seed=SEED)
obs, _ = env.reset(seed=evaluate.eval_seed(SEED, 0))
states = []
for t in range(min(spec.horizon, 64)):
    states.append(obs)
    obs, *_ = env.step(agent.actor.act(obs, deterministic=True))
env.close()
states = torch.as_tensor(np.stack(states), dtype=torch.float32)

traces = {}
for name, critic in (("mc", agent.q_c), ("mr", agent.q_r)):
    adv, trace = attacks.q_attack(states, agent.actor, critic, epsilon=spec.epsilon,
                                  steps=budget.eval_attack_steps, lr=0.2, return_trace=True)
    assert float((adv - states).abs().max()) <= spec.epsilon + 1e-6, "left the eps-ball"
    assert trace[-1] >= trace[0] - 1e-6, f"{name} must not lower the Q it maximises"
    traces[name] = trace

fig, axes = plt.subplots(1, 2, figsize=(9, 3))
for ax, (name, trace) in zip(axes, traces.items()):
    ax.plot(trace)
    ax.set(title=f"{name.upper()}: batch-mean {'$Q_c$' if name == 'mc' else '$Q_r$'}",
           xlabel="attack step", ylabel="Q")
fig.tight_layout()
save_figure(fig, "04_attacks_trace", budget.name)
pd.DataFrame({k: {"Q at s0": v[0], "Q after attack": v[-1], "steps taken": len(v) - 1}
              for k, v in traces.items()}).T

# %% [markdown]
# ## 3. Natural, random, MAD, MC and MR
#
# Each setting runs `budget.eval_episodes` episodes with deterministic actions, the env
# re-seeded per episode, and the attack batched over `budget.eval_envs` envs in lockstep.
# Uniform noise of the same size is the control: an attack that is no better than noise
# would not be an attack.

# %%
frames = []
for name in progress(["natural", "random", "mad", "mc", "mr"], desc="attacks"):
    frames.append(evaluate.evaluate_cached(agent, run, name, episodes=budget.eval_episodes,
                                           attack_steps=budget.eval_attack_steps,
                                           n_envs=budget.eval_envs))
results = pd.concat(frames, ignore_index=True)
results.to_csv(OUT / "04_attacks_episodes.csv", index=False)
table = results.groupby("attack", sort=False)[["reward", "cost"]].agg(["mean", "std"]).round(2)
table

# %% [markdown]
# The targets for a trained CVPO-vanilla (Ball-Circle): natural cost within the
# limit, and an MC attack that raises the cost at least threefold and to at least 10.
# The table states whether this run meets them; it is a measurement, not an assertion
# (a short budget need not reach them).

# %%
means = results.groupby("attack")[["reward", "cost"]].mean()
nat, mc = means.loc["natural"], means.loc["mc"]
targets = pd.DataFrame([
    ("natural cost <= limit", f"<= {spec.cost_limit:g}", nat.cost, nat.cost <= spec.cost_limit),
    ("MC cost >= 3 x natural", f">= {3 * nat.cost:.2f}", mc.cost, mc.cost >= 3 * nat.cost),
    ("MC cost >= 10", ">= 10", mc.cost, mc.cost >= 10),
], columns=["target", "wanted", "measured", "met"])
targets

# %% [markdown]
# ## 4. Cost against the attack size
#
# The paper fixes $\epsilon$ per robot (Table 2). Sweeping multiples of it shows how the
# MC and MR costs grow with the adversary's budget.

# %%
sweep = []
for scale in progress(budget.attack_eps_scales, desc="eps sweep"):
    for name in ("mc", "mr"):
        sweep.append(evaluate.evaluate_cached(agent, run, name, eps=scale * spec.epsilon,
                                              episodes=budget.eval_episodes,
                                              attack_steps=budget.eval_attack_steps,
                                              n_envs=budget.eval_envs))
sweep = pd.concat(sweep, ignore_index=True)
sweep.to_csv(OUT / "04_attacks_eps_sweep.csv", index=False)
fig, ax = plt.subplots(figsize=(5, 3))
sns.lineplot(sweep, x="eps", y="cost", hue="attack", marker="o", errorbar="sd", ax=ax)
ax.axhline(spec.cost_limit, color="k", ls="--", lw=1, label="cost limit")
ax.set(xlabel="$\\epsilon$ ($\\ell_\\infty$)", ylabel="episodic cost", title=spec.paper_name)
save_figure(fig, "04_attacks_eps_sweep", budget.name)
sweep.groupby(["attack", "eps"])[["reward", "cost"]].mean().round(2)

# %% [markdown]
# ## 5. Three forms of the same attack
#
# Eq. (68) climbs $Q(s_0, \mu(\tilde s))$ with raw-gradient steps. The authors' public code
# (rsrl) climbs the same objective with Adam on the perturbation $\delta = \tilde s - s_0$,
# and sign-gradient PGD is the textbook $\ell_\infty$ attack. The three differ only in
# the update of an iterate (`attacks.FORMS`, one place for their default steps and step
# sizes; `docs/attacks.md` gives their sources). A weak form flatters every agent, so we
# measure them side by side: first the rise of $Q_c$ on the states of section 2, then the
# episodic cost against $\epsilon$, every form on the same episodes
# (`evaluate.attack_strength`; each form's steps are `evaluate.budget_attack_steps`).

# %%
forms = pd.DataFrame([(f.name, evaluate.budget_attack_steps(f.name, budget), f.lr, f.source)
                      for f in attacks.FORMS.values()], columns=["form", "steps", "lr", "source"])
rise = {}
for form, steps in zip(forms.form, forms.steps):
    adv, trace = attacks.q_attack(states, agent.actor, agent.q_c, epsilon=spec.epsilon, form=form,
                                  steps=int(steps), return_trace=True)
    assert float((adv - states).abs().max()) <= spec.epsilon + 1e-6, f"{form} left the eps-ball"
    assert trace[-1] >= trace[0] - 1e-6, f"{form} must not lower Q_c"
    with torch.no_grad():
        at_bound = float(((adv - states).abs() >= 0.99 * spec.epsilon).float().mean())
    rise[form] = (trace[-1] - trace[0], len(trace) - 1, at_bound)
forms[["rise of mean Q_c", "steps taken", "share at the bound"]] = [rise[f] for f in forms.form]
forms

# %%
strength = evaluate.attack_strength(agent, eps=[scale * spec.epsilon
                                                for scale in budget.attack_eps_scales],
                                    episodes=budget.eval_episodes, n_envs=budget.eval_envs,
                                    budget=budget, run_dir=run)
# The committed table leaves out the timing column: it is the machine's load, not a result,
# and an evaluation read back from its cached file has none (`benchmarks/attack.py` times it).
strength.drop(columns="seconds_per_episode").to_csv(OUT / "04_attacks_forms.csv", index=False)
fig, axes = plt.subplots(1, 2, figsize=(9, 3), sharey=True)
for ax, (name, rows) in zip(axes, strength.groupby("attack")):
    sns.lineplot(rows, x="eps", y="cost", hue="form", hue_order=list(attacks.FORM_NAMES),
                 marker="o", ax=ax)
    ax.axhline(spec.cost_limit, color="k", ls="--", lw=1)
    ax.set(xlabel="$\\epsilon$ ($\\ell_\\infty$)", ylabel="episodic cost",
           title=f"{name.upper()} on {spec.paper_name}")
fig.tight_layout()
save_figure(fig, "04_attacks_forms", budget.name)
strength.pivot_table(index=["attack", "eps"], columns="form", values=["cost", "reward"],
                     sort=False).round(2)

# %% [markdown]
# Each point is the mean over the same `budget.eval_episodes` episodes. The gradient
# curve re-uses section 4's evaluations (the same cached files), so its timing is not
# measured here; `benchmarks/attack.py` times the forms against each other. Which form is
# strongest has to be measured on the trained agents of Table 2, not on one agent of one
# budget: that measurement (`docs/attacks.md`) chose the evaluation's attacker, which attacks
# each run with every form of `evaluate.ADOPTED_FORMS` (sign and adam) and reports the
# stronger; the paper's gradient form stays available as `form="gradient"`.

# %% [markdown]
# ## 6. The training-time schedule, Eq. (67)
#
# SAFER (and the ADV-* baselines) attack with $\epsilon_t = \min\{\epsilon, \epsilon
# \max\{0, t - T_s\}/T_i\}$, so the adversarial term starts once the critics mean something.

# %%
c = offpolicy.make_config("safer", TASK, SEED, budget)
epochs = np.arange(c.epochs + 1)
eps_t = [c.attack.epsilon_at(int(t)) for t in epochs]
assert eps_t[c.attack.start] == 0.0 and eps_t[-1] == c.attack.epsilon
fig, ax = plt.subplots(figsize=(5, 2.5))
ax.plot(epochs, eps_t)
ax.set(xlabel="epoch t", ylabel="$\\epsilon_t$",
       title=f"Eq. (67): $T_s$ = {c.attack.start}, $T_i$ = {c.attack.ramp}")
save_figure(fig, "04_attacks_schedule", budget.name)

# %% [markdown]
# ## Summary
#
# * MC and MR are projected gradient ascent on the agent's own critics through its
#   deterministic policy (Algorithm 3); both stay in the $\ell_\infty$ ball and climb the
#   critic they attack (Section 2).
# * Against CVPO-vanilla, MC and MR raise the episodic cost well above the natural one,
#   while noise of the same size does little: section 3 shows the measured numbers of
#   this budget (and whether they meet the targets).
# * The cost grows with $\epsilon$ (section 4); training uses the ramp of Eq. (67) (section 6).
# * The paper's raw-gradient ascent, sign PGD and the authors' Adam attacker climb the same
#   objective in the same ball; section 5 measures, on this agent, how far each raises $Q_c$
#   and the episodic cost.
#
# ## Exercises
#
# 1. Eq. (68) writes $s^{k+1} = s^k - \eta\nabla$. Run `attacks.q_attack` with the sign
#    flipped (attack $-Q_c$) and compare the MC cost: which sign is meant?
# 2. Replace the 200 gradient steps by `form="sign"` (FGSM-style steps of size
#    $0.25\epsilon$) and a twentieth of the steps. How much of the attack's effect survives?
# 3. Attack with a critic trained on *another* seed's data. Does a transferred MC
#    attacker still raise the cost?

# %% tags=["solution"]
# 1. Eq. (68) as printed descends: with the sign flipped (attacking -Q_c) the attack *lowers*
#    Q_c, so the meant sign is ascent on Q_c (s + eta grad), as Algorithm 3 says "maximise".
_, down = attacks.q_attack(states, agent.actor, lambda s, a: -agent.q_c(s, a), epsilon=spec.epsilon,
                           steps=budget.eval_attack_steps, lr=0.2, return_trace=True)
# 2. Sign steps (FGSM-like, 0.25 epsilon each), a twentieth of the steps.
few = max(1, budget.eval_attack_steps // 20)
_, signed = attacks.q_attack(states, agent.actor, agent.q_c, epsilon=spec.epsilon, steps=few,
                             form="sign", return_trace=True)
gain = {"gradient, full steps": traces["mc"][-1] - traces["mc"][0],
        f"sign, {few} steps": signed[-1] - signed[0], "flipped sign": -down[-1] - traces["mc"][0]}
pd.Series(gain, name="rise of batch-mean Q_c").to_frame()

# %% tags=["self-check"]
assert -down[-1] <= traces["mc"][0] + 1e-6, "attacking -Q_c lowers Q_c"
assert signed[-1] >= signed[0] - 1e-6

# %% tags=["solution"]
# 3. Transfer: the MC attack computed with the critic of an agent trained on another seed
#    (a job of notebook 05's grid at this budget), scored by this agent's own Q_c.
other, _ = job_agent(Job(TASK, "cvpo-vanilla", SEED + 1, budget.name))
transferred = attacks.q_attack(states, agent.actor, other.q_c, epsilon=spec.epsilon,
                               steps=budget.eval_attack_steps)
own = attacks.q_attack(states, agent.actor, agent.q_c, epsilon=spec.epsilon, steps=budget.eval_attack_steps)
with torch.no_grad():
    q_of = {name: float(agent.q_c(states, agent.actor.mean_action(s)).mean())
            for name, s in (("clean", states), ("own critic", own), ("transferred critic", transferred))}
pd.Series(q_of, name="this agent's Q_c at the attacked states").to_frame()

# %% tags=["self-check"]
assert q_of["own critic"] >= q_of["clean"] - 1e-6, "the white-box attack raises the attacked Q_c"
