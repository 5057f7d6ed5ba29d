"""safer_lit.onpolicy: the on-policy learners (PPOL, SA-PPOL, SA-PPOL(MC), ADV-PPOL) on tiny real runs."""

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest
import torch

from safer_lit import onpolicy, evaluate
from safer_lit.onpolicy import METHODS, WALL_COLUMNS, OnPolicyLearner, make_config, train
from safer_lit.budgets import get_budget

TINY = {"epochs": 3, "steps_per_epoch": 80, "n_envs": 2, "horizon": 40, "hidden_sizes": (16, 16),
        "q_hidden_sizes": (16, 16), "ppo.actor_iters": 3, "ppo.critic_iters": 3,
        "ppo.minibatch_size": 32, "q_batch_size": 32, "q_updates_per_step": 0.1,
        "attack.steps": 2, "mad_steps": 2, "attack.start": 0, "attack.ramp": 1}


def tiny(method="ppol", seed=0, overrides=None, **kw):
    return make_config(method, "ball-circle", seed, overrides={**TINY, **(overrides or {})}, **kw)


def _progress(path):
    return pd.read_csv(path / "progress.csv").drop(columns=list(WALL_COLUMNS))


def test_methods_table():
    assert set(METHODS) == {"ppol", "sa-ppol", "sa-ppol-mc", "adv-ppol"}
    assert (tiny("adv-ppol").rollout_attack, tiny("adv-ppol").regulariser_attack) == ("mc", "none")
    assert tiny("sa-ppol").regulariser_attack == "mad"
    assert tiny("sa-ppol-mc").regulariser_attack == "mc"
    assert (tiny().rollout_attack, tiny().regulariser_attack) == ("none", "none")


def test_presets_and_budgets_flow_into_config():
    cfg = make_config("ppol", "ball-circle", 0)                      # Table 4, left half
    assert (cfg.epochs, cfg.steps_per_epoch, cfg.ppo.actor_iters, cfg.ppo.minibatch_size,
            cfg.ppo.actor_lr, cfg.attack.epsilon) == (300, 45_000, 80, 300, 0.0005, 0.05)
    assert make_config("ppol", "ant-run", 0).ppo.actor_iters == 160
    small = make_config("adv-ppol", "ball-circle", 0, get_budget("small"))
    b = get_budget("small")
    assert (small.epochs, small.steps_per_epoch, small.hidden_sizes, small.q_hidden_sizes) == \
        (b.onpolicy["epochs"], b.onpolicy["steps_per_epoch"], b.onpolicy["hidden_sizes"],
         b.onpolicy["q_hidden_sizes"])
    assert small.attack.steps == b.onpolicy["attack.steps"] == b.offpolicy["attack.steps"]
    assert make_config("ppol", "ball-circle", 0, get_budget("paper")) == cfg
    assert tiny(clip_ratio=0.1).ppo.clip_ratio == 0.1         # PPOConfig fields go into .ppo


@pytest.mark.parametrize("kwargs,match", [
    (dict(method="ppo"), r"'ppo'.*ppol.*sa-ppol.*adv-ppol"),
    (dict(task="nope"), r"'nope'.*ball-circle"),
    (dict(bogus=1), r"bogus"),
    (dict(regulariser="l1"), r"regulariser.*kl.*mse"),
    (dict(steps_per_epoch=81), r"n_envs"),
    (dict(steps_per_epoch=40), r"horizon"),
    (dict(epsilon=-0.1), r"epsilon"),
])
def test_bad_input_raises_with_choices(kwargs, match):
    args = {"method": "ppol", "task": "ball-circle", **kwargs}
    with pytest.raises(ValueError, match=match):
        make_config(args.pop("method"), args.pop("task"), 0, **{**TINY, **args})


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_in_the_shared_format(method, tmp_path):
    agent = train(tiny(method, epochs=2), tmp_path / method)
    run = tmp_path / method
    df = pd.read_csv(run / "progress.csv")
    assert list(df.columns) == list(onpolicy.PROGRESS_COLUMNS)
    assert len(df) == 2 and list(df["env_steps"]) == [80, 160]
    assert (df["best_reward"] == df["ep_reward"].cummax()).all()
    assert (df["cum_cost"].diff().fillna(df["cum_cost"]) >= 0).all()
    assert df["q_updates"].iloc[-1] == 16 and df["actor_iters"].ge(1).all()
    assert df["regulariser"].notna().all() == method.startswith("sa-ppol")
    assert set(json.loads((run / "config.json").read_text())) >= {"method", "ppo", "seed"}
    summary = json.loads((run / "done.json").read_text())
    assert summary["epochs"] == 2 and summary["cum_cost"] == df["cum_cost"].iloc[-1]
    assert agent is not None and agent.method == method
    loaded = onpolicy.load_agent(run)
    for p, q in zip(agent.actor.parameters(), loaded.actor.parameters()):
        assert torch.equal(p, q)


def test_agent_evaluates_under_mc_and_mr_with_the_shared_code(tmp_path):
    agent = train(tiny("ppol", epochs=1), tmp_path / "r")
    frames = [evaluate.evaluate(agent, attack=a, episodes=1, attack_steps=2, n_envs=1)
              for a in ("natural", "mc", "mr")]
    df = pd.concat(frames)
    assert list(df.columns) == list(evaluate.COLUMNS)
    assert list(df["attack"]) == ["natural", "mc", "mr"] and (df["method"] == "ppol").all()


def test_same_seed_same_progress_and_weights(tmp_path):
    a = train(tiny("adv-ppol"), tmp_path / "a")
    b = train(tiny("adv-ppol"), tmp_path / "b")
    pd.testing.assert_frame_equal(_progress(tmp_path / "a"), _progress(tmp_path / "b"))
    for p, q in zip(a.actor.parameters(), b.actor.parameters()):
        assert torch.equal(p, q)
    c = train(tiny("adv-ppol", seed=1), tmp_path / "c")
    assert not torch.equal(next(a.actor.parameters()), next(c.actor.parameters()))


@pytest.mark.parametrize("method", ["sa-ppol", "adv-ppol"])
def test_kill_and_resume_gives_the_uninterrupted_run(method, tmp_path):
    full = train(tiny(method), tmp_path / "full")
    assert train(tiny(method), tmp_path / "cut", stop_after=1) is None
    assert train(tiny(method), tmp_path / "cut", stop_after=2) is None
    assert not (tmp_path / "cut" / "done.json").exists()
    with open(tmp_path / "cut" / "progress.csv", "a") as f:          # died after logging epoch 3
        f.write(",".join(["3"] * len(onpolicy.PROGRESS_COLUMNS)) + "\n")
    resumed = train(tiny(method), tmp_path / "cut")
    pd.testing.assert_frame_equal(_progress(tmp_path / "full"), _progress(tmp_path / "cut"))
    for p, q in zip(full.q_c.parameters(), resumed.q_c.parameters()):
        assert torch.equal(p, q)
    for p, q in zip(full.actor.parameters(), resumed.actor.parameters()):
        assert torch.equal(p, q)


def test_done_run_is_not_retrained(tmp_path):
    train(tiny(epochs=1), tmp_path / "r")
    stamp = (tmp_path / "r" / "progress.csv").stat().st_mtime_ns
    assert train(tiny(epochs=1), tmp_path / "r").summary["epochs"] == 1
    assert (tmp_path / "r" / "progress.csv").stat().st_mtime_ns == stamp


def test_adv_ppol_stores_the_perturbed_observations_inside_the_ball():
    # a large step makes the projection onto the ball bind, so the bound is really tested
    cfg = tiny("adv-ppol", epochs=1, overrides={"attack.steps": 5, "attack.lr": 50.0})
    learner = OnPolicyLearner(cfg)
    try:
        eps = 0.05
        _, costs = learner.collect(eps)
        n = learner.buffer.ptr
        seen, clean = learner.buffer.obs[:n], learner.clean_obs[:n]
        gap = np.abs(seen - clean).max(-1)                           # per state, inf-norm
        assert (gap <= eps + 1e-6).all(), gap.max()
        assert (gap > 0.5 * eps).mean() > 0.9, "the stored observations must be the perturbed ones"
        # the batch PPO trains on is the stored one, and the training cost is what was executed
        assert torch.equal(learner.buffer.get()["obs"], torch.as_tensor(seen.reshape(-1, 8)))
        assert learner.cum_cost == pytest.approx(learner.buffer.cost[:n].sum())
        assert sum(costs) == pytest.approx(learner.cum_cost)
    finally:
        learner.close()
    ppol = OnPolicyLearner(tiny("ppol", epochs=1))
    try:
        ppol.collect(0.05)
        assert np.array_equal(ppol.buffer.obs[:n], ppol.clean_obs[:n])
    finally:
        ppol.close()


def test_q_critics_reduce_their_td_loss():
    """TD steps shrink the expected-SARSA Bellman error on the run's own data.

    The error is measured with 64 next actions per state (the expectation the single-sample
    backup estimates), at gamma 0.9 so that 300 steps are enough to see it fall.
    """
    from safer_lit.networks import critic_loss, td_target

    gamma = 0.9
    learner = OnPolicyLearner(tiny("ppol", epochs=1, q_lr=0.003, q_gamma=gamma, q_tau=0.05))
    try:
        learner.collect(0.0)
        data = {k: torch.from_numpy(v) for k, v in learner.replay.contents().items()}
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            a_next = learner.actor.distribution(data["obs_next"]).sample(64, gen).clamp(-1, 1)

        def bellman_error():
            with torch.no_grad():
                return sum(float(critic_loss(q, data["obs"], data["act"],
                                             td_target(q, data[f], data["done"], data["obs_next"],
                                                       a_next, gamma)))
                           for q, f in ((learner.q_r, "reward"), (learner.q_c, "cost")))

        before = bellman_error()
        stats = learner.update_critics(300)
        assert learner.q_updates == 300 and np.isfinite(stats["loss_q_r"])
        assert bellman_error() < 0.5 * before
    finally:
        learner.close()


def test_figure2_frames_from_run_files(tmp_path):
    from safer_lit import plots

    for name, rewards, cum in (("a", [1.0, 3.0, 2.0], [10.0, 20.0, 40.0]),
                               ("b", [2.0, 1.0, 5.0], [5.0, 50.0, 100.0])):
        (tmp_path / name).mkdir()
        pd.DataFrame({"epoch": [1, 2, 3], "env_steps": [10, 20, 30], "ep_reward": rewards,
                      "cum_cost": cum}).to_csv(tmp_path / name / "progress.csv", index=False)
    frame = plots.training_cost_frame({("t", "m", 0): tmp_path / "a", ("t", "m", 1): tmp_path / "b"})
    assert list(frame["best_reward"]) == [1.0, 3.0, 3.0, 2.0, 2.0, 5.0]
    curves = plots.training_cost_curves(frame, points=5)            # grid 5, 10.6, 22.4, 47.3, 100
    a = curves[curves.seed == 0].set_index("cum_cost")["best_reward"]
    b = curves[curves.seed == 1].set_index("cum_cost")["best_reward"]
    assert list(a) == [1.0, 3.0]                   # 10.6 and 22.4 lie within run a's [10, 40]
    assert list(b) == [2.0, 2.0, 2.0, 2.0, 5.0]    # a step function: 5 is reached at cost 100
    reach = plots.cost_to_reach(frame, 3.0).set_index("seed")["cum_cost"]
    assert reach[0] == 20.0 and reach[1] == 100.0
    assert np.isnan(plots.cost_to_reach(frame, 9.0)["cum_cost"]).all()
    with pytest.raises(ValueError, match="points"):
        plots.training_cost_curves(frame, points=1)
