"""Every method of the paper's tables, mapped to the learner that trains it.

The off-policy methods (SAFER, the CVPO family and the Table 3 ablations; Algorithms 2 and
6) are :mod:`safer_lit.offpolicy`; the on-policy baselines (PPOL, SA-PPOL, SA-PPOL(MC),
ADV-PPOL; Algorithms 4-5) are :mod:`safer_lit.onpolicy`. Both modules have the same face:
``METHODS``, ``make_config``, ``run_path``, ``train`` and ``load_agent``, so a sweep, a report
or a notebook follows a method to its config through :data:`LEARNERS` alone.
"""

from __future__ import annotations

from types import ModuleType

from safer_lit import offpolicy, onpolicy

__all__ = ["LEARNERS", "METHOD_NAMES", "learner", "config_class"]

LEARNERS: dict[str, ModuleType] = {**{m: offpolicy for m in offpolicy.METHODS},
                                   **{m: onpolicy for m in onpolicy.METHODS}}
"""Method -> the learner module that trains it."""
METHOD_NAMES: tuple[str, ...] = tuple(LEARNERS)


def learner(method: str) -> ModuleType:
    """The learner module of ``method``; an unknown name raises ``ValueError`` listing them all."""
    if not isinstance(method, str) or method not in LEARNERS:
        raise ValueError(f"unknown method {method!r}; valid methods are {list(METHOD_NAMES)}")
    return LEARNERS[method]


def config_class(method: str) -> type:
    """The config dataclass of ``method``'s learner (``OffPolicyConfig`` / ``OnPolicyConfig``)."""
    module = learner(method)
    return module.OffPolicyConfig if module is offpolicy else module.OnPolicyConfig
