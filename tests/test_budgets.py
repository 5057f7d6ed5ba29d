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
