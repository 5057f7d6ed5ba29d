"""End-to-end training throughput on Ball-Circle: safer-lit's CVPO-vanilla and SAFER vs FSRL's CVPO.

    .venv/bin/python benchmarks/training.py                 # 4 rounds of 3000 env steps each
    .venv/bin/python benchmarks/training.py --steps 2000 --rounds 2

Everything runs in this one benchmark run, on one thread, at the settings at which
REFERENCE.md measured the peer: K = 32 particles, minibatch 256, 0.2 updates per env
step, (128, 128) networks, 1000 env steps per epoch. The peer is FSRL's
``CVPOAgent.learn()`` (``benchmarks/peer_fsrl.py``), run as a subprocess of
``.venv-peer`` (``make peer-venv``) when that venv exists. The contestants take turns,
round after round, so that machine noise hits all alike; the table reports each
one's median over rounds and the ratios against the peer's median.

What is timed:

* ``env only``: ``SeededBulletEnv`` stepped with uniform random actions, the limit
  no learner can beat.
* ``cvpo-vanilla`` / ``safer``: ``offpolicy.train`` into a fresh temporary run
  directory, from the first env step to the returned agent: collection, updates
  (SAFER: its 10-step MC attack on every minibatch, the ``small`` budget's
  ``train_attack_steps``), logging and the per-epoch checkpoint. The first update
  comes after 1000 env steps, as in the peer (its warm-up is one collect of 1000).
* ``fsrl-cvpo``: the peer's ``learn()`` wall time (it writes no checkpoint).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("SAFER_LIT_QUIET", "1")

import argparse  # noqa: E402
import datetime  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from safer_lit import envs, offpolicy  # noqa: E402
from safer_lit.budgets import get_budget  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PEER_PYTHON = ROOT / ".venv-peer" / "bin" / "python"
TASK = "ball-circle"
MATCHED = dict(particles=32, batch_size=256, updates_per_step=0.2, hidden_sizes=(128, 128),
               update_after=1000, torch_threads=1)


def env_only(steps: int, seed: int = 0) -> float:
    env = envs.make_env(TASK, seed=seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    low, high = env.action_space.low, env.action_space.high
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(low, high))
        if terminated or truncated:
            env.reset()
    seconds = time.perf_counter() - start
    env.close()
    return steps / seconds


def ours(method: str, steps: int, seed: int = 0) -> float:
    budget = get_budget("small")
    spec = envs.get_task(TASK)
    epochs = max(2, steps // (spec.horizon * 5))
    config = offpolicy.make_config(method, TASK, seed, budget, epochs=epochs, **MATCHED)
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        agent = offpolicy.train(config, Path(tmp) / "run")
        seconds = time.perf_counter() - start
    return agent.summary["env_steps"] / seconds


def peer(steps: int, seed: int = 0) -> float | None:
    if not PEER_PYTHON.exists():
        return None
    env = {**os.environ, "WANDB_MODE": "disabled"}
    out = subprocess.run([str(PEER_PYTHON), str(ROOT / "benchmarks" / "peer_fsrl.py"),
                          "--steps", str(steps), "--seed", str(seed)],
                         capture_output=True, text=True, env=env, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])["env_steps_per_s"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="env steps per contestant per round")
    parser.add_argument("--rounds", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    contestants = {"env only (random actions)": lambda: env_only(args.steps),
                   "cvpo-vanilla": lambda: ours("cvpo-vanilla", args.steps),
                   "safer": lambda: ours("safer", args.steps),
                   "fsrl-cvpo (peer)": lambda: peer(args.steps)}
    rates: dict[str, list[float]] = {name: [] for name in contestants}
    t0 = time.perf_counter()
    with single_threaded():
        for r in range(args.rounds):
            for name, run in contestants.items():
                rate = run()
                if rate is not None:
                    rates[name].append(rate)
                print(f"round {r + 1}/{args.rounds} {name}: "
                      f"{'n/a' if rate is None else f'{rate:.1f} env steps/s'}",
                      file=sys.stderr, flush=True)
    print(f"# {datetime.date.today()} | {platform.processor() or platform.machine()} | "
          f"nproc {os.cpu_count()} | 1 thread | torch {torch.__version__} | "
          f"{args.rounds} rounds x {args.steps} env steps | "
          f"load average before the end {os.getloadavg()[0]:.2f} | "
          f"{time.perf_counter() - t0:.0f} s in all\n")
    base = statistics.median(rates["fsrl-cvpo (peer)"]) if rates["fsrl-cvpo (peer)"] else None
    print("| contestant | median env steps/s | min | max | / peer |")
    print("|---|---:|---:|---:|---:|")
    for name, xs in rates.items():
        if not xs:
            print(f"| {name} | n/a (no .venv-peer) | | | |")
            continue
        med = statistics.median(xs)
        ratio = f"{med / base:.2f}x" if base else "n/a"
        print(f"| {name} | {med:.1f} | {min(xs):.1f} | {max(xs):.1f} | {ratio} |")
    if base:
        print()
        for name, need_5, need_8 in (("cvpo-vanilla", 2.0, 3.0), ("safer", 0.5, 1.0)):
            ratio = statistics.median(rates[name]) / base
            print(f"{name} / peer = {ratio:.2f}x: issue 5 target {need_5}x "
                  f"{'PASS' if ratio >= need_5 else 'FAIL'}; issue 8 target {need_8}x "
                  f"{'PASS' if ratio >= need_8 else 'FAIL'}")


if __name__ == "__main__":
    main()
