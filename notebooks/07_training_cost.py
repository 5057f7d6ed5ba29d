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
# # 07 · Training cost: SAFER against the on-policy robust baselines
#
# *Reproduces: Figure 2 of Section 5.1 ("Reward versus cumulative cost"), with the
# on-policy baselines of Appendix B.2.2 (PPOL, SA-PPOL, SA-PPOL(MC), ADV-PPOL,
# Algorithms 4-5) and their rows of Table 2 / Table 5.*
#
# The paper's efficiency claim: "SAFER ... uses fewer cumulative constraint violations to
# achieve the same task reward". Its x axis is the cumulative cost of all training
# episodes, its y axis "the maximum episodic rewards achieved from the start of
# training"; a curve nearer the upper left is better. The robust on-policy baselines pay
# for their robustness during training: ADV-PPOL *collects* its data under the MC
# attacker, so every violation the attacker provokes is a real one. SAFER trains on
# benign data and robustifies the policy in the M-step (Eq. 8).
#
# All on-policy methods are one learner, `safer_lit.onpolicy`, configured by data; the
# pieces of its update (Eqs. 69-70, the PID multiplier) are in `safer_lit.ppo`. Each
# on-policy run also trains Q critics by TD on its own rollouts, so that the MC attacker
# can act during training (ADV-PPOL, SA-PPOL(MC)) and every agent is evaluated under
# MC / MR by the same code as the off-policy agents. SAFER's runs are the ones of
# notebook 05 (same run directories), so they are trained once for both notebooks.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import matplotlib.pyplot as plt
import pandas as pd
from safer_lit import envs, onpolicy, plots, presets, report, sweep, tables
from safer_lit.budgets import from_parameters
from safer_lit.paths import results_dir, save_figure

budget = from_parameters(BUDGET, SEED)
plots.set_style()
print(f"budget {budget.name!r}: {budget.description}")
print(f"on-policy methods {budget.onpolicy_methods}, seeds {budget.train_seeds}, "
      f"tasks {budget.train_tasks}")

# %% [markdown]
# ## 1. The on-policy methods as data
#
# Table 4's left half is `presets.ON_POLICY`; `onpolicy.METHODS` says where each method's
# attacker enters: the rollouts (ADV-PPOL, whose buffer stores $\nu_{MC}(s)$) or the
# regulariser $\beta\,D_{KL}(\mathrm{sg}[\pi(\cdot|s)]\,\|\,\pi(\cdot|\tilde s))$ of Algorithm 4
# (SA-PPOL with the MAD attacker, SA-PPOL(MC) with MC). The regulariser is the paper's KL;
# the public code uses an MSE between mean actions, which for this actor is the same term
# without the per-dimension weight $1/(2\sigma_j^2)$ (`safer_lit.ppo`).

# %%
display(pd.DataFrame({t: p.to_dict() for t, p in presets.ON_POLICY.items()}).drop("task"))
display(pd.DataFrame(onpolicy.METHODS).T)
onpolicy_config = onpolicy.make_config("adv-ppol", budget.train_tasks[0], SEED, budget)
config_table = pd.Series({k: v for k, v in onpolicy_config.to_dict().items() if k != "ppo"})
display(config_table.to_frame("value"))
pd.Series(onpolicy_config.ppo.to_dict()).to_frame("ppo")

# %% [markdown]
# ## 2. Training (idempotent)
#
# One run per task x method x seed. Each run's directory holds `config.json`,
# `progress.csv`, the per-epoch checkpoint and `done.json`, as for the off-policy runs; a
# finished run is loaded, not retrained, and a killed one resumes.

# %%
jobs = sweep.grid("main", budget.name, methods=[*budget.onpolicy_methods, "safer"])
summary = sweep.run_sweep(jobs)
print(summary.text())
assert not summary.failed, "a job failed; its traceback is in its run directory's failed.json"
files = sweep.collect(jobs)
runs = {(r.task, r.method, r.seed): r.path for r in files["runs"].itertuples()}
# other tasks' committed runs (trained by `safer-lit sweep --tasks`), read as they are from
# the largest budget that has SAFER's and ADV-PPOL's (`small`'s at `smoke`)
pair, other = ("safer", "adv-ppol"), {}             # Figure 2 needs both
for task in envs.TASK_NAMES:
    at = tables.recorded_budget(task, pair, require=pair)
    if task not in budget.train_tasks and at is not None:
        other[task] = at
        runs.update(tables.load_progress(at, task, (*budget.onpolicy_methods, "safer")))
shown = (*budget.train_tasks, *other)
print(f"Figure 2's tasks: {list(shown)}; from committed records: {other or 'none'}")
frame = plots.training_cost_frame(runs)
frame.to_csv(results_dir(budget.name) / "07_training_cost_curves.csv", index=False)
assert (frame.groupby(["task", "method", "seed"])["best_reward"].diff().dropna() >= 0).all(), \
    "the best reward so far never decreases"
assert (frame.groupby(["task", "method", "seed"])["cum_cost"].diff().dropna() >= 0).all(), \
    "cumulative cost never decreases"
last = frame.sort_values("epoch").groupby(["task", "method", "seed"]).tail(1)
last.groupby(["task", "method"])[["env_steps", "cum_cost", "best_reward"]].mean().round(1)

# %% [markdown]
# ## 3. Figure 2: best reward so far against cumulative training cost
#
# Each run's best reward is a step function of its cumulative cost; the curves are the
# mean and standard deviation over seeds on a common log-spaced grid of costs
# (`plots.training_cost_curves`). Upper left is better. One panel per task this budget
# trains, then one per other task whose SAFER and ADV-PPOL runs are committed, from the
# largest budget that has them (`tables.recorded_budget`, as `paper_repro.md`'s Figure 2
# section).

# %%
curves = plots.training_cost_curves(frame)
fig, axes = plt.subplots(1, len(shown), figsize=(5.5 * len(shown), 3.8), squeeze=False)
for ax, task in zip(axes[0], shown):
    plots.plot_training_cost(ax, curves[curves.task == task], envs.get_task(task).paper_name)
fig.tight_layout()
save_figure(fig, "07_training_cost_figure2", budget.name)

# %% [markdown]
# The claim read at one reward level per task (`report.figure2_claim`, the rule
# `paper_repro.md` uses): the cumulative training cost at which each run first reached
# `report.FIGURE2_LEVEL` x the median final best reward of all the task's runs
# (`report.figure2_level`), so a reward most runs earn. NaN: a run that never got there.
# Agreement needs at least half of SAFER's runs to get there, and ADV-PPOL not to, or only
# at a higher mean cost.

# %%
claims = []
for task in shown:
    ok, evidence, data = report.figure2_claim(frame, task)
    if ok is None:                       # SAFER's or ADV-PPOL's runs are missing
        print(f"{task}: {evidence}")
        continue
    display(data["per_run"].groupby("method")["cum_cost"].agg(["mean", "std", "count"])
            .rename(columns={"count": "runs_reaching"}).assign(reward_level=round(data["level"], 1)))
    claims.append({"task": task, "reward_level": data["level"],
                   "safer_cum_cost": data["cost"].get("safer", float("nan")),
                   "adv_ppol_cum_cost": data["cost"].get("adv-ppol", float("nan")),
                   "safer_runs_reaching": data["reached"]["safer"], "safer_cheaper": ok})
claims = pd.DataFrame(claims)
claims.to_csv(results_dir(budget.name) / "07_training_cost_claim.csv", index=False)
claims

# %% [markdown]
# What the figure shows, from the numbers above (printed, not typed):

# %%
for row in claims.itertuples():
    name = envs.get_task(row.task).paper_name
    verdict = "agrees with" if row.safer_cheaper else "does not agree with"
    safer_text, adv_text = (f"{x:.0f} cost units" if x == x else "never reached it"
                            for x in (row.safer_cum_cost, row.adv_ppol_cum_cost))
    print(f"{name}: to reach a best training reward of {row.reward_level:.0f}, SAFER's runs "
          f"spent {safer_text} of cumulative training cost (mean over the seeds that got "
          f"there), ADV-PPOL's {adv_text}; this {verdict} Figure 2's claim that SAFER needs less cumulative cost "
          f"for the same reward.")
for (task, method), v in last.groupby(["task", "method"])[["env_steps", "cum_cost"]].mean().iterrows():
    print(f"  {task} {method}: {v.cum_cost:.0f} cost over {v.env_steps:.0f} training steps "
          f"({1000 * v.cum_cost / v.env_steps:.1f} per 1000 steps)")

# %% [markdown]
# ## 4. Evaluation of the on-policy agents: natural, MC and MR (Table 2 / Table 5 rows)
#
# Deterministic actions, episodes re-seeded, MC / MR with each agent's own Q critics
# (those trained beside the on-policy learner), through the evaluation's attacker (per run
# the strongest form of `evaluate.ADOPTED_FORMS`, as in notebook 05); the same
# `evaluate.evaluate_cached` files as notebook 05 for SAFER.

# %%
print(tables.attacker_text(files["evaluations"]))
# one output format for every method (evaluate.COLUMNS); label = method here (no overrides)
results = tables.write_episodes(files["evaluations"],
                                results_dir(budget.name) / "07_training_cost_episodes.csv")
ours = tables.evaluation_means(results)
ours.unstack("attack")

# %% [markdown]
# Paper against ours (the paper: 50 episodes x 5 seeds, Table 4's 300+ epochs of 45,000+
# steps; it reports no PPOL row):

# %%
tables.table2_beside_paper(results)   # Table 2's rules: ★ and the average

# %% [markdown]
# ## Summary
#
# * PPOL, SA-PPOL, SA-PPOL(MC) and ADV-PPOL are one learner (`safer_lit.onpolicy`) and a row
#   of `onpolicy.METHODS`; they write the same run files as the off-policy learners, through
#   the same run machinery (`safer_lit.training`).
# * An on-policy agent gets Q critics trained by TD (expected SARSA with its current
#   policy) on its own rollouts; they drive the MC attacker of ADV-PPOL and SA-PPOL(MC) and
#   let `safer_lit.evaluate` attack every agent the same way.
# * Figure 2 is drawn from the runs' `progress.csv` files: cumulative training cost counts
#   every step the behaviour agent ran, under attack for ADV-PPOL. The printed sentences
#   above say, at this budget, whether SAFER reached the same reward with less cumulative
#   cost than ADV-PPOL, as the paper claims.
#
# ## Exercises
#
# 1. Switch SA-PPOL's regulariser to the public code's MSE form
#    (`onpolicy.make_config("sa-ppol", ..., regulariser="mse")`). Does its MC cost at
#    evaluation change? Relate the difference to the policy's $\sigma$ (`ppo` docstring).
# 2. ADV-PPOL's cumulative cost depends on how strong the training-time attacker is. Rerun
#    it with `train_attack_steps` halved and doubled, and redraw Figure 2. Does the gap to
#    SAFER shrink when the attacker is weaker, and does the MC cost at evaluation rise?
# 3. The x axis counts violations, not env steps. Plot best reward against `env_steps`
#    instead (the frame has the column). Which method is the most *sample*-efficient, and
#    is it also the most *cost*-efficient?

# %% tags=["solution"]
# 3. Best reward against env steps instead of cumulative cost (cheap: the frame has both).
import seaborn as sns

fig, axes = plt.subplots(1, len(shown), figsize=(5.5 * len(shown), 3.4), squeeze=False)
for ax, task in zip(axes[0], shown):
    sns.lineplot(frame[frame.task == task], x="env_steps", y="best_reward", hue="method",
                 errorbar="sd", ax=ax)
    ax.set(title=f"{envs.get_task(task).paper_name}: best reward against env steps")
fig.tight_layout()
level_steps = {t: report.figure2_level(frame, t) for t in shown}
steps_to = pd.DataFrame([{"task": t, "method": m, "env_steps": run.loc[run.best_reward >= level_steps[t],
                                                                      "env_steps"].min()}
                         for (t, m), run in frame.groupby(["task", "method"])])
display(steps_to.pivot(index="method", columns="task", values="env_steps"))

# %% tags=["self-check"]
assert (frame.groupby(["task", "method", "seed"]).env_steps.diff().dropna() > 0).all()

# %% tags=["solution"]
# 1-2. New runs (SA-PPOL with the MSE regulariser; ADV-PPOL with half and double the
#    training attack's steps): grids of `safer_lit.sweep`, shown as a plan until trained
#    (`safer-lit sweep --grid main --methods ... --set FIELD=VALUE`), then read back.
from safer_lit import report

steps = onpolicy_config.attack.steps
exercise_grids = {"1. SA-PPOL, MSE regulariser": sweep.grid("main", budget.name, methods=["sa-ppol"],
                                                            overrides={"regulariser": "mse"})}
for k in sorted({max(1, steps // 2), 2 * steps}):
    exercise_grids[f"2. ADV-PPOL, {k} attack steps"] = sweep.grid(
        "main", budget.name, methods=["adv-ppol"], overrides={"attack.steps": k})
for title, grid_jobs in exercise_grids.items():
    print(f"== {title}")
    found = sweep.collect_if_finished(grid_jobs)
    if found is None:
        continue
    display(found["evaluations"].groupby(["label", "attack"]).cost.mean().unstack("attack").round(2))
    display(found["progress"].groupby(["label", "seed"]).cum_cost.max().groupby("label").mean().to_frame())

# %% tags=["self-check"]
assert len(exercise_grids) == 3 and all(j.overrides for js in exercise_grids.values() for j in js)
