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

__all__ = ["replace_section", "largest_budget_with", "theory_verdicts_section",
           "theory_table7_section", "SECTIONS", "update_paper_repro"]

_BEGIN = "<!-- generated:{name} begin -->"
_END = "<!-- generated:{name} end -->"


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


SECTIONS: dict[str, Callable[[Path | None], str]] = {
    "theory-verdicts": theory_verdicts_section,
    "theory-table7": theory_table7_section,
}


def update_paper_repro(path: Path | None = None, results_root: Path | None = None) -> list[str]:
    """Regenerate every generated section of ``paper_repro.md``; return the names rewritten."""
    path = Path(path) if path is not None else repo_root() / "paper_repro.md"
    text = path.read_text()
    done = []
    for name, make in SECTIONS.items():
        if _BEGIN.format(name=name) in text:
            text = replace_section(text, name, make(results_root))
            done.append(name)
    path.write_text(text)
    return done
