"""One off-policy update split into its phases: CVPO-vanilla and SAFER on Ball-Circle.

    .venv/bin/python benchmarks/update.py                # 60 timed updates per method
    .venv/bin/python benchmarks/update.py --updates 20

Both learners are built at the peer's matched settings (``_common.MATCHED``: K = 32,
N = 256, (128, 128) networks, one thread; otherwise the ``small`` budget, so SAFER's
training attack takes ``train_attack_steps`` = 10 MC steps), filled with 2000 env
steps and warmed by 20 updates. Then ``OffPolicyLearner.update`` is run phase by
phase, each phase timed on its own, the two methods alternating update by update
so that machine noise hits both alike. Phases (``safer_lit.offpolicy``):

* ``sample``: the minibatch from the replay buffer, as tensors;
* ``critic``: one TD step of Q_r and Q_c (Eqs. 58-60), with a' ~ pi(.|s');
* ``e-step``: pi_theta_i <- pi_theta, K particles per state, the target critics at
  the N x K particles, ``solve_dual`` and q* (Eqs. 4-6);
* ``attack``: nu_MC(s) for the robust M-step (SAFER only), at the final eps;
* ``m-step``: M = 6 iterations of Eq. (7) or Eq. (8), and Polyak averaging (Eq. 61).

The critic step's two forms are timed against each other on one learner: one
``training.td_steps`` call (one backward for both critics) and two ``td_step`` calls.

Also, per method, the two per-epoch costs outside the updates: the checkpoint
(``state_dict`` + ``torch.save``) with the replay buffer filled to the ``small``
budget's capacity, and one epoch's collection (``collect``, 5 episodes).
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import statistics  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from safer_lit import training  # noqa: E402
from safer_lit.runs import RunDir, single_threaded  # noqa: E402

PHASES = ("sample", "critic", "e-step", "attack", "m-step")


def timed_update(learner, eps: float, times: dict[str, list[float]], clock=time.perf_counter) -> None:
    """``learner.update(eps)``, its phases timed one by one (the same calls, in the same order).

    ``clock``: wall time by default; ``time.thread_time`` gives this thread's CPU time, which
    a loaded machine's preemption does not inflate (every phase runs on this one thread)."""
    t = clock()
    b = learner.sample_batch(eps)
    t1 = clock()
    learner.critic_step(b)
    t2 = clock()
    particles, executed, sol, _ = learner.e_step(b["obs"])
    t3 = clock()
    nu = learner.attack(b["obs"], eps)
    t4 = clock()
    learner.m_step(b["obs"], particles, executed, sol, nu)
    t5 = clock()
    learner.updates += 1
    for name, dt in zip(PHASES, (t1 - t, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
        times[name].append(dt)
    times["total"].append(t5 - t)


def critic_step_ab(learner, repeats: int = 200) -> tuple[float, float]:
    """Median seconds of the critic step as one ``td_steps`` call and as two ``td_step`` calls
    (the code before it), interleaved on one minibatch (the same arithmetic, exact test)."""
    b = learner.sample_batch(0.0)
    a_next = learner.actor.distribution(b["obs_next"]).sample(1, learner.gen)[:, 0].clamp(-1, 1)
    tail = (b["done"], b["obs_next"], a_next, learner.config.gamma)
    pairs = [(learner.q_r, learner.q_r_target, learner.opt_q_r, b["reward"]),
             (learner.q_c, learner.q_c_target, learner.opt_q_c, b["cost"])]
    fused, apart = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        training.td_steps(pairs, b["obs"], b["act"], *tail)
        t1 = time.perf_counter()
        for critic, target, opt, signal in pairs:
            training.td_step(critic, target, opt, b["obs"], b["act"], signal, *tail)
        t2 = time.perf_counter()
        fused.append(t1 - t)
        apart.append(t2 - t1)
    return statistics.median(fused), statistics.median(apart)


def fill_to_capacity(learner) -> None:
    """Top the replay buffer up to its capacity with copies of its own rows (checkpoint size)."""
    buf = learner.buffer
    rows = buf.contents()
    while len(buf) < buf.capacity:
        n = min(len(rows["obs"]), buf.capacity - len(buf))
        buf.add(rows["obs"][:n], rows["act"][:n], rows["reward"][:n], rows["cost"][:n],
                rows["obs_next"][:n], rows["done"][:n])


def checkpoint_seconds(learner, repeats: int = 5) -> list[float]:
    with tempfile.TemporaryDirectory() as tmp:
        run = RunDir(Path(tmp) / "run", {"benchmark": "checkpoint"})
        out = []
        for _ in range(repeats):
            t = time.perf_counter()
            run.save_checkpoint(learner.state_dict(), 1)
            out.append(time.perf_counter() - t)
        size = (Path(tmp) / "run" / RunDir.CHECKPOINT).stat().st_size
    return out, size


def particle_gemm_gflops(learner, repeats: int = 50) -> tuple[int, int, float]:
    """GFLOP/s of one ``F.linear`` at the shape of the E-step critics' hidden layer (N K x H x H)."""
    import torch
    from torch.nn import functional as F

    c = learner.config
    h = c.hidden_sizes[-1]
    x = torch.randn(c.batch_size * c.particles, c.hidden_sizes[0])
    w, b = torch.randn(h, c.hidden_sizes[0]), torch.randn(h)
    for _ in range(5):
        F.linear(x, w, b)
    t = time.perf_counter()
    for _ in range(repeats):
        F.linear(x, w, b)
    dt = (time.perf_counter() - t) / repeats
    return x.shape[0], h, 2 * x.shape[0] * x.shape[1] * h / dt / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=60, help="timed updates per method")
    parser.add_argument("--malloc-default", action="store_true",
                        help="skip training.keep_heap (glibc's default allocator settings)")
    args = parser.parse_args()
    t0 = time.perf_counter()
    heap = "glibc defaults" if args.malloc_default else f"keep_heap {training.keep_heap()}"
    methods = ("cvpo-vanilla", "safer")
    with single_threaded():
        learners = {m: _common.warm_learner(m) for m in methods}
        times = {m: {k: [] for k in (*PHASES, "total")} for m in methods}
        for _ in range(args.updates):
            for m in methods:
                learner = learners[m]
                timed_update(learner, learner.config.attack.epsilon, times[m])
        collect_s = {m: [] for m in methods}
        for _ in range(3):
            for m in methods:
                t = time.perf_counter()
                learners[m].collect(0.0)
                collect_s[m].append(time.perf_counter() - t)
        fused, apart = critic_step_ab(learners["cvpo-vanilla"])
        ckpt = {}
        for m in methods:
            fill_to_capacity(learners[m])
            ckpt[m] = checkpoint_seconds(learners[m])
    print(_common.machine_line(f"{args.updates} timed updates per method, K=32, N=256, (128, 128), {heap}",
                               t0))
    print()
    print("| phase | " + " | ".join(f"{m} median ms" for m in methods) + " | "
          + " | ".join(f"{m} share" for m in methods) + " |")
    print("|---|" + "---:|" * (2 * len(methods)))
    totals = {m: sum(statistics.median(times[m][k]) for k in PHASES) for m in methods}
    for k in (*PHASES, "total"):
        cells = [_common.median_ms(times[m][k]) for m in methods]
        shares = [f"{100 * statistics.median(times[m][k]) / totals[m]:.0f}%" if k != "total"
                  else "" for m in methods]
        print(f"| {k} | " + " | ".join(cells) + " | " + " | ".join(shares) + " |")
    print()
    print("Per epoch (1000 env steps; at 0.2 updates per step, 200 updates):")
    print()
    print("| method | 200 updates s | collect s (5 episodes) | checkpoint s (full replay) | "
          "checkpoint MB | checkpoint / epoch |")
    print("|---|---:|---:|---:|---:|---:|")
    for m in methods:
        upd = 200 * statistics.median(times[m]["total"])
        col = statistics.median(collect_s[m])
        ck, size = ckpt[m]
        ck = statistics.median(ck)
        print(f"| {m} | {upd:.2f} | {col:.2f} | {ck:.3f} | {size / 2**20:.1f} | "
              f"{100 * ck / (upd + col + ck):.1f}% |")
    print(f"\ncritic step (cvpo-vanilla learner, interleaved): td_steps {1e3 * fused:.2f} ms, "
          f"two td_step calls {1e3 * apart:.2f} ms, {apart / fused:.2f}x")
    ratio = statistics.median(times["safer"]["total"]) / statistics.median(times["cvpo-vanilla"]["total"])
    print(f"\nsafer update / cvpo-vanilla update = {ratio:.2f}x")
    # The floor: what each loop would reach at 0.2 updates per env step if its M-step cost nothing.
    print()
    for m in methods:
        rest = sum(statistics.median(times[m][k]) for k in PHASES if k != "m-step")
        collect = statistics.median(collect_s[m]) / 1000
        per_step = 0.2 * rest + collect
        now = 0.2 * (rest + statistics.median(times[m]["m-step"])) + collect
        print(f"floor: with a free M-step, {m} at 0.2 updates per env step would run at "
              f"{1 / per_step:.0f} env steps/s, {now / per_step:.2f}x its rate with the M-step "
              f"(the other phases {1e3 * rest:.2f} ms per update, collection "
              f"{1e3 * collect:.2f} ms per env step)")
    gflops = particle_gemm_gflops(learners["cvpo-vanilla"])
    print(f"the E-step's hidden-layer GEMM (N K = {gflops[0]} particles, {gflops[1]} x {gflops[1]}) "
          f"runs at {gflops[2]:.0f} GFLOP/s on this thread")


if __name__ == "__main__":
    main()
