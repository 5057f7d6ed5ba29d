"""safer_lit.budgets: budgets as data, and notebook-parameter validation."""

import dataclasses

import pytest

from safer_lit import budgets
from safer_lit.envs import TASK_NAMES


def test_three_budgets_and_default():
    assert budgets.BUDGET_NAMES == ("smoke", "small", "paper")
    assert budgets.DEFAULT_BUDGET == "small"


def test_budgets_are_ordered_by_size():
    smoke, small, paper = (budgets.get_budget(n) for n in budgets.BUDGET_NAMES)
    for field in dataclasses.fields(budgets.Budget):
        a, b, c = (getattr(x, field.name) for x in (smoke, small, paper))
        if all(isinstance(v, int) and not isinstance(v, bool) for v in (a, b, c)):
            assert a <= b <= c, field.name


def test_paper_budget_is_the_papers_protocol():
    paper = budgets.get_budget("paper")
    assert len(paper.seeds) == 5 and paper.eval_episodes == 50  # Tables 2 and 5
    assert paper.tasks == TASK_NAMES
    assert paper.theory_instances >= 1000


def test_budget_tasks_are_known():
    for b in budgets.BUDGETS.values():
        assert set(b.tasks) <= set(TASK_NAMES)


def test_unknown_budget_lists_choices():
    with pytest.raises(ValueError, match=r"'tiny'.*smoke.*small.*paper"):
        budgets.get_budget("tiny")


@pytest.mark.parametrize("kwargs,exc", [
    ({"BUDGET": 3}, TypeError),
    ({"BUDGET": "tiny"}, ValueError),
    ({"BUDGET": "smoke", "SEED": "0"}, TypeError),
    ({"BUDGET": "smoke", "SEED": True}, TypeError),
    ({"BUDGET": "smoke", "SEED": 1.0}, TypeError),
    ({"BUDGET": "smoke", "SEED": -1}, ValueError),
    ({"BUDGET": "smoke", "N": ("3", int)}, TypeError),
])
def test_from_parameters_rejects(kwargs, exc):
    with pytest.raises(exc):
        budgets.from_parameters(**kwargs)


def test_from_parameters_accepts():
    b = budgets.from_parameters("smoke", 2, EPS=(0.1, float))
    assert b.name == "smoke"


def test_small_per_task_epochs_follow_the_calibration_rule():
    """Each committed calibration (``results/small/calibration/<task>/cvpo-vanilla/seed0``) sets
    its task's ``small`` off-policy epochs by the rule of ``docs/offpolicy_findings.md``: the
    first evaluated epoch E at which the evaluations at E and E + 25 both reach half the paper's
    natural reward at a cost of at most the limit, or the calibration's length if none does."""
    import json

    import pandas as pd

    from safer_lit import paper
    from safer_lit.envs import get_task
    from safer_lit.paths import repo_root

    files = sorted((repo_root() / "results" / "small" / "calibration").glob(
        "*/cvpo-vanilla/seed0/calibration.csv"))
    assert files, "no committed calibration"
    small = budgets.get_budget("small")
    for path in files:
        task = get_task(path.parts[-4])
        frame = pd.read_csv(path).set_index("epoch")
        length = json.loads((path.parent / "config.json").read_text())["epochs"]
        target = paper.value(paper.table5(), task.name, "cvpo-vanilla", "natural", "reward")[0] / 2
        meets = (frame.reward >= target) & (frame.cost <= task.cost_limit)
        chosen = next((int(e) for e in frame.index if meets[e] and meets.get(e + 25, False)),
                      None)
        if chosen is None and frame.index.max() < length:
            continue                        # still calibrating: the rule has not decided yet
        assert small.offpolicy_for(task.name)["epochs"] == (chosen or length), task.name
    # the tasks without a calibration keep the budget's common epochs
    calibrated = {p.parts[-4] for p in files}
    for name in set(TASK_NAMES) - calibrated:
        assert small.offpolicy_for(name)["epochs"] == small.offpolicy["epochs"]
