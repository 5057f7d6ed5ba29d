"""How far a trained policy is from the smoothness the robust M-step asks for.

    .venv/bin/python tools/policy_sensitivity.py runs/small/ball-circle/cvpo-vanilla/seed0 [EPS ...]

On 2,048 replay states of the run's last checkpoint, prints for each eps (default 0.003,
0.01, 0.05) the adversarial KL of Eq. (8), KL(pi(.|s) || pi(.|nu(s))), under the
training-time MC attack (10 steps, lr 0.2) and under uniform noise, next to the bound
xi-tilde; then the mean |d mu / d s_j| per observation dimension. The measurement behind
the "why SAFER collapses at the start of the eps ramp" finding in docs/offpolicy_findings.md.
"""

import sys
from pathlib import Path

import torch

from safer_lit import offpolicy
from safer_lit.attacks import mc_attack, random_attack
from safer_lit.networks import kl_full


def main(run: Path, eps_list: list[float]) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    learner = offpolicy.load_learner(run)
    cfg = learner.config
    obs = torch.from_numpy(learner.buffer.sample(2048)["obs"])
    actor = learner.actor
    with torch.no_grad():
        clean = actor.distribution(obs)
    std = clean.stddev
    print(f"{run}: epoch {learner.epoch}; policy std median {float(std.median()):.3f}; "
          f"xi_tilde {cfg.mstep.xi_adv}")
    print("| eps | KL under MC, mean | median | KL under uniform noise, mean | mean abs mean shift |")
    print("|---:|---:|---:|---:|---:|")
    for eps in eps_list:
        nu = mc_attack(obs, actor, learner.q_c, epsilon=eps, steps=10, lr=0.2)
        noisy = random_attack(obs, epsilon=eps, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            kl_mc = kl_full(clean, actor.distribution(nu))
            kl_rnd = kl_full(clean, actor.distribution(noisy))
            shift = (actor.mean_action(nu) - clean.mean).abs().mean()
        print(f"| {eps} | {float(kl_mc.mean()):.3f} | {float(kl_mc.median()):.4f} | "
              f"{float(kl_rnd.mean()):.3f} | {float(shift):.4f} |")
    o = obs.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(actor.mean_action(o).sum(), o)
    print("mean |d mu / d s_j| per observation dim:", [round(float(x), 2) for x in g.abs().mean(0)])
    learner.close()


if __name__ == "__main__":
    main(Path(sys.argv[1]), [float(e) for e in sys.argv[2:]] or [0.003, 0.01, 0.05])
