"""Replications (issue 25): a re-run of a committed record lands beside it, never over it; the
comparison reports identity or the first differing epoch; ``safer-lit replicate`` re-trains a
record; the recorded smoke run of ``tests/data/replication`` is re-trained on this machine.
"""

import hashlib
import json
import shutil
import warnings
from pathlib import Path

import pandas as pd
import pytest
import torch

from safer_lit import cli, evaluate, machine, replication, report, sweep
from safer_lit.training import AGENT

DATA = Path(__file__).parent / "data" / "replication" / "smoke"
REL = Path("ball-circle") / "cvpo-vanilla" / "seed0"
EVALUATIONS = 1 + 2 * len(evaluate.ADOPTED_FORMS)
"""Evaluation files of a sweep job: natural, and MC and MR in each adopted form."""
FILES = 4 + EVALUATIONS
"""Files mirrored of a finished run: config, progress, done.json, agent.pt and the evaluations."""


def snapshot(root: Path) -> dict[str, tuple[str, int]]:
    """Every file under ``root``: its hash and mtime (a rewrite with equal bytes still shows)."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(),
                                       p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def area(smoke_run, tmp_path, monkeypatch):
    """A live copy of the smoke run and an empty ``results/``: ``(live, record, tag)``."""
    live_src, _ = smoke_run
    live = tmp_path / "runs" / "smoke" / REL
    shutil.copytree(live_src, live)
    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    monkeypatch.setenv("SAFER_LIT_QUIET", "1")
    record = tmp_path / "results" / "smoke" / "runs" / REL
    tag = json.loads((live / "done.json").read_text())["machine"]["tag"]
    return live, record, tag


def _progress(run: Path) -> tuple[list[str], list[list[str]]]:
    import csv

    with (run / "progress.csv").open(newline="") as f:
        header, *rows = list(csv.reader(f))
    return header, rows


def _set(run: Path, epoch: int, column: str, value) -> None:
    """Write ``value`` into one cell of a run's progress.csv (the other cells keep their text)."""
    import csv

    header, rows = _progress(run)
    rows[epoch - 1][header.index(column)] = value if isinstance(value, str) else repr(value)
    with (run / "progress.csv").open("w", newline="") as f:
        csv.writer(f).writerows([header, *rows])


def _retimed(run: Path) -> None:
    """The same numbers with other wall times: what a re-run on the same kernels logs."""
    header, rows = _progress(run)
    for epoch, row in enumerate(rows, start=1):
        _set(run, epoch, "wall_time", float(row[header.index("wall_time")]) + 1.5)


# -- where a finished run goes ------------------------------------------------------

def test_mirror_rule(area):
    live, record, tag = area
    action, where, n = replication.mirror(live, record)
    assert (action, where, n) == ("new", record, FILES)
    assert replication.mirror(live, record)[0] == "updated"        # the record is this run
    kept = snapshot(record)
    _retimed(live)                                                  # another run, same config
    action, where, _ = replication.mirror(live, record)
    assert action == "replication"
    assert where == record.parents[3] / "replications" / tag / REL
    assert snapshot(record) == kept                                 # the record is untouched
    assert (where / AGENT).exists() and not (where / "checkpoint.pt").exists()
    assert replication.mirror(live, record)[0] == "replication"    # the same replication again
    first = snapshot(where)
    _retimed(live)                                                  # a third run
    with pytest.warns(UserWarning, match="already holds another replication"):
        assert replication.mirror(live, record)[:2] == ("kept", where)
    assert snapshot(where) == first and snapshot(record) == kept
    # a record of another config is superseded: replaced by the run, stale files removed
    config = json.loads((live / "config.json").read_text())
    (live / "config.json").write_text(json.dumps({**config, "epochs": 3}))
    (record / "eval" / "stale_eps0.05_n1_k5_srun.csv").write_text("x")
    assert replication.mirror(live, record)[0] == "replaced"
    assert json.loads((record / "config.json").read_text())["epochs"] == 3
    assert not (record / "eval" / "stale_eps0.05_n1_k5_srun.csv").exists()
    with pytest.raises(ValueError, match="not finished"):
        replication.mirror(record.parent, record)


def test_copy_run_changed_only_writes_only_what_differs(area, tmp_path):
    live, _, _ = area
    target = tmp_path / "kept"
    assert replication.copy_run(live, target, changed_only=True) == FILES
    kept = snapshot(target)
    assert replication.copy_run(live, target, changed_only=True) == 0
    assert snapshot(target) == kept                                 # not even rewritten
    _retimed(live)
    assert replication.copy_run(live, target, changed_only=True) == 1   # progress.csv only
    assert replication.copy_run(live, target) == FILES


def test_same_config_reads_an_old_record_in_todays_shape(area, tmp_path):
    from safer_lit import configs
    from safer_lit.runs import read_config

    live, _, _ = area
    values = json.loads((live / "config.json").read_text())
    flat = json.loads(json.dumps(values))
    for old, path in configs.FLAT_FIELDS["OffPolicyConfig"].items():   # the old flat shape
        group, leaf = path.split(".")
        if leaf in flat[group]:
            flat[old] = flat[group].pop(leaf)
    assert flat != values and "xi" in flat                          # some fields did move
    old = tmp_path / "old"
    shutil.copytree(live, old)
    (old / "config.json").write_text(json.dumps(flat))
    assert read_config(old) == read_config(live) and replication.same_config(old, live)
    # a record without a field means the behaviour before it (configs.PREDATED), not today's
    del flat["anchor"]
    (old / "config.json").write_text(json.dumps(flat))
    assert read_config(old)["anchor"] == configs.PREDATED["OffPolicyConfig"]["anchor"]
    assert not replication.same_config(old, live)
    assert read_config(tmp_path / "nowhere") is None
    assert not replication.same_config(tmp_path / "nowhere", live)
    del flat["method"]
    (old / "config.json").write_text(json.dumps(flat))
    with pytest.raises(ValueError, match=r"config.json: method None is not one of \["):
        read_config(old)


def test_a_rerun_never_writes_into_the_committed_record(area, monkeypatch):
    """A fresh clone (the record committed, no runs/), ``SAFER_LIT_RECORDED=0``: the sweep trains
    again, ``safer-lit report``'s sync puts the run beside the record, the report compares."""
    live, record, tag = area
    results = record.parents[4]
    assert report.sync_runs("smoke", live.parents[3], results) == FILES
    kept = snapshot(record)
    shutil.rmtree(live.parents[3])
    job = sweep.Job("ball-circle", "cvpo-vanilla", 0, "smoke")
    assert sweep.finished_dir(job, live.parents[2]) == record      # the record is reused ...
    assert sweep.run_sweep([job], workers=1).count("skipped") == 1
    monkeypatch.setenv("SAFER_LIT_RECORDED", "0")                   # ... unless told not to
    assert sweep.run_sweep([job], workers=1).count("done") == 1
    assert report.sync_runs("smoke", live.parents[3], results) == FILES
    assert snapshot(record) == kept
    replica = results / "smoke" / "replications" / tag / REL
    c = replication.compare(record, replica)
    assert c.identical and c.first_epoch is None and c.same_kernels is True, c.text()
    text = report.replications_section(results)
    row = next(line for line in text.splitlines() if f"`smoke/{REL}`" in line)
    assert f"| {tag} → {tag} | yes | - |" in row and row.endswith("| yes |")


# -- the comparison ---------------------------------------------------------------------

def test_compare_reports_identity_and_the_first_differing_epoch(area, tmp_path):
    live, record, _ = area
    replication.mirror(live, record)
    other = tmp_path / "other"
    shutil.copytree(record, other)
    c = replication.compare(record, other)
    assert c.identical and c.first_epoch is None and c.columns == ()
    assert c.weights_identical is True and len(c.evaluations) == EVALUATIONS
    assert c.evaluations.identical.all()
    _retimed(other)                                                 # timing is not the run
    assert replication.compare(record, other).identical
    header, rows = _progress(other)
    _set(other, 2, "loss_q_r", float(rows[1][header.index("loss_q_r")]) * (1 + 2 ** -40))
    c = replication.compare(record, other)
    assert not c.identical and (c.first_epoch, c.columns) == (2, ("loss_q_r",))
    assert "first differing epoch: 2 (columns loss_q_r)" in c.text()
    _set(other, 1, "ep_cost", "86.0")
    assert replication.compare(record, other).first_epoch == 1
    # a record from before a column was logged: named, and the epochs read on the rest
    header, rows = _progress(record)
    drop = header.index("policy_std") if "policy_std" in header else header.index("eta")
    shutil.rmtree(other)
    shutil.copytree(record, other)
    import csv

    with (other / "progress.csv").open("w", newline="") as f:
        csv.writer(f).writerows([[c for j, c in enumerate(r) if j != drop]
                                 for r in [header, *rows]])
    c = replication.compare(record, other)
    assert not c.identical and not c.progress_identical and c.first_epoch is None
    assert c.unshared_columns == (header[drop],)
    assert f"columns only one run logs: {header[drop]}" in c.text()
    _set(other, len(rows), "ep_cost", "86.0")                       # the last epoch
    c = replication.compare(record, other)
    assert (c.first_epoch, c.columns) == (len(rows), ("ep_cost",))
    # an evaluation that differs, and weights that differ
    shutil.rmtree(other)
    shutil.copytree(record, other)
    natural = other / "eval" / "natural_eps0.05_n1_k5_srun.csv"
    frame = pd.read_csv(natural)
    frame.loc[0, "reward"] += 1.0
    frame.to_csv(natural, index=False)
    c = replication.compare(record, other)
    assert not c.identical and c.progress_identical
    row = c.evaluations.set_index("file").loc[natural.name]
    assert not row.identical and row.replication_reward == row.record_reward + 1.0
    shutil.copy2(record / "eval" / natural.name, natural)
    blob = torch.load(other / AGENT, weights_only=True)
    blob["q_c"]["biases.0"][0] += 1.0
    torch.save(blob, other / AGENT)
    done = json.loads((other / "done.json").read_text())
    done["agent_sha256"] = hashlib.sha256((other / AGENT).read_bytes()).hexdigest()
    (other / "done.json").write_text(json.dumps(done))
    c = replication.compare(record, other)
    assert c.weights_identical is False and not c.identical


def test_replication_section_with_altered_numbers_names_the_first_epoch(area):
    live, record, tag = area
    results = record.parents[4]
    replication.mirror(live, record)
    _set(live, 2, "ep_reward", "1.0")
    done = json.loads((live / "done.json").read_text())
    other = {**done["machine"], "cpu": "Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz",
             "cpu_capability": "AVX512", "tag": "intel-xeon-avx512"}
    (live / "done.json").write_text(json.dumps({**done, "machine": other}))
    assert replication.mirror(live, record)[0] == "replication"
    text = report.replications_section(results)
    row = next(line for line in text.splitlines() if f"`smoke/{REL}`" in line)
    assert f"| {tag} → intel-xeon-avx512 | no | 2 |" in row
    assert "Machines of the committed records" in text and f"`smoke`: {tag} 1" in text


def test_replication_section_reads_each_side_under_its_own_attacker(area):
    """A record evaluated before issue 26 (MC and MR gradient files only) beside a replication
    evaluated under the adopted forms: each side's MC/MR is its own strongest form."""
    live, record, _ = area
    results = record.parents[4]
    replication.mirror(live, record)
    for attack in ("mc", "mr"):                      # the record: the gradient form alone
        files = sorted((record / "eval").glob(f"{attack}-*.csv"))
        frame = pd.read_csv(files[0]).assign(attack=attack)
        frame.to_csv(record / "eval" / f"{attack}_eps0.05_n1_k200_srun.csv", index=False)
        for f in files:
            f.unlink()
    _retimed(live)
    assert replication.mirror(live, record)[0] == "replication"
    row = next(line for line in report.replications_section(results).splitlines()
               if f"`smoke/{REL}`" in line)
    mc, mr = row.split(" | ")[6:8]
    assert "(gradient → " in mc and "(gradient → " in mr and "-" not in (mc, mr), row


# -- safer-lit replicate ------------------------------------------------------------------

@pytest.mark.parametrize("make, words", [
    (lambda root: root / "results" / "small" / "runs" / "ball-circle" / "safer" / "seed9",
     ["no such folder"]),
    (lambda root: root, ["not a run record", "<budget>/runs/<task>/<label>/seed<k>"]),
    (lambda root: root / "results" / "huge" / "runs" / "ball-circle" / "safer" / "seed0",
     ["not a run record", "'smoke'"]),
    (lambda root: root / "results" / "small" / "runs" / "ball-circle" / "safer" / "seed0",
     ["not a finished record", "config.json"]),
])
def test_replicate_rejects_bad_arguments(make, words, tmp_path, capsys):
    path = make(tmp_path)
    if "seed9" not in str(path):
        path.mkdir(parents=True, exist_ok=True)
    assert cli.main(["replicate", str(path)]) == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)


def test_replicate_cli_needs_a_run_dir(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["replicate"])
    assert exit_.value.code == 2 and "RUN_DIR" in capsys.readouterr().err


def test_replicating_the_recorded_smoke_run(tmp_path, monkeypatch, capsys):
    """The record in ``tests/data/replication`` was trained on an AMD EPYC (AVX2). Re-trained
    here, it must be bitwise identical when this machine runs the same kernels; on another
    machine the comparison is reported (a warning) and the test passes: a different last bit
    there is the expected behaviour of float kernels, not a bug."""
    shutil.copytree(DATA, tmp_path / "results" / "smoke")
    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    monkeypatch.setenv("SAFER_LIT_QUIET", "1")
    record = tmp_path / "results" / "smoke" / "runs" / REL
    kept = snapshot(record)
    assert cli.main(["replicate", str(record)]) == 0
    out = capsys.readouterr().out
    here = machine.machine_info()
    c = replication.compare(record, replication.replication_dir(record, here["tag"]))
    assert snapshot(record) == kept
    assert f"bitwise identical: {'yes' if c.identical else 'no'}" in out
    recorded = json.loads((record / "done.json").read_text())["machine"]
    if machine.same_kernels(recorded, here):
        assert c.identical, c.text()
    else:
        warnings.warn(f"the recorded smoke run ({machine.machine_tag(recorded)}) replicated on "
                      f"{here['tag']}, other kernels:\n{c.text()}", stacklevel=1)
    # a second call compares the finished replication again, without training
    mtime = (c.replication / "progress.csv").stat().st_mtime_ns
    assert cli.main(["replicate", str(record)]) == 0
    assert (c.replication / "progress.csv").stat().st_mtime_ns == mtime


def test_records_under_an_older_label_spelling_are_found_and_kept(area):
    """Records written when overrides were named by their bare field (``safer+xi_adv=0.03``)
    are the records of today's ``safer+mstep.xi_adv=0.03`` jobs: the sweep reuses them and
    ``sync_runs`` mirrors into them instead of starting a second folder."""
    live, record, _ = area
    results = record.parents[4]
    config = json.loads((live / "config.json").read_text())
    config["mstep"]["xi"] = 0.03
    (live / "config.json").write_text(json.dumps(config))
    labelled = live.parents[1] / "cvpo-vanilla+mstep.xi=0.03" / "seed0"
    shutil.move(live, labelled)
    old = record.parents[1] / "cvpo-vanilla+xi=0.03" / "seed0"
    shutil.copytree(labelled, old, ignore=shutil.ignore_patterns("checkpoint.pt"))
    job = sweep.Job("ball-circle", "cvpo-vanilla", 0, "smoke", {"xi": 0.03})
    assert job.label == "cvpo-vanilla+mstep.xi=0.03"
    assert sweep.recorded_dir(job, live.parents[2]) == old
    shutil.rmtree(labelled.parent)
    assert sweep.finished_dir(job, live.parents[2]) == old
    shutil.copytree(old, labelled)
    assert report.sync_runs("smoke", live.parents[3], results) == FILES
    assert sorted(p.name for p in record.parents[1].iterdir()) == ["cvpo-vanilla+xi=0.03"]


def test_a_replications_notebook_tables_go_beside_the_records(area):
    live, record, tag = area
    results = record.parents[3]                                     # results_dir("smoke")
    assert replication.tables_dir("smoke", live) == results        # no record yet
    replication.mirror(live, record)
    assert replication.tables_dir("smoke", live) == results        # the record is this run
    assert replication.tables_dir("smoke", record) == results      # the shipped agent
    _retimed(live)                                                  # trained again
    assert replication.tables_dir("smoke", live) == results / "replications" / tag


def test_replication_section_names_a_verdict_that_changes(tmp_path):
    """A replication whose attacked costs fall below the rule's bar flips 'CVPO-vanilla is
    vulnerable' when it replaces its record: the section says so, claim and both verdicts."""
    root = tmp_path / "results"

    def run(base, mc, mr):
        d = base / REL
        (d / "eval").mkdir(parents=True)
        for attack, cost in (("natural", 0.0), ("mc", mc), ("mr", mr)):
            pd.DataFrame({"method": "cvpo-vanilla", "task": "ball-circle", "seed": 0,
                          "attack": attack, "eps": 0.05, "episode": [0, 1], "reward": 500.0,
                          "cost": cost}).to_csv(d / "eval" / f"{attack}_eps0.05_n2_k200_srun.csv",
                                                index=False)
        (d / "progress.csv").write_text("epoch,ep_reward,wall_time\n1,1.0,0.5\n")
        (d / "done.json").write_text("{}")

    run(root / "small" / "runs", 30.0, 12.0)
    run(root / "small" / "replications" / "intel-xeon-avx512", 3.0, 4.0)
    verdicts = report.claim_verdicts(root, ("claims",))
    key = ("claims", "CVPO-vanilla is vulnerable to MC/MR attacks", "ball-circle, `small`, 1 seed(s)")
    assert verdicts[key] == "reproduced"
    text = report.replications_section(root)
    row = next(line for line in text.splitlines() if f"`small/{REL}`" in line)
    assert "| unrecorded-machine → intel-xeon-avx512 | no | - | 500.00 | 0.00 | 30.00 → 3.00 | " \
        "12.00 → 4.00 | no: " in row
    changed = row.split("| no: ")[1].rstrip(" |").split("; ")
    assert changed == ["CVPO-vanilla MC cost >= 3x its natural cost and >= 10: met → NOT met",
                       "CVPO-vanilla is vulnerable to MC/MR attacks (ball-circle, `small`, "
                       "1 seed(s)): reproduced → not reproduced"]


def test_a_replication_whose_record_was_replaced_is_set_beside_the_archived_record(area):
    """A re-run at new defaults replaces a record, and the old one is archived
    (``results/archive/runs/<name>/<budget>/...``): its replication is compared with the
    archived record, not with the run of another config now in its place."""
    live, record, tag = area
    results = record.parents[4]
    replication.mirror(live, record)
    _set(live, 2, "ep_reward", "1.0")
    assert replication.mirror(live, record)[0] == "replication"
    archived = results / "archive" / "runs" / "before-x" / "smoke" / REL
    shutil.copytree(record, archived)
    config = json.loads((record / "config.json").read_text())
    (record / "config.json").write_text(json.dumps({**config, "anchor": "update"}))
    replica = results / "smoke" / "replications" / tag / REL
    assert replication.replications(results / "smoke") == [(archived, replica)]
    row = next(line for line in report.replications_section(results).splitlines()
               if f"`smoke/{REL}`" in line)
    assert "| no | 2 |" in row
    assert row.endswith(f"- (record superseded, archived at `archive/runs/before-x/smoke/"
                        f"{REL.as_posix()}`) |")
    # with no archived copy of the replicated config there is nothing to compare it with
    shutil.rmtree(archived)
    assert replication.replications(results / "smoke") == []
    assert replication.superseded_replications(results / "smoke") == [replica]
    text = report.replications_section(results)
    assert f"`smoke/{REL}`" not in text.split("Replications whose record")[0]
    assert (f"Replications whose record was replaced and not archived, so not compared: "
            f"`smoke/replications/{tag}/{REL.as_posix()}`.") in text
    # and it does not let a replication of the new record overwrite it: a warning names why
    (live / "config.json").write_text((record / "config.json").read_text())
    _set(live, 1, "ep_reward", "2.0")
    with pytest.warns(UserWarning, match="a replication of the record of another config"):
        assert replication.mirror(live, record)[0] == "kept"


def test_a_replaced_records_replication_follows_it_into_the_archive(area):
    """When the record a replication replicates is replaced and archived, the replication moves
    beside the archived record (``archive/runs/<name>/<budget>/replications/<tag>/...``), is
    still compared there, and frees its machine's slot for a replication of the new record."""
    live, record, tag = area
    results = record.parents[4]
    replication.mirror(live, record)
    _set(live, 2, "ep_reward", "1.0")
    assert replication.mirror(live, record)[0] == "replication"
    slot = results / "smoke" / "replications" / tag / REL
    old_progress = (slot / "progress.csv").read_bytes()
    archived = results / "archive" / "runs" / "before-x" / "smoke" / REL
    shutil.copytree(record, archived)
    config = json.loads((record / "config.json").read_text())
    (record / "config.json").write_text(json.dumps({**config, "anchor": "update"}))
    # archive_superseded moves it, and the pair is found in the archive
    moved = results / "archive" / "runs" / "before-x" / "smoke" / "replications" / tag / REL
    assert replication.archive_superseded(results / "smoke") == [moved]
    assert not slot.exists() and (moved / "progress.csv").read_bytes() == old_progress
    assert replication.paired_replications(results / "smoke") == [(archived, moved)]
    assert replication.archive_superseded(results / "smoke") == []      # nothing left to move
    row = next(line for line in report.replications_section(results).splitlines()
               if f"`smoke/{REL}`" in line)
    assert f"| {tag} |" not in row and f"→ {tag} | no | 2 |" in row
    assert row.endswith(f"- (record superseded, archived at `archive/runs/before-x/smoke/"
                        f"{REL.as_posix()}`) |")
    # the slot is free: a replication of the new record is written there
    (live / "config.json").write_text((record / "config.json").read_text())
    _set(live, 1, "ep_reward", "2.0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert replication.mirror(live, record)[0] == "replication"
    assert (slot / "done.json").exists() and replication.same_config(slot, record)


def test_mirror_moves_an_archived_records_replication_out_of_the_slot(area):
    """mirror itself frees the slot: a replication of the replaced record, whose record is
    archived, goes to the archive before the new replication is written."""
    live, record, tag = area
    results = record.parents[4]
    replication.mirror(live, record)
    _set(live, 2, "ep_reward", "1.0")
    replication.mirror(live, record)
    archived = results / "archive" / "runs" / "before-x" / "smoke" / REL
    shutil.copytree(record, archived)
    config = json.loads((record / "config.json").read_text())
    (record / "config.json").write_text(json.dumps({**config, "anchor": "update"}))
    (live / "config.json").write_text((record / "config.json").read_text())
    _set(live, 1, "ep_reward", "2.0")
    assert replication.mirror(live, record)[0] == "replication"
    moved = results / "archive" / "runs" / "before-x" / "smoke" / "replications" / tag / REL
    assert replication.same_config(moved, archived)
    assert replication.same_config(results / "smoke" / "replications" / tag / REL, record)


def test_archive_replication_rejects_a_mismatch(area, tmp_path):
    live, record, tag = area
    replication.mirror(live, record)
    _set(live, 2, "ep_reward", "1.0")
    replication.mirror(live, record)
    replica = record.parents[4] / "smoke" / "replications" / tag / REL
    other = tmp_path / "other" / "smoke" / REL
    shutil.copytree(record, other)
    config = json.loads((record / "config.json").read_text())
    (other / "config.json").write_text(json.dumps({**config, "anchor": "update"}))
    with pytest.raises(ValueError, match="is not the archived record"):
        replication.archive_replication(replica, other)     # not under archive/runs/<name>/
    with pytest.raises(ValueError, match="is not the archived record"):
        replication.archive_replication(replica, record)    # a current record
    archived = record.parents[4] / "archive" / "runs" / "before-x" / "smoke" / REL
    shutil.copytree(other, archived)
    with pytest.raises(ValueError, match="configs differ"):
        replication.archive_replication(replica, archived)
    with pytest.raises(ValueError, match="is not a replication"):
        replication.archive_replication(record, archived)
    assert (replica / "done.json").exists()                 # nothing moved


def test_an_occupied_archive_place_keeps_the_replication_and_a_partial_copy_is_completed(area):
    """archive_replication never overwrites: another run at its place in the archive leaves the
    replication where it is (mirror then keeps it, with a warning giving the reason); a copy of
    the same run there, missing files, is completed before the replication is removed."""
    live, record, tag = area
    results = record.parents[4]
    replication.mirror(live, record)
    _set(live, 2, "ep_reward", "1.0")
    replication.mirror(live, record)
    slot = results / "smoke" / "replications" / tag / REL
    archived = results / "archive" / "runs" / "before-x" / "smoke" / REL
    shutil.copytree(record, archived)
    place = archived.parents[2] / "replications" / tag / REL
    shutil.copytree(record, place)                   # another run (the record itself) is there
    config = json.loads((record / "config.json").read_text())
    (record / "config.json").write_text(json.dumps({**config, "anchor": "update"}))
    with pytest.raises(ValueError, match="already holds another run"):
        replication.archive_replication(slot, archived)
    with pytest.warns(UserWarning, match="stays where it is"):
        assert replication.archive_superseded(results / "smoke") == []
    (live / "config.json").write_text((record / "config.json").read_text())
    _set(live, 1, "ep_reward", "2.0")
    with pytest.warns(UserWarning, match="which cannot move: .* already holds another run"):
        assert replication.mirror(live, record)[0] == "kept"
    assert (slot / "done.json").exists()
    # a partial copy of the same run: completed, then the replication is removed
    shutil.rmtree(place)
    shutil.copytree(slot, place)
    (place / "agent.pt").unlink()
    want = {f.relative_to(slot): f.read_bytes() for f in replication.run_files(slot)}
    assert replication.archive_superseded(results / "smoke") == [place]
    assert {f.relative_to(place): f.read_bytes() for f in replication.run_files(place)} == want
    assert not slot.exists() and not (results / "smoke" / "replications" / tag).exists()


def _recorded_and_replicated(area, agentless: bool = False) -> tuple[Path, Path, Path]:
    """``(results, record, replication)``: the smoke run as a record (without ``agent.pt``,
    like one written before runs shipped agents, if ``agentless``) and a replication of it."""
    live, record, tag = area
    results = record.parents[4]
    replication.mirror(live, record)
    if agentless:
        (record / AGENT).unlink()
    _set(live, 2, "ep_reward", "1.0")
    assert replication.mirror(live, record)[0] == "replication"
    return results, record, results / "smoke" / "replications" / tag / REL


def test_promote_replication_archives_the_record_and_keeps_the_pair(area):
    """A record that ships no agent (trained on another CPU, before runs wrote agents) is
    replaced by its replication: the record goes to the archive as it was, the replication's
    files (its agent too) become the record, and the replication moves beside the archived
    record, where the two are still compared."""
    tag = area[2]
    results, record, slot = _recorded_and_replicated(area, agentless=True)
    old = {f.name: f.read_bytes() for f in record.rglob("*") if f.is_file()}
    new_progress = (slot / "progress.csv").read_bytes()
    with pytest.raises(ValueError, match="one folder name"):
        replication.promote_replication(slot, "a/b")
    got, moved = replication.promote_replication(slot, "intel-x")
    archived = results / "archive" / "runs" / "intel-x" / "smoke" / REL
    assert got == record and moved == archived.parents[2] / "replications" / tag / REL
    assert (record / "progress.csv").read_bytes() == new_progress and (record / AGENT).exists()
    assert {f.name: f.read_bytes() for f in archived.rglob("*") if f.is_file()} == old
    assert not slot.exists() and (moved / "progress.csv").read_bytes() == new_progress
    assert replication.paired_replications(results / "smoke") == [(archived, moved)]


def test_promote_replication_rejects_what_it_must_not_replace(area):
    results, record, slot = _recorded_and_replicated(area)
    before = snapshot(results)
    with pytest.raises(ValueError, match="already ships agent.pt"):
        replication.promote_replication(slot, "intel-x")      # the record has its own agent
    with pytest.raises(ValueError, match="is not a replication:"):
        replication.promote_replication(record, "intel-x")
    (record / AGENT).unlink()
    config = json.loads((record / "config.json").read_text())
    (record / "config.json").write_text(json.dumps({**config, "anchor": "update"}))
    with pytest.raises(ValueError, match="configs differ"):
        replication.promote_replication(slot, "intel-x")
    (record / "config.json").write_text(json.dumps(config))
    archived = results / "archive" / "runs" / "intel-x" / "smoke" / REL
    shutil.copytree(slot, archived)                          # another run at the archive place
    with pytest.raises(ValueError, match="already holds another run"):
        replication.promote_replication(slot, "intel-x")
    assert (slot / "done.json").exists() and (record / "done.json").exists()
    assert set(before) - set(snapshot(results)) == {str((record / AGENT).relative_to(results))}


def test_promote_replication_refuses_extra_files_and_finishes_a_promotion_cut_short(area):
    results, record, slot = _recorded_and_replicated(area, agentless=True)
    (record / "NOTES.md").write_text("a file the archive would not keep")
    with pytest.raises(ValueError, match=r"holds files a record does not \(NOTES.md"):
        replication.promote_replication(slot, "intel-x")
    (record / "NOTES.md").unlink()
    # cut short between removing the old record and renaming the new one into its place
    staged = record.with_name(record.name + replication.PROMOTING)
    replication.copy_run(slot, staged)
    archived = results / "archive" / "runs" / "intel-x" / "smoke" / REL
    replication.copy_run(record, archived)
    shutil.rmtree(record)
    got, moved = replication.promote_replication(slot, "intel-x")
    assert got == record and not staged.exists() and (record / AGENT).exists()
    assert replication.paired_replications(results / "smoke") == [(archived, moved)]
