"""Run the package's notebooks headless with papermill, at a chosen budget.

The jupytext ``py:percent`` files in ``notebooks/`` are the source of truth.
:func:`run_notebooks` converts each to an in-memory notebook, injects the
parameters (``BUDGET`` first) after its ``parameters`` cell and executes it
with papermill, writing the executed copy to ``build/<budget>/<name>.ipynb``.

Everything that can be checked without a kernel is checked first: the budget,
the notebook names, and the names and types of extra parameters (against the
literals of each notebook's ``parameters`` cell). A bad value therefore fails
at once, with the valid choices in the message.
"""

from __future__ import annotations

import ast
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable
from unittest import mock

from .budgets import get_budget
from .paths import build_dir, notebooks_dir

__all__ = ["NotebookResult", "READING_ORDER", "discover", "index", "parameters_of",
           "run_notebooks"]

#: the matplotlib backend the kernels run with: figures shown as cell outputs
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"


#: The order a reader takes the package's notebooks in, which is also the order
#: :func:`run_notebooks` runs them in: by number, except that ``08_robust_mstep`` (one SAFER
#: update taken apart) comes after the attacks it uses (04) and before the experiments (05-07).
READING_ORDER: tuple[str, ...] = (
    "00_index", "01_cmdp", "02_estep_dual", "03_theory_bounds", "04_attacks", "08_robust_mstep",
    "05_main_results", "06_ablations", "07_training_cost")


@dataclass
class NotebookResult:
    """Outcome of one notebook run."""

    name: str
    output: Path
    seconds: float
    ok: bool
    error: str = ""
    cell: int | None = field(default=None)


def discover(directory: Path | None = None) -> dict[str, Path]:
    """Map notebook name (file stem, e.g. ``01_cmdp``) to its ``py:percent`` source, in the
    reading order: the notebooks of :data:`READING_ORDER` in its order, then any other by name.

    Only files named ``NN_*.py`` count, so helper scripts can sit beside them.
    """
    directory = Path(directory) if directory is not None else notebooks_dir()
    rank = {name: i for i, name in enumerate(READING_ORDER)}
    found = sorted(directory.glob("[0-9][0-9]_*.py"),
                   key=lambda p: (rank.get(p.stem, len(rank)), p.stem))
    return {p.stem: p for p in found}


def index(directory: Path | None = None) -> list[dict[str, str]]:
    """The reading order (:func:`discover`): each notebook's name, title and what it reproduces.

    Read from the notebook's title cell (``# NN · Title``) and its ``*Reproduces: ...*``
    line, so the index cannot drift from the notebooks themselves. A notebook without
    either raises ``ValueError`` (every notebook must say what it reproduces).
    """
    import re

    rows = []
    for name, path in discover(directory).items():
        text = path.read_text()
        title = re.search(r"^# # \d\d · (.+)$", text, flags=re.M)
        found = re.search(r"^# \*Reproduces:(.+?)\*\s*$", text, flags=re.M | re.S)
        if title is None or found is None:
            raise ValueError(f"notebook {name} lacks a '# NN · Title' cell or a "
                             f"'*Reproduces: ...*' line")
        reproduces = " ".join(line.lstrip("#").strip() for line in found.group(1).splitlines())
        # the paper is cited in full once, in the index's own title cell
        reproduces = re.sub(r" of Liu et al\., \"[^\"]+\" \(ICML 2023\)", "", reproduces)
        rows.append({"notebook": name, "title": title.group(1).strip(),
                     "reproduces": reproduces.strip()})
    return rows


def _read(path: Path):
    import jupytext

    return jupytext.read(path, fmt="py:percent")


def parameters_of(path: Path) -> dict[str, Any]:
    """The literal parameters of a notebook's single ``parameters`` cell.

    Raises ``ValueError`` unless there is exactly one such cell, it holds only
    ``NAME = <literal>`` assignments, and its first one is ``BUDGET``.
    """
    nb = _read(Path(path))
    cells = [c for c in nb.cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    if len(cells) != 1:
        raise ValueError(f"{path}: expected exactly one 'parameters' cell, found {len(cells)}")
    params: dict[str, Any] = {}
    tree = ast.parse(cells[0].source)
    for node in tree.body:
        if not (isinstance(node, ast.Assign) and len(node.targets) == 1
                and isinstance(node.targets[0], ast.Name)):
            raise ValueError(f"{path}: the parameters cell may hold only NAME = literal lines")
        try:
            params[node.targets[0].id] = ast.literal_eval(node.value)
        except ValueError:
            raise ValueError(f"{path}: parameter {node.targets[0].id} is not a literal") from None
    if not params or next(iter(params)) != "BUDGET":
        raise ValueError(f"{path}: the first line of the parameters cell must be BUDGET = ...")
    return params


def _check_extra(name: str, defaults: dict[str, Any], extra: dict[str, Any]) -> None:
    for key, value in extra.items():
        if key == "BUDGET":
            raise ValueError("pass the budget with --budget, not as a parameter")
        if key not in defaults:
            raise ValueError(f"notebook {name} has no parameter {key!r}; its parameters are "
                             f"{list(defaults)}")
        want = type(defaults[key])
        if defaults[key] is not None and not (type(value) is want
                                              or (want is float and type(value) is int)):
            raise TypeError(f"parameter {key} of notebook {name} must be {want.__name__} like its "
                            f"default {defaults[key]!r}; got {value!r} ({type(value).__name__})")


def run_notebooks(budget: str = "small", only: Iterable[str] | None = None,
                  out: Path | str | None = None, parameters: dict[str, Any] | None = None,
                  directory: Path | None = None, echo=None) -> list[NotebookResult]:
    """Execute notebooks at ``budget``; return one :class:`NotebookResult` each.

    ``only`` restricts the run to some notebook names; ``out`` is the output
    folder (default ``build/<budget>``); ``parameters`` are extra papermill
    parameters such as ``{"SEED": 1}``. Validation errors raise before any
    kernel starts. A failing notebook does not stop the others.
    """
    get_budget(budget)  # rejects an unknown budget with the valid names
    available = discover(directory)
    if not available:
        raise ValueError(f"no notebooks (NN_name.py) found in {directory or notebooks_dir()}")
    names = list(only) if only else list(available)
    unknown = [n for n in names if n not in available]
    if unknown:
        raise ValueError(f"unknown notebook(s) {unknown}; valid notebooks are {list(available)}")
    extra = dict(parameters or {})
    for name in names:
        _check_extra(name, parameters_of(available[name]), extra)

    import papermill as pm

    echo = echo or (lambda line: print(line, flush=True))
    _use_this_python_for_kernels()
    out_dir = Path(out) if out is not None else build_dir(budget)
    out_dir.mkdir(parents=True, exist_ok=True)
    cwd = available[names[0]].parent.parent  # the repo root: figures/ and runs/ resolve there
    results = []
    for i, name in enumerate(names, 1):
        target = out_dir / f"{name}.ipynb"
        echo(f"[{i}/{len(names)}] {name} (budget={budget}) ...")
        start = time.perf_counter()
        try:
            # Kernels inherit MPLBACKEND, which the Makefile and CI set to Agg for headless
            # scripts; under Agg a kernel shows no figure, and `make html` would embed none.
            with mock.patch.dict(os.environ, {"MPLBACKEND": INLINE_BACKEND}):
                pm.execute_notebook(_read(available[name]), str(target),
                                    parameters={"BUDGET": budget, **extra},
                                    kernel_name="python3", language="python",
                                    progress_bar=False, cwd=str(cwd), log_output=False)
            result = NotebookResult(name, target, time.perf_counter() - start, ok=True)
            echo(f"    ok in {result.seconds:.1f} s -> {target}")
        except pm.PapermillExecutionError as err:
            result = NotebookResult(name, target, time.perf_counter() - start, ok=False,
                                    error=f"{err.ename}: {err.evalue}", cell=err.cell_index)
            echo(f"    FAILED in cell {err.cell_index} (execution count {err.exec_count}) "
                 f"after {result.seconds:.1f} s: {result.error}\n    see {target}")
        except Exception as err:  # kernel death, bad notebook JSON, ...
            result = NotebookResult(name, target, time.perf_counter() - start, ok=False,
                                    error=f"{type(err).__name__}: {err}")
            echo(f"    FAILED after {result.seconds:.1f} s: {result.error}")
        results.append(result)
    return results


def parse_parameter(text: str) -> tuple[str, Any]:
    """``"SEED=1"`` -> ``("SEED", 1)``; the value is a Python literal (``true``/``false`` too), or else a string."""
    if "=" not in text:
        raise ValueError(f"parameter {text!r} must look like NAME=VALUE")
    key, raw = text.split("=", 1)
    if raw.strip().lower() in ("true", "false"):     # shell users write true/false
        return key.strip(), raw.strip().lower() == "true"
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        value = raw
    return key.strip(), value


def _use_this_python_for_kernels() -> None:
    # The "python3" kernelspec runs `python` from PATH; put this interpreter's
    # folder first so the kernel imports the same safer_lit (e.g. .venv/bin).
    # Kernels inherit the environment: one BLAS thread each (see runs.single_threaded).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    here = os.path.dirname(sys.executable)
    path = os.environ.get("PATH", "").split(os.pathsep)
    if not path or path[0] != here:
        os.environ["PATH"] = os.pathsep.join([here, *path])
