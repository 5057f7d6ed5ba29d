"""Shipped agents (issue 22): agent.pt written by training, checked on load, found by name,
re-evaluated to the committed evaluation rows bit for bit; and the machine each record names
(issue 25 item 1).

The run is real: the smoke budget's CVPO-vanilla on Ball-Circle, trained and evaluated by the
sweep's own job (``conftest.smoke_run``).
"""

import json
import shutil
import subprocess
from pathlib import Path

import pytest
import torch

from safer_lit import cli, evaluate, machine, offpolicy, onpolicy, report, sweep, training, zoo
from safer_lit.budgets import get_budget
from safer_lit.envs import TASK_NAMES
from safer_lit.networks import QEnsemble
from safer_lit.training import AGENT, Agent, AgentFileError

EVALUATIONS = 1 + 2 * len(evaluate.ADOPTED_FORMS)
"""Evaluation files of a sweep job: natural, and MC and MR in each adopted form."""


@pytest.fixture
def shipped(smoke_run, tmp_path, monkeypatch):
    """The smoke run mirrored by ``report.sync_runs`` into a fresh ``results/`` (a committed
    record with its agent.pt): ``(record dir, job)``."""
    live, job = smoke_run
    runs = tmp_path / "runs" / "smoke"
    shutil.copytree(live, runs / live.relative_to(live.parents[2]))
    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    monkeypatch.setenv("SAFER_LIT_QUIET", "1")
    # config, progress, done.json, agent.pt and the evaluations
    assert report.sync_runs("smoke", tmp_path / "runs", tmp_path / "results") == 4 + EVALUATIONS
    record = tmp_path / "results" / "smoke" / "runs" / "ball-circle" / "cvpo-vanilla" / "seed0"
    assert not (record / "checkpoint.pt").exists()
    return record, job


# -- agent.pt ------------------------------------------------------------------------

def test_training_writes_agent_pt_with_its_sha256_and_machine(smoke_run):
    live, job = smoke_run
    done = json.loads((live / "done.json").read_text())
    assert done["agent_sha256"] == training.file_sha256(live / AGENT)
    blob = torch.load(live / AGENT, weights_only=True)
    assert (blob["task"], blob["method"], blob["seed"]) == ("ball-circle", "cvpo-vanilla", 0)
    assert (blob["obs_dim"], blob["act_dim"]) == (8, 2)
    assert blob["actor_hidden_sizes"] == blob["q_hidden_sizes"] == [32, 32]
    assert json.loads(blob["config"]) == json.loads((live / "config.json").read_text())
    assert json.loads(blob["machine"]) == done["machine"]
    # weights only, float32, and equal to the final checkpoint's
    state = torch.load(live / "checkpoint.pt", weights_only=True)["state"]
    assert set(blob) == {"format", "task", "method", "seed", "obs_dim", "act_dim",
                         "actor_hidden_sizes", "q_hidden_sizes", "config", "machine", "actor",
                         "q_r", "q_c"}
    for net in ("actor", "q_r", "q_c"):
        assert blob[net].keys() == state[net].keys()
        for k, v in blob[net].items():
            assert v.dtype == torch.float32 and torch.equal(v, state[net][k]), (net, k)


def test_done_json_names_the_machine(smoke_run):
    live, _ = smoke_run
    m = json.loads((live / "done.json").read_text())["machine"]
    assert m["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert m["torch"] == torch.__version__
    for key in ("cpu", "blas", "torch_blas", "numpy", "pybullet", "pinned", "tag"):
        assert key in m, key
    assert any(b.get("user_api") == "blas" and "architecture" in b for b in m["blas"])
    assert m["tag"] == machine.machine_tag({k: v for k, v in m.items() if k != "tag"})
    assert machine.same_kernels(m, machine.machine_info()) is True


def test_the_machine_names_the_blas_a_run_computes_with():
    """numpy's and scipy's BLAS, not every copy loaded: SCS (cvxpy's) brings an OpenBLAS of its
    own that names this CPU's core type differently (Zen, not Haswell), and a run trained after
    a test imported cvxpy must still name the same kernels as one trained before."""
    import cvxpy  # noqa: F401
    import scs  # noqa: F401
    from threadpoolctl import threadpool_info

    loaded = [lib["filepath"] for lib in threadpool_info() if lib["user_api"] == "blas"]
    kept = [lib["filepath"] for lib in machine.run_libraries() if lib["user_api"] == "blas"]
    assert any("scs" in Path(f).parent.name for f in loaded), loaded
    assert kept and set(kept) < set(loaded)
    assert all(Path(f).parent.name.split(".")[0] in ("numpy", "scipy") for f in kept), kept


@pytest.mark.parametrize("cpu, capability, tag", [
    ("AMD EPYC 7B13", "AVX2", "amd-epyc-avx2"),
    ("AMD EPYC", "AVX2", "amd-epyc-avx2"),
    ("Intel(R) Xeon(R) Platinum 8375C CPU @ 2.90GHz", "AVX512", "intel-xeon-avx512"),
    ("Intel(R) Core(TM) i7-10700 CPU @ 2.90GHz", "AVX2", "intel-core-avx2"),
    ("AMD Ryzen 9 5950X 16-Core Processor", "AVX2", "amd-ryzen-avx2"),
])
def test_machine_tag(cpu, capability, tag):
    assert machine.machine_tag({"cpu": cpu, "cpu_capability": capability}) == tag
    assert machine.cpu_model(f"processor\t: 0\nmodel name\t: {cpu}\nflags\t: x\n") == cpu


def test_machine_tag_and_kernels_of_a_record_without_machine():
    assert machine.machine_tag(None) == machine.machine_tag({}) == machine.UNKNOWN_TAG
    assert machine.same_kernels(None, machine.machine_info()) is None
    here = machine.machine_info()
    # another capability than this machine's, whichever that is (AVX2 or AVX512)
    other = {**here, "cpu_capability": "AVX2" if here["cpu_capability"] != "AVX2" else "AVX512"}
    assert machine.same_kernels(here, other) is False


def _fresh_agent(method, task, budget="small"):
    """An untrained agent with the networks of ``method`` at ``budget`` (no env, no replay)."""
    module = sweep.LEARNERS[method]
    config = module.make_config(method, task, 0, get_budget(budget))
    spec = offpolicy.get_task(task)
    q_hidden = getattr(config, "q_hidden_sizes", config.hidden_sizes)
    return Agent(module._make_actor(config), QEnsemble(spec.obs_dim, spec.act_dim, q_hidden, 2),
                 QEnsemble(spec.obs_dim, spec.act_dim, q_hidden, 1), config)


@pytest.mark.parametrize("method", ["cvpo-vanilla", "ppol"])
@pytest.mark.parametrize("task", ["ball-circle", "car-circle"])
def test_small_budget_agent_is_under_400_kb(method, task, tmp_path):
    agent = _fresh_agent(method, task)
    assert agent.config.hidden_sizes == (128, 128)
    training.save_agent(agent, tmp_path / AGENT, machine.machine_info())
    size = (tmp_path / AGENT).stat().st_size
    print(f"{method} {task} small agent.pt: {size} bytes")
    assert size < 400 * 1024


def test_a_truncated_or_altered_agent_is_refused_naming_the_file(shipped, tmp_path):
    record, _ = shipped
    original = (record / AGENT).read_bytes()
    (record / AGENT).write_bytes(original[: len(original) // 2])           # truncated
    with pytest.raises(AgentFileError, match=str(record / AGENT)) as err:
        zoo.load_run(record)
    assert "sha256" in str(err.value)
    altered = bytearray(original)
    altered[len(altered) // 2] ^= 0x01                                     # one bit flipped
    (record / AGENT).write_bytes(bytes(altered))
    with pytest.raises(AgentFileError, match=str(record / AGENT)):
        zoo.load("ball-circle", "cvpo-vanilla", 0, "smoke")
    (record / AGENT).write_bytes(original)
    zoo.load_run(record)                                                   # restored: loads
    done = json.loads((record / "done.json").read_text())
    (record / "done.json").write_text(json.dumps({**done, "agent_sha256": "0" * 64}))
    with pytest.raises(AgentFileError, match="agent.pt"):
        zoo.load_run(record)
    (record / "done.json").write_text(json.dumps({k: v for k, v in done.items()
                                                  if k != "agent_sha256"}))
    with pytest.raises(AgentFileError, match="records no agent_sha256"):
        zoo.load_run(record)


# -- the zoo ---------------------------------------------------------------------------

def test_reloaded_agent_reproduces_the_recorded_evaluation_rows_bitwise(shipped):
    """Train and evaluate through the sweep (the agent in memory), mirror, reload from
    agent.pt alone, evaluate again: every committed evaluation CSV comes back byte for byte."""
    record, job = shipped
    agent = zoo.load("ball-circle", "cvpo-vanilla", 0, "smoke")
    assert agent.config == job.config()
    b = job.budget_spec
    files = sweep.eval_files(job, record)
    assert len(files) == EVALUATIONS
    for path in files:
        f = evaluate.parse_eval_file_name(path.name)
        frame = evaluate.evaluate(agent, attack=f["attack"], attack_form=f["form"],
                                  episodes=b.eval_episodes, attack_steps=f["attack_steps"],
                                  n_envs=b.eval_envs)
        assert frame.to_csv(index=False).encode() == path.read_bytes(), path.name


def test_reloaded_agent_evaluates_as_the_trained_one_in_lockstep(shipped, smoke_run):
    """More episodes than the record, in lockstep batches: the agent loaded from agent.pt and
    the one loaded from the live run's checkpoint give the same frame."""
    record, _ = shipped
    live, _ = smoke_run
    from_file = zoo.load_run(record)
    _, state, _ = training.read_run(live)              # the final checkpoint's networks
    reference = _fresh_agent("cvpo-vanilla", "ball-circle", "smoke")
    for net in ("actor", "q_r", "q_c"):
        getattr(reference, net).load_state_dict(state[net])
    for attack in ("mc", "random"):
        a = evaluate.evaluate(from_file, attack=attack, episodes=3, attack_steps=3, n_envs=2)
        b = evaluate.evaluate(reference, attack=attack, episodes=3, attack_steps=3, n_envs=2)
        assert a.equals(b), attack


def test_zoo_finds_labels_with_overrides_under_either_spelling(tmp_path, monkeypatch):
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    for folder in ("safer+xi_adv=0.03", "safer"):
        run = tmp_path / "results" / "small" / "runs" / "ball-circle" / folder / "seed1"
        run.mkdir(parents=True)
        (run / "done.json").write_text("{}")
    for label in ("safer+mstep.xi_adv=0.03", "safer+xi_adv=0.03"):
        assert zoo.record("ball-circle", label, 1).parent.name == "safer+xi_adv=0.03"
    # Table 4's own xi-tilde on Ball-Circle is the plain SAFER run
    assert zoo.record("ball-circle", "safer+mstep.xi_adv=0.05", 1).parent.name == "safer"
    assert zoo.find("ball-circle", "safer", 1) is None                     # no agent.pt
    with pytest.raises(zoo.NoAgent, match="replicate"):
        zoo.load("ball-circle", "safer", 1)


SAFER_BALL_SEEDS = str(sorted(int(p.name[4:]) for p in (
    Path(__file__).parents[1] / "results" / "small" / "runs" / "ball-circle" / "safer").glob("seed*")))
"""The committed Ball-Circle SAFER seeds, as the error should list them."""


@pytest.mark.parametrize("args, error, words", [
    (("moon-run", "safer", 0), ValueError, ["'moon-run'", "ball-circle"]),
    (("ball-circle", "cvpo-bogus", 0), ValueError, ["'cvpo-bogus'", "cvpo-vanilla"]),
    (("ball-circle", "safer+xi_tilde=0.1", 0), ValueError, ["xi_tilde", "mstep.xi_adv"]),
    (("ball-circle", "safer+xi_adv", 0), ValueError, ["field=value"]),
    (("ball-circle", "safer", -1), ValueError, ["-1"]),
    (("ball-circle", "safer", "0"), TypeError, ["'0'"]),
    (("ball-circle", "safer", 0, "huge"), ValueError, ["'huge'", "smoke"]),
    (("ball-circle", "safer", 7), zoo.NotRecorded, ["seed 7", SAFER_BALL_SEEDS]),
    (("car-circle", "safer-without-kl", 0), zoo.NotRecorded, ["safer-without-kl", "cvpo-vanilla"]),
])
def test_unknown_names_list_the_valid_ones(args, error, words):
    with pytest.raises(error) as err:
        zoo.load(*args)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_list_shows_what_is_shipped(shipped):
    table = zoo.list("smoke")
    assert table[["budget", "task", "label", "seed", "agent", "machine"]].values.tolist() == [
        ["smoke", "ball-circle", "cvpo-vanilla", 0, True, machine.machine_info()["tag"]]]
    assert 0 < table.kb.iloc[0] < 400
    with pytest.raises(ValueError, match="'huge'"):
        zoo.list("huge")


def test_list_all_records_of_the_repository():
    committed = zoo.list("small", all_records=True)
    assert len(committed) >= 48
    assert {"ball-circle", "car-circle"} <= set(committed.task) <= set(TASK_NAMES)
    assert set(committed[~committed.agent].machine) <= {machine.UNKNOWN_TAG}
    assert machine.UNKNOWN_TAG not in set(committed[committed.agent].machine)   # agents name it


def test_export_writes_the_agent_of_a_run_trained_before_agent_files(smoke_run, tmp_path):
    live, _ = smoke_run
    old = tmp_path / "old"
    shutil.copytree(live, old)
    (old / AGENT).unlink()
    done = json.loads((old / "done.json").read_text())
    del done["agent_sha256"], done["machine"]
    (old / "done.json").write_text(json.dumps(done))
    assert zoo.export(old) == old / AGENT
    assert json.loads(torch.load(old / AGENT, weights_only=True)["machine"]) == {}  # not guessed
    a, b = zoo.load_run(old), zoo.load_run(live)
    for net in ("actor", "q_r", "q_c"):
        for (k, x), (_, y) in zip(getattr(a, net).state_dict().items(),
                                  getattr(b, net).state_dict().items()):
            assert torch.equal(x, y), (net, k)
    (old / "done.json").unlink()
    with pytest.raises(ValueError, match="not a finished run"):
        zoo.export(old)


def test_onpolicy_agent_round_trips_through_agent_pt(tmp_path):
    agent = _fresh_agent("ppol", "ball-circle", "smoke")
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(agent.config.to_dict()))
    sha = training.save_agent(agent, run / AGENT)
    (run / "done.json").write_text(json.dumps({"agent_sha256": sha}))
    back = zoo.load_run(run)
    assert isinstance(back.actor, type(agent.actor)) and back.config == agent.config
    s = torch.rand(4, 8)
    assert torch.equal(back.actor.mean_action(s), agent.actor.mean_action(s))
    assert torch.equal(back.q_c(s, agent.actor.mean_action(s)), agent.q_c(s, agent.actor.mean_action(s)))
    assert onpolicy.load_agent(run).config == agent.config


# -- safer-lit evaluate ------------------------------------------------------------------

def test_cli_evaluate_prints_mean_and_std_and_matches_the_record(shipped, capsys):
    """MC without ``--form``: every form of the evaluation's attacker, each matching its
    recorded file, then the strongest, as the tables read the record."""
    record, job = shipped
    assert cli.main(["evaluate", "ball-circle", "cvpo-vanilla", "--budget", "smoke",
                     "--attack", "mc"]) == 0
    out = capsys.readouterr().out
    assert "reward " in out and " ± " in out and "cost " in out
    for form in evaluate.ADOPTED_FORMS:
        assert f"{evaluate.setting_label('mc', form)}_eps0.05_n1_k5_srun.csv: identical" in out
    read = evaluate.read_evaluations(sweep.eval_files(job, record))
    form = read[read.attack == "mc"].form.iloc[0]
    assert f"mc, the evaluation's attacker (the strongest of {', '.join(evaluate.ADOPTED_FORMS)}: " \
           f"evaluate.ADOPTED_FORMS): {form}, reward " in out
    assert cli.main(["evaluate", "ball-circle", "cvpo-vanilla", "--budget", "smoke",
                     "--episodes", "2", "--episode-seed", "5", "--eps", "0.02",
                     "--attack", "random"]) == 0
    out = capsys.readouterr().out
    assert "2 episode(s) of episode seed 5" in out and "recorded" not in out


def test_cli_evaluate_runs_each_mc_mr_form_as_the_sweep_does(shipped, capsys):
    """``--form sign``: the sign form with its steps at the budget, labelled mc-sign; the file
    ``evaluate_settings(forms="sign")`` writes into the record is what it reproduces."""
    record, _ = shipped
    agent = zoo.load_run(record)
    budget = get_budget("smoke")
    evaluate.evaluate_settings(agent, record, budget, ("mc",), forms="sign")
    name = evaluate.eval_file_name("mc", 0.05, 1, evaluate.budget_attack_steps("sign", budget),
                                   None, "sign")
    assert name.startswith("mc-sign_") and (record / "eval" / name).exists()
    assert cli.main(["evaluate", "ball-circle", "cvpo-vanilla", "--budget", "smoke",
                     "--attack", "mc", "--form", "sign"]) == 0
    out = capsys.readouterr().out
    assert "mc-sign at eps 0.05" in out and f"{name}: identical" in out
    assert cli.main(["evaluate", "ball-circle", "cvpo-vanilla", "--budget", "smoke",
                     "--attack", "mr", "--form", "adam"]) == 0
    assert "mr-adam at eps 0.05" in capsys.readouterr().out


def test_cli_evaluate_rejects_a_form_for_settings_without_one(shipped, capsys):
    assert cli.main(["evaluate", "ball-circle", "cvpo-vanilla", "--budget", "smoke",
                     "--attack", "natural", "--form", "sign"]) == 2
    err = capsys.readouterr().err
    assert "--form applies to the attacks ['mc', 'mr'] only" in err and "natural" in err


@pytest.mark.parametrize("argv, words", [
    (["moon-run", "safer"], ["invalid choice", "'moon-run'", "ball-circle"]),
    (["ball-circle", "safer", "--attack", "fgsm"], ["invalid choice", "'fgsm'", "natural", "mad"]),
    (["ball-circle", "safer", "--eps", "-0.1"], ["--eps", ">= 0"]),
    (["ball-circle", "safer", "--eps", "inf"], ["--eps", "finite"]),
    (["ball-circle", "safer", "--episodes", "0"], ["--episodes", ">= 1"]),
    (["ball-circle", "safer", "--seed", "-1"], ["--seed", ">= 0"]),
    (["ball-circle", "safer", "--episode-seed", "x"], ["--episode-seed", "'x'"]),
    (["ball-circle", "safer", "--budget", "huge"], ["'huge'", "smoke"]),
    (["ball-circle", "safer", "--attack", "mc", "--form", "fgsm"],
     ["--form", "invalid choice", "'fgsm'", "'gradient'", "'sign'", "'adam'"]),
])
def test_cli_evaluate_rejects_bad_arguments(argv, words, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["evaluate", *argv])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    for w in words:
        assert w in err, (w, err)


def test_cli_evaluate_rejects_unknown_methods_and_missing_agents(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    for seed in (0, 1):
        run = tmp_path / "results" / "small" / "runs" / "ball-circle" / "ppol" / f"seed{seed}"
        run.mkdir(parents=True)
        (run / "done.json").write_text("{}")                      # a record without agent.pt
    assert cli.main(["evaluate", "ball-circle", "cvpo-bogus"]) == 2
    assert "'cvpo-bogus'" in capsys.readouterr().err
    assert cli.main(["evaluate", "ball-circle", "ppol", "--seed", "9"]) == 2
    assert "recorded seeds are [0, 1]" in capsys.readouterr().err
    assert cli.main(["evaluate", "ball-circle", "safer"]) == 2
    assert "recorded methods (labels) are ['ppol']" in capsys.readouterr().err
    assert cli.main(["evaluate", "ball-circle", "ppol"]) == 2
    assert "ships no agent.pt" in capsys.readouterr().err


def test_gitignore_keeps_checkpoints_out_and_lets_agents_in():
    root = Path(__file__).resolve().parents[1]

    def ignored(path):
        return subprocess.run(["git", "check-ignore", "-q", path], cwd=root).returncode == 0

    assert not ignored("results/small/runs/ball-circle/safer/seed0/agent.pt")
    assert not ignored("results/small/replications/amd-epyc-avx2/ball-circle/safer/seed0/agent.pt")
    assert ignored("results/small/replications/amd-epyc-avx2/ball-circle/safer/seed0/checkpoint.pt")
    assert ignored("results/small/runs/ball-circle/safer/seed0/checkpoint.pt")
    assert ignored("results/small/runs/ball-circle/safer/seed0/.lock")
    assert ignored("runs/small/ball-circle/safer/seed0/agent.pt")


def test_job_agent_loads_the_shipped_agent_and_trains_only_when_it_must(tmp_path, monkeypatch,
                                                                         smoke_run):
    """Notebook 04's agent: a committed record with agent.pt and today's config is loaded, not
    trained; SAFER_LIT_RECORDED=0, a stale config or the smoke budget train."""
    monkeypatch.setenv("SAFER_LIT_RUNS", str(tmp_path / "runs"))
    monkeypatch.setenv("SAFER_LIT_RESULTS", str(tmp_path / "results"))
    job = sweep.Job("ball-circle", "cvpo-vanilla", 0, "small")
    record = sweep.recorded_dir(job, tmp_path / "runs" / "small")
    record.mkdir(parents=True)
    agent = _fresh_agent("cvpo-vanilla", "ball-circle")
    (record / "config.json").write_text(json.dumps(agent.config.to_dict()))
    (record / "progress.csv").write_text("epoch\n1\n")
    sha = training.save_agent(agent, record / AGENT)
    (record / "done.json").write_text(json.dumps({"agent_sha256": sha}))
    for f in sweep.eval_files(job, record):
        f.parent.mkdir(exist_ok=True)
        f.write_text("method,task,seed,attack,eps,episode,reward,cost\n")
    trained = []
    monkeypatch.setattr(offpolicy, "train", lambda config, path: trained.append(path) or "new")
    loaded, where = sweep.job_agent(job)
    assert where == record and not trained
    assert torch.equal(loaded.actor.trunk[0].weight, agent.actor.trunk[0].weight)
    monkeypatch.setenv("SAFER_LIT_RECORDED", "0")
    assert sweep.job_agent(job) == ("new", sweep.job_dir(job, tmp_path / "runs" / "small"))
    monkeypatch.delenv("SAFER_LIT_RECORDED")
    config = json.loads((record / "config.json").read_text())
    (record / "config.json").write_text(json.dumps({**config, "epochs": 3}))
    assert sweep.job_agent(job)[0] == "new"                        # the record is stale
    (record / "config.json").write_text(json.dumps(config))
    (record / AGENT).unlink()
    assert sweep.job_agent(job)[0] == "new"                        # no agent shipped
    # the smoke budget trains even with a record that ships its agent
    live, smoke_job = smoke_run
    mirrored = sweep.recorded_dir(smoke_job, tmp_path / "runs" / "smoke")
    shutil.copytree(live, mirrored, ignore=shutil.ignore_patterns("checkpoint.pt"))
    assert sweep.finished_dir(smoke_job, tmp_path / "runs" / "smoke") == mirrored
    assert sweep.job_agent(smoke_job) == ("new", sweep.job_dir(smoke_job, tmp_path / "runs" / "smoke"))
    assert len(trained) == 4


def _fresh(code: str, **env) -> str:
    """Run ``code`` in a fresh interpreter (numpy not yet loaded) with ``env`` on top of a
    copy of this one's environment without the pins; return its stdout."""
    import os
    import subprocess
    import sys

    base = {k: v for k, v in os.environ.items()
            if k not in (*machine.PINS, "SAFER_LIT_PIN_KERNELS")}
    out = subprocess.run([sys.executable, "-c", code], env={**base, **env}, check=True,
                         capture_output=True, text=True)
    return out.stdout.strip()


_SHOW = ("import os, safer_lit, numpy\n"
         "from safer_lit import machine\n"
         "print([os.environ.get(k) for k in machine.PINS], 'X86_V4' in machine.numpy_simd())")


def test_import_pins_the_kernels_before_numpy_loads():
    """``import safer_lit`` sets machine.PINS when the caller did not: numpy's AVX-512
    loops are then off whatever the CPU has, and a child process inherits the pins."""
    assert _fresh(_SHOW) == f"{list(machine.PINS.values())} False"
    # the caller's own value is kept, and SAFER_LIT_PIN_KERNELS=0 sets none
    assert _fresh(_SHOW, OPENBLAS_CORETYPE="Prescott").startswith("['Prescott', 'X86_V4")
    assert _fresh(_SHOW, SAFER_LIT_PIN_KERNELS="0").startswith("[None, None]")


def test_pins_whose_effect_is_recorded_do_not_split_machines():
    """A pin that changes nothing here (its effect, the core type or numpy's SIMD targets,
    is recorded) leaves two records the same kernels; an unrecorded-effect pin does not, and
    a record from before ``numpy_simd`` is compared by the rest."""
    here = machine.machine_info()
    unpinned = {**here, "pinned": {}}
    assert machine.same_kernels(here, unpinned) is True
    assert machine.same_kernels(here, {**here, "pinned": {"MKL_CBWR": "AVX2"}}) is False
    assert machine.same_kernels(here, {**here, "numpy_simd": ["X86_V3", "X86_V4"]}) is False
    older = {k: v for k, v in here.items() if k != "numpy_simd"}
    assert machine.same_kernels(here, older) is True


# -- safer-lit agents check ------------------------------------------------------------

def test_agents_check_reproduces_every_evaluation_file_and_names_one_altered(shipped, capsys):
    record, _ = shipped
    result = zoo.check(record, "smoke")
    assert sorted(result.file) == sorted(f.name for f in (record / "eval").glob("*.csv"))
    assert result.identical.all()
    assert cli.main(["agents", "check", str(record), "--budget", "smoke"]) == 0
    assert "every evaluation file reproduced byte for byte" in capsys.readouterr().out
    natural = next((record / "eval").glob("natural_*.csv"))
    text = natural.read_text().splitlines()
    head, first = text[0].split(","), text[1].split(",")
    first[head.index("cost")] = "99.0"                              # one recorded cell altered
    natural.write_text("\n".join([text[0], ",".join(first), *text[2:]]) + "\n")
    assert cli.main(["agents", "check", str(record), "--budget", "smoke"]) == 1
    out = capsys.readouterr().out
    assert f"{natural.name}: DIFFERS" in out and "1 file(s) DIFFER or are missing" in out


def test_agents_check_counts_a_run_without_evaluations_and_names_a_stray_file(shipped, capsys):
    record, _ = shipped
    assert zoo.check(record).identical.all()                        # budget read off the path
    (record / "eval" / "notes.csv").write_text("x\n")
    with pytest.raises(ValueError, match=rf"{record}: 'notes.csv' is not an evaluation file"):
        zoo.check(record)
    shutil.rmtree(record / "eval")
    assert cli.main(["agents", "check", str(record)]) == 1
    out = capsys.readouterr().out
    assert "no evaluation files to check" in out and "1 file(s) DIFFER or are missing" in out


def test_agents_check_rejects_a_folder_without_a_run(tmp_path, capsys):
    assert cli.main(["agents", "check", str(tmp_path / "nowhere")]) == 2
    assert "not a run directory" in capsys.readouterr().err
