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


def _list_markers_inside_inline_math(markdown: str) -> list[str]:
    """Lines of ``markdown`` that open with a list marker (``+``, ``-``, ``*`` and a space) while
    an inline ``$...$`` opened on an earlier line is still open: Markdown reads such a line as a
    new list item, which splits the formula in two and leaves its TeX raw on the HTML page."""
    found, inline = [], False
    for line in markdown.splitlines():
        if inline and re.match(r"\s*[-+*]\s", line):
            found.append(line.strip())
        # $$ opens and closes display math, which Markdown leaves whole; \$ is a literal dollar
        inline ^= len(re.findall(r"(?<![\\$])\$(?!\$)", re.sub(r"\$\$", "", line))) % 2 == 1
        if not line.strip():
            inline = False      # a blank line ends the paragraph, and any math with it
    return found


def test_list_marker_check_on_known_text():
    assert _list_markers_inside_inline_math("* **Theorem** $a \\le b\n  + \\frac{1}{2}$, done") \
        == ["+ \\frac{1}{2}$, done"]
    assert _list_markers_inside_inline_math("* $a \\le b +\n  \\frac{1}{2}$\n* $c$ and\n- $d$") == []
    assert _list_markers_inside_inline_math("$$a\n+ b$$\ncosts \\$5\n- item") == []


@pytest.mark.parametrize("name", sorted(NOTEBOOKS))
def test_no_inline_formula_is_split_by_a_list_marker(name):
    nb = jupytext.read(NOTEBOOKS[name], fmt="py:percent")
    split = [line for c in nb.cells if c.cell_type == "markdown"
             for line in _list_markers_inside_inline_math(c.source)]
    assert not split, f"{name}: a line inside $...$ starts with a list marker (end the line " \
                      f"before it with the operator instead): {split}"
