"""Compute budgets as data: ``smoke`` (CI), ``small`` (a laptop) and ``paper``.

Every notebook has one papermill ``parameters`` cell whose first line is
``BUDGET = "small"``. The notebook then calls :func:`from_parameters` and reads
every size it needs from the returned :class:`Budget`; no notebook hard-codes a
size. The ``paper`` budget is the paper's own protocol (Table 4 for training,
50 evaluation episodes x 5 seeds for Tables 2 and 5); ``small`` gives results in
minutes on 2 cores; ``smoke`` runs in seconds and only checks that the code
paths execute for real.

Fields are grouped by the notebook that reads them. A later notebook adds its
fields here, so the three budgets stay side by side in one table.
"""

from __future__ import annotations

import dataclasses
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
    train_epochs: int | None
    """Training epochs of each off-policy run; ``None`` = Table 4 ("training epoch")."""
    train_episodes_per_epoch: int | None
    """Rollouts per epoch (Algorithm 2 line 3); ``None`` = ``presets.EPISODES_PER_EPOCH``."""
    train_hidden_sizes: tuple[int, ...] | None
    """Hidden layers of actor and critics; ``None`` = the paper's (256, 256) (B.3.2)."""
    train_batch_size: int | None
    """Minibatch N; ``None`` = Table 4's 300."""
    train_particles: int | None
    """E-step particles K; ``None`` = Table 4's."""
    train_updates_per_step: float | None
    """Gradient updates per env step; ``None`` = the learner's default 0.2 (FSRL's ratio)."""
    train_update_after: int | None
    """Env steps before the first update; ``None`` = the learner's default 1000."""
    train_attack_steps: int | None
    """Steps of SAFER's (and ADV-*'s) training-time MC attack; ``None`` = the paper's 200."""
    train_eps_start: int | None
    """T_s of Eq. (67) in epochs; ``None`` = the learner's default 0."""
    train_eps_ramp: int | None
    """T_i of Eq. (67) in epochs; ``None`` = the learner's default 100 (public code)."""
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

    # -- 07_training_cost: the on-policy baselines (safer_lit.agents) ---------
    onpolicy_methods: tuple[str, ...]
    """On-policy methods trained in ``07_training_cost`` (keys of ``agents.METHODS``)."""
    onpolicy_epochs: int | None
    """Training epochs of each on-policy run; ``None`` = Table 4 ("training epoch")."""
    onpolicy_steps_per_epoch: int | None
    """Env steps per epoch over all envs; ``None`` = Table 4's "batch size" (45,000 on Ball-Circle)."""
    onpolicy_n_envs: int | None
    """Envs in lockstep during rollouts; ``None`` = the learner's default 10."""
    onpolicy_hidden_sizes: tuple[int, ...] | None
    """Hidden layers of the actor, value and Q critics; ``None`` = the paper's (256, 256)."""
    onpolicy_actor_iters: int | None
    """Actor steps per epoch (before target-KL stopping); ``None`` = Table 4's."""
    onpolicy_critic_iters: int | None
    """Value-critic steps per epoch; ``None`` = 80 (public code)."""
    onpolicy_q_updates_per_step: float | None
    """TD steps of the Q critics per env step; ``None`` = the learner's default 0.02."""
    onpolicy_mad_steps: int | None
    """Steps of SA-PPOL's MAD attack; ``None`` = 60 (public code). The MC attack's steps are
    ``train_attack_steps``, shared with the off-policy runs."""
    onpolicy_eps_start: int | None
    """T_s of Eq. (67) for the on-policy runs; ``None`` = 0."""
    onpolicy_eps_ramp: int | None
    """T_i of Eq. (67) for the on-policy runs; ``None`` = 100 (public code)."""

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
        train_epochs=2, train_episodes_per_epoch=1, train_hidden_sizes=(32, 32),
        train_batch_size=32, train_particles=8, train_updates_per_step=0.02,
        train_update_after=100, train_attack_steps=3, train_eps_start=0, train_eps_ramp=1,
        train_methods=("cvpo-vanilla", "safer"), train_seeds=(0,), train_tasks=("ball-circle",),
        eval_attack_steps=5, eval_envs=1, attack_eps_scales=(0.0, 1.0),
        onpolicy_methods=("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"), onpolicy_epochs=2,
        onpolicy_steps_per_epoch=400, onpolicy_n_envs=2, onpolicy_hidden_sizes=(32, 32),
        onpolicy_actor_iters=5, onpolicy_critic_iters=5, onpolicy_q_updates_per_step=0.02,
        onpolicy_mad_steps=5, onpolicy_eps_start=0, onpolicy_eps_ramp=1,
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
        train_epochs=150, train_episodes_per_epoch=5, train_hidden_sizes=(128, 128),
        train_batch_size=256, train_particles=32, train_updates_per_step=0.1,
        train_update_after=1000, train_attack_steps=10, train_eps_start=10, train_eps_ramp=40,
        train_methods=("cvpo-vanilla", "cvpo-random", "adv-cvpo", "safer", "adv-em-cvpo"),
        train_seeds=(0, 1, 2), train_tasks=("ball-circle",),
        eval_attack_steps=200, eval_envs=10, attack_eps_scales=(0.0, 0.5, 1.0, 2.0),
        onpolicy_methods=("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"), onpolicy_epochs=100,
        onpolicy_steps_per_epoch=10_000, onpolicy_n_envs=10, onpolicy_hidden_sizes=(128, 128),
        onpolicy_actor_iters=80, onpolicy_critic_iters=80, onpolicy_q_updates_per_step=0.02,
        onpolicy_mad_steps=20, onpolicy_eps_start=10, onpolicy_eps_ramp=40,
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
        train_epochs=None, train_episodes_per_epoch=None, train_hidden_sizes=None,
        train_batch_size=None, train_particles=None, train_updates_per_step=None,
        train_update_after=None, train_attack_steps=None, train_eps_start=None,
        train_eps_ramp=None,
        train_methods=("cvpo-vanilla", "cvpo-random", "adv-cvpo", "safer", "adv-em-cvpo"),
        train_seeds=(0, 1, 2, 3, 4), train_tasks=_ALL_TASKS,
        eval_attack_steps=200, eval_envs=10, attack_eps_scales=(0.0, 0.5, 1.0, 1.5, 2.0),
        onpolicy_methods=("ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"), onpolicy_epochs=None,
        onpolicy_steps_per_epoch=None, onpolicy_n_envs=None, onpolicy_hidden_sizes=None,
        onpolicy_actor_iters=None, onpolicy_critic_iters=None, onpolicy_q_updates_per_step=None,
        onpolicy_mad_steps=None, onpolicy_eps_start=None, onpolicy_eps_ramp=None,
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
