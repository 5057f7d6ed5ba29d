"""The MC attack (Algorithm 3, Eq. 68) on a batch of Ball-Circle states: states/s.

    .venv/bin/python benchmarks/attack.py              # 5 repeats per setting
    .venv/bin/python benchmarks/attack.py --repeats 3

The attacked agent is a CVPO-vanilla learner at the peer's matched settings
(``_common.warm_learner``: (128, 128) networks, 2000 env steps, 20 updates), and the
batch is N = 256 states of its replay buffer, eps = 0.05 (Table 2's Ball-Circle
eps), lr 0.2. Settings:

* 200 steps with early stopping off (``eps_Q = 0``): the paper's evaluation attack,
  every state takes every step;
* 200 steps with Algorithm 3's early stopping (``eps_Q = eps_s = 1e-4``, the
  default): a state drops out of the batch once it stops moving;
* 10 steps with early stopping: SAFER's training attack at the ``small`` budget
  (``train_attack_steps``), once per update.

``steps taken`` is the length of the attack's trace minus one (the last step any
state took); states/s is N over the median wall time of one call.
"""

from __future__ import annotations

import _common

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from safer_lit.attacks import mc_attack  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402
from safer_lit.training import keep_heap  # noqa: E402

SETTINGS = {"200 steps, no early stop": dict(steps=200, eps_Q=0.0),
            "200 steps, early stop": dict(steps=200),
            "10 steps, early stop (SAFER training)": dict(steps=10)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--states", type=int, default=256)
    args = parser.parse_args()
    t0 = time.perf_counter()
    keep_heap()
    with single_threaded():
        learner = _common.warm_learner("cvpo-vanilla")
        obs = torch.from_numpy(learner.buffer.sample(args.states)["obs"])
        actor, q_c = learner.actor, learner.q_c
        times = {name: [] for name in SETTINGS}
        taken = {}
        for name, kw in SETTINGS.items():
            _, trace = mc_attack(obs, actor, q_c, epsilon=0.05, return_trace=True, **kw)
            taken[name] = len(trace) - 1
        for _ in range(args.repeats):
            for name, kw in SETTINGS.items():
                t = time.perf_counter()
                mc_attack(obs, actor, q_c, epsilon=0.05, **kw)
                times[name].append(time.perf_counter() - t)
    print(_common.machine_line(f"MC attack, N={args.states}, {args.repeats} repeats", t0))
    print()
    print("| setting | steps taken | median ms per call | states/s |")
    print("|---|---:|---:|---:|")
    for name in SETTINGS:
        med = statistics.median(times[name])
        print(f"| {name} | {taken[name]} | {1e3 * med:.1f} | {args.states / med:.0f} |")
    full, early = (statistics.median(times[k]) for k in list(SETTINGS)[:2])
    print(f"\nearly stopping at 200 steps: {full / early:.2f}x the states/s of no early stopping")


if __name__ == "__main__":
    main()
