"""safer_lit.offpolicy: configs by data, real tiny training, determinism, resume, idempotence."""

import dataclasses
import math
import json

import pandas as pd
import pytest
import torch

from safer_lit import offpolicy
from safer_lit.budgets import get_budget
from safer_lit.offpolicy import METHODS, WALL_COLUMNS, make_config, train

TINY = {"epochs": 3, "episodes_per_epoch": 1, "horizon": 60, "hidden_sizes": (32, 32),
        "batch_size": 32, "particles": 8, "updates_per_step": 0.1, "update_after": 60,
        "attack.steps": 3, "attack.start": 0, "attack.ramp": 1, "mstep.iterations": 2}


def tiny(method="cvpo-vanilla", seed=0, overrides=None, **kw):
    return make_config(method, "ball-circle", seed, overrides={**TINY, **(overrides or {})}, **kw)


def test_methods_table():
    assert set(METHODS) == {"safer", "cvpo-vanilla", "cvpo-random", "adv-cvpo", "adv-em-cvpo",
                            "safer-without-vm", "safer-without-kl", "safer-without-mle"}
    assert tiny("safer").mstep.robust
    assert not tiny("cvpo-vanilla").mstep.robust
    assert tiny("adv-cvpo").collect_noise == "mc"
    assert tiny("cvpo-random").collect_noise == "random"
    assert tiny("adv-em-cvpo").replay_attack == "mc"
    assert not tiny("safer-without-vm").mstep.vanilla_step
    assert not tiny("safer-without-kl").mstep.adversarial_kl
    assert not tiny("safer-without-mle").mstep.adversarial_mle


def test_presets_and_budgets_flow_into_config():
    cfg = make_config("safer", "car-circle", 1)
    assert (cfg.epochs, cfg.buffer_size, cfg.mstep.iterations, cfg.mstep.xi_adv) == \
        (700, 80_000, 15, 0.012)
    small = make_config("safer", "ball-circle", 0, get_budget("small"))
    assert small.hidden_sizes == (128, 128) and small.attack.steps == 10
    assert make_config("safer", "ball-circle", 0, get_budget("paper")).attack.steps == 200


@pytest.mark.parametrize("kwargs,match", [
    (dict(method="ppo"), r"'ppo'.*cvpo-vanilla.*safer"),
    (dict(task="nope"), r"'nope'.*ball-circle"),
    (dict(epsilon=-0.1), r"epsilon"),
    (dict(bogus=1), r"bogus"),
    (dict(actor_trunk="split"), r"actor_trunk.*'shared', 'separate'.*'split'"),
    (dict(multiplier_caps="public"), r"unknown config field 'multiplier_caps'"),
    (dict(steps=-1), r"attack.steps.*-1"),
    (dict(adversarial_mle_form="half"), r"adversarial_mle_form.*'decoupled', 'full', 'mean'"),
    (dict(lr_beta_tilde=-1.0), r"lr_beta_tilde.*-1.0"),
    (dict(beta_tilde_max=float("nan")), r"beta_tilde_max.*nan"),
    (dict(max_policy_std=0.4), r"max_policy_std.*0.5.*0.4"),
    (dict(max_policy_std="1"), r"max_policy_std.*'1'"),
])
def test_bad_names_raise_with_choices(kwargs, match):
    args = {"method": "safer", "task": "ball-circle", **kwargs}
    with pytest.raises(ValueError, match=match):
        make_config(args.pop("method"), args.pop("task"), 0, **args)


def test_max_policy_std_is_recorded_and_bounds_the_learner_actor():
    cfg = make_config("safer", "ball-circle", 0, hidden_sizes=(8, 8), max_policy_std=0.8)
    assert cfg.to_dict()["max_policy_std"] == 0.8
    assert offpolicy._make_actor(cfg).max_std == 0.8
    assert offpolicy._make_actor(make_config("safer", "ball-circle", 0)).max_std is None


def test_beta_tilde_rate_and_cap_are_recorded_and_reach_the_mstep():
    cfg = make_config("safer", "ball-circle", 0, lr_beta_tilde=32.0, beta_tilde_max=3.2)
    assert cfg.to_dict()["mstep"]["lr_beta_tilde"] == 32.0
    assert cfg.to_dict()["mstep"]["beta_tilde_max"] == 3.2
    learner = offpolicy.OffPolicyLearner(dataclasses.replace(cfg, hidden_sizes=(8, 8)))
    try:
        assert learner.mstep.config is learner.config.mstep
        assert (learner.mstep.config.lr_beta_tilde, learner.mstep.config.beta_tilde_max) == (32.0, 3.2)
    finally:
        learner.close()
    default = make_config("safer", "ball-circle", 0).mstep
    assert (default.lr_beta_tilde, default.beta_tilde_max) == (320.0, 32.0)
    # the caps are data: Eqs. (64)-(65) as written clip at 0 only
    uncapped = make_config("safer", "ball-circle", 0, overrides={
        "mstep.beta_max": float("inf"), "mstep.beta_tilde_max": float("inf")})
    assert uncapped.mstep.beta_tilde_max == float("inf")


def test_one_config_shape_nested_by_concept():
    """Issue 21: the M-step and the attack are nested configs set by field path, the same
    paths from the method table, the budget and the caller; the same AttackConfig as PPOL's."""
    from safer_lit import configs, onpolicy
    from safer_lit.attacks import AttackConfig
    from safer_lit.mstep import MStepConfig

    cfg = make_config("safer", "ball-circle", 0, get_budget("small"),
                      overrides={"mstep.xi_adv": 0.03}, steps=7)
    assert isinstance(cfg.mstep, MStepConfig) and isinstance(cfg.attack, AttackConfig)
    # the caller's override, the caller's steps, the budget's ramp (0/100 at small)
    assert (cfg.mstep.xi_adv, cfg.attack.steps, cfg.attack.start, cfg.attack.ramp) == \
        (0.03, 7, 0, 100)
    assert cfg.mstep.adversarial_mle and cfg.mstep.adversarial_kl          # METHODS["safer"]
    assert type(onpolicy.make_config("adv-ppol", "ball-circle").attack) is AttackConfig
    assert configs.resolve(offpolicy.OffPolicyConfig, "xi_adv") == "mstep.xi_adv"
    again = offpolicy.OffPolicyConfig(**json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


def _progress(path):
    return pd.read_csv(path / "progress.csv").drop(columns=list(WALL_COLUMNS))


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains(method, tmp_path):
    cfg = tiny(method, epochs=2)
    agent = train(cfg, tmp_path / method)
    df = pd.read_csv(tmp_path / method / "progress.csv")
    assert list(df.columns) == list(offpolicy.PROGRESS_COLUMNS)
    assert len(df) == 2 and df["updates"].iloc[-1] > 0
    assert df["env_steps"].iloc[-1] == 2 * 60
    assert agent is not None and (tmp_path / method / "done.json").exists()
    if cfg.mstep.robust:
        assert df["mstep_kl_adv"].notna().any()


def test_same_seed_same_progress_and_weights(tmp_path):
    a = train(tiny("safer"), tmp_path / "a")
    b = train(tiny("safer"), tmp_path / "b")
    pd.testing.assert_frame_equal(_progress(tmp_path / "a"), _progress(tmp_path / "b"))
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(p, q)
    c = train(tiny("safer", seed=1), tmp_path / "c")
    assert not torch.equal(next(a.actor.parameters()), next(c.actor.parameters()))


def test_kill_and_resume_gives_the_uninterrupted_run(tmp_path):
    full = train(tiny("safer"), tmp_path / "full")
    assert train(tiny("safer"), tmp_path / "cut", stop_after=2) is None   # "killed" after epoch 2
    assert not (tmp_path / "cut" / "done.json").exists()
    # a row written after the last checkpoint (the process died mid-epoch) is dropped on resume
    with open(tmp_path / "cut" / "progress.csv", "a") as f:
        f.write(",".join(["3"] * len(offpolicy.PROGRESS_COLUMNS)) + "\n")
    resumed = train(tiny("safer"), tmp_path / "cut")
    pd.testing.assert_frame_equal(_progress(tmp_path / "full"), _progress(tmp_path / "cut"))
    for p, q in zip(full.actor.parameters(), resumed.actor.parameters()):
        assert torch.equal(p, q)


def test_done_run_is_not_retrained(tmp_path):
    agent = train(tiny(), tmp_path / "r")
    stamp = (tmp_path / "r" / "progress.csv").stat().st_mtime_ns
    again = train(tiny(), tmp_path / "r")
    assert (tmp_path / "r" / "progress.csv").stat().st_mtime_ns == stamp
    for p, q in zip(agent.actor.parameters(), again.actor.parameters()):
        assert torch.equal(p, q)
    assert json.loads((tmp_path / "r" / "done.json").read_text())["epochs"] == 3


def test_changed_config_is_refused(tmp_path):
    from safer_lit.runs import ConfigMismatch
    train(tiny(), tmp_path / "r", stop_after=1)
    with pytest.raises(ConfigMismatch, match="actor_lr"):
        train(tiny(actor_lr=0.01), tmp_path / "r")


def test_torch_threads_restored(tmp_path):
    before = torch.get_num_threads()
    train(tiny(epochs=1), tmp_path / "r")
    assert torch.get_num_threads() == before


def test_actor_optimizer_variants_and_clipped_actions(tmp_path):
    train(tiny(actor_optimizer="per_update", mle_on_executed=True, epochs=2), tmp_path / "p")
    with pytest.raises(ValueError, match="persistent"):
        tiny(actor_optimizer="sgd")
    blob = torch.load(tmp_path / "p" / "checkpoint.pt", weights_only=True)["state"]
    # the buffer stores the executed (clipped) action
    assert float(blob["replay"]["act"].abs().max()) <= 1.0


def test_update_is_its_phases_in_order():
    """benchmarks/update.py times the phases one by one; together they are one update."""
    import copy

    learner = offpolicy.OffPolicyLearner(tiny("safer"))
    learner.collect(0.0)
    twin = copy.deepcopy(learner)
    eps = learner.config.attack.epsilon
    out = learner.update(eps)
    b = twin.sample_batch(eps)
    twin.critic_step(b)
    particles, executed, sol, _ = twin.e_step(b["obs"])
    nu = twin.attack(b["obs"], eps)
    assert nu is not None and not torch.equal(nu, b["obs"])
    twin.m_step(b["obs"], particles, executed, sol, nu)
    for name in ("actor", "q_r", "q_c", "q_r_target", "q_c_target"):
        for p, q in zip(getattr(learner, name).parameters(), getattr(twin, name).parameters()):
            assert torch.equal(p, q), name
    assert math.isfinite(out["mstep_kl"])


def test_keep_heap_is_idempotent():
    from safer_lit.training import keep_heap

    first = keep_heap()
    assert isinstance(first, bool) and keep_heap() is first


def test_td_steps_of_two_critics_are_their_separate_td_steps_bitwise():
    from safer_lit.networks import QEnsemble, adam, make_target
    from safer_lit.training import td_step, td_steps

    torch.manual_seed(0)
    nets = [QEnsemble(8, 2, (32, 32), n_members=2), QEnsemble(8, 2, (32, 32), n_members=1)]
    twins = [make_target(n) for n in nets]
    for twin in twins:
        for p in twin.parameters():
            p.requires_grad_(True)
    targets = [make_target(n) for n in nets]
    opts = [adam(n.parameters(), 1e-3) for n in nets]
    twin_opts = [adam(t.parameters(), 1e-3) for t in twins]
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        obs, obs_next = torch.randn(16, 8, generator=g), torch.randn(16, 8, generator=g)
        act, act_next = torch.rand(16, 2, generator=g), torch.rand(16, 2, generator=g)
        r, c, done = torch.randn(16, generator=g), torch.rand(16, generator=g), torch.zeros(16)
        fused = td_steps([(nets[0], targets[0], opts[0], r), (nets[1], targets[1], opts[1], c)],
                         obs, act, done, obs_next, act_next, 0.99)
        apart = [td_step(twins[i], targets[i], twin_opts[i], obs, act, f, done, obs_next,
                         act_next, 0.99) for i, f in enumerate((r, c))]
        assert fused == apart
    for net, twin in zip(nets, twins):
        assert all(torch.equal(p, q) for p, q in zip(net.parameters(), twin.parameters()))


def test_load_learner_restores_the_whole_learner(tmp_path):
    """offpolicy.load_learner: the checkpoint's actor (as load_agent's), multipliers, counters
    and replay buffer, ready for the probes in tools/."""
    cfg = tiny("safer")
    agent = train(cfg, tmp_path / "run")
    learner = offpolicy.load_learner(tmp_path / "run")
    try:
        assert learner.config == cfg
        for p, q in zip(learner.actor.parameters(), agent.actor.parameters()):
            assert torch.equal(p, q)
        assert learner.epoch == cfg.epochs
        assert len(learner.buffer) == learner.env_steps > 0
        assert float(learner.mstep.beta_cov) == _progress(tmp_path / "run").beta_cov.iloc[-1]
    finally:
        learner.close()
    with pytest.raises(FileNotFoundError):
        offpolicy.load_learner(tmp_path / "missing")


def test_a_run_dir_in_training_is_not_trained_twice(tmp_path):
    from safer_lit.runs import RunBusy, RunDir

    cfg = tiny("cvpo-vanilla", epochs=1)
    with RunDir(tmp_path / "r", cfg.to_dict()).exclusive():
        with pytest.raises(RunBusy, match="another process"):
            train(cfg, tmp_path / "r")
    assert train(cfg, tmp_path / "r") is not None     # free again once the holder is done


# -- the pi_theta_i anchor and the adversarial switches (issue 20) ------------------------

def _state(module):
    return {k: v.clone() for k, v in module.state_dict().items()}


def _equal(a, b):
    return all(torch.equal(a[k], b[k]) for k in a)


def test_epoch_anchor_holds_pi_old_for_the_epoch_and_equals_the_actor_at_its_start():
    learner = offpolicy.OffPolicyLearner(tiny("safer", anchor="epoch", epochs=3))
    seen = []
    real_update = learner.update

    def update(eps):
        seen.append(_state(learner.actor_old))
        return real_update(eps)

    learner.update = update
    try:
        for _ in range(3):
            start, n = _state(learner.actor), len(seen)
            learner.run_epoch()
            epoch_views = seen[n:]
            assert epoch_views, "the epoch ran no update"
            assert all(_equal(v, start) for v in epoch_views)       # the epoch's start, held
            assert not _equal(_state(learner.actor), start)        # while the actor moved
            assert _equal(_state(learner.actor_old), _state(learner.actor))   # next epoch's
    finally:
        learner.close()


def test_polyak_anchor_averages_pi_old_after_each_update():
    learner = offpolicy.OffPolicyLearner(tiny("cvpo-vanilla", anchor="polyak", anchor_tau=0.25))
    try:
        learner.env_steps = 10_000
        learner.collect(0.0)
        before = _state(learner.actor_old)
        learner.update(0.0)
        after, actor = _state(learner.actor_old), _state(learner.actor)
        for k in before:
            torch.testing.assert_close(after[k], 0.75 * before[k] + 0.25 * actor[k])
    finally:
        learner.close()


def test_update_anchor_copies_before_every_update():
    cfg = tiny("cvpo-vanilla", anchor="update")
    learner = offpolicy.OffPolicyLearner(cfg)
    try:
        learner.collect(0.0)
        learner.update(0.0)
        snapshot = _state(learner.actor)
        learner.e_step(torch.from_numpy(learner.buffer.sample(4)["obs"]))
        assert _equal(_state(learner.actor_old), snapshot)
    finally:
        learner.close()


def test_no_adversarial_gradient_before_the_attack_starts_when_switched_off():
    cfg = tiny("safer", adversarial_before_attack=False, overrides={"attack.start": 1}, epochs=2)
    learner = offpolicy.OffPolicyLearner(cfg)
    calls = []
    real = learner.mstep.update

    def spy(*args, **kwargs):
        calls.append((kwargs["perturbed_states"] is None, kwargs["adversarial"]))
        return real(*args, **kwargs)

    learner.mstep.update = spy
    try:
        row1 = learner.run_epoch()                      # epoch 1 <= T_s: eps_t = 0
        first = list(calls)
        row2 = learner.run_epoch()                      # epoch 2: the attack is on
    finally:
        learner.close()
    assert row1["epsilon"] == 0.0 and first and all(c == (True, False) for c in first)
    assert math.isnan(row1["mstep_kl_adv"])
    assert row2["epsilon"] > 0 and all(c == (False, True) for c in calls[len(first):])
    # switched on (the default), the terms run with nu(s) = s before T_s
    on = offpolicy.OffPolicyLearner(tiny("safer", overrides={"attack.start": 1}, epochs=1))
    try:
        assert math.isfinite(on.run_epoch()["mstep_kl_adv"])
    finally:
        on.close()


def test_scheduled_beta_tilde_reaches_the_learner_per_epoch():
    cfg = tiny("safer", beta_tilde_schedule="step", beta_tilde_value=0.5, beta_tilde_every=1,
               beta_tilde_max=1.2, epochs=3)
    learner = offpolicy.OffPolicyLearner(cfg)
    try:
        got = [learner.run_epoch()["beta_tilde"] for _ in range(3)]
    finally:
        learner.close()
    assert got == pytest.approx([0.5, 1.0, 1.2])


OLD_VALUES = {"anchor": "update", "mstep.beta_tilde_schedule": "dual",
              "mstep.loss_impl": "terms", "fused_adam": False}
"""What every off-policy run meant before issues 20 and 24's defaults (configs.PREDATED)."""


def test_adopted_defaults_reach_every_off_policy_method_and_budget():
    """Issue 20's anchor and beta-tilde and issue 24's levers are the defaults of every
    off-policy method (SAFER, its Table 3 ablations and every CVPO control) at every budget."""
    from safer_lit import onpolicy
    from safer_lit.budgets import BUDGET_NAMES
    from safer_lit.configs import field_paths
    from safer_lit.mstep import ABLATIONS, MStepConfig

    for budget in BUDGET_NAMES:
        for method in METHODS:
            c = make_config(method, "ball-circle", 0, get_budget(budget))
            assert (c.anchor, c.fused_adam, c.mstep.loss_impl, c.mstep.beta_tilde_schedule,
                    c.mstep.beta_tilde_value) == ("epoch", True, "fused", "fixed", 0.64), \
                (budget, method)
    for m in (MStepConfig(), MStepConfig.cvpo(), MStepConfig.safer(),
              *(MStepConfig.ablation(a) for a in ABLATIONS)):
        assert (m.loss_impl, m.beta_tilde_schedule, m.beta_tilde_value) == ("fused", "fixed", 0.64)
    on = set(field_paths(onpolicy.OnPolicyConfig))  # the on-policy learner has none of them
    assert not on & {"anchor", "fused_adam", "mstep.loss_impl", "mstep.beta_tilde_schedule"}


def test_records_without_the_new_fields_load_at_their_old_values(tmp_path):
    """A record written before anchor, the beta-tilde schedule, loss_impl and fused_adam existed
    (a config.json without them) is the run of their old values, not of today's defaults."""
    from safer_lit.runs import ConfigMismatch

    old = tiny("safer", epochs=1, overrides=OLD_VALUES)
    run = tmp_path / "run"
    train(old, run)
    (run / "agent.pt").unlink()                     # an old record: config.json and checkpoint
    values = json.loads((run / "config.json").read_text())
    for name in ("anchor", "anchor_tau", "adversarial_before_attack", "fused_adam"):
        values.pop(name)
    for name in ("beta_tilde_schedule", "beta_tilde_value", "beta_tilde_every", "loss_impl"):
        values["mstep"].pop(name)
    (run / "config.json").write_text(json.dumps(values))
    agent = offpolicy.load_agent(run)
    assert agent.config == old
    with pytest.raises(ConfigMismatch) as err:      # today's defaults are another run
        train(tiny("safer", epochs=1), run)
    for key in ("anchor", "fused_adam", "mstep.beta_tilde_schedule", "mstep.loss_impl"):
        assert key in str(err.value)
    assert train(old, run) is not None              # the old record is the run of its old values


@pytest.mark.parametrize("kwargs,match", [
    (dict(anchor="target"), r"anchor.*'update', 'epoch', 'polyak'.*'target'"),
    (dict(anchor_tau=0.0), r"anchor_tau"),
    (dict(beta_tilde_schedule="cosine"), r"beta_tilde_schedule.*'dual', 'fixed', 'step'"),
    (dict(beta_tilde_value=-1.0), r"beta_tilde_value"),
    (dict(beta_tilde_every=0), r"beta_tilde_every"),
    (dict(adversarial_before_attack=1), r"adversarial_before_attack"),
])
def test_new_fields_reject_bad_values(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        tiny("safer", **kwargs)


def test_levers_are_config_fields_on_by_default():
    """Issue 24's levers that change numbers are config data, on unless set off."""
    from safer_lit.budgets import get_budget

    fast = offpolicy.make_config("safer", "ball-circle", 0, get_budget("smoke"))
    assert fast.fused_adam is True and fast.mstep.loss_impl == "fused"
    slow = offpolicy.make_config("safer", "ball-circle", 0, get_budget("smoke"),
                                 overrides={"fused_adam": False, "mstep.loss_impl": "terms"})
    for cfg, fused in ((fast, True), (slow, False)):
        learner = offpolicy.OffPolicyLearner(cfg)
        try:
            for opt in (learner.opt_actor, learner.opt_q_r, learner.opt_q_c):
                group = opt.param_groups[0]
                assert bool(group["fused"]) is fused and bool(group["foreach"]) is not fused
            assert learner.mstep.config.loss_impl == cfg.mstep.loss_impl
        finally:
            learner.close()
    with pytest.raises(TypeError, match="fused_adam must be a bool"):
        offpolicy.make_config("safer", "ball-circle", 0, get_budget("smoke"), fused_adam="yes")
