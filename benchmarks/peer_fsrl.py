"""The speed peer: FSRL's CVPO (PyPI ``fast-safe-rl==0.1.0``) on Ball-Circle.

Runs in its own venv (FSRL needs numpy<2 and an old setuptools):

    make peer-venv                       # builds .venv-peer
    WANDB_MODE=disabled .venv-peer/bin/python benchmarks/peer_fsrl.py --steps 4000

It trains FSRL's ``CVPOAgent.learn()`` at the matched settings of ``_common.MATCHED``
(K = 32 particles, batch 256, 0.2 updates per env step, 128x128 nets, one
thread; ``docs/public_code.md`` says what FSRL is) and prints one JSON line with env steps, seconds and env steps/s.
The safer-lit benchmarks call it as a subprocess when ``.venv-peer`` exists.
"""

import argparse
import json
import os
import time

os.environ.setdefault("WANDB_MODE", "disabled")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000, help="env steps to train")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--update-per-step", type=float, default=0.2)
    parser.add_argument("--particles", type=int, default=32)
    args = parser.parse_args()

    import bullet_safety_gym  # noqa: F401
    import gymnasium as gym
    import torch
    from fsrl.agent import CVPOAgent
    from fsrl.utils import BaseLogger

    torch.set_num_threads(1)
    env = gym.make("SafetyBallCircle-v0")
    agent = CVPOAgent(env, BaseLogger(), cost_limit=5, thread=1, seed=args.seed,
                      sample_act_num=args.particles, hidden_sizes=(128, 128))
    step_per_epoch = 1000
    epochs = max(1, args.steps // step_per_epoch)
    start = time.perf_counter()
    agent.learn(gym.make("SafetyBallCircle-v0"), None, epoch=epochs, episode_per_collect=1,
                step_per_epoch=step_per_epoch, update_per_step=args.update_per_step,
                batch_size=256, testing_num=0, save_ckpt=False, verbose=False,
                show_progress=False)
    seconds = time.perf_counter() - start
    steps = epochs * step_per_epoch
    print(json.dumps({"peer": "fsrl-cvpo", "env_steps": steps, "seconds": seconds,
                      "env_steps_per_s": steps / seconds, "particles": args.particles,
                      "update_per_step": args.update_per_step, "threads": 1}))


if __name__ == "__main__":
    main()
