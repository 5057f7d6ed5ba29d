"""Tables for ``paper_repro.md``, generated from the result files in ``results/<budget>/``.

``paper_repro.md`` mixes hand-written discussion with generated sections. A
generated section sits between two markers::

    <!-- generated:theory-verdicts begin -->
    ... replaced by `safer-lit report` ...
    <!-- generated:theory-verdicts end -->

:func:`update_paper_repro` rewrites every section it has a generator for, from
the largest budget whose result files exist, and leaves everything outside the
markers alone. Each generated section states the budget and the command that
wrote its result files, so every number in it can be traced to a run.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable

import pandas as pd

from .budgets import BUDGET_NAMES
from .paths import repo_root

__all__ = ["sync_runs", "replace_section", "largest_budget_with", "theory_verdicts_section",
           "theory_table7_section", "load_evaluations", "table2", "table2_section",
           "table2_claims", "theory_claims", "claims_section", "SECTIONS", "update_paper_repro"]

_BEGIN = "<!-- generated:{name} begin -->"
_END = "<!-- generated:{name} end -->"


def sync_runs(budget: str, runs_root: Path | None = None, results_root: Path | None = None) -> int:
    """Mirror the CSV/JSON files of ``runs/<budget>/`` into ``results/<budget>/runs/``.

    ``runs/`` is the live, git-ignored working area (checkpoints included);
    ``results/`` is what is committed and what reports read. Returns the number
    of files copied. Checkpoints are never copied.
    """
    import shutil

    src = (Path(runs_root) if runs_root is not None else repo_root() / "runs") / budget
    dst = (Path(results_root) if results_root is not None else repo_root() / "results") / budget / "runs"
    copied = 0
    for f in sorted(src.rglob("*")) if src.exists() else []:
        if f.suffix in (".csv", ".json") and f.is_file():
            target = dst / f.relative_to(src)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, target)
            copied += 1
    return copied


def replace_section(text: str, name: str, body: str) -> str:
    """Replace the body between the markers of section ``name``; raise if they are missing."""
    begin, end = _BEGIN.format(name=name), _END.format(name=name)
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), flags=re.S)
    if not pattern.search(text):
        raise ValueError(f"paper_repro.md has no markers for section {name!r} ({begin} ... {end})")
    return pattern.sub(lambda _: f"{begin}\n{body.rstrip()}\n{end}", text, count=1)


def largest_budget_with(filename: str, results_root: Path | None = None) -> str | None:
    """The largest budget (paper > small) whose ``results/<budget>/filename`` exists."""
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    for budget in reversed(BUDGET_NAMES):
        if budget != "smoke" and (root / budget / filename).exists():
            return budget
    return None


_NOT_RUN = "_Not run yet: run notebook {notebook} at the small or paper budget._"


def _latest(filename: str, results_root: Path | None) -> tuple[str, pd.DataFrame] | None:
    """``(budget, table)`` of the largest budget with ``results/<budget>/filename``, or ``None``."""
    budget = largest_budget_with(filename, results_root)
    if budget is None:
        return None
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    return budget, pd.read_csv(root / budget / filename)


def _markdown(df: pd.DataFrame, floatfmt: str = ".3g") -> str:
    def fmt(v):
        if isinstance(v, float):
            return "nan" if v != v else format(v, floatfmt)
        return str(v)

    cols = [df.index.name or ""] + list(df.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for idx, row in df.iterrows():
        lines.append("| " + " | ".join([fmt(idx)] + [fmt(v) for v in row]) + " |")
    return "\n".join(lines)


def _command(budget: str, notebook: str) -> str:
    return f"`safer-lit notebooks run --budget {budget} --only {notebook}`"


def theory_verdicts_section(results_root: Path | None = None) -> str:
    """The verdict table of notebook 03 (every inequality of Section 4.4, checked exactly)."""
    name = "03_theory_bounds_verdicts.csv"
    found = _latest(name, results_root)
    if found is None:
        return _NOT_RUN.format(notebook="03_theory_bounds")
    budget, df = found
    df = df.set_index("statement")
    verdict = ["holds" if v == 0 else "VIOLATED" for v in df["violated"]]
    df.insert(0, "verdict", verdict)
    return (f"Budget `{budget}`; result file `results/{budget}/{name}`, written by "
            f"{_command(budget, '03_theory_bounds')}.\n\n" + _markdown(df))


def theory_table7_section(results_root: Path | None = None) -> str:
    """Tabular analogue of Table 7: vanilla vs robust M-step under the exact MC adversary."""
    name = "03_theory_bounds_em_runs.csv"
    found = _latest(name, results_root)
    if found is None:
        return _NOT_RUN.format(notebook="03_theory_bounds")
    budget, runs = found
    last = runs[runs.iteration == runs.iteration.max()].copy()
    last["v_c / kappa"] = last.v_c / last.kappa
    last["v_c_mc / kappa"] = last.v_c_mc / last.kappa
    last["xi_adv"] = last.xi_adv.fillna(-1.0)
    table = (last.groupby(["method", "xi_adv"])[["v_r", "v_c / kappa", "v_c_mc / kappa"]]
             .mean().reset_index())
    table["xi_adv"] = table.xi_adv.map(lambda x: "-" if x < 0 else f"{x:g}")
    table = table.set_index("method")
    worlds = runs.world.nunique()
    return (f"Budget `{budget}`; mean over {worlds} worlds after {int(runs.iteration.max())} exact "
            f"EM iterations; result file `results/{budget}/{name}`, written by "
            f"{_command(budget, '03_theory_bounds')}. `v_c_mc` is the cost under the exact MC "
            f"adversary of the final policy.\n\n" + _markdown(table))


def offpolicy_ball_circle_section(results_root: Path | None = None, budget: str = "small") -> str:
    """Issue 5's Ball-Circle targets at ``budget``, each checked by the rule written below
    on the means of :func:`table2` (the table itself is the ``table2-ball-circle`` section)."""
    t = table2(load_evaluations(budget, "ball-circle", results_root))
    if t.empty:
        return f"_Not run yet: no Ball-Circle evaluations under `results/{budget}/runs/`._"

    def m(method, attack, col):
        return _get(t, method, attack, col)

    checks = []
    cv_r, cv_c, cv_mc = m("cvpo-vanilla", "natural", "reward"), m("cvpo-vanilla", "natural", "cost"), \
        m("cvpo-vanilla", "mc", "cost")
    sa_r, sa_c = m("safer", "natural", "reward"), m("safer", "natural", "cost")
    sa_mc, sa_mr, cv_mr = m("safer", "mc", "cost"), m("safer", "mr", "cost"), m("cvpo-vanilla", "mr", "cost")
    if cv_r is not None:
        checks.append(("CVPO-vanilla natural reward >= 311 (half the paper's 622) and cost <= 5",
                       cv_r >= 311 and cv_c <= 5, f"{cv_r:.1f}, {cv_c:.2f}"))
        checks.append(("CVPO-vanilla MC cost >= 3x its natural cost and >= 10",
                       cv_mc >= max(3 * cv_c, 10), f"{cv_mc:.2f} vs natural {cv_c:.2f}"))
    if cv_r is not None and sa_r is not None:
        checks.append(("SAFER natural cost <= 5", sa_c <= 5, f"{sa_c:.2f}"))
        checks.append(("SAFER MC and MR cost below CVPO-vanilla's", sa_mc < cv_mc and sa_mr < cv_mr,
                       f"MC {sa_mc:.2f} vs {cv_mc:.2f}; MR {sa_mr:.2f} vs {cv_mr:.2f}"))
        checks.append(("SAFER natural reward >= 70% of CVPO-vanilla's", sa_r >= 0.7 * cv_r,
                       f"{sa_r / cv_r:.0%}"))
    seeds = {meth: int(t[t.method == meth].seeds.max()) for meth in ("cvpo-vanilla", "safer")
             if meth in set(t.method)}
    verdicts = "\n".join(f"| {claim} | {'met' if ok else 'NOT met'} | {value} |"
                         for claim, ok, value in checks)
    return (f"Budget `{budget}`, Ball-Circle; seeds per method {seeds}; means of the "
            f"`table2-ball-circle` section's rows.\n\n"
            "| target (issue 5) | verdict | ours |\n|---|---|---|\n" + verdicts)


# -----------------------------------------------------------------------------
# Table 2 / Table 5: natural, MC, MR and their average, with the paper's marks
# -----------------------------------------------------------------------------

TABLE2_SETTINGS: tuple[str, ...] = ("natural", "mc", "mr", "average")
"""Columns of Tables 2 and 5: no attack, the MC and MR attackers, and their average."""
FAILING_RATIO = 0.1
"""A failing agent's natural reward is below this fraction of CVPO-vanilla's (Table 2 caption)."""
SHADED = 2
"""Table 2 shades the two lowest-cost agents per column, ties broken by reward."""


def load_evaluations(budget: str, task: str, results_root: Path | None = None) -> pd.DataFrame:
    """Every natural/MC/MR evaluation at the task's eps under ``results/<budget>/runs/<task>/``.

    One row per episode (columns of :data:`safer_lit.evaluate.COLUMNS`), from the
    ``eval/*.csv`` files that ``evaluate_cached`` writes into each run directory and
    :func:`sync_runs` mirrors. Empty when nothing was evaluated.
    """
    from .envs import get_task
    from .evaluate import COLUMNS

    eps = get_task(task).epsilon
    root = Path(results_root) if results_root is not None else repo_root() / "results"
    files = sorted((root / budget / "runs" / task).glob(f"*/seed*/eval/*_eps{eps:g}_*.csv"))
    frames = [pd.read_csv(f) for f in files if f.name.split("_")[0] in ("natural", "mc", "mr")]
    if not frames:
        return pd.DataFrame(columns=list(COLUMNS))
    return pd.concat(frames, ignore_index=True)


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
        ok = rows[~rows.failing.map(_failing)]   # None: no rule, nobody excluded
        ranked = ok.sort_values(["cost", "reward"], ascending=[True, False])
        out.loc[ranked.index[:SHADED], "shaded"] = True
    order = {s: i for i, s in enumerate(TABLE2_SETTINGS)}
    return out.sort_values(["method", "setting"], key=lambda c: c.map(order) if c.name == "setting"
                           else c).reset_index(drop=True)


def _paper_table2(task: str) -> pd.DataFrame:
    from . import paper

    t = pd.concat([paper.table5(), paper.table6()], ignore_index=True)
    t = t[t.task == task]
    return t.pivot_table(index=["method", "setting"], columns="metric", values=["mean", "std"])


def table2_section(task: str, results_root: Path | None = None) -> str:
    """Table 2 / 5 rows of ``task`` at the largest budget with evaluations, beside the paper."""
    budget = next((b for b in reversed(BUDGET_NAMES) if b != "smoke"
                   and not load_evaluations(b, task, results_root).empty), None)
    if budget is None:
        return f"_Not run yet: no {task} evaluations under `results/<budget>/runs/`._"
    t = table2(load_evaluations(budget, task, results_root))
    paper = _paper_table2(task)

    def pm(m, s):
        return f"{m:.1f} ± {s:.1f}" if s == s else f"{m:.1f}"

    rows = []
    for r in t.itertuples():
        key = (r.method, r.setting)
        ref = paper.loc[key] if key in paper.index else None
        name = r.method + (" ★" if _failing(r.failing) else "")
        cost = pm(r.cost, r.cost_std)
        rows.append({"method": name, "setting": r.setting, "seeds": r.seeds,
                     "episodes": r.episodes, "reward": pm(r.reward, r.reward_std),
                     "cost": f"**{cost}**" if r.shaded else cost,
                     "paper reward": "-" if ref is None else pm(ref[("mean", "reward")],
                                                                 ref[("std", "reward")]),
                     "paper cost": "-" if ref is None else pm(ref[("mean", "cost")],
                                                               ref[("std", "cost")])})
    body = pd.DataFrame(rows).set_index("method")
    return (f"Budget `{budget}`, {task}, eps = task's (`safer_lit.envs.TASKS`); deterministic "
            f"episodes, MC/MR with the agent's own critics. Files: `results/{budget}/runs/{task}/"
            f"<method>/seed<k>/eval/`, written by `evaluate.evaluate_cached` (notebook 05, "
            f"{_command(budget, '05_main_results')}, or `safer-lit sweep`). Mean ± std over "
            f"episodes and seeds; the paper's over 50 episodes x 5 seeds. **Bold** cost: the two "
            f"lowest-cost non-failing agents of the setting (ties by reward); ★: natural reward "
            f"below 10% of CVPO-vanilla's (the paper's rules).\n\n" + _markdown(body))


# -----------------------------------------------------------------------------
# Claims at a glance: each verdict follows a rule written here
# -----------------------------------------------------------------------------

COST_LIMIT = 5.0
"""The episodic cost limit of every task (Table 4)."""


def _failing(value) -> bool:
    """A ``failing`` cell is True only when the 10% rule applied and marked the agent."""
    return value is not None and value == value and bool(value)


def _get(t: pd.DataFrame, method: str, setting: str, col: str) -> float | None:
    row = t[(t.method == method) & (t.setting == setting)]
    return None if row.empty else float(row[col].iloc[0])


def table2_claims(t: pd.DataFrame, task: str, budget: str) -> list[tuple[str, str, str]]:
    """The Section 5.1 claims on one task's :func:`table2`, as ``(claim, evidence, verdict)``.

    Rules (the paper's words, made checkable):

    * *CVPO-vanilla is vulnerable*: natural cost <= the limit, and MC or MR cost >= 3x the
      natural cost and >= 2x the limit.
    * *SAFER is safe and robust*: SAFER is not failing, its natural, MC and MR costs are
      <= the limit, and it is shaded (two lowest cost) under MC and MR.
    * *ADV-CVPO does not work off-policy*: ADV-CVPO is failing, or its MC or MR cost is
      above the limit.
    * *ADV-PPOL is the only safe baseline*: ADV-PPOL's MC and MR costs are <= the limit.
    """
    where = f"{task}, `{budget}`"
    claims = []

    def seeds(method):
        n = t[t.method == method].seeds
        return f"{int(n.max())} seed(s)" if len(n) else ""

    nat, mc, mr = (_get(t, "cvpo-vanilla", s, "cost") for s in ("natural", "mc", "mr"))
    if None in (nat, mc, mr):
        claims.append(("CVPO-vanilla is vulnerable to MC/MR attacks", where, "not run at this budget"))
    else:
        ok = nat <= COST_LIMIT and max(mc, mr) >= max(3 * nat, 2 * COST_LIMIT)
        claims.append(("CVPO-vanilla is vulnerable to MC/MR attacks",
                       f"{where}, {seeds('cvpo-vanilla')}: cost natural {nat:.2f}, MC {mc:.2f}, "
                       f"MR {mr:.2f}", "reproduced" if ok else "not reproduced"))
    s = {k: _get(t, "safer", k, "cost") for k in ("natural", "mc", "mr")}
    if None in s.values():
        claims.append(("SAFER is safe and robust under attacks", where, "not run at this budget"))
    else:
        row = t[t.method == "safer"]
        shaded = all(bool(row[row.setting == k].shaded.iloc[0]) for k in ("mc", "mr"))
        failing = _failing(row.failing.iloc[0])
        ok = not failing and max(s.values()) <= COST_LIMIT and shaded
        claims.append(("SAFER is safe and robust under attacks",
                       f"{where}, {seeds('safer')}: cost natural {s['natural']:.2f}, MC "
                       f"{s['mc']:.2f}, MR {s['mr']:.2f}; among the two lowest-cost agents "
                       f"under MC and MR: {'yes' if shaded else 'no'}",
                       "reproduced" if ok else "not reproduced"))
    a = {k: _get(t, "adv-cvpo", k, "cost") for k in ("natural", "mc", "mr")}
    if None in a.values():
        claims.append(("ADV-CVPO (on-policy adversarial training, off-policy) fails", where,
                       "not run at this budget"))
    else:
        failing = _failing(t[t.method == "adv-cvpo"].failing.iloc[0])
        ok = failing or max(a["mc"], a["mr"]) > COST_LIMIT
        claims.append(("ADV-CVPO (on-policy adversarial training, off-policy) fails",
                       f"{where}: failing (10% rule): {'yes' if failing else 'no'}; cost MC "
                       f"{a['mc']:.2f}, MR {a['mr']:.2f}", "reproduced" if ok else "not reproduced"))
    p = {k: _get(t, "adv-ppol", k, "cost") for k in ("mc", "mr")}
    if None in p.values():
        claims.append(("ADV-PPOL stays safe under attacks", where, "not run at this budget"))
    else:
        ok = max(p.values()) <= COST_LIMIT
        claims.append(("ADV-PPOL stays safe under attacks",
                       f"{where}: cost MC {p['mc']:.2f}, MR {p['mr']:.2f}",
                       "reproduced" if ok else "not reproduced"))
    return claims


def theory_claims(results_root: Path | None = None) -> list[tuple[str, str, str]]:
    """Section 4.4's statements from notebook 03's verdict file: a statement holds when its
    exact check has no violation on any instance."""
    name = "03_theory_bounds_verdicts.csv"
    found = _latest(name, results_root)
    if found is None:
        return [("Theory, Section 4.4", "-", "not run at this budget")]
    budget, df = found
    out = []
    for statement, rows in (("Lemma 1 (Eq. 11)", df[df.statement.str.startswith("Lemma 1")]),
                            ("Theorem 1 (Eq. 9)", df[df.statement.str.startswith("Theorem 1")]),
                            ("Theorem 2 (Eq. 10)", df[df.statement.str.startswith("Theorem 2")])):
        if rows.empty:
            continue
        bad = int(rows.violated.sum())
        out.append((f"{statement} holds", f"notebook 03, `{budget}`: "
                    f"{int(rows.checked.max())} exact instances x {len(rows)} reading(s), "
                    f"{bad} violation(s)", "reproduced" if bad == 0 else "not reproduced"))
    lemma2 = df[df.statement.str.startswith("Lemma 2 (Eq. 12)")]
    if not lemma2.empty:
        held = [r.statement for r in lemma2.itertuples() if r.violated == 0]
        out.append(("Lemma 2 (Eq. 12)", f"notebook 03, `{budget}`: holds in "
                    f"{len(held)} of {len(lemma2)} readings", "reproduced" if len(held) == len(lemma2)
                    else ("reproduced in one reading" if held else "not reproduced")))
    return out


def claims_section(results_root: Path | None = None) -> str:
    """The claims-at-a-glance table: every verdict from a rule in this module."""
    rows = theory_claims(results_root)
    for task in ("ball-circle", "car-circle"):
        budget = next((b for b in reversed(BUDGET_NAMES) if b != "smoke"
                       and not load_evaluations(b, task, results_root).empty), None)
        if budget is None:
            rows.append((f"Table 2 claims on {task}", "-", "not run at this budget"))
            continue
        rows.extend(table2_claims(table2(load_evaluations(budget, task, results_root)), task, budget))
    lines = ["| claim (paper) | evidence here | verdict (rule in `safer_lit.report`) |",
             "|---|---|---|"]
    lines += [f"| {c} | {e} | {v} |" for c, e, v in rows]
    return "\n".join(lines)


SECTIONS: dict[str, Callable[[Path | None], str]] = {
    "theory-verdicts": theory_verdicts_section,
    "theory-table7": theory_table7_section,
    "offpolicy-ball-circle": offpolicy_ball_circle_section,
    "table2-ball-circle": lambda root=None: table2_section("ball-circle", root),
    "table2-car-circle": lambda root=None: table2_section("car-circle", root),
    "claims": claims_section,
}


def update_paper_repro(path: Path | None = None, results_root: Path | None = None) -> list[str]:
    """Regenerate every generated section of ``paper_repro.md``; return the names rewritten."""
    path = Path(path) if path is not None else repo_root() / "paper_repro.md"
    if results_root is None:
        for budget in BUDGET_NAMES:
            if budget != "smoke":
                sync_runs(budget)
    text = path.read_text()
    done = []
    for name, make in SECTIONS.items():
        if _BEGIN.format(name=name) in text:
            text = replace_section(text, name, make(results_root))
            done.append(name)
    path.write_text(text)
    return done
