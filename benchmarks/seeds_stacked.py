"""Two seeds' networks stacked in one process (``torch.func``) against one process per seed.

    .venv/bin/python benchmarks/seeds_stacked.py             # 200 repeats

Issue 24, item 4: would running seeds as one batched model pay on this 2-core machine, with
every seed's numbers identical to its solo run? Two seeds' actors and reward critics at the
matched sizes ((128, 128), obs 8, act 2: Ball-Circle) are stacked with
``torch.func.stack_module_state`` and run with ``torch.func.vmap(functional_call)``. Timed
(this thread's CPU time, medians, variants alternating), for the two shapes an update is made
of:

* the E-step's particle evaluation: the reward critic at N K = 8192 particles (no grad);
* the M-step's actor forward + backward at N = 2 x 256 states (SAFER's clean + perturbed).

Each is timed for two seeds one after the other (what one process per seed does per core)
and for the two stacked. ``bitwise`` says whether the stacked outputs and gradients equal
the solo ones bit for bit, the condition for adopting it.
"""

from __future__ import annotations

import _common  # noqa: F401  (threads)

import argparse  # noqa: E402
import copy  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from torch.func import functional_call, stack_module_state, vmap  # noqa: E402

from safer_lit.networks import GaussianActor, QEnsemble  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402

OBS, ACT, HIDDEN, N, K = 8, 2, (128, 128), 256, 32


def stacked(models):
    params, buffers = stack_module_state(models)
    base = copy.deepcopy(models[0]).to("meta")
    return params, buffers, base


def critic_case(seeds):
    critics = []
    for s in seeds:
        torch.manual_seed(s)
        critics.append(QEnsemble(OBS, ACT, HIDDEN, n_members=2))
    obs = torch.randn(len(seeds), N, OBS)
    act = torch.randn(len(seeds), N, K, ACT)
    params, buffers, base = stacked(critics)

    def solo():
        with torch.no_grad():
            return [c(o, a) for c, o, a in zip(critics, obs, act)]

    def batched():
        with torch.no_grad():
            out = vmap(lambda p, b, o, a: functional_call(base, (p, b), (o, a)))(params, buffers, obs, act)
        return list(out)

    return solo, batched


class _Heads(torch.nn.Module):
    """``GaussianActor._heads`` as ``forward``: ``(mean, scale_tril)``, tensors vmap can return."""

    def __init__(self, actor):
        super().__init__()
        self.actor = actor

    def forward(self, o):
        return self.actor._heads(o)


def actor_case(seeds):
    actors = []
    for s in seeds:
        torch.manual_seed(s)
        actors.append(_Heads(GaussianActor(OBS, ACT, HIDDEN)))
    obs = torch.randn(len(seeds), 2 * N, OBS)
    params, buffers, base = stacked(actors)

    def loss_of(mean, L):
        return mean.square().sum() + L.diagonal(dim1=-2, dim2=-1).log().sum()

    def solo():
        return [g for a, o in zip(actors, obs)
                for g in torch.autograd.grad(loss_of(*a(o)), list(a.parameters()))]

    def batched():
        def one(p, b, o):
            return loss_of(*functional_call(base, (p, b), (o,)))
        grads = vmap(torch.func.grad(one))(params, buffers, obs)
        return [grads[k][i] for i in range(len(seeds)) for k in params]

    return solo, batched


def time_pair(solo, batched, repeats: int):
    a, b = [], []
    for _ in range(5):
        solo(), batched()
    for _ in range(repeats):
        t = time.thread_time()
        solo()
        t1 = time.thread_time()
        batched()
        t2 = time.thread_time()
        a.append(t1 - t)
        b.append(t2 - t1)
    return statistics.median(a), statistics.median(b)


def same(xs, ys) -> bool:
    return all(torch.equal(x, y) for x, y in zip(xs, ys))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    t0 = time.perf_counter()
    rows = []
    with single_threaded():
        for name, case in (("E-step: reward critic at 8192 particles, no grad", critic_case),
                           ("M-step: actor forward + backward at 512 states", actor_case)):
            solo, batched = case((0, 1))
            bitwise = same(solo(), batched())
            t_solo, t_batch = time_pair(solo, batched, args.repeats)
            rows.append((name, t_solo, t_batch, bitwise))
    print(_common.machine_line(f"two seeds stacked vs one after the other, {args.repeats} repeats "
                               f"(CPU time)", t0))
    print()
    print("| work | two seeds one after the other ms | two seeds stacked (vmap) ms | "
          "stacked / solo | bitwise same |")
    print("|---|---:|---:|---:|---|")
    for name, a, b, bit in rows:
        print(f"| {name} | {1e3 * a:.2f} | {1e3 * b:.2f} | {b / a:.2f}x | {'yes' if bit else 'no'} |")


if __name__ == "__main__":
    main()
