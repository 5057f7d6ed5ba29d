"""Which M-step term widens the policy? Probe one SAFER checkpoint.

    .venv/bin/python tools/mstep_term_probe.py runs/small/ball-circle/safer/seed0

Loads the run's last checkpoint, draws one minibatch from its replay buffer, runs the
E-step and the run's training-time MC attack on it, and prints, for every term of the
robust M-step (Eqs. 7, 8, 62), how one descent step on that term alone changes the
policy's mean log std at s and at nu(s): ``-<grad term, grad mean log std>`` per unit
learning rate (positive = the step widens the policy), and each term's gradient norm.
The terms are the M-step's own (``MStep._adversarial_mle`` / ``_adversarial_kl`` in each
form). This is the measurement behind
the default ``adversarial_mle_form`` / ``adversarial_kl_form`` in ``safer_lit.mstep``.
"""

import sys
from pathlib import Path

import torch

from safer_lit import offpolicy
from safer_lit.attacks import mc_attack
from safer_lit.estep import solve_dual
from safer_lit.mstep import MStep, MStepConfig, weighted_log_likelihood
from safer_lit.networks import CholeskyGaussian, kl_cov, kl_full, kl_mean


def main(run_dir: Path) -> None:
    torch.set_num_threads(1)
    learner = offpolicy.load_learner(run_dir)
    cfg = learner.config
    actor = learner.actor
    batch = learner.buffer.sample(cfg.batch_size)
    obs = torch.from_numpy(batch["obs"])
    learner.actor_old.load_state_dict(actor.state_dict())      # pi_theta_i, Alg. 2 line 22
    particles = learner.actor_old.sample(obs, cfg.particles, learner.gen)
    executed = particles.clamp(-1.0, 1.0)
    with torch.inference_mode():
        q_r = learner.q_r_target(obs, executed).double().numpy()
        q_c = learner.q_c_target(obs, executed).double().numpy()
    w = torch.from_numpy(solve_dual(q_r, q_c, learner.kappa, cfg.delta).q).float()
    nu = mc_attack(obs, actor, learner.q_c, epsilon=cfg.attack.epsilon, steps=cfg.attack.steps,
                   lr=cfg.attack.lr)
    with torch.no_grad():
        old = learner.actor_old.distribution(obs)
    params = list(actor.parameters())

    def flat_grad(fn):
        grads = torch.autograd.grad(fn(), params, allow_unused=True)
        return torch.cat([(g if g is not None else torch.zeros_like(p)).flatten()
                          for g, p in zip(grads, params)])

    def log_std(x):
        return torch.log(torch.linalg.diagonal(actor.distribution(x).scale_tril)).mean()

    def new(x):
        return actor.distribution(x)

    forms = {f: MStep(MStepConfig.safer(adversarial_mle_form=f, adversarial_kl_form=f))
             for f in ("full", "decoupled")}

    def vanilla_mle():          # the decoupled vanilla likelihood of Eq. 7, as MStep.update
        return -(weighted_log_likelihood(CholeskyGaussian(new(obs).mean, old.scale_tril), particles, w)
                 + weighted_log_likelihood(CholeskyGaussian(old.mean, new(obs).scale_tril), particles, w))

    terms = {
        "vanilla MLE (decoupled), Eq. 7": vanilla_mle,
        "adversarial MLE, full": lambda: -forms["full"]._adversarial_mle(old, new(nu), particles, w),
        "adversarial MLE, decoupled": lambda: -forms["decoupled"]._adversarial_mle(old, new(nu),
                                                                                   particles, w),
        "adversarial MLE, mean part": lambda: -weighted_log_likelihood(
            CholeskyGaussian(new(nu).mean, old.scale_tril), particles, w),
        "adversarial MLE, covariance part": lambda: -weighted_log_likelihood(
            CholeskyGaussian(old.mean, new(nu).scale_tril), particles, w),
        "adversarial KL, full": lambda: forms["full"]._adversarial_kl(old, new(nu)),
        "adversarial KL, mean part": lambda: kl_mean(old, new(nu)).mean(),
        "adversarial KL, covariance part": lambda: kl_cov(old, new(nu)).mean(),
    }
    g_s, g_nu = flat_grad(lambda: log_std(obs)), flat_grad(lambda: log_std(nu))
    with torch.no_grad():
        print(f"{run_dir}: epoch {learner.epoch}, eps {cfg.attack.epsilon}, std(s) {log_std(obs).exp():.3f}, "
              f"full adversarial KL {kl_full(old, new(nu)).mean():.4f}")
    print("multipliers", {k: round(float(v), 3) for k, v in learner.mstep.state_dict().items()})
    print("| term | gradient norm | d mean log std at s | at nu(s) |\n|---|---:|---:|---:|")
    for name, fn in terms.items():
        g = flat_grad(fn)
        print(f"| {name} | {float(g.norm()):.3f} | {-float(g @ g_s):+.4f} | {-float(g @ g_nu):+.4f} |")
    learner.close()


if __name__ == "__main__":
    main(Path(sys.argv[1]))
