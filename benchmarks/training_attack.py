"""SAFER's training attack in an update: does Algorithm 3's early stopping engage, and what
could be shared with the E-step (issue 24, item 3).

    .venv/bin/python benchmarks/training_attack.py            # 30 updates

A SAFER learner at the matched settings (``_common.warm_learner``: N = 256, (128, 128), the
``small`` budget's 10-step MC attack, lr 0.2, eps_Q = eps_s = 1e-4) is updated; before each
update, a minibatch drawn as the update draws its own is attacked with the call of
``OffPolicyLearner._mc`` (``attacks.mc_attack``), its cost critic wrapped to count the rows
it is asked for: the states still active at each of the 10 steps. Also printed, from
``torch.utils.flop_counter``: the attack's FLOPs (``bench.attack_flops``), and those of the one piece of it that the
E-step computes too, the actor's forward at the clean states (step 0; the E-step's
``actor_old`` is a copy of the actor under ``anchor="update"``). The critics differ (the
attack ascends the online Q_c, the E-step evaluates the target critics), so nothing else of
the two is the same product.
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from bench import attack_flops  # noqa: E402

from safer_lit.attacks import mc_attack  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402
from safer_lit.training import keep_heap  # noqa: E402


class Counting(torch.nn.Module):
    """A critic that records how many rows each call evaluates."""

    def __init__(self, q):
        super().__init__()
        self.q = q
        self.rows: list[int] = []

    def forward(self, obs, act):
        self.rows.append(obs.shape[0])
        return self.q(obs, act)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=30)
    args = parser.parse_args()
    t0 = time.perf_counter()
    keep_heap()
    with single_threaded():
        learner = _common.warm_learner("safer")
        c = learner.config
        eps = c.attack.epsilon
        active = []
        for _ in range(args.updates):
            obs = torch.from_numpy(learner.buffer.sample(c.batch_size)["obs"])
            counting = Counting(learner.q_c)
            mc_attack(obs, learner.actor, counting, epsilon=eps, steps=c.attack.steps, lr=c.attack.lr)
            active.append(counting.rows + [0] * (c.attack.steps - len(counting.rows)))
            learner.update(eps)
        total_flops = attack_flops(learner, obs)
        with FlopCounterMode(display=False) as f:
            with torch.no_grad():
                learner.actor.mean_action(obs)
        shared = f.get_total_flops()
    a = np.array(active, dtype=float) / c.batch_size
    print(_common.machine_line(f"SAFER training attack, {args.updates} updates, eps {eps}, "
                               f"{c.attack.steps} steps, lr {c.attack.lr}", t0))
    print()
    print("| step | " + " | ".join(str(k) for k in range(c.attack.steps)) + " |")
    print("|---|" + "---:|" * c.attack.steps)
    print("| mean share of the N states still active | "
          + " | ".join(f"{x:.2f}" for x in a.mean(0)) + " |")
    print("| least share over the updates | " + " | ".join(f"{x:.2f}" for x in a.min(0)) + " |")
    print(f"\nrow-steps evaluated: {a.mean():.2f} of the {c.attack.steps} x N without early stopping")
    print(f"attack FLOPs (no early stop) {total_flops / 1e6:.1f} M; the actor forward at the clean "
          f"states, the only product the E-step shares, {shared / 1e6:.1f} M "
          f"({100 * shared / total_flops:.1f}%)")


if __name__ == "__main__":
    main()
