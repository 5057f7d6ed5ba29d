"""safer_lit.report: generated sections of paper_repro.md from result files."""

import shutil

import pandas as pd
import pytest

from safer_lit import configs, report, tables


def _results(tmp_path, budget):
    d = tmp_path / budget
    d.mkdir(parents=True)
    pd.DataFrame({"statement": ["A", "B"], "checked": [10, 10], "violated": [0, 3],
                  "smallest slack": [0.5, -0.25], "largest excess ratio": [0.1, 2.0],
                  "smallest counterexample (seed, S, A)": ["-", "7, 2, 2"]}
                 ).to_csv(d / "03_theory_bounds_verdicts.csv", index=False)
    rows = []
    for world in (0, 1):
        for method, xi_adv, v_c_mc in (("vanilla", None, 3.0), ("robust", 0.1, 2.0)):
            for it in (1, 2):
                rows.append({"iteration": it, "world": world, "method": method, "xi_adv": xi_adv,
                             "v_r": 1.0 + world, "v_c": 1.0, "v_c_mc": v_c_mc * it / 2, "kappa": 2.0})
    pd.DataFrame(rows).to_csv(d / "03_theory_bounds_em_runs.csv", index=False)


def test_replace_section_only_between_markers():
    text = "keep\n<!-- generated:x begin -->\nold\n<!-- generated:x end -->\nkeep too\n"
    out = report.replace_section(text, "x", "new body")
    assert out == "keep\n<!-- generated:x begin -->\nnew body\n<!-- generated:x end -->\nkeep too\n"
    with pytest.raises(ValueError, match="'y'"):
        report.replace_section(text, "y", "z")


def test_largest_budget_wins(tmp_path):
    _results(tmp_path, "small")
    assert tables.largest_budget_with("03_theory_bounds_verdicts.csv", tmp_path) == "small"
    _results(tmp_path, "paper")
    assert tables.largest_budget_with("03_theory_bounds_verdicts.csv", tmp_path) == "paper"
    assert tables.largest_budget_with("missing.csv", tmp_path) is None


def test_theory_sections_from_known_numbers(tmp_path):
    _results(tmp_path, "small")
    verdicts = report.theory_verdicts_section(tmp_path)
    assert "| A | holds | 10 | 0 | 0.5 |" in verdicts
    assert "| B | VIOLATED | 10 | 3 | -0.25 |" in verdicts
    assert "--budget small" in verdicts
    table7 = report.theory_table7_section(tmp_path)
    # final iteration 2: v_c_mc / kappa = 3.0/2 = 1.5 (vanilla), 2.0/2 = 1.0 (robust); v_r mean 1.5
    assert "| vanilla | - | 1.5 | 0.5 | 1.5 |" in table7
    assert "| robust | 0.1 | 1.5 | 0.5 | 1 |" in table7


def test_update_paper_repro_rewrites_known_sections(tmp_path):
    _results(tmp_path / "results", "paper")
    md = tmp_path / "paper_repro.md"
    md.write_text("intro\n<!-- generated:theory-verdicts begin -->\n<!-- generated:theory-verdicts end -->\n")
    assert report.update_paper_repro(md, tmp_path / "results") == ["theory-verdicts"]
    assert "VIOLATED" in md.read_text() and md.read_text().startswith("intro\n")


def test_update_paper_repro_regenerates_only_the_named_sections(tmp_path, monkeypatch, capsys):
    from safer_lit import cli

    _results(tmp_path / "results", "paper")
    md = tmp_path / "paper_repro.md"
    both = ("<!-- generated:theory-verdicts begin -->\nold\n<!-- generated:theory-verdicts end -->\n"
            "<!-- generated:theory-table7 begin -->\nold\n<!-- generated:theory-table7 end -->\n")
    md.write_text(both)
    assert report.update_paper_repro(md, tmp_path / "results", names=["theory-table7"]) \
        == ["theory-table7"]
    text = md.read_text()
    assert text.count("\nold\n") == 1 and "| robust |" in text and "VIOLATED" not in text
    with pytest.raises(ValueError, match=r"unknown section\(s\) \['tabel7'\].*theory-table7"):
        report.update_paper_repro(md, tmp_path / "results", names=["tabel7"])
    with pytest.raises(ValueError, match=r"no markers for section\(s\) \['claims'\]"):
        report.update_paper_repro(md, tmp_path / "results", names="claims")
    assert cli.main(["report", "--sections", "tabel7", "--no-sync"]) == 2
    assert "unknown section(s) ['tabel7']" in capsys.readouterr().err


def test_missing_results_say_not_run(tmp_path):
    assert "Not run yet" in report.theory_verdicts_section(tmp_path)


def test_offpolicy_section_rules_on_known_numbers(tmp_path):
    def write(method, attack, rewards, costs, seed=0):
        d = tmp_path / "live" / "small" / "ball-circle" / method / f"seed{seed}" / "eval"
        d.mkdir(parents=True, exist_ok=True)
        pd.DataFrame({"method": method, "task": "ball-circle", "seed": seed, "attack": attack,
                      "eps": 0.05, "episode": range(len(rewards)), "reward": rewards,
                      "cost": costs}).to_csv(d / f"{attack}_eps0.05_n2_k200_srun.csv", index=False)

    write("cvpo-vanilla", "natural", [400, 500], [0, 2])    # mean 450, cost 1
    write("cvpo-vanilla", "mc", [400, 400], [20, 30])       # 25 >= max(3, 10)
    write("cvpo-vanilla", "mr", [400, 400], [10, 10])
    write("safer", "natural", [300, 330], [0, 0])           # 315 = 70% of 450
    write("safer", "mc", [300, 300], [4, 6])
    write("safer", "mr", [300, 300], [12, 12])              # not below CVPO's 10
    live = tmp_path / "live" / "small" / "ball-circle"
    (live / "safer" / "seed0" / "checkpoint.pt").write_text("x")
    write("cvpo-vanilla", "natural", [0, 0], [0, 0], seed=1)  # still training: no done.json
    (live / "cvpo-vanilla" / "seed1" / "progress.csv").write_text("epoch\n0\n")
    for method in ("cvpo-vanilla", "safer"):
        (live / method / "seed0" / "done.json").write_text("{}")
    assert report.sync_runs("small", tmp_path / "live", tmp_path / "results") == 8
    assert not list((tmp_path / "results").rglob("checkpoint.pt"))
    assert not (tmp_path / "results" / "small" / "runs" / "ball-circle" / "cvpo-vanilla" / "seed1").exists()
    text = report.offpolicy_ball_circle_section(tmp_path / "results")
    assert "{'cvpo-vanilla': 1, 'safer': 1}" in text
    assert "| CVPO-vanilla natural reward >= 311 (half the paper's 622) and cost <= 5 | met |" in text
    assert "| CVPO-vanilla MC cost >= 3x its natural cost and >= 10 | met |" in text
    assert "| SAFER MC and MR cost below CVPO-vanilla's, SAFER not failing (10% rule) | NOT met |" in text
    assert "| SAFER natural reward >= 70% of CVPO-vanilla's | met | 70% |" in text


def _episodes(method, setting, rewards, costs, seed=0, task="ball-circle"):
    return pd.DataFrame({"method": method, "task": task, "seed": seed, "attack": setting,
                         "eps": 0.05, "episode": range(len(rewards)), "reward": rewards,
                         "cost": costs})


def _synthetic_table2_frame():
    rows = []
    for seed in (0, 1):
        rows += [_episodes("cvpo-vanilla", "natural", [500, 500], [0, 0], seed),
                 _episodes("cvpo-vanilla", "mc", [400, 400], [30, 30], seed),
                 _episodes("cvpo-vanilla", "mr", [400, 400], [20, 20], seed),
                 _episodes("safer", "natural", [450, 450], [1, 1], seed),
                 _episodes("safer", "mc", [420, 420], [2, 4], seed),    # mean 3, std over 4 eps
                 _episodes("safer", "mr", [410, 410], [3, 3], seed),
                 _episodes("adv-cvpo", "natural", [40, 40], [0, 0], seed),  # 40 < 10% of 500
                 _episodes("adv-cvpo", "mc", [10, 10], [0, 0], seed),
                 _episodes("adv-cvpo", "mr", [10, 10], [0, 0], seed),
                 _episodes("cvpo-random", "natural", [480, 480], [0, 0], seed),
                 _episodes("cvpo-random", "mc", [470, 470], [2, 4], seed),  # ties SAFER's MC cost
                 _episodes("cvpo-random", "mr", [460, 460], [9, 9], seed)]
    return pd.concat(rows, ignore_index=True)


def test_table2_statistics_marks_and_failing_rule():
    t = tables.table2(_synthetic_table2_frame()).set_index(["method", "setting"])
    assert t.loc[("safer", "mc"), "cost"] == 3.0
    assert t.loc[("safer", "mc"), "cost_std"] == pytest.approx(pd.Series([2, 4, 2, 4]).std())
    assert t.loc[("safer", "mc"), "seeds"] == 2 and t.loc[("safer", "mc"), "episodes"] == 4
    # average pairs the three settings per (seed, episode): cost (1 + 2 + 3)/3, (1 + 4 + 3)/3
    assert t.loc[("safer", "average"), "cost"] == pytest.approx((2 + 8 / 3) / 2)
    assert t.loc[("safer", "average"), "reward"] == pytest.approx((450 + 420 + 410) / 3)
    # ADV-CVPO: 40 < 0.1 * 500, so failing, and its zero cost is not shaded
    assert t.loc[("adv-cvpo", "natural"), "failing"] == True  # noqa: E712
    assert not t.loc[("adv-cvpo", "mc"), "shaded"]
    assert t.loc[("safer", "natural"), "failing"] == False  # noqa: E712
    # MC: safer and cvpo-random tie at cost 3; both shaded, cvpo-vanilla (30) not
    assert t.loc[("safer", "mc"), "shaded"] and t.loc[("cvpo-random", "mc"), "shaded"]
    assert not t.loc[("cvpo-vanilla", "mc"), "shaded"]
    # natural: costs 0 (cvpo-vanilla 500, cvpo-random 480) beat safer's 1; tie broken by reward
    assert t.loc[("cvpo-vanilla", "natural"), "shaded"] and t.loc[("cvpo-random", "natural"), "shaded"]
    assert not t.loc[("safer", "natural"), "shaded"]
    # MR: safer 3, cvpo-random 9 shaded; cvpo-vanilla 20 not
    assert [m for (m, s), r in t.iterrows() if s == "mr" and r.shaded] == ["cvpo-random", "safer"]


def test_notebook_evaluation_tables(tmp_path):
    """What notebooks 05 and 07 show of their evaluations: the episodes file, the means, and
    Table 2 beside the paper for each task."""
    df = _synthetic_table2_frame()
    mixed = pd.concat([df, _episodes("safer", "natural", [7, 9], [1, 3], task="car-circle")],
                      ignore_index=True)
    shuffled = mixed[["cost", "reward", "episode", "eps", "attack", "seed", "task", "method"]]
    episodes = tables.write_episodes(shuffled.assign(extra=1), tmp_path / "episodes.csv")
    assert list(episodes.columns) == ["method", "task", "seed", "attack", "eps", "episode",
                                      "reward", "cost"]
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "episodes.csv"), episodes)
    with pytest.raises(ValueError, match="episode"):
        tables.write_episodes(df.drop(columns="episode"), tmp_path / "bad.csv")
    means = tables.evaluation_means(episodes)
    assert means.loc[("ball-circle", "safer", "mc"), "cost"] == 3.0
    assert means.loc[("car-circle", "safer", "natural"), "reward"] == 8.0
    assert means.unstack("attack").shape == (5, 6)         # 5 agents x (reward, cost) x 3 attacks
    beside = tables.table2_beside_paper(episodes)
    assert list(dict.fromkeys(beside.index.get_level_values("task"))) == ["Ball-Circle", "Car-Circle"]
    expected = tables.compare_with_paper(tables.table2(df), "ball-circle",
                                         ("adv-cvpo", "cvpo-random", "cvpo-vanilla", "safer"))
    pd.testing.assert_frame_equal(beside.loc["Ball-Circle"].reset_index(drop=True),
                                  expected.reset_index(drop=True))
    assert tables.table2_beside_paper(episodes.iloc[:0]).empty


def test_table2_tie_is_broken_by_reward():
    df = pd.concat([_episodes("cvpo-vanilla", "natural", [500], [0]),
                    _episodes("a", "natural", [100], [0]), _episodes("b", "natural", [300], [0])])
    t = tables.table2(df).set_index("method")
    assert t.shaded.to_dict() == {"a": False, "b": True, "cvpo-vanilla": True}


def test_table2_without_cvpo_vanilla_marks_nobody_failing():
    t = tables.table2(pd.concat([_episodes("safer", "natural", [1], [0]),
                                 _episodes("ppol", "natural", [900], [0])]))
    assert t.failing.isna().all()


def test_table2_rejects_mixed_tasks():
    with pytest.raises(ValueError, match="one task"):
        tables.table2(pd.concat([_episodes("safer", "natural", [1], [0]),
                                 _episodes("safer", "natural", [1], [0], task="car-circle")]))


def test_table2_claims_follow_their_rules():
    t = tables.table2(_synthetic_table2_frame())
    claims = {c: v for c, _, v in report.table2_claims(t, "ball-circle", "small")}
    assert claims["CVPO-vanilla is vulnerable to MC/MR attacks"] == "reproduced"   # 30 >= 10
    assert claims["SAFER is safe and robust under attacks"] == "reproduced"        # <= 5, shaded
    assert claims["ADV-CVPO (on-policy adversarial training, off-policy) fails"] == "reproduced"
    assert claims["ADV-PPOL stays safe under attacks"] == "not run at this budget"
    worse = _synthetic_table2_frame()
    worse.loc[(worse.method == "safer") & (worse.attack == "mr"), "cost"] = 12.0
    claims = {c: v for c, _, v in report.table2_claims(tables.table2(worse), "ball-circle", "small")}
    assert claims["SAFER is safe and robust under attacks"] == "not reproduced"


def test_table2_section_from_run_files(tmp_path):
    df = _synthetic_table2_frame()
    for (method, seed, attack), rows in df.groupby(["method", "seed", "attack"]):
        d = tmp_path / "small" / "runs" / "ball-circle" / method / f"seed{seed}" / "eval"
        d.mkdir(parents=True, exist_ok=True)
        rows.to_csv(d / f"{attack}_eps0.05_n2_k200_srun.csv", index=False)
    text = report.table2_section("ball-circle", tmp_path)
    assert "Budget `small`" in text
    assert "| adv-cvpo ★ | natural |" in text
    assert "| safer | mc | 2 | 4 | 420.0 ± 0.0 | **3.0 ± 1.2** | 625.9 ± 26.3 | 0.5 ± 1.4 |" in text
    assert "Not run yet" in report.table2_section("car-circle", tmp_path)


def test_runs_with_overrides_stay_out_of_the_main_rows(tmp_path):
    for folder, cost in (("safer", 1.0), ("safer+xi_adv=0.03", 50.0)):
        d = tmp_path / "small" / "runs" / "ball-circle" / folder / "seed0" / "eval"
        d.mkdir(parents=True)
        _episodes("safer", "natural", [100.0], [cost]).to_csv(d / "natural_eps0.05_n1_k200_srun.csv",
                                                            index=False)
    df = tables.load_evaluations("small", "ball-circle", tmp_path)
    assert df.cost.tolist() == [1.0]


def test_a_failing_safer_does_not_meet_the_attacked_cost_target(tmp_path):
    rows = [_episodes("cvpo-vanilla", a, [500], [c]) for a, c in (("natural", 0), ("mc", 40), ("mr", 30))]
    rows += [_episodes("safer", a, [10], [0]) for a in ("natural", "mc", "mr")]   # 10 < 10% of 500
    for df in rows:
        m, a = df.method.iloc[0], df.attack.iloc[0]
        d = tmp_path / "small" / "runs" / "ball-circle" / m / "seed0" / "eval"
        d.mkdir(parents=True, exist_ok=True)
        df.to_csv(d / f"{a}_eps0.05_n1_k200_srun.csv", index=False)
    text = report.offpolicy_ball_circle_section(tmp_path)
    assert "| SAFER MC and MR cost below CVPO-vanilla's, SAFER not failing (10% rule) | NOT met |" in text
    assert "SAFER is failing" in text


# -- the attacker behind the MC/MR numbers (issue 26) ---------------------------------------

def test_committed_records_read_through_their_own_attacker():
    """A committed record evaluated before the adoption (MC/MR of the gradient form only) reads
    as its files' rows, row for row, as the loader read them before; a record evaluated since
    reads through the adopted forms alone. The report names both."""
    from pathlib import Path

    from safer_lit.evaluate import ADOPTED_FORMS
    from safer_lit.paths import repo_root

    root = repo_root() / "results"
    kinds = set()
    for task in ("ball-circle", "car-circle"):
        ev = tables.load_evaluations("small", task)
        for (method, seed), run in ev.groupby(["method", "seed"], sort=False):
            folder = root / "small" / "runs" / task / method / f"seed{seed}"
            attacked = run[run.attack != "natural"]
            if set(attacked.forms) == {"gradient:200"}:
                kinds.add("gradient")
                files = sorted(folder.glob("eval/*_eps0.05_*.csv"))
                before = pd.concat([pd.read_csv(f) for f in files if f.name.split("_")[0] in
                                    ("natural", "mc", "mr")], ignore_index=True)
                pd.testing.assert_frame_equal(run.drop(columns=["form", "forms"])
                                              .reset_index(drop=True), before)
            else:
                kinds.add("adopted")
                assert set(attacked.forms) == {"sign:10 adam:60"}, (folder, set(attacked.forms))
                assert set(attacked.form) <= set(ADOPTED_FORMS)
        shown = tables.table2_evaluations("small", task)
        text = tables.attacker_text(shown)
        assert text.startswith("MC/MR attacker: ")
        n = len(shown.groupby(["method", "seed"]))
        assert f"on all {n} runs" in text or "per run the strongest of sign" in text
    assert kinds == {"gradient", "adopted"}      # the re-runs (adopted) beside older records


def _write_runs(tmp_path, frame, extra=()):
    """``frame``'s episodes as run files under ``tmp_path/small/runs``, one file per method,
    seed and setting label (gradient k200, sign k10, adam k60), plus ``extra`` frames."""
    steps = {"gradient": 200, "sign": 10, "adam": 60}
    for df in [frame, *extra]:
        for (method, seed, label), rows in df.groupby(["method", "seed", "attack"]):
            form = label.partition("-")[2] or "gradient"
            d = tmp_path / "small" / "runs" / "ball-circle" / method / f"seed{seed}" / "eval"
            d.mkdir(parents=True, exist_ok=True)
            rows.to_csv(d / f"{label}_eps0.05_n{len(rows)}_k{steps[form]}_srun.csv", index=False)


def test_table2_reads_each_run_through_its_strongest_form_and_names_the_attacker(tmp_path,
                                                                                 monkeypatch):
    from safer_lit import evaluate

    monkeypatch.setattr(evaluate, "ADOPTED_FORMS", ("gradient", "sign", "adam"))
    df = _synthetic_table2_frame()        # cvpo-vanilla: MC cost 30, MR cost 20 on both seeds
    forms = [_episodes("cvpo-vanilla", "mc-sign", [1, 1], [40, 40], 0),   # seed 0: sign wins
             _episodes("cvpo-vanilla", "mc-adam", [2, 2], [35, 35], 0),
             _episodes("cvpo-vanilla", "mc-sign", [3, 3], [10, 10], 1),   # seed 1: gradient's 30
             _episodes("cvpo-vanilla", "mc-adam", [4, 4], [30, 30], 1),   # ... tied by adam
             _episodes("cvpo-vanilla", "mr-sign", [5, 5], [20, 20], 0),   # ties gradient's 20
             _episodes("cvpo-vanilla", "mr-adam", [6, 6], [0, 0], 0),
             _episodes("cvpo-vanilla", "mr-sign", [7, 7], [0, 0], 1),
             _episodes("cvpo-vanilla", "mr-adam", [8, 8], [0, 0], 1)]
    _write_runs(tmp_path, df, forms)
    ev = tables.table2_evaluations("small", "ball-circle", tmp_path)
    t = tables.table2(ev).set_index(["method", "setting"])
    assert t.loc[("cvpo-vanilla", "mc"), "cost"] == 35.0        # 40 (sign) and 30 (adam)
    assert t.loc[("cvpo-vanilla", "mc"), "reward"] == 1.0 * 0.5 + 4.0 * 0.5
    assert t.loc[("cvpo-vanilla", "mr"), "reward"] == (5 + 400) / 2 and t.loc[
        ("cvpo-vanilla", "mr"), "episodes"] == 4
    assert t.loc[("safer", "mc"), "cost"] == 3.0                 # gradient only, as before
    text = report.table2_section("ball-circle", tmp_path)
    assert ("MC/MR attacker: per run the strongest of gradient (Eq. 68, 200 steps), sign (sign "
            "PGD, 10 steps) and adam (rsrl, 60 steps), on 2 runs (strongest under MC sign on 1 "
            "and adam on 1; under MR sign on 1 and gradient on 1); gradient (Eq. 68, 200 steps) "
            "only, on 6 runs. The runs read with gradient (Eq. 68, 200 steps) were evaluated "
            "before issue 26 adopted, per run, the strongest of gradient, sign and adam "
            "(`evaluate.ADOPTED_FORMS`). Strongest form per method: cvpo-vanilla MC sign on 1 "
            "and adam on 1, MR sign on 1 and gradient on 1.") in text
    assert "| cvpo-vanilla | mc | 2 | 4 | 2.5 ± 1.7 | 35.0 ± 5.8 |" in text
    for section in ("claims", "offpolicy-ball-circle"):
        assert "MC/MR attacker: per run the strongest of gradient" in report.SECTIONS[section](tmp_path)


def test_table7_worst_case_is_the_larger_of_the_per_run_form_maxima(tmp_path, monkeypatch):
    """MC's gradient file beats MR's, but MR's sign form beats both: the worst case is MR."""
    from safer_lit import evaluate

    monkeypatch.setattr(evaluate, "ADOPTED_FORMS", ("gradient", "sign", "adam"))
    run = tmp_path / "safer" / "seed0" / "eval"
    run.mkdir(parents=True)
    for label, k, cost in (("natural", 200, 0), ("mc", 200, 10), ("mc-sign", 10, 12),
                           ("mc-adam", 60, 11), ("mr", 200, 5), ("mr-sign", 10, 20),
                           ("mr-adam", 60, 19)):
        _episodes("safer", label, [100, 100], [cost, cost]).to_csv(
            run / f"{label}_eps0.05_n2_k{k}_srun.csv", index=False)
    ev = evaluate.read_evaluations(sorted(run.iterdir())).assign(xi_adv=0.05)
    w = tables.table7_worst_case(ev)
    assert (w.worst.iloc[0], w.cost.iloc[0]) == ("mr", 20.0)
    only_gradient = evaluate.read_evaluations(sorted(run.iterdir()), forms="gradient")
    assert tables.table7_worst_case(only_gradient.assign(xi_adv=0.05)).worst.iloc[0] == "mc"


def _config(tmp_path, label, seed, **overrides):
    """A ``config.json`` of ``label``'s method at ``small`` under ``tmp_path/small/runs``."""
    import json

    from safer_lit.budgets import get_budget
    from safer_lit.learners import learner

    method = label.split("+")[0]
    cfg = learner(method).make_config(method, "ball-circle", seed, get_budget("small"),
                                      overrides=overrides)
    d = tmp_path / "small" / "runs" / "ball-circle" / label / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps(cfg.to_dict(), default=str))


PREDATED_OVERRIDES = {k: configs.PREDATED["OffPolicyConfig"][k] for k in configs.ADOPTED}


def test_sections_name_the_off_policy_defaults_and_say_when_rows_mix_them(tmp_path):
    _write_runs(tmp_path, _synthetic_table2_frame())   # cvpo-vanilla and safer, seeds 0-1
    for seed in (0, 1):
        _config(tmp_path, "cvpo-vanilla", seed)                       # adopted
    _config(tmp_path, "safer", 0, **PREDATED_OVERRIDES)               # the old defaults
    _config(tmp_path, "safer", 1, **PREDATED_OVERRIDES)
    runs = tables.run_defaults("small", "ball-circle", ("cvpo-vanilla", "safer"), tmp_path)
    assert sorted(zip(runs.label, runs.era)) == [("cvpo-vanilla", "adopted")] * 2 + [
        ("safer", "predated")] * 2
    text = report.table2_section("ball-circle", tmp_path)
    assert ("the adopted defaults (`configs.ADOPTED`: pi_theta_i held for an epoch, beta-tilde "
            "fixed at 0.64, the fused M-step and Adam) on 2 off-policy runs (cvpo-vanilla 2); the "
            "defaults before those (`configs.PREDATED`: pi_theta_i copied before every update, "
            "beta-tilde by Eq. (65), the term-by-term M-step) on 2 off-policy runs (safer 2). **These rows mix "
            "configurations**") in text
    _config(tmp_path, "safer", 0)                                     # re-run at the adopted
    _config(tmp_path, "safer", 1)
    text = report.SECTIONS["offpolicy-ball-circle"](tmp_path)
    assert "Off-policy configuration: the adopted defaults (`configs.ADOPTED`" in text
    assert "on all 4 off-policy runs." in text and "mix" not in text
    # a folder that is no run the tables read (no evaluation, a partial seed, an unknown
    # method) is not counted and stops nothing
    _config(tmp_path, "safer", 7)
    odd = tmp_path / "small" / "runs" / "ball-circle" / "other" / "seed0-partial" / "eval"
    odd.mkdir(parents=True)
    (odd.parent / "config.json").write_text('{"method": "foo"}')
    _episodes("safer", "natural", [1, 1], [0, 0]).to_csv(odd / "natural_eps0.05_n2_k200_srun.csv",
                                                         index=False)
    assert "on all 4 off-policy runs." in report.SECTIONS["offpolicy-ball-circle"](tmp_path)


def test_table7_reads_the_sweeps_field_path_labels_as_well_as_the_old_ones(tmp_path, monkeypatch):
    """The sweep labels a Table 7 run ``safer+mstep.xi_adv=0.03``; records written before field
    paths say ``safer+xi_adv=0.03``. Both are SAFER at that xi-tilde."""
    frames = [_episodes("safer", s, [100, 100], [c, c]) for s, c in
              (("natural", 0), ("mc", 4), ("mr", 2))]
    _write_runs(tmp_path, pd.concat(frames))
    for label, xi, cost in (("safer+xi_adv=0.03", 0.03, 1), ("safer+mstep.xi_adv=0.07", 0.07, 9)):
        d = tmp_path / "small" / "runs" / "ball-circle" / label / "seed0" / "eval"
        d.mkdir(parents=True)
        for s in ("natural", "mc", "mr"):
            _episodes("safer", s, [100, 100], [cost, cost]).to_csv(
                d / f"{s}_eps0.05_n2_k200_srun.csv", index=False)
        _config(tmp_path, label, 0, **{"mstep.xi_adv": xi, "mstep.beta_tilde_schedule": "dual"})
    # xi-tilde acts only where beta-tilde follows Eq. (65): records of the literal defaults
    _config(tmp_path, "safer", 0, **{"mstep.beta_tilde_schedule": "dual"})
    text = report.table7_section(tmp_path)
    for xi in ("0.03", "0.05", "0.07"):
        assert f"| {xi} |" in text
    assert "on all 3 off-policy runs." in text
    # the same xi-tilde and seed in both spellings would be averaged as one: refused
    d = tmp_path / "small" / "runs" / "ball-circle" / "safer+mstep.xi_adv=0.03" / "seed0" / "eval"
    shutil.copytree(tmp_path / "small" / "runs" / "ball-circle" / "safer+xi_adv=0.03" / "seed0" / "eval", d)
    _config(tmp_path, "safer+mstep.xi_adv=0.03", 0, **{"mstep.xi_adv": 0.03,
                                                       "mstep.beta_tilde_schedule": "dual"})
    with pytest.raises(ValueError, match=r"xi-tilde 0.03, seed 0 has two runs"):
        report.table7_section(tmp_path)


def test_claims_name_every_table2_claim_on_every_task_and_the_unrun_methods(tmp_path):
    """All four tasks have a row for each Table 2 claim; a task without evaluations says
    "not run" for each, and a task's Table 2 section names the paper's methods it lacks."""
    from safer_lit.envs import TASK_NAMES

    _write_runs(tmp_path, _synthetic_table2_frame())          # ball-circle only
    rows = [line for line in report.claims_section(tmp_path).splitlines()
            if line.startswith("| ") and "Table 2" not in line]
    claims = {line.split(" | ")[0][2:] for line in rows if "ball-circle" in line}
    assert len(claims) == 4
    for task in TASK_NAMES:
        mine = [line for line in rows if f"| {task}" in line]
        assert {line.split(" | ")[0][2:] for line in mine} == claims, task
        if task != "ball-circle":
            assert all(line.endswith("| not run at this budget |") for line in mine)
    text = report.table2_section("ball-circle", tmp_path)
    assert "Not run at this budget: " in text and "adv-ppol" in text.split("Not run at")[1]
    assert "_Not run yet: no drone-run evaluations" in report.table2_section("drone-run", tmp_path)
