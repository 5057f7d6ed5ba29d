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
    """The records' evaluations (``results/<budget>/runs/``) written before the forms existed
    read as ``gradient``; a run evaluated since (record, archived or re-run) holds the adopted
    forms, and the tables read it through those alone, also where notebook 04 compared other
    forms on its agent (its gradient curve). Every committed evaluation file (the archive and
    the re-runs in ``results/reruns/`` included) round-trips through its name."""
    files = sorted((REPO / "results").glob("**/eval/*.csv"))
    forms_of: dict[Path, set[str]] = {}
    for f in files:
        fields = ev.parse_eval_file_name(f.name)
        form = fields.pop("form")
        if fields["attack"] in ev.FORM_ATTACKS:
            forms_of.setdefault(f.parents[1], set()).add(form)
        assert ev.eval_file_name(form=form, **fields) == f.name   # the same name today
        attack = ev.setting_label(fields["attack"], form)
        assert set(pd.read_csv(f, usecols=["attack"]).attack) in ({fields["attack"]}, {attack}), f
    # Runs evaluated before the forms existed. Records are replaced as they are re-run, but a
    # replaced record keeps its files in results/archive/, so these never run out.
    old = [run for run, forms in forms_of.items() if forms == {"gradient"}]
    assert len(old) > 40
    adopted = {f"{f}:{s}" for f, s in zip(ev.ADOPTED_FORMS, (10, 60))}
    for run, forms in forms_of.items():
        assert forms == {"gradient"} or forms >= set(ev.ADOPTED_FORMS), (run, forms)
        if forms != {"gradient"}:
            read = ev.read_evaluations(sorted((run / "eval").glob("*.csv")))
            compared = {f for fs in read.forms.dropna() for f in fs.split()}
            assert compared == adopted, (run, compared)         # gradient never compared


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
    ev.evaluate_settings(agent, tmp_path, "smoke", forms="sign")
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


# -- the evaluation's attacker: per run, the strongest adopted form (issue 26) -------------

def _episodes(label, costs, seed=0, eps=0.05, method="cvpo-vanilla"):
    """Hand-made episodes of one setting label: rewards 100, 101, ... and the given costs."""
    return pd.DataFrame({"method": method, "task": "ball-circle", "seed": seed, "attack": label,
                         "eps": eps, "episode": range(len(costs)),
                         "reward": [100.0 + i for i in range(len(costs))], "cost": costs})


@pytest.mark.parametrize("costs, winner", [
    ({"mc": [10, 20], "mc-sign": [12, 12], "mc-adam": [14, 14]}, "gradient"),   # 15 > 14 > 12
    ({"mc": [10, 20], "mc-sign": [0, 30], "mc-adam": [15, 15]}, "sign"),        # three-way tie
    ({"mc": [10, 20], "mc-sign": [0, 2], "mc-adam": [15, 15]}, "adam"),         # adam ties gradient
    ({"mc": [10, 20], "mc-adam": [16, 16]}, "adam"),
    ({"mc": [3, 4]}, "gradient"),
    ({"mr": [2, 2], "mr-sign": [0, 1], "mr-adam": [2, 0]}, "gradient"),
    ({"mr": [1, 1], "mr-sign": [0, 1], "mr-adam": [2, 0]}, "adam"),              # ties gradient
])
def test_worst_form_takes_the_highest_mean_cost_and_ties_go_to_the_cheaper(costs, winner):
    frame = pd.concat([_episodes(label, c) for label, c in costs.items()], ignore_index=True)
    form, rows = ev.worst_form(frame)
    assert form == winner
    label = ev.setting_label(ev.split_label(frame.attack.iloc[0])[0], winner)
    pd.testing.assert_frame_equal(rows, frame[frame.attack == label])   # the winner's own rows


def test_strongest_form_orders_ties_sign_adam_gradient():
    assert ev.CHEAPEST_FIRST == ("sign", "adam", "gradient")
    assert ev.strongest_form({"gradient": 2.0, "adam": 2.0, "sign": 2.0}) == "sign"
    assert ev.strongest_form({"gradient": 2.0, "adam": 2.0}) == "adam"
    assert ev.strongest_form({"gradient": 2.5, "adam": 2.0, "sign": 2.4}) == "gradient"
    with pytest.raises(ValueError, match=r"'gradient', 'sign', 'adam'.*'pgd'"):
        ev.strongest_form({"pgd": 1.0})
    with pytest.raises(ValueError, match="finite"):
        ev.strongest_form({"sign": float("nan")})


@pytest.mark.parametrize("frame, error, match", [
    (pd.concat([_episodes("mc", [1]), _episodes("mr-sign", [2])]), ValueError, r"one of \['mc', 'mr'\]"),
    (_episodes("natural", [1]), ValueError, r"one of \['mc', 'mr'\]"),
    (pd.concat([_episodes("mc", [1]), _episodes("mc-sign", [2], seed=1)]), ValueError,
     r"one run.*\['seed'\]"),
    (pd.concat([_episodes("mc", [1]), _episodes("mc-sign", [2], eps=0.1)]), ValueError,
     r"one run.*\['eps'\]"),
    (_episodes("mc-fgsm", [1]), ValueError, "not an evaluation setting"),
    (_episodes("mc", []), ValueError, "0 row"),
    (_episodes("mc", [1]).drop(columns="cost"), ValueError, "'cost'"),
    ({"mc": _episodes("mc", [1])}, TypeError, "DataFrame"),
])
def test_worst_form_rejects_what_is_not_one_run_under_one_attack(frame, error, match):
    with pytest.raises(error, match=match):
        ev.worst_form(frame)


def test_adopted_forms_are_checked_where_they_are_named_and_used(agent, tmp_path, monkeypatch):
    assert ev.adopted_forms() == ev.ADOPTED_FORMS
    assert ev.adopted_forms("adam") == ("adam",) and ev.adopted_forms(["sign", "adam"]) == ("sign", "adam")
    for bad in (("sign", "pgd"), (), ("sign", "sign"), 3, [None]):
        with pytest.raises(ValueError, match=r"forms must name one or more distinct attack forms "
                                             r"of \['gradient', 'sign', 'adam'\]"):
            ev.adopted_forms(bad)
        with pytest.raises(ValueError, match=r"'gradient', 'sign', 'adam'"):
            ev.evaluate_settings(agent, tmp_path, "smoke", forms=bad)
    monkeypatch.setattr(ev, "ADOPTED_FORMS", ("gradient", "sgn"))
    with pytest.raises(ValueError, match=r"evaluate.ADOPTED_FORMS must name .*'gradient', 'sign', "
                                         r"'adam'.*'sgn'"):
        ev.evaluate_settings(agent, tmp_path, "smoke")
    with pytest.raises(ValueError, match=r"evaluate.ADOPTED_FORMS"):
        ev.read_evaluations([])
    assert not (tmp_path / "eval").exists()                    # rejected before any evaluation
    with pytest.raises(ValueError, match=r"attacks must be .*'natural', 'random', 'mc', 'mr', 'mad'"):
        ev.evaluate_settings(agent, tmp_path, "smoke", attacks=("mc", "fgsm"), forms="sign")


def test_evaluate_settings_writes_every_adopted_form_once(agent, tmp_path):
    frame = ev.evaluate_settings(agent, tmp_path, "smoke")
    names = [p.name for p in ev.settings_files(tmp_path, "ball-circle", "smoke")]
    assert names == ["natural_eps0.05_n1_k5_srun.csv"] + [
        f"{ev.setting_label(a, f)}_eps0.05_n1_k5_srun.csv" for a in ("mc", "mr")
        for f in ev.ADOPTED_FORMS]
    assert sorted(p.name for p in (tmp_path / "eval").iterdir()) == sorted(names)
    assert list(dict.fromkeys(frame.attack)) == [n.split("_")[0] for n in names]
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "eval").iterdir()}
    pd.testing.assert_frame_equal(ev.evaluate_settings(agent, tmp_path, "smoke"), frame)
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "eval").iterdir()} == stamps


def _write(run: Path, label: str, steps: int, costs, eps=0.05, seed=0) -> Path:
    path = run / "eval" / f"{label}_eps{eps:g}_n{len(costs)}_k{steps}_srun.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    _episodes(label, costs, seed=seed, eps=eps).to_csv(path, index=False)
    return path


def test_read_evaluations_reads_each_run_through_its_strongest_form(tmp_path, monkeypatch):
    monkeypatch.setattr(ev, "ADOPTED_FORMS", ("gradient", "sign", "adam"))
    a, b = tmp_path / "a" / "seed0", tmp_path / "b" / "seed1"
    files = [_write(a, "natural", 200, [0, 1]),
             _write(a, "mc", 200, [10, 20]), _write(a, "mc-sign", 10, [20, 20]),
             _write(a, "mc-adam", 60, [30, 10]),                  # ties sign at 20: sign wins
             _write(a, "mr", 200, [9, 9]), _write(a, "mr-sign", 10, [3, 3]),
             _write(a, "mr-adam", 60, [5, 5]),
             _write(a, "random", 200, [99, 99]),                  # not a Table 2 setting
             _write(a, "mc", 200, [50, 50], eps=0.1),             # another eps: its own reading
             _write(b, "natural", 200, [4, 4], seed=1), _write(b, "mc", 200, [7, 8], seed=1),
             _write(b, "mr", 200, [6, 6], seed=1)]                # before the adoption
    out = ev.read_evaluations(files)
    assert list(out.columns) == [*COLUMNS, "form", "forms"]
    raw = {f.name.split("_eps")[0] + ("@0.1" if "eps0.1" in f.name else "") + f"/{f.parts[-3]}":
           pd.read_csv(f) for f in files}

    def part(attack, seed, eps=0.05):
        return out[(out.attack == attack) & (out.seed == seed) & (out.eps == eps)].reset_index(drop=True)

    def same(got, label, form, forms):
        want = raw[label].assign(attack=label.split("-")[0].split("@")[0].split("/")[0])
        pd.testing.assert_frame_equal(got.drop(columns=["form", "forms"]), want)
        assert set(got.form) == {form} and set(got.forms) == {forms}

    same(part("mc", 0), "mc-sign/seed0", "sign", "gradient:200 sign:10 adam:60")
    same(part("mr", 0), "mr/seed0", "gradient", "gradient:200 sign:10 adam:60")
    same(part("mc", 0, 0.1), "mc@0.1/seed0", "gradient", "gradient:200")
    same(part("mc", 1), "mc/seed1", "gradient", "gradient:200")
    assert part("natural", 0).drop(columns=["form", "forms"]).equals(raw["natural/seed0"])
    assert part("natural", 0).form.isna().all() and "random" not in set(out.attack)
    # a run with one form per setting reads as its files, row for row and in their order
    legacy = [f for f in files if f.parts[-3] == "seed1"]
    pd.testing.assert_frame_equal(ev.read_evaluations(legacy).drop(columns=["form", "forms"]),
                                  pd.concat([pd.read_csv(f) for f in legacy], ignore_index=True))
    # the set cut to sign and adam: run a reads over those two, run b (gradient only) as before
    cut = ev.read_evaluations(files, forms=("sign", "adam"))
    assert cut.groupby(["seed", "eps", "attack"]).form.first().dropna().to_dict() == {
        (0, 0.05, "mc"): "sign", (0, 0.05, "mr"): "adam", (0, 0.1, "mc"): "gradient",
        (1, 0.05, "mc"): "gradient", (1, 0.05, "mr"): "gradient"}
    assert set(cut[(cut.seed == 0) & (cut.eps == 0.05) & cut.attack.isin(["mc", "mr"])].forms) \
        == {"sign:10 adam:60"}
    assert ev.read_evaluations([]).empty
    with pytest.raises(ValueError, match="not an evaluation file name"):
        ev.read_evaluations([tmp_path / "notes.csv"])


def test_forms_text_names_each_form_with_its_source_and_steps():
    assert ev.forms_text("gradient:200 sign:10 adam:60") == \
        "gradient (Eq. 68, 200 steps), sign (sign PGD, 10 steps) and adam (rsrl, 60 steps)"
    assert ev.forms_text("gradient:5,200") == "gradient (Eq. 68, 5 or 200 steps)"
    assert ev.forms_text("sign:1") == "sign (sign PGD, 1 step)"
    with pytest.raises(ValueError, match="'pgd'"):
        ev.forms_text("pgd:3")
