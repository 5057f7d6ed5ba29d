"""Shared set-up of the benchmark scripts (not a benchmark itself: ``make bench`` skips ``_*.py``).

One thread everywhere, the peer's matched settings (FSRL's CVPO, ``docs/public_code.md``), and a learner
with a filled replay buffer and a few updates behind it, so that the critics are
no longer at their initialisation when an update or an attack is timed.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("SAFER_LIT_QUIET", "1")

import datetime  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

TASK = "ball-circle"
MATCHED = dict(particles=32, batch_size=256, updates_per_step=0.2, hidden_sizes=(128, 128),
               update_after=1000, torch_threads=1)
"""The settings at which the FSRL peer is run and matched (K, N, updates per step, nets)."""


def machine_line(what: str, t0: float) -> str:
    """The header every benchmark prints: date, machine, threads, load, wall time."""
    return (f"# {datetime.date.today()} | {platform.processor() or platform.machine()} | "
            f"nproc {os.cpu_count()} | 1 thread | torch {torch.__version__} | {what} | "
            f"load average (1 min) at the end {os.getloadavg()[0]:.2f} | "
            f"{time.perf_counter() - t0:.0f} s in all")


def warm_learner(method: str, env_steps: int = 2000, updates: int = 20, seed: int = 0):
    """An :class:`~safer_lit.offpolicy.OffPolicyLearner` at :data:`MATCHED` (``small`` budget
    otherwise) after ``env_steps`` of collection and ``updates`` updates."""
    from safer_lit import offpolicy
    from safer_lit.budgets import get_budget

    config = offpolicy.make_config(method, TASK, seed, get_budget("small"), epochs=10, **MATCHED)
    torch.set_num_threads(1)
    learner = offpolicy.OffPolicyLearner(config)
    while learner.env_steps < env_steps:
        learner.collect(0.0)
    for _ in range(updates):
        learner.update(config.attack.epsilon)
    return learner


def median_ms(xs: list[float]) -> str:
    return f"{1e3 * statistics.median(xs):.2f}"
