"""``make bench``: one update's phases against their FLOP floor, and issue 24's targets, PASS/FAIL.

    .venv/bin/python benchmarks/bench.py                       # as make bench runs it
    .venv/bin/python benchmarks/bench.py --rounds 2 --steps 2000 --updates 30
    .venv/bin/python benchmarks/bench.py --no-peer             # skip the end-to-end rows

Three measurements, each within this one run:

1. **Phases.** CVPO-vanilla and SAFER learners at the peer's matched settings (``_common``:
   K = 32, N = 256, (128, 128), M = 6) are updated alternately, ``--updates`` times each, phase
   by phase (``update.timed_update``), with the default config (issue 24's levers,
   ``mstep.loss_impl="fused"`` and ``fused_adam``) and without the levers (``"terms"``,
   ``foreach`` Adam, the path before they were adopted; ``benchmarks/mstep_levers.py``).
   Times are the thread's CPU time (``time.thread_time``), which preemption on a loaded
   machine does not inflate. Each phase's FLOPs are counted by ``torch.utils.flop_counter`` on one more update
   (the matrix products, forward and backward; the dual solve's numpy work is not counted:
   a few multiply-adds per particle per Newton step). Its floor is FLOPs / the GFLOP/s that
   one ``F.linear`` at the E-step's hidden-layer shape reaches here (CPU time too).
2. **End to end** (only with ``.venv-peer``, ``make peer-venv``): ``benchmarks/training.py``'s
   subprocess runs of CVPO-vanilla at M = 6 and M = 1 (default, and without the levers) and the
   FSRL peer, ``--rounds`` rounds of ``--steps`` env steps, medians of env steps per CPU second
   of each process (``--clock cpu``: one thread each, so on a quiet machine this is wall time).
3. **Threads**: ``benchmarks/blas_threads.py``, ``solve_dual`` at N = 1024, K = 32 in fresh
   subprocesses with the thread variables unset and set to 1 (wall time).
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

import blas_threads  # noqa: E402
import training  # noqa: E402
from mstep_levers import interleaved  # noqa: E402
from update import PHASES  # noqa: E402

from safer_lit.runs import single_threaded  # noqa: E402
from safer_lit.training import keep_heap  # noqa: E402

METHODS = ("cvpo-vanilla", "safer")
SETTINGS = {"default": (training.LEVERS["mstep.loss_impl"], training.LEVERS["fused_adam"]),
            "no levers": (training.NO_LEVERS["mstep.loss_impl"], training.NO_LEVERS["fused_adam"])}
"""Config columns, as (``mstep.loss_impl``, ``fused_adam``): the default (issue 24's levers,
fused loss + fused Adam, ``training.LEVERS``) and the path before them (``training.NO_LEVERS``)."""
TARGETS = (("cvpo-vanilla / FSRL peer at M = 1, matched settings", ">=", 1.5),
           ("cvpo-vanilla / FSRL peer at Table 4's M = 6", ">=", 1.0),
           ("safer update time / cvpo-vanilla update time", "<=", 1.3),
           ("cvpo-vanilla update time / its FLOP floor", "<=", 1.5),
           ("solve_dual (N=1024, K=32), default threads / 1 thread", "<=", 1.2))


def phase_flops(learner) -> dict[str, float]:
    """FLOPs of each phase of one update (``timed_update``'s calls, counted one by one)."""
    eps = learner.config.attack.epsilon
    out = {}
    with FlopCounterMode(display=False) as f:
        b = learner.sample_batch(eps)
    out["sample"] = f.get_total_flops()
    with FlopCounterMode(display=False) as f:
        learner.critic_step(b)
    out["critic"] = f.get_total_flops()
    with FlopCounterMode(display=False) as f:
        particles, executed, sol, _ = learner.e_step(b["obs"])
    out["e-step"] = f.get_total_flops()
    nu = learner.attack(b["obs"], eps)
    out["attack"] = attack_flops(learner, b["obs"]) if nu is not None else 0
    with FlopCounterMode(display=False) as f:
        learner.m_step(b["obs"], particles, executed, sol, nu)
    out["m-step"] = f.get_total_flops()
    learner.updates += 1
    out["total"] = sum(out[k] for k in PHASES)
    return out


def attack_flops(learner, obs) -> int:
    """FLOPs of the training attack without early stopping: ``attack.steps`` times one step's
    forward and input gradient of Q_c(s, mu(s~)). (The flop counter cannot watch the attack
    itself: its hooks refuse ``torch.autograd.grad``.)"""
    params = [p for m in (learner.actor, learner.q_c) for p in m.parameters()]
    flags = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(False)
    try:
        x = obs.clone().requires_grad_(True)
        with FlopCounterMode(display=False) as f:
            learner.q_c(obs, learner.actor.mean_action(x)).sum().backward()
    finally:
        for p, flag in zip(params, flags):
            p.requires_grad_(flag)
    return learner.config.attack.steps * f.get_total_flops()


def gemm_gflops(learner, repeats: int = 50) -> float:
    """GFLOP/s (CPU time) of ``F.linear`` at the E-step critics' hidden layer, N K x H x H."""
    from torch.nn import functional as F

    c = learner.config
    x = torch.randn(c.batch_size * c.particles, c.hidden_sizes[0])
    w, b = torch.randn(c.hidden_sizes[1], c.hidden_sizes[0]), torch.randn(c.hidden_sizes[1])
    for _ in range(5):
        F.linear(x, w, b)
    times = []
    for _ in range(repeats):
        t = time.thread_time()
        F.linear(x, w, b)
        times.append(time.thread_time() - t)
    return 2 * x.shape[0] * x.shape[1] * w.shape[0] / statistics.median(times) / 1e9


def phases(updates: int, warm: int = 3):
    """Median CPU seconds per phase, per (method, setting); FLOPs per phase; GFLOP/s."""
    learners = {m: _common.warm_learner(m) for m in METHODS}
    times, _, setups = interleaved(learners, SETTINGS, updates, warm)
    flops = {}
    for m in METHODS:
        setups[(m, "default")].install(learners[m])
        flops[m] = phase_flops(learners[m])
    gflops = gemm_gflops(learners["cvpo-vanilla"])
    med = {key: {k: statistics.median(xs) for k, xs in ts.items()} for key, ts in times.items()}
    return med, flops, gflops


def end_to_end(rounds: int, steps: int) -> dict[str, float] | None:
    """Median env steps/s of CVPO-vanilla (M = 6, M = 1) and the peer, or None without the peer."""
    if not training.PEER_PYTHON.exists():
        return None
    names = {"cvpo-vanilla": "cvpo-vanilla", "cvpo-vanilla-m1": "cvpo-vanilla-m1",
             "cvpo-vanilla+nolevers": "cvpo-vanilla+nolevers",
             "cvpo-vanilla-m1+nolevers": "cvpo-vanilla-m1+nolevers", "peer": "peer"}
    rates: dict[str, list[float]] = {k: [] for k in names}
    for r in range(rounds):
        for key, name in names.items():
            rates[key].append(training.run_subprocess(name, steps, 0, clock="cpu"))
            print(f"round {r + 1}/{rounds} {key}: {rates[key][-1]:.1f} env steps per CPU s",
                  file=sys.stderr, flush=True)
    return {k: statistics.median(v) for k, v in rates.items()}


def verdict(value: float | None, op: str, target: float, why: str = "no .venv-peer") -> str:
    if value is None:
        return f"not measured ({why})"
    ok = value >= target if op == ">=" else value <= target
    return "PASS" if ok else "FAIL"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=40, help="timed updates per method")
    parser.add_argument("--rounds", type=int, default=3, help="end-to-end rounds")
    parser.add_argument("--steps", type=int, default=3000, help="env steps per end-to-end run")
    parser.add_argument("--no-peer", action="store_true", help="skip the end-to-end rows")
    args = parser.parse_args()
    t0 = time.perf_counter()
    keep_heap()
    with single_threaded():
        med, flops, gflops = phases(args.updates)
    threads = blas_threads.measure(rounds=3, solves=20)
    print(_common.machine_line(f"{args.updates} updates per method and setting (CPU time)", t0))
    print(f"\nfloor = FLOPs / {gflops:.0f} GFLOP/s (F.linear at the E-step's hidden layer, "
          "this thread); ratio = CPU time / floor\n")
    print("| phase | " + " | ".join(f"{m} ms | {m} MFLOP | {m} / floor | {m} no levers ms"
                                    for m in METHODS) + " |")
    print("|---|" + "---:|---:|---:|---:|" * len(METHODS))
    for k in (*PHASES, "total"):
        cells = []
        for m in METHODS:
            t, fl = med[(m, "default")][k], flops[m][k]
            floor = fl / (gflops * 1e9)
            ratio = f"{t / floor:.1f}x" if fl > 0 else "-"
            cells += [f"{1e3 * t:.2f}", f"{fl / 1e6:.0f}", ratio,
                      f"{1e3 * med[(m, 'no levers')][k]:.2f}"]
        print(f"| {k} | " + " | ".join(cells) + " |")

    sys.stdout.flush()   # the phases first: the end-to-end runs take minutes
    e2e = None if args.no_peer else end_to_end(args.rounds, args.steps)
    if e2e is not None:
        print(f"\nend to end: {args.rounds} rounds x {args.steps} env steps per contestant, "
              f"env steps per CPU second, medians: "
              + ", ".join(f"{k} {v:.1f}" for k, v in e2e.items()))

    def floor_ratio(setting):
        return med[("cvpo-vanilla", setting)]["total"] / (flops["cvpo-vanilla"]["total"] / (gflops * 1e9))

    def peer(key):
        return None if e2e is None else e2e[key] / e2e["peer"]

    values = {"default": (peer("cvpo-vanilla-m1"), peer("cvpo-vanilla"),
                          med[("safer", "default")]["total"] / med[("cvpo-vanilla", "default")]["total"],
                          floor_ratio("default"), threads["default"]["ms"] / threads["1 thread"]["ms"]),
              "no levers": (peer("cvpo-vanilla-m1+nolevers"), peer("cvpo-vanilla+nolevers"),
                            med[("safer", "no levers")]["total"]
                            / med[("cvpo-vanilla", "no levers")]["total"],
                            floor_ratio("no levers"), None)}
    print("\nissue 24's targets (default config, with its levers fused loss + fused Adam; and "
          "without them, the path before they were adopted):\n")
    print("| figure | target | default | verdict | no levers | verdict |")
    print("|---|---|---:|---|---:|---|")
    for i, (name, op, target) in enumerate(TARGETS):
        row = [name, f"{op} {target}x"]
        for setting in ("default", "no levers"):
            v = values[setting][i]
            if setting == "no levers" and i == 4:
                row += ["(same code)", ""]
                continue
            why = "--no-peer" if args.no_peer else "no .venv-peer"
            row += [f"{v:.2f}x" if v is not None else "-", verdict(v, op, target, why)]
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
