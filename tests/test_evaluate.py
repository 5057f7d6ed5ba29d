"""safer_lit.evaluate: tidy frames, deterministic, seeded, attacks batched over lockstep envs."""

import pandas as pd
import pytest

from safer_lit.evaluate import COLUMNS, evaluate, evaluate_cached, paper_reference, summarize
from safer_lit.offpolicy import make_config, train


@pytest.fixture(scope="module")
def agent(tmp_path_factory):
    cfg = make_config("cvpo-vanilla", "ball-circle", 0, epochs=1, episodes_per_epoch=1, horizon=60,
                      hidden_sizes=(32, 32), batch_size=32, particles=8, update_after=60,
                      updates_per_step=0.05)
    return train(cfg, tmp_path_factory.mktemp("run") / "r")


def test_tidy_frame(agent):
    df = evaluate(agent, attack="natural", episodes=3, n_envs=2)
    assert list(df.columns) == list(COLUMNS)
    assert list(df["episode"]) == [0, 1, 2]
    assert (df["method"] == "cvpo-vanilla").all() and (df["eps"] == 0.05).all()
    assert (df["cost"] >= 0).all() and (df["cost"] <= 200).all()


def test_deterministic_and_reseeded(agent):
    a = evaluate(agent, attack="mc", episodes=3, n_envs=3, attack_steps=5)
    c = evaluate(agent, attack="mc", episodes=3, n_envs=3, attack_steps=5)
    pd.testing.assert_frame_equal(a, c)
    # Lockstep (batched) and one-env-at-a-time runs agree only up to the float rounding of
    # batched matmuls, which the dynamics amplify over an episode; the first episode's
    # start is the same, and a different evaluation seed gives different episodes.
    b = evaluate(agent, attack="natural", episodes=2, n_envs=1)
    d = evaluate(agent, attack="natural", episodes=2, n_envs=1, seed=5)
    assert list(b["reward"]) != list(d["reward"])
    assert (d["seed"] == 5).all()


def test_eps_zero_attack_is_natural(agent):
    nat = evaluate(agent, attack="natural", episodes=2)
    mc0 = evaluate(agent, attack="mc", eps=0.0, episodes=2, attack_steps=5)
    assert list(nat["reward"]) == list(mc0["reward"])


@pytest.mark.parametrize("kwargs,match", [
    (dict(attack="fgsm"), r"'fgsm'.*natural.*mc.*mr"),
    (dict(eps=-1.0), r"eps"),
    (dict(task="nope"), r"'nope'.*ball-circle"),
    (dict(episodes=0), r"episodes"),
])
def test_bad_input(agent, kwargs, match):
    with pytest.raises(ValueError, match=match):
        evaluate(agent, **kwargs)


def test_cached_and_summary(agent, tmp_path):
    a = evaluate_cached(agent, tmp_path, "random", episodes=2)
    b = evaluate_cached(agent, tmp_path, "random", episodes=2)
    pd.testing.assert_frame_equal(a, b)
    assert len(list((tmp_path / "eval").glob("*.csv"))) == 1
    s = summarize(pd.concat([a, evaluate(agent, episodes=2)]))
    assert set(s["attack"]) == {"random", "natural"} and "reward_mean" in s.columns


def test_paper_reference_ball_circle():
    ref = paper_reference("ball-circle").set_index(["method", "attack"])
    assert ref.loc[("cvpo-vanilla", "natural"), "paper_reward"] == 622.47
    assert ref.loc[("safer", "mc"), "paper_cost"] == 0.47
    assert ref.loc[("adv-em-cvpo", "natural"), "paper_cost"] == 17.41


def test_evaluate_settings_rejects_a_bad_budget(tmp_path):
    from safer_lit.evaluate import evaluate_settings

    with pytest.raises(ValueError, match=r"unknown budget 'large'.*'smoke', 'small', 'paper'"):
        evaluate_settings(None, tmp_path, "large")
    with pytest.raises(TypeError, match=r"budget must be a Budget or one of .*got 3 of type int"):
        evaluate_settings(None, tmp_path, 3)
