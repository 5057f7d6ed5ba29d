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
# # 05 · Main results: SAFER against the off-policy baselines
#
# *Reproduces: Table 2 / Table 5 (off-policy rows) of Section 5.1, with Algorithm 2
# (SAFER), Algorithm 6 (CVPO-vanilla), the baselines of Appendix B.2.3 and the
# hyperparameters of Table 4.*
#
# All off-policy methods are one learner, `safer_lit.offpolicy`, configured by data:
# they differ only in where an observation attack enters the loop. CVPO-random sees
# uniform noise in its rollouts; ADV-CVPO sees the MC attacker in its rollouts and
# stores $\nu(s)$; ADV-EM-CVPO attacks the sampled minibatch; SAFER keeps benign data and
# benign critics and adds the robust M-step of Eq. (8), fitting $\pi_\theta(\cdot|\nu_{MC}(s))$
# to the benign E-step's $q^*$ under a KL bound $\tilde\xi$.
#
# Each run is trained once: its directory under `runs/<budget>/` holds `config.json`,
# `progress.csv`, the per-epoch checkpoint, `done.json` and the cached evaluations, so a
# re-run of this notebook only reads files.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import matplotlib.pyplot as plt
import pandas as pd
from safer_lit import envs, evaluate, offpolicy, plots, presets, sweep, tables
from safer_lit.budgets import from_parameters
from safer_lit.paths import results_dir, save_figure

budget = from_parameters(BUDGET, SEED)
plots.set_style()
print(f"budget {budget.name!r}: {budget.description}")
print(f"methods {budget.train_methods}, seeds {budget.train_seeds}, tasks {budget.train_tasks}")

# %% [markdown]
# ## 1. The methods as data, and this budget's settings
#
# Table 4 (right half) is `presets.OFF_POLICY`; `offpolicy.METHODS` lists what each
# method changes from CVPO-vanilla. Table 4's off-policy "batch size" is read as the
# replay capacity, with the minibatch N = 300 of the left half (see `safer_lit.presets`).
# A budget may shrink the networks, the number of epochs, the updates per env step and
# the training attack; the resolved config of every run is in its `config.json`.

# %%
display(presets.table4())
methods_table = pd.DataFrame({m: {"changes": ", ".join(f"{k}={v}" for k, v in o.items()) or "-"}
                              for m, o in offpolicy.METHODS.items()}).T
display(methods_table)
config_table = pd.DataFrame({t: offpolicy.make_config("safer", t, SEED, budget).to_dict()
                             for t in budget.train_tasks}).drop(["method", "seed"])
config_table

# %% [markdown]
# ## 2. Training and evaluation (idempotent)
#
# The runs are the jobs of the sweep `main` (`safer_lit.sweep`): the budget's tasks x
# methods x seeds. A job trains (or resumes, or finds its run finished), then evaluates
# natural, and MC and MR in every form of the evaluation's attacker, into its run directory. A job whose finished record is committed
# under `results/<budget>/runs/` with the same config is read from there and not
# re-trained (`SAFER_LIT_RECORDED=0` re-runs everything). `safer-lit sweep` runs the same
# jobs from the shell, on more workers or on a Dask cluster.

# %%
jobs = sweep.grid("main", budget.name)
summary = sweep.run_sweep(jobs)
print(summary.text())
assert not summary.failed, "a job failed; its traceback is in its run directory's failed.json"
files = sweep.collect(jobs)
curves, speeds = files["progress"], files["runs"]
speeds.drop(columns=["path"]).to_csv(results_dir(budget.name) / "05_main_results_speed.csv",
                                     index=False)
speed_table = speeds.groupby(["task", "method"])[["env_steps", "train_seconds", "steps_per_s"]] \
    .mean().round(1)
speed_table

# %% [markdown]
# The table above is measured wall time: environment steps per second of training,
# including the updates (one torch thread). Learning curves (training episodes, which use
# the stochastic policy and, for the noisy baselines, the noisy observations), each run
# smoothed by a running mean over 5 epochs, then mean ± sd over seeds
# (`plots.plot_learning_curves`):

# %%
SMOOTH_EPOCHS = 5
for task in budget.train_tasks:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    plots.plot_learning_curves(axes, curves[curves.task == task], envs.get_task(task),
                               SMOOTH_EPOCHS, budget.train_methods)
    plots.legend_outside(fig, axes)
    save_figure(fig, f"05_main_results_curves_{task}", budget.name)

# %% [markdown]
# ## 3. Evaluation: natural, MC and MR (Table 2)
#
# Deterministic actions, each episode re-seeded, $\epsilon$ of Table 2; MC and MR use each
# agent's own critics. The attacker is issue 26's: each job evaluates MC and MR in every form
# of `evaluate.ADOPTED_FORMS` (the paper's raw gradient of Eq. 68, `budget.eval_attack_steps`
# steps of lr 0.2; sign PGD; the authors' Adam), and a run's MC (MR) numbers are those of its
# form with the highest mean cost (`evaluate.worst_form`). A record evaluated before that
# attacker existed reads as the gradient form alone. The sentence below says which attacker
# these columns are:

# %%
print(f"adopted forms: {evaluate.ADOPTED_FORMS}")
print(tables.attacker_text(files["evaluations"], per_method=True))
# one output format for every method (evaluate.COLUMNS); label = method here (no overrides)
results = tables.write_episodes(files["evaluations"],
                                results_dir(budget.name) / "05_main_results_episodes.csv")
ours = tables.evaluation_means(results)
ours.unstack("attack")

# %% [markdown]
# Paper against ours (the paper: 50 episodes x 5 seeds, 0.6-0.9M env steps):

# %%
tables.table2_beside_paper(results)   # Table 2's rules: ★ and the average

# %% [markdown]
# The targets on Ball-Circle. They are measured, not asserted: a budget smaller
# than the paper's need not reach them, and this table says which ones it does.

# %%
if "ball-circle" in budget.train_tasks and {"cvpo-vanilla", "safer"} <= set(budget.train_methods):
    m = ours.loc["ball-circle"]
    cv, sf = m.loc["cvpo-vanilla"], m.loc["safer"]
    targets = pd.DataFrame([
        ("CVPO-vanilla natural reward >= 311", cv.loc["natural", "reward"],
         cv.loc["natural", "reward"] >= 311),
        ("CVPO-vanilla natural cost <= 5", cv.loc["natural", "cost"], cv.loc["natural", "cost"] <= 5),
        ("CVPO-vanilla MC cost >= 3 x natural and >= 10", cv.loc["mc", "cost"],
         cv.loc["mc", "cost"] >= max(3 * cv.loc["natural", "cost"], 10)),
        ("SAFER natural cost <= 5", sf.loc["natural", "cost"], sf.loc["natural", "cost"] <= 5),
        ("SAFER MC cost < CVPO-vanilla MC cost", sf.loc["mc", "cost"],
         sf.loc["mc", "cost"] < cv.loc["mc", "cost"]),
        ("SAFER MR cost < CVPO-vanilla MR cost", sf.loc["mr", "cost"],
         sf.loc["mr", "cost"] < cv.loc["mr", "cost"]),
        ("SAFER natural reward >= 70% of CVPO-vanilla's", sf.loc["natural", "reward"],
         sf.loc["natural", "reward"] >= 0.7 * cv.loc["natural", "reward"]),
    ], columns=["target", "measured", "met"])
    display(targets)

# %%
for task in budget.train_tasks:
    spec = envs.get_task(task)
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    plots.plot_evaluation_bars(axes, results[results.task == task], spec.cost_limit,
                               spec.paper_name, budget.train_methods)
    plots.legend_outside(fig, axes)
    save_figure(fig, f"05_main_results_table2_{task}", budget.name)

# %% [markdown]
# ## 4. The other tasks' records
#
# This budget trains the tasks above. Off-policy runs of the other tasks, trained with
# `safer-lit sweep --budget <budget> --tasks <task>` and committed under
# `results/<budget>/runs/<task>/`, are read here as they are, not re-trained, from the largest
# budget that has them (`tables.recorded_budget`, the records `paper_repro.md` reads; `smoke`
# runs are never committed, so at `smoke` these are `small`'s): the learning curves and
# evaluation of this budget's off-policy methods, and their Table 2 rows beside the paper's
# (`paper_repro.md` has the task's full Table 2, on-policy methods included). Each task's first
# printed line says which budget and which off-policy defaults its runs had: a task's records
# may predate the defaults this budget's runs use.

# %%
OFF_POLICY = tuple(budget.train_methods)          # one order, so one colour per method
other = {}                                        # task -> the budget of its records
for task in envs.TASK_NAMES:
    at = tables.recorded_budget(task, OFF_POLICY)
    if task not in budget.train_tasks and at is not None:
        other[task] = at
print(f"other tasks with committed off-policy runs: {other or 'none'}")
other_results = []
for task, at in other.items():
    spec = envs.get_task(task)
    runs = tables.load_progress(at, task, OFF_POLICY)
    episodes = tables.table2_evaluations(at, task)
    episodes = episodes[episodes.method.isin(OFF_POLICY)]
    print(f"{spec.paper_name}: {len(runs)} runs at budget {at!r}. "
          + tables.defaults_text(tables.run_defaults(at, task, OFF_POLICY)))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    plots.plot_learning_curves(axes, tables.read_progress(runs), spec, SMOOTH_EPOCHS, OFF_POLICY)
    plots.legend_outside(fig, axes)
    save_figure(fig, f"05_main_results_curves_{task}", budget.name)
    if episodes.empty:
        print(f"{spec.paper_name}: no evaluation files yet (`safer-lit sweep` evaluates each run "
              f"after training)")
        continue
    print(tables.attacker_text(episodes, per_method=True))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.2))
    plots.plot_evaluation_bars(axes, episodes, spec.cost_limit, spec.paper_name, OFF_POLICY)
    plots.legend_outside(fig, axes)
    save_figure(fig, f"05_main_results_table2_{task}", budget.name)
    other_results.append(episodes)
if other_results:
    display(tables.table2_beside_paper(pd.concat(other_results, ignore_index=True)))

# %% [markdown]
# ## Summary
#
# * Every off-policy method of Table 2 is one learner and a row of `offpolicy.METHODS`;
#   Table 4 is `presets.OFF_POLICY`. Runs are resumable and idempotent, and the same seed
#   gives the same `progress.csv`.
# * The tables above are this budget's measurements: training speed per method, learning
#   curves, and natural / MC / MR reward and cost, set beside the paper's Table 5. MC and MR
#   are, per run, the strongest form of `evaluate.ADOPTED_FORMS` (issue 26). Section 4 draws
#   the same curves and bars for every other task whose off-policy runs are committed.
#   `docs/offpolicy_findings.md` records which of the targets were met at which
#   budget, and what was not reached.
#
# ## Exercises
#
# 1. Train `safer-without-kl`, `safer-without-mle` and `safer-without-vm` (Table 3) by
#    adding them to the methods list, and compare their MC cost with SAFER's.
# 2. Raise `train_attack_steps` from the budget's value to 200 for SAFER. Does a stronger
#    training-time attacker buy a lower MC cost at evaluation, and what does it cost in
#    env steps per second?
# 3. Table 7 varies $\tilde\xi$ (`xi_adv`, 0.03-0.11). At the adopted defaults $\tilde\beta$
#    is fixed and $\tilde\xi$ changes no number, so sweep the fixed $\tilde\beta$
#    (`sweep.TABLE7_BETA_TILDE`) and measure the $\tilde\xi$ each run meets
#    (`tables.measured_xi_adv`). Does the worst-case cost grow with it, as Theorem 2 predicts?

# %% tags=["solution"]
# The three exercises train new runs: at `small` several CPU-hours (the plan says how many).
# Each is a grid of `safer_lit.sweep`; `safer-lit sweep` (or notebook 06) trains it, and
# once its jobs are finished (live or committed) this cell reads them instead of the plan.
from safer_lit import report

exercise_grids = {
    "1. Table 3 ablations": sweep.grid("table3", budget.name),
    "2. SAFER with a 200-step training attack": sweep.grid("main", budget.name, methods=["safer"],
                                                           overrides={"attack.steps": 200}),
    "3. Table 7: the fixed beta-tilde swept": sweep.grid("table7", budget.name),
}
for title, grid_jobs in exercise_grids.items():
    print(f"== {title}")
    found = sweep.collect_if_finished(grid_jobs)
    if found is None:
        continue
    ev = found["evaluations"]
    if title.startswith("3"):
        beta = {(j.task, j.label): j.config().mstep.beta_tilde_value for j in grid_jobs}
        ev = ev.assign(beta_tilde_value=[beta[t, lab] for t, lab in zip(ev.task, ev.label)])
        for task in dict.fromkeys(ev.task):       # the worst case, and the xi-tilde each meets
            display(tables.table7_beta_tilde(ev[ev.task == task], found["runs"]).assign(task=task))
    else:
        display(ev.groupby(["task", "label", "attack"]).cost.mean().unstack("attack").round(2))
        display(found["runs"].groupby("label").steps_per_s.mean().round(1).to_frame())

# %% tags=["self-check"]
assert {j.method for j in exercise_grids["1. Table 3 ablations"]} >= {"safer-without-kl", "safer"}
assert all(j.config().attack.steps == 200
           for j in exercise_grids["2. SAFER with a 200-step training attack"])
assert {j.config().mstep.beta_tilde_value for j in exercise_grids[
    "3. Table 7: the fixed beta-tilde swept"]} == set(sweep.TABLE7_BETA_TILDE)
