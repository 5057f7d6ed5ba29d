"""The MC attack (Algorithm 3, Eq. 68) on a batch of Ball-Circle states, and per attacked episode.

    .venv/bin/python benchmarks/attack.py              # 5 repeats per setting
    .venv/bin/python benchmarks/attack.py --repeats 3 --episode-repeats 2

The attacked agent is a CVPO-vanilla learner at the peer's matched settings
(``_common.warm_learner``: (128, 128) networks, 2000 env steps, 20 updates), and the
batch is N = 256 states of its replay buffer, eps = 0.05 (Table 2's Ball-Circle
eps). Batch settings:

* the ``gradient`` form (Eq. 68, lr 0.2), 200 steps with early stopping off
  (``eps_Q = 0``): the paper's evaluation attack, every state takes every step;
* each form of :data:`safer_lit.attacks.FORMS` at its defaults, with Algorithm 3's
  early stopping (``eps_Q = eps_s = 1e-4``): ``gradient`` 200 steps of lr 0.2 (today's
  evaluation default), ``sign`` 10 steps of 0.25 eps, ``adam`` at most 60 Adam steps of
  lr 0.1 (rsrl); a state drops out of the batch once it stops moving;
* the ``gradient`` form, 10 steps: SAFER's training attack at the ``small`` budget
  (``train_attack_steps``), once per update.

``steps taken`` is the length of the attack's trace minus one (the last step any
state took); states/s is N over the median wall time of one call; ``x gradient`` is
the median time over the ``gradient`` form's at its defaults. The strength columns are
per state, Q_c(s0, mu(nu(s))) - Q_c(s0, mu(s0)) and the share of coordinates at the
bound |delta| >= 0.99 eps, on this barely trained learner: they show that the forms
differ, not which is strongest on a trained agent (``evaluate.attack_strength`` is for that).

Per attacked episode: ``evaluate.evaluate(learner, attack="mc", attack_form=f)`` with
``--episodes`` episodes in lockstep (the evaluation's batching), each form at its defaults,
the forms interleaved within every repeat so that their ratios share the machine's load.
"""

from __future__ import annotations

import _common

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

from safer_lit.attacks import FORM_NAMES, FORMS, mc_attack  # noqa: E402
from safer_lit.evaluate import evaluate  # noqa: E402
from safer_lit.runs import single_threaded  # noqa: E402
from safer_lit.training import keep_heap  # noqa: E402

EPS = 0.05
SETTINGS = {"gradient, 200 steps, no early stop": dict(form="gradient", steps=200, eps_Q=0.0),
            **{f"{f} (defaults: {FORMS[f].steps} steps, lr {FORMS[f].lr:g})": dict(form=f)
               for f in FORM_NAMES},
            "gradient, 10 steps (SAFER training)": dict(form="gradient", steps=10)}
REFERENCE = "gradient (defaults: 200 steps, lr 0.2)"


def batch_table(learner, states: int, repeats: int) -> None:
    obs = torch.from_numpy(learner.buffer.sample(states)["obs"])
    actor, q_c = learner.actor, learner.q_c
    times = {name: [] for name in SETTINGS}
    taken, gain, at_bound = {}, {}, {}
    with torch.no_grad():
        q0 = q_c(obs, actor.mean_action(obs))
    for name, kw in SETTINGS.items():
        s, trace = mc_attack(obs, actor, q_c, epsilon=EPS, return_trace=True, **kw)
        taken[name] = len(trace) - 1
        with torch.no_grad():
            gain[name] = float((q_c(obs, actor.mean_action(s)) - q0).mean())
        at_bound[name] = float(((s - obs).abs() >= 0.99 * EPS).float().mean())
    for _ in range(repeats):
        for name, kw in SETTINGS.items():
            t = time.perf_counter()
            mc_attack(obs, actor, q_c, epsilon=EPS, **kw)
            times[name].append(time.perf_counter() - t)
    ref = statistics.median(times[REFERENCE])
    print(f"Batch: N = {states} replay states, eps = {EPS}, {repeats} repeats, interleaved\n")
    print("| setting | steps taken | median ms per call | states/s | x gradient | "
          "mean gain in Q_c | share at the bound |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name in SETTINGS:
        med = statistics.median(times[name])
        print(f"| {name} | {taken[name]} | {1e3 * med:.1f} | {states / med:.0f} | "
              f"{med / ref:.3f} | {gain[name]:+.4f} | {at_bound[name]:.2f} |")
    full = statistics.median(times["gradient, 200 steps, no early stop"])
    print(f"\nearly stopping at 200 steps: {full / ref:.2f}x the states/s of no early stopping")


def episode_table(learner, episodes: int, repeats: int) -> None:
    times = {f: [] for f in FORM_NAMES}
    cost = {}
    for _ in range(repeats):
        for f in FORM_NAMES:
            t = time.perf_counter()
            df = evaluate(learner, attack="mc", eps=EPS, episodes=episodes, n_envs=episodes,
                          attack_form=f)
            times[f].append((time.perf_counter() - t) / episodes)
            cost[f] = df.cost.mean()   # the same episodes every repeat (deterministic)
    ref = statistics.median(times["gradient"])
    print(f"\nPer attacked episode: MC, {episodes} episodes in lockstep, {repeats} repeats, "
          f"interleaved\n")
    print("| form | steps, lr | median s per attacked episode | x gradient | mean episodic cost |")
    print("|---|---|---:|---:|---:|")
    for f in FORM_NAMES:
        med = statistics.median(times[f])
        print(f"| {f} | {FORMS[f].steps}, {FORMS[f].lr:g} | {med:.2f} | {med / ref:.3f} | "
              f"{cost[f]:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="repeats of each batch setting")
    parser.add_argument("--states", type=int, default=256)
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation, 0: none")
    parser.add_argument("--episode-repeats", type=int, default=3)
    args = parser.parse_args()
    t0 = time.perf_counter()
    keep_heap()
    with single_threaded():
        learner = _common.warm_learner("cvpo-vanilla")
        batch_table(learner, args.states, args.repeats)
        if args.episodes > 0:
            episode_table(learner, args.episodes, args.episode_repeats)
    print()
    print(_common.machine_line(f"MC attack forms, N={args.states}, {args.repeats} repeats", t0))


if __name__ == "__main__":
    main()
