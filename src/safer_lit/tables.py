"""The paper's tables from our result files: loaders of ``results/<budget>/`` and Tables 2, 3, 5-8.

Every table here is computed from the per-episode evaluations (``eval/*.csv``) and
``progress.csv`` files that the runs write and ``safer-lit report`` mirrors into
``results/<budget>/runs/``, with the paper's own rules for marking rows:

* **Tables 2 and 5** (:func:`table2`): natural, MC and MR mean ± std over episodes and
  seeds, and their ``average``; an agent is *failing* (★) when its natural reward is below
  :data:`FAILING_RATIO` x CVPO-vanilla's, and the :data:`SHADED` lowest-cost non-failing
  agents of each setting are shaded.
* **Tables 3, 6 and 8** use the same form (:func:`compare_with_paper` sets ours beside
  :func:`paper_table2_form`, the paper's rows).
* **Table 7** (:func:`table7_worst_case`): SAFER's worst case over the MC and MR
  attackers at each value of Table 7's knob: xi-tilde of Eq. (8) where beta-tilde follows
  Eq. (65) (the literal defaults), the fixed beta-tilde at the adopted defaults, where the
  xi-tilde each run meets is measured (:func:`measured_xi_adv`, :func:`table7_beta_tilde`).

The claims read off these tables, and the sections of ``paper_repro.md`` that print
them, are :mod:`safer_lit.report`.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from .budgets import BUDGET_NAMES
from .paths import repo_root

__all__ = ["TABLE2_SETTINGS", "FAILING_RATIO", "SHADED", "ABLATION_METHODS", "ONPOLICY_METHODS",
           "largest_budget_with", "latest_table", "is_failing", "table_value", "load_evaluations",
           "table2_evaluations", "table2", "load_runs", "plain_runs", "paper_table2_form",
           "mean_std", "compare_with_paper", "budget_with_runs", "table7_worst_case",
           "MEASURED_XI_COLUMN", "measured_xi_adv", "table7_beta_tilde", "TABLE7_RUN_FIELDS",
           "failing_bar", "load_progress", "read_progress", "recorded_tasks", "recorded_budget",
           "write_episodes", "evaluation_means", "table2_beside_paper", "attacker_runs",
           "attacker_text", "ERAS", "run_defaults", "defaults_text"]


# -----------------------------------------------------------------------------
# Method groups and the marks of Tables 2 / 5
# -----------------------------------------------------------------------------

TABLE2_SETTINGS: tuple[str, ...] = ("natural", "mc", "mr", "average")
"""Columns of Tables 2 and 5: no attack, the MC and MR attackers, and their average."""
FAILING_RATIO = 0.1
"""A failing agent's natural reward is below this fraction of CVPO-vanilla's (Table 2 caption)."""
SHADED = 2
"""Table 2 shades the two lowest-cost agents per column, ties broken by reward."""
ABLATION_METHODS: tuple[str, ...] = ("safer-without-vm", "safer-without-kl", "safer-without-mle",
                                     "safer")
"""Table 3 / Table 8's rows: SAFER without the vanilla M-step (Eq. 7), without the KL
constraint or without the MLE term of the adversarial step (Eq. 8), and full SAFER."""
ONPOLICY_METHODS: tuple[str, ...] = ("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol")
"""The on-policy learners of Figure 2 (Algorithms 4-5 and PPO-Lagrangian)."""


# -----------------------------------------------------------------------------
# Result files
# -----------------------------------------------------------------------------

def largest_budget_with(filename: str, results_root: Path | None = None) -> str | None:
    """The largest budget (paper > small) whose ``results/<budget>/filename`` exists."""
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    for budget in reversed(BUDGET_NAMES):
        if budget != "smoke" and (root / budget / filename).exists():
            return budget
    return None


def latest_table(filename: str, results_root: Path | None = None) -> tuple[str, pd.DataFrame] | None:
    """``(budget, table)`` of the largest budget with ``results/<budget>/filename``, or ``None``."""
    budget = largest_budget_with(filename, results_root)
    if budget is None:
        return None
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    return budget, pd.read_csv(root / budget / filename)


def load_evaluations(budget: str, task: str, results_root: Path | None = None) -> pd.DataFrame:
    """Every natural/MC/MR evaluation at the task's eps under ``results/<budget>/runs/<task>/``.

    One row per episode, from the ``eval/*.csv`` files that ``evaluate_cached`` writes into
    each run directory and :func:`safer_lit.report.sync_runs` mirrors, MC and MR per run
    through the evaluation's attacker (:func:`safer_lit.evaluate.read_evaluations`: the
    columns of :data:`safer_lit.evaluate.COLUMNS`, ``form`` and ``forms``). Empty when
    nothing was evaluated.
    """
    from .evaluate import read_evaluations

    # runs with overrides (``safer+xi_adv=0.03``, Table 7) are not their method's main rows
    return read_evaluations(f for f in _eval_files(budget, task, results_root)
                            if "+" not in f.parts[-4])


def _eval_files(budget: str, task: str, results_root: Path | None) -> list[Path]:
    """Every evaluation file at the task's eps under ``results/<budget>/runs/<task>/``, sorted
    (files whose names are not :func:`~safer_lit.evaluate.eval_file_name`'s are no evaluations)."""
    from .envs import get_task
    from .evaluate import parse_eval_file_name

    def named(f: Path) -> bool:
        try:
            return parse_eval_file_name(f.name)["eps"] == float(eps)
        except ValueError:
            return False

    eps = get_task(task).epsilon
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    return [f for f in sorted((root / budget / "runs" / task).glob(f"*/seed*/eval/*_eps{eps:g}_*.csv"))
            if named(f)]


def table2_evaluations(budget: str, task: str, results_root: Path | None = None) -> pd.DataFrame:
    """:func:`load_evaluations` without the Table 3 ablations (``safer-without-*``): their runs
    live beside Table 2's, but they are not Table 2 agents, and the paper's two-lowest-cost
    marks and the claims' rankings are over Table 2's agents only."""
    ev = load_evaluations(budget, task, results_root)
    return ev[~ev.method.isin(ABLATION_METHODS[:3])].reset_index(drop=True)


TABLE7_RUN_FIELDS: tuple[str, ...] = ("mstep.xi_adv", "mstep.beta_tilde_value",
                                      "mstep.beta_tilde_schedule")
"""The config fields :func:`load_runs` attaches by default: Table 7's two knobs and the
schedule that says which one acts (``safer_lit.sweep.TABLE7_KNOB``)."""


def load_runs(budget: str, task: str, results_root: Path | None = None,
              fields: tuple[str, ...] = TABLE7_RUN_FIELDS) -> pd.DataFrame:
    """Per-episode evaluations of every run of ``task`` under ``results/<budget>/runs/``, like
    :func:`load_evaluations` (MC/MR through the evaluation's attacker), plus ``label`` (the run's method folder:
    ``safer+mstep.xi_adv=0.03`` for a run with overrides, whose ``method`` column still says
    ``safer``) and each config field of ``fields`` (paths; the column is the last part of the
    path: ``xi_adv``, ``beta_tilde_value``, ``beta_tilde_schedule`` by default) read from the
    run's ``config.json`` in today's shape (NaN where it has none; a record older than a field
    reads as :func:`safer_lit.configs.normalize` says, e.g. ``beta_tilde_schedule`` ``dual``)."""
    import json

    from .configs import get as config_get, normalize
    from .evaluate import read_evaluations
    from .learners import config_class

    runs: dict[Path, list[Path]] = {}
    for f in _eval_files(budget, task, results_root):
        runs.setdefault(f.parent.parent, []).append(f)
    frames = []
    for run, files in runs.items():
        config = run / "config.json"
        cfg = json.loads(config.read_text()) if config.exists() else {}
        if cfg:
            cfg = normalize(config_class(cfg["method"]), cfg)
        frames.append(read_evaluations(files).assign(label=run.parent.name, **{
            k.rsplit(".", 1)[-1]: config_get(cfg, k, float("nan")) for k in fields}))
    frames = [f for f in frames if not f.empty]
    if not frames:
        return read_evaluations([]).assign(label=None, **{k.rsplit(".", 1)[-1]: None for k in fields})
    return pd.concat(frames, ignore_index=True)


def plain_runs(evals: pd.DataFrame) -> pd.DataFrame:
    """The runs without overrides (method folder = method), e.g. not ``safer+xi_adv=0.03``."""
    return evals[evals.label == evals.method] if "label" in evals.columns else evals


def budget_with_runs(task: str, methods: tuple[str, ...], results_root: Path | None,
                 plain: bool = True) -> tuple[str, pd.DataFrame] | None:
    """The largest non-smoke budget with evaluations of any of ``methods`` on ``task``."""
    for budget in reversed(BUDGET_NAMES):
        if budget == "smoke":
            continue
        ev = load_runs(budget, task, results_root)
        ev = plain_runs(ev) if plain else ev
        if not ev.empty and ev.method.isin(methods).any():
            return budget, ev
    return None


def load_progress(budget: str, task: str, methods: tuple[str, ...],
                  results_root: Path | None = None) -> dict[tuple[str, str, int], Path]:
    """``(task, method, seed) -> run directory`` of every plain run of ``methods`` on ``task``
    under ``results/<budget>/runs/`` that has a ``progress.csv`` (the input of
    :func:`safer_lit.plots.training_cost_frame`)."""
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    runs = {}
    for method in methods:
        for f in sorted((root / budget / "runs" / task / method).glob("seed*/progress.csv")):
            runs[task, method, int(f.parent.name[4:])] = f.parent
    return runs


def read_progress(runs: dict[tuple[str, str, int], Path], columns: tuple[str, ...] = ()
                  ) -> pd.DataFrame:
    """Every ``progress.csv`` row of ``runs`` (:func:`load_progress`'s mapping), with ``task``,
    ``method`` and ``seed`` columns; a file without one of ``columns`` raises ``ValueError``
    naming it. The input of :func:`safer_lit.plots.plot_learning_curves` and
    :func:`safer_lit.plots.training_cost_frame`."""
    if not runs:
        raise ValueError("runs is empty: no progress.csv to read")
    frames = []
    for (task, method, seed), path in runs.items():
        df = pd.read_csv(Path(path) / "progress.csv")
        missing = set(columns) - set(df.columns)
        if missing:
            raise ValueError(f"{path}/progress.csv lacks the columns {sorted(missing)}")
        frames.append(df.assign(task=task, method=method, seed=seed))
    return pd.concat(frames, ignore_index=True)


def _has_runs(budget: str, task: str, methods: tuple[str, ...], require: tuple[str, ...],
              results_root: Path | None) -> bool:
    """A plain run of any of ``methods`` and one of every method of ``require`` on ``task``,
    each with a ``progress.csv`` under ``results/<budget>/runs/``."""
    found = {m for _, m, _ in load_progress(budget, task, (*methods, *require), results_root)}
    return bool(found & set(methods)) and set(require) <= found


def recorded_tasks(budget: str, methods: tuple[str, ...], results_root: Path | None = None,
                   exclude: tuple[str, ...] = (), require: tuple[str, ...] = ()) -> tuple[str, ...]:
    """The tasks, in the paper's order (:data:`safer_lit.envs.TASK_NAMES`), with a committed
    plain run of any of ``methods`` that has a ``progress.csv`` under
    ``results/<budget>/runs/`` (:func:`load_progress`), and one of every method of
    ``require``; without those of ``exclude``. A notebook draws these beside the tasks its
    budget trains: runs of other tasks trained by ``safer-lit sweep --tasks``."""
    from .envs import TASK_NAMES

    return tuple(t for t in TASK_NAMES if t not in exclude
                 and _has_runs(budget, t, methods, require, results_root))


def recorded_budget(task: str, methods: tuple[str, ...], results_root: Path | None = None,
                    require: tuple[str, ...] = ()) -> str | None:
    """The largest budget but ``smoke`` (``paper`` before ``small``) at which ``task`` is one of
    :func:`recorded_tasks` (of ``methods``, with ``require``), or ``None``: the budget of
    ``paper_repro.md``'s Figure 2 rows (its Table 2 sections take, alike, the largest with
    evaluations, :func:`budget_with_runs`), and the records a notebook draws for a task it does
    not train. An unknown ``task`` raises ``ValueError`` naming the valid ones."""
    from .envs import get_task

    get_task(task)
    return next((b for b in reversed(BUDGET_NAMES) if b != "smoke"
                 and _has_runs(b, task, methods, require, results_root)), None)


# -----------------------------------------------------------------------------
# Table 2 / Table 5: natural, MC, MR and their average, with the paper's marks
# -----------------------------------------------------------------------------

def is_failing(value) -> bool:
    """A ``failing`` cell is True only when the 10% rule applied and marked the agent."""
    return value is not None and value == value and bool(value)


def table_value(t: pd.DataFrame, method: str, setting: str, col: str) -> float | None:
    row = t[(t.method == method) & (t.setting == setting)]
    return None if row.empty else float(row[col].iloc[0])


def table2(evals: pd.DataFrame) -> pd.DataFrame:
    """Table 2 / 5 from per-episode evaluations of one task: one row per (method, setting).

    ``average`` pairs the natural, MC and MR episodes with the same seed and episode index
    (evaluation re-seeds episode e identically under every attack) and averages them, so
    its mean is the mean of the three settings' means. Columns: ``reward``, ``reward_std``,
    ``cost``, ``cost_std`` (over episodes and seeds), ``seeds``, ``episodes``, ``failing``
    (natural reward < :data:`FAILING_RATIO` x CVPO-vanilla's; ``None`` without a
    CVPO-vanilla row) and ``shaded`` (among the two lowest-cost non-failing agents of the
    setting, ties broken by higher reward).
    """
    if evals.empty:
        return pd.DataFrame(columns=["method", "setting", "reward", "reward_std", "cost",
                                     "cost_std", "seeds", "episodes", "failing", "shaded"])
    if evals.task.nunique() != 1:
        raise ValueError(f"table2 takes one task's evaluations; got {sorted(evals.task.unique())}")
    ev = evals.rename(columns={"attack": "setting"})[["method", "seed", "episode", "setting",
                                                        "reward", "cost"]]
    wide = ev.pivot_table(index=["method", "seed", "episode"], columns="setting",
                          values=["reward", "cost"])
    have_all = all((m, s) in wide.columns for m in ("reward", "cost") for s in ("natural", "mc", "mr"))
    if have_all:
        avg = pd.DataFrame({m: wide[m][["natural", "mc", "mr"]].mean(axis=1) for m in ("reward", "cost")})
        avg = avg.dropna().reset_index().assign(setting="average")
        ev = pd.concat([ev, avg[ev.columns]], ignore_index=True)
    g = ev.groupby(["method", "setting"])
    out = g[["reward", "cost"]].agg(["mean", "std"])
    out.columns = ["reward", "reward_std", "cost", "cost_std"]
    out["seeds"] = g.seed.nunique()
    out["episodes"] = g.size()
    out = out.reset_index()
    natural = out[out.setting == "natural"].set_index("method").reward
    if "cvpo-vanilla" in natural.index:
        bar = FAILING_RATIO * natural["cvpo-vanilla"]
        failing = {m: bool(r < bar) for m, r in natural.items()}
        out["failing"] = out.method.map(failing)
    else:
        out["failing"] = None
    out["shaded"] = False
    for setting, rows in out.groupby("setting"):
        ok = rows[~rows.failing.map(is_failing)]   # None: no rule, nobody excluded
        ranked = ok.sort_values(["cost", "reward"], ascending=[True, False])
        out.loc[ranked.index[:SHADED], "shaded"] = True
    order = {s: i for i, s in enumerate(TABLE2_SETTINGS)}
    return out.sort_values(["method", "setting"], key=lambda c: c.map(order) if c.name == "setting"
                           else c).reset_index(drop=True)


# -----------------------------------------------------------------------------
# The paper's rows in the same form, and ours beside them
# -----------------------------------------------------------------------------

def paper_table2_form(task: str) -> pd.DataFrame:
    """The paper's Tables 5, 6 and 8 for ``task`` in :func:`table2`'s form (``method, setting,
    reward, reward_std, cost, cost_std, failing``), ``failing`` by the same 10% rule applied to
    the paper's own CVPO-vanilla. Full SAFER's rows are Table 8's (its ablation runs)."""
    from . import paper

    t8, t5, t6 = paper.table8(), paper.table5(), paper.table6()
    parts = [t8[t8.task == task], t5[(t5.task == task) & ~t5.method.isin(set(t8.method))],
             t6[(t6.task == task) & (t6.method == "adv-em-cvpo")]]
    tidy = pd.concat(parts, ignore_index=True)
    wide = tidy.pivot_table(index=["method", "setting"], columns="metric", values=["mean", "std"])
    out = pd.DataFrame({"reward": wide[("mean", "reward")], "reward_std": wide[("std", "reward")],
                        "cost": wide[("mean", "cost")], "cost_std": wide[("std", "cost")]})
    out = out.reset_index()
    natural = out[out.setting == "natural"].set_index("method").reward
    bar = FAILING_RATIO * natural.get("cvpo-vanilla", float("nan"))
    out["failing"] = out.method.map({m: bool(r < bar) for m, r in natural.items()})
    return out


def mean_std(mean: float, std: float) -> str:
    return f"{mean:.1f} ± {std:.1f}" if std == std else f"{mean:.1f}"


def compare_with_paper(t: pd.DataFrame, task: str, methods: tuple[str, ...]) -> pd.DataFrame:
    """Rows of :func:`table2` for ``methods`` beside the paper's (mean ± std), one per
    (method, setting); ★ marks a failing agent by the 10% rule."""
    ref = paper_table2_form(task).set_index(["method", "setting"])
    rows = []
    order = {m: i for i, m in enumerate(methods)}
    sub = t[t.method.isin(methods)]
    sub = sub.iloc[sorted(range(len(sub)), key=lambda i: order[sub.method.iloc[i]])]
    for r in sub.itertuples():
        key = (r.method, r.setting)
        p = ref.loc[key] if key in ref.index else None
        rows.append({"method": r.method + (" ★" if is_failing(r.failing) else ""),
                     "setting": r.setting, "seeds": r.seeds, "episodes": r.episodes,
                     "reward": mean_std(r.reward, r.reward_std), "cost": mean_std(r.cost, r.cost_std),
                     "paper reward": "-" if p is None else mean_std(p.reward, p.reward_std),
                     "paper cost": "-" if p is None else mean_std(p.cost, p.cost_std)})
    cols = ["method", "setting", "seeds", "episodes", "reward", "cost", "paper reward", "paper cost"]
    return pd.DataFrame(rows, columns=cols)


def write_episodes(evals: pd.DataFrame, path: Path) -> pd.DataFrame:
    """The per-episode evaluations in the columns of :data:`safer_lit.evaluate.COLUMNS`, in
    that order, also written to the CSV file ``path`` (a notebook's result file)."""
    from .evaluate import COLUMNS

    missing = [c for c in COLUMNS if c not in evals.columns]
    if missing:
        raise ValueError(f"evaluations lack the columns {missing}; they need {list(COLUMNS)}")
    episodes = evals[list(COLUMNS)]
    episodes.to_csv(path, index=False)
    return episodes


def evaluation_means(evals: pd.DataFrame) -> pd.DataFrame:
    """Mean reward and cost per (task, method, attack), over episodes and seeds, rounded to
    two decimals: columns ``reward`` and ``cost`` (``.unstack("attack")`` for one row per
    agent)."""
    return evals.groupby(["task", "method", "attack"])[["reward", "cost"]].mean().round(2)


def table2_beside_paper(evals: pd.DataFrame) -> pd.DataFrame:
    """Table 2 / 5 of every task in ``evals`` beside the paper's rows: :func:`table2` (★ and
    the average) through :func:`compare_with_paper`, with the methods in the order they
    first appear, one block per task under the task's paper name."""
    from .envs import get_task

    blocks = {}
    for task in dict.fromkeys(evals.task):
        t = table2(evals[evals.task == task])
        blocks[get_task(task).paper_name] = compare_with_paper(t, task, tuple(dict.fromkeys(t.method)))
    if not blocks:
        return pd.DataFrame()
    return pd.concat(blocks, names=["task", None])


# -----------------------------------------------------------------------------
# The defaults behind the off-policy rows (issue 20's re-runs)
# -----------------------------------------------------------------------------

def _era_text(era: str) -> str:
    from .configs import ADOPTED

    return {"adopted": f"the adopted defaults (`configs.ADOPTED`: pi_theta_i held for an epoch, "
                       f"beta-tilde fixed at {ADOPTED['mstep.beta_tilde_value']:g}, the fused "
                       f"M-step and Adam)",
            "predated": "the defaults before those (`configs.PREDATED`: pi_theta_i copied before "
                        "every update, beta-tilde by Eq. (65), the term-by-term M-step)",
            "neither": "neither the adopted defaults nor the earlier ones"}[era]


ERAS: tuple[str, ...] = ("adopted", "predated", "neither")
"""The values of :func:`safer_lit.configs.defaults_era` for an off-policy run, in print order."""


def run_defaults(budget: str, task: str, methods: tuple[str, ...],
                 results_root: Path | None = None, overrides: bool = False,
                 ignore: tuple[str, ...] = ()) -> pd.DataFrame:
    """One row per evaluated off-policy run of ``methods`` on ``task`` under
    ``results/<budget>/runs/`` (a run with an evaluation file at the task's eps, as the tables
    read them): ``label``, ``method``, ``seed`` and ``era`` (:func:`safer_lit.configs.defaults_era`
    of its ``config.json``, not comparing the paths of ``ignore``). Runs with overrides
    (``safer+mstep.xi_adv=0.03``) only if ``overrides``; on-policy runs, which
    :data:`~safer_lit.configs.ADOPTED` does not cover, never."""
    import json

    from .configs import defaults_era, normalize
    from .learners import config_class

    rows = []
    for run in sorted({f.parent.parent for f in _eval_files(budget, task, results_root)}):
        config = run / "config.json"
        if ("+" in run.parent.name and not overrides) or not run.name[4:].isdigit() \
                or not config.exists():
            continue
        values = json.loads(config.read_text())
        if values.get("method") not in methods:      # also an unknown method: not a table's
            continue
        cls = config_class(values["method"])
        era = defaults_era(cls.__name__, normalize(cls, values), ignore)
        if era is not None:
            rows.append({"label": run.parent.name, "method": values["method"],
                         "seed": int(run.name[4:]), "era": era})
    return pd.DataFrame(rows, columns=["label", "method", "seed", "era"])


def defaults_text(runs: pd.DataFrame) -> str:
    """Which off-policy defaults the runs of :func:`run_defaults` were trained at, in words:
    per set, the runs and, when the rows mix sets, how many of each label; "" when none."""
    if runs.empty:
        return ""
    eras = [e for e in ERAS if e in set(runs.era)]

    def n_runs(n: int, every: bool = False) -> str:
        return f"{'all ' if every and n > 1 else ''}{n} off-policy run{'s' if n > 1 else ''}"

    if len(eras) == 1:
        return f"Off-policy configuration: {_era_text(eras[0])}, on {n_runs(len(runs), True)}."
    clauses = []
    for era in eras:
        g = runs[runs.era == era]
        labels = ", ".join(f"{label} {len(r)}" for label, r in g.groupby("label"))
        clauses.append(f"{_era_text(era)} on {n_runs(len(g))} ({labels})")
    return ("Off-policy configuration: " + "; ".join(clauses) + ". **These rows mix "
            "configurations**: issue 20's re-runs replace each table's records when all its "
            "seeds are done.")


# -----------------------------------------------------------------------------
# The attacker behind the MC and MR numbers (issue 26)
# -----------------------------------------------------------------------------

def attacker_runs(evals: pd.DataFrame) -> pd.DataFrame:
    """One row per run and attack (``mc``, ``mr``) of evaluations read by
    :func:`safer_lit.evaluate.read_evaluations` (or a loader here): the run's columns,
    ``attack``, ``forms`` (the forms compared, with their steps) and ``form`` (the strongest)."""
    from .evaluate import FORM_ATTACKS

    keys = [c for c in ("task", "label", "method", "seed", "eps") if c in evals.columns]
    if "forms" not in evals.columns:
        return pd.DataFrame(columns=[*keys, "attack", "forms", "form"])
    att = evals[evals.attack.isin(FORM_ATTACKS) & evals.forms.notna()]
    return (att.groupby([*keys, "attack"], sort=False, dropna=False)[["forms", "form"]].first()
            .reset_index())


def _won(runs: pd.DataFrame) -> str:
    """``"sign on 3 and adam on 1"``: how many of ``runs`` each form won, most first."""
    from .evaluate import CHEAPEST_FIRST

    counts = runs.form.value_counts()
    order = sorted(counts.index, key=lambda f: (-counts[f], CHEAPEST_FIRST.index(f)))
    parts = [f"{f} on {counts[f]}" for f in order]
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " and " + parts[-1]


def attacker_text(evals: pd.DataFrame, per_method: bool = False) -> str:
    """Which attacker produced the MC/MR numbers of ``evals`` (:func:`attacker_runs`), in words:
    for each set of forms compared, the forms with their source and steps, the runs, and which
    form was the strongest on how many runs under MC and MR. ``per_method``: also a line with the
    strongest form per method, where runs compared more than one."""
    from .evaluate import ADOPTED_FORMS, forms_text

    runs = attacker_runs(evals)
    if runs.empty:
        return "MC/MR attacker: no MC/MR evaluations."
    keys = [c for c in runs.columns if c not in ("attack", "forms", "form")]
    sets = sorted(runs.groupby("forms", sort=False), key=lambda s: -len(s[0].split()))   # most first
    clauses = []
    for forms, g in sets:
        n = len(g[keys].drop_duplicates())
        where = f"on {'all ' if len(sets) == 1 and n > 1 else ''}{n} run{'s' if n > 1 else ''}"
        if len(forms.split()) == 1:
            clauses.append(f"{forms_text(forms)} only, {where}")
        else:
            won = "; ".join(f"under {a.upper()} {_won(r)}" for a, r in g.groupby("attack"))
            clauses.append(f"per run the strongest of {forms_text(forms)}, {where} (strongest "
                           f"{won})")
    text = "MC/MR attacker: " + "; ".join(clauses) + "."
    adopted = sorted(ADOPTED_FORMS)
    older = [forms for forms, _ in sets if sorted(p.split(":")[0] for p in forms.split()) != adopted]
    if older:
        names = ADOPTED_FORMS[0] if len(ADOPTED_FORMS) == 1 else \
            "the strongest of " + ", ".join(ADOPTED_FORMS[:-1]) + " and " + ADOPTED_FORMS[-1]
        who = "These runs were" if len(sets) == 1 else \
            f"The runs read with {' or '.join(forms_text(f) for f in older)} were"
        text += (f" {who} evaluated before issue 26 adopted, per run, {names} "
                 f"(`evaluate.ADOPTED_FORMS`).")
    several = runs[runs.forms.str.contains(" ")]
    if per_method and not several.empty:
        text += " Strongest form per method: " + "; ".join(
            f"{m} " + ", ".join(f"{a.upper()} {_won(r)}" for a, r in g.groupby("attack"))
            for m, g in several.groupby("method")) + "."
    return text


# -----------------------------------------------------------------------------
# Table 7: the worst case over MC and MR at each xi-tilde
# -----------------------------------------------------------------------------

def table7_worst_case(evals: pd.DataFrame, bar: float | None = None,
                      by: str = "xi_adv") -> pd.DataFrame:
    """Table 7 from SAFER's per-episode evaluations with a ``by`` column, the knob (``xi_adv``,
    or ``beta_tilde_value`` at the adopted defaults): per value, the worst-case setting (the
    one of MC and MR with the higher mean cost, MC on a tie), its reward and cost (mean and
    std over episodes and seeds), and the natural reward. ``failing`` is the 10% rule,
    natural reward below ``bar`` (:func:`failing_bar`), or ``None`` without a bar. The first
    column is ``by``; rows are sorted by it.

    The paper: "the worst case cost is the maximum cost under MC and MR attackers and the
    worst case reward is the corresponding reward".
    """
    if not isinstance(by, str) or by not in evals.columns:
        raise ValueError(f"table7_worst_case groups by a column of the evaluations; got "
                         f"by={by!r}, columns are {list(evals.columns)}")
    cols = [by, "worst", "reward", "reward_std", "cost", "cost_std", "natural_reward",
            "seeds", "episodes", "failing"]
    ev = evals[evals.method == "safer"] if "method" in evals.columns else evals
    rows = []
    for value, g in ev.groupby(by):
        per_attack = g.groupby("attack")
        if not {"mc", "mr"} <= set(per_attack.groups):
            continue
        means = per_attack.cost.mean()
        worst = "mc" if means["mc"] >= means["mr"] else "mr"
        w = g[g.attack == worst]
        nat = g[g.attack == "natural"].reward
        rows.append({by: float(value), "worst": worst, "reward": w.reward.mean(),
                     "reward_std": w.reward.std(), "cost": w.cost.mean(), "cost_std": w.cost.std(),
                     "natural_reward": nat.mean() if len(nat) else float("nan"),
                     "seeds": w.seed.nunique(), "episodes": len(w),
                     "failing": None if bar is None else bool(nat.mean() < bar)})
    return pd.DataFrame(rows, columns=cols).sort_values(by).reset_index(drop=True)


MEASURED_XI_COLUMN = "mstep_kl_adv"
"""The ``progress.csv`` column whose mean after the eps ramp is a run's measured xi-tilde: the
adversarial KL of Eq. (8) the M-step met, per epoch."""


def measured_xi_adv(run: str | Path) -> float:
    """The xi-tilde a run meets (Table 7 at the adopted defaults): the mean of its
    ``progress.csv`` column :data:`MEASURED_XI_COLUMN` over the epochs after the eps ramp
    (Eq. 67) has reached its full size, epoch ``start + ramp + 1`` to the last, ``start`` and
    ``ramp`` the run's ``attack.start`` and ``attack.ramp`` from its ``config.json`` (either
    shape: today's nested one, or the flat ``eps_start`` / ``eps_ramp`` of old records, read by
    :func:`safer_lit.configs.normalize`). Raises ``FileNotFoundError`` for a missing file and
    ``ValueError`` for a missing column, no epoch after the ramp, or a missing value there."""
    import json

    from .configs import get as config_get, normalize
    from .learners import config_class

    run = Path(run)
    config, progress = run / "config.json", run / "progress.csv"
    for f in (config, progress):
        if not f.exists():
            raise FileNotFoundError(f"{f} does not exist: the measured xi-tilde of a run needs "
                                    f"its config.json (the eps schedule) and progress.csv")
    values = json.loads(config.read_text())
    if "method" not in values:
        raise ValueError(f"{config} names no method, so its config cannot be read")
    cfg = normalize(config_class(values["method"]), values)
    start, ramp = config_get(cfg, "attack.start"), config_get(cfg, "attack.ramp")
    log = pd.read_csv(progress)
    missing = [c for c in ("epoch", MEASURED_XI_COLUMN) if c not in log.columns]
    if missing:
        raise ValueError(f"{progress} has no column {missing[0]!r}, which the measured xi-tilde "
                         f"reads (an off-policy run's log); its columns are {list(log.columns)}")
    first = int(start) + int(ramp) + 1
    after = log[log.epoch >= first]
    if after.empty:
        last = "none" if log.empty else f"{int(log.epoch.max())}"
        raise ValueError(f"{progress}: no epoch after the eps ramp; the measured xi-tilde "
                         f"averages epochs {first} (attack.start {start} + attack.ramp {ramp} + 1) "
                         f"to the last, and the last epoch logged is {last}")
    gaps = after.epoch[after[MEASURED_XI_COLUMN].isna()]
    if len(gaps):
        raise ValueError(f"{progress}: {MEASURED_XI_COLUMN} is missing at epoch(s) "
                         f"{[int(e) for e in gaps]} after the eps ramp")
    return float(after[MEASURED_XI_COLUMN].mean())


def table7_beta_tilde(evals: pd.DataFrame, runs: pd.DataFrame,
                      bar: float | None = None) -> pd.DataFrame:
    """Table 7 at the adopted defaults: :func:`table7_worst_case` by ``beta_tilde_value``, with
    the xi-tilde each value meets. ``evals``: SAFER's per-episode evaluations of one task with
    ``label``, ``seed`` and ``beta_tilde_value`` columns (:func:`load_runs`); ``runs``: a row
    per run with ``label``, ``seed`` and ``path``, its run directory (``sweep.collect``'s
    ``runs``; ``task`` too if both have it), of which each run of ``evals`` needs one.

    Adds, per beta-tilde, ``measured_xi_adv`` (the mean over seeds of each run's
    :func:`measured_xi_adv`), ``measured_xi_adv_std`` (their std; NaN for one seed) and
    ``measured_xi_adv_by_seed`` (``{seed: value}``), after the ``beta_tilde_value`` column."""
    need = {"label", "seed", "beta_tilde_value"} - set(evals.columns)
    if need:
        raise ValueError(f"table7_beta_tilde needs the evaluation columns {sorted(need)} "
                         f"(tables.load_runs attaches beta_tilde_value); got {list(evals.columns)}")
    need = {"label", "seed", "path"} - set(runs.columns)
    if need:
        raise ValueError(f"table7_beta_tilde needs the run columns {sorted(need)}; got "
                         f"{list(runs.columns)}")
    ev = evals[evals.method == "safer"] if "method" in evals.columns else evals
    w = table7_worst_case(ev, bar, by="beta_tilde_value")
    keys = ["task", "label", "seed"] if "task" in ev.columns and "task" in runs.columns \
        else ["label", "seed"]
    per_run = ev.groupby(keys, sort=True).beta_tilde_value.first().reset_index()
    # two folders of one beta-tilde and seed (a label in two spellings) would count one seed twice
    same = [*keys[:-2], "beta_tilde_value", "seed"]
    twice = per_run[per_run.duplicated(same, keep=False)]
    if len(twice):
        first = twice.iloc[0]
        labels = sorted(twice[(twice[same] == first[same]).all(axis=1)].label)
        raise ValueError(f"beta-tilde {first.beta_tilde_value:g}, seed {first.seed} has two "
                         f"runs, in {labels}; keep one (tools/reruns.py promote replaces a "
                         f"record in its own folder)")
    paths = runs.drop_duplicates(keys).set_index(keys).path
    absent = [k for k in per_run[keys].itertuples(index=False, name=None) if k not in paths.index]
    if absent:
        raise ValueError(f"no run directory for {absent[0]} among the runs given "
                         f"({len(paths)} of them); table7_beta_tilde measures each run's xi-tilde")
    per_run["measured_xi_adv"] = [measured_xi_adv(paths.loc[k]) for k in
                                  per_run[keys].itertuples(index=False, name=None)]
    front = ["beta_tilde_value", "measured_xi_adv", "measured_xi_adv_std", "measured_xi_adv_by_seed"]
    stats = pd.DataFrame([{"beta_tilde_value": float(b), "measured_xi_adv": r.measured_xi_adv.mean(),
                           "measured_xi_adv_std": r.measured_xi_adv.std(),
                           "measured_xi_adv_by_seed": dict(zip(map(int, r.seed),
                                                               map(float, r.measured_xi_adv)))}
                          for b, r in per_run.groupby("beta_tilde_value")], columns=front)
    w = w.merge(stats, on="beta_tilde_value", how="left")
    return w[front + [c for c in w.columns if c not in front]].reset_index(drop=True)


def failing_bar(evals: pd.DataFrame) -> float | None:
    """The 10% rule's bar for one task's evaluations: :data:`FAILING_RATIO` x the natural
    reward of the plain CVPO-vanilla runs, or ``None`` without one."""
    cv = plain_runs(evals).query("method == 'cvpo-vanilla' and attack == 'natural'").reward
    return FAILING_RATIO * float(cv.mean()) if len(cv) else None
