"""Course material: every notebook's exercises have solutions a student version can hide.

The student export is nbconvert's TagRemovePreprocessor with ``remove_cell_tags={"solution"}``
(what ``make html``, i.e. ``safer_lit.notebooks.build_html``, runs), applied here in-process to
the jupytext-read notebook: no kernel.
"""

import copy
import re
from pathlib import Path

import jupytext
import pytest
from nbconvert.preprocessors import TagRemovePreprocessor

from safer_lit.notebooks import discover
from safer_lit.paths import repo_root

NOTEBOOKS = discover()
STUDENT = {"remove_cell_tags": {"solution"}, "enabled": True}


def _tags(cell):
    return set(cell.get("metadata", {}).get("tags", []))


def _student(nb):
    """The student version of ``nb`` (a copy; the preprocessor edits its input in place)."""
    out, _ = TagRemovePreprocessor(**STUDENT).preprocess(copy.deepcopy(nb), {})
    return out


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_solutions_follow_the_exercises(name):
    nb = jupytext.read(NOTEBOOKS[name], fmt="py:percent")
    cells = nb.cells
    exercises = [i for i, c in enumerate(cells) if c.cell_type == "markdown" and "## Exercises" in c.source]
    assert exercises, f"{name} has no Exercises cell"
    solutions = [i for i, c in enumerate(cells) if "solution" in _tags(c)]
    assert solutions, f"{name} has no cell tagged 'solution'"
    assert min(solutions) > exercises[-1], "solutions come after the Exercises cell"
    for i in solutions:
        assert cells[i].cell_type == "code" and "\ndef " not in "\n" + cells[i].source
    for c in cells:
        if "self-check" in _tags(c):
            assert c.cell_type == "code" and re.search(r"^assert ", c.source, flags=re.M), \
                "a self-check is an assert the student can run"


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_student_export_removes_solutions_only(name):
    nb = jupytext.read(NOTEBOOKS[name], fmt="py:percent")
    n_solution = sum("solution" in _tags(c) for c in nb.cells)
    n_check = sum("self-check" in _tags(c) for c in nb.cells)
    student = _student(nb)
    assert not [c for c in student.cells if "solution" in _tags(c)]
    assert len(student.cells) == len(nb.cells) - n_solution
    assert sum("self-check" in _tags(c) for c in student.cells) == n_check
    assert any("## Exercises" in c.source for c in student.cells)
    assert any("parameters" in _tags(c) for c in student.cells)


def test_student_export_on_a_known_notebook():
    nb = jupytext.reads('# %% [markdown]\n# ## Exercises\n\n# %% tags=["solution"]\nx = 1\n\n'
                        '# %% tags=["self-check"]\nassert x == 1\n', fmt="py:percent")
    assert [sorted(_tags(c)) for c in _student(nb).cells] == [[], ["self-check"]]


def test_make_html_exports_student_version():
    from safer_lit.notebooks import STUDENT_REMOVED_TAGS

    text = (repo_root() / "Makefile").read_text()
    html = text[text.index("\nhtml:"):]
    html = html[:html.index("\n\n")]
    # make html runs safer_lit.notebooks.build_html, which removes the same tags as here
    # (tests/test_html_offline.py checks its student pages)
    assert "safer-lit notebooks html --budget $(BUDGET)" in html
    assert set(STUDENT_REMOVED_TAGS) == STUDENT["remove_cell_tags"]
    assert Path(repo_root() / "README.md").read_text().count("Course material") >= 1
