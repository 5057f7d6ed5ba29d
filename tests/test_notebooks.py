"""Every notebook: its structure, and a real papermill run at the smoke budget."""

import json
import subprocess
import sys

import pytest

from safer_lit.notebooks import discover, parameters_of, run_notebooks

NOTEBOOKS = discover()


def test_there_are_notebooks():
    assert "01_cmdp" in NOTEBOOKS


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_structure(name):
    """One parameters cell of literals starting with BUDGET = "small"; a summary and exercises."""
    path = NOTEBOOKS[name]
    params = parameters_of(path)
    assert params["BUDGET"] == "small"
    text = path.read_text()
    assert '# %% tags=["parameters"]\nBUDGET = "small"' in text
    assert "from_parameters(" in text, "the notebook must validate its parameters"
    assert "## Summary" in text and "## Exercises" in text
    # notebooks import from safer_lit and never define functions of their own
    assert "\ndef " not in text, "define functions in src/safer_lit, not in the notebook"


@pytest.mark.notebooks
@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_runs_at_smoke_budget(name, tmp_path):
    results = run_notebooks("smoke", only=[name], out=tmp_path, echo=lambda line: None)
    assert len(results) == 1
    result = results[0]
    assert result.ok, f"{name} failed in cell {result.cell}: {result.error}"
    executed = json.loads((tmp_path / f"{name}.ipynb").read_text())
    injected = [c for c in executed["cells"]
                if "injected-parameters" in c["metadata"].get("tags", [])]
    assert injected and 'BUDGET = "smoke"' in "".join(injected[0]["source"])
    # every cell that saves a figure also shows it, so `make html` embeds it
    for cell in executed["cells"]:
        if cell["cell_type"] == "code" and "save_figure(" in "".join(cell["source"]):
            shown = [o for o in cell["outputs"] if "image/png" in o.get("data", {})]
            assert shown, f"{name}: a cell saves a figure but shows none:\n{''.join(cell['source'])[:300]}"


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "safer_lit.cli", *args],
                          capture_output=True, text=True, timeout=120)


def test_cli_rejects_unknown_budget_at_once():
    proc = _cli("notebooks", "run", "--budget", "tiny")
    assert proc.returncode == 2
    assert "tiny" in proc.stderr and "smoke" in proc.stderr and "paper" in proc.stderr


def test_cli_rejects_unknown_notebook():
    proc = _cli("notebooks", "run", "--budget", "smoke", "--only", "99_nope")
    assert proc.returncode == 2
    assert "99_nope" in proc.stderr and "01_cmdp" in proc.stderr


def test_cli_rejects_parameter_of_wrong_type_before_kernel():
    proc = _cli("notebooks", "run", "--budget", "smoke", "--only", "01_cmdp", "--param", "SEED=abc")
    assert proc.returncode == 2
    assert "SEED" in proc.stderr and "int" in proc.stderr
    proc = _cli("notebooks", "run", "--budget", "smoke", "--only", "01_cmdp", "--param", "NOPE=1")
    assert proc.returncode == 2 and "NOPE" in proc.stderr


def test_failing_notebook_is_reported_with_cell(tmp_path):
    nb_dir = tmp_path / "notebooks"
    nb_dir.mkdir()
    (nb_dir / "90_fails.py").write_text(
        '# %% [markdown]\n# A notebook that fails\n\n'
        '# %% tags=["parameters"]\nBUDGET = "small"\n\n'
        '# %%\nraise RuntimeError("boom " + BUDGET)\n')
    results = run_notebooks("smoke", out=tmp_path / "out", directory=nb_dir, echo=lambda s: None)
    assert not results[0].ok
    assert "RuntimeError" in results[0].error and "boom smoke" in results[0].error
    assert results[0].cell is not None


def test_parse_parameter_reads_shell_booleans_and_literals():
    from safer_lit.notebooks import parse_parameter

    assert parse_parameter("adversarial_stop_gradient=false") == ("adversarial_stop_gradient", False)
    assert parse_parameter("X=True") == ("X", True)
    assert parse_parameter("epochs=10") == ("epochs", 10)
    assert parse_parameter("task=ball-circle") == ("task", "ball-circle")
    with pytest.raises(ValueError, match="NAME=VALUE"):
        parse_parameter("epochs")


def test_cli_run_shows_every_code_cell_and_no_tcp_warning(tmp_path):
    """The terminal names each code cell as it runs, k/n; the kernels print no TCP warning."""
    import os
    import re

    from safer_lit.notebooks import CellProgress, _read

    env = {k: v for k, v in os.environ.items() if k not in ("CI", "SAFER_LIT_QUIET")}
    proc = subprocess.run([sys.executable, "-m", "safer_lit.cli", "notebooks", "run", "--budget",
                           "smoke", "--only", "00_index", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "without encryption" not in proc.stdout + proc.stderr
    # papermill adds the injected-parameters cell to the notebook's own code cells
    n = sum(CellProgress.executes(c) for c in _read(NOTEBOOKS["00_index"]).cells) + 1
    shown = [tuple(map(int, m)) for m in re.findall(r"^    cell (\d+)/(\d+): ", proc.stderr, re.M)]
    assert shown == [(k, n) for k in range(1, n + 1)], proc.stderr


BAR_NOTEBOOK = '''# %% [markdown]
# A notebook whose long cell shows a progress bar

# %% tags=["parameters"]
BUDGET = "small"

# %%
import json, time
from ipykernel.connect import get_connection_info
from safer_lit.progress import progress
print(json.loads(get_connection_info())["transport"])

# %%
for epoch in progress(range(4), desc="epochs"):
    time.sleep(0.5)

# %%
done = True
'''


class _Terminal:
    """A stream that says it is a terminal, and records what was written to it."""

    def __init__(self):
        self.text = ""

    def isatty(self):
        return True

    def write(self, text):
        self.text += text

    def flush(self):
        pass


def test_kernel_bars_reach_the_terminal_while_their_cell_runs(tmp_path, monkeypatch):
    import io

    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("SAFER_LIT_QUIET", raising=False)
    nb_dir = tmp_path / "notebooks"
    nb_dir.mkdir()
    (nb_dir / "91_bar.py").write_text(BAR_NOTEBOOK)
    terminal = _Terminal()
    [result] = run_notebooks("smoke", out=tmp_path / "out", directory=nb_dir,
                             echo=lambda line: None, stream=terminal)
    assert result.ok, result.error
    text = terminal.text
    finished = text.index("epochs: 100%")
    # the bar's first state is drawn live (a redraw, no newline) before the bar finishes,
    # while cell 4/5 runs; the finished bar stays, and cell 5/5 comes after it
    first = text.index("epochs:   0%")
    assert first < finished and "\n" not in text[first:text.index("\r", first)]
    assert text.index("    cell 4/5: for epoch in progress") < first
    assert text.index("| 4/4 [", finished) < text.index("    cell 5/5: done = True")
    assert text.endswith("\r\x1b[K")            # the status is gone when the notebook ends
    executed = json.loads((tmp_path / "out" / "91_bar.ipynb").read_text())
    assert executed["cells"][3]["outputs"][0]["text"] == ["ipc\n"]

    # quiet: nothing on the terminal (and no bar inside the kernel either)
    monkeypatch.setenv("SAFER_LIT_QUIET", "1")
    quiet_stream = io.StringIO()
    [result] = run_notebooks("smoke", out=tmp_path / "quiet", directory=nb_dir,
                             echo=lambda line: None, stream=quiet_stream)
    assert result.ok and quiet_stream.getvalue() == ""
    executed = json.loads((tmp_path / "quiet" / "91_bar.ipynb").read_text())
    assert not [o for o in executed["cells"][4]["outputs"] if "epochs" in "".join(o.get("text", ""))]
