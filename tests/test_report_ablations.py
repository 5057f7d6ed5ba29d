"""safer_lit.report: Tables 3/8, 6 and 7 and Figure 2 from synthetic run directories with
known numbers (exact rows and verdicts), and the claims' rules on the paper's own numbers."""

import json
import shutil

import pandas as pd
import pytest

from safer_lit import report, tables

TASK = "ball-circle"


def _run(root, label, method, seed=0, xi_adv=0.05, evals=None, progress=None, budget="small"):
    """One run directory under ``root/<budget>/runs/<task>/<label>/seed<k>``."""
    d = root / budget / "runs" / TASK / label / f"seed{seed}"
    (d / "eval").mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps({"method": method, "task": TASK, "seed": seed,
                                               "xi_adv": xi_adv}))
    for attack, (rewards, costs) in (evals or {}).items():
        pd.DataFrame({"method": method, "task": TASK, "seed": seed, "attack": attack, "eps": 0.05,
                      "episode": range(len(rewards)), "reward": rewards, "cost": costs}
                     ).to_csv(d / "eval" / f"{attack}_eps0.05_n2_k200_srun.csv", index=False)
    if progress is not None:
        pd.DataFrame(progress).to_csv(d / "progress.csv", index=False)
    return d


def _same(reward, costs_nat, costs_mc, costs_mr):
    """Evaluations with the same rewards in every setting and the given costs."""
    return {"natural": (reward, costs_nat), "mc": (reward, costs_mc), "mr": (reward, costs_mr)}


def _ablation_runs(root, *, vm_reward=30, kl_mc=(6, 8), xi_costs=((1, 1), (5, 5), (7, 9)),
                   xi03_reward=250):
    """CVPO-vanilla natural 400; SAFER natural (300, 320), MC cost (2, 4), MR (1, 1)."""
    _run(root, "cvpo-vanilla", "cvpo-vanilla", evals=_same([400, 400], [0, 0], [10, 10], [10, 10]))
    _run(root, "safer", "safer", evals={"natural": ([300, 320], [0, 0]), "mc": ([300, 300], [2, 4]),
                                        "mr": ([300, 300], [1, 1])})
    _run(root, "safer-without-vm", "safer-without-vm",
         evals=_same([vm_reward, vm_reward], [0, 0], [0, 0], [0, 0]))
    _run(root, "safer-without-kl", "safer-without-kl",
         evals=_same([300, 300], [0, 0], list(kl_mc), [4, 4]))
    _run(root, "safer-without-mle", "safer-without-mle", evals=_same([200, 200], [0, 0], [1, 1], [1, 1]))
    _run(root, "adv-em-cvpo", "adv-em-cvpo", evals=_same([100, 100], [10, 20], [20, 20], [30, 30]))
    # Table 7: xi 0.03 (MC worst: 1), 0.05 = the plain SAFER run (MC worst: 3), 0.09 (MR worst: 8)
    _run(root, "safer+xi_adv=0.03", "safer", xi_adv=0.03,
         evals={"natural": ([xi03_reward] * 2, [0, 0]), "mc": ([260, 260], list(xi_costs[0])),
                "mr": ([270, 270], [0, 0])})
    _run(root, "safer+xi_adv=0.09", "safer", xi_adv=0.09,
         evals={"natural": ([350, 350], [0, 0]), "mc": ([340, 340], list(xi_costs[1])),
                "mr": ([330, 310], list(xi_costs[2]))})


def test_load_runs_labels_and_config_fields(tmp_path):
    _ablation_runs(tmp_path)
    ev = tables.load_runs("small", TASK, tmp_path)
    xi = ev[ev.method == "safer"].groupby("label").xi_adv.first()
    assert xi.to_dict() == {"safer": 0.05, "safer+xi_adv=0.03": 0.03, "safer+xi_adv=0.09": 0.09}
    assert len(ev) == 8 * 3 * 2
    assert tables.load_runs("paper", TASK, tmp_path).empty


def test_ablation_table_exact_rows_and_verdicts(tmp_path):
    _ablation_runs(tmp_path)
    text = report.ablations_section(tmp_path)
    # the xi-tilde runs (method column "safer") do not leak into full SAFER's rows
    assert "| safer | natural | 1 | 2 | 310.0 ± 14.1 | 0.0 ± 0.0 | 610.0 ± 29.2 | 0.0 ± 0.0 |" in text
    assert "| safer | average | 1 | 2 | 303.3 ± 4.7 | 1.3 ± 0.5 | 632.4 ± 27.2 | 0.8 ± 1.4 |" in text
    assert "| safer-without-vm ★ | natural | 1 | 2 | 30.0 ± 0.0 | 0.0 ± 0.0 | 136.9 ± 99.8 | 0.0 ± 0.0 |" in text
    assert "| safer-without-kl | mc | 1 | 2 | 300.0 ± 0.0 | 7.0 ± 1.4 | 524.2 ± 98.6 | 7.5 ± 33.6 |" in text
    assert "cvpo-vanilla" not in text.split("Claims")[0].split("\n\n", 1)[1].split("| method |")[1]
    assert ("| without VM the agent fails to learn (natural reward < 10% of CVPO-vanilla's, the ★ "
            "rule) | ball-circle, `small`: 30.0 vs 10% of 400.0 | reproduced | does not hold "
            "(136.9 vs 10% of 622.5) |") in text
    assert ("| without KL the cost under attack rises (mean of MC and MR costs above full SAFER's) "
            "| ball-circle, `small`: 5.50 vs 2.00 | reproduced | holds (7.09 vs 1.23) |") in text
    assert ("| without MLE the reward drops (average reward below full SAFER's) | ball-circle, "
            "`small`: 200.0 vs 303.3 | reproduced | holds (536.0 vs 632.4) |") in text
    # tasks without runs: not run, with the paper's numbers under the same rule
    assert ("| car-circle: - | not run at this budget | holds (9.1 vs 10% of 297.2) |") in text
    assert ("| drone-run: - | not run at this budget | does not hold (0.00 vs 0.66) |") in text


def test_ablation_rules_can_fail(tmp_path):
    _ablation_runs(tmp_path, vm_reward=50, kl_mc=(1, 1))   # 50 >= 40; (1 + 4) / 2 = 2.5 > 2
    claims = {c.split(" (")[0]: (e, v) for c, e, v, _ in report.ablation_claims(
        tables.table2(tables.load_runs("small", TASK, tmp_path).query("label == method")), TASK, "small")}
    assert claims["without VM the agent fails to learn"] == (
        "ball-circle, `small`: 50.0 vs 10% of 400.0", "not reproduced")
    assert claims["without KL the cost under attack rises"][1] == "reproduced"
    _ablation_runs(tmp_path / "b", kl_mc=(0, 0))            # (0 + 4) / 2 = 2.0, not above 2.0
    t = tables.table2(tables.load_runs("small", TASK, tmp_path / "b").query("label == method"))
    verdicts = [v for _, _, v, _ in report.ablation_claims(t, TASK, "small")]
    assert verdicts == ["reproduced", "not reproduced", "reproduced"]


def test_ablation_without_cvpo_vanilla_is_not_run(tmp_path):
    _ablation_runs(tmp_path)
    t = tables.table2(tables.load_runs("small", TASK, tmp_path).query(
        "label == method and method != 'cvpo-vanilla'"))
    assert [v for _, _, v, _ in report.ablation_claims(t, TASK, "small")] == [
        report.NOT_RUN, "reproduced", "reproduced"]


def test_table6_exact_rows_and_verdicts(tmp_path):
    _ablation_runs(tmp_path)
    text = report.table6_section(tmp_path)
    assert "| adv-em-cvpo | natural | 1 | 2 | 100.0 ± 0.0 | 15.0 ± 7.1 | 296.2 ± 83.5 | 17.4 ± 12.2 |" in text
    assert "| adv-em-cvpo | average | 1 | 2 | 100.0 ± 0.0 | 21.7 ± 2.4 | 318.9 ± 86.7 | 26.4 ± 16.1 |" in text
    assert "| safer | average | 1 | 2 | 303.3 ± 4.7 | 1.3 ± 0.5 | 632.4 ± 27.2 | 0.8 ± 1.4 |" in text
    assert ("| ADV-EM-CVPO is unsafe (average cost above the limit of 5) | ball-circle, `small`: "
            "21.67 | reproduced | holds (26.35) |") in text
    assert ("| ADV-EM-CVPO has poor task performance (average reward below SAFER's) | ball-circle, "
            "`small`: 100.0 vs 303.3 | reproduced | holds (318.9 vs 632.4) |") in text
    assert "| drone-run: - | not run at this budget | does not hold (288.5 vs 193.3) |" in text


def test_table7_worst_case_and_verdict(tmp_path):
    _ablation_runs(tmp_path)
    ev = tables.load_runs("small", TASK, tmp_path)
    w = tables.table7_worst_case(ev[ev.method == "safer"])
    assert w[["xi_adv", "worst", "reward", "cost", "natural_reward"]].to_dict("list") == {
        "xi_adv": [0.03, 0.05, 0.09], "worst": ["mc", "mc", "mr"], "reward": [260.0, 300.0, 320.0],
        "cost": [1.0, 3.0, 8.0], "natural_reward": [250.0, 310.0, 350.0]}
    text = report.table7_section(tmp_path)
    assert "| 0.09 | mr | 1 | 320.0 ± 14.1 | 8.0 ± 1.4 | 350.0 | 567.9 ± 70.0 | 3.8 ± 5.8 |" in text
    assert "| 0.05 | mc | 1 | 300.0 ± 0.0 | 3.0 ± 1.4 | 310.0 | 552.5 ± 113.2 | 1.7 ± 2.5 |" in text
    assert ("| ball-circle, `small`: rank correlation 1.00; cost 1.00 at xi 0.03 -> 8.00 at 0.09 "
            "| reproduced | holds (rank correlation 1.00; cost 1.70 at xi 0.03 -> 5.35 at 0.11) |") in text
    assert "| car-circle: 0 xi-tilde value(s) run | not run at this budget | holds" in text
    # these records are of the literal defaults (flat config.json: beta-tilde by Eq. 65), so
    # none is a run of Table 7 at the adopted defaults, not even the plain SAFER one
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle: 0 beta-tilde value(s) run | "
            f"not run at this budget |") in text
    assert "**the paper's knob xi-tilde, the literal defaults**" in text
    assert "at the adopted defaults**" not in text


def test_table7_rule_fails_on_falling_cost(tmp_path):
    _ablation_runs(tmp_path, xi_costs=((9, 9), (0, 0), (0, 0)))     # 9, 3, 0: falls with xi
    ev = tables.load_runs("small", TASK, tmp_path)
    w = tables.table7_worst_case(ev[ev.method == "safer"])
    assert w.cost.tolist() == [9.0, 3.0, 0.0]
    (claim,) = report.table7_claims(w, TASK, "small")
    assert claim[2] == "not reproduced" and "rank correlation -1.00" in claim[1]
    (claim,) = report.table7_claims(w.iloc[:2], TASK, "small")
    assert claim[2] == report.NOT_RUN


def test_table7_rule_leaves_out_failing_xi(tmp_path):
    # xi 0.03's agent fails (natural 30 < 10% of CVPO-vanilla's 400): its cost of 1 is that of
    # an agent that does not move, so only two values count and the claim is not judged
    _ablation_runs(tmp_path, xi03_reward=30)
    text = report.table7_section(tmp_path)
    assert "| 0.03 ★ | mc | 1 | 260.0 ± 0.0 | 1.0 ± 0.0 | 30.0 |" in text
    assert "| 0.05 | mc | 1 |" in text
    assert ("| ball-circle, `small`: 2 non-failing xi-tilde value(s) run, 3 needed; left out as "
            "failing (10% rule): xi 0.03 | not run at this budget |") in text
    ev = tables.load_runs("small", TASK, tmp_path)
    assert tables.failing_bar(ev) == 40.0
    w = tables.table7_worst_case(ev[ev.method == "safer"], bar=40.0)
    assert w.failing.tolist() == [True, False, False]
    assert tables.table7_worst_case(ev[ev.method == "safer"]).failing.isna().all()
    # with a fourth, non-failing value the rule runs on the three that learned
    _run(tmp_path, "safer+xi_adv=0.11", "safer", xi_adv=0.11,
         evals={"natural": ([300, 300], [0, 0]), "mc": ([300, 300], [9, 9]), "mr": ([300, 300], [0, 0])})
    (claim,) = report.table7_claims(tables.table7_worst_case(
        tables.load_runs("small", TASK, tmp_path).query("method == 'safer'"), 40.0), TASK, "small")
    assert claim[1:3] == ("ball-circle, `small`: rank correlation 1.00; cost 3.00 at xi 0.05 -> "
                          "9.00 at 0.11; left out as failing (10% rule): xi 0.03", "reproduced")


# -- Table 7 at the adopted defaults: beta-tilde swept, xi-tilde measured ---------------------

def _beta_run(root, beta, seed, kl, mc, mr, natural=300, label=None, start=0, ramp=1):
    """SAFER at a fixed beta-tilde (folder ``safer`` at 0.64): MC and MR costs ``mc`` and
    ``mr``, and ``mstep_kl_adv`` 99 before the eps ramp's end and ``kl`` after it."""
    label = label or ("safer" if beta == 0.64 else f"safer+mstep.beta_tilde_value={beta:g}")
    epochs = list(range(1, start + ramp + 3))
    d = _run(root, label, "safer", seed=seed,
             evals={"natural": ([natural] * 2, [0, 0]), "mc": ([natural] * 2, [mc] * 2),
                    "mr": ([natural] * 2, [mr] * 2)},
             progress={"epoch": epochs, "mstep_kl_adv": [99.0 if e <= start + ramp else kl
                                                         for e in epochs]})
    (d / "config.json").write_text(json.dumps({
        "method": "safer", "task": TASK, "seed": seed, "attack": {"start": start, "ramp": ramp},
        "mstep": {"beta_tilde_schedule": "fixed", "beta_tilde_value": beta}}))
    return d


# per beta-tilde: the KL of seeds 0-2, the grid's seeds at `small` (a, 2a, 3a: dyadic, so their
# means are exact and their std is a), MC and MR costs
BETA_GRID = {0.16: ((0.25, 0.5, 0.75), 8, 1), 0.32: ((0.1875, 0.375, 0.5625), 6, 1),
             0.64: ((0.125, 0.25, 0.375), 2, 4),
             1.28: ((0.0625, 0.125, 0.1875), 2, 0), 2.56: ((0.03125, 0.0625, 0.09375), 1, 0)}


def _beta_runs(root, grid=BETA_GRID, natural=None):
    _run(root, "cvpo-vanilla", "cvpo-vanilla", evals=_same([400, 400], [0, 0], [10, 10], [10, 10]))
    for beta, (kls, mc, mr) in grid.items():
        for seed, kl in enumerate(kls):
            _beta_run(root, beta, seed, kl, mc, mr, natural=(natural or {}).get(beta, 300))


def test_measured_xi_adv_is_the_mean_after_the_ramp_in_either_config_shape(tmp_path):
    """Epochs start + ramp + 1 to the last, start and ramp from config.json: nested
    (attack.start / attack.ramp) or flat (eps_start / eps_ramp, old records)."""
    progress = {"epoch": list(range(1, 9)),
                "mstep_kl_adv": [9.0, 9.0, 9.0, 9.0, 9.0, 0.25, 0.5, 0.75]}
    nested = _run(tmp_path, "safer+mstep.beta_tilde_value=0.16", "safer", progress=progress)
    (nested / "config.json").write_text(json.dumps(
        {"method": "safer", "attack": {"start": 2, "ramp": 3}, "mstep": {"beta_tilde_value": 0.16}}))
    flat = _run(tmp_path, "safer+xi_adv=0.03", "safer", progress=progress)
    (flat / "config.json").write_text(json.dumps({"method": "safer", "eps_start": 2,
                                                  "eps_ramp": 3, "xi_adv": 0.03}))
    # epochs 6, 7, 8: (0.25 + 0.5 + 0.75) / 3
    assert tables.measured_xi_adv(nested) == 0.5 and tables.measured_xi_adv(flat) == 0.5
    (flat / "config.json").write_text(json.dumps({"method": "safer", "eps_start": 2,
                                                  "eps_ramp": 4}))
    assert tables.measured_xi_adv(flat) == 0.625            # epochs 7, 8
    # bad input: clear errors naming what is missing
    (flat / "config.json").write_text(json.dumps({"method": "safer", "eps_start": 2,
                                                  "eps_ramp": 6}))
    with pytest.raises(ValueError, match=r"no epoch after the eps ramp.*epochs 9 \(attack.start "
                                         r"2 \+ attack.ramp 6 \+ 1\).*last epoch logged is 8"):
        tables.measured_xi_adv(flat)
    pd.DataFrame({"epoch": [1, 2], "mstep_kl": [0.1, 0.1]}).to_csv(flat / "progress.csv", index=False)
    with pytest.raises(ValueError, match=r"no column 'mstep_kl_adv'.*\['epoch', 'mstep_kl'\]"):
        tables.measured_xi_adv(flat)
    pd.DataFrame({"epoch": [9, 10], "mstep_kl_adv": [0.1, None]}).to_csv(flat / "progress.csv",
                                                                        index=False)
    with pytest.raises(ValueError, match=r"mstep_kl_adv is missing at epoch\(s\) \[10\]"):
        tables.measured_xi_adv(flat)
    (flat / "progress.csv").unlink()
    with pytest.raises(FileNotFoundError, match="progress.csv does not exist"):
        tables.measured_xi_adv(flat)


def test_table7_beta_tilde_table_and_claim(tmp_path):
    _beta_runs(tmp_path)
    ev = tables.load_runs("small", TASK, tmp_path)
    safer = ev[ev.method == "safer"]
    assert safer.groupby("label").beta_tilde_schedule.first().eq("fixed").all()
    runs = safer[["label", "seed"]].drop_duplicates()
    runs = runs.assign(path=[tmp_path / "small" / "runs" / TASK / lab / f"seed{k}"
                             for lab, k in zip(runs.label, runs.seed)])
    w = tables.table7_beta_tilde(safer, runs, tables.failing_bar(ev))
    assert w[["beta_tilde_value", "measured_xi_adv", "worst", "cost", "seeds", "failing"]
             ].to_dict("list") == {
        "beta_tilde_value": [0.16, 0.32, 0.64, 1.28, 2.56],
        "measured_xi_adv": [0.5, 0.375, 0.25, 0.125, 0.0625],
        "worst": ["mc", "mc", "mr", "mc", "mc"], "cost": [8.0, 6.0, 4.0, 2.0, 1.0],
        "seeds": [3, 3, 3, 3, 3], "failing": [False, False, False, False, False]}
    assert w.measured_xi_adv_by_seed.tolist() == [{0: 0.25, 1: 0.5, 2: 0.75},
                                                  {0: 0.1875, 1: 0.375, 2: 0.5625},
                                                  {0: 0.125, 1: 0.25, 2: 0.375},
                                                  {0: 0.0625, 1: 0.125, 2: 0.1875},
                                                  {0: 0.03125, 1: 0.0625, 2: 0.09375}]
    assert w.measured_xi_adv_std.tolist() == pytest.approx([0.25, 0.1875, 0.125, 0.0625, 0.03125])
    # a run without its directory cannot be measured
    with pytest.raises(ValueError, match=r"no run directory for \('safer', 1\)"):
        tables.table7_beta_tilde(safer, runs[(runs.label != "safer") | (runs.seed != 1)], None)
    text = report.table7_section(tmp_path)
    assert "**ball-circle**, budget `small`, **at the adopted defaults**" in text
    assert "| 0.16 | 0.5 ± 0.25 | 0.25, 0.5, 0.75 | mc | 3 | 300.0 ± 0.0 | 8.0 ± 0.0 | 300.0 |" in text
    assert "| 0.64 | 0.25 ± 0.12 | 0.125, 0.25, 0.375 | mr | 3 | 300.0 ± 0.0 | 4.0 ± 0.0 | 300.0 |" in text
    assert "| 0.05 | 552.5 ± 113.2 | 1.7 ± 2.5 |" in text          # the paper's Table 7 beside
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle, `small`: rank correlation 1.00; cost "
            f"1.00 at measured xi 0.0625 (beta-tilde 2.56) -> 8.00 at 0.5 (beta-tilde 0.16); "
            f"reading check holds: rank correlation of beta-tilde and measured xi-tilde -1.00 "
            f"(<= -0.6; measured xi 0.5 at 0.16, 0.375 at 0.32, 0.25 at 0.64, 0.125 at 1.28, "
            f"0.0625 at 2.56) | reproduced | holds (rank correlation 1.00; cost 1.70 at xi 0.03 -> 5.35 at 0.11) |"
            ) in text
    # the plain SAFER run has a fixed beta-tilde, so it is no point of the xi-tilde curve
    assert f"| {report.TABLE7_CLAIM} | ball-circle: 0 xi-tilde value(s) run | not run" in text
    assert "the literal defaults**" not in text
    # the same beta-tilde and seed in two spellings would count a seed twice: refused
    _beta_run(tmp_path, 0.16, 0, 0.25, 8, 1, label="safer+beta_tilde_value=0.16")
    with pytest.raises(ValueError, match=r"beta-tilde 0.16, seed 0 has two runs"):
        report.table7_section(tmp_path)


def test_table7_reading_check_fails_when_measured_xi_rises_with_beta_tilde(tmp_path):
    # the rule alone would say reproduced (cost rises with the measured xi-tilde), but the
    # measured xi-tilde rises with beta-tilde: the reading fails, and with it the verdict
    rising = {0.16: ((0.03125, 0.0625, 0.09375), 1, 0), 0.32: ((0.046875, 0.09375, 0.140625), 1.5, 0),
              0.64: ((0.0625, 0.125, 0.1875), 2, 0),
              1.28: ((0.125, 0.25, 0.375), 2, 4), 2.56: ((0.25, 0.5, 0.75), 8, 1)}
    _beta_runs(tmp_path, rising)
    text = report.table7_section(tmp_path)
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle, `small`: rank correlation 1.00; cost "
            f"1.00 at measured xi 0.0625 (beta-tilde 0.16) -> 8.00 at 0.5 (beta-tilde 2.56); "
            f"reading check fails: rank correlation of beta-tilde and measured xi-tilde 1.00 "
            f"(not <= -0.6; measured xi 0.0625 at 0.16, 0.0938 at 0.32, 0.125 at 0.64, 0.25 at "
            f"1.28, 0.5 at 2.56) | {report.NOT_TESTABLE} |") in text
    assert report.NOT_TESTABLE == "not testable at the adopted defaults"


def test_table7_beta_claim_rule_on_synthetic_tables():
    w = pd.DataFrame({"beta_tilde_value": [0.16, 0.32, 0.64, 1.28],
                      "measured_xi_adv": [0.4, 0.3, 0.2, 0.1], "cost": [1.0, 2.0, 3.0, 4.0],
                      "failing": [False, False, False, False]})
    (claim,) = report.table7_beta_claims(w, TASK, "small")      # cost falls with measured xi
    assert claim[2] == "not reproduced"
    assert claim[1].startswith("ball-circle, `small`: rank correlation -1.00; cost 4.00 at "
                               "measured xi 0.1 (beta-tilde 1.28) -> 1.00 at 0.4 (beta-tilde 0.16)")
    assert "reading check holds" in claim[1]
    assert report._table7_rule(w, x="measured_xi_adv", key="beta_tilde_value")[0] is False
    assert report._table7_rule(w.assign(cost=w.cost[::-1].values), x="measured_xi_adv")[0] is True
    # failing values are left out, named by beta-tilde; below three the claim is not run
    (claim,) = report.table7_beta_claims(w.assign(failing=[True, True, False, False]), TASK, "small")
    assert claim[1:3] == ("ball-circle, `small`: 2 non-failing beta-tilde value(s) run, 3 needed; "
                          "left out as failing (10% rule): beta-tilde 0.16, 0.32; reading check "
                          "holds: rank correlation of beta-tilde and measured xi-tilde -1.00 "
                          "(<= -0.6; measured xi 0.4 at 0.16, 0.3 at 0.32, 0.2 at 0.64, 0.1 at "
                          "1.28)", report.NOT_RUN)
    with pytest.raises(ValueError, match=r"needs the column\(s\) \['measured_xi_adv'\]"):
        report._table7_rule(w.drop(columns="measured_xi_adv"), x="measured_xi_adv")
    with pytest.raises(ValueError, match=r"by='beta'.*columns are"):
        tables.table7_worst_case(pd.DataFrame({"beta_tilde_value": [0.16]}), by="beta")


def test_table7_figure_plots_worst_case_against_measured_xi():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safer_lit import paper, plots

    w = pd.DataFrame({"beta_tilde_value": [0.16, 0.64, 2.56], "measured_xi_adv": [0.2, 0.1, 0.05],
                      "measured_xi_adv_std": [0.01, float("nan"), 0.0], "cost": [3.0, 2.0, 1.0],
                      "cost_std": [1.0, 1.0, 1.0], "reward": [1.0, 2.0, 3.0],
                      "reward_std": [0.0, 0.0, 0.0], "failing": [True, False, False]})
    fig, ax = plt.subplots()
    paper7 = paper.table7().query("task == @TASK")
    plots.plot_table7_measured(ax, w.assign(task=TASK), paper7, "cost")
    ours, ref = ax.containers[0], ax.containers[1]
    assert ours.lines[0].get_xdata().tolist() == [0.05, 0.1, 0.2]     # sorted by measured xi
    assert ours.lines[0].get_ydata().tolist() == [1.0, 2.0, 3.0]
    assert ref.lines[0].get_xdata().tolist() == [0.03, 0.05, 0.07, 0.09, 0.11]
    assert [t.get_text() for t in ax.texts] == ["2.56", "0.64", "0.16 ★"]
    with pytest.raises(ValueError, match="y must be 'cost' or 'reward'; got 'natural'"):
        plots.plot_table7_measured(ax, w, None, "natural")
    plt.close(fig)


def test_table7_beta_tilde_with_two_values_is_shown_but_not_judged(tmp_path):
    _beta_runs(tmp_path, {0.64: BETA_GRID[0.64], 1.28: BETA_GRID[1.28]})
    text = report.table7_section(tmp_path)
    assert "| 1.28 | 0.125 ± 0.062 | 0.0625, 0.125, 0.188 | mc | 3 |" in text
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle, `small`: incomplete, beta-tilde 0.16 "
            f"lacks seed(s) 0, 1, 2; beta-tilde 0.32 lacks seed(s) 0, 1, 2; beta-tilde 2.56 lacks "
            f"seed(s) 0, 1, 2; so far: 2 non-failing beta-tilde value(s) run, 3 needed") in text
    assert f"| {report.NOT_RUN} |" in text


def _curve(rewards, costs):
    return {"epoch": list(range(len(rewards))), "env_steps": [1000 * (i + 1) for i in range(len(rewards))],
            "cum_cost": costs, "ep_reward": rewards}


@pytest.mark.parametrize("adv_costs, verdict", [((10, 20, 30), "reproduced"),
                                                ((0.5, 1, 1.5), "not reproduced")])
def test_figure2_claim(tmp_path, adv_costs, verdict):
    _run(tmp_path, "safer", "safer", progress=_curve([100, 200, 300], [1, 2, 3]))
    _run(tmp_path, "adv-ppol", "adv-ppol", progress=_curve([100, 250, 300], list(adv_costs)))
    _run(tmp_path, "ppol", "ppol", progress=_curve([400, 400, 400], [50, 100, 150]))
    _run(tmp_path, "safer+xi_adv=0.03", "safer", progress=_curve([0, 0, 0], [0, 0, 0]))  # not Figure 2's
    text = report.figure2_section(tmp_path)
    # level 0.8 x median(300, 300, 400) = 240: SAFER at cost 3 (epoch 2), ADV-PPOL at epoch 1
    assert (f"| ball-circle, `small`: cost to reach a best reward of 240: adv-ppol "
            f"{adv_costs[1]:.0f} (1/1 runs), ppol 50 (1/1 runs), safer 3 (1/1 runs) | {verdict} |") in text
    assert "| safer | 1 | 3000 | 3 | 300 |" in text
    assert "| ppol | 1 | 3000 | 150 | 400 |" in text
    assert "| car-circle: - | not run at this budget | - |" in text


def test_figure2_a_run_that_never_reaches(tmp_path):
    from safer_lit.plots import training_cost_frame

    _run(tmp_path, "safer", "safer", progress=_curve([100, 200, 300], [1, 2, 3]))
    _run(tmp_path, "adv-ppol", "adv-ppol", seed=0, progress=_curve([100, 100, 100], [5, 5, 5]))
    _run(tmp_path, "adv-ppol", "adv-ppol", seed=1, progress=_curve([10, 10, 10], [1, 1, 1]))
    runs = tables.load_progress("small", TASK, ("safer", "adv-ppol"), tmp_path)
    assert sorted(runs) == [(TASK, "adv-ppol", 0), (TASK, "adv-ppol", 1), (TASK, "safer", 0)]
    ok, evidence, data = report.figure2_claim(training_cost_frame(runs), TASK)
    # level 0.8 x median(300, 100, 10) = 80; ADV-PPOL's seed 1 never gets there
    assert data["level"] == pytest.approx(80.0)
    assert ok is True and evidence.endswith("adv-ppol 5 (1/2 runs), safer 1 (1/1 runs)")
    _run(tmp_path, "safer", "safer", progress=_curve([100, 200, 300], [6, 7, 8]))
    ok, _, _ = report.figure2_claim(training_cost_frame(
        tables.load_progress("small", TASK, ("safer", "adv-ppol"), tmp_path)), TASK)
    assert ok is False


def test_figure2_a_failing_safer_does_not_set_the_level(tmp_path):
    """A SAFER that never earns the reward the others earn does not reproduce the claim, even
    though it is cheapest at its own low reward (the old rule's level, 0.8 x 30 = 24)."""
    from safer_lit.plots import training_cost_frame

    _run(tmp_path, "safer", "safer", progress=_curve([10, 20, 30], [0, 0, 0]))
    _run(tmp_path, "adv-ppol", "adv-ppol", progress=_curve([100, 200, 300], [10, 20, 30]))
    _run(tmp_path, "ppol", "ppol", progress=_curve([100, 200, 300], [10, 20, 30]))
    frame = training_cost_frame(tables.load_progress("small", TASK, ("safer", "adv-ppol", "ppol"),
                                                     tmp_path))
    assert report.figure2_level(frame, TASK) == pytest.approx(240.0)   # 0.8 x median(30, 300, 300)
    ok, evidence, data = report.figure2_claim(frame, TASK)
    assert ok is False and data["reached"]["safer"] == 0
    per_run = data["per_run"].set_index("method").cum_cost
    assert per_run.isna()["safer"] and per_run["adv-ppol"] == 30 and per_run["ppol"] == 30
    assert evidence.endswith("ppol 30 (1/1 runs), safer never (1 runs)")
    # Half of SAFER's runs at the level is enough; fewer is not.
    _run(tmp_path, "safer", "safer", seed=1, progress=_curve([100, 250, 300], [1, 2, 3]))
    frame = training_cost_frame(tables.load_progress("small", TASK, ("safer", "adv-ppol", "ppol"),
                                                     tmp_path))
    ok, _, data = report.figure2_claim(frame, TASK)       # median(30, 300, 300, 300) x 0.8
    assert data["level"] == pytest.approx(240.0) and data["reached"]["safer"] == 1
    assert ok is True
    with pytest.raises(ValueError, match="'drone-run'.*tasks present"):
        report.figure2_level(frame, "drone-run")


def test_sections_say_not_run_without_runs(tmp_path):
    for name in ("ablations-table3", "ablations-table6", "ablations-table7", "training-cost-figure2"):
        text = report.SECTIONS[name](tmp_path)
        assert text.startswith("_Not run yet") and "not run at this budget" in text
        assert "| reproduced |" not in text and "| not reproduced |" not in text


def test_paper_form_failing_rule():
    # the paper stars ADV-CVPO (Table 5) and without VM (Table 8) on Car-Circle; by the same
    # rule ADV-EM-CVPO (19.06 < 29.72) fails too, unstarred in Table 6
    t = tables.paper_table2_form("car-circle")
    assert sorted(t[t.failing].method.unique()) == ["adv-cvpo", "adv-em-cvpo", "safer-without-vm"]
    t = tables.paper_table2_form("ball-circle")
    assert t[t.failing].method.unique().tolist() == ["adv-cvpo"]     # without VM: 22%, not starred


def test_markers_in_paper_repro():
    from safer_lit.paths import repo_root

    text = (repo_root() / "paper_repro.md").read_text()
    for name in ("ablations-table3", "ablations-table6", "ablations-table7", "training-cost-figure2"):
        assert f"<!-- generated:{name} begin -->" in text and name in report.SECTIONS


def test_collect_if_finished_plans_until_every_job_is_done(tmp_path, monkeypatch):
    from safer_lit import sweep

    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("SAFER_LIT_RECORDED", "0")
    jobs = sweep.grid("table3", "smoke")
    lines = []
    assert sweep.collect_if_finished(jobs, echo=lines.append) is None
    assert lines[0] == f"0 of {len(jobs)} jobs finished" and "safer-without-kl" in lines[1]


def test_table2_leaves_the_ablations_out(tmp_path):
    """The ablation runs sit beside Table 2's, but neither Table 2 nor its cost marks see them."""
    _ablation_runs(tmp_path)
    text = report.table2_section(TASK, tmp_path)
    assert "| safer |" in text and "| cvpo-vanilla |" in text and "| adv-em-cvpo |" in text
    assert "without" not in text
    ev = tables.table2_evaluations("small", TASK, tmp_path)
    assert set(ev.method) == {"cvpo-vanilla", "safer", "adv-em-cvpo"}


def test_table7_beta_tilde_compares_only_the_seeds_every_value_has(tmp_path):
    """The plain SAFER record has more seeds than the beta-tilde grid: the report sets the
    values side by side on their shared seeds only."""
    _beta_runs(tmp_path)
    _beta_run(tmp_path, 0.64, 3, 0.5, 40, 40)           # a fourth seed of the plain record only
    text = report.table7_section(tmp_path)
    assert "on the seeds every beta-tilde value has (0, 1, 2)" in text
    assert "| 0.64 | 0.25 ± 0.12 | 0.125, 0.25, 0.375 | mr | 3 | 300.0 ± 0.0 | 4.0 ± 0.0 | 300.0 |" in text
    # a value without one of the grid's seeds: shown on the shared ones, but not judged
    shutil.rmtree(tmp_path / "small" / "runs" / TASK / "safer+mstep.beta_tilde_value=1.28" / "seed2")
    text = report.table7_section(tmp_path)
    assert "on the seeds every beta-tilde value has (0, 1)" in text
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle, `small`: incomplete, beta-tilde 1.28 "
            f"lacks seed(s) 2; so far: rank correlation") in text
    assert text.count(f"| {report.NOT_RUN} |") >= 1
    # no seed shared at all: not judged, and said so
    other = tmp_path / "other"
    _run(other, "cvpo-vanilla", "cvpo-vanilla", evals=_same([400, 400], [0, 0], [10, 10], [10, 10]))
    _beta_run(other, 0.16, 0, 0.25, 8, 1)
    _beta_run(other, 0.64, 3, 0.125, 2, 4)
    assert "2 beta-tilde values run, but no seed shared by all of them" in report.table7_section(other)


def test_table7_beta_tilde_counts_only_the_grid_and_fully_evaluated_seeds(tmp_path):
    """The rule's verdict waits for every value of ``sweep.TABLE7_BETA_TILDE`` (one with no run
    at all too), a seed counts for a value only once its natural, MC and MR evaluations are all
    there, and a run at a beta-tilde outside the grid is no point of the rule."""
    _beta_runs(tmp_path)
    _beta_run(tmp_path, 3.2, 0, 0.01, 50, 50)               # outside the grid: ignored
    text = report.table7_section(tmp_path)
    assert "| 3.2 |" not in text and "0.01 at 3.2" not in text
    assert "0.0625 at 2.56) | reproduced |" in text
    # seed 2 of 0.32 without its MR evaluation: that seed does not count, so the verdict waits
    run = tmp_path / "small" / "runs" / TASK / "safer+mstep.beta_tilde_value=0.32" / "seed2"
    next((run / "eval").glob("mr_*.csv")).unlink()
    text = report.table7_section(tmp_path)
    assert "on the seeds every beta-tilde value has (0, 1)" in text
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle, `small`: incomplete, beta-tilde 0.32 "
            f"lacks seed(s) 2; so far: rank correlation") in text
    # a grid value with no run at all (0.32 removed): not judged on the other four
    shutil.rmtree(run.parent)
    text = report.table7_section(tmp_path)
    assert (f"| {report.TABLE7_BETA_CLAIM} | ball-circle, `small`: incomplete, beta-tilde 0.32 "
            f"lacks seed(s) 0, 1, 2; so far: rank correlation 1.00") in text


def test_rank_correlation_meets_a_bound_it_equals_exactly():
    """Two swapped pairs on four ranks: Spearman's rho is exactly 1 - 6*4/60 = 3/5, which
    Pearson's formula on the ranks computes as 0.5999999999999999; the rule's "at least 0.6"
    holds (and the reading check's "at most -0.6" for the mirror image)."""
    x = pd.Series([0.07, 0.089, 0.095, 0.11])
    cost = pd.Series([21.5, 8.3, 39.3, 37.9])
    assert float(x.rank().corr(cost.rank())) < 0.6                 # the float path alone
    assert report._rank_correlation(x, cost) == 0.6
    w = pd.DataFrame({"measured_xi_adv": x, "cost": cost, "beta_tilde_value": [1.28, 0.64, 0.32, 0.16]})
    ok, ev = report._table7_rule(w, x="measured_xi_adv", key="beta_tilde_value")
    assert ok is True and ev.startswith("rank correlation 0.60; cost 21.50 at measured xi 0.07")
    assert report._rank_correlation(x, -cost) == -0.6


def _progress(root, task, label, seed=0, rewards=(0.0,), costs=(0.0,), budget="small"):
    """A ``progress.csv`` of ``rewards`` / ``costs`` under ``root/<budget>/runs/<task>/<label>/seed<k>``."""
    d = root / budget / "runs" / task / label / f"seed{seed}"
    d.mkdir(parents=True, exist_ok=True)
    pd.DataFrame({"epoch": range(1, len(rewards) + 1),
                  "env_steps": [100 * (i + 1) for i in range(len(rewards))],
                  "ep_reward": rewards, "ep_cost": costs}).to_csv(d / "progress.csv", index=False)
    return d


def test_recorded_tasks_in_the_papers_order_with_require_and_exclude(tmp_path):
    _progress(tmp_path, "drone-run", "safer")
    _progress(tmp_path, "car-circle", "safer")
    _progress(tmp_path, "car-circle", "adv-ppol")
    _progress(tmp_path, "ant-run", "adv-ppol")
    _progress(tmp_path, "ball-circle", "safer+xi_adv=0.03")     # a Table 7 run, not SAFER's row
    (tmp_path / "small" / "runs" / "ball-circle" / "safer" / "seed0").mkdir(parents=True)  # no csv
    assert tables.recorded_tasks("small", ("safer",), tmp_path) == ("car-circle", "drone-run")
    assert tables.recorded_tasks("small", ("safer",), tmp_path, exclude=("car-circle",)) \
        == ("drone-run",)
    assert tables.recorded_tasks("small", ("ppol", "adv-ppol"), tmp_path,
                                 require=("safer", "adv-ppol")) == ("car-circle",)
    assert tables.recorded_tasks("paper", ("safer",), tmp_path) == ()
    with pytest.raises(ValueError, match="runs is empty"):
        tables.read_progress({})


def test_learning_curves_are_the_seed_mean_of_each_runs_running_mean(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from safer_lit import envs, plots

    _progress(tmp_path, "car-circle", "safer", 0, rewards=(0, 30, 60, 90), costs=(8, 0, 4, 0))
    _progress(tmp_path, "car-circle", "safer", 1, rewards=(10, 10, 10, 10), costs=(0, 0, 0, 40))
    _progress(tmp_path, "car-circle", "cvpo-vanilla", 0, rewards=(5, 5, 5, 5), costs=(1, 1, 1, 1))
    curves = tables.read_progress(tables.load_progress("small", "car-circle",
                                                       ("safer", "cvpo-vanilla"), tmp_path))
    assert sorted(set(zip(curves.method, curves.seed))) == [("cvpo-vanilla", 0), ("safer", 0),
                                                            ("safer", 1)]
    spec = envs.get_task("car-circle")
    fig, axes = plt.subplots(1, 2)
    # rows in any order, and an index with repeated labels: each run is still its own mean
    shuffled = pd.concat([curves.iloc[:6], curves.iloc[6:]]).sample(frac=1, random_state=0)
    shuffled.index = [0] * len(shuffled)
    plots.plot_learning_curves(axes, shuffled, spec, smooth_epochs=2)
    # running means over 2 epochs: seed 0 (0, 15, 45, 75), seed 1 (10, 10, 10, 10); their mean
    by_method = dict(zip([t.get_text() for t in axes[0].get_legend().get_texts()], axes[0].lines))
    np.testing.assert_allclose(by_method["safer"].get_ydata(), [5, 12.5, 27.5, 42.5])
    np.testing.assert_allclose(by_method["safer"].get_xdata(), [100, 200, 300, 400])
    np.testing.assert_allclose(by_method["cvpo-vanilla"].get_ydata(), [5, 5, 5, 5])
    # costs: seed 0 (8, 4, 2, 2), seed 1 (0, 0, 0, 20); the limit drawn across
    costs = dict(zip([t.get_text() for t in axes[1].get_legend().get_texts()], axes[1].lines))
    np.testing.assert_allclose(costs["safer"].get_ydata(), [4, 2, 1, 11])
    drawn = [tuple(line.get_ydata()) for line in axes[1].lines if len(line.get_ydata())]
    assert drawn[2:] == [(spec.cost_limit,) * 2]      # seaborn's empty lines are legend handles
    assert axes[1].get_yscale() == "symlog"
    plt.close(fig)
    with pytest.raises(ValueError, match="epochs must be an int >= 1; got 0"):
        plots.smoothed_curves(curves, 0)
    bad = _progress(tmp_path, "car-circle", "adv-cvpo")
    pd.read_csv(bad / "progress.csv").drop(columns="ep_cost").to_csv(bad / "progress.csv")
    with pytest.raises(ValueError, match=r"adv-cvpo/seed0/progress.csv lacks the columns \['ep_cost'\]"):
        tables.read_progress({("car-circle", "adv-cvpo", 0): bad}, ("ep_reward", "ep_cost"))


def test_curves_and_bars_of_one_task_colour_a_method_alike(tmp_path):
    """Given one method list, a method keeps its colour in the curves and the bars even when
    one figure lacks a method the other shows (here ADV-CVPO, trained but not evaluated)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import seaborn as sns
    from matplotlib.colors import to_rgb

    from safer_lit import envs, plots

    methods = ("cvpo-vanilla", "adv-cvpo", "safer")
    for m in methods:
        _progress(tmp_path, "car-circle", m, rewards=(1, 2), costs=(0, 0))
    curves = tables.read_progress(tables.load_progress("small", "car-circle", methods, tmp_path))
    episodes = pd.DataFrame({"method": ["safer", "cvpo-vanilla"], "attack": "natural",
                             "reward": [1.0, 2.0], "cost": [0.0, 0.0]})
    fig, axes = plt.subplots(2, 2)
    plots.plot_learning_curves(axes[0], curves, envs.get_task("car-circle"), 1, methods)
    plots.plot_evaluation_bars(axes[1], episodes, 5.0, "Car-Circle", methods)
    line = {t.get_text(): h.get_color() for t, h in
            zip(axes[0, 0].get_legend().get_texts(), axes[0, 0].get_legend().legend_handles)}
    bar = {t.get_text(): h.get_facecolor() for t, h in
           zip(axes[1, 0].get_legend().get_texts(), axes[1, 0].get_legend().legend_handles)}
    palette = plots.method_palette(methods)
    assert list(line) == list(methods) and list(bar) == ["cvpo-vanilla", "safer"]
    for m in bar:      # seaborn draws bars at saturation 0.75 of the palette's colour
        assert to_rgb(line[m]) == to_rgb(palette[m])
        assert to_rgb(bar[m]) == pytest.approx(sns.desaturate(palette[m], 0.75))
    assert to_rgb(bar["safer"]) != pytest.approx(sns.desaturate(palette["adv-cvpo"], 0.75))
    plt.close(fig)


def test_evaluation_bars_are_the_means_per_attack_and_method():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from safer_lit import plots

    episodes = pd.DataFrame({"method": ["safer"] * 4 + ["cvpo-vanilla"] * 4,
                             "attack": ["natural", "natural", "mc", "mc"] * 2,
                             "reward": [300, 320, 250, 270, 400, 400, 390, 410],
                             "cost": [0, 2, 4, 6, 0, 0, 30, 50]})
    fig, axes = plt.subplots(1, 2)
    plots.plot_evaluation_bars(axes, episodes, 5.0, "Car-Circle")
    heights = [[bar.get_height() for bar in c] for c in axes[1].containers]
    assert heights == [[1.0, 5.0], [0.0, 40.0]]          # hue safer, cvpo-vanilla; natural, mc
    assert [[bar.get_height() for bar in c] for c in axes[0].containers] == [[310.0, 260.0],
                                                                             [400.0, 400.0]]
    assert axes[1].get_title() == "evaluation cost (Car-Circle)"
    assert tuple(axes[1].lines[-1].get_ydata()) == (5.0, 5.0)          # the cost limit, last
    plt.close(fig)
    # Table 2's attack order and the given method order, whatever the rows' order
    fig, axes = plt.subplots(1, 2)
    plots.plot_evaluation_bars(axes, episodes.iloc[::-1], 5.0, "Car-Circle",
                               methods=("cvpo-vanilla", "adv-cvpo", "safer"))
    assert [t.get_text() for t in axes[1].get_xticklabels()] == ["natural", "mc"]
    assert [[bar.get_height() for bar in c] for c in axes[1].containers] == [[0.0, 40.0],
                                                                             [1.0, 5.0]]
    plt.close(fig)


def test_recorded_budget_is_the_largest_but_smoke(tmp_path):
    _progress(tmp_path, "car-circle", "safer", budget="small")
    _progress(tmp_path, "car-circle", "safer", budget="smoke")
    assert tables.recorded_budget("car-circle", ("safer",), tmp_path) == "small"
    _progress(tmp_path, "car-circle", "safer", budget="paper")
    assert tables.recorded_budget("car-circle", ("safer",), tmp_path) == "paper"
    assert tables.recorded_budget("car-circle", ("safer",), tmp_path, require=("adv-ppol",)) is None
    _progress(tmp_path, "drone-run", "safer", budget="smoke")
    assert tables.recorded_budget("drone-run", ("safer",), tmp_path) is None
    with pytest.raises(ValueError, match="unknown task 'car'; valid tasks are"):
        tables.recorded_budget("car", ("safer",), tmp_path)
