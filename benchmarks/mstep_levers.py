"""Two levers on the M-step's per-op overhead, measured and not adopted: fused Adam, torch.compile.

    .venv/bin/python benchmarks/mstep_levers.py              # both
    .venv/bin/python benchmarks/mstep_levers.py --no-compile # skip torch.compile (needs a C++ compiler)

The M-step (M = 6 iterations on N = 256 states, K = 32) is bound by per-op overhead, not
arithmetic (``BENCHMARKS.md``, "Where the training time goes"). This script times the
two levers that attack that overhead, on a CVPO-vanilla learner warmed at the peer's
matched settings (``_common.warm_learner``):

* **Adam**: ``torch.optim.Adam(foreach=True)`` (what ``networks.adam`` uses) against
  ``fused=True``, on the actor's parameters with random gradients: ms per step, and
  whether 50 steps give bitwise the same parameters;
* **torch.compile**: one forward + backward of the decoupled vanilla M-step loss of
  Eq. (7) (the actor at N states, both KL parts, both likelihoods), eager against
  ``torch.compile`` (inductor): ms per call, the compile time, and the loss difference.

Both change the numbers (or may), which issue 8 allows only when explained and within
seed noise; the gains are printed so that the decision can be re-checked.
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from safer_lit.mstep import weighted_log_likelihood  # noqa: E402
from safer_lit.networks import CholeskyGaussian, kl_cov, kl_mean  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402
from safer_lit.training import keep_heap  # noqa: E402


def adam_steps(params, kind: str, steps: int, timed: int) -> tuple[list[torch.Tensor], float]:
    """``steps`` Adam steps of ``kind`` ("foreach"/"fused") on copies of ``params`` with
    seeded random gradients, then ``timed`` more, timed; returns the parameters after the
    first ``steps`` and the ms per timed step."""
    ps = [torch.nn.Parameter(p.detach().clone()) for p in params]
    opt = torch.optim.Adam(ps, lr=2e-3, **{kind: True})
    gen = torch.Generator().manual_seed(0)
    for _ in range(steps):
        for p in ps:
            p.grad = torch.randn(p.shape, generator=gen)
        opt.step()
    after = [p.detach().clone() for p in ps]
    t = time.perf_counter()
    for _ in range(timed):
        opt.step()
    return after, 1e3 * (time.perf_counter() - t) / timed


def mstep_loss_fn(actor):
    def loss_fn(states, actions, weights, old_mean, old_tril, beta_mean: float, beta_cov: float):
        new = actor.distribution(states)
        old = CholeskyGaussian(old_mean, old_tril)
        k_mean, k_cov = kl_mean(old, new).mean(), kl_cov(old, new).mean()
        fit = (weighted_log_likelihood(CholeskyGaussian(new.mean, old_tril), actions, weights)
               + weighted_log_likelihood(CholeskyGaussian(old_mean, new.scale_tril), actions, weights))
        return -fit + beta_mean * k_mean + beta_cov * k_cov
    return loss_fn


def time_fwd_bwd(fn, args, repeats: int) -> float:
    for _ in range(10):
        fn(*args).backward()
    t = time.perf_counter()
    for _ in range(repeats):
        fn(*args).backward()
    return 1e3 * (time.perf_counter() - t) / repeats


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile lever")
    parser.add_argument("--repeats", type=int, default=200)
    args = parser.parse_args()
    t0 = time.perf_counter()
    keep_heap()
    with single_threaded():
        learner = _common.warm_learner("cvpo-vanilla")
        actor = learner.actor
        params = [p for p in actor.parameters() if p.requires_grad]
        a_foreach, ms_foreach = adam_steps(params, "foreach", 50, args.repeats)
        a_fused, ms_fused = adam_steps(params, "fused", 50, args.repeats)
        same = all(torch.equal(x, y) for x, y in zip(a_foreach, a_fused))
        worst = max(float((x - y).abs().max()) for x, y in zip(a_foreach, a_fused))

        b = learner.sample_batch(0.0)
        particles, _, sol, _ = learner.e_step(b["obs"])
        with torch.no_grad():
            old = learner.actor_old.distribution(b["obs"])
        call = (b["obs"], particles, torch.as_tensor(sol.q, dtype=particles.dtype), old.mean,
                old.scale_tril, 0.5, 0.7)
        eager = mstep_loss_fn(actor)
        ms_eager = time_fwd_bwd(eager, call, args.repeats)
        compiled = None
        if not args.no_compile:
            try:
                fn = torch.compile(eager, dynamic=False)
                t = time.perf_counter()
                fn(*call).backward()
                compile_s = time.perf_counter() - t
                ms_compiled = time_fwd_bwd(fn, call, args.repeats)
                diff = abs(float(fn(*call).detach()) - float(eager(*call).detach()))
                compiled = (compile_s, ms_compiled, diff)
            except Exception as exc:   # no C++ compiler, or an inductor limitation
                compiled = repr(exc)[:200]
    print(_common.machine_line("M-step levers, CVPO-vanilla at the matched settings", t0))
    print()
    print("| lever | before | after | after / before | numbers |")
    print("|---|---:|---:|---:|---|")
    n = sum(p.numel() for p in params)
    print(f"| Adam step, {len(params)} actor tensors ({n} values): foreach -> fused | "
          f"{ms_foreach:.3f} ms | {ms_fused:.3f} ms | {ms_fused / ms_foreach:.2f}x | "
          f"{'bitwise same' if same else f'differ after 50 steps, max abs diff {worst:.1e}'} |")
    if isinstance(compiled, tuple):
        compile_s, ms_compiled, diff = compiled
        print(f"| M-step loss forward + backward: eager -> torch.compile | {ms_eager:.3f} ms | "
              f"{ms_compiled:.3f} ms | {ms_compiled / ms_eager:.2f}x | loss abs diff {diff:.1e}; "
              f"compile {compile_s:.0f} s per process |")
    elif compiled is not None:
        print(f"| M-step loss forward + backward: eager -> torch.compile | {ms_eager:.3f} ms | - | - | "
              f"failed: {compiled} |")


if __name__ == "__main__":
    main()
