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
# # 00 · Index: how to read and run this reproduction
#
# *Reproduces: nothing by itself; it is the map of the reproduction of Liu et al.,
# "Towards Robust and Safe Reinforcement Learning with Benign Off-policy Data" (ICML 2023).*
#
# safer-lit re-derives the paper's method (SAFER: a constrained E-step and a robust
# M-step trained on benign off-policy data), re-implements its baselines, checks its
# theory exactly on small worlds, and sets every number it measures beside the
# paper's in `paper_repro.md`. The code lives in `src/safer_lit/`; the notebooks
# import it and explain it, and define nothing of their own.

# %% tags=["parameters"]
BUDGET = "small"
SEED = 0

# %%
import pandas as pd
from safer_lit import budgets, notebooks
from safer_lit.budgets import from_parameters

budget = from_parameters(BUDGET, SEED)
pd.set_option("display.max_colwidth", 120)

# %% [markdown]
# ## 1. Reading order
#
# Read the notebooks in this order: each builds on the previous ones. The order is by
# number, except that 08 (the robust M-step) comes right after 04 (`notebooks.READING_ORDER`).
# The table is read from the notebooks' own title cells (`notebooks.index`), so it cannot
# drift from them.

# %%
order = pd.DataFrame(notebooks.index()).set_index("notebook")
assert order.index[0] == "00_index", "the index must come first"
assert list(order.index) == list(notebooks.READING_ORDER), "the table is the reading order"
order

# %% [markdown]
# ## 2. Budgets
#
# Every notebook takes one parameter that matters, `BUDGET`. It sets every size:
# environment steps, seeds, evaluation episodes, the number of random worlds in the
# theory checks. `smoke` runs in seconds per notebook (CI runs it on every change);
# `small` is the default, sized for a 2-core laptop; `paper` is the paper's protocol
# (Table 4, 5 seeds, 50 evaluation episodes), for a cluster. The table shows a few of
# each budget's fields; `safer-lit budgets` prints them all.

# %%
fields = ["description", "seeds", "tasks", "eval_episodes", "offpolicy", "train_seeds",
          "train_methods", "theory_instances"]
table = pd.DataFrame({name: budgets.get_budget(name).to_dict() for name in budgets.BUDGET_NAMES})
table.loc[fields]

# %% [markdown]
# ## 3. How to run everything
#
# From a fresh clone, two commands (each builds `.venv` from `environment.lock`):
#
# ```bash
# make repro          # every notebook at the default budget, then paper_repro.md and figures/
# make test           # the test suite (what CI runs)
# ```
#
# One notebook, or another budget, with the CLI (it checks the budget, the notebook
# names and the types of parameters before any kernel starts):
#
# ```bash
# .venv/bin/safer-lit notebooks list
# .venv/bin/safer-lit notebooks run --budget smoke --only 02_estep_dual
# .venv/bin/safer-lit notebooks run --budget small --param SEED=1
# ```
#
# or with papermill directly, on the paired `.ipynb` (`make notebooks` writes them):
#
# ```bash
# .venv/bin/papermill notebooks/03_theory_bounds.ipynb out.ipynb -p BUDGET smoke
# ```
#
# Training runs are jobs of a sweep: each trains into its own run directory
# (`runs/<budget>/<task>/<method>/seed<k>/`: config, progress log, checkpoint) and is
# evaluated there; a finished job is skipped and an interrupted one resumes. On one
# machine, or on a Dask cluster (for example `dask-jobqueue` on SLURM) with no change
# to the code:
#
# ```bash
# .venv/bin/safer-lit sweep --budget small --plan          # jobs and CPU-hours, runs nothing
# .venv/bin/safer-lit sweep --budget small --workers 2
# .venv/bin/safer-lit sweep --budget paper --scheduler tcp://scheduler:8786
# .venv/bin/safer-lit report                               # paper_repro.md from results/
# ```
#
# `make html` exports the executed notebooks to HTML (with figures), and a student
# version without the exercises' solutions.

# %% [markdown]
# ## Summary
#
# * Notebooks 01-03 are the method and its theory: the CMDP, the E-step and its dual,
#   and the bounds of Section 4.4 checked exactly.
# * Notebook 04 attacks a trained agent; notebook 08, read next, takes one SAFER update
#   apart (every term of the robust M-step, Eq. 62, with its number) on that agent.
# * Notebooks 05-07 are the experiments: the main table, the ablations and the training
#   cost, each at the chosen budget.
# * `paper_repro.md` collects the verdicts, each from a rule in `safer_lit.report`.
#
# ## Exercises
#
# 1. Run `safer-lit budgets` and find the field that sets how many random CMDPs
#    notebook 03 checks at each budget. How long does notebook 03 take at `small`?
# 2. Which notebook would you change to add a fifth task, and which module holds the
#    task's facts (horizon, attack size)?

# %% tags=["solution"]
# 1. The field is `theory_instances`; notebook 03's run time at a budget is printed by
#    `safer-lit notebooks run --budget small --only 03_theory_bounds` ("ok in ... s").
instances = pd.Series({name: budgets.get_budget(name).theory_instances
                       for name in budgets.BUDGET_NAMES}, name="theory_instances")
# 2. The task's facts live in `safer_lit.envs.TASKS` (one TaskSpec per task); a budget's
#    `tasks` / `train_tasks` say which notebooks run it, so no notebook needs an edit.
from safer_lit import envs
task_facts = pd.DataFrame({t: {"horizon": s.horizon, "epsilon": s.epsilon, "cost_limit": s.cost_limit}
                           for t, s in envs.TASKS.items()}).T
display(instances.to_frame())
task_facts

# %% tags=["self-check"]
assert list(instances) == sorted(instances), "more theory instances at a larger budget"
assert "theory_instances" in budgets.get_budget("small").to_dict()
