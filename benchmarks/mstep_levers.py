"""The M-step's levers, measured in one interleaved run: fused loss, fused Adam, torch.compile.

    .venv/bin/python benchmarks/mstep_levers.py                  # all variants, 40 rounds
    .venv/bin/python benchmarks/mstep_levers.py --no-compile     # skip torch.compile
    .venv/bin/python benchmarks/mstep_levers.py --variants "fused Adam"
    .venv/bin/python benchmarks/mstep_levers.py --compile-cost   # also the compile's cost per process
    .venv/bin/python benchmarks/mstep_levers.py --compile-cost-only

CVPO-vanilla and SAFER learners at the peer's matched settings (``_common.warm_learner``:
(128, 128) networks, N = 256, K = 32, M = 6, SAFER's 10-step training attack) are updated
round after round; in each round every variant runs one whole ``OffPolicyLearner.update``
(phases timed by ``update.timed_update``) on each learner, with its own M-step object and
its own optimizers, so that machine noise hits all variants alike. Variants:

* ``no levers``: ``mstep.loss_impl="terms"``, ``foreach`` Adam: the path before issue 24's
  levers became the defaults (the runs before them), the base of the ratios;
* ``fused loss``: ``mstep.loss_impl="fused"`` (``mstep._Moments``: one triangular solve per
  iteration, the old policy's solves once per M-step);
* ``fused Adam``: ``fused_adam=True`` (the actor's and the critics' Adam);
* ``fused loss + Adam``: both, the default since issue 24;
* ``compiled loss``: ``mstep.loss_impl="compiled"`` (the fused terms under
  ``torch.compile``), ``foreach`` Adam;
* ``compiled + fused Adam``: the same with fused Adam.

Printed: median ms per update and per M-step, and each over ``no levers``. Times are this
thread's CPU time (``time.thread_time``: every phase runs on the one torch thread), so that a
loaded machine's preemption does not inflate them; the compile costs are wall time. The numbers each
lever changes are measured by ``benchmarks/smoke_diff.py``. ``--compile-cost`` runs two fresh
subprocesses that compile the SAFER terms with one new inductor cache directory: the first
compiles (cold), the second finds the first's graph in the cache (warm).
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

from update import PHASES, timed_update  # noqa: E402

from safer_lit.mstep import MStep  # noqa: E402
from safer_lit.networks import adam  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402
from safer_lit.training import keep_heap  # noqa: E402

BASE = "no levers"
VARIANTS = {BASE: ("terms", False), "fused loss": ("fused", False),
            "fused Adam": ("terms", True), "fused loss + Adam": ("fused", True),
            "compiled loss": ("compiled", False), "compiled + fused Adam": ("compiled", True)}
"""Variant -> (``mstep.loss_impl``, ``fused_adam``)."""


class Variant:
    """One lever setting on a shared learner: its own M-step (multipliers copied from the
    learner's) and its own three optimizers (fresh Adam moments on the same parameters)."""

    def __init__(self, learner, loss_impl: str, fused_adam: bool):
        import dataclasses

        c = learner.config
        self.mstep = MStep(dataclasses.replace(learner.mstep.config, loss_impl=loss_impl))
        self.mstep.load_state_dict(learner.mstep.state_dict())
        self.opts = (adam(learner.actor.parameters(), c.actor_lr, fused=fused_adam),
                     adam(learner.q_r.parameters(), c.critic_lr, fused=fused_adam),
                     adam(learner.q_c.parameters(), c.critic_lr, fused=fused_adam))

    def install(self, learner) -> None:
        learner.mstep = self.mstep
        learner.opt_actor, learner.opt_q_r, learner.opt_q_c = self.opts


def interleaved(learners: dict, variants: dict[str, tuple[str, bool]], rounds: int, warm: int = 3):
    """Per method and variant, the phase times (CPU) of ``rounds`` updates, variants alternating.

    ``learners``: method -> learner; ``variants``: name -> (``loss_impl``, ``fused_adam``).
    Returns the times, each variant's first M-step time, and the :class:`Variant` setups."""
    setups = {(m, v): Variant(learner, *variants[v]) for m, learner in learners.items()
              for v in variants}
    first_call = {}
    times = {key: {k: [] for k in (*PHASES, "total")} for key in setups}
    for r in range(warm + rounds):
        for (m, v), setup in setups.items():
            setup.install(learners[m])
            sink = {k: [] for k in (*PHASES, "total")}
            timed_update(learners[m], learners[m].config.attack.epsilon, sink, clock=time.thread_time)
            if r == 0:
                first_call[(m, v)] = sink["m-step"][0]
            if r >= warm:
                for k, xs in sink.items():
                    times[(m, v)][k] += xs
    return times, first_call, setups


_COMPILE_CHILD = """
import json, time, torch
torch.set_num_threads(1)
from safer_lit.mstep import MStep, MStepConfig
from safer_lit.networks import GaussianActor, make_target
torch.manual_seed(0)
actor = GaussianActor(8, 2, (128, 128)); old = make_target(actor)
s = torch.randn(256, 8); nu = s + 0.05 * torch.randn(256, 8)
a = old.sample(s, 32); w = torch.softmax(3 * a[..., 0], -1)
m = MStep(MStepConfig.safer(iterations=6, loss_impl="compiled"))
opt = torch.optim.Adam(actor.parameters(), lr=2e-3, fused=True)
t = time.perf_counter(); m.update(actor, old, opt, s, a, w, nu); first = time.perf_counter() - t
t = time.perf_counter(); m.update(actor, old, opt, s, a, w, nu); second = time.perf_counter() - t
import hashlib
digest = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in actor.parameters()))
print(json.dumps({"first_s": first, "second_s": second, "digest": digest.hexdigest()[:12]}))
"""


def compile_cost() -> tuple[dict, dict]:
    """The first and second M-step of a fresh process, cold then warm inductor cache."""
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "TORCHINDUCTOR_CACHE_DIR": cache}
        out = []
        for _ in range(2):
            res = subprocess.run([sys.executable, "-c", _COMPILE_CHILD], capture_output=True,
                                 text=True, env=env, check=True)
            out.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return out[0], out[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile variant")
    parser.add_argument("--variants", help="comma-separated subset of " + ",".join(VARIANTS)
                        + f" (default: all; {BASE!r} is always run, the ratios' base)")
    parser.add_argument("--compile-cost", action="store_true",
                        help="also time compiling in fresh processes (cold and warm cache)")
    parser.add_argument("--compile-cost-only", action="store_true",
                        help="only time compiling in fresh processes (no interleaved rounds)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    keep_heap()
    chosen = VARIANTS if args.variants is None else [BASE, *args.variants.split(",")]
    unknown = [v for v in chosen if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; valid variants are {list(VARIANTS)}")
    variants = [v for v in VARIANTS if v in chosen
                and not (args.no_compile and VARIANTS[v][0] == "compiled")]
    methods = ("cvpo-vanilla", "safer")
    if args.compile_cost_only:
        cold, warm = compile_cost()
        print(_common.machine_line("compile per process, SAFER's terms", t0))
        print(_compile_line(cold, warm))
        return
    with single_threaded():
        learners = {m: _common.warm_learner(m) for m in methods}
        times, first, _ = interleaved(learners, {v: VARIANTS[v] for v in variants}, args.rounds)
    cost = compile_cost() if args.compile_cost and not args.no_compile else None
    print(_common.machine_line(f"M-step levers, {args.rounds} interleaved rounds, K=32, N=256, "
                               f"(128, 128), M=6", t0))
    print()
    print("| variant | " + " | ".join(f"{m} update ms | {m} M-step ms | {m} update / {BASE}"
                                        for m in methods) + " |")
    print("|---|" + "---:|---:|---:|" * len(methods))
    med = {key: {k: statistics.median(xs) for k, xs in ts.items()} for key, ts in times.items()}
    for v in variants:
        cells = []
        for m in methods:
            upd, ms = med[(m, v)]["total"], med[(m, v)]["m-step"]
            cells += [f"{1e3 * upd:.2f}", f"{1e3 * ms:.2f}",
                      f"{upd / med[(m, BASE)]['total']:.2f}x"]
        print(f"| {v} | " + " | ".join(cells) + " |")
    print()
    for v in variants:
        ratio = med[("safer", v)]["total"] / med[("cvpo-vanilla", v)]["total"]
        print(f"{v}: safer update / cvpo-vanilla update = {ratio:.2f}x; attack "
              f"{1e3 * med[('safer', v)]['attack']:.2f} ms = "
              f"{100 * med[('safer', v)]['attack'] / med[('safer', v)]['total']:.0f}% of SAFER's update")
    compiled = [v for v in variants if VARIANTS[v][0] == "compiled"]
    for v in compiled:
        print(f"{v}: first M-step of the process (compiles, or loads the inductor cache) "
              + ", ".join(f"{m} {first[(m, v)]:.1f} s" for m in methods))
    if cost is not None:
        print(_compile_line(*cost))


def _compile_line(cold: dict, warm: dict) -> str:
    same = "the same" if cold["digest"] == warm["digest"] else "DIFFERENT"
    return (f"compile per process (SAFER's terms, fresh subprocess, new cache dir, wall time): "
            f"first M-step {cold['first_s']:.1f} s cold, {warm['first_s']:.1f} s with the cache "
            f"the first left; the second M-step {1e3 * cold['second_s']:.0f} ms; the actor's "
            f"bits after two M-steps {same} cold and warm ({cold['digest']}, {warm['digest']})")


if __name__ == "__main__":
    main()
