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
           "theory_table7_section", "SECTIONS", "update_paper_repro"]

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
    """Table 2 / 5 rows for the off-policy runs that exist on Ball-Circle, beside the paper.

    Reads every ``results/<budget>/runs/ball-circle/<method>/seed<k>/eval/{natural,mc,mr}_eps0.05_*``
    file (written by ``evaluate_cached`` in notebooks 04 and 05 under ``runs/``, mirrored by
    :func:`sync_runs`), reports mean +- std
    over episodes and seeds, and checks issue 5's targets by the rules written below.
    """
    from .evaluate import paper_reference

    root = Path(results_root) if results_root is not None else repo_root() / "results"
    files = sorted((root / budget / "runs" / "ball-circle").glob("*/seed*/eval/*_eps0.05_*.csv"))
    frames = [pd.read_csv(f) for f in files if f.name.split("_")[0] in ("natural", "mc", "mr")]
    if not frames:
        return f"_Not run yet: no Ball-Circle evaluations under `results/{budget}/runs/`._"
    df = pd.concat(frames, ignore_index=True)
    seeds = df.groupby("method").seed.unique().map(lambda s: ", ".join(map(str, sorted(s))))
    stats = df.groupby(["method", "attack"])[["reward", "cost"]].agg(["mean", "std"])
    paper = paper_reference("ball-circle").set_index(["method", "attack"])
    rows = []
    for (method, attack), r in stats.iterrows():
        ref = paper.loc[(method, attack)] if (method, attack) in paper.index else None
        rows.append({"method": method, "seeds": seeds[method], "attack": attack,
                     "reward": f"{r[('reward', 'mean')]:.1f} ± {r[('reward', 'std')]:.1f}",
                     "cost": f"{r[('cost', 'mean')]:.2f} ± {r[('cost', 'std')]:.2f}",
                     "paper reward": "-" if ref is None else f"{ref.paper_reward:g}",
                     "paper cost": "-" if ref is None else f"{ref.paper_cost:g}"})
    table = pd.DataFrame(rows).set_index("method")
    mean = df.groupby(["method", "attack"])[["reward", "cost"]].mean()

    def m(method, attack, col):
        return mean.loc[(method, attack), col] if (method, attack) in mean.index else None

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
    verdicts = "\n".join(f"| {claim} | {'met' if ok else 'NOT met'} | {value} |"
                         for claim, ok, value in checks)
    return (f"Budget `{budget}`, Ball-Circle, eps = 0.05, {df.episode.nunique()} deterministic "
            f"episodes per seed, MC/MR with 200 steps at lr 0.2. Files: `results/{budget}/runs/ball-circle/"
            f"<method>/seed<k>/eval/`, written by notebooks 04/05 "
            f"({_command(budget, '04_attacks')}; training by `offpolicy.train`). Means are over "
            f"episodes and the seeds listed; the paper's over 50 episodes x 5 seeds.\n\n"
            + _markdown(table) + "\n\n| target (issue 5) | verdict | ours |\n|---|---|---|\n"
            + verdicts)


SECTIONS: dict[str, Callable[[Path | None], str]] = {
    "theory-verdicts": theory_verdicts_section,
    "theory-table7": theory_table7_section,
    "offpolicy-ball-circle": offpolicy_ball_circle_section,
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
