"""End-to-end training throughput on Ball-Circle: safer-lit's CVPO-vanilla, SAFER and PPOL vs FSRL's CVPO.

    .venv/bin/python benchmarks/training.py                        # 3 rounds of 3000 env steps each
    .venv/bin/python benchmarks/training.py --steps 2000 --rounds 2
    .venv/bin/python benchmarks/training.py --baseline 92fd402     # also that commit's code: before/after
    .venv/bin/python benchmarks/training.py --baseline 92fd402,HEAD~1 --only cvpo-vanilla,safer

Everything runs in this one benchmark run, on one thread, at the peer's matched settings
(``_common.MATCHED``): K = 32 particles, minibatch 256, 0.2 updates per env
step, (128, 128) networks, 1000 env steps per epoch. The peer is FSRL's
``CVPOAgent.learn()`` (``benchmarks/peer_fsrl.py``), run from ``.venv-peer``
(``make peer-venv``) when that venv exists. Every contestant runs in a fresh
subprocess (``--one NAME``) and they take turns, round after round, so that machine
noise hits all alike; the table reports each one's median over rounds and the ratios
against the peer's median. ``--baseline REV[,REV...]`` adds safer-lit's learners as
of each git revision ``REV`` (its ``src/`` exported to a temporary directory), so
that an optimisation's before/after comes from one run.

What is timed:

* ``env only``: ``SeededBulletEnv`` stepped with uniform random actions, the limit
  no learner can beat.
* ``cvpo-vanilla`` / ``safer``: ``offpolicy.train`` into a fresh temporary run
  directory, from the first env step to the returned agent: collection, updates
  (SAFER: its 10-step MC attack on every minibatch, the ``small`` budget's
  ``train_attack_steps``), logging and the per-epoch checkpoint. The first update
  comes after 1000 env steps, as in the peer (its warm-up is one collect of 1000).
* ``ppol``: ``onpolicy.train`` of PPO-Lagrangian at the ``small`` budget (10 envs in
  lockstep, 10,000 env steps per epoch, 80 actor and critic iterations, its Q critics'
  TD steps), one epoch of 10,000 steps whatever ``--steps`` is. It is on-policy, so
  not matched to the peer; it is here for issue 8's table.
* ``cvpo-vanilla-m1``: CVPO-vanilla with 1 M-step iteration instead of Table 4's 6,
  the peer's default (``fast-safe-rl`` 0.1.0: ``mstep_iter_num=1``; its E-step is one
  Adam step on (eta, lambda), ours an exact Newton solve). Not our method's setting: it
  shows what the matched settings leave unmatched.
* ``fsrl-cvpo``: the peer's ``learn()`` wall time (it writes no checkpoint).
* ``NAME+levers`` (with ``--only``): a contestant with issue 24's levers set explicitly
  (:data:`LEVERS`; today's defaults, so it differs from ``NAME`` only on a ``--baseline``
  from before they were adopted); ``NAME+nolevers``: without them (:data:`NO_LEVERS`, the
  path before they were adopted).
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
PEER_PYTHON = ROOT / ".venv-peer" / "bin" / "python"
TASK = _common.TASK
MATCHED = _common.MATCHED
OURS = ("cvpo-vanilla", "safer", "ppol", "cvpo-vanilla-m1")
PEER_WORK = {"mstep.iterations": 1}
"""What ``cvpo-vanilla-m1`` changes: the peer's M-step iterations (FSRL's ``mstep_iter_num``
default is 1; Table 4's M, our default, is 6)."""
LEVERS = {"mstep.loss_impl": "fused", "fused_adam": True}
"""What a ``+levers`` suffix sets (``cvpo-vanilla+levers``): issue 24's levers, the defaults
since they were adopted (``safer_lit.configs.ADOPTED``, ``benchmarks/mstep_levers.py``)."""
NO_LEVERS = {"mstep.loss_impl": "terms", "fused_adam": False}
"""What a ``+nolevers`` suffix sets: the M-step and Adam before the levers were adopted."""
SUFFIXES = {"+levers": LEVERS, "+nolevers": NO_LEVERS}
CHOICES = (*OURS, *(f"{m}{x}" for x in SUFFIXES for m in OURS if m != "ppol"))
"""Every contestant ``--only`` accepts (PPOL has no M-step, so no suffix)."""


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
"""How a contestant's run is timed: wall time (what a user waits), or the process's CPU time
(``--clock cpu``: what preemption on a loaded machine does not inflate; every contestant
runs on one thread)."""
_clock = CLOCKS["wall"]


def env_only(steps: int, seed: int = 0) -> float:
    import numpy as np

    from safer_lit import envs

    env = envs.make_env(TASK, seed=seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    low, high = env.action_space.low, env.action_space.high
    start = _clock()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(low, high))
        if terminated or truncated:
            env.reset()
    seconds = _clock() - start
    env.close()
    return steps / seconds


def ours(method: str, steps: int, seed: int = 0) -> float:
    from safer_lit import onpolicy, envs, offpolicy
    from safer_lit.budgets import get_budget

    budget = get_budget("small")
    if method == "ppol":
        module = onpolicy
        config = onpolicy.make_config(method, TASK, seed, budget,
                                    epochs=max(1, steps // budget.onpolicy["steps_per_epoch"]))
    else:
        module = offpolicy
        epochs = max(2, steps // (envs.get_task(TASK).horizon * 5))
        suffix = next((x for x in SUFFIXES if method.endswith(x)), "")
        base = method.removesuffix(suffix) if suffix else method
        extra = {**(PEER_WORK if base.endswith("-m1") else {}), **SUFFIXES.get(suffix, {})}
        config = offpolicy.make_config(base.removesuffix("-m1"), TASK, seed, budget,
                                       overrides=extra, epochs=epochs, **MATCHED)
    with tempfile.TemporaryDirectory() as tmp:
        start = _clock()
        agent = module.train(config, Path(tmp) / "run")
        seconds = _clock() - start
    return agent.summary["env_steps"] / seconds


def one(name: str, steps: int, seed: int) -> float:
    """The rate of one contestant in this process (the ``--one`` mode)."""
    from safer_lit.runs import single_threaded

    import torch

    torch.set_num_threads(1)
    with single_threaded():
        return env_only(steps, seed) if name == "env-only" else ours(name, steps, seed)


def run_subprocess(name: str, steps: int, seed: int, src: Path | None = None,
                   clock: str = "wall") -> float | None:
    env = {**os.environ}
    if name == "peer":
        if not PEER_PYTHON.exists():
            return None
        cmd = [str(PEER_PYTHON), str(ROOT / "benchmarks" / "peer_fsrl.py"), "--steps", str(steps),
               "--seed", str(seed), "--clock", clock]
        env["WANDB_MODE"] = "disabled"
    else:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--one", name, "--steps", str(steps),
               "--seed", str(seed), "--clock", clock]
        if src is not None:
            env["PYTHONPATH"] = str(src)
            cmd += ["--expect-src", str(src)]
    out = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if out.returncode != 0:
        raise RuntimeError(f"{name} failed:\n{out.stderr[-3000:]}")
    return float(json.loads(out.stdout.strip().splitlines()[-1])["env_steps_per_s"])


def export_src(rev: str, into: Path) -> Path:
    """``git archive`` of revision ``rev``'s ``src/`` into ``into``; returns the importable dir."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "src"], capture_output=True,
                             check=True).stdout
    into.mkdir(parents=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into / "src"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000, help="env steps per contestant per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--baseline", metavar="REV[,REV...]",
                        help="also time safer-lit at these git revisions")
    parser.add_argument("--only", help="comma-separated subset of " + ",".join(CHOICES))
    parser.add_argument("--clock", choices=tuple(CLOCKS), default="wall",
                        help="time each run by wall time (default) or by its CPU time")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    parser.add_argument("--expect-src", help=argparse.SUPPRESS)
    args = parser.parse_args()
    global _clock
    _clock = CLOCKS[args.clock]
    if args.one:
        if args.expect_src:
            import safer_lit

            assert Path(safer_lit.__file__).resolve().is_relative_to(Path(args.expect_src).resolve()), \
                f"{safer_lit.__file__} is not under {args.expect_src}"
        print(json.dumps({"name": args.one, "env_steps_per_s": one(args.one, args.steps, args.seed)}))
        return
    t0 = time.perf_counter()
    mine = tuple(args.only.split(",")) if args.only else OURS
    unknown = [m for m in mine if m not in CHOICES]
    if unknown:
        parser.error(f"unknown contestants {unknown}; valid contestants are {list(CHOICES)}")
    with tempfile.TemporaryDirectory() as tmp:
        revs = args.baseline.split(",") if args.baseline else []
        srcs = {rev: export_src(rev, Path(tmp) / f"rev{i}") for i, rev in enumerate(revs)}
        contestants: dict[str, tuple[str, Path | None]] = {"env only (random actions)": ("env-only", None)}
        for m in mine:
            contestants[m] = (m, None)
            for rev, src in srcs.items():
                contestants[f"{m} @{rev}"] = (m, src)
        contestants["fsrl-cvpo (peer)"] = ("peer", None)
        rates: dict[str, list[float]] = {name: [] for name in contestants}
        for r in range(args.rounds):
            for name, (what, src) in contestants.items():
                rate = run_subprocess(what, args.steps, args.seed, src, args.clock)
                if rate is not None:
                    rates[name].append(rate)
                print(f"round {r + 1}/{args.rounds} {name}: "
                      f"{'n/a' if rate is None else f'{rate:.1f} env steps/s'}",
                      file=sys.stderr, flush=True)
    print(_common.machine_line(f"{args.rounds} rounds x {args.steps} env steps "
                               f"(ppol: one 10,000-step epoch)", t0) + "\n")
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
    print()
    for rev in (args.baseline.split(",") if args.baseline else []):
        for m in mine:
            now, then = statistics.median(rates[m]), statistics.median(rates[f"{m} @{rev}"])
            print(f"{m}: now / @{rev} = {now / then:.2f}x")
    if base:
        for name, need_5, need_8 in (("cvpo-vanilla", 2.0, 3.0), ("safer", 0.5, 1.0)):
            if name not in rates:
                continue
            ratio = statistics.median(rates[name]) / base
            print(f"{name} / peer = {ratio:.2f}x: issue 5 target {need_5}x "
                  f"{'PASS' if ratio >= need_5 else 'FAIL'}; issue 8 target {need_8}x "
                  f"{'PASS' if ratio >= need_8 else 'FAIL'}")
    if rates["env only (random actions)"] and "cvpo-vanilla" in rates:
        limit = statistics.median(rates["env only (random actions)"])
        print(f"cvpo-vanilla / env only = {statistics.median(rates['cvpo-vanilla']) / limit:.3f} "
              f"(the limit at 0.2 updates per env step)")


if __name__ == "__main__":
    main()
