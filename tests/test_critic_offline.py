"""tools/critic_offline.py: a run's cost critic on its own replay buffer against the
Monte-Carlo cost-to-go, as it is and after more TD updates (issue 20's offline probe)."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from safer_lit import training


@pytest.fixture(scope="module")
def tool(script):
    return script("tools/critic_offline.py")


def brute_force(cost, episode, gamma):
    n = len(cost)
    return [sum(gamma ** (j - t) * cost[j] for j in range(t, n) if episode[j] == episode[t])
            for t in range(n)]


def test_cost_to_go_is_the_brute_force_sum_within_episodes(tool):
    # the last 6 of 8 env steps in episodes of 4: episode 0's start is overwritten, episode 1 whole
    episode, t, exact = tool.episodes(total_steps=8, n_rows=6, horizon=4)
    np.testing.assert_array_equal(episode, [0, 0, 1, 1, 1, 1])
    np.testing.assert_array_equal(t, [2, 3, 0, 1, 2, 3])
    assert exact.all()                     # G looks forward: the cut start does not matter
    cost = np.array([1.0, 1.0, 0.0, 1.0, 0.0, 1.0])
    gamma = 0.9
    g = tool.cost_to_go(cost, episode, gamma)
    np.testing.assert_allclose(g, brute_force(cost, episode, gamma), rtol=0, atol=1e-12)
    np.testing.assert_allclose(g[:2], [1.9, 1.0])           # no cost of episode 1 leaks in
    # an episode whose end is past the last step has a truncated G: not exact
    _, _, exact = tool.episodes(total_steps=10, n_rows=6, horizon=4)
    np.testing.assert_array_equal(exact, [True, True, True, True, False, False])


def test_the_smoke_run_has_a_checkpoint_with_a_replay(smoke_run):
    run, _ = smoke_run
    _, state, _ = training.read_run(run)
    assert int(state["replay"]["size"]) > 0


def test_state_is_reproducible_and_sane(tool, smoke_run):
    run, _ = smoke_run
    a = tool.offline(run)
    assert a == tool.offline(run) and len(a) == 1
    row = a[0]
    assert row["updates"] == 0 and row["rows"] > 0
    assert all(math.isfinite(row[k]) for k in ("Q_c", "Q_c<0", "Q_c-y"))
    assert 0 <= row["Q_c<0"] <= 1 and row["rows G=0"] + row["rows G>=10"] <= row["rows"]
    r = tool.load(run)
    assert len(r.g) == row["rows"] and (r.g >= 0).all()     # costs are 0 or 1
    assert tool.offline(run, seed=1)[0]["Q_c-y"] != row["Q_c-y"]    # y's a'_k follow the seed


def test_continue_changes_the_critic_and_is_reproducible(tool, smoke_run):
    run, _ = smoke_run
    state = tool.offline(run)[0]
    a = tool.offline(run, "continue", updates=8)
    assert a == tool.offline(run, "continue", updates=8)
    assert [r["updates"] for r in a] == list(range(9))
    assert {k: v for k, v in a[0].items() if k != "mode"} == \
        {k: v for k, v in state.items() if k != "mode"}     # update 0 is the checkpoint
    assert a[-1]["Q_c"] != a[0]["Q_c"]
    assert tool.offline(run, "continue", updates=8, seed=1)[-1] != a[-1]
    assert tool.offline(run, "continue", updates=8, tau=0.5)[-1] != a[-1]
    fresh = tool.offline(run, "fresh", updates=4)
    assert [r["updates"] for r in fresh] == [0, 1, 2, 3, 4]
    assert fresh[0]["Q_c"] != state["Q_c"] and fresh[-1]["Q_c"] != fresh[0]["Q_c"]


def test_main_prints_a_row_per_run_and_update(tool, smoke_run, capsys):
    run, _ = smoke_run
    tool.main([str(run), "--mode", "continue", "--updates", "8"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert "Q_c G>=10" in lines[0] and len(lines) == 1 + 9


def test_bad_arguments_are_rejected(tool, smoke_run, tmp_path, capsys):
    run, _ = smoke_run
    cases = [
        (["somewhere", "--mode", "later"], "invalid choice: 'later'"),
        (["somewhere", "--mode", "continue", "--updates", "0"], "--updates must be >= 1; got 0"),
        (["somewhere", "--mode", "fresh", "--tau", "1.5"], "--tau must lie in [0, 1]; got 1.5"),
        (["somewhere", "--tau", "0.02"], "not to --mode state"),
        (["somewhere", "--seed", "-1"], "--seed must be >= 0"),
        ([str(tmp_path / "nowhere")], "is not a run directory"),
    ]
    no_checkpoint = tmp_path / "record"
    no_checkpoint.mkdir()
    (no_checkpoint / "config.json").write_text((Path(run) / "config.json").read_text())
    cases.append(([str(no_checkpoint)], "has no checkpoint.pt"))
    on_policy = tmp_path / "ppol"
    on_policy.mkdir()
    (on_policy / "config.json").write_text(json.dumps({"method": "ppol", "task": "ball-circle"}))
    cases.append(([str(on_policy)], "is an on-policy run (method 'ppol')"))
    for argv, message in cases:
        with pytest.raises(SystemExit):
            tool.main(argv)
        assert message in capsys.readouterr().err, argv
    with pytest.raises(ValueError, match="mode must be one of"):
        tool.offline(run, "later")
