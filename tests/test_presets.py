"""safer_lit.presets: Table 4 as data."""

import pytest

from safer_lit import presets
from safer_lit.envs import TASK_NAMES, TASKS


def test_every_task_has_both_halves_of_table4():
    assert tuple(presets.OFF_POLICY) == TASK_NAMES
    assert tuple(presets.ON_POLICY) == TASK_NAMES


@pytest.mark.parametrize("task,expected", [
    ("ball-circle", (900, 50_000, 32, 6, 0.05, 0.02, 0.05, 0.002)),
    ("car-circle", (700, 80_000, 32, 15, 0.1, 0.01, 0.012, 0.002)),
    ("drone-run", (700, 20_000, 32, 6, 0.01, 0.0008, 0.06, 0.001)),
    ("ant-run", (600, 80_000, 64, 8, 0.1, 0.05, 0.06, 0.001)),
])
def test_off_policy_values_are_table4(task, expected):
    p = presets.off_policy(task)
    assert (p.epochs, p.buffer_size, p.particles, p.mstep_iterations, p.delta, p.xi, p.xi_adv,
            p.actor_lr) == expected
    assert p.critic_lr == 0.001 and p.batch_size == 300


def test_on_policy_values():
    assert [presets.on_policy(t).epochs for t in TASK_NAMES] == [300, 500, 250, 250]
    assert [presets.on_policy(t).actor_steps for t in TASK_NAMES] == [80, 80, 80, 160]


def test_unknown_task_names_choices():
    with pytest.raises(ValueError, match=r"'nope'.*ball-circle"):
        presets.off_policy("nope")


def test_table4_frame_has_shared_facts():
    df = presets.table4()
    assert list(df.columns) == [TASKS[t].paper_name for t in TASK_NAMES]
    assert df.loc["rollout length", "Drone-Run"] == 100
    assert df.loc["off-policy buffer size", "Ball-Circle"] == 50_000
