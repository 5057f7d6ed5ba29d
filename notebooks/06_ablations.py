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
# # 06 · Ablations: SAFER without its parts, ADV-EM-CVPO, and the KL threshold
#
# *Reproduces: Table 3 / Table 8 (Section 5.2 and Appendix B.4: SAFER without the vanilla
# M-step, without the KL constraint, without the MLE loss), Table 6 (ADV-EM-CVPO) and
# Table 7 (SAFER's worst-case cost against the KL threshold $\tilde\xi$ of Eq. 8).*
#
# SAFER's robust M-step has two parts: the vanilla M-step of Eq. (7), which fits
# $\pi_\theta(\cdot|s)$ to the benign E-step's $q^*$, and the adversarial step of Eq. (8),
# which fits $\pi_\theta(\cdot|\nu_{MC}(s))$ to the same $q^*$ (an MLE loss) under a KL bound
# $\tilde\xi$. Section 5.2 removes one piece at a time:
#
# * **without VM**: only the adversarial step; Proposition 2 says this alone cannot
#   ensure the natural performance, and the paper's agent "fails to learn";
# * **without KL**: the adversarial MLE step without its trust region; the paper sees "significant
#   safety performance (cost) degradation";
# * **without MLE**: the KL term without the likelihood; the paper sees a "task
#   performance (reward) drop".
#
# Two further checks: **ADV-EM-CVPO** attacks the sampled minibatch of benign data
# (Fig. 3c), the naive off-policy version of adversarial training, which the paper finds
# "has poor task and safety performance" (Table 6); and **Table 7** varies $\tilde\xi$: the
# worst-case cost should grow with it, as Theorem 2's bound does. Under the adopted defaults
# $\tilde\xi$ enters no gradient, so Table 7's knob here is the fixed multiplier $\tilde\beta$,
# and the $\tilde\xi$ each run meets is measured (section 5).
#
# Every method is a row of `offpolicy.METHODS`. The runs are jobs of the sweep, shared with
# notebook 05 (full SAFER, CVPO-vanilla, ADV-EM-CVPO) and with `safer-lit sweep --grid
# table3 / table7`; the tables are the functions of `safer_lit.tables` and the verdicts
# those of `safer_lit.report`, which also write `paper_repro.md`.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import matplotlib.pyplot as plt
import pandas as pd
import seaborn as sns
from safer_lit import envs, evaluate, offpolicy, paper, plots, report, sweep, tables
from safer_lit.budgets import from_parameters
from safer_lit.paths import results_dir, save_figure

budget = from_parameters(BUDGET, SEED)
plots.set_style()
print(f"budget {budget.name!r}: {budget.description}")
print(f"seeds {budget.train_seeds}, tasks {budget.train_tasks}")

# %% [markdown]
# ## 1. The ablations as data
#
# What each method changes from CVPO-vanilla, and the $\tilde\xi$ each task uses (Table 4)
# with the $\tilde\beta$ that holds Eq. (8)'s KL term (fixed, at the adopted defaults):

# %%
ablation_methods = list(tables.ABLATION_METHODS)
display(pd.DataFrame({m: {"changes": ", ".join(f"{k}={v}" for k, v in offpolicy.METHODS[m].items())}
                      for m in [*ablation_methods, "adv-em-cvpo"]}).T)
msteps = {t: offpolicy.make_config("safer", t, SEED, budget).mstep for t in budget.train_tasks}
pd.DataFrame({t: {"xi_adv (Table 4)": m.xi_adv, "beta_tilde_schedule": m.beta_tilde_schedule,
                  "beta_tilde_value": m.beta_tilde_value} for t, m in msteps.items()}).T

# %% [markdown]
# ## 2. The jobs
#
# Three grids of `safer_lit.sweep` at this budget: `table3` (the ablations and SAFER),
# `table7` (SAFER at each fixed $\tilde\beta$ of `sweep.TABLE7_BETA_TILDE`, section 5) and
# `main` restricted to ADV-EM-CVPO and CVPO-vanilla (whose natural reward sets the 10% failing
# rule). Tasks and seeds are the budget's `train_tasks` and `train_seeds`. A job
# equal to another (Table 7's $\tilde\beta$ = the adopted 0.64 *is* the full SAFER run) is
# trained once, and a job whose record is committed under `results/<budget>/runs/` is read
# from there.

# %%
jobs_t3 = sweep.grid("table3", budget.name)
jobs_t7 = sweep.grid("table7", budget.name)
jobs_t6 = sweep.grid("main", budget.name, methods=["adv-em-cvpo", "cvpo-vanilla", "safer"])
jobs = sweep.validate(jobs_t3 + jobs_t7 + jobs_t6)
pd.DataFrame([{"grid": name, "jobs": len(js), "tasks": sorted({j.task for j in js}),
               "labels": sorted({j.label for j in js})}
              for name, js in (("table3", jobs_t3), ("table7", jobs_t7), ("main (Table 6)", jobs_t6),
                               ("all, without repeats", jobs))]).set_index("grid")

# %%
summary = sweep.run_sweep(jobs)
print(summary.text())
assert not summary.failed, "a job failed; its traceback is in its run directory's failed.json"
files = sweep.collect(jobs)
# each SAFER run's xi-tilde and beta-tilde, from its job's config (NaN for other methods)
mstep_of = {(j.task, j.label): j.config().mstep for j in jobs if j.method == "safer"}
keys = list(zip(files["evaluations"].task, files["evaluations"].label))
evals = files["evaluations"].assign(
    xi_adv=[mstep_of[k].xi_adv if k in mstep_of else float("nan") for k in keys],
    beta_tilde_value=[mstep_of[k].beta_tilde_value if k in mstep_of else float("nan") for k in keys])
evals.to_csv(results_dir(budget.name) / "06_ablations_episodes.csv", index=False)
plain = evals[evals.label == evals.method]          # runs without overrides
assert set(plain.method) >= set(ablation_methods), "every ablation was evaluated"

# %% [markdown]
# ## 3. Table 3 / Table 8: SAFER without its parts
#
# Natural, MC and MR reward and cost, mean ± std over episodes and seeds, beside the
# paper's Table 8 (50 episodes x 5 seeds); ★ marks a failing agent (natural reward below
# 10% of CVPO-vanilla's). Table 3 of the main text is the `average` rows. MC and MR, here
# and in Tables 6 and 7, are the evaluation's attacker of issue 26: per run the form of
# `evaluate.ADOPTED_FORMS` with the highest mean cost (a run evaluated before it existed
# reads as the gradient form of Eq. 68 alone). The sentence says which it was:

# %%
print(f"adopted forms: {evaluate.ADOPTED_FORMS}")
print(tables.attacker_text(evals, per_method=True))
task_tables, claims = {}, []
for task in budget.train_tasks:
    t = tables.table2(plain[plain.task == task])
    task_tables[task] = t
    print(envs.get_task(task).paper_name)
    display(tables.compare_with_paper(t, task, tuple(ablation_methods)).set_index(["method", "setting"]))
    claims += report.ablation_claims(t, task, budget.name)

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
for ax, y in zip(axes, ("reward", "cost")):
    sns.barplot(plain[plain.method.isin(ablation_methods)], x="attack", y=y, hue="method",
                hue_order=ablation_methods, errorbar="sd", ax=ax)
    ax.set(title=f"ablations: evaluation {y} ({', '.join(budget.train_tasks)})")
axes[1].axhline(envs.get_task(budget.train_tasks[0]).cost_limit, color="k", ls="--", lw=1)
plots.legend_outside(fig, axes)
save_figure(fig, "06_ablations_table3", budget.name)

# %% [markdown]
# The claims of Section 5.2, each by a rule in `safer_lit.report` (`ablation_claims`),
# applied to our runs and, in the last column, to the paper's own numbers. The rule for
# "fails to learn" is the paper's ★ rule; by it the paper's own Ball-Circle agent without VM
# (22% of CVPO-vanilla's reward) does not fail, although the text says it does.

# %%
claims_table = pd.DataFrame(claims, columns=["claim", "evidence", "verdict", "paper, same rule"])
claims_table

# %% [markdown]
# ## 4. Table 6: ADV-EM-CVPO
#
# CVPO on benign data whose sampled minibatch is attacked by MC before the update
# (Appendix B.2.3), beside SAFER's average row.

# %%
table6_claims = []
for task in budget.train_tasks:
    t = task_tables[task]
    print(envs.get_task(task).paper_name)
    display(tables.compare_with_paper(t, task, ("adv-em-cvpo", "safer")).set_index(["method", "setting"]))
    table6_claims += report.table6_claims(t, task, budget.name)
pd.DataFrame(table6_claims, columns=["claim", "evidence", "verdict", "paper, same rule"])

# %% [markdown]
# ## 5. Table 7: the KL threshold, at the adopted defaults
#
# The paper's Table 7 varies $\tilde\xi$, the bound of Eq. (8)'s KL constraint. In the
# Lagrangian of Eq. (62) that bound is read only by the dual step of its multiplier
# $\tilde\beta$ (Eq. 65). The adopted defaults (`configs.ADOPTED`) hold $\tilde\beta$ fixed
# instead, so there $\tilde\xi$ enters no gradient: a run at $\tilde\xi = 0.03$ is bitwise
# SAFER's (`docs/offpolicy_findings.md`, "Table 7 at the adopted defaults"). A fixed multiplier
# is the penalty form of a constraint: each $\tilde\beta$ meets some KL level, a larger one a
# smaller level. So, as decided before these runs, the grid sweeps $\tilde\beta$
# (`sweep.TABLE7_BETA_TILDE`; 0.64 is the plain SAFER run), and the $\tilde\xi$ each run
# *meets* is measured: `tables.measured_xi_adv`, the mean of `progress.csv`'s `mstep_kl_adv`
# after the eps ramp (epoch `attack.start + attack.ramp + 1` to the last).
#
# The worst case is the one of MC and MR with the higher mean cost, and the reward is that
# setting's (the paper's definition); each of MC and MR is already, per run, the strongest
# adopted form, so the worst case is a maximum over both attackers and their forms;
# `natural_reward` shows what the robustness costs without an attack, the trade-off of
# Section 5.2. A $\tilde\beta$ whose agent fails (the ★ rule, `failing`) is left out of the
# claim's rule: an agent that does not move has no cost whatever the KL ball. The rule
# (`report.table7_beta_claims`) is Table 7's with the measured $\tilde\xi$ as its x-axis, beside
# a check on the reading itself: the measured $\tilde\xi$ must fall as $\tilde\beta$ rises
# (rank correlation at most `report.BETA_XI_RANK_CORRELATION`), else the verdict is
# "not testable at the adopted defaults".

# %%
knobs = {sweep.TABLE7_KNOB[j.config().mstep.beta_tilde_schedule] for j in jobs_t7}
print(f"Table 7's knob: {knobs}; values {sweep.TABLE7_BETA_TILDE}")
assert knobs == {"mstep.beta_tilde_value"}, "this section reads Table 7 at a fixed beta-tilde"
sweep7 = evals[evals.label.isin({j.label for j in jobs_t7}) & (evals.method == "safer")]
worst, table7_claims = [], []
for task in dict.fromkeys(j.task for j in jobs_t7):
    bar = tables.failing_bar(evals[evals.task == task])
    w = tables.table7_beta_tilde(sweep7[sweep7.task == task], files["runs"], bar).assign(task=task)
    worst.append(w)
    table7_claims += report.table7_beta_claims(w, task, budget.name)
worst = pd.concat(worst, ignore_index=True)
worst.set_index(["task", "beta_tilde_value"]).drop(columns="measured_xi_adv_by_seed").round(3)

# %% [markdown]
# The measured $\tilde\xi$ of each run, and the paper's Table 7 (by its threshold $\tilde\xi$)
# for the same tasks, for reference:

# %%
display(worst[["task", "beta_tilde_value", "measured_xi_adv", "measured_xi_adv_std",
               "measured_xi_adv_by_seed"]])
paper7 = paper.table7()
paper7 = paper7[paper7.task.isin(budget.train_tasks)]
paper7.pivot_table(index=["task", "xi_adv"], columns="metric", values=["mean", "std"])

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
for ax, y in zip(axes, ("reward", "cost")):
    plots.plot_table7_measured(ax, worst, paper7, y)
axes[1].axhline(envs.get_task(budget.train_tasks[0]).cost_limit, color="k", ls=":", lw=1)
fig.tight_layout()
save_figure(fig, "06_ablations_table7", budget.name)
pd.DataFrame(table7_claims, columns=["claim", "evidence", "verdict", "paper, same rule"])

# %% [markdown]
# ## 6. What agrees and what does not
#
# Every verdict of this notebook, in words, from the tables above (printed, not typed):

# %%
verdicts = pd.concat([pd.DataFrame(rows, columns=["claim", "evidence", "verdict", "paper"])
                      for rows in (claims, table6_claims, table7_claims)], ignore_index=True)
verdicts.to_csv(results_dir(budget.name) / "06_ablations_verdicts.csv", index=False)
for row in verdicts.itertuples():
    agrees = {"reproduced": "agrees with the paper", "not reproduced": "does NOT agree with the paper"}
    print(f"- {row.claim}: {agrees.get(row.verdict, row.verdict)} at budget {budget.name!r} "
          f"({row.evidence}); the paper's own numbers: {row.paper}.")
assert set(verdicts.verdict) <= {"reproduced", "not reproduced", report.NOT_RUN, report.NOT_TESTABLE}

# %% [markdown]
# ## Summary
#
# * The three ablations of Section 5.2 and ADV-EM-CVPO are rows of `offpolicy.METHODS`;
#   Table 7 is SAFER with the override `mstep.beta_tilde_value`, in its own method folder
#   (`safer+mstep.beta_tilde_value=0.16`), the plain SAFER run at the adopted 0.64. All are
#   jobs of `safer_lit.sweep`, shared with notebook 05.
# * At the adopted defaults Table 7's threshold $\tilde\xi$ changes no number, so the knob is
#   $\tilde\beta$ and the $\tilde\xi$ a run meets is measured; the claim is judged only if the
#   measured $\tilde\xi$ falls as $\tilde\beta$ rises. The records at the paper's $\tilde\xi$
#   (literal defaults: $\tilde\beta$ by Eq. 65, folders `safer+xi_adv=0.03`) are in
#   `paper_repro.md`, beside these.
# * Tables 3 / 8, 6 and 7 are printed beside the paper's, mean ± std, and every claim gets
#   a verdict from a rule in `safer_lit.report`, applied to our runs and to the paper's own
#   numbers; the printed sentences above say which claims this budget reproduces.
# * The paper's own numbers do not satisfy every reading: by the ★ rule its Ball-Circle
#   agent without VM does not fail, its Drone-Run agent without KL is not less safe, and
#   its Drone-Run ADV-EM-CVPO earns more reward than the SAFER row of Table 6.
#
# ## Exercises
#
# 1. Table 7's worst case takes the attacker with the higher *mean* cost. Recompute it per
#    seed (the worse attacker of each seed) with `tables.table7_worst_case` on each seed's
#    episodes (by `beta_tilde_value`). Does the order over $\tilde\beta$ change?
# 2. The rule for "without KL the cost rises" compares means. Is the difference larger
#    than the spread over seeds? Compute each seed's mean attacked cost for
#    `safer-without-kl` and `safer`.
# 3. Which of the paper's own ablation numbers fail the rules here, and why might the
#    paper still state the claim? (`tables.paper_table2_form` gives them in table form.)

# %% tags=["solution"]
# 1. The worst case per seed: Table 7's function on each seed's episodes.
per_seed = pd.concat([tables.table7_worst_case(sweep7[(sweep7.task == task) & (sweep7.seed == s)],
                                               by="beta_tilde_value").assign(task=task, seed=s)
                      for task in budget.train_tasks for s in sorted(set(sweep7.seed))], ignore_index=True)
order_by_seed = per_seed.groupby("beta_tilde_value").cost.agg(["mean", "std", "count"])
display(per_seed.pivot_table(index="beta_tilde_value", columns="seed", values=["worst", "cost"],
                             aggfunc="first"))
order_by_seed

# %% tags=["self-check"]
assert set(order_by_seed.index) == set(worst.beta_tilde_value), "one worst case per beta-tilde and seed"
assert (order_by_seed["count"] == len(budget.train_seeds) * len(budget.train_tasks)).all()

# %% tags=["solution"]
# 2. The cost under attack (mean of MC and MR) per seed, for SAFER and SAFER without KL.
attacked = plain[plain.method.isin(["safer", "safer-without-kl"]) & plain.attack.isin(["mc", "mr"])]
per_seed_cost = (attacked.groupby(["task", "method", "seed", "attack"]).cost.mean()
                 .groupby(["task", "method", "seed"]).mean().unstack("method"))
display(per_seed_cost)
spread = per_seed_cost.agg(["mean", "std"])
spread

# %% tags=["self-check"]
assert per_seed_cost.shape[0] == len(budget.train_seeds) * len(budget.train_tasks)

# %% tags=["solution"]
# 3. The same rules on the paper's own numbers (its Tables 5, 6 and 8 in table form).
paper_verdicts = pd.DataFrame([(task, claim, verdict) for task in set(paper.table8().task)
                               for claim, _, verdict, _ in report.ablation_claims(
                                   tables.paper_table2_form(task), task, "paper")],
                              columns=["task", "claim", "verdict on the paper's numbers"])
paper_verdicts[paper_verdicts["verdict on the paper's numbers"] != "reproduced"]

# %% tags=["self-check"]
assert len(paper_verdicts) == 3 * paper.table8().task.nunique()
