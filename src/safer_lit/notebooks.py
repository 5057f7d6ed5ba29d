"""Run the package's notebooks headless with papermill, at a chosen budget.

The jupytext ``py:percent`` files in ``notebooks/`` are the source of truth.
:func:`run_notebooks` converts each to an in-memory notebook, injects the
parameters (``BUDGET`` first) after its ``parameters`` cell and executes it
with papermill, writing the executed copy to ``build/<budget>/<name>.ipynb``.
While it runs, the terminal shows which code cell runs, out of how many, and the
kernel's own progress bars (a training cell's epochs), live: see :class:`CellProgress`.
The kernels talk to the runner over IPC sockets, not TCP on localhost.

:func:`build_html` renders executed notebooks as HTML pages that need no network:
MathJax is copied beside them from the ``jupyter-server-mathjax`` package.

Everything that can be checked without a kernel is checked first: the budget,
the notebook names, and the names and types of extra parameters (against the
literals of each notebook's ``parameters`` cell). A bad value therefore fails
at once, with the valid choices in the message.
"""

from __future__ import annotations

import ast
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable
from unittest import mock

from .budgets import get_budget
from .paths import build_dir, notebooks_dir
from .progress import StatusLines, quiet

__all__ = ["CellProgress", "NotebookResult", "build_html", "discover", "index", "mathjax_dir",
           "parameters_of", "run_notebooks"]

#: the matplotlib backend the kernels run with: figures shown as cell outputs
INLINE_BACKEND = "module://matplotlib_inline.backend_inline"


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
    """Map notebook name (file stem, e.g. ``01_cmdp``) to its ``py:percent`` source.

    Only files named ``NN_*.py`` count, so helper scripts can sit beside them.
    """
    directory = Path(directory) if directory is not None else notebooks_dir()
    found = sorted(p for p in directory.glob("[0-9][0-9]_*.py"))
    return {p.stem: p for p in found}


def index(directory: Path | None = None) -> list[dict[str, str]]:
    """The reading order: each notebook's name, title and what it reproduces.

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


class CellProgress:
    r"""The terminal's view of one notebook run: the code cell that runs, and the kernel's bars.

    papermill calls it as the notebook client's ``on_notebook_start`` and ``on_cell_execute``
    hooks, and writes the kernel's stderr stream to it (``stderr_file``), as the kernel sends
    it. The status shows ``cell k/n`` (code cells, the injected parameters included) with the
    cell's first line, and below it the kernel's unfinished stderr line: a ``tqdm`` bar redraws
    itself with ``\r``, so that line is the bar's latest state. Finished stderr lines (a closed
    bar, a warning) are printed above the status and stay.
    """

    def __init__(self, status: StatusLines):
        self.status = status
        self.total = 0
        self.cell = 0
        self._source = ""
        self._pending = ""      # kernel stderr after its last newline

    @staticmethod
    def executes(cell) -> bool:
        """Whether nbclient sends ``cell`` to the kernel (a code cell with some source)."""
        return cell.get("cell_type") == "code" and bool(cell.get("source", "").strip())

    def on_notebook_start(self, notebook, **_) -> None:
        self.total = sum(self.executes(c) for c in notebook.cells)
        self.cell = 0

    def on_cell_execute(self, cell, cell_index, **_) -> None:
        self.cell += 1
        lines = [line.strip() for line in cell.source.splitlines() if line.strip()]
        self._source = lines[0] if lines else ""
        self._pending = ""
        self._show()

    def _show(self, above: Iterable[str] = ()) -> None:
        # the kernel's line is not indented: its bar is as wide as the terminal already
        self.status.set(f"    cell {self.cell}/{self.total}: {self._source}", self._pending,
                        above=above)

    @staticmethod
    def _latest(text: str) -> str:
        # what a terminal would show of text: the part after its last carriage return
        parts = [p for p in text.split("\r") if p.strip()]
        return parts[-1] if parts else ""

    def write(self, text: str) -> int:
        *finished, rest = (self._pending + text).split("\n")
        self._pending = self._latest(rest)
        self._show(above=[self._latest(line) for line in finished if self._latest(line).strip()])
        return len(text)

    def flush(self) -> None:
        pass

    def close(self) -> None:
        """End of the notebook: the status goes (the runner prints its verdict instead)."""
        self.status.clear()


#: kernels listen on IPC (Unix) sockets: no TCP port, and no "Kernel is running over TCP
#: without encryption" warning from every kernel
KERNEL_TRANSPORT = "ipc"
#: the longest socket path a Unix domain socket takes (sun_path holds 108 bytes on Linux)
_MAX_SOCKET_PATH = 107


def _kernel_config(sockets: str):
    """Kernel-manager config: IPC sockets ``<sockets>/kernel-<n>``, one folder per kernel.

    Without an explicit ``ip`` jupyter_client names the sockets ``kernel-ipc-<n>`` in the
    working folder, where two kernels started from the same folder would collide.
    """
    from traitlets.config import Config

    ip = os.path.join(sockets, "kernel")
    if len(f"{ip}-99") > _MAX_SOCKET_PATH:
        raise ValueError(f"the kernel socket path {ip!r} is longer than a Unix socket allows "
                         f"({_MAX_SOCKET_PATH} bytes): set TMPDIR to a shorter folder")
    return Config({"KernelManager": {"transport": KERNEL_TRANSPORT, "ip": ip}})


def run_notebooks(budget: str = "small", only: Iterable[str] | None = None,
                  out: Path | str | None = None, parameters: dict[str, Any] | None = None,
                  directory: Path | None = None, echo=None, show_progress: bool | None = None,
                  stream=None) -> list[NotebookResult]:
    """Execute notebooks at ``budget``; return one :class:`NotebookResult` each.

    ``only`` restricts the run to some notebook names; ``out`` is the output
    folder (default ``build/<budget>``); ``parameters`` are extra papermill
    parameters such as ``{"SEED": 1}``. Validation errors raise before any
    kernel starts. A failing notebook does not stop the others.

    ``echo`` receives one line per notebook (default: print). ``show_progress``
    (default: unless :func:`~safer_lit.progress.quiet`) shows each notebook's
    :class:`CellProgress` on ``stream`` (default stderr).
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
    show_progress = not quiet() if show_progress is None else show_progress
    _use_this_python_for_kernels()
    out_dir = Path(out) if out is not None else build_dir(budget)
    out_dir.mkdir(parents=True, exist_ok=True)
    cwd = available[names[0]].parent.parent  # the repo root: figures/ and runs/ resolve there
    results = []
    for i, name in enumerate(names, 1):
        target = out_dir / f"{name}.ipynb"
        echo(f"[{i}/{len(names)}] {name} (budget={budget}) ...")
        start = time.perf_counter()
        cells = CellProgress(StatusLines(stream)) if show_progress else None
        hooks = ({"stderr_file": cells, "on_notebook_start": cells.on_notebook_start,
                  "on_cell_execute": cells.on_cell_execute} if cells else {})
        try:
            # Kernels inherit MPLBACKEND, which the Makefile and CI set to Agg for headless
            # scripts; under Agg a kernel shows no figure, and `make html` would embed none.
            try:
                with (mock.patch.dict(os.environ, {"MPLBACKEND": INLINE_BACKEND}),
                      tempfile.TemporaryDirectory(prefix="safer-lit-kernel-") as sockets):
                    pm.execute_notebook(_read(available[name]), str(target),
                                        parameters={"BUDGET": budget, **extra},
                                        kernel_name="python3", language="python",
                                        progress_bar=False, cwd=str(cwd), log_output=False,
                                        config=_kernel_config(sockets), **hooks)
            finally:
                if cells:
                    cells.close()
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


# --- HTML pages that work offline --------------------------------------------------------

#: the cells the student versions leave out (the ``self-check`` cells stay)
STUDENT_REMOVED_TAGS = ("solution",)
#: MathJax 2 (what nbconvert's templates configure) with TeX input and the Safe extension
MATHJAX_CONFIG = "TeX-AMS-MML_HTMLorMML-full,Safe"
#: jupyter-server-mathjax ships the STIX-Web fonts only; MathJax's default TeX fonts would be
#: missing files, and the math would fall back to whatever serif font the reader has
MATHJAX_PAGE_CONFIG = {"HTML-CSS": {"availableFonts": [], "preferredFont": None,
                                    "webFont": "STIX-Web", "imageFont": None}}
#: the page template: nbconvert's ``lab`` page with the font choice above, and without
#: require.js, which only widgets and JavaScript outputs use (the notebooks have neither) and
#: which nbconvert loads from a CDN
_OFFLINE_TEMPLATE = """{%- extends 'index.html.j2' -%}
{%- block html_head_js_requirejs -%}{%- endblock html_head_js_requirejs -%}
{%- block html_head_js_mathjax -%}
<script type="text/x-mathjax-config">MathJax.Hub.Config(PAGE_CONFIG);</script>
{{ super() }}
{%- endblock html_head_js_mathjax -%}
"""


def mathjax_dir() -> Path:
    """The MathJax 2 folder that the ``jupyter-server-mathjax`` package ships (not imported)."""
    import importlib.util

    spec = importlib.util.find_spec("jupyter_server_mathjax")
    if spec is None or not spec.submodule_search_locations:
        raise ModuleNotFoundError("the HTML pages need MathJax from the jupyter-server-mathjax "
                                  "package, which is not installed: pip install -r environment.lock")
    static = Path(next(iter(spec.submodule_search_locations))) / "static"
    if not (static / "MathJax.js").is_file():
        raise FileNotFoundError(f"{static} holds no MathJax.js: reinstall jupyter-server-mathjax")
    return static


def _exporter(kind: str, mathjax_url: str, student: bool):
    from jinja2 import DictLoader
    from nbconvert import HTMLExporter, NotebookExporter
    from traitlets.config import Config

    config = Config()
    if student:
        config.TagRemovePreprocessor.enabled = True
        config.TagRemovePreprocessor.remove_cell_tags = set(STUDENT_REMOVED_TAGS)
    if kind == "notebook":
        return NotebookExporter(config=config)
    config.HTMLExporter.embed_images = True
    config.HTMLExporter.mathjax_url = mathjax_url
    template = _OFFLINE_TEMPLATE.replace("PAGE_CONFIG", json.dumps(MATHJAX_PAGE_CONFIG))
    return HTMLExporter(config=config, template_file="safer_lit_offline.html.j2",
                        extra_loaders=[DictLoader({"safer_lit_offline.html.j2": template})])


def build_html(budget: str = "small", source: Path | str | None = None,
               out: Path | str | None = None, only: Iterable[str] | None = None,
               mathjax_url: str | None = None) -> dict[str, list[Path]]:
    """Render executed notebooks as course pages that need no network; return the files.

    Reads the executed ``NN_*.ipynb`` in ``source`` (default ``build/<budget>``, where
    :func:`run_notebooks` writes them) and writes, under ``out`` (default the same folder):

    * ``html/NN_name.html``: the page, figures embedded;
    * ``html-student/NN_name.html`` and ``student/NN_name.ipynb``: the same without the
      cells tagged ``solution`` (the ``self-check`` cells stay);
    * ``mathjax/``: a copy of MathJax, which every page loads as ``../mathjax/MathJax.js``,
      so the folder ``out`` can be opened, moved or zipped and the math still renders.

    ``mathjax_url`` replaces that address (the tests point it at a CDN to check that a page
    which needs the network does not render offline). Raises ``ValueError`` when there are
    no executed notebooks, or ``only`` names one that is not there.
    """
    get_budget(budget)
    source = Path(source) if source is not None else build_dir(budget)
    out = Path(out) if out is not None else source
    executed = {p.stem: p for p in sorted(source.glob("[0-9][0-9]_*.ipynb"))}
    if not executed:
        raise ValueError(f"no executed notebooks in {source}: run `safer-lit notebooks run "
                         f"--budget {budget}` (or make repro) first")
    names = list(only) if only else list(executed)
    unknown = [n for n in names if n not in executed]
    if unknown:
        raise ValueError(f"no executed notebook(s) {unknown} in {source}; there are "
                         f"{list(executed)}")
    import shutil

    if mathjax_url is None:
        shutil.copytree(mathjax_dir(), out / "mathjax", dirs_exist_ok=True)
        mathjax_url = f"../mathjax/MathJax.js?config={MATHJAX_CONFIG}"
    targets = {"html": ("html", False, ".html"), "html-student": ("html", True, ".html"),
               "student": ("notebook", True, ".ipynb")}
    written: dict[str, list[Path]] = {}
    for folder, (kind, student, suffix) in targets.items():
        exporter = _exporter(kind, mathjax_url, student)
        (out / folder).mkdir(parents=True, exist_ok=True)
        for name in names:
            body, _ = exporter.from_filename(str(executed[name]))
            target = out / folder / f"{name}{suffix}"
            target.write_text(body, encoding="utf-8")
            written.setdefault(folder, []).append(target)
    return written
