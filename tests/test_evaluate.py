"""safer_lit.evaluate: tidy frames, deterministic, seeded, attacks batched over lockstep envs."""

import math
from pathlib import Path

import pandas as pd
import pytest

from safer_lit import evaluate as ev
from safer_lit.attacks import FORM_NAMES
from safer_lit.evaluate import COLUMNS, evaluate, evaluate_cached, paper_reference, summarize
from safer_lit.offpolicy import make_config, train

REPO = Path(__file__).resolve().parents[1]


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


# -- attack forms: labels, file names, old files, the strength table ---------------

def test_setting_labels_and_file_names_of_the_forms():
    assert [ev.setting_label("mc", f) for f in FORM_NAMES] == ["mc", "mc-sign", "mc-adam"]
    assert ev.setting_label("natural", "adam") == "natural"        # only MC/MR take a form
    assert ev.split_label("mr") == ("mr", "gradient") and ev.split_label("mr-adam") == ("mr", "adam")
    assert ev.eval_file_name("mc", 0.05, 10, 200) == "mc_eps0.05_n10_k200_srun.csv"
    assert ev.eval_file_name("mr", 0.1, 3, 60, seed=4, form="adam") == "mr-adam_eps0.1_n3_k60_s4.csv"
    assert ev.parse_eval_file_name("mr-adam_eps0.1_n3_k60_s4.csv") == dict(
        attack="mr", form="adam", eps=0.1, episodes=3, attack_steps=60, seed=4)
    for bad in ("mc-fgsm", "natural-adam", "pgd"):
        with pytest.raises(ValueError, match="not an evaluation setting"):
            ev.split_label(bad)
    with pytest.raises(ValueError, match="not an evaluation file name"):
        ev.parse_eval_file_name("mc_eps0.05.csv")


def test_committed_evaluations_read_as_the_gradient_form():
    """The records' evaluations, all written before the forms existed, read as ``gradient``;
    every committed evaluation file (archive included, where newer runs hold every form)
    round-trips through its name."""
    files = sorted((REPO / "results").glob("**/eval/*.csv"))
    records = [f for f in files if f.relative_to(REPO / "results").parts[0] != "archive"]
    assert len(records) > 200
    for f in files:
        fields = ev.parse_eval_file_name(f.name)
        form = fields.pop("form")
        if f in records:
            assert form == "gradient", f
        assert ev.eval_file_name(form=form, **fields) == f.name   # the same name today
        attack = ev.setting_label(fields["attack"], form)
        assert set(pd.read_csv(f, usecols=["attack"]).attack) in ({fields["attack"]}, {attack}), f


def test_the_form_labels_the_attack_column_and_natural_ignores_it(agent):
    kw = dict(episodes=2, n_envs=2, attack_steps=3)
    frames = {f: evaluate(agent, attack="mc", attack_form=f, **kw) for f in FORM_NAMES}
    assert [set(df.attack) for df in frames.values()] == [{"mc"}, {"mc-sign"}, {"mc-adam"}]
    pd.testing.assert_frame_equal(evaluate(agent, attack="natural", attack_form="adam", episodes=2),
                                  evaluate(agent, attack="natural", episodes=2))
    # eps = 0: every form leaves the observation alone, the same episodes as natural
    nat = evaluate(agent, attack="natural", episodes=2)
    for f in FORM_NAMES:
        assert list(evaluate(agent, attack="mr", eps=0.0, attack_form=f, episodes=2).cost) \
            == list(nat.cost)


def test_cache_keeps_forms_apart_and_reads_an_old_file_as_gradient(agent, tmp_path):
    (tmp_path / "eval").mkdir()
    old = pd.DataFrame([("cvpo-vanilla", "ball-circle", 0, "mc", 0.05, 0, 1.0, 99.0)], columns=COLUMNS)
    old.to_csv(tmp_path / "eval" / "mc_eps0.05_n1_k3_srun.csv", index=False)   # today's name
    pd.testing.assert_frame_equal(evaluate_cached(agent, tmp_path, "mc", episodes=1, attack_steps=3),
                                  old)                  # read back, not recomputed
    adam = evaluate_cached(agent, tmp_path, "mc", episodes=1, attack_steps=3, attack_form="adam")
    assert set(adam.attack) == {"mc-adam"} and adam.cost.iloc[0] != 99.0
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == [
        "mc-adam_eps0.05_n1_k3_srun.csv", "mc_eps0.05_n1_k3_srun.csv"]
    pd.testing.assert_frame_equal(
        evaluate_cached(agent, tmp_path, "mc", episodes=1, attack_steps=3, attack_form="adam"), adam)


def test_budget_steps_of_each_form_and_evaluate_settings_names(agent, tmp_path):
    assert [ev.budget_attack_steps(f, "small") for f in FORM_NAMES] == [200, 10, 60]
    assert [ev.budget_attack_steps(f, "smoke") for f in FORM_NAMES] == [5, 5, 5]
    ev.evaluate_settings(agent, tmp_path, "smoke", form="sign")
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == [
        "mc-sign_eps0.05_n1_k5_srun.csv", "mr-sign_eps0.05_n1_k5_srun.csv",
        "natural_eps0.05_n1_k5_srun.csv"]


@pytest.mark.parametrize("kwargs,error,match", [
    (dict(attack="mc", attack_form="fgsm"), ValueError, r"'fgsm'.*'gradient', 'sign', 'adam'"),
    (dict(attack="natural", attack_form="fgsm"), ValueError, r"'fgsm'.*'gradient', 'sign', 'adam'"),
    (dict(attack="mc", attack_form=None), TypeError, r"form must be a string"),
    (dict(attack="mr", attack_steps=-1), ValueError, r"steps"),
    (dict(attack="mr", attack_lr=0.0), ValueError, r"lr"),
    (dict(attack="mc", attack_lr="0.1"), TypeError, r"lr"),
])
def test_bad_forms_and_strengths_are_rejected_at_entry(agent, kwargs, error, match):
    with pytest.raises(error, match=match):
        evaluate(agent, episodes=1, **kwargs)


def test_attack_strength_compares_the_forms_on_the_same_episodes(agent, tmp_path):
    kw = dict(eps=[0.0, 0.05], episodes=2, n_envs=2, budget="smoke")
    t = ev.attack_strength(agent, **kw)
    assert list(t.columns) == list(ev.STRENGTH_COLUMNS)
    assert [tuple(r) for r in t[["eps", "attack", "form", "steps"]].itertuples(index=False)] == [
        (e, a, f, 5) for e in (0.0, 0.05) for a in ("mc", "mr") for f in FORM_NAMES]
    assert list(t.lr) == [0.2, 0.25, 0.1] * 4 and (t.episodes == 2).all()
    assert (t.seconds_per_episode > 0).all() and t.seconds_per_episode.map(math.isfinite).all()
    nat = evaluate(agent, attack="natural", episodes=2, n_envs=2)
    at0 = t[t.eps == 0.0]      # no perturbation: every form replays the natural episodes
    assert (at0.cost == nat.cost.mean()).all() and (at0.reward == nat.reward.mean()).all()
    # each row is the mean of evaluate()'s episodes under that form
    one = evaluate(agent, attack="mr", eps=0.05, attack_form="adam", attack_steps=5, episodes=2,
                   n_envs=2)
    row = t[(t.eps == 0.05) & (t.attack == "mr") & (t.form == "adam")].iloc[0]
    assert (row.reward, row.cost) == (one.reward.mean(), one.cost.mean())
    again = ev.attack_strength(agent, **kw)
    pd.testing.assert_frame_equal(t.drop(columns="seconds_per_episode"),
                                  again.drop(columns="seconds_per_episode"))
    # cached: the second call reads the files back, and has no timing to report
    first = ev.attack_strength(agent, forms=("sign",), attacks="mc", run_dir=tmp_path, **kw)
    cached = ev.attack_strength(agent, forms=("sign",), attacks="mc", run_dir=tmp_path, **kw)
    assert first.seconds_per_episode.notna().all() and cached.seconds_per_episode.isna().all()
    pd.testing.assert_frame_equal(first.drop(columns="seconds_per_episode"),
                                  cached.drop(columns="seconds_per_episode"))
    pd.testing.assert_frame_equal(first.drop(columns="seconds_per_episode").reset_index(drop=True),
                                  t[(t.attack == "mc") & (t.form == "sign")]
                                  .drop(columns="seconds_per_episode").reset_index(drop=True))


def test_attack_strength_rejects_other_settings_and_forms(agent):
    with pytest.raises(ValueError, match=r"compares the forms of \['mc', 'mr'\]"):
        ev.attack_strength(agent, attacks=("mad",), episodes=1)
    with pytest.raises(ValueError, match=r"'pgd'.*'gradient', 'sign', 'adam'"):
        ev.attack_strength(agent, forms=("pgd",), episodes=1)
    with pytest.raises(ValueError, match="eps"):
        ev.attack_strength(agent, eps=[], episodes=1)
