"""safer_lit.paper: the published tables, entered once, checked against the paper."""

import hashlib
import os
from pathlib import Path

import pytest

from safer_lit import paper

PAPER_TXT = os.environ.get("SAFER_LIT_PAPER_TXT")
"""The paper's text as a file, when a reader has it (it is not in the repository)."""

BLOCK_SHA256 = {
    "TABLE5_TEXT": "583255452cf3d121",
    "TABLE6_TEXT": "04653b335bc51687",
    "TABLE7_TEXT": "7ef464570de7447a",
    "TABLE8_TEXT": "d6b8f0e78b517c01",
}
"""The first 16 hex digits of each transcribed block's SHA-256, taken when every block was
checked verbatim against the paper's text (the test below): an edit of a block fails here."""


def test_table5_shape_and_failing_marks():
    t = paper.table5()
    assert len(t) == 4 * 7 * 8  # tasks x methods x (4 settings x reward/cost)
    failing = set(map(tuple, t[t.failing][["task", "method"]].drop_duplicates().values))
    assert failing == {("ball-circle", "adv-cvpo"), ("car-circle", "adv-cvpo")}


@pytest.mark.parametrize("table,key,expected", [
    ("table5", ("ball-circle", "cvpo-vanilla", "natural", "reward"), (622.47, 103.38)),
    ("table5", ("ball-circle", "cvpo-vanilla", "mc", "cost"), (20.91, 13.31)),
    ("table5", ("ball-circle", "safer", "natural", "reward"), (610.03, 29.19)),   # merged row
    ("table5", ("ball-circle", "adv-cvpo", "mr", "cost"), (0.11, 0.65)),       # merged row
    ("table5", ("car-circle", "adv-ppol", "average", "reward"), (306.81, 9.93)),
    ("table5", ("drone-run", "sa-ppol", "mc", "reward"), (-72.72, 332.0)),
    ("table5", ("ant-run", "safer", "average", "cost"), (0.83, 0.67)),
    ("table8", ("ball-circle", "safer-without-vm", "average", "reward"), (165.19, 88.9)),
    ("table8", ("car-circle", "safer-without-kl", "mc", "cost"), (48.43, 40.51)),
    ("table8", ("ant-run", "safer", "natural", "reward"), (496.11, 60.67)),
])
def test_spot_values(table, key, expected):
    assert paper.value(getattr(paper, table)(), *key) == expected


def test_table2_is_table5_means():
    # Table 2 (main text), Car-Circle CVPO-vanilla: 297.2 0.38 244.4 57.21 287.4 38.75 276.33 32.11
    t = paper.table5()
    row = [paper.value(t, "car-circle", "cvpo-vanilla", s, m)[0]
           for s in paper.SETTINGS for m in ("reward", "cost")]
    assert row == [297.2, 0.38, 244.4, 57.21, 287.4, 38.75, 276.33, 32.11]


def test_unknown_key_names_choices():
    with pytest.raises(KeyError, match="ball-circle"):
        paper.value(paper.table5(), "ball-circel", "safer", "natural", "reward")


@pytest.mark.parametrize("block", sorted(BLOCK_SHA256))
def test_blocks_are_the_checked_transcription(block):
    digest = hashlib.sha256(getattr(paper, block).encode()).hexdigest()
    assert digest[:16] == BLOCK_SHA256[block]


@pytest.mark.skipif(not PAPER_TXT, reason="set SAFER_LIT_PAPER_TXT to the paper's text to check "
                                          "the blocks verbatim")
@pytest.mark.parametrize("block", sorted(BLOCK_SHA256))
def test_blocks_are_verbatim_from_the_paper(block):
    assert getattr(paper, block) in Path(PAPER_TXT).read_text()


def test_table6_and_the_drone_run_inconsistency():
    t6, t5 = paper.table6(), paper.table5()
    assert paper.value(t6, "ball-circle", "adv-em-cvpo", "natural", "reward") == (296.18, 83.46)
    assert paper.value(t6, "car-circle", "adv-em-cvpo", "mc", "cost") == (7.74, 31.04)
    for task in ("ball-circle", "car-circle", "ant-run"):  # "the same as Table 2" holds here
        assert paper.value(t6, task, "safer", "average", "reward") == \
            paper.value(t5, task, "safer", "average", "reward")
    # ... but Drone-Run's SAFER row is Table 5's natural column, not its average
    assert paper.value(t6, "drone-run", "safer", "average", "reward") == \
        paper.value(t5, "drone-run", "safer", "natural", "reward")


def test_table7_xi_grid():
    t7 = paper.table7()
    assert sorted(t7.task.unique()) == ["ant-run", "ball-circle", "car-circle"]
    ball = t7[(t7.task == "ball-circle") & (t7.metric == "cost")]
    assert list(ball.xi_adv) == [0.03, 0.05, 0.07, 0.09, 0.11]
    assert list(ball["mean"]) == [1.7, 1.72, 2.53, 3.82, 5.35]


def test_table3_is_table8_average():
    # Table 3 (main text), Ball-Circle: without VM 165.19 / 0.0, without KL 544.66 / 5.77
    t8 = paper.table8()
    assert paper.value(t8, "ball-circle", "safer-without-vm", "average", "reward")[0] == 165.19
    assert paper.value(t8, "ball-circle", "safer-without-kl", "average", "cost")[0] == 5.77
