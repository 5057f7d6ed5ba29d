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
