"""Natural reward and cost of the last checkpoint of live runs (3 deterministic episodes):

    .venv/bin/python tools/quick_eval.py runs/small/ball-circle/safer/seed0 ...

A quick look during training; the evaluations that tables use are ``evaluate_cached``'s.
"""

import sys

import torch

from safer_lit import evaluate, offpolicy

if __name__ == "__main__":
    torch.set_num_threads(1)
    for run in sys.argv[1:]:
        df = evaluate.evaluate(offpolicy.load_agent(run), attack="natural", episodes=3, seed=0)
        print(f"{run}: natural reward {df.reward.mean():.1f}, cost {df.cost.mean():.1f}")
