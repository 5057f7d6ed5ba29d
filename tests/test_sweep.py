"""safer_lit.sweep: grids, idempotent jobs, failure records, local pool vs Dask LocalCluster.

The jobs are real: the smoke budget with one training epoch (``epochs=1``), so each
trains, checkpoints and evaluates natural / MC / MR for real in a few seconds.
"""

import hashlib
import json
import os
import signal
import sys
import types
from pathlib import Path

import pytest

from safer_lit import cli, evaluate, offpolicy, paper, plans, sweep
from safer_lit.budgets import get_budget
from safer_lit.sweep import Job

TINY = {"epochs": 1}
METHODS = ("cvpo-vanilla", "safer")
EVALUATIONS = 1 + 2 * len(evaluate.ADOPTED_FORMS)
"""Evaluation files of a job: natural, and MC and MR in each adopted form."""


def tiny(method, seed=0):
    return Job("ball-circle", method, seed, "smoke", TINY)


def snapshot(root: Path) -> dict[str, tuple[str, int]]:
    """Every file under ``root``: its hash and mtime (a rewrite with equal bytes still shows)."""
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def eval_csvs(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("eval/*.csv"))}


@pytest.fixture
def runs(tmp_path, monkeypatch):
    """``runs_dir("smoke")`` under ``tmp_path``; progress bars off."""
    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))   # no committed records
    monkeypatch.setenv("SAFER_LIT_QUIET", "1")
    return tmp_path / "runs" / "smoke"


@pytest.fixture(scope="module")
def local_results(tmp_path_factory):
    """The two tiny jobs run once on the local process pool (shared by the Dask tests)."""
    root = tmp_path_factory.mktemp("local")
    old = {k: os.environ.get(k) for k in ("SAFER_LIT_RUNS", "SAFER_LIT_QUIET")}
    os.environ.update(SAFER_LIT_RUNS=str(root), SAFER_LIT_QUIET="1")
    try:
        summary = sweep.run_sweep([tiny(m) for m in METHODS], workers=2)
    finally:
        for k, v in old.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    assert summary.count("done") == 2, summary.text()
    return root / "smoke"


# -- grids ------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, error, words", [
    ({"budget": "huge"}, ValueError, ["'huge'", "smoke", "paper"]),
    ({"budget": 3}, TypeError, ["3"]),
    ({"name": "table9"}, ValueError, ["'table9'", "table7"]),
    ({"methods": ["cvpo-bogus"]}, ValueError, ["'cvpo-bogus'", "safer"]),
    ({"methods": []}, ValueError, ["empty", "methods"]),
    ({"methods": "safer"}, TypeError, ["list"]),
    ({"tasks": ["moon-run"]}, ValueError, ["'moon-run'", "ball-circle"]),
    ({"seeds": []}, ValueError, ["empty", "seeds"]),
    ({"seeds": [0, -1]}, ValueError, ["-1"]),
    ({"seeds": ["0"]}, TypeError, ["'0'", "str"]),
    ({"seeds": [True]}, TypeError, ["True"]),
    ({"seeds": 3}, TypeError, ["3"]),
    ({"overrides": {"xi_tilde": 0.1}}, ValueError, ["xi_tilde", "xi_adv"]),
    ({"overrides": {"xi_adv": -1.0}}, ValueError, ["xi_adv", "-1"]),
    ({"overrides": [("epochs", 1)]}, TypeError, ["dict"]),
])
def test_bad_grids_are_rejected_before_any_job(runs, kwargs, error, words):
    args = {"name": "main", "budget": "smoke", **kwargs}
    with pytest.raises(error) as info:
        sweep.grid(args.pop("name"), args.pop("budget"), **args)
    for word in words:
        assert word in str(info.value), (word, str(info.value))
    assert not runs.exists() or not any(runs.iterdir())


def test_bad_jobs_and_executor_arguments(runs):
    with pytest.raises(ValueError, match="no jobs"):
        sweep.run_sweep([])
    with pytest.raises(TypeError, match="Job"):
        sweep.run_sweep([("ball-circle", "safer", 0, "smoke")])
    with pytest.raises(ValueError, match="unknown method 'sac'.*cvpo-vanilla"):
        Job("ball-circle", "sac", 0, "smoke")
    with pytest.raises(TypeError, match="seed must be an int"):
        Job("ball-circle", "safer", 1.0, "smoke")
    with pytest.raises(ValueError, match="workers"):
        sweep.run_sweep([tiny("safer")], workers=0)
    assert not any(runs.rglob("config.json"))


def test_cli_rejects_bad_grids(runs, capsys):
    assert cli.main(["sweep", "--budget", "smoke", "--methods", "cvpo-bogus", "--plan"]) == 2
    err = capsys.readouterr().err
    assert "'cvpo-bogus'" in err and "cvpo-vanilla" in err
    assert cli.main(["sweep", "--budget", "smoke", "--seeds", "-3"]) == 2
    assert "-3" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["sweep", "--budget", "smoke", "--seeds", "zero"])
    assert not any(runs.rglob("config.json"))


def test_grids_as_data(runs):
    small = get_budget("small")
    main = sweep.grid("main", "small")
    assert [(j.task, j.method, j.seed) for j in main] == [
        (t, m, s) for t in small.train_tasks for m in small.train_methods for s in small.train_seeds]
    assert all(not j.overrides for j in main)
    # Table 7 under the literal Eq. (65) (beta_tilde_schedule "dual"): xi-tilde from the paper's
    # table; Table 4's own value is the plain run of that schedule.
    dual = {"mstep.beta_tilde_schedule": "dual"}
    t7 = sweep.grid("table7", "small", tasks=["ball-circle", "car-circle"], seeds=[0],
                    overrides=dual)
    t7_paper = paper.table7()
    for task in ("ball-circle", "car-circle"):
        xis = sorted(set(t7_paper[t7_paper.task == task].xi_adv))
        got = sorted(dict(j.overrides).get("mstep.xi_adv",
                                           offpolicy.make_config("safer", task).mstep.xi_adv)
                     for j in t7 if j.task == task)
        assert got == xis
    assert all(dict(j.overrides)["mstep.beta_tilde_schedule"] == "dual" for j in t7)
    plain = [j for j in t7 if dict(j.overrides) == dual]
    assert [(j.task, j.label) for j in plain] == [("ball-circle", "safer+mstep.beta_tilde_schedule=dual")]
    job = next(j for j in t7 if dict(j.overrides).get("mstep.xi_adv") == 0.03)
    assert job.label == "safer+mstep.beta_tilde_schedule=dual+mstep.xi_adv=0.03"
    assert job.config().mstep.xi_adv == 0.03
    assert sweep.job_dir(job, runs) == runs / "ball-circle" / job.label / "seed0"
    # an override label: a bare name of one nested field is its path, the same job and folder
    job = Job("ball-circle", "safer", 0, "small", {"mstep.xi_adv": 0.03})
    assert job.label == "safer+mstep.xi_adv=0.03"
    assert sweep.job_dir(job, runs) == runs / "ball-circle" / "safer+mstep.xi_adv=0.03" / "seed0"
    assert Job("ball-circle", "safer", 0, "small", {"xi_adv": 0.03}) == job
    # No overrides: notebook 05's directory, offpolicy.run_path.
    for j in main[:3]:
        assert sweep.job_dir(j, runs) == offpolicy.run_path(j.config(), runs)
    # Table 3: SAFER and its ablations; a duplicate job collapses into one.
    t3 = sweep.grid("table3", "small", seeds=[0])
    assert {j.method for j in t3} == set(paper.table8().method)
    assert len(sweep.validate([main[0], main[0], Job(**main[0].to_dict())])) == 1


def test_table7_grid_at_a_fixed_beta_tilde_sweeps_it():
    """At the adopted defaults (beta-tilde fixed) xi-tilde enters no gradient: Table 7's jobs are
    SAFER at each beta-tilde of TABLE7_BETA_TILDE, the adopted 0.64 being the plain SAFER job."""
    assert sweep.TABLE7_BETA_TILDE == (0.16, 0.32, 0.64, 1.28, 2.56)
    cfg = offpolicy.make_config("safer", "ball-circle", 0, get_budget("small"))
    assert (cfg.mstep.beta_tilde_schedule, cfg.mstep.beta_tilde_value) == ("fixed", 0.64)
    t7 = sweep.grid("table7", "small")
    small = get_budget("small")
    expected = [Job(task, "safer", seed, "small",
                    {} if v == 0.64 else {"mstep.beta_tilde_value": v})
                for task in small.train_tasks for seed in small.train_seeds
                for v in sweep.TABLE7_BETA_TILDE]
    assert t7 == expected and len(t7) == 15
    assert [j.label for j in t7[:5]] == [
        "safer+mstep.beta_tilde_value=0.16", "safer+mstep.beta_tilde_value=0.32", "safer",
        "safer+mstep.beta_tilde_value=1.28", "safer+mstep.beta_tilde_value=2.56"]
    assert [j.config().mstep.beta_tilde_value for j in t7[:5]] == list(sweep.TABLE7_BETA_TILDE)
    assert {j.config().mstep.xi_adv for j in t7} == {cfg.mstep.xi_adv}       # not varied
    # the 0.64 column is grid main's SAFER job, the same record
    main = sweep.grid("main", "small", methods=["safer"])
    assert [j for j in t7 if not j.overrides] == main
    # smoke trains a small Table 7: five jobs, one seed
    assert len(sweep.grid("table7", "smoke")) == len(sweep.TABLE7_BETA_TILDE)
    # an override for every job that is not the knob stays beside it
    t7 = sweep.grid("table7", "small", seeds=[0], overrides={"epochs": 3})
    assert [dict(j.overrides) for j in t7] == [
        {"epochs": 3, **({} if v == 0.64 else {"mstep.beta_tilde_value": v})}
        for v in sweep.TABLE7_BETA_TILDE]


def test_table7_grid_jobs_are_the_cli_set_jobs(runs, capsys):
    """A beta-tilde job of grid table7 is exactly the job `safer-lit sweep --grid main --methods
    safer --set mstep.beta_tilde_value=V` builds (same label, run folder and config), so runs
    started from the command line before the grid existed are its runs."""
    from safer_lit.notebooks import parse_parameter

    t7 = sweep.grid("table7", "small", tasks=["ball-circle"], seeds=[1])
    for v in sweep.TABLE7_BETA_TILDE:
        if v == 0.64:
            continue
        text = f"mstep.beta_tilde_value={v:g}"
        # what cli._cmd_sweep builds from these arguments
        (cli_job,) = sweep.grid("main", "small", tasks=["ball-circle"], methods=["safer"],
                                seeds=[1], overrides=dict([parse_parameter(text)]))
        (grid_job,) = [j for j in t7 if dict(j.overrides).get("mstep.beta_tilde_value") == v]
        assert grid_job == cli_job == Job("ball-circle", "safer", 1, "small",
                                          {"mstep.beta_tilde_value": v})
        assert grid_job.label == cli_job.label == f"safer+{text}"
        assert sweep.job_dir(grid_job, runs) == sweep.job_dir(cli_job, runs) \
            == runs / "ball-circle" / f"safer+{text}" / "seed1"
        assert grid_job.config() == cli_job.config()
        assert cli.main(["sweep", "--budget", "small", "--grid", "main", "--tasks", "ball-circle",
                         "--methods", "safer", "--seeds", "1", "--set", text, "--plan"]) == 0
        assert f"safer+{text} " in capsys.readouterr().out
    assert cli.main(["sweep", "--budget", "small", "--grid", "table7", "--plan"]) == 0
    out = capsys.readouterr().out
    assert "15 jobs at budget small" in out
    assert all(f"safer+mstep.beta_tilde_value={v:g} " in out for v in (0.16, 0.32, 1.28, 2.56))


def test_table7_grid_rejects_a_set_knob_and_an_unknown_schedule():
    with pytest.raises(ValueError, match=r"sets mstep\.beta_tilde_value itself.*--set "
                                         r"mstep\.beta_tilde_value=VALUE"):
        sweep.grid("table7", "small", overrides={"beta_tilde_value": 1.0})
    with pytest.raises(ValueError, match=r"sets mstep\.xi_adv itself"):
        sweep.grid("table7", "small", overrides={"mstep.beta_tilde_schedule": "dual",
                                                 "xi_adv": 0.03})
    with pytest.raises(ValueError, match=r"beta_tilde_schedule in \['fixed', 'dual'\].*'step'"):
        sweep.grid("table7", "small", overrides={"mstep.beta_tilde_schedule": "step"})
    with pytest.raises(ValueError, match=r"ppol/seed0 has no such field"):
        sweep.grid("table7", "small", methods=["ppol"])
    # an off-policy method without Eq. (8)'s KL would get five copies of one job
    for method in ("cvpo-vanilla", "safer-without-kl"):
        with pytest.raises(ValueError, match=rf"which '{method}' does not have.*--methods safer"):
            sweep.grid("table7", "small", methods=[method])


def test_every_method_maps_to_its_learner_statically():
    from safer_lit import learners, onpolicy

    assert sweep.LEARNERS is learners.LEARNERS
    assert {m for m, mod in learners.LEARNERS.items() if mod is offpolicy} == set(offpolicy.METHODS)
    assert {m for m, mod in learners.LEARNERS.items() if mod is onpolicy} == set(onpolicy.METHODS)
    assert Job("ball-circle", "ppol", 0, "smoke").module is onpolicy
    assert learners.config_class("safer") is offpolicy.OffPolicyConfig
    with pytest.raises(ValueError, match=r"unknown method 'ppo'.*'ppol'"):
        learners.learner("ppo")
    job = Job("ball-circle", "safer", 0, "smoke")
    assert job.budget_spec is get_budget("smoke")                 # resolved once, with the job


def test_plan(runs, capsys):
    b = get_budget("paper")
    assert cli.main(["sweep", "--budget", "paper", "--plan", "--workers", "4"]) == 0
    out = capsys.readouterr().out
    n = len(b.train_tasks) * len(b.train_methods) * len(b.train_seeds)
    assert f"{n} jobs at budget paper: 0 finished, {n} to run" in out
    assert "CPU-hours" in out and "on 4 worker(s)" in out
    assert not any(runs.parent.rglob("config.json"))          # nothing ran
    # The rate's basis: measured at the same config, scaled by updates_per_step, or default.
    job = Job("ball-circle", "safer", 0, "smoke")
    cfg = job.config().to_dict()
    same = {"method": "safer", "task": "ball-circle", "config": cfg, "steps_per_s": 100.0}
    slower = {**same, "config": {**cfg, "updates_per_step": cfg["updates_per_step"] / 2}}
    row, = plans.plan([job], speeds=[same])
    steps = 2 * 1 * 200                                         # smoke: 2 epochs x 1 episode x H
    assert row["env_steps"] == steps and row["basis"].startswith("measured")
    assert row["train_h_per_job"] == pytest.approx(steps / 100.0 / 3600)
    assert row["cpu_hours"] == pytest.approx(row["train_h_per_job"] + row["eval_h_per_job"])
    row, = plans.plan([job], speeds=[slower])
    assert row["steps_per_s"] == pytest.approx(50.0) and row["basis"].startswith("scaled")
    row, = plans.plan([job], speeds=[])
    assert row["basis"].startswith("default")
    # on-policy: epochs x steps_per_epoch
    row, = plans.plan([Job("ball-circle", "ppol", 0, "smoke")], speeds=[])
    cfg = Job("ball-circle", "ppol", 0, "smoke").config()
    assert row["env_steps"] == cfg.epochs * cfg.steps_per_epoch
    # no updates_per_step to scale by: the method's runs at other settings give the rate
    other = {"method": "ppol", "task": "ball-circle", "steps_per_s": 2000.0,
             "config": {**cfg.to_dict(), "attack": {**cfg.to_dict()["attack"],
                                                    "steps": cfg.attack.steps + 5}}}
    row, = plans.plan([Job("ball-circle", "ppol", 0, "smoke")], speeds=[other])
    assert row["steps_per_s"] == pytest.approx(2000.0)
    assert row["basis"].startswith("measured at other settings")
    # measured on another task only: plus the simulator's extra seconds per step there,
    # from another method of the same learner run on both tasks (medians: a slow outlier at 10)
    sa = Job("drone-run", "sa-ppol", 0, "smoke")
    sa_ball = {"method": "sa-ppol", "task": "ball-circle", "steps_per_s": 2000.0,
               "config": Job("ball-circle", "sa-ppol", 0, "smoke").config().to_dict()}
    ppol = [{"method": "ppol", "task": t, "steps_per_s": r,
             "config": Job(t, "ppol", 0, "smoke").config().to_dict()}
            for t, r in (("ball-circle", 4000.0), ("ball-circle", 4000.0), ("ball-circle", 10.0),
                         ("drone-run", 1000.0))]
    row, = plans.plan([sa], speeds=[sa_ball, *ppol])
    assert row["steps_per_s"] == pytest.approx(1 / (1 / 2000 + 1 / 1000 - 1 / 4000))
    assert row["basis"] == "measured on ball-circle, +0.75 ms/step (ppol on drone-run - on ball-circle)"
    row, = plans.plan([sa], speeds=[sa_ball])
    assert row["steps_per_s"] == pytest.approx(2000.0) and row["basis"] == "measured on ball-circle"


# -- running ----------------------------------------------------------------------

def test_idempotent_and_failures_recorded(runs, capsys):
    good = [tiny(m) for m in METHODS]
    bad = tiny("cvpo-vanilla", seed=1)
    bad_dir = sweep.job_dir(bad, runs)
    bad_dir.mkdir(parents=True)        # a stale run with another config: train() refuses it
    (bad_dir / "config.json").write_text(json.dumps({"method": "cvpo-vanilla", "epochs": 99}))

    summary = sweep.run_sweep(good + [bad], workers=2, summary_path=runs / "summary.json")
    assert (summary.count("done"), summary.count("failed")) == (2, 1), summary.text()
    for job in good:
        path = sweep.job_dir(job, runs)
        assert (path / "done.json").exists() and not (path / sweep.FAILED).exists()
        assert all(p.exists() for p in sweep.eval_files(job, path))   # evaluate_cached's names
        assert sweep.is_finished(job, path)
    record = json.loads((bad_dir / sweep.FAILED).read_text())
    assert record["job"] == bad.to_dict() and "ConfigMismatch" in record["error"]
    assert "Traceback" in record["traceback"] and "epochs" in record["traceback"]
    written = json.loads((runs / "summary.json").read_text())
    assert (written["done"], written["failed"], written["jobs"]) == (2, 1, 3)

    # Second run (the CLI): finished jobs skipped with their files untouched; exit status 1.
    before = snapshot(runs / "ball-circle")
    argv = ["sweep", "--budget", "smoke", "--methods", *METHODS, "--seeds", "0", "1",
            "--set", "epochs=1", "--workers", "2"]
    assert cli.main(argv) == 1
    out = capsys.readouterr().out
    assert "4 jobs: 1 done, 2 skipped (already finished), 1 failed" in out
    assert "FAILED smoke/ball-circle/cvpo-vanilla+epochs=1/seed1: ConfigMismatch" in out
    after = snapshot(runs / "ball-circle")
    for name, value in before.items():
        if "seed0" in name:
            assert after[name] == value, name
    again = sweep.run_sweep(good, workers=2)                    # nothing left: no worker starts
    assert [r.status for r in again.results] == ["skipped", "skipped"] and not again.failed
    assert snapshot(runs / "ball-circle") == after


def test_a_job_writes_every_adopted_form_and_a_run_evaluated_before_gets_the_rest(
        runs, smoke_run):
    """The smoke sweep job writes natural and MC/MR in each form of ``evaluate.ADOPTED_FORMS``.
    A live run evaluated before the adoption (gradient MC/MR only) is not finished: its job
    evaluates only the missing forms. A committed record like it is finished and reads as
    gradient only."""
    import shutil

    from safer_lit import report

    src, job = smoke_run
    names = sorted(p.name for p in (src / "eval").iterdir())
    assert names == sorted(["natural_eps0.05_n1_k5_srun.csv"] + [
        f"{evaluate.setting_label(a, f)}_eps0.05_n1_k5_srun.csv" for a in ("mc", "mr")
        for f in evaluate.ADOPTED_FORMS])
    live = sweep.job_dir(job, runs)
    shutil.copytree(src, live)
    # a run evaluated before the adoption: gradient MC/MR files (made here if the adopted set
    # lacks the form), none of the adopted forms' others
    evaluate.evaluate_settings(offpolicy.load_agent(live), live, "smoke",
                               forms=(evaluate.LEGACY_FORM,))
    legacy = set(sweep.eval_files(job, live, evaluate.LEGACY_FORM))
    full = {p: p.read_bytes() for p in sweep.eval_files(job, live)}
    for p in set(full) - legacy:
        p.unlink()
    kept = snapshot(live)
    assert not sweep.is_finished(job, live) and sweep.is_finished(job, live, "gradient")
    assert sweep.finished_dir(job, runs) is None
    summary = sweep.run_sweep([job], workers=1)
    assert summary.count("done") == 1, summary.text()
    assert {p: p.read_bytes() for p in full} == full                # the same numbers, bitwise
    after = snapshot(live)
    assert {k: after[k] for k in kept} == kept                      # nothing else rewritten
    # the same run as a record from before the adoption: finished, read as gradient only
    assert report.sync_runs("smoke", runs.parent, runs.parent.parent / "results") > 0
    shutil.rmtree(live)
    record = sweep.recorded_dir(job, runs)
    for p in set(sweep.eval_files(job, record)) - set(sweep.eval_files(job, record, "gradient")):
        p.unlink()
    assert sweep.finished_dir(job, runs) == record
    evals = sweep.collect([job])["evaluations"]
    assert set(evals.attack) == {"natural", "mc", "mr"} and set(evals.form.dropna()) == {"gradient"}
    assert set(evals.forms.dropna()) == {"gradient:5"}


def test_interrupted_job_resumes(runs):
    job = Job("ball-circle", "cvpo-vanilla", 0, "smoke")         # 2 epochs at smoke
    path = sweep.job_dir(job, runs)
    assert offpolicy.train(job.config(), path, stop_after=1) is None   # killed after epoch 1
    first = (path / "progress.csv").read_text().splitlines()[:2]
    summary = sweep.run_sweep([job], workers=1)
    assert summary.count("done") == 1, summary.text()
    lines = (path / "progress.csv").read_text().splitlines()
    assert len(lines) == 3 and lines[:2] == first                # resumed, not restarted


def test_local_worker_killed_mid_sweep_fails_its_jobs_and_keeps_finished_ones(runs):
    import multiprocessing

    jobs = [tiny("cvpo-vanilla", s) for s in (0, 1, 2)]
    kept: dict[str, dict] = {}

    def kill_a_worker_once(result):
        if not kept:
            kept[result.job.name] = snapshot(Path(result.path))
            pool = [c for c in multiprocessing.active_children() if c.pid not in others]
            os.kill(pool[0].pid, signal.SIGKILL)

    others = {c.pid for c in multiprocessing.active_children()}   # not the pool's
    summary = sweep.run_sweep(jobs, workers=2, on_result=kill_a_worker_once)
    (name, files), = kept.items()
    finished = next(j for j in jobs if j.name == name)
    for r in summary.failed:                    # the jobs the broken pool took down
        record = json.loads((Path(r.path) / sweep.FAILED).read_text())
        assert "worker" in record["traceback"] and "BrokenProcessPool" in record["error"]
    # The re-run resumes them (a job the surviving worker still finished is skipped);
    # every failed.json goes.
    rerun = sweep.run_sweep(jobs, workers=1)
    assert rerun.count("failed") == 0
    assert {r.job for r in rerun.results if r.status == "done"} <= {r.job for r in summary.failed}
    assert snapshot(sweep.job_dir(finished, runs)) == files
    assert not any(runs.rglob(sweep.FAILED))
    assert all(sweep.is_finished(j, sweep.job_dir(j, runs)) for j in jobs)


# -- Dask --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def dask_client():
    distributed = pytest.importorskip("dask.distributed")
    old = os.environ.get("SAFER_LIT_QUIET")
    os.environ["SAFER_LIT_QUIET"] = "1"                          # inherited by the workers
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None)
    client = distributed.Client(cluster)
    try:
        yield client
    finally:
        client.close()
        cluster.close()
        os.environ.pop("SAFER_LIT_QUIET", None) if old is None else os.environ.update(
            SAFER_LIT_QUIET=old)


def test_dask_local_cluster_matches_local_pool(runs, local_results, dask_client):
    summary = sweep.run_sweep([tiny(m) for m in METHODS], client=dask_client)
    assert summary.count("done") == 2, summary.text()
    ours, theirs = eval_csvs(runs), eval_csvs(local_results)
    assert len(ours) == len(METHODS) * EVALUATIONS and ours == theirs
    for m in METHODS:
        rel = Path("ball-circle") / f"{m}+epochs=1" / "seed0" / "progress.csv"
        assert (runs / rel).read_text().count("\n") == (local_results / rel).read_text().count("\n")


def test_dask_worker_killed_mid_sweep_keeps_finished_results(runs, local_results, dask_client):
    jobs = [tiny(m, s) for m in METHODS for s in (0, 1)]
    kept: dict[str, dict] = {}

    def kill_a_worker_once(result):
        if kept:
            return
        kept[result.job.name] = snapshot(Path(result.path))
        pids = dask_client.run(os.getpid)
        os.kill(next(iter(pids.values())), signal.SIGKILL)

    summary = sweep.run_sweep(jobs, client=dask_client, on_result=kill_a_worker_once)
    assert kept, "no job finished"
    (name, files), = kept.items()
    job = next(j for j in jobs if j.name == name)
    assert snapshot(sweep.job_dir(job, runs)) == files            # the finished run is intact
    # The nanny restarts the worker and the scheduler resubmits its job; whatever did not
    # finish is finished by a re-run, which leaves the finished runs alone.
    rerun = sweep.run_sweep(jobs, client=dask_client)
    assert rerun.count("failed") == 0, rerun.text()
    assert rerun.count("done") == summary.count("failed")
    assert all(sweep.is_finished(j, sweep.job_dir(j, runs)) for j in jobs)
    assert snapshot(sweep.job_dir(job, runs)) == files
    ours, theirs = eval_csvs(runs), eval_csvs(local_results)
    assert {k: ours[k] for k in theirs} == theirs                  # seed 0: the local pool's numbers


def test_committed_record_is_used_when_the_live_run_is_missing(runs, monkeypatch):
    """A finished job mirrored into results/<budget>/runs (CSV/JSON only, as committed) is
    skipped and collected from there; a changed config or SAFER_LIT_RECORDED=0 re-runs it."""
    import shutil

    from safer_lit import report

    job = tiny("cvpo-vanilla")
    assert sweep.run_sweep([job], workers=1).count("done") == 1
    live = sweep.job_dir(job, runs)
    before = sweep.collect([job])
    record_root = runs.parent.parent / "results"
    assert report.sync_runs("smoke", runs.parent, record_root) > 0
    shutil.rmtree(live)                                  # a fresh clone: no runs/, no checkpoint
    record = sweep.recorded_dir(job, runs)
    assert sweep.finished_dir(job, runs) == record and not (record / "checkpoint.pt").exists()
    summary = sweep.run_sweep([job], workers=1)
    assert summary.count("skipped") == 1 and not live.exists()
    row, = plans.plan([job], speeds=[])                  # and the plan counts it as finished
    assert (row["jobs"], row["to_run"], row["cpu_hours"]) == (1, 0, 0)
    after = sweep.collect([job])
    assert after["evaluations"].equals(before["evaluations"])
    assert after["progress"].equals(before["progress"])
    assert after["runs"].path.iloc[0] == str(record)
    # a different config (here: another epoch count) does not match the record
    assert sweep.finished_dir(Job("ball-circle", "cvpo-vanilla", 0, "smoke", {"epochs": 2}),
                              runs) is None
    # a record written before a field existed (the key is absent) reads it as its default ...
    config_file = record / "config.json"
    recorded = json.loads(config_file.read_text())
    assert recorded.pop("actor_trunk") == "shared"
    config_file.write_text(json.dumps(recorded))
    assert sweep.finished_dir(job, runs) == record
    # ... but a present key that differs still does not match
    config_file.write_text(json.dumps({**recorded, "multiplier_caps": "none"}))
    assert sweep.finished_dir(job, runs) is None
    config_file.write_text(json.dumps(recorded))
    monkeypatch.setenv("SAFER_LIT_RECORDED", "0")
    assert sweep.finished_dir(job, runs) is None
    with pytest.raises(ValueError, match="not finished"):
        sweep.collect([job])


OLD_SET = ("anchor=update", "mstep.beta_tilde_schedule=dual", "mstep.loss_impl=terms",
           "fused_adam=false", "attack.start=10", "attack.ramp=40")
"""``--set`` of the values every committed off-policy record ran with before issues 20 and 24
(the four changed defaults and the ``small`` budget's old eps ramp)."""


@pytest.mark.parametrize("method", ["cvpo-vanilla", "safer"])
def test_committed_records_are_their_old_values_not_the_new_defaults(method, tmp_path,
                                                                     monkeypatch):
    """The ``small`` records trained before today's defaults (committed, now archived in
    ``results/archive/runs/before-adoption``, put back in a records folder here): a sweep of the
    default config does not take them (their config differs on exactly the six changed
    fields) and would re-run them; the sweep that sets their old values finds them finished
    (``--set anchor=update ...``), so nothing committed is re-trained or rewritten."""
    import shutil

    from safer_lit import configs
    from safer_lit.notebooks import parse_parameter
    from safer_lit.paths import repo_root, results_dir

    archived = (repo_root() / "results" / "archive" / "runs" / "before-adoption" / "small"
                / "ball-circle" / method / "seed0")
    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))      # no live runs
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    monkeypatch.delenv("SAFER_LIT_RECORDED", raising=False)
    root = tmp_path / "runs" / "small"
    record = results_dir("small") / "runs" / "ball-circle" / method / "seed0"
    shutil.copytree(archived, record)
    assert (record / "done.json").exists(), record
    kept = snapshot(record)
    new, = sweep.grid("main", "small", methods=[method], seeds=[0])
    assert sweep.recorded_dir(new, root) == record and sweep.finished_dir(new, root) is None
    have = configs._flat_dict(json.loads(json.dumps(configs.normalize(
        offpolicy.OffPolicyConfig, json.loads((record / "config.json").read_text())))))
    want = configs._flat_dict(json.loads(json.dumps(new.config().to_dict())))
    assert sorted(k for k in want if have[k] != want[k]) == \
        ["anchor", "attack.ramp", "attack.start", "fused_adam", "mstep.beta_tilde_schedule",
         "mstep.loss_impl"]
    old, = sweep.grid("main", "small", methods=[method], seeds=[0],
                      overrides=dict(parse_parameter(p) for p in OLD_SET))
    assert old.label == method + ("+anchor=update+attack.ramp=40+attack.start=10"
                                  "+fused_adam=False+mstep.beta_tilde_schedule=dual"
                                  "+mstep.loss_impl=terms")
    assert sweep.recorded_dir(old, root) == record and sweep.finished_dir(old, root) == record
    assert [r["to_run"] for r in plans.plan([new, old], speeds=[])] == [1, 0]
    assert sweep.run_sweep([old], workers=1).count("skipped") == 1
    assert snapshot(record) == kept
    assert not any(p.is_file() for p in (tmp_path / "runs").rglob("*"))     # nothing trained


_ORPHAN_PARENT = r"""
import multiprocessing, os, sys, time
from concurrent.futures import ProcessPoolExecutor
from safer_lit import sweep
if __name__ == "__main__":
    ctx = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(1, mp_context=ctx, initializer=sweep._init_worker,
                               initargs=(os.getpid(),))
    pool.submit(time.sleep, 120)
    while not pool._processes:
        time.sleep(0.05)
    print(next(iter(pool._processes)), flush=True)
    time.sleep(120)
"""


def test_local_workers_exit_when_the_sweep_is_killed(tmp_path):
    """A sweep killed with SIGKILL leaves no worker training on (the pool cannot clean up)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    parent = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    worker = int(parent.stdout.readline())
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()

    def alive(pid):
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().split()[2] != "Z"
        except FileNotFoundError:
            return False

    for _ in range(300):                       # a liveness wait, not a speed check
        if not alive(worker):
            break
        time.sleep(0.1)
    else:
        os.kill(worker, signal.SIGKILL)
        pytest.fail(f"worker {worker} outlived its killed sweep")
