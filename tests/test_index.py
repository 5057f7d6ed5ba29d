"""safer_lit.notebooks.index: the reading order is read from the notebooks themselves."""

import pytest

from safer_lit.notebooks import discover, index


def test_every_notebook_says_what_it_reproduces():
    rows = index()
    assert [r["notebook"] for r in rows] == sorted(discover())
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
