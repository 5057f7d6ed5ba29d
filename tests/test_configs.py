"""safer_lit.configs: field paths, overrides, the old flat records, and the shared validators."""

import dataclasses
import json
import math
from pathlib import Path

import pytest

from safer_lit import configs, offpolicy, onpolicy
from safer_lit.budgets import get_budget
from safer_lit.learners import config_class

RESULTS = Path(__file__).resolve().parents[1] / "results"


@dataclasses.dataclass(frozen=True)
class Inner:
    lr: float = 0.1
    steps: int = 3


@dataclasses.dataclass(frozen=True)
class Other:
    lr: float = 0.5


@dataclasses.dataclass(frozen=True)
class Outer:
    name: str = "x"
    inner: Inner = dataclasses.field(default_factory=Inner)
    other: Other = dataclasses.field(default_factory=Other)

    def __post_init__(self):
        for field, cls in (("inner", Inner), ("other", Other)):
            if isinstance(getattr(self, field), dict):
                object.__setattr__(self, field, cls(**getattr(self, field)))


def test_paths_resolve_build_and_override():
    assert configs.field_paths(Outer) == ("name", "inner.lr", "inner.steps", "other.lr")
    assert configs.resolve(Outer, "steps") == "inner.steps"        # one nested field: its path
    assert configs.resolve(Outer, "inner") == "inner"              # a whole nested config
    with pytest.raises(ValueError, match=r"'lr'.*ambiguous.*\['inner.lr', 'other.lr'\]"):
        configs.resolve(Outer, "lr")
    with pytest.raises(ValueError, match=r"unknown config field 'rate'.*'inner.lr'"):
        configs.resolve(Outer, "rate")
    built = configs.build(Outer, {"inner.lr": 0.2, "steps": 9})
    assert built == Outer(inner=Inner(lr=0.2, steps=9))
    assert configs.override(built, {"other.lr": 1.0}).other.lr == 1.0
    assert configs.flatten(built) == {"name": "x", "inner.lr": 0.2, "inner.steps": 9, "other.lr": 0.5}
    assert configs.get(dataclasses.asdict(built), "inner.steps") == 9
    assert configs.get({}, "inner.steps", "n/a") == "n/a"


def test_merge_applies_layers_in_order_also_over_a_whole_nested_config():
    merged = configs.merge(Outer, {"inner.lr": 0.2}, {"inner": Inner(lr=0.7)}, {"steps": 5})
    assert configs.build(Outer, merged).inner == Inner(lr=0.7, steps=5)
    merged = configs.merge(Outer, {"inner": Inner(lr=0.7)}, {"inner.lr": 0.3})
    assert configs.build(Outer, merged).inner.lr == 0.3


def _committed_configs():
    return sorted(RESULTS.glob("small/runs/*/*/seed*/config.json"))


def test_every_committed_record_normalizes_to_a_config_that_builds():
    paths = _committed_configs()
    assert paths, "no committed run records found"
    for path in paths:
        values = json.loads(path.read_text())
        cls = config_class(values["method"])
        normal = configs.normalize(cls, values)
        rebuilt = cls(**json.loads(json.dumps(normal)))
        assert json.loads(json.dumps(rebuilt.to_dict())) == json.loads(json.dumps(normal)), path


def test_an_old_flat_record_migrates_field_by_field():
    old = {"method": "safer-without-vm", "task": "ball-circle", "seed": 0, "epochs": 150,
           "mstep": "without_vm", "mstep_iterations": 6, "xi": 0.02, "xi_adv": 0.03,
           "xi_cov": 1e-4, "adversarial_stop_gradient": True, "lr_beta_tilde": 32.0,
           "beta_tilde_max": 3.2, "multiplier_caps": "none", "epsilon": 0.05, "eps_start": 10,
           "eps_ramp": 40, "train_attack_steps": 10, "train_attack_lr": 0.2}
    cfg = offpolicy.OffPolicyConfig(**configs.normalize(offpolicy.OffPolicyConfig, old))
    m = cfg.mstep
    assert (m.vanilla_step, m.adversarial_mle, m.adversarial_kl) == (False, True, True)
    assert (m.iterations, m.xi, m.xi_adv, m.stop_gradient, m.lr_beta_tilde) == (6, 0.02, 0.03, True, 32.0)
    assert m.beta_tilde_max == math.inf and m.beta_cov_max == math.inf  # "none" lifts every cap
    assert (cfg.attack.start, cfg.attack.ramp, cfg.attack.steps) == (10, 40, 10)
    assert cfg.anchor == "update"                                  # a field it predates
    flat_on = {"method": "adv-ppol", "task": "ball-circle", "seed": 1, "epochs": 2,
               "steps_per_epoch": 4000, "epsilon": 0.05, "eps_start": 0, "eps_ramp": 1,
               "train_attack_steps": 3, "train_attack_lr": 0.2}
    on = onpolicy.OnPolicyConfig(**configs.normalize(onpolicy.OnPolicyConfig, flat_on))
    assert (on.attack.steps, on.attack.ramp) == (3, 1)


OLD = {"anchor": "update", "mstep.beta_tilde_schedule": "dual", "mstep.loss_impl": "terms",
       "fused_adam": False}
"""What a record written before issues 20 and 24 meant by the fields whose defaults they changed."""


def _drop(values: dict, paths) -> dict:
    out = json.loads(json.dumps(values))
    for path in paths:
        node = out
        *parents, leaf = path.split(".")
        for part in parents:
            node = node[part]
        del node[leaf]
    return out


def test_a_record_lacking_the_changed_fields_normalizes_to_their_old_values():
    cfg = offpolicy.make_config("safer", "ball-circle", 0, get_budget("small"))
    new = json.loads(json.dumps(cfg.to_dict()))
    assert {p: configs.get(new, p) for p in OLD} == {
        "anchor": "epoch", "mstep.beta_tilde_schedule": "fixed", "mstep.loss_impl": "fused",
        "fused_adam": True}
    old = configs.normalize(offpolicy.OffPolicyConfig,
                            _drop(new, [*OLD, "anchor_tau", "mstep.beta_tilde_value",
                                        "mstep.beta_tilde_every", "adversarial_before_attack"]))
    assert {p: configs.get(old, p) for p in OLD} == OLD
    assert (old["anchor_tau"], old["mstep"]["beta_tilde_value"], old["mstep"]["beta_tilde_every"],
            old["adversarial_before_attack"]) == (0.005, 0.64, 25, True)
    # nothing else moves: the old record is today's config with the old values set
    want = offpolicy.make_config("safer", "ball-circle", 0, get_budget("small"), overrides=OLD)
    assert json.loads(json.dumps(old)) == json.loads(json.dumps(want.to_dict()))


@pytest.mark.parametrize("method", list(offpolicy.METHODS) + list(onpolicy.METHODS))
def test_a_record_with_every_field_is_untouched(method):
    from safer_lit.learners import learner

    for overrides in ({}, OLD if method in offpolicy.METHODS else {}):
        cfg = learner(method).make_config(method, "ball-circle", 1, get_budget("smoke"),
                                          overrides=overrides)
        values = json.loads(json.dumps(cfg.to_dict()))
        normal = configs.normalize(type(cfg), values)
        assert normal == values
        assert type(cfg)(**json.loads(json.dumps(normal))) == cfg


def test_defaults_era_tells_adopted_from_predated_and_from_a_mix():
    cfg = offpolicy.make_config("safer", "ball-circle", 0, get_budget("small"))
    new = json.loads(json.dumps(cfg.to_dict()))
    assert configs.defaults_era("OffPolicyConfig", new) == "adopted"
    old = configs.normalize(offpolicy.OffPolicyConfig, _drop(new, OLD))
    assert configs.defaults_era("OffPolicyConfig", old) == "predated"
    one = dict(new, anchor="update")             # one adopted default undone, the rest kept
    assert configs.defaults_era("OffPolicyConfig", one) == "neither"
    # a field the adopted defaults do not name (Table 7's xi-tilde) does not change the era
    xi = offpolicy.make_config("safer", "ball-circle", 0, get_budget("small"),
                               overrides={"mstep.xi_adv": 0.03})
    assert configs.defaults_era("OffPolicyConfig", json.loads(json.dumps(xi.to_dict()))) == "adopted"
    # Table 7 at the adopted defaults varies an adopted default, beta-tilde: ignored, it is
    # the adopted era, else neither
    beta = offpolicy.make_config("safer", "ball-circle", 0, get_budget("small"),
                                 overrides={"mstep.beta_tilde_value": 1.28})
    beta = json.loads(json.dumps(beta.to_dict()))
    assert configs.defaults_era("OffPolicyConfig", beta) == "neither"
    assert configs.defaults_era("OffPolicyConfig", beta, ("mstep.beta_tilde_value",)) == "adopted"
    assert configs.defaults_era("OffPolicyConfig", beta, "mstep.beta_tilde_value") == "adopted"
    with pytest.raises(ValueError, match=r"\['mstep.xi_adv'\], not paths of ADOPTED"):
        configs.defaults_era("OffPolicyConfig", beta, ("mstep.xi_adv",))
    on = onpolicy.make_config("ppol", "ball-circle", 0, get_budget("small"))
    assert configs.defaults_era("OnPolicyConfig", json.loads(json.dumps(on.to_dict()))) is None
    with pytest.raises(ValueError, match="'OffpolicyConfig' is not one of"):
        configs.defaults_era("OffpolicyConfig", new)


def test_predated_names_real_paths_and_every_adopted_default():
    for name, table in configs.PREDATED.items():
        cls = {"OffPolicyConfig": offpolicy.OffPolicyConfig,
               "OnPolicyConfig": onpolicy.OnPolicyConfig}[name]
        assert set(table) <= set(configs.field_paths(cls)), name
    assert set(configs.ADOPTED) <= set(configs.PREDATED["OffPolicyConfig"])
    assert set(configs.ADOPTED) <= set(configs.field_paths(offpolicy.OffPolicyConfig))


def _all_committed_configs():
    return sorted(RESULTS.glob("small/runs/*/*/seed*/config.json")) + \
        sorted(RESULTS.glob("archive/**/config.json"))


def test_every_committed_record_reads_as_the_code_that_trained_it():
    """The committed records (results/small, results/archive) lack fields added after them;
    each reads as the behaviour of its day: every one of them ran pi_theta_i per update, the
    dual beta-tilde, the term-by-term M-step and the foreach Adam unless it says otherwise, and
    its logged beta-tilde is the one its config gives (the cap of Eq. 65 where it was reached,
    the fixed value, or the step schedule)."""
    import pandas as pd

    from safer_lit.mstep import MStep

    checked = {"anchor": 0, "beta_tilde": 0}
    for path in _all_committed_configs():
        values = json.loads(path.read_text())
        cls = config_class(values["method"])
        normal = configs.normalize(cls, values)
        if cls is not offpolicy.OffPolicyConfig:
            continue
        flat = set(configs._flat_dict(values))
        for p, old in OLD.items():
            if p not in flat and p.split(".")[-1] not in flat:
                assert configs.get(normal, p) == old, (path, p)
                checked["anchor"] += p == "anchor"
        cfg = offpolicy.OffPolicyConfig(**json.loads(json.dumps(normal)))
        progress = path.parent / "progress.csv"
        if not (cfg.mstep.adversarial_kl and progress.exists()):
            continue
        rows = pd.read_csv(progress).dropna(subset=["beta_tilde"])
        m = cfg.mstep
        if m.beta_tilde_schedule == "dual":
            top = rows.beta_tilde.max()
            if (rows.beta_tilde == top).sum() >= 3 and top > 0:     # a plateau: the cap
                assert top == pytest.approx(m.beta_tilde_max), path
                checked["beta_tilde"] += 1
        else:
            sched = MStep(m)
            want = [sched.beta_tilde_at(e - 1 - cfg.attack.start) for e in rows.epoch]
            assert rows.beta_tilde.tolist() == pytest.approx(want), path
            checked["beta_tilde"] += 1
    assert checked["anchor"] >= 50 and checked["beta_tilde"] >= 25, checked


def test_committed_small_records_are_the_configs_the_package_makes_today():
    """The on-policy records (not re-run) are still recognised as the runs of today's config."""
    from safer_lit import sweep

    job = sweep.Job("ball-circle", "ppol", 0, "small")
    record = sweep.recorded_dir(job, RESULTS / "small" / "runs")
    if not (record / "config.json").exists():
        pytest.skip("no committed PPOL record")
    have = configs.normalize(onpolicy.OnPolicyConfig, json.loads((record / "config.json").read_text()))
    want = onpolicy.make_config("ppol", "ball-circle", 0, get_budget("small")).to_dict()
    assert json.loads(json.dumps(have)) == json.loads(json.dumps(want))


@pytest.mark.parametrize("call,match", [
    (lambda: configs.check_int("n", 1.5, 1), r"n must be a positive int; got 1.5"),
    (lambda: configs.check_int("n", True, 0), r"n must be a non-negative int; got True"),
    (lambda: configs.check_positive("lr", 0.0), r"lr must be a finite number > 0; got 0.0"),
    (lambda: configs.check_positive("cap", float("nan"), allow_inf=True), r"cap .*\(or inf\)"),
    (lambda: configs.check_fraction("tau", 0.0), r"tau must lie in \(0, 1\]"),
    (lambda: configs.check_choice("anchor", "x", ("a", "b")), r"anchor must be one of \['a', 'b'\]; got 'x'"),
])
def test_validators_name_the_value_and_the_choices(call, match):
    with pytest.raises(ValueError, match=match):
        call()
    with pytest.raises(TypeError, match="flag must be a bool"):
        configs.check_bool("flag", 1)


@pytest.mark.parametrize("name", ["OffPolicyConfig", "OnPolicyConfig", "MStepConfig",
                                  "AttackConfig", "PPOConfig"])
def test_every_config_field_is_documented(name):
    import inspect

    from safer_lit import attacks, mstep, ppo

    cls = {"OffPolicyConfig": offpolicy.OffPolicyConfig, "OnPolicyConfig": onpolicy.OnPolicyConfig,
           "MStepConfig": mstep.MStepConfig, "AttackConfig": attacks.AttackConfig,
           "PPOConfig": ppo.PPOConfig}[name]
    src = inspect.getsource(cls)
    for f in dataclasses.fields(cls):
        after = src.split(f"    {f.name}:", 1)[1].split("\n", 2)[1]
        assert after.strip().startswith(('"""', 'r"""')), f"{name}.{f.name} lacks a docstring"
