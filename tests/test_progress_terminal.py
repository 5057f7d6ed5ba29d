"""The terminal side of the notebook runner: StatusLines and CellProgress, without a kernel."""

import io

import pytest

from safer_lit.notebooks import CellProgress
from safer_lit.progress import StatusLines, quiet


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def lines(stream):
    return stream.getvalue().splitlines()


def test_line_mode_prints_changes_and_throttles_the_later_lines():
    out, clock = io.StringIO(), Clock()
    status = StatusLines(out, live=False, min_interval=5.0, clock=clock)
    status.set("cell 1/3: a = 1")
    status.set("cell 1/3: a = 1", "bar 0/4")          # a later line alone: throttled
    clock.now = 4.9
    status.set("cell 1/3: a = 1", "bar 1/4")          # still inside the interval
    clock.now = 5.0
    status.set("cell 1/3: a = 1", "bar 2/4")          # the interval passed: printed
    status.print("bar 4/4 done")                       # finished lines always print
    status.set("cell 2/3: b = 2")                      # a new first line always prints
    status.set("cell 2/3: b = 2")                      # no change: nothing
    assert lines(out) == ["cell 1/3: a = 1", "bar 2/4", "bar 4/4 done", "cell 2/3: b = 2"]


def test_live_mode_redraws_in_place_and_keeps_finished_lines_above():
    out = io.StringIO()
    status = StatusLines(out, live=True)
    status.set("cell 1/2: x", "bar 1/4")
    status.print("warning: w")
    status.set("cell 2/2: y")
    status.clear()
    erase_two = "\r\x1b[K\x1b[A\x1b[K"
    assert out.getvalue() == ("cell 1/2: x\nbar 1/4"
                              + erase_two + "warning: w\n" + "cell 1/2: x\nbar 1/4"
                              + erase_two + "cell 2/2: y"
                              + "\r\x1b[K")


def test_live_lines_are_cut_to_the_terminal_width(monkeypatch):
    monkeypatch.setenv("COLUMNS", "30")
    out = io.StringIO()
    StatusLines(out, live=True).set("x" * 100)
    assert out.getvalue() == "x" * 29


def test_relayed_text_loses_its_control_sequences():
    assert StatusLines.clean("\x1b[A\x1b[2Kbar\t 1/4 \x1b[0m  ") == "bar     1/4"


def test_status_lines_reject_a_negative_interval():
    with pytest.raises(ValueError, match="min_interval.*-1"):
        StatusLines(io.StringIO(), min_interval=-1)


def test_live_defaults_to_whether_the_stream_is_a_terminal():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    assert StatusLines(Terminal()).live and not StatusLines(io.StringIO()).live


class Cell(dict):
    """The two fields of an nbformat cell that CellProgress reads, as attributes too."""

    def __getattr__(self, key):
        return self[key]


def test_cell_progress_counts_executed_code_cells_and_shows_the_kernel_bar():
    out, clock = io.StringIO(), Clock()
    cells = CellProgress(StatusLines(out, live=False, min_interval=0.0, clock=clock))
    notebook = Cell(cells=[Cell(cell_type="markdown", source="# Title"),
                           Cell(cell_type="code", source="\n  # train it\nrun()"),
                           Cell(cell_type="code", source="   "),
                           Cell(cell_type="code", source="plot()")])
    cells.on_notebook_start(notebook=notebook)
    assert cells.total == 2
    cells.on_cell_execute(cell=notebook.cells[1], cell_index=1)
    cells.write("\repochs:   0%| | 0/3")                 # a tqdm bar, redrawn with \r
    cells.write("\repochs:  33%| | 1/3\repochs:  67%| | 2/3")   # two redraws in one message
    cells.write("\repochs: 100%| | 3/3\n")              # the bar closes: a finished line
    cells.write("UserWarning: w\n")
    cells.on_cell_execute(cell=notebook.cells[3], cell_index=3)
    cells.close()
    assert lines(out) == ["    cell 1/2: # train it", "epochs:   0%| | 0/3", "epochs:  67%| | 2/3",
                          "epochs: 100%| | 3/3", "UserWarning: w", "    cell 2/2: plot()"]


def test_quiet_follows_ci_and_safer_lit_quiet(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    monkeypatch.delenv("SAFER_LIT_QUIET", raising=False)
    assert not quiet()
    monkeypatch.setenv("SAFER_LIT_QUIET", "1")
    assert quiet()
    monkeypatch.setenv("SAFER_LIT_QUIET", "0")
    monkeypatch.setenv("CI", "true")
    assert quiet()
