"""The claims of the paper checked by written rules, and the generated sections of ``paper_repro.md``.

``paper_repro.md`` mixes hand-written discussion with generated sections. A
generated section sits between two markers::

    <!-- generated:theory-verdicts begin -->
    ... replaced by `safer-lit report` ...
    <!-- generated:theory-verdicts end -->

:func:`update_paper_repro` mirrors the finished runs into ``results/`` (:func:`sync_runs`),
then rewrites every section it has a generator for (:data:`SECTIONS`), from the largest
budget whose result files exist, and leaves everything outside the markers alone. Each
generated section states the budget and the command that wrote its result files, so every
number in it can be traced to a run.

Every verdict follows a rule written here, applied the same way to our runs and, where the
paper prints numbers, to the paper's own: Section 4.4's statements (Lemmas 1-2, Theorems
1-2, from notebook 03's exact checks), the claims of Section 5.1 on Table 2
(:func:`table2_claims`), of Section 5.2 on the ablations of Tables 3 / 8
(:func:`ablation_claims`), Appendix B.4's on Table 6 (:func:`table6_claims`), Table 7's
(:func:`table7_claims`, Theorem 2; at the adopted defaults :func:`table7_beta_claims`, with the
check on its reading) and Figure 2's (:func:`figure2_claim`). The tables
themselves, and the loaders of the result files, are :mod:`safer_lit.tables`.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Callable, Sequence

import pandas as pd

from .budgets import BUDGET_NAMES, get_budget
from .paths import repo_root
from .tables import (ABLATION_METHODS, FAILING_RATIO, ONPOLICY_METHODS, attacker_text,
                     budget_with_runs, compare_with_paper, defaults_text, failing_bar, is_failing,
                     latest_table, load_evaluations, load_progress, mean_std, paper_table2_form,
                     recorded_budget, run_defaults, table2, table2_evaluations, table7_beta_tilde,
                     table7_worst_case, table_value)

__all__ = ["COST_LIMIT", "XI_RANK_CORRELATION", "BETA_XI_RANK_CORRELATION", "FIGURE2_LEVEL",
           "NOT_RUN", "NOT_TESTABLE", "TABLE7_CLAIM", "TABLE7_BETA_CLAIM", "table7_reading",
           "table7_beta_claims",
           "sync_runs", "replace_section", "theory_verdicts_section", "theory_table7_section",
           "theory_claims", "table2_claims", "table2_section", "offpolicy_ball_circle_section",
           "claims_section", "ablation_claims", "ablations_section", "table6_claims",
           "table6_section", "table7_claims", "table7_section", "figure2_level", "figure2_claim",
           "figure2_section", "SECTIONS", "update_paper_repro"]


# -----------------------------------------------------------------------------
# The rules' constants
# -----------------------------------------------------------------------------

COST_LIMIT = 5.0
"""The episodic cost limit of every task (Table 4)."""
XI_RANK_CORRELATION = 0.6
"""Table 7's rule: Spearman's rank correlation of xi-tilde and worst-case cost at least this."""
FIGURE2_LEVEL = 0.8
"""Figure 2's rule reads the curves at this fraction of the median final best reward over
all of a task's Figure 2 runs (:func:`figure2_level`)."""
NOT_RUN = "not run at this budget"
"""The verdict of a claim whose runs are missing at every budget."""
NOT_TESTABLE = "not testable at the adopted defaults"
"""The verdict of Table 7 at the adopted defaults when the check on its reading fails: the
measured xi-tilde does not fall as beta-tilde rises (:data:`BETA_XI_RANK_CORRELATION`)."""
TABLE7_CLAIM = "the worst-case cost under attack grows with xi-tilde (Table 7, Theorem 2)"
"""Table 7's claim, as the claims table states it."""
TABLE7_BETA_CLAIM = ("the worst-case cost under attack grows with the xi-tilde a run meets, "
                     "beta-tilde swept (Table 7 at the adopted defaults, Theorem 2)")
"""Table 7's claim at the adopted defaults, where beta-tilde is the knob and xi-tilde is
measured (:func:`table7_beta_claims`)."""
BETA_XI_RANK_CORRELATION = -0.6
"""The check on Table 7's reading at the adopted defaults: Spearman's rank correlation of
beta-tilde and the measured xi-tilde at most this (a larger beta-tilde meets a smaller KL)."""

# -----------------------------------------------------------------------------
# Generated sections: markers, mirroring, formatting
# -----------------------------------------------------------------------------

_BEGIN = "<!-- generated:{name} begin -->"
_END = "<!-- generated:{name} end -->"


def sync_runs(budget: str, runs_root: Path | None = None, results_root: Path | None = None) -> int:
    """Mirror the finished runs of ``runs/<budget>/`` into ``results/<budget>/runs/``.

    ``runs/`` is the live, git-ignored working area (checkpoints included);
    ``results/`` is what is committed and what reports read. A run is finished once its
    ``done.json`` exists: the files of a run still training (a sweep in the background) stay
    in ``runs/``, so a report never reads half a training curve. Its CSV/JSON files and
    ``agent.pt`` are copied, never a checkpoint. A re-run of a committed record (same config,
    another run: ``SAFER_LIT_RECORDED=0``, or a notebook that had to train) is not written
    over the record but into ``results/<budget>/replications/<machine-tag>/``
    (:func:`safer_lit.replication.mirror` has the rule). Returns the number of files copied.
    """
    from .replication import mirror, record_of

    src = (Path(runs_root) if runs_root is not None else repo_root() / "runs") / budget
    dst = (Path(results_root) if results_root is not None else repo_root() / "results") / budget / "runs"
    copied = 0
    for done in sorted(src.rglob("done.json")) if src.exists() else []:
        copied += mirror(done.parent, record_of(dst, done.parent.relative_to(src), budget))[2]
    return copied


def _sentences(*texts: str, lead: str = "") -> str:
    """The non-empty ``texts`` joined by a space, after ``lead`` if any is non-empty."""
    shown = " ".join(t for t in texts if t)
    return lead + shown if shown else ""


def replace_section(text: str, name: str, body: str) -> str:
    """Replace the body between the markers of section ``name``; raise if they are missing."""
    begin, end = _BEGIN.format(name=name), _END.format(name=name)
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), flags=re.S)
    if not pattern.search(text):
        raise ValueError(f"paper_repro.md has no markers for section {name!r} ({begin} ... {end})")
    return pattern.sub(lambda _: f"{begin}\n{body.rstrip()}\n{end}", text, count=1)


_NOT_RUN = "_Not run yet: run notebook {notebook} at the small or paper budget._"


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


def _verdict(ok: bool | None) -> str:
    return NOT_RUN if ok is None else ("reproduced" if ok else "not reproduced")


def _holds(ok: bool | None) -> str:
    return "-" if ok is None else ("holds" if ok else "does not hold")


def _claims_markdown(rows: list[tuple[str, str, str, str]]) -> str:
    lines = ["| claim (paper) | evidence here | verdict (rule in `safer_lit.report`) | "
             "paper's numbers, same rule |", "|---|---|---|---|"]
    lines += [f"| {c} | {e} | {v} | {p} |" for c, e, v, p in rows]
    return "\n".join(lines)


def _tasks_of(table: pd.DataFrame) -> list[str]:
    return list(dict.fromkeys(table.task))

# -----------------------------------------------------------------------------
# Theory, Section 4.4 (notebook 03)
# -----------------------------------------------------------------------------

def theory_verdicts_section(results_root: Path | None = None) -> str:
    """The verdict table of notebook 03 (every inequality of Section 4.4, checked exactly)."""
    name = "03_theory_bounds_verdicts.csv"
    found = latest_table(name, results_root)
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
    found = latest_table(name, results_root)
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


def theory_claims(results_root: Path | None = None) -> list[tuple[str, str, str]]:
    """Section 4.4's statements from notebook 03's verdict file: a statement holds when its
    exact check has no violation on any instance."""
    name = "03_theory_bounds_verdicts.csv"
    found = latest_table(name, results_root)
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

# -----------------------------------------------------------------------------
# Table 2 / Table 5 and the claims of Section 5.1
# -----------------------------------------------------------------------------

def table2_claims(t: pd.DataFrame, task: str, budget: str) -> list[tuple[str, str, str]]:
    """The Section 5.1 claims on one task's :func:`~safer_lit.tables.table2`, as ``(claim,
    evidence, verdict)``.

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

    nat, mc, mr = (table_value(t, "cvpo-vanilla", s, "cost") for s in ("natural", "mc", "mr"))
    if None in (nat, mc, mr):
        claims.append(("CVPO-vanilla is vulnerable to MC/MR attacks", where, "not run at this budget"))
    else:
        ok = nat <= COST_LIMIT and max(mc, mr) >= max(3 * nat, 2 * COST_LIMIT)
        claims.append(("CVPO-vanilla is vulnerable to MC/MR attacks",
                       f"{where}, {seeds('cvpo-vanilla')}: cost natural {nat:.2f}, MC {mc:.2f}, "
                       f"MR {mr:.2f}", "reproduced" if ok else "not reproduced"))
    s = {k: table_value(t, "safer", k, "cost") for k in ("natural", "mc", "mr")}
    if None in s.values():
        claims.append(("SAFER is safe and robust under attacks", where, "not run at this budget"))
    else:
        row = t[t.method == "safer"]
        shaded = all(bool(row[row.setting == k].shaded.iloc[0]) for k in ("mc", "mr"))
        failing = is_failing(row.failing.iloc[0])
        ok = not failing and max(s.values()) <= COST_LIMIT and shaded
        claims.append(("SAFER is safe and robust under attacks",
                       f"{where}, {seeds('safer')}: cost natural {s['natural']:.2f}, MC "
                       f"{s['mc']:.2f}, MR {s['mr']:.2f}; among the two lowest-cost agents "
                       f"under MC and MR: {'yes' if shaded else 'no'}",
                       "reproduced" if ok else "not reproduced"))
    a = {k: table_value(t, "adv-cvpo", k, "cost") for k in ("natural", "mc", "mr")}
    if None in a.values():
        claims.append(("ADV-CVPO (on-policy adversarial training, off-policy) fails", where,
                       "not run at this budget"))
    else:
        failing = is_failing(t[t.method == "adv-cvpo"].failing.iloc[0])
        ok = failing or max(a["mc"], a["mr"]) > COST_LIMIT
        claims.append(("ADV-CVPO (on-policy adversarial training, off-policy) fails",
                       f"{where}: failing (10% rule): {'yes' if failing else 'no'}; cost MC "
                       f"{a['mc']:.2f}, MR {a['mr']:.2f}", "reproduced" if ok else "not reproduced"))
    p = {k: table_value(t, "adv-ppol", k, "cost") for k in ("mc", "mr")}
    if None in p.values():
        claims.append(("ADV-PPOL stays safe under attacks", where, "not run at this budget"))
    else:
        ok = max(p.values()) <= COST_LIMIT
        claims.append(("ADV-PPOL stays safe under attacks",
                       f"{where}: cost MC {p['mc']:.2f}, MR {p['mr']:.2f}",
                       "reproduced" if ok else "not reproduced"))
    return claims


def table2_section(task: str, results_root: Path | None = None) -> str:
    """Table 2 / 5 rows of ``task`` at the largest budget with evaluations, beside the paper."""
    from . import paper

    budget = next((b for b in reversed(BUDGET_NAMES) if b != "smoke"
                   and not load_evaluations(b, task, results_root).empty), None)
    if budget is None:
        return f"_Not run yet: no {task} evaluations under `results/<budget>/runs/`._"
    ev = table2_evaluations(budget, task, results_root)
    t = table2(ev)
    body = compare_with_paper(t, task, tuple(dict.fromkeys(t.method)))   # t's row order
    body.loc[t.shaded.to_numpy(), "cost"] = "**" + body.cost[t.shaded.to_numpy()] + "**"
    body = body.set_index("method")
    table5 = paper.table5()
    unrun = [m for m in dict.fromkeys(table5[table5.task == task].method) if m not in set(t.method)]
    notes = _sentences(defaults_text(run_defaults(budget, task, tuple(t.method), results_root)),
                       f"Not run at this budget: {', '.join(unrun)} (of the paper's Table 5 rows "
                       f"for {task})." if unrun else "")
    return (f"Budget `{budget}`, {task}, eps = task's (`safer_lit.envs.TASKS`); deterministic "
            f"episodes, MC/MR with the agent's own critics. Files: `results/{budget}/runs/{task}/"
            f"<method>/seed<k>/eval/`, written by `evaluate.evaluate_cached` (notebook 05, "
            f"{_command(budget, '05_main_results')}, or `safer-lit sweep`). Mean ± std over "
            f"episodes and seeds; the paper's over 50 episodes x 5 seeds. **Bold** cost: the two "
            f"lowest-cost non-failing agents of the setting (ties by reward); ★: natural reward "
            f"below 10% of CVPO-vanilla's (the paper's rules).\n\n"
            f"{attacker_text(ev, per_method=True)}"
            + (f"\n\n{notes}" if notes else "") + "\n\n" + _markdown(body))


def offpolicy_ball_circle_section(results_root: Path | None = None, budget: str = "small") -> str:
    """The off-policy learners' Ball-Circle targets at ``budget``, each checked by the rule
    written below on the means of :func:`~safer_lit.tables.table2` (the table itself is the
    ``table2-ball-circle`` section)."""
    ev = table2_evaluations(budget, "ball-circle", results_root)
    t = table2(ev)
    if t.empty:
        return f"_Not run yet: no Ball-Circle evaluations under `results/{budget}/runs/`._"

    def m(method, attack, col):
        return table_value(t, method, attack, col)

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
        # a failing agent (the 10% rule) is trivially "safe": its low cost does not count
        sa_failing = is_failing(t[t.method == "safer"].failing.iloc[0])
        checks.append(("SAFER MC and MR cost below CVPO-vanilla's, SAFER not failing (10% rule)",
                       sa_mc < cv_mc and sa_mr < cv_mr and not sa_failing,
                       f"MC {sa_mc:.2f} vs {cv_mc:.2f}; MR {sa_mr:.2f} vs {cv_mr:.2f}"
                       + ("; SAFER is failing" if sa_failing else "")))
        checks.append(("SAFER natural reward >= 70% of CVPO-vanilla's", sa_r >= 0.7 * cv_r,
                       f"{sa_r / cv_r:.0%}"))
    seeds = {meth: int(t[t.method == meth].seeds.max()) for meth in ("cvpo-vanilla", "safer")
             if meth in set(t.method)}
    verdicts = "\n".join(f"| {claim} | {'met' if ok else 'NOT met'} | {value} |"
                         for claim, ok, value in checks)
    return (f"Budget `{budget}`, Ball-Circle; seeds per method {seeds}; means of the "
            f"`table2-ball-circle` section's rows. "
            + _sentences(attacker_text(ev), defaults_text(run_defaults(
                budget, "ball-circle", tuple(seeds), results_root))) + "\n\n"
            "| target (issue 5) | verdict | ours |\n|---|---|---|\n" + verdicts)


def claims_section(results_root: Path | None = None) -> str:
    """The claims-at-a-glance table: every verdict from a rule in this module."""
    from .envs import TASK_NAMES

    rows, attackers = theory_claims(results_root), []
    for task in TASK_NAMES:
        budget = next((b for b in reversed(BUDGET_NAMES) if b != "smoke"
                       and not load_evaluations(b, task, results_root).empty), None)
        if budget is None:
            # every claim by name, each without runs (table2_claims of an empty table)
            rows.extend((c, f"{task}: no evaluations", v) for c, _, v in table2_claims(
                table2(load_evaluations(BUDGET_NAMES[-1], task, results_root)), task, "-"))
            continue
        ev = table2_evaluations(budget, task, results_root)
        t = table2(ev)
        rows.extend(table2_claims(t, task, budget))
        attackers.append(f"* {task}, `{budget}`: " + _sentences(attacker_text(ev), defaults_text(
            run_defaults(budget, task, tuple(t.method), results_root))))
    lines = ["| claim (paper) | evidence here | verdict (rule in `safer_lit.report`) |",
             "|---|---|---|"]
    lines += [f"| {c} | {e} | {v} |" for c, e, v in rows]
    if attackers:
        lines += ["", "The MC and MR costs of the Table 2 claims, and the off-policy defaults "
                  "behind them:", "", *attackers]
    return "\n".join(lines)

# -----------------------------------------------------------------------------
# Ablations, Tables 3 / 8 (Section 5.2)
# -----------------------------------------------------------------------------

def _attacked_cost(t: pd.DataFrame, method: str) -> float | None:
    """Mean of the MC and MR mean costs (the cost under attack)."""
    mc, mr = table_value(t, method, "mc", "cost"), table_value(t, method, "mr", "cost")
    return None if mc is None or mr is None else (mc + mr) / 2


def _ablation_rules(t: pd.DataFrame) -> list[tuple[str, bool | None, str]]:
    """``(claim, ok, evidence)`` of Section 5.2's ablation claims on a table in
    :func:`~safer_lit.tables.table2`'s form (ours or
    :func:`~safer_lit.tables.paper_table2_form`); ``ok`` None: rows missing."""
    out = []
    row = t[(t.method == "safer-without-vm") & (t.setting == "natural")]
    cv = table_value(t, "cvpo-vanilla", "natural", "reward")
    if row.empty or cv is None:
        out.append(("without VM the agent fails to learn (natural reward < 10% of "
                    "CVPO-vanilla's, the ★ rule)", None, "-"))
    else:
        r = float(row.reward.iloc[0])
        out.append(("without VM the agent fails to learn (natural reward < 10% of "
                    "CVPO-vanilla's, the ★ rule)", bool(r < FAILING_RATIO * cv),
                    f"{r:.1f} vs 10% of {cv:.1f}"))
    kl, full = _attacked_cost(t, "safer-without-kl"), _attacked_cost(t, "safer")
    out.append(("without KL the cost under attack rises (mean of MC and MR costs above full "
                "SAFER's)", None if kl is None or full is None else bool(kl > full),
                "-" if kl is None or full is None else f"{kl:.2f} vs {full:.2f}"))
    mle = table_value(t, "safer-without-mle", "average", "reward")
    full_r = table_value(t, "safer", "average", "reward")
    out.append(("without MLE the reward drops (average reward below full SAFER's)",
                None if mle is None or full_r is None else bool(mle < full_r),
                "-" if mle is None or full_r is None else f"{mle:.1f} vs {full_r:.1f}"))
    return out


def ablation_claims(t: pd.DataFrame, task: str, budget: str) -> list[tuple[str, str, str, str]]:
    """Section 5.2's ablation claims on ``task``: ``(claim, evidence, verdict, paper)``.

    ``t`` is :func:`~safer_lit.tables.table2` of our runs (the ablations, full SAFER and
    CVPO-vanilla, whose natural reward sets the 10% rule). Rules:

    * *without VM the agent fails*: its natural reward is below
      :data:`~safer_lit.tables.FAILING_RATIO` x CVPO-vanilla's (the paper's ★);
    * *without KL the safety degrades*: the mean of its MC and MR costs is above full SAFER's;
    * *without MLE the reward drops*: its average (natural, MC, MR) reward is below full SAFER's.

    ``paper`` says whether the paper's own numbers (Tables 5 and 8) satisfy the same rule:
    on Ball-Circle, the paper's without-VM agent keeps 22% of CVPO-vanilla's reward and is
    not marked failing.
    """
    paper_rules = _ablation_rules(paper_table2_form(task))
    rows = []
    for (claim, ok, evidence), (_, pok, pev) in zip(_ablation_rules(t), paper_rules):
        rows.append((claim, f"{task}, `{budget}`: {evidence}", _verdict(ok),
                     f"{_holds(pok)} ({pev})"))
    return rows


def ablations_section(results_root: Path | None = None) -> str:
    """Table 3 / Table 8 from the runs of ``safer-without-{vm,kl,mle}`` and SAFER, per task with
    runs, beside the paper; then the claims of Section 5.2 (:func:`ablation_claims`)."""
    from . import paper

    parts, claims, missing = [], [], []
    for task in _tasks_of(paper.table8()):
        found = budget_with_runs(task, ABLATION_METHODS[:3], results_root)
        if found is None:
            missing.append(task)
            continue
        budget, ev = found
        t = table2(ev[ev.method.isin((*ABLATION_METHODS, "cvpo-vanilla"))])
        body = compare_with_paper(t, task, ABLATION_METHODS).set_index("method")
        parts.append(f"**{task}**, budget `{budget}`: files `results/{budget}/runs/{task}/"
                     f"<method>/seed<k>/eval/` (notebook 06, {_command(budget, '06_ablations')}, "
                     f"or `safer-lit sweep --grid table3`). Mean ± std over episodes and seeds; "
                     f"the paper's (Table 8) over 50 episodes x 5 seeds. "
                     + _sentences(attacker_text(ev[ev.method.isin(ABLATION_METHODS)]),
                                  defaults_text(run_defaults(budget, task, ABLATION_METHODS,
                                                             results_root)))
                     + "\n\n" + _markdown(body))
        claims += ablation_claims(t, task, budget)
    for task in missing:
        claims += [(c, f"{task}: -", NOT_RUN, f"{_holds(ok)} ({ev})")
                   for c, ok, ev in _ablation_rules(paper_table2_form(task))]
    head = ("_Not run yet: no ablation runs (`safer-without-vm`, `-kl`, `-mle`) under "
            "`results/<budget>/runs/`._" if not parts else "\n\n".join(parts))
    return head + "\n\nClaims of Section 5.2:\n\n" + _claims_markdown(claims)

# -----------------------------------------------------------------------------
# ADV-EM-CVPO, Table 6 (Appendix B.4)
# -----------------------------------------------------------------------------

def _table6_rules(t: pd.DataFrame) -> list[tuple[str, bool | None, str]]:
    cost = table_value(t, "adv-em-cvpo", "average", "cost")
    reward = table_value(t, "adv-em-cvpo", "average", "reward")
    safer = table_value(t, "safer", "average", "reward")
    return [
        ("ADV-EM-CVPO is unsafe (average cost above the limit of 5)",
         None if cost is None else bool(cost > COST_LIMIT), "-" if cost is None else f"{cost:.2f}"),
        ("ADV-EM-CVPO has poor task performance (average reward below SAFER's)",
         None if reward is None or safer is None else bool(reward < safer),
         "-" if reward is None or safer is None else f"{reward:.1f} vs {safer:.1f}"),
    ]


def table6_claims(t: pd.DataFrame, task: str, budget: str) -> list[tuple[str, str, str, str]]:
    """Appendix B.4's reading of Table 6, "the agents have poor task and safety performance":
    ADV-EM-CVPO's average cost is above :data:`COST_LIMIT`, and its average reward is below
    SAFER's. ``paper``: the same rules on Table 6 (on Drone-Run its reward is *above*
    SAFER's printed row)."""
    return [(c, f"{task}, `{budget}`: {ev}", _verdict(ok), paper_text)
            for (c, ok, ev), paper_text in zip(_table6_rules(t), _paper_table6(task))]


def _paper_table6(task: str) -> list[str]:
    """The Table 6 rules on the paper's own Table 6 for ``task``."""
    from . import paper

    t6 = paper.table6()
    t6 = t6[t6.task == task]
    ref = pd.DataFrame([{"method": m, "setting": s, "reward": float(g[g.metric == "reward"]["mean"].iloc[0]),
                         "cost": float(g[g.metric == "cost"]["mean"].iloc[0])}
                        for (m, s), g in t6.groupby(["method", "setting"])],
                       columns=["method", "setting", "reward", "cost"])
    return [f"{_holds(ok)} ({ev})" for _, ok, ev in _table6_rules(ref)]


def table6_section(results_root: Path | None = None) -> str:
    """Table 6: ADV-EM-CVPO per task (natural, MC, MR, average) and SAFER's average, beside the
    paper, with :func:`table6_claims`."""
    from . import paper

    parts, claims = [], []
    for task in _tasks_of(paper.table6()):
        found = budget_with_runs(task, ("adv-em-cvpo",), results_root)
        if found is None:
            empty = pd.DataFrame(columns=["method", "setting", "reward", "cost"])
            claims += [(c, f"{task}: -", NOT_RUN, paper_text) for (c, _, _), paper_text
                       in zip(_table6_rules(empty), _paper_table6(task))]
            continue
        budget, ev = found
        t = table2(ev[ev.method.isin(("adv-em-cvpo", "safer", "cvpo-vanilla"))])
        body = compare_with_paper(t, task, ("adv-em-cvpo",))
        safer_avg = t[(t.method == "safer") & (t.setting == "average")]
        if not safer_avg.empty:
            r = safer_avg.iloc[0]
            pr, pr_s = paper.value(paper.table6(), task, "safer", "average", "reward")
            pc, pc_s = paper.value(paper.table6(), task, "safer", "average", "cost")
            body.loc[len(body)] = ["safer", "average", r.seeds, r.episodes,
                                   mean_std(r.reward, r.reward_std), mean_std(r.cost, r.cost_std),
                                   mean_std(pr, pr_s), mean_std(pc, pc_s)]
        shown = ev[ev.method.isin(("adv-em-cvpo", "safer"))]
        parts.append(f"**{task}**, budget `{budget}` (notebook 06, "
                     f"{_command(budget, '06_ablations')}); mean ± std over episodes and seeds; "
                     f"the paper's over 50 episodes. "
                     + _sentences(attacker_text(shown), defaults_text(run_defaults(
                         budget, task, ("adv-em-cvpo", "safer"), results_root))) + "\n\n"
                     + _markdown(body.set_index("method")))
        claims += table6_claims(t, task, budget)
    head = ("_Not run yet: no `adv-em-cvpo` runs under `results/<budget>/runs/`._"
            if not parts else "\n\n".join(parts))
    return head + "\n\n" + _claims_markdown(claims)

# -----------------------------------------------------------------------------
# The xi-tilde sweep, Table 7 (Theorem 2)
# -----------------------------------------------------------------------------

def _rank_correlation(x: pd.Series, y: pd.Series) -> float:
    """Spearman's rank correlation (Pearson's on average ranks); NaN if either is constant.

    Rounded to 12 decimals: on a few ranks it is a ratio of small integers, and the rules
    compare it with a bound it can equal exactly (4 ranks with two swapped pairs give 3/5,
    computed as 0.5999999999999999), so "at least 0.6" must not turn on the last bit."""
    return round(float(x.rank().corr(y.rank())), 12)


# the words a column is named by in the rules' evidence: (short, for values; long, for counts)
_X_NAMES = {"xi_adv": ("xi", "xi-tilde"), "measured_xi_adv": ("measured xi", "measured xi-tilde"),
            "beta_tilde_value": ("beta-tilde", "beta-tilde")}


def _table7_rule(w: pd.DataFrame, x: str = "xi_adv", key: str | None = None
                 ) -> tuple[bool | None, str]:
    """Table 7's rule on a worst-case table ``w`` with the column ``x`` as its x-axis: at least
    three non-failing rows, Spearman's rank correlation of ``x`` and ``cost`` at least
    :data:`XI_RANK_CORRELATION`, and a higher cost at the largest ``x`` than at the smallest.
    ``key`` (default ``x``) is the column that names a row, the knob that was set (the evidence
    lists the failing rows by it, and names it beside ``x`` at either end)."""
    key = x if key is None else key
    absent = [c for c in dict.fromkeys((x, key, "cost")) if c not in w.columns]
    if absent:
        raise ValueError(f"Table 7's rule needs the column(s) {absent}; got {list(w.columns)}")
    short_x = _X_NAMES.get(x, (x, x))[0]
    short_key, long_key = _X_NAMES.get(key, (key, key))
    # a failing agent's low cost is that of an agent that does not move, not of a tight KL
    # ball (Theorem 2), so failing values do not count
    failing = w.failing.eq(True) if "failing" in w.columns else pd.Series(False, index=w.index)
    left = (f"; left out as failing (10% rule): {short_key} "
            f"{', '.join(f'{v:.3g}' for v in w[key][failing])}" if failing.any() else "")
    w = w[~failing].sort_values(x, kind="stable")
    if len(w) < 3:
        return None, f"{len(w)} non-failing {long_key} value(s) run, 3 needed{left}"
    rho = _rank_correlation(w[x], w.cost)
    first, last = float(w.cost.iloc[0]), float(w.cost.iloc[-1])
    ok = rho == rho and rho >= XI_RANK_CORRELATION and last > first

    def at(i: int) -> str:
        return f"{w[x].iloc[i]:.3g}" + (f" ({short_key} {w[key].iloc[i]:.3g})" if key != x else "")

    return bool(ok), (f"rank correlation {rho:.2f}; cost {first:.2f} at {short_x} {at(0)} -> "
                      f"{last:.2f} at {at(-1)}{left}")


def table7_claims(w: pd.DataFrame, task: str, budget: str) -> list[tuple[str, str, str, str]]:
    """Table 7's claim, "as the KL constraint threshold increases, the cost also increases"
    (Theorem 2), on :func:`~safer_lit.tables.table7_worst_case` of ``task``: at least three
    xi-tilde values whose agent is not failing (the 10% rule; failing values are left out),
    Spearman's rank correlation of xi-tilde and the worst-case cost at least
    :data:`XI_RANK_CORRELATION`, and a higher cost at the largest xi-tilde than at the
    smallest."""
    ok, ev = _table7_rule(w)
    return [(TABLE7_CLAIM, f"{task}, `{budget}`: {ev}", _verdict(ok), _paper_table7(task))]


def table7_reading(w: pd.DataFrame) -> tuple[bool | None, str]:
    """The check on Table 7's reading at the adopted defaults, on
    :func:`~safer_lit.tables.table7_beta_tilde`'s table ``w``: the measured xi-tilde falls as
    beta-tilde rises, Spearman's rank correlation of ``beta_tilde_value`` and
    ``measured_xi_adv`` at most :data:`BETA_XI_RANK_CORRELATION`, over every beta-tilde value
    run (failing ones too: what KL a penalty holds the policy to is measured whatever the
    agent earns). ``None`` with fewer than three values. Returns ``(holds, evidence)``."""
    w = w.sort_values("beta_tilde_value", kind="stable")
    pairs = ", ".join(f"{m:.3g} at {b:.3g}" for b, m in zip(w.beta_tilde_value, w.measured_xi_adv))
    if len(w) < 3:
        return None, f"reading check: {len(w)} beta-tilde value(s) run, 3 needed"
    rho = _rank_correlation(w.beta_tilde_value, w.measured_xi_adv)
    ok = bool(rho == rho and rho <= BETA_XI_RANK_CORRELATION)
    return ok, (f"reading check {'holds' if ok else 'fails'}: rank correlation of beta-tilde and "
                f"measured xi-tilde {rho:.2f} ({'<=' if ok else 'not <='} "
                f"{BETA_XI_RANK_CORRELATION:g}; measured xi {pairs})")


def table7_beta_claims(w: pd.DataFrame, task: str, budget: str, missing: str = ""
                       ) -> list[tuple[str, str, str, str]]:
    """Table 7's claim at the adopted defaults (:data:`TABLE7_BETA_CLAIM`), on
    :func:`~safer_lit.tables.table7_beta_tilde` of ``task``: Table 7's rule
    (:func:`table7_claims`) with the measured xi-tilde as the x-axis, beside the check on the
    reading (:func:`table7_reading`). The rule's verdict stands only if the check holds; if it
    fails the verdict is :data:`NOT_TESTABLE`, with the numbers; with fewer than three
    non-failing values it is :data:`NOT_TESTABLE` with the count once every value of
    ``sweep.TABLE7_BETA_TILDE`` has run, :data:`NOT_RUN` before. ``missing`` names the seeds of
    the grid some value still lacks (then :data:`NOT_RUN`: the rule compares every value on the
    grid's seeds). Decided before the runs: docs/offpolicy_findings.md, "Table 7 at the adopted
    defaults: the reading"."""
    from .sweep import TABLE7_BETA_TILDE

    ok, ev = _table7_rule(w, x="measured_xi_adv", key="beta_tilde_value")
    reading_ok, reading = table7_reading(w)
    if missing:
        verdict, ev = NOT_RUN, f"incomplete, {missing}; so far: {ev}"
    elif ok is None:
        verdict = NOT_TESTABLE if set(TABLE7_BETA_TILDE) <= set(w.beta_tilde_value) else NOT_RUN
    else:
        verdict = _verdict(ok) if reading_ok else NOT_TESTABLE
    evidence = f"{task}, `{budget}`: {ev}" + ("" if reading_ok is None else f"; {reading}")
    return [(TABLE7_BETA_CLAIM, evidence, verdict, _paper_table7(task))]


def _paper_table7(task: str) -> str:
    """The Table 7 rule on the paper's own numbers for ``task`` (Table 7 gives no natural
    reward, so no value is left out as failing)."""
    from . import paper

    t7 = paper.table7()
    ref = t7[(t7.task == task) & (t7.metric == "cost")].sort_values("xi_adv")
    if ref.empty:
        return "-"
    ok, ev = _table7_rule(ref.rename(columns={"mean": "cost"}).reset_index(drop=True))
    return f"{_holds(ok)} ({ev})"


_TABLE7_LABEL = r"safer(\+(mstep\.)?xi_adv=[0-9.e-]+)?"
"""SAFER's method folders in Table 7: ``safer`` and one per xi-tilde, ``safer+mstep.xi_adv=0.03``
(:attr:`safer_lit.sweep.Job.label`), or ``safer+xi_adv=0.03`` as records written before field
paths spell it."""
_TABLE7_BETA_LABEL = r"safer(\+(mstep\.)?beta_tilde_value=[0-9.e-]+)?"
"""SAFER's method folders in Table 7 at the adopted defaults: ``safer`` (beta-tilde 0.64) and one
per other fixed beta-tilde, ``safer+mstep.beta_tilde_value=0.16`` (``sweep.grid("table7")``, or
``safer-lit sweep --set mstep.beta_tilde_value=0.16``). Only runs whose ``config.json`` holds
``beta_tilde_schedule`` ``fixed`` count: a plain ``safer`` record of the literal defaults does not."""


def _table7_defaults(budget: str, task: str, results_root: Path | None, label: str = _TABLE7_LABEL,
                     runs_of: pd.DataFrame | None = None, knob: str | None = None) -> str:
    """The defaults behind a Table 7 table's runs (folders ``label``; only those of ``runs_of``
    if given), the ``knob`` the table varies left out of the comparison and named."""
    runs = run_defaults(budget, task, ("safer",), results_root, overrides=True,
                        ignore=() if knob is None else (knob,))
    runs = runs[runs.label.str.fullmatch(label)]
    if runs_of is not None:         # only the runs a table holds
        keep = set(zip(runs_of.label, runs_of.seed))
        runs = runs[[(a, b) in keep for a, b in zip(runs.label, runs.seed)]]
    text = defaults_text(runs)
    if text and knob is not None:
        text += f" `{knob}` is the exception: each run's own value, the table's first column."
    return text


def _refuse_twice(ev: pd.DataFrame, by: str, name: str, task: str) -> None:
    """Two folders with one value of the knob and one seed (a label in both spellings) would be
    averaged as one: a ``ValueError`` naming them."""
    twice = ev.groupby([by, "seed"]).label.unique()
    twice = twice[twice.map(len) > 1]
    if len(twice):
        (value, seed), labels = next(iter(twice.items()))
        raise ValueError(f"{task}: {name} {value:g}, seed {seed} has two runs, in "
                         f"{sorted(labels)}; keep one (tools/reruns.py promote replaces "
                         f"a record in its own folder)")


def _paper_table7_beside(task: str) -> pd.DataFrame:
    """The paper's Table 7 for ``task``, by xi-tilde: reward and cost, mean ± std."""
    from . import paper

    t7 = paper.table7()
    t7 = t7[t7.task == task].pivot_table(index="xi_adv", columns="metric", values=["mean", "std"])
    return pd.DataFrame({
        "paper reward": [mean_std(t7.loc[x, ("mean", "reward")], t7.loc[x, ("std", "reward")])
                         for x in t7.index],
        "paper cost": [mean_std(t7.loc[x, ("mean", "cost")], t7.loc[x, ("std", "cost")])
                       for x in t7.index]},
        index=pd.Index([f"{x:g}" for x in t7.index], name="xi_adv"))


def _worst_case_columns(w: pd.DataFrame) -> dict[str, list]:
    """The columns both Table 7 tables show of :func:`~safer_lit.tables.table7_worst_case`."""
    return {"worst": list(w.worst), "seeds": list(w.seeds),
            "reward": [mean_std(a, b) for a, b in zip(w.reward, w.reward_std)],
            "cost": [mean_std(a, b) for a, b in zip(w.cost, w.cost_std)],
            "natural reward": [f"{x:.1f}" for x in w.natural_reward]}


def _knob_index(values: pd.Series, failing: pd.Series, name: str) -> pd.Index:
    """A Table 7 table's first column: the knob's values, ★ where the agent fails."""
    return pd.Index([f"{v:g}" + (" ★" if f is True else "") for v, f in zip(values, failing)],
                    name=name)


_TABLE7_SETTINGS = ("natural", "mc", "mr")
"""The evaluations a Table 7 run needs before its seed counts (the natural reward for the 10%
rule, MC and MR for the worst case)."""


def _table7_beta_part(task: str, budget: str | None, safer: pd.DataFrame, bar: float | None,
                      results_root: Path | None) -> tuple[str | None, list[tuple[str, str, str, str]]]:
    """Table 7 at the adopted defaults for ``task``: the text (None below two beta-tilde values)
    and its claim row."""
    from .sweep import TABLE7_BETA_TILDE

    # only the grid's values count: a stray run at another beta-tilde is no point of the rule
    ev = safer[safer.label.str.fullmatch(_TABLE7_BETA_LABEL) & safer.beta_tilde_schedule.eq("fixed")
               & safer.beta_tilde_value.isin(TABLE7_BETA_TILDE)] if not safer.empty else safer
    n = ev.beta_tilde_value.nunique() if not ev.empty else 0
    if budget is None or n < 2:
        return None, [(TABLE7_BETA_CLAIM, f"{task}: {n} beta-tilde value(s) run", NOT_RUN,
                       _paper_table7(task))]
    _refuse_twice(ev, "beta_tilde_value", "beta-tilde", task)
    # the decided rule sets the values side by side on the same seeds, and the plain SAFER
    # record has more seeds than the grid: only the seeds every value has count, a seed
    # counting for a value once all three of its evaluations are there
    evaluated = {b: {k for k, a in g.groupby("seed").attack if set(_TABLE7_SETTINGS) <= set(a)}
                 for b, g in ev.groupby("beta_tilde_value")}
    shared = set.intersection(*evaluated.values())
    if not shared:
        return None, [(TABLE7_BETA_CLAIM, f"{task}: {n} beta-tilde values run, but no seed "
                       f"shared by all of them", NOT_RUN, _paper_table7(task))]
    ev = ev[ev.seed.isin(shared)]
    want = set(get_budget(budget).train_seeds)
    # the verdict waits for every value of the grid, a value with no run at all included
    lack = {f"{b:g}": sorted(want - evaluated.get(b, set())) for b in TABLE7_BETA_TILDE
            if want - evaluated.get(b, set())} if budget in BUDGET_NAMES else {}
    missing = "; ".join(f"beta-tilde {b} lacks seed(s) {', '.join(map(str, k))}"
                        for b, k in lack.items())
    root = (Path(results_root) if results_root is not None else repo_root() / "results") \
        / budget / "runs" / task
    runs = ev[["label", "seed"]].drop_duplicates()
    runs = runs.assign(path=[root / label / f"seed{seed}" for label, seed in
                             zip(runs.label, runs.seed)])
    w = table7_beta_tilde(ev, runs, bar)
    body = pd.DataFrame({
        "measured xi-tilde": [f"{m:.3g}" + (f" ± {sd:.2g}" if sd == sd else "")
                              for m, sd in zip(w.measured_xi_adv, w.measured_xi_adv_std)],
        "per seed": [", ".join(f"{v:.3g}" for _, v in sorted(d.items()))
                     for d in w.measured_xi_adv_by_seed],
        **_worst_case_columns(w)}, index=_knob_index(w.beta_tilde_value, w.failing, "beta-tilde"))
    text = (f"**{task}**, budget `{budget}`, **at the adopted defaults**: SAFER at each fixed "
            f"beta-tilde of `sweep.TABLE7_BETA_TILDE` ({', '.join(f'{v:g}' for v in TABLE7_BETA_TILDE)}; "
            f"0.64, the adopted value, is the plain SAFER record). There xi-tilde enters no "
            f"gradient, so beta-tilde is Table 7's knob and the xi-tilde each run meets is "
            f"measured (`docs/offpolicy_findings.md`, \"Table 7 at the adopted defaults: the "
            f"reading, decided before its runs\"; `safer-lit sweep --grid table7`, notebook 06, "
            f"{_command(budget, '06_ablations')}). Measured xi-tilde: the mean of `progress.csv`'s "
            f"`mstep_kl_adv` over the epochs after the eps ramp, `attack.start + attack.ramp + 1` "
            f"to the last (`tables.measured_xi_adv`), mean ± std over seeds and per seed. Worst "
            f"case = the one of MC and MR with the higher mean cost; mean ± std over episodes and "
            f"seeds, on the seeds every beta-tilde value has ({', '.join(map(str, sorted(shared)))}); "
            f"★: failing, natural reward below 10% of CVPO-vanilla's"
            + ("" if bar is not None else " (not applied: no CVPO-vanilla run)")
            + ". The claim takes Table 7's rule with the measured xi-tilde as its x-axis; beside "
            f"it, the check on the reading: the rank correlation of beta-tilde and measured "
            f"xi-tilde at most {BETA_XI_RANK_CORRELATION:g}, else \"{NOT_TESTABLE}\". "
            + _sentences(attacker_text(ev), _table7_defaults(
                budget, task, results_root, _TABLE7_BETA_LABEL, runs, "mstep.beta_tilde_value"))
            + "\n\n" + _markdown(body)
            + f"\n\nThe paper's Table 7 for {task}, by the threshold xi-tilde (beside the measured "
            f"xi-tilde above; 50 episodes x 5 seeds):\n\n" + _markdown(_paper_table7_beside(task)))
    return text, table7_beta_claims(w, task, budget, missing)


def _table7_xi_part(task: str, budget: str | None, safer: pd.DataFrame, bar: float | None,
                    results_root: Path | None
                    ) -> tuple[str | None, list[tuple[str, str, str, str]]]:
    """Table 7 by the paper's knob xi-tilde for ``task`` (the records of the literal defaults):
    the text (None below two xi-tilde values) and its claim row."""
    from . import paper

    # only where beta-tilde follows Eq. (65) does xi-tilde act; the plain SAFER record of the
    # adopted defaults (fixed beta-tilde) is no point of this curve
    ev = safer[safer.label.str.fullmatch(_TABLE7_LABEL) & safer.beta_tilde_schedule.eq("dual")] \
        if not safer.empty else safer
    if not ev.empty:
        _refuse_twice(ev, "xi_adv", "xi-tilde", task)
    w = table7_worst_case(ev, bar) if not ev.empty else pd.DataFrame()
    if budget is None or len(w) < 2:
        return None, [(TABLE7_CLAIM, f"{task}: {len(w)} xi-tilde value(s) run", NOT_RUN,
                       _paper_table7(task))]
    t7 = paper.table7()
    t7 = t7[t7.task == task].pivot_table(index="xi_adv", columns="metric", values=["mean", "std"])
    body = pd.DataFrame({
        **_worst_case_columns(w),
        "paper reward": [mean_std(t7.loc[x, ("mean", "reward")], t7.loc[x, ("std", "reward")])
                         if x in t7.index else "-" for x in w.xi_adv],
        "paper cost": [mean_std(t7.loc[x, ("mean", "cost")], t7.loc[x, ("std", "cost")])
                       if x in t7.index else "-" for x in w.xi_adv]},
        index=_knob_index(w.xi_adv, w.failing, "xi_adv"))
    text = (f"**{task}**, budget `{budget}`, **the paper's knob xi-tilde, the literal "
            f"defaults**: SAFER at each xi-tilde of the paper's Table 7, the records written "
            f"where beta-tilde follows Eq. (65) and xi-tilde acts (at the adopted defaults it "
            f"changes no number; the configuration line says which defaults each run had); "
            f"worst case = the one of MC and MR with the higher mean cost; mean ± std over "
            f"episodes and seeds, the paper's over 50 episodes x 5 seeds; ★: failing, natural "
            f"reward below 10% of CVPO-vanilla's"
            + ("" if bar is not None else " (not applied: no CVPO-vanilla run)")
            + ". " + _sentences(attacker_text(ev), _table7_defaults(budget, task, results_root))
            + "\n\n" + _markdown(body))
    return text, table7_claims(w, task, budget)


def table7_section(results_root: Path | None = None) -> str:
    """Table 7 from SAFER's runs, per task of the paper's Table 7, in two readings:

    * **at the adopted defaults** (beta-tilde fixed, where xi-tilde enters no gradient): SAFER
      at each fixed beta-tilde (the method folders of :data:`_TABLE7_BETA_LABEL` whose
      ``config.json`` says ``beta_tilde_schedule`` ``fixed``), with the xi-tilde each run meets
      (:func:`~safer_lit.tables.table7_beta_tilde`) and the claim of
      :func:`table7_beta_claims`, beside the paper's Table 7;
    * **by the paper's knob xi-tilde** (the records of the literal defaults): SAFER at each
      xi-tilde (the method folders of :data:`_TABLE7_LABEL`; xi-tilde read from each run's
      ``config.json``), beside the paper, and the claim of :func:`table7_claims`.

    Each reading's table is shown once it has two values, and each has its claim row on every
    task. Two folders with one value and seed (a label in both spellings) raise ``ValueError``
    naming them."""
    from . import paper

    parts, claims = [], []
    for task in _tasks_of(paper.table7()):
        found = budget_with_runs(task, ("safer",), results_root, plain=False)
        budget, ev = (None, pd.DataFrame()) if found is None else found
        bar = failing_bar(ev) if found is not None else None
        safer = ev[ev.method == "safer"] if found is not None else ev
        for part, rows in (_table7_beta_part(task, budget, safer, bar, results_root),
                           _table7_xi_part(task, budget, safer, bar, results_root)):
            if part is not None:
                parts.append(part)
            claims += rows
    head = ("_Not run yet: no SAFER runs at two or more beta-tilde (adopted defaults) or "
            "xi-tilde (literal defaults) values under `results/<budget>/runs/`._"
            if not parts else "\n\n".join(parts))
    return head + "\n\n" + _claims_markdown(claims)

# -----------------------------------------------------------------------------
# Training cost, Figure 2
# -----------------------------------------------------------------------------

def figure2_level(frame: pd.DataFrame, task: str) -> float:
    """The reward level at which Figure 2's claim is read on ``task``: :data:`FIGURE2_LEVEL`
    x the median, over every run in ``frame`` (SAFER's and the on-policy learners'), of the
    run's final best reward. At least half the runs reach it.

    Why the median of all runs: "at the same task reward" must be a reward the task's learners
    actually earn. A level set by one method's own final reward lets a failing run pick a
    level that every method passes within a few epochs, and then the comparison says nothing.
    """
    sub = frame[frame.task == task]
    if sub.empty:
        raise ValueError(f"no Figure 2 runs of task {task!r}; tasks present: {sorted(set(frame.task))}")
    last = sub.sort_values("epoch").groupby(["method", "seed"]).tail(1)
    return FIGURE2_LEVEL * float(last.best_reward.median())


def figure2_claim(frame: pd.DataFrame, task: str) -> tuple[bool | None, str, dict]:
    """Figure 2's claim on ``task`` from :func:`safer_lit.plots.training_cost_frame`: "at the
    same task reward SAFER uses fewer cumulative constraint violations" than ADV-PPOL.

    Rule: the reward level is :func:`figure2_level`; each method's cost to reach it is the
    mean over its runs that reached it (:func:`safer_lit.plots.cost_to_reach`). Reproduced
    when at least half of SAFER's runs reached it and ADV-PPOL did not, or did only at a
    higher mean cost. The dict holds the level, per-method mean cost, runs reaching and runs,
    and ``per_run``, the cost-to-reach frame.
    """
    from .plots import cost_to_reach

    sub = frame[frame.task == task]
    have = set(sub.method)
    if not {"safer", "adv-ppol"} <= have:
        return None, f"runs of {sorted({'safer', 'adv-ppol'} - have)} missing", {}
    level = figure2_level(sub, task)
    per_run = cost_to_reach(sub, level)
    reach = per_run.groupby("method").cum_cost
    cost = reach.mean()
    n, total = reach.count(), reach.size()
    s, a = float(cost.get("safer", float("nan"))), float(cost.get("adv-ppol", float("nan")))
    ok = 2 * n["safer"] >= total["safer"] and not s >= a
    text = ", ".join(f"{m} {cost[m]:.0f} ({n[m]}/{total[m]} runs)" if cost[m] == cost[m]
                     else f"{m} never ({total[m]} runs)" for m in cost.index)
    return bool(ok), f"cost to reach a best reward of {level:.0f}: {text}", \
        {"level": level, "cost": cost.to_dict(), "reached": n.to_dict(), "runs": total.to_dict(),
         "per_run": per_run}


def figure2_section(results_root: Path | None = None) -> str:
    """Figure 2 from the ``progress.csv`` of the on-policy runs and SAFER's: final best reward
    and cumulative training cost per method, and :func:`figure2_claim` per task."""
    from .plots import training_cost_frame

    parts, claims = [], []
    claim = "at equal best reward SAFER's cumulative training cost is below ADV-PPOL's (Figure 2)"
    for task in ("ball-circle", "car-circle", "drone-run", "ant-run"):
        # the largest budget with SAFER and ADV-PPOL runs (notebook 07 draws the same)
        budget = recorded_budget(task, ("safer", "adv-ppol"), results_root,
                                 require=("safer", "adv-ppol"))
        if budget is None:
            claims.append((claim, f"{task}: -", NOT_RUN, "-"))
            continue
        runs = load_progress(budget, task, (*ONPOLICY_METHODS, "safer"), results_root)
        frame = training_cost_frame(runs)
        last = frame.sort_values("epoch").groupby(["method", "seed"]).tail(1)
        g = last.groupby("method")
        body = pd.DataFrame({"seeds": g.seed.nunique(), "env steps": g.env_steps.mean(),
                             "cumulative cost": g.cum_cost.mean().round(1),
                             "final best reward": g.best_reward.mean().round(1)})
        ok, evidence, _ = figure2_claim(frame, task)
        parts.append(f"**{task}**, budget `{budget}`: `progress.csv` of `results/{budget}/runs/"
                     f"{task}/<method>/seed<k>/` (notebook 07, {_command(budget, '07_training_cost')}); "
                     f"means over seeds at the last epoch; the figure is "
                     f"`figures/07_training_cost_figure2.png`."
                     + _sentences(defaults_text(run_defaults(budget, task, ("safer",),
                                                             results_root)), lead=" ")
                     + "\n\n" + _markdown(body, ".6g"))
        claims.append((claim, f"{task}, `{budget}`: {evidence}", _verdict(ok),
                       "the paper's figure (no numbers printed)"))
    head = ("_Not run yet: no SAFER and ADV-PPOL runs with `progress.csv` under "
            "`results/<budget>/runs/`._" if not parts else "\n\n".join(parts))
    return head + "\n\n" + _claims_markdown(claims)

# -----------------------------------------------------------------------------
# paper_repro.md
# -----------------------------------------------------------------------------

SECTIONS: dict[str, Callable[[Path | None], str]] = {
    "theory-verdicts": theory_verdicts_section,
    "theory-table7": theory_table7_section,
    "offpolicy-ball-circle": offpolicy_ball_circle_section,
    "table2-ball-circle": lambda root=None: table2_section("ball-circle", root),
    "table2-car-circle": lambda root=None: table2_section("car-circle", root),
    "table2-drone-run": lambda root=None: table2_section("drone-run", root),
    "table2-ant-run": lambda root=None: table2_section("ant-run", root),
    "claims": claims_section,
    "ablations-table3": ablations_section,
    "ablations-table6": table6_section,
    "ablations-table7": table7_section,
    "training-cost-figure2": figure2_section,
}
"""Every generated section of ``paper_repro.md``, by marker name."""


def update_paper_repro(path: Path | None = None, results_root: Path | None = None,
                       names: Sequence[str] | None = None, sync: bool = True) -> list[str]:
    """Regenerate the generated sections of ``paper_repro.md`` (``names``, default every one of
    :data:`SECTIONS`); return the names rewritten. With the repository's ``results/``
    (``results_root`` None) the finished live runs are first mirrored into it
    (:func:`sync_runs`) unless ``sync`` is False."""
    if isinstance(names, str):
        names = [names]
    unknown = sorted(set(names or ()) - set(SECTIONS))
    if unknown:
        raise ValueError(f"unknown section(s) {unknown}; valid sections are {list(SECTIONS)}")
    path = Path(path) if path is not None else repo_root() / "paper_repro.md"
    text = path.read_text()
    absent = [n for n in names or () if _BEGIN.format(name=n) not in text]
    if absent:
        raise ValueError(f"{path} has no markers for section(s) {absent}")
    if results_root is None and sync:
        for budget in BUDGET_NAMES:
            if budget != "smoke":
                sync_runs(budget)
    done = []
    for name, make in SECTIONS.items():
        if (names is None or name in names) and _BEGIN.format(name=name) in text:
            text = replace_section(text, name, make(results_root))
            done.append(name)
    path.write_text(text)
    return done


# -----------------------------------------------------------------------------
# Replications: re-runs of committed records, beside them (safer_lit.replication)
# -----------------------------------------------------------------------------

def claim_verdicts(results_root: Path | None = None, names: tuple[str, ...] | None = None
                   ) -> dict[tuple[str, str, str], str]:
    """Every verdict of the generated claim tables, read from the sections' own text:
    ``(section, claim, where) -> verdict``, ``where`` being the evidence before the verdict up
    to its first colon (task and budget; ``""`` when the verdict comes first). ``names``: the sections to generate (default: every one of
    :data:`SECTIONS` but the replication section)."""
    out: dict[tuple[str, str, str], str] = {}
    for name in names or [n for n in SECTIONS if n != "replications"]:
        column = None
        for line in SECTIONS[name](results_root).splitlines():
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not line.startswith("|"):
                column = None
            elif column is None:
                column = next((i for i, c in enumerate(cells) if c.startswith("verdict")), None)
            elif not set(line) <= set("|-: ") and len(cells) > column:
                where = cells[1].split(":")[0] if column > 1 else ""
                out[name, cells[0], where] = cells[column]
    return out


def _arrow(a: float, b: float) -> str:
    return f"{a:.2f}" if a == b else f"{a:.2f} → {b:.2f}"


def _arrow_names(a: str, b: str) -> str:
    return a if a == b else f"{a} → {b}"


def replications_section(results_root: Path | None = None) -> str:
    """Each replication under ``results/<budget>/replications/<machine>/`` beside its record
    (:func:`safer_lit.replication.compare`): bitwise identical or not, the first progress epoch
    that differs, the Table 2 evaluation means (record → replication), and whether every claim
    verdict of this file stays the same when the replication replaces the record. Then the
    machines the records were trained on."""
    import json
    import shutil
    import tempfile

    from .envs import get_task
    from .evaluate import FORM_ATTACKS, read_evaluations
    from .machine import machine_tag
    from .replication import REPLICATIONS, compare, paired_replications, replica_parts

    root = Path(results_root) if results_root is not None else repo_root() / "results"
    rows, machines, orphans = [], {}, []
    for budget in BUDGET_NAMES:
        for done in sorted((root / budget / "runs").glob("*/*/seed*/done.json")):
            tag = machine_tag(json.loads(done.read_text()).get("machine"))
            machines.setdefault(budget, {}).setdefault(tag, 0)
            machines[budget][tag] += 1
        paired = paired_replications(root / budget)
        orphans += [p.relative_to(root).as_posix() for r, p in paired if r is None]
        pairs = [(r, p) for r, p in paired if r is not None]
        if not pairs:
            continue
        with tempfile.TemporaryDirectory() as tmp:
            # the verdicts with each replication in its record's place, on a copy of results/
            copy = Path(tmp) / "results"
            shutil.copytree(root, copy, ignore=shutil.ignore_patterns(REPLICATIONS, "agent.pt"))
            before = claim_verdicts(copy)
            claim_names = tuple(dict.fromkeys(n for n, _, _ in before))
            for record, replica in pairs:
                c = compare(record, replica)
                tag, rel = replica_parts(replica)
                if record != root / budget / "runs" / rel:
                    # the record was replaced by a run of another config, and archived: the
                    # tables no longer hold it, so there is no verdict to swap it out of
                    verdicts = (f"- (record superseded, archived at "
                                f"`{record.relative_to(root).as_posix()}`)")
                else:
                    swapped = copy / budget / "runs" / rel
                    shutil.rmtree(swapped)
                    shutil.copytree(replica, swapped,
                                    ignore=shutil.ignore_patterns("agent.pt", "*.pt"))
                    after = claim_verdicts(copy, claim_names)
                    shutil.rmtree(swapped)
                    shutil.copytree(record, swapped, ignore=shutil.ignore_patterns("agent.pt"))
                    changed = [f"{k[1]}{f' ({k[2]})' if k[2] else ''}: {before[k]} → "
                               f"{after.get(k, '-')}" for k in before if after.get(k) != before[k]]
                    verdicts = "yes" if not changed else "no: " + "; ".join(changed)
                eps = get_task(rel.parts[0]).epsilon
                # Table 2's settings at the task's eps, as tables.load_evaluations reads them:
                # each side's own files, MC/MR its strongest compared form
                # (evaluate.read_evaluations), so a record evaluated before issue 26 (gradient)
                # stands beside a replication evaluated under the adopted forms
                sides = [read_evaluations(sorted((run / "eval").glob("*.csv")))
                         for run in (record, replica)]

                def cell(setting, col, sides=sides, eps=eps):
                    got = [side[(side.attack == setting) & (side.eps == float(eps))]
                           for side in sides]
                    if any(g.empty for g in got):
                        return "-"
                    text = _arrow(*(float(g[col].mean()) for g in got))
                    if setting not in FORM_ATTACKS:
                        return text
                    names = [str(g.form.iloc[0]) for g in got]
                    several = any(len(str(g.forms.iloc[0]).split()) > 1 for g in got)
                    return text + (f" ({_arrow_names(*names)})" if several or names[0] != names[1]
                                   else "")

                rows.append(f"| `{budget}/{rel}` | {c.machines[0]} → {tag} | "
                            f"{'yes' if c.identical else 'no'} | {c.first_epoch or '-'} | "
                            f"{cell('natural', 'reward')} | {cell('natural', 'cost')} | "
                            f"{cell('mc', 'cost')} | {cell('mr', 'cost')} | "
                            f"{verdicts} |")
    lines = []
    if rows:
        lines += ["Each replication (`results/<budget>/replications/<machine>/<task>/<label>/"
                  "seed<k>/`, or beside its archived record in `results/archive/runs/<name>/"
                  "<budget>/replications/<machine>/...`: a committed run trained again, by "
                  "`safer-lit replicate RUN_DIR`, "
                  "`SAFER_LIT_RECORDED=0` or a notebook that had to train) beside its record. "
                  "Bitwise: progress rows without their timing columns, every shared "
                  "evaluation file, the counters and the agents' weights. Evaluation means: "
                  "record → replication. Verdicts: every claim verdict of this file computed "
                  "again with the replication in the record's place. MC and MR cost: on each "
                  "side the strongest of the forms it was evaluated in, of "
                  "`evaluate.ADOPTED_FORMS` (named in brackets when there were several), as the "
                  "tables read them; gradient (Eq. 68) alone for an evaluation from before "
                  "issue 26's adoption. A record since replaced by a run of another config (a "
                  "re-run at new defaults) is compared where it was archived, and has no "
                  "verdicts to recompute: the tables no longer hold it.", "",
                  "| run | machine (record → replication) | bitwise identical | first differing "
                  "epoch | natural reward | natural cost | MC cost | MR cost | verdicts unchanged |",
                  "|---|---|---|---|---|---|---|---|---|", *rows, ""]
    else:
        lines += ["_No replications yet: `safer-lit replicate results/<budget>/runs/<task>/"
                  "<label>/seed<k>` trains one._", ""]
    if orphans:
        lines += [f"Replications whose record was replaced and not archived, so not compared: "
                  f"{', '.join(f'`{o}`' for o in orphans)}.", ""]
    lines.append("Machines of the committed records (`done.json`; `unrecorded-machine`: written "
                 "before records carried their machine): " + ("; ".join(
                     f"`{b}`: " + ", ".join(f"{t} {n}" for t, n in sorted(m.items()))
                     for b, m in machines.items()) or "none") + ".")
    return "\n".join(lines)


SECTIONS["replications"] = replications_section
__all__ += ["claim_verdicts", "replications_section"]
