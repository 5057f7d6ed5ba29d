"""tools/critic_check.py: a trained agent's critics against the discounted return of its own
episodes (issue 20's cost-critic probe)."""

import math

import numpy as np
import pytest


@pytest.fixture(scope="module")
def tool(script):
    return script("tools/critic_check.py")


def test_discounted_return_is_the_brute_force_sum(tool):
    x = np.array([1.0, 0.0, 2.0, 0.5, 3.0])
    gamma = 0.9
    brute = [sum(gamma ** k * x[t + k] for k in range(len(x) - t)) for t in range(len(x))]
    np.testing.assert_allclose(tool.discounted(x, gamma), brute, rtol=0, atol=1e-12)


def test_check_on_a_trained_agent_is_reproducible_and_sane(tool, smoke_run):
    run, _ = smoke_run
    a = tool.check(str(run), episodes=2, first=20)
    b = tool.check(str(run), episodes=2, first=20)
    assert a == b                                   # seeded envs and action generators
    assert all(math.isfinite(a[k]) for k in ("Q_r", "G_r", "Q_c", "G_c", "min Q_c"))
    assert a["G_c"] >= 0 and a["episode cost"] >= 0     # costs are 0 or 1
    d = tool.check(str(run), episodes=2, first=20, deterministic=True)
    assert d != a                                   # mu(s) is another policy than pi(.|s)


def test_bad_arguments_are_rejected(tool, capsys):
    with pytest.raises(SystemExit):
        tool.main(["somewhere", "--episodes", "0"])
    assert "--episodes and --first must be >= 1" in capsys.readouterr().err
