"""Two measurements behind the choices of the PPO-Lagrangian update (``docs/onpolicy.md``):

    .venv/bin/python tools/ppo_probe.py stop-gradient     # seconds
    .venv/bin/python tools/ppo_probe.py update-cost       # minutes (the full-batch update)

``stop-gradient``: the SA-PPOL regulariser of Algorithm 4, line 7, optimised *alone* with
Adam (lr 3e-4, 80 full-batch steps) on the (256, 256) on-policy actor, 3,000 random 8-d
states and their perturbations s + U(-0.05, 0.05): the mean KL before and after, with the
gradient stopped at pi(.|s) (the paper's form) and with it flowing through both states.

``update-cost``: the wall time of one :func:`safer_lit.ppo.ppo_update` (80 actor and 80
critic iterations, the regulariser on) on Ball-Circle's 45,000 samples per epoch, with
minibatches of 300 (Table 4) and with full batches (the public code's). One torch thread.
"""

import sys
import time

import torch

from safer_lit.networks import DiagonalGaussianActor, ValueCritic
from safer_lit.ppo import PPOConfig, make_optimizers, ppo_update, robustness_regulariser


def stop_gradient() -> None:
    for stop in (True, False):
        torch.manual_seed(0)
        actor = DiagonalGaussianActor(8, 2, (256, 256))
        obs = torch.rand(3000, 8) * 2 - 1
        obs_adv = obs + (torch.rand(3000, 8) * 2 - 1) * 0.05
        opt = torch.optim.Adam(actor.parameters(), lr=3e-4)
        with torch.no_grad():
            before = float(robustness_regulariser(actor, obs, obs_adv, "kl"))
        for _ in range(80):
            loss = robustness_regulariser(actor, obs, obs_adv, "kl", stop_gradient=stop)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            after = float(robustness_regulariser(actor, obs, obs_adv, "kl"))
        print(f"stop_gradient={stop}: mean KL {before:.2g} -> {after:.2g}")


def update_cost() -> None:
    n = 45_000
    for minibatch in (300, None):
        torch.manual_seed(0)
        actor, critic = DiagonalGaussianActor(8, 2, (256, 256)), ValueCritic(8, (256, 256))
        config = PPOConfig(minibatch_size=minibatch, target_kl=None)
        batch = {"obs": torch.randn(n, 8), "act": torch.randn(n, 2), "adv_r": torch.randn(n),
                 "adv_c": torch.randn(n), "ret_r": torch.randn(n), "ret_c": torch.randn(n)}
        with torch.no_grad():
            batch["logp"] = actor.distribution(batch["obs"]).log_prob(batch["act"])
        perturbed = batch["obs"] + 0.05
        t0 = time.perf_counter()
        ppo_update(actor, critic, make_optimizers(actor, critic, config), batch, 0.1, config,
                   perturbed_obs=perturbed, generator=torch.Generator().manual_seed(0))
        print(f"minibatch_size={minibatch}: {time.perf_counter() - t0:.1f} s for one update "
              f"({config.actor_iters} actor + {config.critic_iters} critic iterations, {n} samples)")


if __name__ == "__main__":
    torch.set_num_threads(1)
    jobs = {"stop-gradient": stop_gradient, "update-cost": update_cost}
    if len(sys.argv) != 2 or sys.argv[1] not in jobs:
        raise SystemExit(f"usage: ppo_probe.py {{{'|'.join(jobs)}}}")
    jobs[sys.argv[1]]()
