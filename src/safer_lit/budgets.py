"""Compute budgets as data: ``smoke`` (CI), ``small`` (a laptop) and ``paper``.

Every notebook has one papermill ``parameters`` cell whose first line is
``BUDGET = "small"``. The notebook then calls :func:`from_parameters` and reads
every size it needs from the returned :class:`Budget`; no notebook hard-codes a
size. The ``paper`` budget is the paper's own protocol (Table 4 for training,
50 evaluation episodes x 5 seeds for Tables 2 and 5); ``small`` gives results in
minutes on 2 cores; ``smoke`` runs in seconds and only checks that the code
paths execute for real.

Fields are grouped by the notebook that reads them. A later notebook adds its
fields here, so the three budgets stay side by side in one table. A budget sizes the
training runs as **config overrides by field path** (``offpolicy``, ``onpolicy`` and their
per-task rows, :mod:`safer_lit.configs`): the same names the configs have, so a
hyperparameter has one name wherever it is set.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

__all__ = ["Budget", "BUDGETS", "BUDGET_NAMES", "DEFAULT_BUDGET", "get_budget",
           "from_parameters", "check_type"]


@dataclass(frozen=True)
class Budget:
    """Sizes of one compute budget. Each field says what it sizes."""

    name: str
    """``smoke``, ``small`` or ``paper``."""
    description: str
    """One line on where this budget is meant to run."""
    seeds: tuple[int, ...]
    """Seeds of the experiments that average over seeds (the paper uses 5)."""
    tasks: tuple[str, ...]
    """Tasks of :data:`safer_lit.envs.TASKS` the budget's experiments run on."""
    eval_episodes: int
    """Evaluation episodes per seed and setting (natural / MC / MR); paper: 50."""

    # -- 01_cmdp -------------------------------------------------------------
    demo_episodes: int
    """Scripted/random episodes per task in the environment tour of ``01_cmdp``."""
    demo_max_steps: int | None
    """Cap on the steps of each demo episode; ``None`` runs the paper horizon."""
    tabular_states: int
    """States of the toy tabular CMDP enumerated in ``01_cmdp``."""
    tabular_actions: int
    """Actions of the toy tabular CMDP (``actions ** states`` deterministic policies)."""

    # -- 02_estep_dual -------------------------------------------------------
    estep_states: int
    """States N of the random E-step instances solved three ways."""
    estep_particles: int
    """Sampled actions K per state (Table 4: 32 or 64)."""
    estep_instances: int
    """Random instances on which the fast solver is compared with cvxpy."""
    estep_timing_repeats: int
    """Repeats per timing measurement in the E-step timing table."""

    # -- 03_theory_bounds ----------------------------------------------------
    theory_instances: int
    """Random tabular CMDPs on which every inequality is checked."""

    # -- 04_attacks / 05_main_results / training -----------------------------
    offpolicy: Mapping[str, Any]
    """Overrides of every off-policy run's config (``safer_lit.offpolicy``), keyed by field
    path (``"epochs"``, ``"attack.steps"``, ``"mstep.xi"``); a path left out keeps Table 4's
    value or the config's default (the ``paper`` budget overrides nothing)."""
    offpolicy_tasks: Mapping[str, Mapping[str, Any]]
    """Per-task overrides on top of :attr:`offpolicy` (task -> path -> value)."""
    train_methods: tuple[str, ...]
    """Off-policy methods of Table 2 trained in ``05_main_results`` (keys of ``offpolicy.METHODS``)."""
    train_seeds: tuple[int, ...]
    """Seeds of the training runs in ``04_attacks`` (the first) / ``05_main_results`` (all)."""
    train_tasks: tuple[str, ...]
    """Tasks of the training runs in ``04_attacks`` (the first) / ``05_main_results`` (all)."""
    eval_attack_steps: int
    """Gradient steps of the MC/MR attack at evaluation (B.3.2: 200, lr 0.2)."""
    eval_envs: int
    """Evaluation envs run in lockstep, so the attack is batched across episodes."""
    attack_eps_scales: tuple[float, ...]
    """Multiples of the task's epsilon swept in ``04_attacks``."""

    # -- 07_training_cost: the on-policy baselines (safer_lit.onpolicy) ----------
    onpolicy_methods: tuple[str, ...]
    """On-policy methods trained in ``07_training_cost`` (keys of ``onpolicy.METHODS``)."""
    onpolicy: Mapping[str, Any]
    """Overrides of every on-policy run's config (``safer_lit.onpolicy``), by field path
    (``"steps_per_epoch"``, ``"ppo.actor_iters"``, ``"attack.steps"``)."""
    onpolicy_tasks: Mapping[str, Mapping[str, Any]]
    """Per-task overrides on top of :attr:`onpolicy`."""

    def __post_init__(self):
        for name in ("offpolicy_tasks", "onpolicy_tasks"):
            unknown = sorted(set(getattr(self, name)) - set(_ALL_TASKS))
            if unknown:
                raise ValueError(f"{name} of budget {self.name!r} names unknown tasks {unknown}; "
                                 f"valid tasks are {list(_ALL_TASKS)}")

    def offpolicy_for(self, task: str) -> dict[str, Any]:
        """The off-policy overrides of ``task``: :attr:`offpolicy`, then its per-task row."""
        return {**self.offpolicy, **self.offpolicy_tasks.get(task, {})}

    def onpolicy_for(self, task: str) -> dict[str, Any]:
        """The on-policy overrides of ``task``: :attr:`onpolicy`, then its per-task row."""
        return {**self.onpolicy, **self.onpolicy_tasks.get(task, {})}

    def to_dict(self) -> dict[str, Any]:
        """Plain-data view, for ``config.json`` files and tables."""
        return dataclasses.asdict(self)


_ALL_TASKS = ("ball-circle", "car-circle", "drone-run", "ant-run")

BUDGETS: dict[str, Budget] = {
    "smoke": Budget(
        name="smoke",
        description="seconds per notebook; CI checks that every code path runs",
        seeds=(0,),
        tasks=("ball-circle",),
        eval_episodes=1,
        demo_episodes=1,
        demo_max_steps=20,
        tabular_states=3,
        tabular_actions=2,
        estep_states=8,
        estep_particles=8,
        estep_instances=3,
        estep_timing_repeats=2,
        theory_instances=20,
        offpolicy={"epochs": 2, "episodes_per_epoch": 1, "hidden_sizes": (32, 32),
                   "batch_size": 32, "particles": 8, "updates_per_step": 0.02,
                   "update_after": 100, "attack.steps": 3, "attack.start": 0, "attack.ramp": 1},
        offpolicy_tasks={},
        train_methods=("cvpo-vanilla", "safer"), train_seeds=(0,), train_tasks=("ball-circle",),
        eval_attack_steps=5, eval_envs=1, attack_eps_scales=(0.0, 1.0),
        onpolicy_methods=("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"),
        onpolicy={"epochs": 2, "steps_per_epoch": 400, "n_envs": 2, "hidden_sizes": (32, 32),
                  "q_hidden_sizes": (32, 32), "ppo.actor_iters": 5, "ppo.critic_iters": 5,
                  "q_updates_per_step": 0.02, "attack.steps": 3, "mad_steps": 5,
                  "attack.start": 0, "attack.ramp": 1},
        onpolicy_tasks={},
    ),
    "small": Budget(
        name="small",
        description="minutes per notebook on a 2-core laptop",
        seeds=(0, 1, 2),
        tasks=_ALL_TASKS,
        eval_episodes=10,
        demo_episodes=1,
        demo_max_steps=None,
        tabular_states=4,
        tabular_actions=2,
        estep_states=64,
        estep_particles=32,
        estep_instances=20,
        estep_timing_repeats=5,
        theory_instances=200,
        offpolicy={"epochs": 150, "episodes_per_epoch": 5, "hidden_sizes": (128, 128),
                   "batch_size": 256, "particles": 32, "updates_per_step": 0.1,
                   "update_after": 1000, "attack.steps": 10,
                   # T_s/T_i = 0/100 of 150 epochs: the SAFER diagnosis ran and chose at
                   # this schedule (docs/offpolicy_findings.md); rsrl's defaults are 0/100
                   "attack.start": 0, "attack.ramp": 100},
        # per-task epochs, each the first evaluated epoch E at which CVPO-vanilla's natural
        # reward was half the paper's at cost <= 5, at E and at E + 25, or the calibration's
        # length where no E did (Drone-Run; the rule and the calibration runs:
        # docs/offpolicy_findings.md, "Per-task epochs at small")
        offpolicy_tasks={"car-circle": {"epochs": 225}, "drone-run": {"epochs": 400}},
        train_methods=("cvpo-vanilla", "cvpo-random", "adv-cvpo", "safer", "adv-em-cvpo"),
        train_seeds=(0, 1, 2), train_tasks=("ball-circle",),
        eval_attack_steps=200, eval_envs=10, attack_eps_scales=(0.0, 0.5, 1.0, 2.0),
        onpolicy_methods=("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"),
        onpolicy={"epochs": 100, "steps_per_epoch": 10_000, "n_envs": 10,
                  "hidden_sizes": (128, 128), "q_hidden_sizes": (128, 128),
                  "ppo.actor_iters": 80, "ppo.critic_iters": 80, "q_updates_per_step": 0.02,
                  "attack.steps": 10, "mad_steps": 20, "attack.start": 10, "attack.ramp": 40},
        onpolicy_tasks={},
    ),
    "paper": Budget(
        name="paper",
        description="the paper's protocol (Table 4; 50 episodes x 5 seeds); a cluster",
        seeds=(0, 1, 2, 3, 4),
        tasks=_ALL_TASKS,
        eval_episodes=50,
        demo_episodes=3,
        demo_max_steps=None,
        tabular_states=5,
        tabular_actions=3,
        estep_states=256,
        estep_particles=32,
        estep_instances=100,
        estep_timing_repeats=20,
        theory_instances=1000,
        offpolicy={}, offpolicy_tasks={},
        train_methods=("cvpo-vanilla", "cvpo-random", "adv-cvpo", "safer", "adv-em-cvpo"),
        train_seeds=(0, 1, 2, 3, 4), train_tasks=_ALL_TASKS,
        eval_attack_steps=200, eval_envs=10, attack_eps_scales=(0.0, 0.5, 1.0, 1.5, 2.0),
        onpolicy_methods=("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"),
        onpolicy={}, onpolicy_tasks={},
    ),
}

BUDGET_NAMES: tuple[str, ...] = tuple(BUDGETS)
DEFAULT_BUDGET = "small"


def get_budget(name: str) -> Budget:
    """Return the budget called ``name``; unknown names raise ``ValueError``."""
    if not isinstance(name, str):
        raise TypeError(f"budget must be a string, one of {list(BUDGET_NAMES)}; "
                        f"got {name!r} of type {type(name).__name__}")
    try:
        return BUDGETS[name]
    except KeyError:
        raise ValueError(f"unknown budget {name!r}; valid budgets are "
                         f"{list(BUDGET_NAMES)}") from None


def check_type(name: str, value: Any, expected: type | tuple[type, ...]) -> Any:
    """Reject a notebook parameter of the wrong type, naming it and the type wanted.

    papermill injects parameters as literals, so ``SEED="0"`` arrives as a
    string; this turns that into a clear ``TypeError`` at the top of the notebook
    instead of a puzzling failure twenty cells later. ``bool`` is not accepted
    where ``int`` is asked for.
    """
    wanted = expected if isinstance(expected, tuple) else (expected,)
    is_bool = isinstance(value, bool)
    ok = isinstance(value, wanted) and not (is_bool and bool not in wanted)
    if not ok:
        names = " or ".join(t.__name__ for t in wanted)
        raise TypeError(f"notebook parameter {name} must be {names}; "
                        f"got {value!r} of type {type(value).__name__}")
    return value


def from_parameters(BUDGET: str, SEED: int = 0, **extra: Any) -> Budget:  # noqa: N803
    """Validate a notebook's ``parameters`` cell and return its :class:`Budget`.

    ``BUDGET`` must name a budget and ``SEED`` must be a non-negative int.
    Further parameters are passed as ``NAME=(value, type)`` pairs and are
    type-checked the same way.
    """
    check_type("BUDGET", BUDGET, str)
    budget = get_budget(BUDGET)
    check_type("SEED", SEED, int)
    if SEED < 0:
        raise ValueError(f"notebook parameter SEED must be >= 0; got {SEED}")
    for key, spec in extra.items():
        if not (isinstance(spec, tuple) and len(spec) == 2):
            raise TypeError(f"extra parameter {key} must be given as (value, type)")
        check_type(key, *spec)
    return budget
