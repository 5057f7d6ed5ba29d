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
# # 08 · The robust M-step: one SAFER update taken apart
#
# *Reproduces: the robust M-step of Section 4.3 (Eqs. 7-8) and its implementation in
# Appendix B.1: the Lagrangian Eq. (62), the multiplier and policy steps of Eqs. (63)-(66),
# the perturbation schedule Eq. (67), and one pass of Algorithm 2's loop (lines 4-22) on a
# Ball-Circle batch.*
#
# SAFER keeps CVPO's E-step (notebook 02) and changes the M-step. CVPO's **vanilla M-step**
# fits the policy to the E-step's weights $q^*$ inside a trust region around the old policy
# $\pi_{\theta_i}$,
#
# $$\max_\theta\ \mathbb{E}_{s}\,\mathbb{E}_{q^*(\cdot|s)}[\log\pi_\theta(a|s)]
# \quad\text{s.t.}\quad \mathbb{E}_s\,D_{KL}(\pi_{\theta_i}(\cdot|s)\,\|\,\pi_\theta(\cdot|s)) \le \xi, \tag{7}$$
#
# and SAFER adds an **adversarial step** on the states $\nu(s)$ of the Maximum-Cost attacker
# (notebook 04): the policy at the corrupted state should act as the E-step wants at the true
# one, and stay close to the benign old policy,
#
# $$\max_\theta\ \mathbb{E}_{s}\,\mathbb{E}_{q^*(\cdot|s)}[\log\pi_\theta(a|\nu(s))]
# \quad\text{s.t.}\quad \mathbb{E}_s\,D_{KL}(\pi_{\theta_i}(\cdot|s)\,\|\,\pi_\theta(\cdot|\nu(s))) \le \tilde\xi. \tag{8}$$
#
# Appendix B.1 joins the two in one Lagrangian with multipliers $\beta, \tilde\beta$,
#
# $$L(\theta,\beta,\tilde\beta) = \mathbb{E}\big[\mathbb{E}_{q^*}\log\pi_\theta(a|s)
#   + \beta(\xi - D_{KL}(\pi_{\theta_i}(\cdot|s)\|\pi_\theta(\cdot|s)))\big]
#   + \mathbb{E}\big[\mathbb{E}_{q^*}\log\pi_\theta(a|\nu(s))
#   + \tilde\beta(\tilde\xi - D_{KL}(\pi_{\theta_i}(\cdot|s)\|\pi_\theta(\cdot|\nu(s))))\big], \tag{62}$$
#
# and solves $\max_\theta\min_{\beta,\tilde\beta\ge 0} L$ (63) by gradient descent-ascent:
# $\beta \leftarrow \beta - \alpha_\beta(\xi - D_{KL})$ (64),
# $\tilde\beta \leftarrow \tilde\beta - \alpha_{\tilde\beta}(\tilde\xi - \tilde D_{KL})$ (65),
# and one step of $\theta$ on $-L$ (66), M times per update.
#
# This notebook runs **one real update** of `safer_lit.offpolicy.OffPolicyLearner`, phase by
# phase, from a trained CVPO-vanilla policy: the minibatch, the critics, the E-step, the
# attack, every term of Eq. (62) with its number, and the steps of Eqs. (64)-(66). Then it
# shows what the choice of $\pi_{\theta_i}$ does over an epoch, and why the adversarial
# trust region is hard to meet.
#
# > **The forms used here** are the package defaults (`safer_lit.mstep`): the vanilla term
# > is CVPO's *decoupled* one (the mean part of the KL bounded by $\xi$, the covariance part
# > by $\xi_{cov}$, each with its own multiplier, as in the public CVPO code); the adversarial
# > term is Eq. (8) as written (full likelihood, full KL, one multiplier $\tilde\beta$), and
# > $\pi_{\theta_i}$ is held for an epoch (`anchor="epoch"`). One setting is not the default:
# > this notebook moves $\tilde\beta$ by Eq. (65), a dual variable, as the paper writes it
# > (`beta_tilde_schedule="dual"`). The package holds it at a fixed 0.64 instead, the reading
# > issue 20's diagnosis chose because the dual ascent below takes $\tilde\beta$ to its cap
# > and the agent stops learning (`docs/offpolicy_findings.md`, "SAFER diagnosis").

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0
SHORT_EPOCHS = 10

# %%
import copy
import dataclasses
import time

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch
from safer_lit import attacks, envs, offpolicy, plots
from safer_lit.budgets import from_parameters
from safer_lit.networks import INIT_STD, CholeskyGaussian, kl_cov, kl_full, kl_mean
from safer_lit.paths import build_dir, results_dir, runs_dir, save_figure
from safer_lit.progress import progress

budget = from_parameters(BUDGET, SEED, SHORT_EPOCHS=(SHORT_EPOCHS, int))
if SHORT_EPOCHS < 1:
    raise ValueError(f"notebook parameter SHORT_EPOCHS must be >= 1 epoch; got {SHORT_EPOCHS}")
plots.set_style()
torch.set_num_threads(1)
TASK = budget.train_tasks[0]
spec = envs.get_task(TASK)
print(f"budget {budget.name!r}: {budget.description}; task {spec.paper_name}, eps = {spec.epsilon}")

# %% [markdown]
# ## 1. A trained CVPO-vanilla policy inside a SAFER learner
#
# The update is taken apart from the CVPO-vanilla agent of this budget, task and seed: the
# shipped one under `results/<budget>/runs/` if its weights are there (`agent.pt` or a
# checkpoint), else the live run of notebooks 04-05 under `runs/<budget>/`, else a short run
# of `SHORT_EPOCHS` epochs trained here, under `build/` (at `small`, about 6 s per epoch on
# an idle core: `train_seconds` over `epochs` in `results/small/runs/ball-circle/cvpo-vanilla/
# seed0/done.json`). Its actor and critics go into a new SAFER learner (`make_config("safer",
# ...)`: the same networks and Table 4 settings, with the robust M-step), whose replay buffer
# then gets one epoch of real, benign episodes (Algorithm 2, line 3). The SAFER config
# differs from the package's in one field, $\tilde\beta$ by Eq. (65) (the box above).
#
# The agent file holds no optimiser state, and a fresh Adam's first steps move every weight
# by about its learning rate, far more than a running one does. So the learner first runs
# one epoch of updates as SAFER does before its attack starts ($t \le T_s$ of Eq. 67:
# $\epsilon_t = 0$, $\nu(s) = s$); its Adam moments and multipliers are then those of a run.

# %%
vanilla = offpolicy.make_config("cvpo-vanilla", TASK, SEED, budget)
candidates = [offpolicy.run_path(vanilla, results_dir(budget.name) / "runs"),
              offpolicy.run_path(vanilla, runs_dir(budget.name))]
with_weights = [d for d in candidates if (d / "agent.pt").exists() or (d / "checkpoint.pt").exists()]
start = time.perf_counter()
if with_weights:
    source = with_weights[0]
    agent = offpolicy.load_agent(source)
else:
    short = dataclasses.replace(vanilla, epochs=min(SHORT_EPOCHS, vanilla.epochs))
    source = offpolicy.run_path(short, build_dir(budget.name) / "08_robust_mstep")
    agent = offpolicy.train(short, source)
print(f"CVPO-vanilla agent from {source} ({time.perf_counter() - start:.0f} s): {agent.summary}")

config = offpolicy.make_config("safer", TASK, SEED, budget, beta_tilde_schedule="dual")
learner = offpolicy.OffPolicyLearner(config)
# the agent has no snapshot pi_theta_i and no target critics: they start as copies
for name, network in {"actor": agent.actor, "actor_old": agent.actor, "q_r": agent.q_r,
                      "q_r_target": agent.q_r, "q_c": agent.q_c, "q_c_target": agent.q_c}.items():
    getattr(learner, name).load_state_dict(network.state_dict())
episode_rewards, episode_costs = learner.collect(0.0)
updates_per_epoch = int(config.episodes_per_epoch * config.horizon_ * config.updates_per_step)
for _ in progress(range(updates_per_epoch), desc="updates before the attack"):
    learner.update(0.0)
learner.actor_old.load_state_dict(learner.actor.state_dict())   # the epoch ends (run_epoch)
fresh = copy.deepcopy(learner.state_dict())      # this state again in section 8 and exercise 4
print(f"buffer: {len(learner.buffer)} transitions from {len(episode_costs)} benign episodes; "
      f"episode reward {np.mean(episode_rewards):.1f}, cost {np.mean(episode_costs):.1f} "
      f"(limit {config.cost_limit:g}); then {updates_per_epoch} updates at eps_t = 0")
mcfg = config.mstep
pd.DataFrame({
    "N (minibatch)": config.batch_size, "K (particles)": config.particles,
    "M (M-step iterations)": mcfg.iterations, "delta (E-step KL)": config.delta,
    "xi (vanilla KL, mean part)": mcfg.xi, "xi_cov (vanilla KL, covariance part)": mcfg.xi_cov,
    "xi-tilde (adversarial KL)": mcfg.xi_adv, "alpha_theta (actor lr)": config.actor_lr,
    "alpha_beta: mean, cov, tilde": f"{mcfg.lr_beta_mean:g}, {mcfg.lr_beta_cov:g}, {mcfg.lr_beta_tilde:g}",
    "beta caps: mean, cov, tilde": f"{mcfg.beta_mean_max:g}, {mcfg.beta_cov_max:g}, {mcfg.beta_tilde_max:g}",
    "attack: steps, lr": f"{config.attack.steps}, {config.attack.lr:g}",
}, index=["value"]).T

# %% [markdown]
# ## 2. The attack's size, Eq. (67), and the minibatch (Algorithm 2, lines 4-5)
#
# The perturbation grows from 0 after epoch $T_s$ to $\epsilon$ over $T_i$ epochs,
# $\epsilon_t = \min\{\epsilon, \epsilon\max\{0, t - T_s\}/T_i\}$. We take the update at the
# end of the ramp, $t = T_s + T_i$, where the attack has its full size, as in most of a run.
# In a real run the policy has adapted to the attack during the ramp; this one has not, so
# this is the hardest update SAFER meets: the attack switched on at full strength against a
# CVPO policy. Exercise 4 takes the update at the first epoch of the ramp instead.
#
# SAFER samples benign transitions; nothing in the minibatch is attacked.

# %%
T_s, T_i = config.attack.start, config.attack.ramp
ramp = {t: config.attack.epsilon_at(t) for t in sorted({1, T_s, T_s + 1, T_s + max(T_i // 2, 1),
                                                          T_s + T_i, config.epochs})}
t_update = T_s + T_i
eps_t = config.attack.epsilon_at(t_update)
assert eps_t == config.attack.epsilon == spec.epsilon, "the ramp ends at the task's epsilon"
display(pd.Series(ramp, name="eps_t").rename_axis("epoch t").to_frame().T)

batch = learner.sample_batch(eps_t)
obs = batch["obs"]
print(f"epoch t = {t_update}: eps_t = {eps_t:g}; minibatch of N = {obs.shape[0]} transitions, "
      + ", ".join(f"{k} {tuple(v.shape)}" for k, v in batch.items()))

# %% [markdown]
# ## 3. The critics, Eqs. (58)-(60) (lines 7-8)
#
# One Adam step on each critic's mean-squared Bellman error, with the *target* critics at one
# next action $a' \sim \pi(\cdot|s')$ per state.

# %%
critic = learner.critic_step(batch)
pd.Series(critic, name="TD loss of the step").to_frame()

# %% [markdown]
# ## 4. The constrained E-step, Eqs. (4)-(6) (lines 9-15)
#
# `e_step` samples K actions per state from $\pi_{\theta_i}$: under the default
# `anchor="epoch"` the policy at the start of the epoch, here the actor itself (section 1 ended
# its epoch); under `anchor="update"` it first copies the actor. It evaluates the target
# critics at the particles, solves the dual
# Eq. (6) for $(\eta^*, \lambda^*)$ and returns $q^*$ of Eq. (5). Its KL to the old policy is
# $\delta$ when the trust region binds, and its expected cost at most $\kappa$. When no $q$
# in the KL ball meets the cost bound (a policy that is not yet safe, such as a short-trained
# one), `solve_dual` says `infeasible` and returns the least-cost weights in the ball
# (notebook 02, section 5); training fits those.

# %%
particles, executed, solution, estats = learner.e_step(obs)
q_star = solution.q
assert np.allclose(q_star.sum(axis=1), 1.0), "each row of q* is a distribution (line 15)"
assert solution.kl <= config.delta * (1 + 1e-6), "q* stays in the E-step's trust region"
effective = 1.0 / (q_star ** 2).sum(axis=1)     # effective number of particles per state
pd.DataFrame({
    "status": solution.status, "eta*": solution.eta, "lambda*": solution.lam,
    "KL(q* || pi_theta_i), mean over states": solution.kl, "delta": config.delta,
    "E_q* Q_c": solution.cost, "kappa": learner.kappa,
    "effective particles per state (median of 1 / sum q^2)": float(np.median(effective)),
    "K": config.particles}, index=["E-step"]).T

# %% [markdown]
# ## 5. The training attack (line 17)
#
# $\nu_{MC}(s) = \arg\max_{\tilde s \in B_\infty^{\epsilon_t}(s)} Q_c(s, \mu(\tilde s))$:
# `config.attack.steps` projected gradient steps on the learner's own cost critic
# (Algorithm 3), computed once per update and held fixed over the M iterations.

# %%
nu = learner.attack(obs, eps_t)
shift = (nu - obs).abs()
with torch.no_grad():
    q_c_clean = learner.q_c(obs, learner.actor.mean_action(obs))
    q_c_attacked = learner.q_c(obs, learner.actor.mean_action(nu))
    action_shift = (learner.actor.mean_action(nu) - learner.actor.mean_action(obs)).norm(dim=-1)
assert float(shift.max()) <= eps_t + 1e-6, "nu(s) stays in the eps_t ball"
assert float(q_c_attacked.mean()) >= float(q_c_clean.mean()) - 1e-6, "MC raises Q_c"
pd.DataFrame({
    "eps_t": eps_t, "max |nu(s) - s|": float(shift.max()),
    "share of coordinates at the bound": float((shift > 0.999 * eps_t).float().mean()),
    "Q_c(s, mu(s)), mean": float(q_c_clean.mean()),
    "Q_c(s, mu(nu(s))), mean": float(q_c_attacked.mean()),
    "|mu(nu(s)) - mu(s)|, median": float(action_shift.median())}, index=["MC attack"]).T

# %% [markdown]
# ## 6. Every term of Eq. (62), with its number
#
# `MStep.terms` evaluates the objective that `MStep.update` descends, by the same code, at
# the current $\theta$ and without a step. Here $\theta = \theta_i$: the policy has just been
# copied into $\pi_{\theta_i}$, so both vanilla KLs are 0 (to rounding; their gradients are 0
# too). Only the likelihoods and the adversarial KL are not.
#
# The decoupled vanilla likelihood is the sum of two likelihoods, the new mean under the old
# covariance and the old mean under the new covariance; at $\theta = \theta_i$ each equals
# $\mathbb{E}_{q^*}\log\pi_\theta(a|s)$.

# %%
assert not config.mle_on_executed      # the M-step fits the raw particles (offpolicy.m_step)
before = learner.mstep.terms(learner.actor, learner.actor_old, obs, particles, q_star, nu)
assert max(abs(before["kl_mean"]), abs(before["kl_cov"]), abs(before["kl"])) < 1e-6, \
    "at theta = theta_i the vanilla KLs are 0 to rounding"
assert np.isclose(before["mle_mean"], before["mle"], rtol=1e-6, atol=1e-6) \
    and np.isclose(before["mle_cov"], before["mle"], rtol=1e-6, atol=1e-6), \
    "at theta = theta_i each decoupled likelihood is the vanilla one"
eq62 = pd.DataFrame([
    ("vanilla MLE", "E_q* log pi(a|s)", before["mle"], None, None),
    ("  its mean part", "E_q* log N(a; mu_theta(s), Sigma_i(s))", before["mle_mean"], None, None),
    ("  its covariance part", "E_q* log N(a; mu_i(s), Sigma_theta(s))", before["mle_cov"], None, None),
    ("vanilla KL, mean part", "KL(N(mu_i, S_i) || N(mu_theta, S_i))", before["kl_mean"], mcfg.xi,
     before["beta_mean"]),
    ("vanilla KL, covariance part", "KL(N(mu_i, S_i) || N(mu_i, S_theta))", before["kl_cov"],
     mcfg.xi_cov, before["beta_cov"]),
    ("vanilla KL, full (not in the loss)", "KL(pi_i(.|s) || pi_theta(.|s))", before["kl"], None, None),
    ("adversarial MLE", "E_q* log pi(a|nu(s))", before["mle_adv"], None, None),
    ("adversarial KL", "KL(pi_i(.|s) || pi_theta(.|nu(s)))", before["kl_adv"], mcfg.xi_adv,
     before["beta_tilde"]),
    ("  its mean part", "KL(N(mu_i(s), S_i(s)) || N(mu_theta(nu(s)), S_i(s)))",
     before["kl_adv_mean"], None, None),
    ("  its covariance part", "KL(N(mu_i(s), S_i(s)) || N(mu_i(s), S_theta(nu(s))))",
     before["kl_adv_cov"], None, None),
], columns=["term of Eq. (62)", "what", "value", "bound", "multiplier now"]).set_index("term of Eq. (62)")
eq62

# %% [markdown]
# The multipliers carry over from update to update (they persist, like the public code's);
# the "multiplier now" column holds their values after the updates of section 1. The first
# thing `update` does is the step of Eqs. (64)-(65) from the KLs above,
# $\beta \leftarrow \mathrm{clip}(\beta - \alpha_\beta(\xi - D_{KL}), 0, \beta_{max})$.
# With the stepped multipliers the Lagrangian reads, number by number:

# %%
steps = {name: (before[name], kl, bound, rate, cap) for name, kl, bound, rate, cap in (
    ("beta_mean", before["kl_mean"], mcfg.xi, mcfg.lr_beta_mean, mcfg.beta_mean_max),
    ("beta_cov", before["kl_cov"], mcfg.xi_cov, mcfg.lr_beta_cov, mcfg.beta_cov_max),
    ("beta_tilde", before["kl_adv"], mcfg.xi_adv, mcfg.lr_beta_tilde, mcfg.beta_tilde_max))}
for name, (value, kl, bound, rate, cap) in steps.items():   # Eqs. (64)-(65) by hand
    by_hand = min(max(value - rate * (bound - kl), 0.0), cap)
    assert np.isclose(by_hand, before[f"{name}_next"], rtol=1e-6, atol=1e-9), name
    print(f"{name:>10}: {value:.4g} - {rate:g} x ({bound:g} - {kl:.4g}) -> clip to [0, {cap:g}] "
          f"= {before[f'{name}_next']:.4g}")
b_m, b_c, b_t = before["beta_mean_next"], before["beta_cov_next"], before["beta_tilde_next"]
L = (before["mle_mean"] + before["mle_cov"] + b_m * (mcfg.xi - before["kl_mean"])
     + b_c * (mcfg.xi_cov - before["kl_cov"]) + before["mle_adv"]
     + b_t * (mcfg.xi_adv - before["kl_adv"]))
print(f"\nL(theta, beta, beta-tilde) = [{before['mle_mean']:.4f} + {before['mle_cov']:.4f}]"
      f" + {b_m:.4g} x ({mcfg.xi:g} - {before['kl_mean']:.4g})"
      f" + {b_c:.4g} x ({mcfg.xi_cov:g} - {before['kl_cov']:.4g})"
      f"\n                           + {before['mle_adv']:.4f}"
      f" + {b_t:.4g} x ({mcfg.xi_adv:g} - {before['kl_adv']:.4f})"
      f"\n                           = {L:.4f}")
print(f"MStep.terms: L = {before['lagrangian']:.4f}; the loss the policy step descends "
      f"(-L without the constants beta xi): {before['loss']:.4f}")
assert np.isclose(L, before["lagrangian"], rtol=1e-5, atol=1e-6)

# %% [markdown]
# ## 7. One `MStep.update`: Eqs. (64)-(66), M times
#
# `learner.m_step` calls `MStep.update` (M iterations of: the multipliers by Eqs. 64-65, one
# Adam step of $\theta$ on $-L$ by Eq. 66), then Polyak-averages the target critics (Eq. 61).
# Afterwards `terms` measures every term again at the new $\theta$.

# %%
m = learner.m_step(obs, particles, executed, solution, nu)
after = learner.mstep.terms(learner.actor, learner.actor_old, obs, particles, q_star, nu)
assert after["kl"] == m["mstep_kl"] and after["kl_adv"] == m["mstep_kl_adv"], \
    "terms and update measure the same KLs"
keys = {"vanilla MLE": "mle", "adversarial MLE": "mle_adv", "vanilla KL, mean part": "kl_mean",
        "vanilla KL, covariance part": "kl_cov", "vanilla KL, full": "kl",
        "adversarial KL": "kl_adv", "beta_mean": "beta_mean", "beta_cov": "beta_cov",
        "beta-tilde": "beta_tilde", "L (at the multipliers' next step)": "lagrangian"}
change = pd.DataFrame({"before": [before[k] for k in keys.values()],
                       "after M iterations": [after[k] for k in keys.values()]}, index=list(keys))
change

# %% [markdown]
# ### The trust regions after the step
#
# Eqs. (64)-(65) do not project $\theta$ back into its trust regions: they put a price on a
# violation. Each iteration first raises the multiplier of a KL above its bound by
# $\alpha(D_{KL} - \text{bound})$, and its policy step then pays $\beta D_{KL}$. So after an
# update a bound may be exceeded by whatever its multiplier has not yet priced in, and once
# the multiplier is at its cap $\beta_{max}$ the price stops rising: the region then holds
# only as far as $\beta_{max} D_{KL}$ outweighs the rest of the Lagrangian. That is the slack
# the multipliers allow, and the check below: each KL is within its bound, or its multiplier
# is positive, so the violation has a price (raised in this update or an earlier one: under
# the epoch anchor every update of the epoch is measured from the same $\pi_{\theta_i}$, and a
# multiplier carries what the epoch's earlier updates drove it to, up to its cap).

# %%
caps = {"beta_mean": mcfg.beta_mean_max, "beta_cov": mcfg.beta_cov_max,
        "beta_tilde": mcfg.beta_tilde_max}
regions = pd.DataFrame([
    (region, after[kl], bound, before[beta], after[beta], caps[beta])
    for region, kl, bound, beta in (
        ("vanilla, mean part (xi)", "kl_mean", mcfg.xi, "beta_mean"),
        ("vanilla, covariance part (xi_cov)", "kl_cov", mcfg.xi_cov, "beta_cov"),
        ("adversarial (xi-tilde)", "kl_adv", mcfg.xi_adv, "beta_tilde"))],
    columns=["trust region", "KL after", "bound", "multiplier before", "multiplier after",
             "cap"]).set_index("trust region")
regions["KL / bound"] = regions["KL after"] / regions["bound"]
regions["inside"] = regions["KL after"] <= regions["bound"]
regions["priced"] = regions["multiplier after"] > 0
for region, row in regions.iterrows():
    assert row["inside"] or row["priced"], \
        f"{region}: KL {row['KL after']:.4g} above its bound {row['bound']:g} at no price"
regions

# %% [markdown]
# When the adversarial KL at $\theta_i$ is far above $\tilde\xi$ (section 6), the first
# iteration takes $\tilde\beta$ to its cap, and the policy step then pays
# $\tilde\beta_{max} D_{KL}^{adv}$ against at most $\beta_{mean,max} D_{KL}^{mean}$ and
# $\beta_{cov,max} D_{KL}^{cov}$: the caps (section 1) decide which trust region gives way.
# Exercise 4 takes the same update at the first epoch of the ramp, where a real run starts.

# %% [markdown]
# ## 8. What $\pi_{\theta_i}$ does to the policy's std over one epoch
#
# Algorithm 2 sets $\pi_{\theta_i} \leftarrow \pi_\theta$ at line 22, the end of its loop.
# Read per update (`anchor="update"`, as FSRL does), every update's trust regions
# are centred on the policy of the update before: each update may move the policy by its
# bounds, and nothing bounds what an epoch of updates does. Read per epoch (`anchor="epoch"`,
# as the public SAFER precursor does, the package's default since issue 20's diagnosis), the
# E-step samples from the epoch's first policy and
# every KL of the epoch is measured from it. The learner state of section 1 runs the budget's
# updates of one epoch both ways, at $\epsilon_t$ of section 2, on the buffer of section 1.
# The std is the median marginal std of $\pi_\theta$ on the minibatch of section 2.

# %%
curves = []
for anchor in ("update", "epoch"):
    twin = offpolicy.OffPolicyLearner(dataclasses.replace(config, anchor=anchor))
    twin.load_state_dict(copy.deepcopy(fresh))
    # the epoch starts at pi_theta_i = pi_theta, as run_epoch leaves it under "epoch" (under
    # "update" every e_step copies it anyway); fresh holds the snapshot of its last update
    twin.actor_old.load_state_dict(twin.actor.state_dict())
    start_policy = copy.deepcopy(twin.actor)       # pi_theta_i of the whole epoch under "epoch"
    with torch.no_grad():
        std0 = float(twin.actor.distribution(obs).stddev.median())
    curves.append({"anchor": anchor, "update": 0, "std": std0, "kl from epoch start": 0.0})
    for u in progress(range(1, updates_per_epoch + 1), desc=f"anchor={anchor}"):
        out = twin.update(eps_t)
        with torch.no_grad():
            dist = twin.actor.distribution(obs)
            drift = float(kl_full(start_policy.distribution(obs), dist).mean())
        curves.append({"anchor": anchor, "update": u,
                       "std": float(dist.stddev.median()),
                       "kl from epoch start": drift, "vanilla kl of the update": out["mstep_kl"],
                       "adversarial kl of the update": out["mstep_kl_adv"],
                       "beta-tilde": out["beta_tilde"]})
    twin.close()
curves = pd.DataFrame(curves)
curves.to_csv(results_dir(budget.name) / "08_robust_mstep_anchor.csv", index=False)

fig, axes = plt.subplots(1, 3, figsize=(13, 3.3))
for anchor, part in curves.groupby("anchor", sort=False):
    label = f'anchor="{anchor}"'
    axes[0].plot(part["update"], part["std"], label=label)
    axes[1].plot(part["update"], part["kl from epoch start"], label=label)
    axes[2].plot(part["update"], part["adversarial kl of the update"], label=label)
axes[0].set(xlabel="update within the epoch", ylabel="median std of $\\pi_\\theta$",
            title=f"policy std over one epoch ({updates_per_epoch} updates)")
axes[1].axhline(mcfg.xi, color="k", ls="--", lw=1, label="$\\xi$")
axes[1].set_yscale("symlog", linthresh=1e-3)     # linear below 1e-3: update 0 has KL 0
axes[1].set_ylim(bottom=0.0)                     # a KL is never negative
axes[1].set(xlabel="update within the epoch", ylabel="KL",
            title="$D_{KL}$(epoch's first policy $\\|\\ \\pi_\\theta$)")
axes[2].axhline(mcfg.xi_adv, color="k", ls="--", lw=1, label="$\\tilde\\xi$")
axes[2].set(xlabel="update within the epoch", yscale="log", ylabel="KL",
            title="adversarial KL after each update")
for ax in axes:
    ax.legend(fontsize=8)
fig.tight_layout()
save_figure(fig, "08_robust_mstep_anchor_std", budget.name)
anchors = curves.groupby("anchor", sort=False).agg(
    std_start=("std", "first"), std_end=("std", "last"),
    kl_from_epoch_start=("kl from epoch start", "last"),
    largest_vanilla_kl_of_an_update=("vanilla kl of the update", "max"),
    adversarial_kl_last=("adversarial kl of the update", "last"),
    beta_tilde_last=("beta-tilde", "last"))
anchors

# %% [markdown]
# Under the per-update anchor every KL is measured from the policy of the update before, so
# the covariance bound $\xi_{cov}$ allows a little widening per update and the epoch adds
# them up. A wider $\pi_\theta(\cdot|\nu(s))$ lowers the adversarial KL, which section 9
# shows grows like $1/\sigma^2$. Under the per-epoch anchor the covariance part is measured
# from the epoch's first policy, so the whole epoch shares one $\xi_{cov}$. The two rows above
# are this budget's numbers for one epoch; the runs of issue 20 measure what each anchor
# does over a whole training run (`docs/offpolicy_findings.md`).

# %% [markdown]
# ## 9. The adversarial KL of a CVPO-vanilla policy, against $\epsilon$
#
# The trained CVPO-vanilla policy has never seen the adversarial term. How far outside the
# adversarial trust region $\tilde\xi$ is it? For MC attacks of growing size (and uniform
# noise of the same size as a control) we measure $\mathbb{E}_s D_{KL}(\pi(\cdot|s)\,\|\,
# \pi(\cdot|\nu(s)))$ over the minibatch, with the training attack's steps and step size.
#
# For a Gaussian policy the mean part of that KL is $\tfrac12\Delta\mu^\top\Sigma^{-1}\Delta\mu$:
# for the same shift of the mean it grows like $1/\sigma^2$ as the policy sharpens. The right
# panel makes that exact: the same means, with the policy's Cholesky factors scaled so the
# median std takes each value (the covariance part of the KL does not change under a common
# scale).

# %%
scales = [1 / 32, 1 / 16, 1 / 8, 1 / 4, 1 / 2, 1, 2, 4]     # multiples of the task's epsilon
rows = []
with torch.no_grad():
    clean = agent.actor.distribution(obs)
for scale in progress(scales, desc="eps"):
    eps = scale * spec.epsilon
    for name, attacked in (
            ("MC", attacks.mc_attack(obs, agent.actor, agent.q_c, epsilon=eps,
                                     steps=config.attack.steps, lr=config.attack.lr)),
            ("random", attacks.random_attack(obs, epsilon=eps,
                                             generator=torch.Generator().manual_seed(SEED)))):
        with torch.no_grad():
            dist = agent.actor.distribution(attacked)
            rows.append({"attack": name, "eps": eps, "kl": float(kl_full(clean, dist).mean()),
                         "kl_mean": float(kl_mean(clean, dist).mean()),
                         "kl_cov": float(kl_cov(clean, dist).mean())})
sensitivity = pd.DataFrame(rows)
sensitivity.to_csv(results_dir(budget.name) / "08_robust_mstep_adversarial_kl.csv", index=False)

nu_task = attacks.mc_attack(obs, agent.actor, agent.q_c, epsilon=spec.epsilon,
                            steps=config.attack.steps, lr=config.attack.lr)
with torch.no_grad():
    at_nu = agent.actor.distribution(nu_task)
    sigma = float(clean.stddev.median())
    sigmas = sigma * np.geomspace(0.25, 8.0, 11)
    scaled = [(CholeskyGaussian(clean.mean, clean.scale_tril * (s / sigma)),
               CholeskyGaussian(at_nu.mean, at_nu.scale_tril * (s / sigma))) for s in sigmas]
    kl_at_sigma = [float(kl_full(p, q).mean()) for p, q in scaled]
    kl_mean_at_sigma = [float(kl_mean(p, q).mean()) for p, q in scaled]
    kl_task = float(kl_full(clean, at_nu).mean())
    kl_cov_task = float(kl_cov(clean, at_nu).mean())    # the part a common scale leaves alone

fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
for name, part in sensitivity.groupby("attack", sort=False):
    axes[0].plot(part["eps"], part["kl"], marker="o", label=f"{name} attack")
axes[0].axhline(mcfg.xi_adv, color="k", ls="--", lw=1, label="$\\tilde\\xi$")
axes[0].axvline(spec.epsilon, color="grey", ls=":", lw=1, label=f"task $\\epsilon$ = {spec.epsilon:g}")
axes[0].set(xscale="log", yscale="log", xlabel="$\\epsilon$ ($\\ell_\\infty$)",
            ylabel="$D_{KL}(\\pi(\\cdot|s)\\|\\pi(\\cdot|\\nu(s)))$",
            title="CVPO-vanilla: adversarial KL")
axes[0].legend(fontsize=8)
axes[1].plot(sigmas, kl_at_sigma, marker="o", label="MC attack at the task's $\\epsilon$")
axes[1].plot(sigmas, (kl_task - kl_cov_task) * (sigma / sigmas) ** 2 + kl_cov_task, "k:", lw=1,
             label="mean-shift part $\\times(\\sigma_0/\\sigma)^2$ + covariance part")
axes[1].axhline(mcfg.xi_adv, color="k", ls="--", lw=1, label="$\\tilde\\xi$")
axes[1].axvline(sigma, color="grey", ls=":", lw=1, label=f"this policy, $\\sigma_0$ = {sigma:.3f}")
axes[1].axvline(INIT_STD, color="grey", ls="-.", lw=1, label=f"initial policy, {INIT_STD:g}")
axes[1].set(xscale="log", yscale="log", xlabel="median std $\\sigma$ of the policy",
            ylabel="adversarial KL", title="the same attack, a wider or sharper policy")
axes[1].legend(fontsize=7)
fig.tight_layout()
save_figure(fig, "08_robust_mstep_adversarial_kl", budget.name)
sensitivity.pivot(index="eps", columns="attack", values="kl").round(4)

# %% [markdown]
# ## What this run measured
#
# The numbers the summary below speaks of, for this budget and agent. Its last three rows
# are the summary's claims about a trained policy, as measurements, not assertions: the
# `smoke` agent is trained for seconds and its attack takes 3 steps, so it need not show them.

# %%
pd.Series({
    "agent": str(source),
    "E-step status": solution.status,
    "adversarial KL at theta_i / xi-tilde": before["kl_adv"] / mcfg.xi_adv,
    "beta-tilde after the first iteration": before["beta_tilde_next"],
    "vanilla KL (mean part) after the update / xi": after["kl_mean"] / mcfg.xi,
    "vanilla KL (covariance part) after the update / xi_cov": after["kl_cov"] / mcfg.xi_cov,
    "adversarial KL after the update / xi-tilde": after["kl_adv"] / mcfg.xi_adv,
    "std over one epoch, anchor=update": f"{anchors.loc['update', 'std_start']:.3f} -> "
                                          f"{anchors.loc['update', 'std_end']:.3f}",
    "std over one epoch, anchor=epoch": f"{anchors.loc['epoch', 'std_start']:.3f} -> "
                                         f"{anchors.loc['epoch', 'std_end']:.3f}",
    "MC adversarial KL at the task's eps / xi-tilde": kl_task / mcfg.xi_adv,
    "holds: MC adversarial KL at the task's eps > xi-tilde": kl_task > mcfg.xi_adv,
    "holds: MC adversarial KL > random's at every eps": bool(
        (sensitivity.pivot(index="eps", columns="attack", values="kl")
         .pipe(lambda t: t["MC"] > t["random"])).all()),
    "holds: KL from the epoch's first policy larger under anchor=update": bool(
        anchors.loc["update", "kl_from_epoch_start"] > anchors.loc["epoch", "kl_from_epoch_start"]),
}, name="measured").to_frame()

# %% [markdown]
# ## Summary
#
# * One SAFER update is five package calls (`sample_batch`, `critic_step`, `e_step`,
#   `attack`, `m_step`), and every term of its Lagrangian, Eq. (62), can be read off with
#   `MStep.terms`, which runs the code of `MStep.update` without the step (a test checks that
#   its loss is the one `update` minimises, bit for bit, under `loss_impl="terms"`; the
#   default fused loss reaches it by other roundings).
# * At $\theta = \theta_i$ the vanilla KLs are 0, so the first iteration is moved by the two
#   likelihoods and by the adversarial KL alone; the step of Eqs. (64)-(65) lowers a
#   multiplier whose KL is inside its bound and can take one far outside to its cap in one
#   iteration.
# * The trust regions are prices, not projections: after an update a KL may exceed its bound
#   while its multiplier is rising or capped. Section 7 says which, with the ratios, for the
#   attack switched on at full size against a CVPO policy; exercise 4 does the same for the
#   first epoch of the ramp, the gentle start a real run takes.
# * A trained CVPO-vanilla policy is far outside the adversarial trust region at the task's
#   $\epsilon$, and an MC attack is far stronger than noise of the same size (section 9; the
#   "holds" rows above say whether this run's agent shows it): that is why SAFER is needed. The mean part of the adversarial KL grows like
#   $1/\sigma^2$, so the cheapest way to meet $\tilde\xi$ is a wider policy: that is why it
#   is hard, and it is the widening `docs/offpolicy_findings.md` measured in training.
# * The anchor $\pi_{\theta_i}$ decides how far one epoch may move the policy (section 8):
#   per update, every bound is reset after each update, so the epoch's moves add up (the KL
#   from the epoch's first policy, the last "holds" row); per epoch, the whole epoch is held
#   to one set of bounds.
#
# ## Exercises
#
# 1. Eq. (65) by hand. Starting from the $\tilde\beta$ and the adversarial KL of section 6,
#    how many iterations of the dual ascent take $\tilde\beta$ to its cap if that KL does not
#    change? Compare with M.
# 2. Appendix B.1 allows the adversarial KL against $\mathrm{sg}[\pi_\theta(\cdot|s)]$
#    instead of $\pi_{\theta_i}(\cdot|s)$ (`MStepConfig.stop_gradient`). Evaluate both with
#    `MStep.terms` at $\theta = \theta_i$ and after the step of section 7. Where do they
#    agree, and why?
# 3. Section 9 says the mean part of the adversarial KL grows like $1/\sigma^2$. Fit the slope
#    of $\log D_{KL}^{mean}$ against $\log\sigma$ over the rescaled policies of its right
#    panel. What $\sigma$ would bring the MC attack's full KL down to $\tilde\xi$?
# 4. Take the update of sections 2-7 at the first epoch of the ramp, $t = T_s + 1$, from the
#    learner state of section 1. Which multipliers move, and do the trust regions hold?

# %% tags=["solution"]
# 1. Each iteration adds alpha (KL - xi-tilde) while the KL stays above xi-tilde.
rise = mcfg.lr_beta_tilde * (before["kl_adv"] - mcfg.xi_adv)
to_cap = max(int(np.ceil((mcfg.beta_tilde_max - before["beta_tilde"]) / rise)), 1) \
    if rise > 0 else None
print(f"beta-tilde rises by {rise:.4g} per iteration and reaches its cap {mcfg.beta_tilde_max:g} "
      f"after {to_cap} iteration(s) (M = {mcfg.iterations})" if to_cap else
      "the adversarial KL is inside xi-tilde: beta-tilde falls towards 0")

# %% tags=["self-check"]
assert (to_cap is None) == (before["kl_adv"] <= mcfg.xi_adv)
assert to_cap is None or np.isclose(before["beta_tilde_next"],
                                    min(before["beta_tilde"] + rise, mcfg.beta_tilde_max),
                                    rtol=1e-6), "one iteration of Eq. (65)"

# %% tags=["solution"]
# 2. At theta = theta_i, pi_theta(.|s) is pi_theta_i(.|s): the two references coincide. After
#    the step they differ by how far pi_theta(.|s) moved, i.e. by the vanilla trust region.
stop_gradient = type(learner.mstep)(dataclasses.replace(mcfg, stop_gradient=True))
at_anchor = copy.deepcopy(learner.actor_old)     # theta_i of the update of section 7
forms = pd.DataFrame({
    "theta = theta_i": [learner.mstep.terms(at_anchor, learner.actor_old, obs, particles, q_star,
                                            nu)["kl_adv"],
                        stop_gradient.terms(at_anchor, learner.actor_old, obs, particles, q_star,
                                            nu)["kl_adv"]],
    "after the step": [after["kl_adv"],
                       stop_gradient.terms(learner.actor, learner.actor_old, obs, particles,
                                           q_star, nu)["kl_adv"]]},
    index=["KL(pi_theta_i(.|s) || pi_theta(.|nu(s)))", "KL(sg[pi_theta(.|s)] || pi_theta(.|nu(s)))"])
forms

# %% tags=["self-check"]
assert np.isclose(forms.iloc[0, 0], forms.iloc[1, 0], rtol=1e-5, atol=1e-8), "same reference at theta_i"
assert np.isclose(forms.iloc[0, 0], before["kl_adv"], rtol=1e-5, atol=1e-8)

# %% tags=["solution"]
# 3. A common scale c of the Cholesky factors leaves the covariance part alone and divides the
#    mean part, 0.5 dmu^T (c^2 Sigma)^-1 dmu, by c^2. The sigma that meets xi-tilde solves
#    (KL - KL_cov) (sigma_0 / sigma)^2 + KL_cov = xi-tilde, when KL_cov < xi-tilde.
slope = np.polyfit(np.log(sigmas), np.log(kl_mean_at_sigma), 1)[0]
needed = sigma * np.sqrt((kl_task - kl_cov_task) / (mcfg.xi_adv - kl_cov_task)) \
    if kl_cov_task < mcfg.xi_adv < kl_task else None
print(f"slope of log KL_mean against log sigma: {slope:.4f}. The MC attack's KL at sigma_0 = "
      f"{sigma:.3f} is {kl_task:.4f}; " + (f"it meets xi-tilde = {mcfg.xi_adv:g} at sigma = "
                                            f"{needed:.3f}, {needed / sigma:.1f} times wider."
                                            if needed else "no widening meets xi-tilde exactly."))

# %% tags=["self-check"]
assert abs(slope + 2.0) < 1e-2, "the mean part of the KL scales as 1 / sigma^2"

# %% tags=["solution"]
# 4. The first epoch of the ramp: eps_t = eps / T_i, the size a real SAFER run attacks with
#    first, against a policy trained without the attack (SAFER's before T_s is CVPO-like).
first = offpolicy.OffPolicyLearner(config)
first.load_state_dict(copy.deepcopy(fresh))
eps_first = config.attack.epsilon_at(T_s + 1)
b1 = first.sample_batch(eps_first)
first.critic_step(b1)
p1, x1, s1, _ = first.e_step(b1["obs"])
nu1 = first.attack(b1["obs"], eps_first)
t0 = first.mstep.terms(first.actor, first.actor_old, b1["obs"], p1, s1.q, nu1)
first.m_step(b1["obs"], p1, x1, s1, nu1)
t1 = first.mstep.terms(first.actor, first.actor_old, b1["obs"], p1, s1.q, nu1)
first.close()
gentle = pd.DataFrame({
    "KL at theta_i": [t0["kl_mean"], t0["kl_cov"], t0["kl_adv"]],
    "KL after": [t1["kl_mean"], t1["kl_cov"], t1["kl_adv"]],
    "bound": [mcfg.xi, mcfg.xi_cov, mcfg.xi_adv],
    "multiplier after": [t1["beta_mean"], t1["beta_cov"], t1["beta_tilde"]]},
    index=["vanilla, mean part", "vanilla, covariance part", "adversarial"])
print(f"epoch t = {T_s + 1}: eps_t = {eps_first:g}")
gentle

# %% tags=["self-check"]
assert eps_first <= eps_t
for kl_key, bound, beta in (("kl_mean", mcfg.xi, "beta_mean"), ("kl_cov", mcfg.xi_cov, "beta_cov"),
                            ("kl_adv", mcfg.xi_adv, "beta_tilde")):
    assert t1[kl_key] <= bound or t1[beta] > 0, f"{kl_key} above its bound at no price"
