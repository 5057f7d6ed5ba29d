r"""Configuration as data: the learners' configs are frozen dataclasses nested by concept,
read and overridden by **field paths**.

A run is configured by one dataclass (``offpolicy.OffPolicyConfig`` or
``onpolicy.OnPolicyConfig``) whose fields are numbers, names, or further dataclasses: the
M-step's hyperparameters (``mstep``, :class:`safer_lit.mstep.MStepConfig`), the training-time
attack (``attack``, :class:`safer_lit.attacks.AttackConfig`), the PPO update (``ppo``).
A field is named by its **path**, ``"epochs"``, ``"mstep.xi_adv"`` or ``"attack.steps"``.
Everything that sets a config speaks in paths, in this order (later wins): Table 4
(``safer_lit.presets``), the method's row of ``METHODS``, the budget
(``safer_lit.budgets.Budget.offpolicy`` / ``onpolicy`` and their per-task rows), the caller's
overrides. So a hyperparameter has one name wherever it is set.

A bare name that is not a top-level field but names exactly one nested field is read as that
field's path (``xi_adv`` -> ``mstep.xi_adv``), for the command line's convenience; an
ambiguous one is rejected with the paths it could mean.

``config.json`` holds the nested dict (``dataclasses.asdict``). Records written when the
configs were flat still load: :func:`normalize` turns an old flat dict into today's nested one
(:data:`FLAT_FIELDS` maps the old names to their paths) and fills the fields a record predates
with what the code did before the field existed: :data:`PREDATED` where a default has changed
since (the off-policy defaults chosen by measurement, :data:`ADOPTED`), else the default, which
a new field takes from the behaviour before it, by rule.

The validators every config uses are here too (:func:`check_int`, :func:`check_positive`,
:func:`check_choice`, :func:`check_bool`), so an error reads the same wherever it is raised.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

__all__ = ["check_int", "check_positive", "check_fraction", "check_choice", "check_bool",
           "check_fields", "check_nested",
           "field_paths", "resolve", "flatten", "get", "merge", "build", "override", "normalize",
           "FLAT_FIELDS", "ADOPTED", "PREDATED", "defaults_era"]


# -----------------------------------------------------------------------------
# Validators
# -----------------------------------------------------------------------------

def check_int(name: str, value: Any, minimum: int = 0) -> int:
    """``value`` as an int >= ``minimum`` (not a bool), else ``ValueError`` naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        kind = "a positive int" if minimum == 1 else f"an int >= {minimum}"
        if minimum == 0:
            kind = "a non-negative int"
        raise ValueError(f"{name} must be {kind}; got {value!r}")
    return int(value)


def check_positive(name: str, value: Any, *, allow_zero: bool = False,
                   allow_inf: bool = False) -> float:
    """``value`` as a finite number > 0 (>= 0 with ``allow_zero``; inf with ``allow_inf``)."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.floating))
    if ok:
        v = float(value)
        ok = (math.isfinite(v) or (allow_inf and v == math.inf)) and (v > 0 or (allow_zero and v == 0))
    if not ok:
        kind = "a finite number " + (">= 0" if allow_zero else "> 0") + (" (or inf)" if allow_inf else "")
        raise ValueError(f"{name} must be {kind}; got {value!r}")
    return float(value)


def check_fraction(name: str, value: Any, *, low_open: bool = True) -> float:
    """``value`` in (0, 1] (``low_open``) or [0, 1)."""
    ok = not isinstance(value, bool) and isinstance(value, (int, float, np.floating)) \
        and ((0 < value <= 1) if low_open else (0 <= value < 1))
    if not ok:
        raise ValueError(f"{name} must lie in {'(0, 1]' if low_open else '[0, 1)'}; got {value!r}")
    return float(value)


def check_choice(name: str, value: Any, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``, else ``ValueError`` listing them."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {list(choices)}; got {value!r}")
    return value


def check_bool(name: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise TypeError(f"{name} must be a bool; got {value!r}")
    return value


def check_fields(config: Any, *, counts: Sequence[str] = (), sizes: Sequence[str] = (),
                 positive: Sequence[str] = (), fractions: Sequence[str] = (),
                 discounts: Sequence[str] = (), choices: Mapping[str, Sequence[str]] | None = None,
                 flags: Sequence[str] = (), optional_sizes: Sequence[str] = (),
                 layers: Sequence[str] = ()) -> None:
    """Validate a config's fields by kind, the one table every config's ``__post_init__`` fills:
    ``counts`` ints >= 0, ``sizes`` ints >= 1 (``optional_sizes`` may be ``None``), ``positive``
    finite numbers > 0, ``fractions`` in (0, 1], ``discounts`` in [0, 1), ``choices`` names,
    ``flags`` bools; ``layers`` (hidden sizes) become tuples of ints."""
    for name in counts:
        check_int(name, getattr(config, name), 0)
    for name in sizes:
        check_int(name, getattr(config, name), 1)
    for name in optional_sizes:
        if getattr(config, name) is not None:
            check_int(name, getattr(config, name), 1)
    for name in positive:
        check_positive(name, getattr(config, name))
    for name in fractions:
        check_fraction(name, getattr(config, name))
    for name in discounts:
        check_fraction(name, getattr(config, name), low_open=False)
    for name, valid in (choices or {}).items():
        check_choice(name, getattr(config, name), valid)
    for name in flags:
        check_bool(name, getattr(config, name))
    for name in layers:
        object.__setattr__(config, name, tuple(check_int(f"{name} entry", h, 1)
                                               for h in getattr(config, name)))


def check_nested(config: Any, **classes: type) -> None:
    """In a frozen config's ``__post_init__``: each field named in ``classes`` holds an instance
    of its class; a dict (from ``config.json``) is converted, anything else is a ``TypeError``."""
    for name, cls in classes.items():
        value = getattr(config, name)
        if isinstance(value, Mapping):
            object.__setattr__(config, name, cls(**value))
        elif not isinstance(value, cls):
            raise TypeError(f"{name} must be a {cls.__name__} or a dict; got {value!r}")


# -----------------------------------------------------------------------------
# Paths
# -----------------------------------------------------------------------------

def _nested(cls) -> dict[str, type]:
    """``{field: dataclass}`` of the fields of ``cls`` whose default is a dataclass instance."""
    out = {}
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            out[f.name] = type(default)
    return out


def field_paths(cls) -> tuple[str, ...]:
    """Every leaf field of the config class ``cls`` as a dotted path, in field order."""
    nested = _nested(cls)
    paths: list[str] = []
    for f in dataclasses.fields(cls):
        if f.name in nested:
            paths.extend(f"{f.name}.{p}" for p in field_paths(nested[f.name]))
        else:
            paths.append(f.name)
    return tuple(paths)


def _groups(cls, prefix: str = "") -> tuple[str, ...]:
    """The paths of the nested configs of ``cls`` (``"mstep"``, ``"attack"``, ...)."""
    out: list[str] = []
    for name, inner in _nested(cls).items():
        out.append(prefix + name)
        out.extend(_groups(inner, prefix + name + "."))
    return tuple(out)


def resolve(cls, key: str) -> str:
    """The full path of ``key`` in ``cls``: a path, a nested config's path (``"mstep"``, whose
    value is then a whole config or dict), or a bare name of exactly one nested field."""
    if not isinstance(key, str):
        raise TypeError(f"a config field is named by a string; got {key!r}")
    paths = field_paths(cls)
    if key in paths or key in _groups(cls):
        return key
    matches = [p for p in paths if p.rsplit(".", 1)[-1] == key]
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise ValueError(f"config field {key!r} of {cls.__name__} is ambiguous; write one of "
                         f"{matches}")
    raise ValueError(f"unknown config field {key!r} of {cls.__name__}; valid fields are "
                     f"{list(paths)}")


def flatten(config: Any) -> dict[str, Any]:
    """``{path: value}`` of a config instance (leaves only)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            out.update({f"{f.name}.{k}": v for k, v in flatten(value).items()})
        else:
            out[f.name] = value
    return out


def get(values: Mapping[str, Any], path: str, default: Any = None) -> Any:
    """The value at ``path`` of a nested config dict (e.g. a ``config.json``), or ``default``."""
    node: Any = values
    for part in path.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return default
        node = node[part]
    return node


def _unflatten(cls, values: Mapping[str, Any]) -> dict[str, Any]:
    """``{path: value}`` -> the nested keyword dict of ``cls``, paths resolved."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        path = resolve(cls, key)
        if path in _groups(cls):            # a whole nested config: its leaves
            if dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            if not isinstance(value, Mapping):
                raise TypeError(f"{path} of {cls.__name__} takes a config or a dict; got {value!r}")
            for leaf, v in _flat_dict(value).items():
                _put(out, f"{path}.{leaf}".split("."), v)
            continue
        _put(out, path.split("."), value)
    return out


def _flat_dict(values: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in values.items():
        if isinstance(v, Mapping):
            out.update(_flat_dict(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def _put(out: dict[str, Any], parts: list[str], value: Any) -> None:
    node = out
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value


def _construct(cls, kwargs: Mapping[str, Any], base: Any = None):
    """``cls(**kwargs)`` with nested dicts built into their dataclasses, on top of ``base``."""
    nested = _nested(cls)
    fields = {}
    for name, value in kwargs.items():
        if name in nested and isinstance(value, Mapping):
            inner = getattr(base, name) if base is not None else None
            value = _construct(nested[name], value, inner)
        fields[name] = value
    if base is not None:
        return dataclasses.replace(base, **fields)
    return cls(**fields)


def merge(cls, *layers: Mapping[str, Any]) -> dict[str, Any]:
    """``{path: value}`` of ``layers`` applied in order (later wins, also over a whole
    nested config given earlier), keys resolved by :func:`resolve`."""
    out: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            path = resolve(cls, key)
            out.pop(path, None)             # re-insert: the order of `out` is the order applied
            out[path] = value
    return out


def build(cls, values: Mapping[str, Any]):
    """An instance of ``cls`` from ``{path: value}`` (paths of :func:`field_paths`, or bare
    names :func:`resolve` accepts). Nested configs start from their defaults."""
    return _construct(cls, _unflatten(cls, values))


def override(config: Any, values: Mapping[str, Any]):
    """``config`` with the fields at ``values``' paths replaced (validated again)."""
    if not values:
        return config
    return _construct(type(config), _unflatten(type(config), values), base=config)


# -----------------------------------------------------------------------------
# Records written when the configs were flat
# -----------------------------------------------------------------------------

_ATTACK = {"epsilon": "attack.epsilon", "eps_start": "attack.start", "eps_ramp": "attack.ramp",
           "train_attack_steps": "attack.steps", "train_attack_lr": "attack.lr"}
FLAT_FIELDS: dict[str, dict[str, str]] = {
    "OffPolicyConfig": {
        **_ATTACK, "mstep_iterations": "mstep.iterations", "xi": "mstep.xi",
        "xi_cov": "mstep.xi_cov", "xi_adv": "mstep.xi_adv",
        "adversarial_mle_form": "mstep.adversarial_mle_form",
        "adversarial_kl_form": "mstep.adversarial_kl_form",
        "adversarial_stop_gradient": "mstep.stop_gradient",
        "lr_beta_tilde": "mstep.lr_beta_tilde", "beta_tilde_max": "mstep.beta_tilde_max",
        "max_grad_norm": "mstep.max_grad_norm",
        "beta_tilde_schedule": "mstep.beta_tilde_schedule",
        "beta_tilde_value": "mstep.beta_tilde_value", "beta_tilde_every": "mstep.beta_tilde_every"},
    "OnPolicyConfig": dict(_ATTACK),
}
"""Old flat field -> its path today, per config class (the fields that moved into ``mstep``
and ``attack``)."""

# -----------------------------------------------------------------------------
# Defaults adopted after measurement, and what a record meant before a field existed
# -----------------------------------------------------------------------------

ADOPTED: dict[str, Any] = {
    # the SAFER diagnosis (docs/offpolicy_findings.md, "SAFER diagnosis"):
    # pi_theta_i held for an epoch, for every off-policy method (the controls share it) ...
    "anchor": "epoch",
    # ... and beta-tilde of Eq. (62) a fixed weight, not the dual variable of Eq. (65)
    "mstep.beta_tilde_schedule": "fixed",
    "mstep.beta_tilde_value": 0.64,
    # speed levers (BENCHMARKS.md): the M-step from the particles' moments, fused Adam
    "mstep.loss_impl": "fused",
    "fused_adam": True,
}
"""The off-policy defaults chosen by measurement rather than read from the paper, by
:class:`~safer_lit.offpolicy.OffPolicyConfig` path. The dataclasses take these fields' defaults
from here, so a change of choice is one line; a record written before a change keeps its
meaning through :data:`PREDATED`."""

PREDATED: dict[str, dict[str, Any]] = {
    "OffPolicyConfig": {
        "anchor": "update",                     # pi_theta_i <- pi_theta before every update
        "mstep.beta_tilde_schedule": "dual",    # Eq. (65)
        "mstep.beta_tilde_value": 0.64,         # unused under "dual"; the value it came with
        "mstep.loss_impl": "terms",             # term by term (safer_lit.networks)
        "fused_adam": False,                    # the foreach Adam
        # defaults that changed before records recorded them (the git history of mstep.py):
        # the literal Eq. (8) likelihood and KL, against pi_theta_i
        "mstep.adversarial_mle_form": "full",
        "mstep.adversarial_kl_form": "full",
        "mstep.stop_gradient": False,
    },
    "OnPolicyConfig": {},
}
"""What a record that lacks a field meant by it: the code's behaviour before the field existed,
per config class and path, for every field whose default has differed from that behaviour.
:func:`normalize` fills a missing field from here before the defaults. The rule: a new field
gets the old behaviour as its default; when a default later changes (:data:`ADOPTED`), the
old behaviour is entered here in the same commit, so no record is re-read as the new one.

A meaning that depended on when a record was written, not on the field alone, cannot be a row
here: such records carry the value in their ``config.json`` (``results/archive/README.md``).
A behaviour that changed without a field is in no record."""


def defaults_era(cls_name: str, values: Mapping[str, Any], ignore: Sequence[str] = ()
                 ) -> str | None:
    """Which defaults a config in today's shape (``values``, e.g. :func:`safer_lit.runs.read_config`)
    was trained at: ``"adopted"`` when every path of :data:`ADOPTED` holds its adopted value,
    ``"predated"`` when every one holds its :data:`PREDATED` value, else ``"neither"``; None for a
    config class that :data:`ADOPTED` does not cover (the on-policy learner). Paths of
    ``ignore`` (of :data:`ADOPTED`) are not compared: the knob a table varies, such as
    ``mstep.beta_tilde_value`` in Table 7 at the adopted defaults."""
    if cls_name not in PREDATED:
        raise ValueError(f"config class {cls_name!r} is not one of {sorted(PREDATED)}")
    if isinstance(ignore, str):
        ignore = (ignore,)
    unknown = [p for p in ignore if p not in ADOPTED]
    if unknown:
        raise ValueError(f"ignore names {unknown}, not paths of ADOPTED: {list(ADOPTED)}")
    old = PREDATED[cls_name]
    if not all(path in old for path in ADOPTED):
        return None
    paths = [p for p in ADOPTED if p not in ignore]
    if all(get(values, path) == ADOPTED[path] for path in paths):
        return "adopted"
    if all(get(values, path) == old[path] for path in paths):
        return "predated"
    return "neither"


_OLD_MSTEP = {"vanilla": {}, "full": {"adversarial_mle": True, "adversarial_kl": True},
              "without_vm": {"vanilla_step": False, "adversarial_mle": True, "adversarial_kl": True},
              "without_kl": {"adversarial_mle": True}, "without_mle": {"adversarial_kl": True}}
_UNCAPPED = ("beta_max", "beta_mean_max", "beta_cov_max", "beta_tilde_max")


def _defaults(cls) -> dict[str, Any]:
    """The nested dict of ``cls``'s defaults (fields without one are left out)."""
    nested = _nested(cls)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name in nested:
            out[f.name] = _defaults(nested[f.name])
        elif f.default is not dataclasses.MISSING:
            out[f.name] = f.default
    return out


def _fill(values: dict[str, Any], defaults: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(values)
    for key, default in defaults.items():
        if key not in out:
            out[key] = _fill({}, default) if isinstance(default, Mapping) else default
        elif isinstance(default, Mapping) and isinstance(out[key], Mapping):
            out[key] = _fill(dict(out[key]), default)
    return out


def normalize(cls, values: Mapping[str, Any]) -> dict[str, Any]:
    """A ``config.json`` dict of ``cls`` in today's nested shape, every field present.

    An old flat dict is migrated: the fields of :data:`FLAT_FIELDS` move to their paths;
    the off-policy ``mstep`` variant name (``"vanilla"``, ``"full"``, ``"without_vm"``, ...)
    becomes the M-step's switches; ``multiplier_caps="none"`` becomes infinite caps.
    A field the record lacks reads as what the code did before the field existed: its
    :data:`PREDATED` value if it has one (a default that changed since), else its default
    (which by rule was the old behaviour when the field came). A record with every field is
    returned as it is.
    """
    values = dict(values)
    moved = FLAT_FIELDS.get(cls.__name__, {})
    nested: dict[str, Any] = {k: dict(v) for k, v in values.items() if isinstance(v, Mapping)}
    flat = {k: v for k, v in values.items() if not isinstance(v, Mapping)}
    if isinstance(flat.get("mstep"), str):                       # the old variant name
        nested.setdefault("mstep", {}).update(_OLD_MSTEP[flat.pop("mstep")])
    for old, path in moved.items():
        if old in flat:
            group, leaf = path.split(".")
            nested.setdefault(group, {})[leaf] = flat.pop(old)
    if flat.pop("multiplier_caps", "public") == "none":          # after the moves: it wins
        nested.setdefault("mstep", {}).update({k: math.inf for k in _UNCAPPED})
    before = {}
    for path, value in PREDATED.get(cls.__name__, {}).items():
        _put(before, path.split("."), value)
    return _fill(_fill({**flat, **nested}, before), _defaults(cls))
