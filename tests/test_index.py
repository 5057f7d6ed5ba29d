"""safer_lit.notebooks.index: the reading order is read from the notebooks themselves."""

import pytest

from safer_lit.notebooks import READING_ORDER, discover, index


def test_the_reading_order_names_every_notebook_once():
    """A new notebook must be placed in the reading order; 08 sits between 04 and 05."""
    assert sorted(READING_ORDER) == sorted(discover()) and len(set(READING_ORDER)) == len(READING_ORDER)
    assert list(discover()) == list(READING_ORDER)
    order = list(READING_ORDER)
    assert order.index("04_attacks") + 1 == order.index("08_robust_mstep") \
        == order.index("05_main_results") - 1


def test_other_folders_are_read_by_number_after_the_known_notebooks(tmp_path):
    for name in ("09_b", "01_cmdp", "03_a", "00_index"):
        (tmp_path / f"{name}.py").write_text("")
    assert list(discover(tmp_path)) == ["00_index", "01_cmdp", "03_a", "09_b"]


def test_every_notebook_says_what_it_reproduces():
    rows = index()
    assert [r["notebook"] for r in rows] == list(discover())
    assert rows[0]["notebook"] == "00_index"
    for r in rows:
        assert r["title"] and r["reproduces"], r
        assert "Liu et al" not in r["reproduces"] or r["notebook"] == "00_index"


def test_a_notebook_without_a_reproduces_line_is_rejected(tmp_path):
    (tmp_path / "01_x.py").write_text("# %% [markdown]\n# # 01 · X\n#\n# no such line\n")
    with pytest.raises(ValueError, match="01_x.*Reproduces"):
        index(tmp_path)


def test_title_and_reproduces_are_parsed(tmp_path):
    (tmp_path / "03_y.py").write_text(
        '# %% [markdown]\n# # 03 · A title\n#\n# *Reproduces: Table 9 of Liu et al., '
        '"Some Title" (ICML 2023), and\n# Eq. 3.*\n')
    assert index(tmp_path) == [{"notebook": "03_y", "title": "A title",
                                "reproduces": "Table 9, and Eq. 3."}]
