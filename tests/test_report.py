"""safer_lit.report: generated sections of paper_repro.md from result files."""

import pandas as pd
import pytest

from safer_lit import report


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
    assert report.largest_budget_with("03_theory_bounds_verdicts.csv", tmp_path) == "small"
    _results(tmp_path, "paper")
    assert report.largest_budget_with("03_theory_bounds_verdicts.csv", tmp_path) == "paper"
    assert report.largest_budget_with("missing.csv", tmp_path) is None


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
    (tmp_path / "live" / "small" / "ball-circle" / "safer" / "seed0" / "checkpoint.pt").write_text("x")
    assert report.sync_runs("small", tmp_path / "live", tmp_path / "results") == 6
    assert not list((tmp_path / "results").rglob("checkpoint.pt"))
    text = report.offpolicy_ball_circle_section(tmp_path / "results")
    assert "| cvpo-vanilla | 0 | natural | 450.0 ± 70.7 | 1.00 ± 1.41 | 622.47 | 0 |" in text
    assert "| CVPO-vanilla natural reward >= 311 (half the paper's 622) and cost <= 5 | met |" in text
    assert "| CVPO-vanilla MC cost >= 3x its natural cost and >= 10 | met |" in text
    assert "| SAFER MC and MR cost below CVPO-vanilla's | NOT met |" in text
    assert "| SAFER natural reward >= 70% of CVPO-vanilla's | met | 70% |" in text
