r"""Table 4 of the paper as data: the hyperparameters of every baseline, per task.

Two tables, the two halves of Table 4 (Appendix B.3.2):

* :data:`OFF_POLICY`, the right half: CVPO-vanilla, CVPO-random, ADV-CVPO,
  ADV-EM-CVPO and SAFER share it (B.3.2: "We use the same minibatch size, rollout
  length, cost limit, perturbation eps, and hyperparameters of the attackers for
  the off-policy baselines for fair comparison").
* :data:`ON_POLICY`, the left half (PPO-Lagrangian, SA-PPOL, ADV-PPOL), kept
  here so that the whole of Table 4 lives in one place.

Shared facts (horizon, cost limit 5, epsilon) are not repeated: they are in
:data:`safer_lit.envs.TASKS`, and :func:`off_policy` checks that the two agree.

Reading Table 4's off-policy "batch size" (50,000 / 80,000 / 20,000 / 80,000)
-----------------------------------------------------------------------------
For an off-policy learner a "batch" of tens of thousands of transitions is
neither the minibatch N of Algorithm 2 (line 4) nor a plausible number of env
steps per epoch: 900 epochs x 50,000 steps would be 45M steps on Ball-Circle,
while the same group's FSRL CVPO reaches ~690 reward at 0.8M steps. We read it
as the **replay-buffer capacity** |D|, for three reasons:

1. B.3.2 says the off-policy baselines use *the same minibatch size* as the
   on-policy ones, i.e. Table 4's on-policy "minibatch size" **300** is the
   off-policy N. That leaves "batch size" as the only sample-count left to
   name, and the one missing from the right half is the buffer size.
2. The public code of the group (rsrl's off-policy base, `docs/public_code.md`) has a
   ``buffer_size`` of the same order and collects a few *episodes* per epoch,
   not tens of thousands of steps.
3. It gives plausible totals: with :data:`EPISODES_PER_EPOCH` = 5 episodes of
   200 steps, Ball-Circle's 900 epochs are 0.9M env steps, the scale at which
   FSRL's CVPO has converged on that task.

``episodes_per_epoch`` (Algorithm 2's "rollouts number B") and the number of
gradient updates per env step are not in Table 4; both are explicit fields of
:class:`safer_lit.offpolicy.OffPolicyConfig`, with the values and reasons there.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from safer_lit.envs import TASK_NAMES, get_task

__all__ = ["OffPolicyPreset", "OnPolicyPreset", "OFF_POLICY", "ON_POLICY",
           "off_policy", "on_policy", "MINIBATCH_SIZE", "EPISODES_PER_EPOCH", "table4"]

MINIBATCH_SIZE = 300
"""N, the minibatch of Algorithm 2, line 4 (Table 4 on-policy "minibatch size"; B.3.2: shared)."""

EPISODES_PER_EPOCH = 5
"""Rollouts B per epoch (Algorithm 2, line 3); not in Table 4, see the module docstring."""


@dataclass(frozen=True)
class OffPolicyPreset:
    """One column of Table 4 (right half): the off-policy baselines and SAFER."""

    task: str
    """Task name of :data:`safer_lit.envs.TASKS`."""
    epochs: int
    """"training epoch"."""
    buffer_size: int
    """"batch size", read as the replay-buffer capacity |D| (module docstring)."""
    particles: int
    """"particle size" K: actions sampled per state in the E-step (Algorithm 2, line 10)."""
    mstep_iterations: int
    """"M-step iterations" M (Algorithm 2, line 18)."""
    delta: float
    """"E-step KL threshold delta", Eq. (4)."""
    xi: float
    """"VM-step KL threshold xi", Eq. (7); the mean bound of the decoupled KL (``safer_lit.mstep``)."""
    xi_adv: float
    r""""KL threshold in Eq. (8)" $\tilde\xi$ (printed as zeta in Table 4)."""
    actor_lr: float
    """"actor learning rate" alpha_theta."""
    critic_lr: float
    """"critic learning rate" alpha_c."""
    batch_size: int = MINIBATCH_SIZE
    """Minibatch N (Table 4 left half, shared per B.3.2)."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class OnPolicyPreset:
    """One column of Table 4 (left half): PPO-Lagrangian, SA-PPOL, ADV-PPOL."""

    task: str
    """Task name."""
    epochs: int
    """"training epoch"."""
    batch_size: int
    """"batch size": env steps collected per epoch."""
    minibatch_size: int
    """"minibatch size"."""
    actor_steps: int
    """"actor optimization step" per epoch."""
    actor_lr: float
    """"actor learning rate"."""
    critic_lr: float
    """"critic learning rate"."""

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


OFF_POLICY: dict[str, OffPolicyPreset] = {p.task: p for p in (
    OffPolicyPreset("ball-circle", epochs=900, buffer_size=50_000, particles=32, mstep_iterations=6,
                    delta=0.05, xi=0.02, xi_adv=0.05, actor_lr=0.002, critic_lr=0.001),
    OffPolicyPreset("car-circle", epochs=700, buffer_size=80_000, particles=32, mstep_iterations=15,
                    delta=0.1, xi=0.01, xi_adv=0.012, actor_lr=0.002, critic_lr=0.001),
    OffPolicyPreset("drone-run", epochs=700, buffer_size=20_000, particles=32, mstep_iterations=6,
                    delta=0.01, xi=0.0008, xi_adv=0.06, actor_lr=0.001, critic_lr=0.001),
    OffPolicyPreset("ant-run", epochs=600, buffer_size=80_000, particles=64, mstep_iterations=8,
                    delta=0.1, xi=0.05, xi_adv=0.06, actor_lr=0.001, critic_lr=0.001),
)}
"""Table 4, right half, keyed by task."""

ON_POLICY: dict[str, OnPolicyPreset] = {p.task: p for p in (
    OnPolicyPreset("ball-circle", 300, 45_000, 300, 80, 0.0005, 0.001),
    OnPolicyPreset("car-circle", 500, 45_000, 300, 80, 0.0003, 0.001),
    OnPolicyPreset("drone-run", 250, 60_000, 300, 80, 0.0003, 0.001),
    OnPolicyPreset("ant-run", 250, 60_000, 300, 160, 0.0005, 0.001),
)}
"""Table 4, left half, keyed by task."""

assert tuple(OFF_POLICY) == TASK_NAMES and tuple(ON_POLICY) == TASK_NAMES


def off_policy(task: str) -> OffPolicyPreset:
    """The off-policy column of Table 4 for ``task``; unknown tasks raise ``ValueError``."""
    get_task(task)
    return OFF_POLICY[task]


def on_policy(task: str) -> OnPolicyPreset:
    """The on-policy column of Table 4 for ``task``; unknown tasks raise ``ValueError``."""
    get_task(task)
    return ON_POLICY[task]


def table4():
    """Table 4 as a pandas DataFrame (rows: parameters, columns: tasks), both halves,
    with the shared task facts (rollout length, cost limit, perturbation) from ``envs.TASKS``."""
    import pandas as pd

    rows: dict[str, dict[str, Any]] = {}
    for task in TASK_NAMES:
        spec, off, on = get_task(task), OFF_POLICY[task], ON_POLICY[task]
        col = {"rollout length": spec.horizon, "cost limit": spec.cost_limit,
               "perturbation epsilon": spec.epsilon}
        col.update({f"on-policy {k.replace('_', ' ')}": v for k, v in on.to_dict().items()
                    if k != "task"})
        col.update({f"off-policy {k.replace('_', ' ')}": v for k, v in off.to_dict().items()
                    if k != "task"})
        rows[spec.paper_name] = col
    return pd.DataFrame(rows)
