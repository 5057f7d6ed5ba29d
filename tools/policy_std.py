"""The policy's standard deviation over the last 5,000 replay states of a run's checkpoint:

    .venv/bin/python tools/policy_std.py runs/small/ball-circle/safer/seed0 ...

Prints the median, 90th percentile and maximum of the per-dimension std, and the share of
states whose mean action is within 0.05 of a bound. The measurement behind the "std
exploded" findings in ``safer_lit.mstep`` and ``docs/offpolicy_findings.md``.
"""

import sys

import torch

from safer_lit import offpolicy

if __name__ == "__main__":
    torch.set_num_threads(1)
    for run in sys.argv[1:]:
        learner = offpolicy.load_learner(run)      # one read of the checkpoint: actor and replay
        try:
            obs = torch.as_tensor(learner.buffer.state_dict()["obs"][-5000:], dtype=torch.float32)
            with torch.no_grad():
                dist = learner.actor.distribution(obs)
        finally:
            learner.close()
        std = torch.linalg.diagonal(dist.scale_tril)
        print(f"{run}: std median {std.median():.3g}, p90 {std.quantile(0.9):.3g}, "
              f"max {std.max():.3g}; |mean| > 0.95 on {(dist.mean.abs() > 0.95).float().mean():.0%}")
