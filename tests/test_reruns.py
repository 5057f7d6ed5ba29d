"""tools/reruns.py: re-runs kept between sessions, and promoted into the records when a table is
done (a re-run replaces a record of another config only when that record is archived)."""

import json
from pathlib import Path

import pytest

from safer_lit import configs
from safer_lit.budgets import get_budget
from safer_lit.learners import learner

OLD = {k: configs.PREDATED["OffPolicyConfig"][k] for k in configs.ADOPTED}


@pytest.fixture
def reruns(tmp_path, monkeypatch, script):
    mod = script("tools/reruns.py")
    monkeypatch.setattr(mod, "KEPT", tmp_path / "results" / "reruns")
    monkeypatch.setattr(mod, "repo_root", lambda: tmp_path)
    return mod


def make_run(d: Path, label: str, seed: int = 0, progress: str = "1,1.0\n", **overrides) -> Path:
    """A finished run folder: its config (``label``'s method at ``small``), progress, done."""
    method = label.split("+")[0]
    cfg = learner(method).make_config(method, "ball-circle", seed, get_budget("small"),
                                      overrides=overrides)
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps(cfg.to_dict(), default=str))
    (d / "progress.csv").write_text("epoch,ep_reward\n" + progress)
    (d / "done.json").write_text("{}")
    return d


def test_keep_takes_only_budget_folders_of_the_live_root(reruns, tmp_path):
    live = tmp_path / "runs"
    make_run(live / "small" / "ball-circle" / "safer" / "seed0", "safer")
    make_run(live / "calibration" / "car-circle" / "cvpo-vanilla" / "seed0", "cvpo-vanilla")
    reruns.main(["keep", str(live)])
    kept = sorted(p.relative_to(reruns.KEPT).as_posix() for p in reruns._finished(reruns.KEPT))
    assert kept == ["small/runs/ball-circle/safer/seed0"]
    # once promoted, the live run is its record: keep does not bring it back
    reruns.promote("ball-circle", ["safer"])
    reruns.main(["keep", str(live)])
    assert reruns._finished(reruns.KEPT) == []


def test_promote_replaces_an_archived_record_and_refuses_an_unarchived_one(reruns, tmp_path):
    results = tmp_path / "results"
    record = make_run(results / "small" / "runs" / "ball-circle" / "safer" / "seed0", "safer",
                      progress="1,5.0\n", **OLD)
    rerun = make_run(reruns.KEPT / "small" / "runs" / "ball-circle" / "safer" / "seed0", "safer")
    with pytest.raises(SystemExit, match="has no copy under results/archive/runs"):
        reruns.promote("ball-circle", ["safer"])
    assert (record / "progress.csv").read_text().endswith("5.0\n") and rerun.exists()
    make_run(results / "archive" / "runs" / "old" / "small" / "ball-circle" / "safer" / "seed0",
             "safer", progress="1,5.0\n", **OLD)
    old_replica = make_run(results / "small" / "replications" / "some-cpu" / "ball-circle"
                           / "safer" / "seed0", "safer", progress="1,4.0\n", **OLD)
    reruns.promote("ball-circle", ["safer"])
    assert (record / "progress.csv").read_text().endswith("1.0\n") and not rerun.exists()
    # the replication of the record it replaced followed that record into the archive
    moved = (results / "archive" / "runs" / "old" / "small" / "replications" / "some-cpu"
             / "ball-circle" / "safer" / "seed0")
    assert not old_replica.exists() and (moved / "progress.csv").read_text().endswith("4.0\n")
    assert configs.defaults_era("OffPolicyConfig", json.loads((record / "config.json").read_text())) \
        == "adopted"


def test_promote_finds_a_record_under_the_old_label_spelling(reruns, tmp_path):
    results = tmp_path / "results"
    runs = results / "small" / "runs" / "ball-circle"
    make_run(runs / "safer+xi_adv=0.03" / "seed0", "safer", progress="1,5.0\n",
             **{**OLD, "mstep.xi_adv": 0.03})
    make_run(results / "archive" / "runs" / "old" / "small" / "ball-circle" / "safer+xi_adv=0.03"
             / "seed0", "safer", progress="1,5.0\n", **{**OLD, "mstep.xi_adv": 0.03})
    make_run(reruns.KEPT / "small" / "runs" / "ball-circle" / "safer+mstep.xi_adv=0.03" / "seed0",
             "safer", **{"mstep.xi_adv": 0.03})
    reruns.promote("ball-circle", ["safer+mstep.xi_adv=0.03"])
    assert sorted(p.name for p in runs.iterdir()) == ["safer+xi_adv=0.03"]
    assert (runs / "safer+xi_adv=0.03" / "seed0" / "progress.csv").read_text().endswith("1.0\n")


def test_promote_keeps_a_rerun_that_mirror_did_not_copy(reruns, tmp_path):
    """Same config as the record, another run, and this machine's replication slot already
    holds a third: mirror copies nothing ("kept"), so the re-run must stay where it is."""
    from safer_lit.machine import machine_tag

    results = tmp_path / "results"
    make_run(results / "small" / "runs" / "ball-circle" / "safer" / "seed0", "safer",
             progress="1,5.0\n")
    make_run(results / "small" / "replications" / machine_tag(None) / "ball-circle" / "safer"
             / "seed0", "safer", progress="1,6.0\n")
    rerun = make_run(reruns.KEPT / "small" / "runs" / "ball-circle" / "safer" / "seed0", "safer")
    with pytest.warns(UserWarning, match="nothing was copied"):
        reruns.promote("ball-circle", ["safer"])
    assert rerun.exists()


def test_promote_replications_copies_a_worktrees_replication_in_and_promotes_it(reruns, tmp_path,
                                                                                 capsys):
    results = tmp_path / "results"
    rel = Path("ball-circle") / "ppol" / "seed1"
    record = make_run(results / "small" / "runs" / rel, "ppol", progress="1,5.0\n")
    worktree = tmp_path / "wt" / "results" / "small" / "replications" / "amd-x" / rel
    make_run(worktree, "ppol", progress="1,6.0\n")
    (worktree / "agent.pt").write_bytes(b"weights")
    with pytest.raises(SystemExit):
        reruns.main(["promote-replications", str(worktree)])          # no --archive
    reruns.main(["promote-replications", "--archive", "old-cpu", str(worktree)])
    assert (record / "progress.csv").read_text().endswith("6.0\n")
    assert (record / "agent.pt").read_bytes() == b"weights"
    archived = results / "archive" / "runs" / "old-cpu" / "small"
    assert (archived / rel / "progress.csv").read_text().endswith("5.0\n")
    assert (archived / "replications" / "amd-x" / rel / "progress.csv").read_text().endswith("6.0\n")
    assert not (results / "small" / "replications" / "amd-x" / rel).exists()
    assert "promoted results/small/runs/ball-circle/ppol/seed1" in capsys.readouterr().out
    # a second time it only finishes what is done already: nothing changes
    before = sorted((p.relative_to(tmp_path), p.read_bytes()) for p in results.rglob("*") if p.is_file())
    reruns.main(["promote-replications", "--archive", "old-cpu", str(worktree)])
    assert sorted((p.relative_to(tmp_path), p.read_bytes())
                  for p in results.rglob("*") if p.is_file()) == before
    # --archive belongs to promote-replications; a bad path is a clear exit, not a traceback
    with pytest.raises(SystemExit):
        reruns.main(["list", "--archive", "x"])
    with pytest.raises(SystemExit, match="is not a replication"):
        reruns.main(["promote-replications", "--archive", "old-cpu", str(tmp_path / "foo")])


def test_promote_replications_checks_every_replication_before_changing_any(reruns, tmp_path):
    results = tmp_path / "results"
    area = tmp_path / "wt" / "results" / "small" / "replications" / "amd-x" / "ball-circle"
    good, bad = area / "ppol" / "seed0", area / "sa-ppol" / "seed0"
    for rel, replica in (("ppol", good), ("sa-ppol", bad)):
        make_run(results / "small" / "runs" / "ball-circle" / rel / "seed0", rel)
        make_run(replica, rel)
    (good / "agent.pt").write_bytes(b"weights")          # the second ships no agent
    with pytest.raises(SystemExit, match="has no agent.pt"):
        reruns.main(["promote-replications", "--archive", "old-cpu", str(good), str(bad)])
    assert not (results / "archive").exists() and not (results / "small" / "replications").exists()
